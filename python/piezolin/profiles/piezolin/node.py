"""The simulated amplifier of the piezolin profile around one ``Plant`` per axis, transport-free:
``handle(msg, now)`` and ``poll(now)`` return the frames to send (``piezolin.sim.node.Node``);
``Faults``: what it can inject."""

from __future__ import annotations

import random
import time
from dataclasses import dataclass, field
from typing import Any

import can

from piezolin._native import ParameterError
from piezolin.cia301 import nmt
from piezolin.coupling import Coupling
from piezolin.profiles.piezolin import frames as proto
from piezolin.sim.plant import Plant

#: A node not looked at (handled or polled) for longer than this [s] was in a stall of its
#: process: its server looks at least every 0.25 ms (``piezolin.sim.socketcand.POLL_S``).
STALL_S = 0.001


@dataclass
class Faults:
    """Fault injection for the simulated amplifier. Times are seconds since the node started."""

    #: Fraction of outgoing frames silently dropped.
    drop_fraction: float = 0.0
    #: Fraction of outgoing displacement frames sent with a wrong length.
    corrupt_fraction: float = 0.0
    #: Heartbeats stop after this time.
    heartbeat_stop_s: float | None = None
    #: An EMCY is sent at this time.
    emcy_at_s: float | None = None
    #: Sensor dropouts: no displacement frames within these (start, end) windows.
    dropout: list[tuple[float, float]] = field(default_factory=list)
    #: Displacement frames held back and sent this many at once (as a USB adapter that hands
    #: over frames in batches); 1 sends each with its setpoint.
    batch: int = 1
    #: The displacement frames of setpoints ``first`` to ``last`` (counted from 1) held back and
    #: sent with the last one's, as from an adapter or amplifier process that stalled: the
    #: daemon finds a backlog of readings that long.
    stall_setpoints: tuple[int, int] | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("drop_fraction", "corrupt_fraction"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ParameterError(f"{name} must be between 0 and 1, got {v}")
        if isinstance(self.batch, bool) or not isinstance(self.batch, int) or self.batch < 1:
            raise ParameterError(f"batch must be an integer >= 1, got {self.batch!r}")
        for a, b in self.dropout:
            if not b > a:
                raise ParameterError(f"dropout window must have end > start, got ({a}, {b})")
        if self.stall_setpoints is not None and not 1 <= self.stall_setpoints[0] <= self.stall_setpoints[1]:
            raise ParameterError(f"stall_setpoints must be (first, last) with 1 <= first <= last, "
                                 f"got {self.stall_setpoints}")


class PlantNode:
    """The amplifier's side of the protocol around a ``Plant``: starts on NMT start, applies
    setpoints, answers each ``displacement_every``-th with a displacement frame, sends
    heartbeats every ``heartbeat_s``, a monitor frame (output voltage, status) every
    ``monitor_s`` while setpoints arrive and with each heartbeat, and EMCY (over-voltage,
    saturation, watchdog).

    The displacement frame answering setpoint k carries the reading taken when setpoint k
    arrived: the response to setpoint k−1, held until then (as a real sensor sampled on the
    setpoint's arrival would see it), and echoes its sequence number.

    ``tick_s``, the daemon's tick period if given, paces the setpoints: each takes effect no
    earlier than its predecessor plus the ticks between their sequence numbers. A plant
    process that fell behind (a stall on a loaded machine) then finds a backlog of setpoints
    and applies them one tick apart, as the daemon sent them, instead of holding each for the
    microseconds it takes to read the next one (which would answer every setpoint of the
    backlog with the voltage before it). The physics then runs up to a backlog ahead of the
    wall clock and waits for it. The first setpoint of such a backlog takes its slot too when
    that fell inside the stall (the node not looked at for more than ``STALL_S``): it came in
    at some time the process did not run, and applying it only when read would hold the
    voltage before it for the whole stall, an error the daemon did not make. Without
    ``tick_s`` setpoints take effect when they are read.

    ``plant`` a list: one plant per axis (up to ``proto.MAX_AXES``), driven by one setpoint
    frame and read in one displacement frame, both CAN FD with several plants (with one, once
    a setpoint came as CAN FD); with a
    ``coupling`` matrix ``K`` the sensors see each other's axes (sensor ``i`` reads
    ``Σ_j K[i, j]·z_j``, ``piezolin.coupling``). The monitor frame reports the first plant's
    voltage and every plant's status bits together; an EMCY names no axis, and goes out when
    a bit rises on the node, not again for a second plant while the first still has it."""

    def __init__(
        self,
        plant: Plant | list[Plant],
        node_id: int = proto.DEFAULT_NODE_ID,
        heartbeat_s: float = 0.1,
        displacement_every: int = 1,
        monitor_s: float = 0.01,
        faults: Faults | None = None,
        now: float | None = None,
        tick_s: float | None = None,
        coupling: Any = None,
    ) -> None:
        plants = list(plant) if isinstance(plant, (list, tuple)) else [plant]
        if not 1 <= len(plants) <= proto.MAX_AXES:
            raise ParameterError(f"the amplifier drives 1 to {proto.MAX_AXES} plants (one per axis), got {len(plants)}")
        #: The sensors' coupling matrix (None: each sensor reads its own plant only).
        self.coupling = None if coupling is None else Coupling(coupling)
        if self.coupling is not None and self.coupling.axes != len(plants):
            raise ParameterError(f"a coupling matrix of {self.coupling.axes} axes for {len(plants)} plants")
        if not heartbeat_s > 0:  # NaN too: it would silence the heartbeat
            raise ParameterError(f"heartbeat_s must be > 0, got {heartbeat_s}")
        if displacement_every < 1:
            raise ParameterError(f"displacement_every must be >= 1, got {displacement_every}")
        if not monitor_s > 0:
            raise ParameterError(f"monitor_s must be > 0, got {monitor_s}")
        if tick_s is not None and not 0 < tick_s <= 1.0:
            raise ParameterError(f"tick_s must be in (0, 1] s, got {tick_s}")
        self.tick_s = tick_s
        self._setpoint_seq: int | None = None
        self._setpoint_at = 0.0
        self.plants = plants
        #: The first axis's plant (the monitor's voltage).
        self.plant = plants[0]
        self._natives = [p.native for p in plants]
        self.codec = proto.Codec(node_id, len(plants), fd=len(plants) > 1)
        self.rx = proto.Receiver(self.codec)
        self.heartbeat_s = heartbeat_s
        self.displacement_every = displacement_every
        self.monitor_s = monitor_s
        self.faults = faults or Faults()
        self._rng = random.Random(self.faults.seed)
        t = time.monotonic() if now is None else now
        self.t0 = t
        self._t_last = t
        self._looked_at = t  # wall-clock time of the last handle or poll [s]
        self._unseen_since: float | None = None  # start of the stall whose backlog is being read
        self._next_heartbeat = t
        self._next_monitor = t
        self.state = nmt.PRE_OPERATIONAL
        self._last_status = 0
        self._emcy_sent = False
        self.setpoints = 0
        self._held: list[proto.Frame] = []  # displacement frames waiting for their batch (``Faults.batch``)
        #: The DAC code of the last setpoint applied (0 before any).
        self.last_code = 0

    @property
    def node_id(self) -> int:
        return self.codec.node_id

    def describe(self) -> str:
        """Where the node was left: its NMT state and what it last applied."""
        return f"NMT state 0x{self.state:02X}, last setpoint code {self.last_code}, {self.setpoints} setpoints"

    def _advance(self, now: float) -> None:
        dt = now - self._t_last
        if dt > 0:
            for n in self._natives:
                n.advance(dt)
            self._t_last = now

    def handle(self, msg: can.Message, now: float) -> list[can.Message]:
        """Frames to send in answer to ``msg`` received at ``now`` (monotonic seconds)."""
        self._look(now)
        frame = self.rx.accept(msg)
        out: list[proto.Frame] = []
        if isinstance(frame, proto.Nmt) and frame.node in (0, self.codec.node_id):
            self._advance(now)
            if frame.command == nmt.START:
                for n in self._natives:
                    n.enable(True)
                self.state = nmt.OPERATIONAL
                self.rx.reset_sequence()
                self._setpoint_seq = None
            elif frame.command == nmt.STOP:
                for n in self._natives:
                    n.enable(False)
                self.state = nmt.STOPPED
            out.append(proto.Heartbeat(self.state))
        elif isinstance(frame, proto.Setpoint) and self.state == nmt.OPERATIONAL:
            self.codec.fd = self.codec.fd or msg.is_fd  # answered as addressed (one axis: either)
            now = self._takes_effect(frame.seq, now)
            self._advance(now)
            out += self._status_emcy()  # e.g. the watchdog that tripped while it waited for this one
            for n, code in zip(self._natives, frame.codes):
                n.set_code(code)
            self.last_code = frame.codes[0]
            z_um = [n.advance(0.0) for n in self._natives]
            sensed = z_um if self.coupling is None else self.coupling.matrix @ z_um
            self.setpoints += 1
            if self.setpoints % self.displacement_every == 0 and not self._in_dropout(now):
                self._held.append(proto.Displacement(tuple(round(y * 1000.0) for y in sensed), frame.seq))
                if len(self._held) >= self.faults.batch and not self._stalled():
                    out += self._held
                    self._held = []
            if now >= self._next_monitor:
                self._next_monitor = max(self._next_monitor + self.monitor_s, now)
                out.append(self._monitor())
        return self._emit(out, now)

    def _takes_effect(self, seq: int, now: float) -> float:
        """When the setpoint tagged ``seq`` read at ``now`` takes effect (see ``tick_s``)."""
        if self.tick_s is not None and self._setpoint_seq is not None:
            ticks = (seq - self._setpoint_seq) % proto.SEQ_MODULUS
            slot = self._setpoint_at + ticks * self.tick_s
            if self._unseen_since is not None and self._unseen_since <= slot < now:
                # Its slot fell in a stall (the process did not run): it came in at some time
                # the node could not see, and takes its slot, as it would have on time.
                now = max(slot, self._t_last)
            else:
                self._unseen_since = None  # the backlog (if any) is over
                now = max(now, slot)
        self._setpoint_seq, self._setpoint_at = seq, now
        return now

    def _look(self, now: float) -> None:
        """Notes a handle or poll at ``now``; one more than ``STALL_S`` after the last opens a
        stall, whose backlog the setpoints read until the next poll belong to."""
        if now - self._looked_at > STALL_S:
            self._unseen_since = self._looked_at
        self._looked_at = max(self._looked_at, now)

    def poll(self, now: float) -> list[can.Message]:
        """Frames due at ``now``: heartbeats, monitor, EMCY on a status change or injection."""
        self._looked_at = max(self._looked_at, now)
        self._unseen_since = None  # the server polls after each read: a backlog is read whole
        self._advance(now)
        out: list[proto.Frame] = []
        t = now - self.t0
        if now >= self._next_heartbeat:
            self._next_heartbeat = max(self._next_heartbeat + self.heartbeat_s, now)
            hb_stopped = self.faults.heartbeat_stop_s is not None and t >= self.faults.heartbeat_stop_s
            if not hb_stopped:
                out.append(proto.Heartbeat(self.state))
            out.append(self._monitor())
        out += self._status_emcy()
        if self.faults.emcy_at_s is not None and t >= self.faults.emcy_at_s and not self._emcy_sent:
            self._emcy_sent = True
            out.append(proto.Emcy(proto.EMCY_INJECTED, 0x81))
        return self._emit(out, now)

    def _status_emcy(self) -> list[proto.Frame]:
        """An EMCY for each status bit (over-voltage, saturation, watchdog) set since the last look."""
        status = self._status_bits()
        rising = status & ~self._last_status
        self._last_status = status
        return [proto.Emcy(code, 0x05) for bit, code in (
            (proto.STATUS_OVERVOLTAGE, proto.EMCY_OVERVOLTAGE),
            (proto.STATUS_SATURATED, proto.EMCY_SATURATION),
            (proto.STATUS_WATCHDOG, proto.EMCY_WATCHDOG),
        ) if rising & bit]

    def _monitor(self) -> proto.Monitor:
        n = self._natives[0]
        return proto.Monitor(n.code(n.voltage_v), self._status_bits())

    def _status_bits(self) -> int:
        """Every plant's status bits together."""
        status = 0
        for n in self._natives:
            status |= n.status_bits
        return status

    def _stalled(self) -> bool:
        """Whether the displacement frames are held back (``Faults.stall_setpoints``)."""
        st = self.faults.stall_setpoints
        return st is not None and st[0] <= self.setpoints < st[1]

    def _in_dropout(self, now: float) -> bool:
        t = now - self.t0
        return any(a <= t < b for a, b in self.faults.dropout)

    def _emit(self, frames: list[proto.Frame], now: float) -> list[can.Message]:
        msgs = []
        for f in frames:
            if self.faults.drop_fraction and self._rng.random() < self.faults.drop_fraction:
                continue
            m = self.codec.encode(f)
            if (
                isinstance(f, proto.Displacement)
                and self.faults.corrupt_fraction
                and self._rng.random() < self.faults.corrupt_fraction
            ):
                m.data = m.data[:-2]
                m.dlc = len(m.data)
            m.timestamp = now
            msgs.append(m)
        return msgs
