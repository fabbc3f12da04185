"""The cia401 profile's cycle on raw frames: per tick the setpoint RPDO, then SYNC k (with the
counter byte when 0x1019 is set). The module applies that RPDO at SYNC k (it was received after
SYNC k − 1) and samples its inputs at SYNC k, so the TPDO after SYNC k is tagged with k; it
answers the setpoint of tick k − 1 when the module samples before applying the new output (the
default), of tick k when after. ``canopen``'s notifier is for start-up only: its callbacks run
on one thread, too slow for a kHz cycle (docs/design.md §8)."""

from __future__ import annotations

import struct
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import can

from piezolin.cia301 import bits, nmt, sync
from piezolin.link import StartupError
from piezolin.profiles.cia401.settings import Settings


@dataclass(frozen=True)
class TpdoReading:
    """A TPDO's inputs (one per axis, the axes' order), tagged with the SYNC that sampled them."""

    #: Index of the sampling SYNC among those sent (0, 1, …) and its counter byte.
    sync_index: int
    sync_counter: int | None
    counts: tuple[int, ...]
    y_ums: tuple[float, ...]
    #: The tick (= SYNC index) whose setpoint this reading answers (−1: the output before
    #: the first SYNC; meaningless when not ``placed``).
    answers: int
    #: Sent later than the synchronous window after its SYNC.
    late: bool
    #: Whether the SYNC that sampled it is known (``sync_index`` is otherwise the newest
    #: SYNC sent before it).
    placed: bool = True

    @property
    def count(self) -> int:
        """The first axis's input count."""
        return self.counts[0]

    @property
    def y_um(self) -> float:
        """The first axis's displacement [µm]."""
        return self.y_ums[0]


#: SYNCs kept for matching readings to (256 ms at 1 kHz).
_KEEP_SYNCS = 256
#: Late readings in a row after which the count is taken as lost (a TPDO that never came).
_LOST_AFTER = 64
#: Readings in a row, each inside the window after the next SYNC, that take a lost count up again.
_REGAIN_AFTER = 3


class CycleCodec:
    """Frames of the synchronous cycle for one link. Arrival times passed to ``reading``
    must be in the clock of ``sync_frame``'s ``now``.

    Readings are counted: a synchronous TPDO (type 1) answers every SYNC once, in the order
    of the SYNCs, so the n-th reading answers the n-th SYNC, however late the module is (a
    module that falls behind for a while is still placed exactly). A reading sent later than
    the synchronous window after its SYNC is ``late``: the daemon counts it and does not use
    it, since after a lost TPDO the count would place it one SYNC early, and every later
    reading would then be a period late too. After ``_LOST_AFTER`` late ones in a row (or a
    module more than ``_KEEP_SYNCS`` behind) the count is dropped and readings are not
    ``placed`` until ``_REGAIN_AFTER`` in a row have each arrived inside the window after the
    SYNC following the previous one's: the module keeps time again, and the count goes on
    from there. (A module catching up sends several readings after one SYNC: that does not
    take the count up.)"""

    def __init__(self, link: Settings) -> None:
        self.link = link
        self.producer = sync.Producer(link.sync_counter)
        self._output = struct.Struct("<" + "h" * link.axes)
        self._input = struct.Struct("<" + ("h" if link.input_bits == 16 else "i") * link.axes)
        self._window_s = link.window_us * 1e-6
        #: ``(index, sent at)`` of the SYNCs kept, indices consecutive.
        self._sent: deque[tuple[int, float]] = deque(maxlen=_KEEP_SYNCS)
        #: The link's ``sample_after_output``, or what ``measure_sampling`` found.
        self.sample_after_output = link.sample_after_output
        #: The SYNC the next reading answers (None: the count is lost).
        self._next: int | None = 0
        self._late_in_a_row = 0
        #: While the count is lost: the SYNCs of the last readings that kept time.
        self._in_time: list[int] = []
        self.late = 0
        self.unmatched = 0
        #: Readings whose tick could not be known (the count lost, or an extra TPDO).
        self.unplaced = 0

    def setpoint(self, volts: Sequence[float]) -> can.Message:
        """The RPDO commanding ``volts`` [V at the module's outputs], one per axis in the
        axes' order, each an int16 count, little-endian."""
        count = self.link.output.count
        return _msg(self.link.rpdo_id, self._output.pack(*(count(v) for v in volts)))

    def sync_frame(self, now: float) -> can.Message:
        """The next SYNC (after the tick's setpoint), sent at ``now``."""
        k, data = self.producer.next()
        self._sent.append((k, now))
        return _msg(sync.COB_ID, data)

    def is_reading(self, msg: can.Message) -> bool:
        return msg.arbitration_id == self.link.tpdo_id and not msg.is_extended_id

    def reading(self, msg: can.Message, received_at: float) -> TpdoReading | None:
        """The TPDO ``msg`` that arrived at ``received_at`` as a reading; None (counted in
        ``unmatched``) for a wrong length or one from before any SYNC kept."""
        sent = self._sent
        if len(msg.data) != self._input.size or not sent or sent[0][1] > received_at:
            self.unmatched += 1
            return None
        i = len(sent) - 1
        while sent[i][1] > received_at:  # the newest SYNC sent before it: nearly always the last
            i -= 1
        newest, newest_at = sent[i]
        first = sent[0][0]
        k, placed = newest, False
        if self._next is None:
            self._regain(newest, received_at - newest_at <= self._window_s)
            placed = self._next is not None
        elif first <= self._next <= newest:
            k, placed = self._next, True
            self._next += 1
        elif self._next < first:  # fell behind beyond the SYNCs kept
            self._lose()
        # else: a reading before its SYNC went out: an extra TPDO, not counted
        if not placed:
            self.unplaced += 1
            late = True
        else:
            late = received_at - sent[k - first][1] > self._window_s
            self._late_in_a_row = self._late_in_a_row + 1 if late else 0
            if self._late_in_a_row >= _LOST_AFTER:
                self._lose()
        if late:
            self.late += 1
        counts = self._input.unpack(bytes(msg.data))
        answers = (k if self.sample_after_output else k - 1) if placed else -2
        scale, offset = self.link.um_per_count, self.link.offset_um
        y_ums = tuple(c * scale + offset for c in counts)
        return TpdoReading(k, self.producer.counter_of(k), counts, y_ums, answers, late, placed)

    def _lose(self) -> None:
        self._next, self._in_time, self._late_in_a_row = None, [], 0

    def _regain(self, newest: int, in_window: bool) -> None:
        """A reading while the count is lost, inside the window after SYNC ``newest`` or not."""
        if not in_window or (self._in_time and newest == self._in_time[-1]):  # late, or a backlog
            self._in_time = []
            return
        if self._in_time and newest != self._in_time[-1] + 1:
            self._in_time = []
        self._in_time.append(newest)
        if len(self._in_time) >= _REGAIN_AFTER:
            self._next, self._in_time = newest + 1, []


#: The output of each cycle of the sampling-order test, as multiples of the step: the step
#: is applied at SYNC ``_STEP_AT`` (0-based), after readings at rest that show the noise.
STEP_TEST = (0,) * 8 + (1, 1, 0, 0)
_STEP_AT = 8


def sampling_order(counts: list[int], min_counts: int) -> bool:
    """From the input ``counts`` read at each SYNC of ``STEP_TEST``: whether the module
    samples after applying the new output, i.e. the reading at the step's SYNC already moved
    beyond the noise of the readings at rest (by any part of the step: the actuator and
    sensor take time to follow). ``StartupError`` when the step did not move the input by at
    least ``min_counts`` counts and well beyond that noise."""
    rest = counts[:_STEP_AT]
    noise = max(abs(b - a) for a, b in zip(rest, rest[1:]))
    base, at_step, after = rest[-1], counts[_STEP_AT], counts[_STEP_AT + 1]
    moved = after - base
    if abs(moved) < max(min_counts, 10 * (noise + 1)):
        raise StartupError(
            f"sampling-order test: the output step moved the input by {moved} counts only (at least "
            f"{max(min_counts, 10 * (noise + 1))} needed, the input at rest moves by up to {noise} counts per SYNC): "
            f"is the sensor wired to the input and the actuator to the output? A larger measure_step_v helps"
        )
    return abs(at_step - base) > 3 * noise + 3


def heartbeat_frame(link: Settings) -> can.Message:
    """The daemon's own heartbeat (operational) that the module's 0x1016 watches."""
    return _msg(nmt.HEARTBEAT_COB_ID + link.daemon_node_id, nmt.heartbeat(nmt.OPERATIONAL))


def _msg(cob: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=cob, data=data, is_extended_id=False)


def cycle_bits(link: Settings) -> int:
    """Worst-case bits of one cycle: SYNC (with its counter byte when 0x1019 is set), the
    setpoint RPDO (2 bytes per axis) and the reading TPDO (``piezolin.cia301.bits.frame_bits``)."""
    return (bits.frame_bits(1 if link.sync_counter else 0) + bits.frame_bits(2 * link.axes)
            + bits.frame_bits(link.input_bits // 8 * link.axes))

