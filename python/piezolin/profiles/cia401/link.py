"""The daemon's link of the cia401 profile to a CiA 401 analog I/O module (docs/design.md §8).

``start``: the module brought up with ``canopen`` (``startup.start``: NMT, the SDO configuration,
the read-back check, NMT start, the operational heartbeat), the daemon's own heartbeat started
first, on a thread of its own (off the tick path), every third of the module's consumer time.
After start-up only the notifier of ``canopen`` is stopped: the bus stays the daemon's, and the
cycle is raw python-can frames.

Per tick (``send_setpoint``): the setpoint RPDO (the module's output volts: each axis's actuator
voltage / the amplifier's gain), then SYNC with its counter. ``drain`` tags each TPDO with the SYNC that
sampled it (``CycleCodec``) and so with the tick whose voltage it answers, exactly, skipped
ticks included; a TPDO after its synchronous window, or while the count is lost, answers a tick
that cannot be known (``piezolin.readings``). Arrival times are the bus's receive timestamps
(python-can's interfaces stamp frames with the wall clock, ``time.time()``), and so is the
SYNC's send time.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import can
import canopen
from canopen.network import MessageListener
from canopen.objectdictionary import ObjectDictionary

from piezolin._native import Tick
from piezolin.cia301 import emcy, nmt
from piezolin.link import Event, Heartbeat, Link, LinkStats, StartupError, filter_at_source
from piezolin.profiles.cia401 import cycle, startup
from piezolin.profiles.cia401.settings import Settings
from piezolin.readings import Readings, at_range_end, reading

#: SYNCs whose tick a reading can still be placed at (a module this far behind is late anyway).
_TICKS_KEPT = 64
#: The sampling-order test's step must move the input by this many counts at least.
_STEP_MIN_COUNTS = 20


@dataclass
class Cia401Stats(LinkStats):
    #: TPDOs after their synchronous window, not used.
    tpdo_late: int = 0
    #: TPDOs whose SYNC could not be known (the count lost, or an extra TPDO).
    tpdo_unplaced: int = 0
    #: TPDOs of the wrong length or from before any SYNC kept.
    tpdo_unmatched: int = 0
    syncs_sent: int = 0
    daemon_heartbeats: int = 0
    startup_writes: int = 0
    sample_after_output: bool = False
    sampling_measured: bool = False
    #: The daemon's heartbeat thread's send failure, if one happened (it then stopped).
    daemon_heartbeat_error: str | None = None

    def summary(self) -> str:
        return (f"readings late {self.tpdo_late} (not used), unplaced {self.tpdo_unplaced}, "
                f"unmatched {self.tpdo_unmatched}, frames of other ids {self.frames_ignored}, "
                f"{self.syncs_sent} SYNCs, {self.startup_writes} SDO writes at start")


class Cia401Link(Link):
    """The link to the module ``settings`` describes, whose dictionary is ``dictionary`` (its
    EDS, loaded and checked), over ``bus``; ``amp_gain``: the amplifier's gain [V/V] behind the
    module's output."""

    def __init__(self, bus: can.BusABC, settings: Settings, dictionary: ObjectDictionary, amp_gain: float,
                 logger: can.Listener | None = None) -> None:
        super().__init__(bus, logger)
        self.settings = settings
        self.dictionary = dictionary
        self.amp_gain = amp_gain
        self.codec = cycle.CycleCodec(settings)
        self.node_id = settings.node_id
        self._heartbeat_id = nmt.HEARTBEAT_COB_ID + settings.node_id
        self._emcy_id = emcy.COB_ID + settings.node_id
        self._tpdo_id = settings.tpdo_id
        self._input_bits = settings.input_bits
        #: One axis: its setpoint and reading without the per-axis sequences.
        self._one_axis = settings.axes == 1
        #: The tick index of each SYNC sent, by SYNC index (the last ``_TICKS_KEPT``).
        self._tick_of_sync: dict[int, int] = {}
        self._heartbeat_stop = threading.Event()
        self._heartbeat_thread: threading.Thread | None = None
        #: The heartbeat thread's send failure, if one happened (it then stops).
        self.heartbeat_error: str | None = None
        self.heartbeats_sent = 0
        #: The SDO writes of the start-up, as ``(index, sub, value)``.
        self.startup_writes: list[tuple[int, int, int]] = []
        #: Frames of other ids (SDO answers after start-up, other nodes) dropped unread.
        self.ignored = 0

    # -- start-up ---------------------------------------------------------------------------

    def start(self, stop_requested: Callable[[], bool]) -> bool:
        """Brings the module up (``StartupError`` naming what failed, nothing sent to the
        output). The daemon's heartbeat runs from here on. A stop asked for meanwhile is the
        caller's to act on: the start-up is a sequence of SDO transfers, each bounded."""
        self.started = True  # NMT commands go out from here on: ``stop_node`` sends NMT stop
        self._start_heartbeat()
        network = _LoggedNetwork(self.bus, self.log_frame)
        network.connect()
        try:
            self.startup_writes = startup.start(network, self.settings, self.dictionary)
        finally:
            if network.notifier is not None:
                network.notifier.stop()
        filter_at_source(self.bus, (self._tpdo_id, self._heartbeat_id, self._emcy_id))  # the cycle's ids only
        if self.settings.measure_sampling:
            self._measure_sampling()
        return True

    def _measure_sampling(self) -> None:
        """The sampling-order test (``measure_sampling``): ``STEP_TEST``'s outputs, a cycle
        each, each reading awaited; readings are then placed by what it found.
        ``StartupError`` if a reading does not come or the step does not show."""
        settings = self.settings
        counts: list[int] = []
        try:
            rest = [0.0] * (settings.axes - 1)  # the test steps the first axis only
            for factor in cycle.STEP_TEST:
                self.send(self.codec.setpoint([factor * settings.measure_step_v, *rest]))
                self.send(self.codec.sync_frame(time.time()))
                counts.append(self._await_reading(settings.startup_timeout_s))
        except (can.CanError, OSError) as e:
            raise StartupError(f"sampling-order test: bus send failed: {e}") from e
        self.codec.sample_after_output = cycle.sampling_order(counts, _STEP_MIN_COUNTS)

    def _await_reading(self, timeout_s: float) -> int:
        end = time.monotonic() + timeout_s
        while (left := end - time.monotonic()) > 0:
            m = self.recv(left)
            if m is not None and self.codec.is_reading(m):
                r = self.codec.reading(m, m.timestamp)
                if r is not None:
                    return r.count
        raise StartupError(
            f"sampling-order test: no TPDO 0x{self._tpdo_id:03X} from node 0x{self.node_id:02X} within {timeout_s:g} s "
            "of a SYNC"
        )

    def _start_heartbeat(self) -> None:
        msg = cycle.heartbeat_frame(self.settings)
        period_s = self.settings.consumer_heartbeat_ms / 3000.0

        def beat() -> None:
            while not self._heartbeat_stop.is_set():
                try:
                    self.send(msg)
                    self.heartbeats_sent += 1
                except (can.CanError, OSError) as e:
                    self.heartbeat_error = f"the daemon's heartbeat could not be sent: {e}"
                    return
                self._heartbeat_stop.wait(period_s)

        self._heartbeat_thread = threading.Thread(target=beat, name="piezolin-heartbeat", daemon=True)
        self._heartbeat_thread.start()

    def stop_heartbeat(self) -> None:
        """Stops the daemon's heartbeat (the module's consumer then expires: its fail-safe)."""
        self._heartbeat_stop.set()
        if self._heartbeat_thread is not None:
            self._heartbeat_thread.join(5.0)

    # -- the cycle --------------------------------------------------------------------------

    def send_setpoint(self, tick: Tick) -> None:
        """Tick ``tick.index``'s actuator voltages ``tick.u_vs`` [V] (every axis's): its RPDO,
        then SYNC."""
        codec = self.codec
        gain = self.amp_gain
        self.send(codec.setpoint((tick.u_v / gain,) if self._one_axis else [u / gain for u in tick.u_vs]))
        self.send(codec.sync_frame(time.time()))
        k = codec.producer.sent - 1
        self._tick_of_sync[k] = tick.index
        self._tick_of_sync.pop(k - _TICKS_KEPT, None)

    def drain(self, budget_s: float) -> tuple[list[Readings], list[Event]]:
        """As ``Link.drain``; with several axes each TPDO is a tuple of one reading per axis."""
        readings: list[Readings] = []
        events: list[Event] = []
        end = time.perf_counter() + budget_s
        while True:
            m = self.recv(0.0)
            if m is None:
                break
            cob = m.arbitration_id
            if m.is_extended_id or m.is_remote_frame:
                self.ignored += 1
            elif cob == self._tpdo_id:
                r = self.codec.reading(m, m.timestamp)
                if r is not None:
                    # answers = −1: the output before the first SYNC (as the piezolin profile's
                    # first reading); a late or unplaced reading answers a tick not known.
                    known = r.placed and not r.late and (r.answers == -1 or r.answers in self._tick_of_sync)
                    tick = self._tick_of_sync.get(r.answers, -1) if known else None
                    bits = self._input_bits
                    if self._one_axis:
                        readings.append(reading(r.y_um, tick, out_of_range=at_range_end(r.count, bits)))
                    else:
                        readings.append(tuple(reading(y, tick, out_of_range=at_range_end(c, bits))
                                              for y, c in zip(r.y_ums, r.counts)))
            elif cob == self._heartbeat_id and len(m.data) == 1:
                events.append(Heartbeat(m.data[0]))
            elif cob == self._emcy_id and (e := emcy.read(m.data)) is not None:
                events.append(e)
            else:
                self.ignored += 1
            if time.perf_counter() >= end:
                break
        return readings, events

    def stop_node(self) -> None:
        """NMT stop to the module once ``start`` was called, then the daemon's heartbeat
        stopped (a failure is logged, not raised)."""
        if self.started:
            self.send_quiet(can.Message(arbitration_id=nmt.COB_ID, data=nmt.command(nmt.STOP, self.node_id),
                                        is_extended_id=False), f"NMT stop to node 0x{self.node_id:02X}")
        self.stop_heartbeat()

    def stats(self) -> Cia401Stats:
        c = self.codec
        return Cia401Stats(
            frames_ignored=self.ignored, tpdo_late=c.late, tpdo_unplaced=c.unplaced, tpdo_unmatched=c.unmatched,
            syncs_sent=c.producer.sent, daemon_heartbeats=self.heartbeats_sent,
            startup_writes=len(self.startup_writes), sample_after_output=c.sample_after_output,
            sampling_measured=self.settings.measure_sampling, daemon_heartbeat_error=self.heartbeat_error,
        )

    def close(self) -> None:
        """Stops the heartbeat, the log and shuts the bus down."""
        self.stop_heartbeat()
        super().close()


class _LoggedNetwork(canopen.Network):
    """``canopen``'s network over a bus it does not own, every frame it sends and receives
    passed to ``log``; its notifier wakes every 50 ms so that stopping it is quick."""

    NOTIFIER_CYCLE = 0.05

    def __init__(self, bus: can.BusABC, log: Any) -> None:
        super().__init__(bus)
        self._log_frame = log
        self.listeners = [_LoggingListener(self, log)]

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        msg = can.Message(is_extended_id=can_id > 0x7FF, arbitration_id=can_id, data=data, is_remote_frame=remote)
        with self.send_lock:
            assert self.bus is not None
            self.bus.send(msg)
        self._log_frame(msg)
        self.check()


class _LoggingListener(MessageListener):
    """``canopen``'s dispatch of received frames, each logged first."""

    def __init__(self, network: canopen.Network, log: Any) -> None:
        super().__init__(network)
        self._log_frame = log

    def on_message_received(self, msg: can.Message) -> None:
        self._log_frame(msg)
        super().on_message_received(msg)

    def on_error(self, exc: Exception) -> None:
        """A receive failed: handled here (no thread traceback on stderr), the start-up reports
        it (``startup.receive_failure``); the notifier tries again after a cycle."""
        time.sleep(_LoggedNetwork.NOTIFIER_CYCLE)
