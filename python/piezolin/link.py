"""The daemon's link to the node it drives: the bus, the profile's frames and the optional CAN
log. Every frame the daemon sends or receives passes through here, and is logged here.

Two profiles (``[device] profile``), one interface the daemon's tick uses:
``send_setpoint(index, code, u_v)``, ``drain(...)`` → the latest reading, the tick whose
voltage it answers and the node's heartbeats and EMCYs, ``stop_node()``, ``stats()``,
``close()``.

- ``Link``, ``piezolin``: our own frames (``piezolin.protocol``) to a custom amplifier node, up
  to 10 kHz; readings echo the setpoint's sequence number (``piezolin.alignment``).
- ``Cia401Link``, ``cia401``: a standard CiA 401 analog I/O module, SYNC-driven PDOs, set up
  over SDO with ``canopen`` (``piezolin.cia401.master``).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterable
from typing import Any

import can
import canopen
from canopen.network import MessageListener
from canopen.objectdictionary import ObjectDictionary

from piezolin import protocol as proto
from piezolin.alignment import SentTicks
from piezolin.cia401 import master as cia401
from piezolin.cia401 import nmt

log = logging.getLogger("piezolin.daemon")

#: What a drain found besides readings: ``("heartbeat", NMT state)`` or ``("emcy", error code)``.
Event = tuple[str, int]
#: A displacement reading: [µm] and the tick whose voltage it answers (None: cannot be known).
Reading = tuple[float, int | None]


class BusFailure(RuntimeError):
    """Receiving from the bus failed (python-can's error in the message)."""


class Link:
    """The piezolin profile's link: frames to and from one amplifier node over ``bus``, each
    logged to ``logger`` (a ``can.Logger``) if there is one. ``rx`` decodes what arrives (and
    counts what it rejects and what was lost).

    Only the frames the daemon listens to (``listened_ids``) are taken: where the interface
    filters at the source (in the kernel or the adapter: it implements python-can's
    ``_apply_filters``) the bus is given them as ``can_filters``; elsewhere python-can would
    filter in ``recv`` and make ``recv(0)`` return None on a filtered frame as if nothing were
    left, so the other ids are dropped here instead, before any decoding."""

    def __init__(self, bus: can.BusABC, codec: proto.Codec, logger: can.Listener | None = None) -> None:
        self.bus = bus
        self.codec = codec
        self.rx = proto.Receiver(codec)
        self.logger = logger
        self.sent = SentTicks()
        self.node_id = codec.node_id
        self.listened_ids = frozenset(listened_ids(codec))
        #: Frames of other ids dropped here (not counted where the source filters them).
        self.ignored = 0
        filter_at_source(bus, sorted(self.listened_ids))

    def send_setpoint(self, index: int, code: int, u_v: float) -> None:
        """Tick ``index``'s DAC ``code`` (``u_v`` is the cia401 profile's); python-can's error
        if the send failed."""
        self.send(proto.Setpoint((code,), index % proto.SEQ_MODULUS))
        self.sent.sent(index)

    def stop_node(self) -> None:
        """The last words: NMT stop (a failure is logged, not raised)."""
        self.send_quiet(proto.Nmt(proto.NMT_STOP, self.node_id))

    def stats(self) -> dict[str, Any]:
        return {"frame_errors": dict(self.rx.errors), "frames_lost": self.rx.lost, "frames_ignored": self.ignored}

    def send(self, frame: proto.Frame) -> None:
        """Encodes, sends and logs ``frame``; python-can's error (``can.CanError``,
        ``OSError``) if the send failed (then nothing is logged)."""
        msg = self.codec.encode(frame)
        self.bus.send(msg)
        self._log(msg)

    def send_quiet(self, frame: proto.Frame) -> None:
        """``send``, with a failure logged as a warning instead of raised (for the last words)."""
        try:
            self.send(frame)
        except (can.CanError, OSError) as e:
            log.warning("could not send %s: %s", frame, e)

    def recv(self, timeout_s: float) -> can.Message | None:
        """The next frame received within ``timeout_s`` (logged), or None. ``BusFailure`` if
        receiving failed (python-can raised: a lost connection, a line it cannot parse)."""
        return _recv(self.bus, timeout_s, self._log)

    def drain(self, budget_s: float) -> tuple[list[Reading], list[Event]]:
        """Whatever has arrived, without waiting, for at most ``budget_s`` of this thread's
        time (so that a flood cannot starve the tick; what is left waits for the next drain):
        every displacement reading in arrival order, each [µm] with the tick whose voltage it
        answers (−1: the voltage before the first setpoint; None if that tick cannot be known,
        ``alignment.SentTicks``), and the heartbeats and EMCYs in order."""
        readings: list[Reading] = []
        events: list[Event] = []
        end = time.perf_counter() + budget_s
        listened = self.listened_ids
        while True:
            m = self.recv(0.0)
            if m is None:
                break
            if m.arbitration_id not in listened or m.is_extended_id:
                self.ignored += 1
            else:
                f = self.rx.accept(m)
                if isinstance(f, proto.Displacement):
                    readings.append((f.nm[0] / 1000.0, self.sent.answered(f.seq)))
                elif isinstance(f, proto.Heartbeat):
                    events.append(("heartbeat", f.state))
                elif isinstance(f, proto.Emcy) and f.error_code != proto.EMCY_NO_ERROR:
                    events.append(("emcy", f.error_code))
            if time.perf_counter() >= end:
                break
        return readings, events

    def close(self) -> None:
        """Stops the log (flushing it) and shuts the bus down."""
        if self.logger is not None:
            self.logger.stop()
        self.bus.shutdown()

    def _log(self, msg: can.Message) -> None:
        if self.logger is not None:
            self.logger(msg)


class Cia401Link:
    """The cia401 profile's link to a CiA 401 analog I/O module over ``bus`` (docs/design.md §8),
    every frame logged to ``logger`` if there is one.

    ``start``: the module brought up with ``canopen`` (``piezolin.cia401.master.start``: NMT,
    the SDO configuration, the read-back check, NMT start, the operational heartbeat), the
    daemon's own heartbeat started first, on a thread of its own (off the tick path), every
    third of the module's consumer time. After start-up only the notifier of ``canopen`` is
    stopped: the bus stays the daemon's, and the cycle is raw python-can frames.

    Per tick (``send_setpoint``): the setpoint RPDO (the module's output volts: the actuator
    voltage / the amplifier's gain), then SYNC with its counter. ``drain`` tags each TPDO with
    the SYNC that sampled it (``CycleCodec``) and so with the tick whose voltage it answers,
    exactly, skipped ticks included; a late TPDO (after its synchronous window) is counted, not
    used. Arrival times are the bus's receive timestamps (python-can's interfaces stamp frames
    with the wall clock, ``time.time()``), and so is the SYNC's send time."""

    def __init__(self, bus: can.BusABC, settings: cia401.Link, dictionary: ObjectDictionary, amp_gain: float,
                 logger: can.Listener | None = None) -> None:
        self.bus = bus
        self.settings = settings
        self.dictionary = dictionary
        self.amp_gain = amp_gain
        self.logger = logger
        self.codec = cia401.CycleCodec(settings)
        self.node_id = settings.node_id
        self._heartbeat_id = nmt.HEARTBEAT_COB_ID + settings.node_id
        self._emcy_id = _EMCY_COB_ID + settings.node_id
        self._tpdo_id = settings.tpdo_id
        #: The tick index of each SYNC sent, by SYNC index (the last ``_TICKS_KEPT``).
        self._tick_of_sync: dict[int, int] = {}
        self._log_lock = threading.Lock()
        self._heartbeat_stop = threading.Event()
        self._heartbeat_thread: threading.Thread | None = None
        #: The heartbeat thread's send failure, if one happened (it then stops).
        self.heartbeat_error: str | None = None
        self.heartbeats_sent = 0
        #: The SDO writes of the start-up, as ``(index, sub, value)``.
        self.startup_writes: list[tuple[int, int, int]] = []
        #: Frames of other ids (SDO answers after start-up, other nodes) dropped unread.
        self.ignored = 0
        self.started = False

    # -- start-up ---------------------------------------------------------------------------

    def start(self) -> None:
        """Brings the module up; ``piezolin.cia401.master.StartupError`` naming what failed
        (nothing was sent to the output). The daemon's heartbeat runs from here on."""
        self.started = True  # NMT commands go out from here on: ``stop_node`` sends NMT stop
        self._start_heartbeat()
        network = _LoggedNetwork(self.bus, self._log)
        network.connect()
        try:
            self.startup_writes = cia401.start(network, self.settings, self.dictionary)
        finally:
            if network.notifier is not None:
                network.notifier.stop()
        filter_at_source(self.bus, (self._tpdo_id, self._heartbeat_id, self._emcy_id))  # the cycle's ids only
        if self.settings.measure_sampling:
            self._measure_sampling()

    def _measure_sampling(self) -> None:
        """The sampling-order test (``measure_sampling``): ``STEP_TEST``'s outputs, a cycle
        each, each reading awaited; readings are then placed by what it found.
        ``StartupError`` if a reading does not come or the step does not show."""
        settings = self.settings
        counts: list[int] = []
        try:
            for factor in cia401.STEP_TEST:
                self._send(self.codec.setpoint(factor * settings.measure_step_v))
                self._send(self.codec.sync_frame(time.time()))
                counts.append(self._await_reading(settings.startup_timeout_s))
        except (can.CanError, OSError) as e:
            raise cia401.StartupError(f"sampling-order test: bus send failed: {e}") from e
        self.codec.sample_after_output = cia401.sampling_order(counts, _STEP_MIN_COUNTS)

    def _await_reading(self, timeout_s: float) -> int:
        end = time.monotonic() + timeout_s
        while (left := end - time.monotonic()) > 0:
            m = self.recv(left)
            if m is not None and self.codec.is_reading(m):
                r = self.codec.reading(m, m.timestamp)
                if r is not None:
                    return r.count
        raise cia401.StartupError(
            f"sampling-order test: no TPDO 0x{self._tpdo_id:03X} from node 0x{self.node_id:02X} within {timeout_s:g} s "
            "of a SYNC"
        )

    def _start_heartbeat(self) -> None:
        msg = cia401.heartbeat_frame(self.settings)
        period_s = self.settings.consumer_heartbeat_ms / 3000.0

        def beat() -> None:
            while not self._heartbeat_stop.is_set():
                try:
                    self._send(msg)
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

    def send_setpoint(self, index: int, code: int, u_v: float) -> None:
        """Tick ``index``'s actuator voltage ``u_v`` [V] (``code``, the fast profile's, is
        not used): its RPDO, then SYNC; python-can's error if a send failed."""
        codec = self.codec
        self._send(codec.setpoint(u_v / self.amp_gain))
        sync = codec.sync_frame(time.time())
        self._send(sync)
        k = codec.producer.sent - 1
        self._tick_of_sync[k] = index
        self._tick_of_sync.pop(k - _TICKS_KEPT, None)

    def drain(self, budget_s: float) -> tuple[list[Reading], list[Event]]:
        """Whatever has arrived, without waiting, for at most ``budget_s``: every reading
        placed in time, in arrival order, each [µm] with the tick it answers (−1: the output
        before the first SYNC), and the module's heartbeats and EMCYs in order."""
        readings: list[Reading] = []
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
                # answers = −1: the output before the first SYNC (as the piezolin profile's first reading)
                if r is not None and r.placed and not r.late and (r.answers == -1 or r.answers in self._tick_of_sync):
                    readings.append((r.y_um, self._tick_of_sync.get(r.answers, -1)))
            elif cob == self._heartbeat_id and len(m.data) == 1:
                events.append(("heartbeat", m.data[0]))
            elif cob == self._emcy_id and len(m.data) == 8:
                code = m.data[0] | m.data[1] << 8
                if code != 0:
                    events.append(("emcy", code))
            else:
                self.ignored += 1
            if time.perf_counter() >= end:
                break
        return readings, events

    def stop_node(self) -> None:
        """The last words: NMT stop to the module once ``start`` was called, then the daemon's
        heartbeat stopped (a failure is logged, not raised)."""
        if not self.started:
            self.stop_heartbeat()
            return
        try:
            self._send(can.Message(arbitration_id=nmt.COB_ID, data=nmt.command(nmt.STOP, self.node_id),
                                   is_extended_id=False))
        except (can.CanError, OSError) as e:
            log.warning("could not send NMT stop to node 0x%02X: %s", self.node_id, e)
        self.stop_heartbeat()

    def stats(self) -> dict[str, Any]:
        return {
            "tpdo_late": self.codec.late, "tpdo_unplaced": self.codec.unplaced, "tpdo_unmatched": self.codec.unmatched,
            "frames_ignored": self.ignored,
            "syncs_sent": self.codec.producer.sent, "daemon_heartbeats": self.heartbeats_sent,
            "startup_writes": len(self.startup_writes), "sample_after_output": self.codec.sample_after_output,
            "sampling_measured": self.settings.measure_sampling, "daemon_heartbeat_error": self.heartbeat_error,
        }

    # -- frames -----------------------------------------------------------------------------

    def recv(self, timeout_s: float) -> can.Message | None:
        """As ``Link.recv``."""
        return _recv(self.bus, timeout_s, self._log)

    def _send(self, msg: can.Message) -> None:
        self.bus.send(msg)
        self._log(msg)

    def close(self) -> None:
        """Stops the heartbeat and the log and shuts the bus down."""
        self.stop_heartbeat()
        if self.logger is not None:
            with self._log_lock:
                self.logger.stop()
        self.bus.shutdown()

    def _log(self, msg: can.Message) -> None:
        if self.logger is not None:
            with self._log_lock:  # the heartbeat thread and canopen's notifier log too
                self.logger(msg)


#: EMCY COB-ID base (0x1014 default: 0x080 + node id).
_EMCY_COB_ID = 0x080
#: SYNCs whose tick a reading can still be placed at (a module this far behind is late anyway).
_TICKS_KEPT = 64
#: The sampling-order test's step must move the input by this many counts at least.
_STEP_MIN_COUNTS = 20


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
        it (``cia401.master.receive_failure``); the notifier tries again after a cycle."""
        time.sleep(_LoggedNetwork.NOTIFIER_CYCLE)


def _recv(bus: can.BusABC, timeout_s: float, log_frame: Any) -> can.Message | None:
    """The next frame on ``bus`` within ``timeout_s`` (passed to ``log_frame``), or None;
    ``BusFailure`` if receiving failed."""
    try:
        msg = bus.recv(timeout=timeout_s)
    except Exception as e:  # an interface may raise anything on bad input
        raise BusFailure(f"bus receive failed: {type(e).__name__}: {_first_line(e)}") from e
    if msg is not None:
        log_frame(msg)
    return msg


def _first_line(e: Exception) -> str:
    """An error's message without the traceback some interfaces put in it (socketcand's)."""
    text = str(e).split("Traceback (most recent call last)")[0].strip()
    return text.splitlines()[0] if text else type(e).__name__


def listened_ids(codec: proto.Codec) -> tuple[int, ...]:
    """The ids the daemon reads: displacement, heartbeat, EMCY (and monitor, decoded and counted)."""
    return (codec.displacement_id, codec.heartbeat_id, codec.emcy_id, codec.monitor_id)


def filters_at_source(bus: can.BusABC) -> bool:
    """Whether ``bus`` applies ``can_filters`` before python-can sees the frames (its class
    implements ``_apply_filters``: socketcan in the kernel, several adapters in hardware)."""
    return type(bus)._apply_filters is not can.BusABC._apply_filters


def filter_at_source(bus: can.BusABC, ids: Iterable[int]) -> None:
    """Lets only the standard frames of ``ids`` through, where ``bus`` filters at the source
    and its configuration set no filters of its own; elsewhere the link drops the other ids."""
    if filters_at_source(bus) and bus.filters is None:
        bus.set_filters([{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids])


class CanLogRouter(logging.Handler):
    """python-can's log records during a run (those its loggers' levels let through: warnings
    and above by default), counted by kind (``counts``) and passed on to
    ``piezolin.can``: the socketcand interface's "Got incomplete message" warnings (an
    ordinary partial TCP read) at debug level, anything else at its own level.

    ``with CanLogRouter() as router:`` takes over the ``can`` logger for the block."""

    INCOMPLETE = "incomplete message"

    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.counts: dict[str, int] = {}
        self._target = logging.getLogger("piezolin.can")
        self._source = logging.getLogger("can")
        self._saved_propagate = True

    def emit(self, record: logging.LogRecord) -> None:
        text = record.getMessage()
        if self.INCOMPLETE in text.lower():
            kind = "socketcand_incomplete_read"
            record.levelno, record.levelname = logging.DEBUG, "DEBUG"
        else:
            kind = record.levelname.lower()
        self.counts[kind] = self.counts.get(kind, 0) + 1
        if self._target.isEnabledFor(record.levelno):
            self._target.handle(record)

    def __enter__(self) -> CanLogRouter:
        self._saved_propagate = self._source.propagate
        self._source.addHandler(self)
        self._source.propagate = False
        return self

    def __exit__(self, *exc: object) -> None:
        self._source.removeHandler(self)
        self._source.propagate = self._saved_propagate
