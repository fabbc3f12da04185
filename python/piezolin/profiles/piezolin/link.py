"""The daemon's link of the piezolin profile: the setpoint frame per tick, displacement readings
placed by the sequence number they echo, the amplifier's heartbeats and EMCYs.

The amplifier samples its sensor when a setpoint arrives, so the reading tagged with the
sequence number of setpoint k answers the voltage of the setpoint sent before k: the tick
before it, unless ticks were skipped in between. ``SentTicks`` keeps, for each sequence number,
the tick sent with it and the tick sent before it.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import can

from piezolin._native import Tick
from piezolin.cia301 import nmt
from piezolin.link import Emergency, Event, Heartbeat, Link, LinkStats, StartupError, filter_at_source
from piezolin.profiles.piezolin import frames
from piezolin.readings import Readings, at_range_end, reading


class SentTicks:
    """The ticks whose setpoints were sent, by their sequence number (tick index mod 2¹⁶),
    each with the tick sent before it.

    A reading's tick is known only while its setpoint is among the last ``HISTORY`` ticks
    (half the sequence space): a sequence number never sent, or one whose setpoint is older,
    answers no tick the daemon can name (``answered`` gives None). A reading delayed by more
    than a whole sequence cycle (6.5 s at 10 kHz) cannot be told from a fresh one."""

    #: Ticks back from the latest setpoint within which a reading's tick is known.
    HISTORY = frames.SEQ_MODULUS // 2

    def __init__(self) -> None:
        self._tick = [-1] * frames.SEQ_MODULUS
        self._before = [-1] * frames.SEQ_MODULUS
        self._last = -1

    def sent(self, index: int) -> None:
        seq = index % frames.SEQ_MODULUS
        self._tick[seq] = index
        self._before[seq] = self._last
        self._last = index

    def answered(self, seq: int) -> int | None:
        """The tick whose voltage the reading tagged ``seq`` answers (−1: the voltage before
        the first setpoint), or None if that cannot be known."""
        seq %= frames.SEQ_MODULUS
        k = self._tick[seq]
        if k < 0 or self._last - k >= self.HISTORY:
            return None
        return self._before[seq]


@dataclass
class PiezolinStats(LinkStats):
    #: Frames rejected by the codec, by reason.
    frame_errors: dict[str, int] = field(default_factory=dict)
    #: Gaps in the amplifier's sequence numbers (lost frames or skipped ticks).
    frames_lost: int = 0

    def summary(self) -> str:
        return (f"frame errors {sum(self.frame_errors.values())}, frames lost {self.frames_lost}, "
                f"frames of other ids {self.frames_ignored}")


class PiezolinLink(Link):
    """Frames to and from one amplifier node over ``bus``. ``rx`` decodes what arrives (and
    counts what it rejects and what was lost). Only the frames the daemon listens to are
    taken: given to the bus as filters where it filters at the source, dropped here before any
    decoding elsewhere."""

    def __init__(self, bus: can.BusABC, node_id: int, startup_timeout_s: float,
                 logger: can.Listener | None = None, axes: int = 1, fd: bool = False) -> None:
        super().__init__(bus, logger)
        self.codec = frames.Codec(node_id, axes, fd)
        self.rx = frames.Receiver(self.codec)
        self.sent = SentTicks()
        self.node_id = node_id
        self.startup_timeout_s = startup_timeout_s
        c = self.codec
        #: The ids the daemon reads (the monitor's is decoded and counted).
        self.listened_ids = frozenset((c.displacement_id, c.heartbeat_id, c.emcy_id, c.monitor_id))
        self.ignored = 0
        #: The setpoint frame, sent with its data rewritten in place each tick.
        self._setpoint = c.message(c.setpoint_id, bytearray(c.setpoint_bytes))
        filter_at_source(bus, sorted(self.listened_ids))

    def start(self, stop_requested: Callable[[], bool]) -> bool:
        """NMT start, then the operational heartbeat awaited for ``startup_timeout_s``."""
        try:
            self.send_nmt(nmt.START, self.node_id)
        except (can.CanError, OSError) as e:
            raise StartupError(f"bus send failed: {e}") from e
        end = time.monotonic() + self.startup_timeout_s
        while not stop_requested():
            if time.monotonic() >= end:
                raise StartupError(f"no operational heartbeat from node 0x{self.node_id:02X} within "
                                   f"{self.startup_timeout_s:g} s")
            m = self.recv(0.05)
            if m is None:
                continue
            f = self.rx.accept(m)
            if isinstance(f, frames.Heartbeat) and f.state == nmt.OPERATIONAL:
                return True
        return False

    def send_setpoint(self, tick: Tick) -> None:
        """Tick ``tick.index``'s DAC codes, every axis's in one frame."""
        msg = self._setpoint
        c = self.codec
        if self.logger is not None:  # a log may keep the message to write it later
            msg = c.message(c.setpoint_id, bytearray(c.setpoint_bytes))
        seq = tick.index % frames.SEQ_MODULUS
        if c.axes == 1:
            c.pack_setpoint_into(msg.data, 0, tick.code, seq)
        else:
            first, *more = tick.codes
            c.pack_setpoint_into(msg.data, 0, first, seq, *more)
        self.send(msg)
        self.sent.sent(tick.index)

    def drain(self, budget_s: float) -> tuple[list[Readings], list[Event]]:
        """As ``Link.drain``; with several axes each displacement frame is a tuple of one
        reading per axis."""
        readings: list[Readings] = []
        events: list[Event] = []
        end = time.perf_counter() + budget_s
        listened = self.listened_ids
        displacement_id = self.codec.displacement_id
        one_axis = self.codec.axes == 1
        top = frames.DISPLACEMENT_BITS
        while True:
            m = self.recv(0.0)
            if m is None:
                break
            if m.arbitration_id not in listened or m.is_extended_id:
                self.ignored += 1
            elif m.arbitration_id == displacement_id:  # the tick's reading, without a frame object
                d = self.rx.displacement(m)
                if d is not None:
                    tick = self.sent.answered(d[1])
                    if one_axis:
                        nm = d[0]
                        readings.append(reading(nm / 1000.0, tick, out_of_range=at_range_end(nm, top)))
                    else:
                        readings.append(tuple(reading(nm / 1000.0, tick, out_of_range=at_range_end(nm, top))
                                              for nm in (d[0], *d[2:])))
            else:
                f = self.rx.accept(m)
                if isinstance(f, frames.Heartbeat):
                    events.append(Heartbeat(f.state))
                elif isinstance(f, frames.Emcy):
                    events.append(Emergency(f.error_code, f.register, f.data))
            if time.perf_counter() >= end:
                break
        return readings, events

    def stop_node(self) -> None:
        if self.started:
            self.send_quiet(self.codec.encode(frames.Nmt(nmt.STOP, self.node_id)), "NMT stop")

    def stats(self) -> PiezolinStats:
        return PiezolinStats(frames_ignored=self.ignored, frame_errors=dict(self.rx.errors), frames_lost=self.rx.lost)
