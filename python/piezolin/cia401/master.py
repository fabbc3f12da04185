"""The daemon's side of the CiA 401 link: start-up over NMT/SDO with ``canopen``, the
per-cycle codec on raw frames, and the bus budget.

Start-up (``start``): NMT pre-operational; with ``Link.configure`` the SDO writes of
``configuration`` (RPDO/TPDO mapping and transmission type 1, 0x6423 TRUE, 0x1006/0x1007/0x1019
SYNC, 0x1017 producer and 0x1016 consumer heartbeat, 0x1029, 0x6443/0x6444 fail-safe at 0 V);
then a read-back check that the module will do what the cycle needs (so a module left at its
factory defaults fails here with a clear message when ``configure`` is off); NMT start; wait
for the operational heartbeat. Every SDO abort or silence is one ``StartupError`` naming the
object (``index:sub``) and the abort code's meaning.

The cycle (``CycleCodec``), per tick: the setpoint RPDO, then SYNC k (with the counter byte
when 0x1019 is set). The module applies that RPDO at SYNC k (it was received after SYNC k−1)
and samples its inputs at SYNC k, so the TPDO after SYNC k is tagged with k; it answers the
setpoint of tick k − 1 when the module samples before applying the new output (the default),
of tick k when after. The cycle's hot path is raw python-can frames; ``canopen``'s notifier is
for start-up only (docs/design.md §8).
"""

from __future__ import annotations

import math
import struct
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import can
import canopen
from canopen.objectdictionary import ObjectDictionary

from piezolin.cia401 import analog, nmt, od, pdo, sdo, sync


class StartupError(RuntimeError):
    """The module could not be brought up (exit 3 in the daemon); nothing was sent to the output."""


class BudgetError(ValueError):
    """The cycle does not fit on the bus at the requested rate."""


@dataclass(frozen=True)
class Link:
    """The CiA 401 link's settings (the ``[device]`` table), CiA 401 defaults: RPDO2
    (0x300 + N) → 0x6411:1, TPDO2 (0x280 + N) → 0x6401:1, ±10 V = ±32767 left-justified."""

    node_id: int = 0x20
    #: The daemon's own node id: the module watches its heartbeat (0x1016).
    daemon_node_id: int = 0x01
    rate_hz: float = 1000.0
    configure: bool = True
    rpdo: int = 2
    rpdo_cob_id: int | None = None
    tpdo: int = 2
    tpdo_cob_id: int | None = None
    output_channel: int = 1
    output: analog.Scaling = field(default_factory=analog.Scaling)
    input_channel: int = 1
    #: 16 → 0x6401 (INTEGER16), 32 → 0x6402 (INTEGER32).
    input_bits: int = 16
    #: The sensor channel's scale [µm per count]; the default is the simulated module's
    #: (±163.8 µm on ±32767).
    um_per_count: float = 0.005
    offset_um: float = 0.0
    #: 0x1019: 0 = SYNC without counter, else 2..240.
    sync_counter: int = 240
    #: 0x1007 [µs]; None: half the cycle period.
    sync_window_us: int | None = None
    heartbeat_ms: int = 100
    consumer_heartbeat_ms: int = 300
    #: 0x1029:1 on a communication error: 0 pre-operational, 1 no change, 2 stopped.
    error_behaviour: int = od.ERROR_TO_PRE_OPERATIONAL
    #: Whether the module samples its inputs after applying the new output at a SYNC.
    sample_after_output: bool = False
    #: Measure ``sample_after_output`` at start instead (``measure_sampling``): a step of
    #: ``measure_step_v`` [V at the module's output] and back, before the first tick.
    measure_sampling: bool = False
    measure_step_v: float = 1.0
    startup_timeout_s: float = 2.0

    def __post_init__(self) -> None:
        for name in ("node_id", "daemon_node_id"):
            v = getattr(self, name)
            if not 1 <= v <= 0x7F:
                raise ValueError(f"{name} must be 1..127, got {v}")
        if self.node_id == self.daemon_node_id:
            raise ValueError(f"node_id and daemon_node_id must differ, both are 0x{self.node_id:02X}")
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"rate_hz must be > 0, got {self.rate_hz}")
        for name in ("rpdo", "tpdo"):
            if not 1 <= getattr(self, name) <= 512:
                raise ValueError(f"{name} (the PDO number) must be 1..512, got {getattr(self, name)}")
        for name in ("rpdo_cob_id", "tpdo_cob_id"):
            v = getattr(self, name)
            if v is not None and not 0x001 <= v <= 0x7FF:
                raise ValueError(f"{name} must be an 11-bit id 0x001..0x7FF, got 0x{v:X}")
        for name in ("output_channel", "input_channel"):
            v = getattr(self, name)
            if not 1 <= v <= 0xFE:
                raise ValueError(f"{name} must be 1..254, got {v}")
        if self.input_bits not in (16, 32):
            raise ValueError(f"input_bits must be 16 (0x6401) or 32 (0x6402), got {self.input_bits}")
        if not (math.isfinite(self.um_per_count) and self.um_per_count != 0):
            raise ValueError(f"um_per_count must be finite and non-zero, got {self.um_per_count}")
        sync.check_overflow(self.sync_counter)
        if self.sync_window_us is not None and not 0 < self.sync_window_us <= self.period_us:
            raise ValueError(f"sync_window_us must be 1..{self.period_us} (the period), got {self.sync_window_us}")
        for name in ("heartbeat_ms", "consumer_heartbeat_ms"):
            v = getattr(self, name)
            if not 1 <= v <= 0xFFFF:
                raise ValueError(f"{name} must be 1..65535 ms, got {v}")
        if self.error_behaviour not in (0, 1, 2):
            raise ValueError(f"error_behaviour must be 0, 1 or 2, got {self.error_behaviour}")
        if not (math.isfinite(self.measure_step_v) and 0 < abs(self.measure_step_v) <= self.output.full_scale_v):
            raise ValueError(
                f"measure_step_v must be non-zero and within ±{self.output.full_scale_v:g} V, got {self.measure_step_v}"
            )
        if not self.startup_timeout_s > 0:
            raise ValueError(f"startup_timeout_s must be > 0, got {self.startup_timeout_s}")

    @classmethod
    def from_table(cls, table: dict[str, Any], rate_hz: float, daemon_node_id: int) -> Link:
        """From a ``[device]`` table (``profile`` and ``eds`` are the caller's)::

            node_id = 0x20, configure = true, sync_counter = 240, heartbeat_ms = 100, …
            rpdo = 2, rpdo_cob_id = 0x320, tpdo = 2, tpdo_cob_id = 0x2A0      # optional
            output = { channel = 1, full_scale_v = 10.0, full_scale_count = 32767, bits = 16, left_justified = true }
            input  = { channel = 1, bits = 16, um_per_count = 0.005, offset_um = 0.0 }

        ``ValueError`` naming an unknown key or a bad value."""
        t = dict(table)
        t.pop("profile", None)
        t.pop("eds", None)
        out, inp = dict(t.pop("output", {})), dict(t.pop("input", {}))
        for name, sub, allowed in (
            ("output", out, _OUTPUT_KEYS),
            ("input", inp, _INPUT_KEYS),
            ("", t, _LINK_KEYS),
        ):
            unknown = set(sub) - allowed
            if unknown:
                where = f"[device] {name}" if name else "[device]"
                raise ValueError(f"{where}: unknown key(s) {', '.join(sorted(unknown))}")
        kw: dict[str, Any] = dict(t, rate_hz=rate_hz, daemon_node_id=daemon_node_id)
        if "channel" in out:
            kw["output_channel"] = out.pop("channel")
        kw["output"] = analog.Scaling(**out)
        names = {"channel": "input_channel", "bits": "input_bits", "um_per_count": "um_per_count", "offset_um": "offset_um"}
        kw.update({names[key]: value for key, value in inp.items()})
        return cls(**kw)

    @property
    def period_us(self) -> int:
        return round(1e6 / self.rate_hz)

    @property
    def window_us(self) -> int:
        return self.sync_window_us if self.sync_window_us is not None else self.period_us // 2

    @property
    def rpdo_id(self) -> int:
        return self.rpdo_cob_id if self.rpdo_cob_id is not None else pdo.Pdo.rpdo(self.rpdo).default_cob_id(self.node_id)

    @property
    def tpdo_id(self) -> int:
        return self.tpdo_cob_id if self.tpdo_cob_id is not None else pdo.Pdo.tpdo(self.tpdo).default_cob_id(self.node_id)

    @property
    def output_entry(self) -> pdo.Entry:
        return pdo.Entry(od.AO16, self.output_channel, 16)

    @property
    def input_entry(self) -> pdo.Entry:
        return pdo.Entry(od.AI16 if self.input_bits == 16 else od.AI32, self.input_channel, self.input_bits)


_OUTPUT_KEYS = {"channel", "full_scale_v", "full_scale_count", "bits", "left_justified"}
_INPUT_KEYS = {"channel", "bits", "um_per_count", "offset_um"}
_LINK_KEYS = {
    "node_id", "configure", "rpdo", "rpdo_cob_id", "tpdo", "tpdo_cob_id", "sync_counter", "sync_window_us",
    "heartbeat_ms", "consumer_heartbeat_ms", "error_behaviour", "sample_after_output", "measure_sampling",
    "measure_step_v", "startup_timeout_s",
}


# -- start-up ---------------------------------------------------------------------------------


def configuration(link: Link) -> list[tuple[int, int, int]]:
    """The SDO writes of a start-up with ``configure``, in order, as ``(index, sub, value)``.
    PDOs are disabled (COB-ID bit 31) while their mapping changes; 0x1019 is written while
    0x1006 is 0."""
    r, t = pdo.Pdo.rpdo(link.rpdo), pdo.Pdo.tpdo(link.tpdo)
    writes: list[tuple[int, int, int]] = []
    for p, cob, entry in ((r, link.rpdo_id, link.output_entry), (t, link.tpdo_id, link.input_entry)):
        writes += [
            (p.comm, 1, cob | pdo.COB_ID_DISABLED),
            (p.comm, 2, 1),
            (p.mapping, 0, 0),
            (p.mapping, 1, entry.encode()),
            (p.mapping, 0, 1),
            (p.comm, 1, cob),
        ]
    ch = link.output_channel
    writes += [
        (od.AI_INTERRUPT_ENABLE, 0, 1),
        (od.CYCLE_PERIOD, 0, 0),
        (od.SYNC_OVERFLOW, 0, link.sync_counter),
        (od.CYCLE_PERIOD, 0, link.period_us),
        (od.SYNC_WINDOW, 0, link.window_us),
        (od.PRODUCER_HEARTBEAT, 0, link.heartbeat_ms),
        (od.CONSUMER_HEARTBEAT, 1, nmt.consumer_entry(link.daemon_node_id, link.consumer_heartbeat_ms)),
        (od.ERROR_BEHAVIOUR, 1, link.error_behaviour),
        (od.AO_ERROR_MODE, ch, 1),
        (od.AO_ERROR_VALUE, ch, link.output.count(0.0)),
    ]
    return writes


def required_objects(link: Link) -> list[tuple[int, int]]:
    """Objects the EDS must have for this link."""
    channels = {(link.output_entry.index, link.output_channel), (link.input_entry.index, link.input_channel)}
    return sorted({(i, s) for i, s, _ in configuration(link)} | channels)


def load_od(link: Link, eds: str | None) -> ObjectDictionary:
    """The module's dictionary from ``eds`` (None: the simulated module's), checked for every
    object the link uses; ``StartupError`` naming the missing one."""
    try:
        dictionary = od.load(eds, link.node_id)
        for index, sub in required_objects(link):
            od.variable(dictionary, index, sub)
    except od.OdError as e:
        raise StartupError(str(e)) from e
    return dictionary


class _Sdo:
    """SDO access naming the object in every error."""

    def __init__(self, node: canopen.RemoteNode) -> None:
        self.node = node

    def _describe(self, index: int, sub: int) -> str:
        try:
            what = od.variable(self.node.object_dictionary, index, sub).qualname
        except od.OdError:
            what = "not in the EDS"
        return f"{od.name(index, sub)} ({what}) of node 0x{self.node.id:02X}"

    def write(self, index: int, sub: int, value: int) -> None:
        try:
            var = od.variable(self.node.object_dictionary, index, sub)
            self.node.sdo.download(index, sub, var.encode_raw(value))
        except od.OdError as e:
            raise StartupError(f"cannot write {od.name(index, sub)}: {e}") from e
        except canopen.SdoAbortedError as e:
            raise StartupError(f"SDO write of {self._describe(index, sub)} = 0x{value:X} aborted: {sdo.meaning(e.code)}") from e
        except canopen.SdoCommunicationError as e:
            raise StartupError(f"SDO write of {self._describe(index, sub)}: no valid answer ({e}); is the node on the bus?") from e

    def read(self, index: int, sub: int) -> int:
        try:
            var = od.variable(self.node.object_dictionary, index, sub)
            value = var.decode_raw(self.node.sdo.upload(index, sub))
        except od.OdError as e:
            raise StartupError(f"cannot read {od.name(index, sub)}: {e}") from e
        except canopen.SdoAbortedError as e:
            raise StartupError(f"SDO read of {self._describe(index, sub)} aborted: {sdo.meaning(e.code)}") from e
        except canopen.SdoCommunicationError as e:
            raise StartupError(f"SDO read of {self._describe(index, sub)}: no valid answer ({e}); is the node on the bus?") from e
        return int(value) if isinstance(value, (int, bool)) else 0


def check_ready(access: _Sdo, link: Link) -> None:
    """``StartupError`` listing every setting of the module the cycle depends on that is not
    as the link needs it (read back over SDO)."""
    wrong: list[str] = []

    def expect(index: int, sub: int, what: str, ok: bool, got: str, want: str) -> None:
        if not ok:
            wrong.append(f"{what} {od.name(index, sub)} is {got}, expected {want}")

    pdos = ((pdo.Pdo.rpdo(link.rpdo), link.rpdo_id, link.output_entry), (pdo.Pdo.tpdo(link.tpdo), link.tpdo_id, link.input_entry))
    for p, cob, entry in pdos:
        got = access.read(p.comm, 1)
        expect(p.comm, 1, f"{p.label} COB-ID", got == cob, f"0x{got:08X}", f"0x{cob:03X} (enabled)")
        tt = access.read(p.comm, 2)
        ok = pdo.is_synchronous(tt) if p.receive else tt == 1
        kind = "synchronous" if pdo.is_synchronous(tt) else "event-driven"
        expect(p.comm, 2, f"{p.label} transmission type", ok, f"{tt} ({kind})", "1 (synchronous, every SYNC)")
        n = access.read(p.mapping, 0)
        mapped = [pdo.Entry.decode(access.read(p.mapping, s)) for s in range(1, n + 1)]
        expect(p.mapping, 0, f"{p.label} mapping", mapped == [entry], ", ".join(map(str, mapped)) or "empty", str(entry))
    got = access.read(od.SYNC_OVERFLOW, 0)
    expect(od.SYNC_OVERFLOW, 0, "SYNC counter overflow", got == link.sync_counter, str(got), str(link.sync_counter))
    got = access.read(od.PRODUCER_HEARTBEAT, 0)
    expect(od.PRODUCER_HEARTBEAT, 0, "producer heartbeat time", got != 0, "0 (no heartbeat)", "a heartbeat period [ms]")
    if wrong:
        hint = "set configure = true or configure the module" if not link.configure else "the module did not keep its configuration"
        raise StartupError(f"node 0x{link.node_id:02X} is not set up for the synchronous cycle: " + "; ".join(wrong) + f" ({hint})")


def receive_failure(network: canopen.Network) -> BaseException | None:
    """The error that stopped ``network``'s notifier from receiving, if one did."""
    notifier = network.notifier
    return None if notifier is None else notifier.exception


def start(network: canopen.Network, link: Link, dictionary: ObjectDictionary) -> list[tuple[int, int, int]]:
    """Brings the module up (see the module doc); the SDO writes made. ``network`` is
    connected (``Network(bus).connect()``)."""
    node = canopen.RemoteNode(link.node_id, dictionary)
    network.add_node(node)
    operational = threading.Event()

    def on_heartbeat(can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) == 1 and data[0] == nmt.OPERATIONAL:
            operational.set()

    access = _Sdo(node)
    try:
        network.send_message(nmt.COB_ID, nmt.command(nmt.ENTER_PRE_OPERATIONAL, link.node_id))
        writes = configuration(link) if link.configure else []
        for index, sub, value in writes:
            access.write(index, sub, value)
        check_ready(access, link)
        network.subscribe(nmt.HEARTBEAT_COB_ID + link.node_id, on_heartbeat)
        try:
            network.send_message(nmt.COB_ID, nmt.command(nmt.START, link.node_id))
            deadline = time.monotonic() + link.startup_timeout_s
            while not operational.wait(min(0.05, max(0.0, deadline - time.monotonic()))):
                if receive_failure(network) is not None or time.monotonic() >= deadline:
                    raise StartupError(
                        f"no operational heartbeat from node 0x{link.node_id:02X} within {link.startup_timeout_s:g} s after NMT start"
                    )
        finally:
            network.unsubscribe(nmt.HEARTBEAT_COB_ID + link.node_id, on_heartbeat)
    except Exception as e:
        failed = receive_failure(network)
        if failed is not None:  # the cause, whichever step noticed it (an SDO or the heartbeat unanswered, a send)
            raise StartupError(f"bus receive failed during start-up: {type(failed).__name__}: {failed}") from failed
        if isinstance(e, (can.CanError, OSError)):  # an interface may raise the socket's own error (socketcand)
            raise StartupError(f"bus send failed during start-up: {e}") from e
        raise
    finally:
        del network[link.node_id]
    return writes


# -- the cycle --------------------------------------------------------------------------------


@dataclass(frozen=True)
class Reading:
    """A TPDO's input, tagged with the SYNC that sampled it."""

    #: Index of the sampling SYNC among those sent (0, 1, …) and its counter byte.
    sync_index: int
    sync_counter: int | None
    count: int
    y_um: float
    #: The tick (= SYNC index) whose setpoint this reading answers (−1: the output before
    #: the first SYNC; meaningless when not ``placed``).
    answers: int
    #: Sent later than the synchronous window after its SYNC.
    late: bool
    #: Whether the SYNC that sampled it is known (``sync_index`` is otherwise the newest
    #: SYNC sent before it).
    placed: bool = True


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

    def __init__(self, link: Link) -> None:
        self.link = link
        self.producer = sync.Producer(link.sync_counter)
        self._input = struct.Struct("<h" if link.input_bits == 16 else "<i")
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

    def setpoint(self, u_v: float) -> can.Message:
        """The RPDO commanding ``u_v`` [V] on the output channel."""
        return _msg(self.link.rpdo_id, struct.pack("<h", self.link.output.count(u_v)))

    def sync_frame(self, now: float) -> can.Message:
        """The next SYNC (after the tick's setpoint), sent at ``now``."""
        k, data = self.producer.next()
        self._sent.append((k, now))
        return _msg(sync.COB_ID, data)

    def is_reading(self, msg: can.Message) -> bool:
        return msg.arbitration_id == self.link.tpdo_id and not msg.is_extended_id

    def reading(self, msg: can.Message, received_at: float) -> Reading | None:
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
        (count,) = self._input.unpack(bytes(msg.data))
        answers = (k if self.sample_after_output else k - 1) if placed else -2
        y_um = count * self.link.um_per_count + self.link.offset_um
        return Reading(k, self.producer.counter_of(k), count, y_um, answers, late, placed)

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


def heartbeat_frame(link: Link) -> can.Message:
    """The daemon's own heartbeat (operational) that the module's 0x1016 watches."""
    return _msg(nmt.HEARTBEAT_COB_ID + link.daemon_node_id, nmt.heartbeat(nmt.OPERATIONAL))


def _msg(cob: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=cob, data=data, is_extended_id=False)


# -- bus budget -------------------------------------------------------------------------------


def frame_bits(data_bytes: int) -> int:
    """Worst-case bits of a classic 11-bit data frame with ``data_bytes`` of payload: 47 + 8·n
    plus the stuff bits of the 34 + 8·n stuffed bits (one per 4 after the first)."""
    if not 0 <= data_bytes <= 8:
        raise ValueError(f"a classic frame carries 0..8 bytes, got {data_bytes}")
    return 47 + 8 * data_bytes + (34 + 8 * data_bytes - 1) // 4


def cycle_bits(link: Link) -> int:
    """SYNC + setpoint RPDO + reading TPDO of one cycle, worst case."""
    return frame_bits(1 if link.sync_counter else 0) + frame_bits(2) + frame_bits(link.input_bits // 8)


def bus_load(link: Link, bitrate: int) -> float:
    """The fraction of a ``bitrate`` bus the cycle takes at ``link.rate_hz``."""
    return link.rate_hz * cycle_bits(link) / bitrate


def check_budget(link: Link, bitrate: int, max_load: float = 0.4) -> float:
    """The cycle's bus load; ``BudgetError`` naming it when over ``max_load``."""
    if not bitrate > 0:
        raise BudgetError(f"bitrate must be > 0, got {bitrate}")
    load = bus_load(link, bitrate)
    if load > max_load:
        top = max_load * bitrate / cycle_bits(link)
        raise BudgetError(
            f"{link.rate_hz:g} Hz needs {load:.0%} of the {bitrate} bit/s bus (SYNC + RPDO + TPDO = "
            f"{cycle_bits(link)} bits per cycle with stuffing), over the {max_load:.0%} limit: at most {top:.0f} Hz"
        )
    return load
