"""``piezolin run``: the real-time compensator daemon.

The tick's timing belongs to Rust (``RtLoop``): each ``tick()`` waits for the next absolute
deadline with the GIL released and returns the DAC code to send. This thread then hands the
setpoint frame to python-can, drains whatever the amplifier sent (displacements, heartbeats,
EMCY) without blocking, and checks the stop conditions. One thread owns the bus, so nothing
contends for the GIL on the tick path. (The other design, a Rust thread owning the deadlines
and calling into Python per tick, measured the same lateness on the same work
(``bench/daemon_latency.py``), but Python runs signal handlers only on the main thread, which
would then sit blocked in the join: SIGINT/SIGTERM would wait for the run to end.)

Stops: SIGINT/SIGTERM/SIGHUP/SIGQUIT, the duration, the end of a file reference or a ``stop``
command ramp to 0 V over the safe ramp (no faster than the amplifier's ``slew_v_per_s``), send
NMT stop and exit 0. A lost heartbeat, an EMCY, a stalled live source or a failed *receive*
(python-can raising on what arrived) do the same and exit 1 with the reason: sending still
works, so the amplifier is brought down. Only a failed *send* stops sending at once and exits 4
with python-can's error. The record is written after every kind of stop; the rows are on disk
all along (``piezolin.record``).
Whatever the rate, the loop waits for a deadline in slices of ``CHECK_PERIOD_S`` (10 ms) and
checks the stops, the duration and the bus between them. At a rate below 100 Hz a stop's ramp
starts at once, not at the next deadline, and steps every 10 ms (``RtLoop``), so it keeps the
safe ramp's rate instead of jumping to 0 V.

A configuration whose tick costs more than half the period (``realtime_problem``, measured
before the bus opens) is refused with exit 2.

A run is a ``_Session``: ``open`` (everything that can be refused: the rows file, the CAN log,
the real-time loop's parameters, the live socket, the bus), ``start`` (NMT start, the
amplifier's heartbeat awaited, the loop made), ``loop`` (the ticks), ``stop`` (the amplifier
down, the record written). Nothing is sent before ``open`` has succeeded, so a refusal leaves
the amplifier untouched. Every frame goes through the profile's ``Link`` (``piezolin.link``,
``piezolin.profiles``), which logs it; the rules of trusting a reading are
``piezolin.readings``'.
"""

from __future__ import annotations

import contextlib
import gc
import math
import os
import signal
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from piezolin import config, record
from piezolin._native import SLICE_S, LiveHandle, ParameterError, Phase, RtLoop, Stats, pin_cpu, request_realtime
from piezolin.checks import cpu_refusal
from piezolin.config import Config
from piezolin.link import BusFailure, CanLogRouter, Emergency, Heartbeat, Link, StartupError
from piezolin.live import LiveControl, LiveSocketError
from piezolin.notify import Notifier
from piezolin.readings import NO_READING, ReadingQueue, Readings, first_axis

EXIT_OK, EXIT_SAFETY, EXIT_CONFIG, EXIT_STARTUP, EXIT_BUS = 0, 1, 2, 3, 4
#: The signals that ask for the safe stop.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT)
#: Share of a tick's period the drain of received frames may take.
DRAIN_SHARE = 0.5
#: Ticks at 0 V after the safe-stop ramp besides one per reading still queued for a row: the
#: readings of the last setpoints are on their way (an amplifier answers a setpoint in the
#: frame of a later one), and they are recorded too.
IN_FLIGHT_TICKS = 3

#: The longest the loop waits without checking stops, the duration and the bus [s] (the Rust
#: loop's slice, 10 ms): at slow rates it waits for a deadline in slices of this length.
CHECK_PERIOD_S = SLICE_S
#: The share of the period one tick's computation may take; the rest is for the bus I/O,
#: the checks and the wake-up.
TICK_BUDGET_SHARE = 0.5

#: The line ``piezolin run`` prints on stderr once operational (``run``'s ``on_ready``): a
#: supervisor or test waits for it instead of guessing how long start-up takes.
READY_LINE = "piezolin run: operational"

#: What a status reply and the service manager's ``STATUS=`` call each phase of the loop.
PHASE_NAMES = {Phase.RUNNING: "running", Phase.RAMPING: "ramping", Phase.DONE: "done"}


@dataclass
class Outcome:
    exit_code: int = EXIT_OK
    reason: str = ""
    stats: dict[str, Any] = field(default_factory=dict)
    record_path: str | None = None
    #: The link's counters in one line (its profile's ``LinkStats.summary``).
    link_summary: str = ""

    def failed(self, reason: str, code: int = EXIT_SAFETY) -> None:
        """A failure found after the stop (a send at rest, the record's): the reason appended,
        the exit ``code`` unless the run already failed with its own."""
        self.exit_code = self.exit_code or code
        self.reason = f"{self.reason}; {reason}" if self.reason else reason


def make_loop(cfg: Config, rows_path: Path | None) -> RtLoop:
    """The real-time loop for ``cfg`` (every axis, behind the decoupling ``K⁻¹`` of its
    ``[coupling]``), streaming its rows to ``rows_path`` (None: counted only). Its tick 0 falls
    10 ms after it is made."""
    return RtLoop(
        config=[a.loop for a in cfg.axes], rows_path=rows_path,
        rows_metadata=record.rows_metadata(cfg.raw, cfg.model_mode, _sensor_offsets_um(cfg), _axis_names(cfg))
        if rows_path is not None else "",
        decouple=None if cfg.coupling is None else np.linalg.inv(cfg.coupling.matrix).tolist(),
    )


def _axis_names(cfg: Config) -> list[str] | None:
    """The record's axis names: the ``[[axis]]`` tables' (None without them: one axis, 1-D
    columns)."""
    return [a.name for a in cfg.axes] if cfg.named_axes else None


def _sensor_offsets_um(cfg: Config) -> float | list[float]:
    """The sensor offset taken off every reading [µm]: one per axis with ``[[axis]]`` tables."""
    return [a.sensor_offset_um for a in cfg.axes] if cfg.named_axes else cfg.sensor_offset_um


def measure_tick_cost_s(cfg: Config) -> float:
    """One tick's computation for ``cfg`` on this machine [s]: every axis's
    (``LoopConfig.measure_tick_cost_s``)."""
    return sum(a.loop.measure_tick_cost_s() for a in cfg.axes)


def realtime_problem(rate_hz: float, tick_cost_s: float) -> str | None:
    """Why a loop at ``rate_hz`` whose ticks cost ``tick_cost_s`` cannot run in real time, or
    None: a tick may take at most ``TICK_BUDGET_SHARE`` of the period."""
    budget_s = TICK_BUDGET_SHARE / rate_hz
    if tick_cost_s <= budget_s:
        return None
    return (f"[daemon] rate_hz = {rate_hz:g}: one tick of this configuration takes {_seconds(tick_cost_s)} "
            f"(measured), more than {100 * TICK_BUDGET_SHARE:.0f} % of the {_seconds(1 / rate_hz)} period; "
            f"the highest rate it can hold is {TICK_BUDGET_SHARE / tick_cost_s:.3g} Hz (or use a cheaper model: "
            f"n = 1 is exact and fast)")


def _seconds(x: float) -> str:
    for unit, scale in (("s", 1.0), ("ms", 1e-3), ("µs", 1e-6)):
        if x >= scale:
            return f"{x / scale:.3g} {unit}"
    return f"{x * 1e9:.3g} ns"


def open_bus(cfg: Config) -> can.BusABC:
    kwargs = dict(cfg.bus)
    kwargs.setdefault("ignore_config", True)
    return can.Bus(**kwargs)


def check_cpu(cfg: Config) -> str | None:
    """Why ``[daemon] cpu`` cannot be used (None if it can, or is not asked for)."""
    cpu = cfg.daemon.get("cpu")
    why = None if cpu is None else cpu_refusal(cpu)
    return None if why is None else f"[daemon] cpu = {cpu}: {why}"


def run(cfg: Config, duration_s: float | None = None, record_path: str | None = None,
        status_stream: Any = None, progress: Any = None, on_ready: Callable[[], None] | None = None,
        notifier: Notifier | None = None) -> Outcome:
    """Runs the daemon until a stop; returns the outcome (the record is written).
    ``progress(elapsed_s)`` is called every status period, off the tick's critical part.
    ``on_ready()`` is called once the run is operational, just before the first tick: the
    amplifier answered NMT start, the loop is built, and SIGINT/SIGTERM request the safe stop
    (``piezolin run`` prints ``READY_LINE`` then, for whoever waits on it). ``notifier``: the
    service manager's (``piezolin.notify``): ``READY=1`` then, ``WATCHDOG=1`` from the tick
    loop, ``STATUS=`` every status period, ``STOPPING=1`` when the stop begins."""
    affinity = os.sched_getaffinity(0)  # ``[daemon] cpu`` pins this thread for the run only
    try:
        return _run(cfg, duration_s, record_path, status_stream, progress, on_ready, notifier)
    finally:
        os.sched_setaffinity(0, affinity)
        if notifier is not None:
            notifier.close()


def _run(cfg: Config, duration_s: float | None, record_path: str | None, status_stream: Any, progress: Any,
         on_ready: Callable[[], None] | None, notifier: Notifier | None) -> Outcome:
    if notifier is not None:
        notifier.status(f"starting: {cfg.loop.rate_hz:g} Hz, the {cfg.profile.name} link")
    problem = realtime_problem(cfg.loop.rate_hz, measure_tick_cost_s(cfg))
    if problem is not None:  # before the bus opens: nothing is sent
        return Outcome(EXIT_CONFIG, problem)
    d = cfg.daemon
    bad_cpu = check_cpu(cfg)
    if bad_cpu is not None:
        return Outcome(EXIT_CONFIG, bad_cpu)
    if d.get("rt"):
        for line in request_realtime(80, d.get("cpu")):
            print(f"piezolin run: {line}", file=sys.stderr)
    elif d.get("cpu") is not None:
        print(f"piezolin run: {pin_cpu(d['cpu'])}", file=sys.stderr)
    with CanLogRouter() as can_log:
        try:
            session = _Session.open(cfg, record_path or cfg.record.get("path"), notifier)
        except _Refused as e:
            return e.outcome
        # The stop signals stay ours through ``stop``: a second Ctrl-C or a SIGTERM while NMT
        # stop goes out or the record is written asks for a stop already under way, instead
        # of killing the process before the amplifier is brought down.
        with _stop_signals(session.request_stop):
            try:
                with _no_cyclic_gc():
                    try:
                        if session.start():
                            if on_ready is not None:
                                on_ready()
                            if notifier is not None:
                                notifier.ready(f"running: {cfg.loop.rate_hz:g} Hz")
                            session.loop(duration_s, status_stream, progress)
                    except StartupError as e:
                        session.out.exit_code, session.out.reason = EXIT_STARTUP, str(e)
            finally:
                session.stop(can_log.counts)
    return session.out


class _Refused(Exception):
    """The run did not open: nothing was sent; ``outcome`` says why."""

    def __init__(self, outcome: Outcome) -> None:
        super().__init__(outcome.reason)
        self.outcome = outcome


@contextlib.contextmanager
def _stop_signals(request_stop: Callable[[str], None]) -> Iterator[None]:
    """SIGINT, SIGTERM, SIGHUP and SIGQUIT request the safe stop while the run lasts."""
    old = {s: signal.signal(s, lambda n, _f: request_stop(f"signal {signal.Signals(n).name}"))
           for s in STOP_SIGNALS}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


@contextlib.contextmanager
def _no_cyclic_gc() -> Iterator[None]:
    """No cyclic garbage collection on the tick path: a full collection takes milliseconds.
    The loop's objects die by reference count; collection resumes when the run ends."""
    was_enabled = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


class _Session:
    """One run: ``open`` (the record's rows file, the CAN log, the loop's parameters checked,
    the live socket, the bus), ``start`` (the amplifier operational, the real-time loop made),
    ``loop`` (the ticks until a stop), ``stop`` (the amplifier stopped, the record written,
    everything closed)."""

    def __init__(self, cfg: Config, record_path: str | None, rows_path: Path | None, link: Link,
                 live: LiveControl | None, notifier: Notifier | None = None) -> None:
        self.cfg = cfg
        self.record_path = record_path
        self.rows_path = rows_path
        self.link = link
        self.out = Outcome()
        self.rt: RtLoop | None = None
        self.live_handle: LiveHandle | None = None
        self.live = live
        self.notifier = notifier
        #: Whether the service manager was told the stop began.
        self.stopping_notified = False
        #: What the control socket's ``status`` answers, replaced every status period.
        self.snapshot: dict[str, Any] = {}
        #: Whether the last tick's setpoint reached the bus.
        self.sent_last = False
        self.readings = ReadingQueue(len(cfg.axes))
        self._stop_reason: tuple[str, int] | None = None
        #: When the loop was made (monotonic seconds).
        self.started_at = 0.0

    @classmethod
    def open(cls, cfg: Config, record_path: str | None, notifier: Notifier | None = None) -> _Session:
        """Opens what the run writes to, binds the control socket and opens the bus (the
        loop's parameters were checked when the configuration was parsed, ``Config.loop``);
        ``_Refused`` (nothing sent, nothing left behind) if any of them cannot be had."""
        rows_path = record.rows_path_for(record_path) if record_path else None
        if rows_path is not None:
            if rows_path.exists():  # never overwrite the rows a killed run left
                raise _Refused(Outcome(EXIT_CONFIG, (
                    f"{rows_path} exists: the rows of an earlier run that did not finish; "
                    f"`piezolin recover {rows_path}` makes its record (or remove the file to discard it)")))
            try:  # before anything is sent: a record that cannot be written stops the start
                rows_path.touch()
            except OSError as e:
                raise _Refused(Outcome(EXIT_CONFIG, f"cannot write the record beside {record_path}: {e}")) from e
        undo: list[Callable[[], None]] = []
        if rows_path is not None:
            undo.append(lambda: rows_path.unlink(missing_ok=True))

        def refuse(code: int, reason: str) -> _Refused:
            for f in reversed(undo):
                f()
            return _Refused(Outcome(code, reason))

        try:
            logger = can.Logger(cfg.record["can_log"]) if cfg.record.get("can_log") else None
        except (ValueError, OSError) as e:
            raise refuse(EXIT_CONFIG, f"[record] can_log = {cfg.record['can_log']!r}: {e}") from e
        if logger is not None:
            undo.append(logger.stop)
        live = None
        control = config.control_socket(cfg)
        if control is not None:
            key, path = control
            try:
                live = LiveControl(path, cfg.model_mode)
            except LiveSocketError as e:
                raise refuse(EXIT_CONFIG, f"{key} = {path!r}: {e}") from e
            undo.append(live.close)
        try:  # what the link needs that can be refused before the bus (a device's description)
            prepared = cfg.profile.prepare(cfg.link_settings)
        except StartupError as e:
            raise refuse(EXIT_STARTUP, f"{e}; nothing was sent") from e
        try:
            bus = open_bus(cfg)
        except (can.CanError, OSError, ValueError, TypeError, NotImplementedError) as e:
            raise refuse(EXIT_BUS, f"cannot open the bus {cfg.bus}: {e}") from e
        link = cfg.profile.open_link(cfg.link_settings, prepared, bus, logger, cfg.amplifier["gain"])
        return cls(cfg, record_path, rows_path, link, live, notifier)

    def request_stop(self, reason: str, code: int = EXIT_OK) -> None:
        """Asks for the safe stop; the first reason given is the run's."""
        if self._stop_reason is None:
            self._stop_reason = (reason, code)

    def start(self) -> bool:
        """The node brought up by the link (``StartupError`` if it does not come up: no setpoint
        sent), then the real-time loop and the live socket's answers. False (no setpoint sent)
        if a stop was asked for while waiting."""
        try:
            up = self.link.start(lambda: self._stop_reason is not None)
        except StartupError as e:
            raise StartupError(f"{e}; no setpoint was sent") from e
        except BusFailure as e:
            raise StartupError(str(e)) from e
        if not up or self._stop_reason is not None:
            self._stopped_before_start()
            return False
        try:
            self.rt = make_loop(self.cfg, self.rows_path)
        except ParameterError as e:  # checked at parse time: only the rows file can fail here
            raise StartupError(f"the real-time loop could not be made: {e}; no setpoint was sent") from e
        self.live_handle = self.rt.live_handle()
        self.started_at = time.monotonic()
        if self.live is not None:
            self.snapshot = self._status(self.rt.stats(), "running", self.started_at)
            self.live.serve(self.live_handle, lambda: self.snapshot, lambda r: self.request_stop(r))
        return True

    def _status(self, st: Stats, phase: str, started: float) -> dict[str, Any]:
        """What the control socket's ``status`` answers (a new dict: the socket's thread reads
        the one it has while the loop makes the next)."""
        loop_stats = {k: v for k, v in st.to_dict().items() if k not in _LIVE_ONLY}
        ref = record.reference_column(self.cfg.model_mode)
        latest = self.readings.latest
        each = latest if isinstance(latest, tuple) else (latest,)
        axes = {} if not self.cfg.named_axes else {"axes": [
            {"name": a.name, ref: r, "u_v": u, "y_um": y.y_um}
            for a, r, u, y in zip(self.cfg.axes, st.references, st.u_vs, each, strict=True)]}
        return {**loop_stats, "phase": phase, "pid": os.getpid(), "profile": self.cfg.profile.name,
                "mode": self.cfg.model_mode, "elapsed_s": time.monotonic() - started,
                ref: st.reference, "y_um": first_axis(latest).y_um, **axes,
                "record": self.record_path, "rows": st.rows_recorded,
                "stop_reason": self._stop_reason[0] if self._stop_reason else None}

    def _notify_stopping(self, reason: str) -> None:
        """``STOPPING=1`` to the service manager, once."""
        if self.notifier is not None and not self.stopping_notified:
            self.stopping_notified = True
            self.notifier.stopping(f"stopping: {reason}")

    def _stopped_before_start(self) -> bool:
        """Whether a stop was asked for during the start-up; if so the outcome says it came
        before the first setpoint."""
        if self._stop_reason is None:
            return False
        self.out.reason, self.out.exit_code = self._stop_reason
        self.out.reason += " (before the first setpoint)"
        return True

    def loop(self, duration_s: float | None, status_stream: Any, progress: Any) -> None:
        """Ticks until the loop ends (after the safe ramp) or a send fails; the outcome's
        exit code and reason are set. After a failed receive, ticks go on without receiving,
        down the safe ramp."""
        rt, link, out, cfg = self.rt, self.link, self.out, self.cfg
        assert rt is not None
        d = cfg.daemon
        live_handle = self.live_handle
        stall = cfg.reference["stall_timeout_s"]
        hb_timeout = d["heartbeat_timeout_s"]
        status_period = d["status_period_s"]
        # A share of the time to the next tick or the next check, whichever comes first.
        drain_budget_s = DRAIN_SHARE * min(1.0 / d["rate_hz"], CHECK_PERIOD_S)
        sliced = d["rate_hz"] * CHECK_PERIOD_S < 1.0
        request_stop = self.request_stop
        receiving = True
        resting = False  # once the ramp is done
        rest_from: int | None = None  # the first tick of the rest after it
        rest_failure: str | None = None  # a send that failed at rest, after the ramp reached 0 V
        last_hb = time.monotonic()
        # The reading recorded with the next row (of every axis).
        current: Readings = NO_READING if len(cfg.axes) == 1 else (NO_READING,) * len(cfg.axes)
        readings = self.readings
        notifier = self.notifier
        started = self.started_at
        next_status = started
        # The keep-alive is one float comparison per iteration: a stuck loop stops it.
        ping_s = notifier.watchdog_interval_s if notifier is not None else None
        next_ping = math.inf if ping_s is None else started + ping_s
        # Room the record keeps for a stop's safe ramp and the rest after it: a stop asked for
        # at the next check still records every row (``record.room_bytes``).
        ticks_per_s = max(d["rate_hz"], 1.0 / CHECK_PERIOD_S)
        rest_s = (ReadingQueue.MAX_QUEUED + IN_FLIGHT_TICKS) / ticks_per_s
        reserve_bytes = record.ramp_reserve_bytes(ticks_per_s * len(cfg.axes), status_period, _ramp_s(cfg) + rest_s)
        while True:
            # At rates below 1/CHECK_PERIOD_S the wait returns between deadlines, so the
            # checks below run at least every CHECK_PERIOD_S; above, a tick is always due
            # within the slice and ``tick`` waits itself (no second call into Rust per tick).
            if not sliced or rt.wait(current, max_wait_s=CHECK_PERIOD_S):
                if readings.queued:  # one reading per row, oldest first: a burst is recorded whole
                    current = readings.next()
                t = rt.tick(current)
                if t is None and not resting:
                    # The ramp is done: rest at 0 V until every reading taken in, and those
                    # of the last setpoints, has a row (readings that came in a burst wait
                    # in the queue, one per row).
                    resting = True
                    rt.rest(len(readings.queued) + IN_FLIGHT_TICKS if receiving else 0)
                    t = rt.tick(current)
                    rest_from = None if t is None else t.index
                if t is None:
                    break
                try:
                    link.send_setpoint(t)
                    self.sent_last = True
                except (can.CanError, OSError) as e:
                    self.sent_last = False
                    if resting:  # already at 0 V: told after the stop's own reason and code
                        rest_failure = f"bus send failed at rest, at 0 V: {e}"
                    else:
                        out.exit_code, out.reason = EXIT_BUS, f"bus send failed: {e}"
                    break
            now = time.monotonic()
            if receiving:
                try:
                    new, events = link.drain(drain_budget_s)
                except BusFailure as e:
                    # Sending still works: bring the amplifier down like any safety stop.
                    receiving = False
                    request_stop(f"{e}; stopped receiving", EXIT_SAFETY)
                    new, events = [], []
                now = time.monotonic()
                for r in new:
                    readings.take(r)
                for event in events:
                    if isinstance(event, Heartbeat):
                        last_hb = now
                        if not event.operational:
                            request_stop(f"amplifier left operational state (NMT state 0x{event.state:02X})",
                                         EXIT_SAFETY)
                    elif isinstance(event, Emergency) and event.is_error:
                        request_stop(f"EMCY 0x{event.code:04X} from the amplifier", EXIT_SAFETY)
                if now - last_hb > hb_timeout:
                    request_stop(f"heartbeat lost (none for {now - last_hb:.3f} s)", EXIT_SAFETY)
            if duration_s is not None and now - started >= duration_s:
                request_stop("duration reached")
            if live_handle is not None:
                age = live_handle.age_s()
                if age > stall:
                    request_stop(f"live source stalled (no command for {age:.1f} s)", EXIT_SAFETY)
            if now >= next_ping and notifier is not None and ping_s is not None:  # finite only with both
                next_ping = now + ping_s
                notifier.watchdog()
            if self._stop_reason is not None and rt.phase == Phase.RUNNING:
                rt.begin_ramp()
                self._notify_stopping(self._stop_reason[0])
            if now >= next_status:
                next_status = now + status_period
                st = rt.stats()
                if st.rows_lost or st.ring_overflow:
                    # The record can no longer be kept (disk full, file size limit, a writer
                    # that fell behind): stop safely rather than run on unrecorded. What was
                    # written stays on disk.
                    request_stop(f"the record stopped: {st.rows_lost + st.ring_overflow} rows could not be written",
                                 EXIT_SAFETY)
                elif self.rows_path is not None and (room := record.room_bytes(self.rows_path)) < reserve_bytes:
                    # Stopped while the ramp's rows still fit: the record ends on the ramp, whole.
                    request_stop(f"the record is running out of room: {room / 1e6:.3g} MB left for "
                                 f"{self.rows_path}, less than the {reserve_bytes / 1e6:.3g} MB kept for the safe "
                                 "stop", EXIT_SAFETY)
                if self.live is not None or notifier is not None:
                    phase = PHASE_NAMES[rt.phase]
                    if self.live is not None:
                        self.snapshot = self._status(st, phase, started)
                    if notifier is not None:
                        if phase != "running":  # a reference that ended began the ramp in the loop
                            self._notify_stopping(self._stop_reason[0] if self._stop_reason else "reference ended")
                        notifier.status(_status_text(phase, st, first_axis(readings.latest).y_um))
                if status_stream is not None:
                    _status_line(status_stream, st, st.u_v, first_axis(readings.latest).y_um)
                if progress is not None:
                    progress(now - started)
        if rest_from is not None:
            readings.forget_from(rest_from)
        if rt.stats().reference_ended:
            request_stop("reference ended")
        if out.exit_code == EXIT_OK and self._stop_reason is not None:
            out.reason, out.exit_code = self._stop_reason
        if rest_failure is not None:
            out.failed(rest_failure, EXIT_BUS)

    def stop(self, can_log_counts: dict[str, int] | None = None) -> None:
        """NMT stop (once NMT start went out, unless a send failed), then the record from the
        loop's rows (none if no tick ran), then the live socket, the CAN log and the bus
        closed. ``can_log_counts``: python-can's log records of the run, by kind."""
        out, link, rt = self.out, self.link, self.rt
        self._notify_stopping(out.reason or (self._stop_reason[0] if self._stop_reason else "stopped"))
        if out.exit_code != EXIT_BUS:
            link.stop_node()
        if self.live is not None:
            self.live.close()
        if rt is not None:
            done = rt.finish(self.sent_last)
            link_stats = link.stats()
            out.link_summary = link_stats.summary()
            loop_stats = {k: v for k, v in rt.stats().to_dict().items() if k not in _LIVE_ONLY}
            out.stats = {**loop_stats, **link_stats.to_dict(), "profile": self.cfg.profile.name,
                         "sensor_offset_um": _sensor_offsets_um(self.cfg),
                         "python_can_log": dict(can_log_counts or {}),
                         "rows": done.rows, "rows_lost": done.lost, **self.readings.stats()}
            if out.stats["ring_overflow"]:
                out.failed(f"record ring overflowed: {out.stats['ring_overflow']} rows lost")
            if done.error:
                out.failed(f"{done.error}: {done.lost} rows lost")
            out.stats["lateness_histogram"] = rt.lateness_histogram()
            if self.record_path and self.rows_path is not None:
                try:
                    out.record_path = write_record(self.record_path, self.rows_path, out, self.cfg)
                except OSError as e:
                    out.failed(f"the .npz record could not be written ({e}); every row recorded is in "
                               f"{self.rows_path}: `piezolin recover {self.rows_path}` makes the record once there "
                               f"is room")
        elif self.rows_path is not None:  # stopped before the first tick: nothing to record
            self.rows_path.unlink(missing_ok=True)
        link.close()


#: ``Stats`` keys that say where a run is, not what it did: left out of the record's statistics.
_LIVE_ONLY = ("rows_recorded", "reference")


def _ramp_s(cfg: Config) -> float:
    """How long the safe ramp takes from the furthest limit to 0 V [s] (the slowest axis's)."""
    return max(max(abs(a["u_min_v"]), abs(a["u_max_v"])) / config.safe_ramp_v_per_s(a, cfg.daemon)
               for a in (axis.amplifier for axis in cfg.axes))


def _status_text(phase: str, st: Stats, y_um: float) -> str:
    """The service manager's ``STATUS=`` line."""
    return (f"{phase}: {st.ticks} ticks, {st.missed_ticks} missed, p99 {st.lateness_p99_us:.0f} µs, "
            f"u {st.u_v:+.2f} V, y {y_um:+.3f} µm")


def _status_line(stream: Any, st: Stats, u_v: float, y_um: float) -> None:
    stream.write(
        f"\r{st.rate_hz:g} Hz  ticks {st.ticks}  missed {st.missed_ticks}  "
        f"p99 {st.lateness_p99_us:.0f} µs  clipped {st.clipped}  u {u_v:+7.2f} V  y {y_um:+8.3f} µm   "
    )
    stream.flush()


def write_record(path: str | Path, rows_path: Path, out: Outcome, cfg: Config) -> str:
    """The run's ``.npz`` record from its rows file (removed once the record is written)."""
    stats = {**out.stats, "exit_code": out.exit_code, "reason": out.reason}
    written = record.rows_to_npz(rows_path, path, stats)
    rows_path.unlink()
    return written


def summary(out: Outcome) -> str:
    s = out.stats
    if not s:
        return f"piezolin run: {out.reason or 'not started'} (exit {out.exit_code})"
    return (
        f"piezolin run: stopped: {out.reason or 'done'} (exit {out.exit_code})\n"
        f"  ticks {s['ticks']} served, {s['missed_ticks']} missed (skipped), {s['rows']} rows recorded\n"
        f"  lateness p50 {s['lateness_p50_us']:.1f} µs, p99 {s['lateness_p99_us']:.1f} µs, "
        f"p99.9 {s['lateness_p999_us']:.1f} µs, max {s['lateness_max_us']:.1f} µs; "
        f"between ticks (send, drain, checks) p50 {s['caller_p50_us']:.1f} µs, p99 {s['caller_p99_us']:.1f} µs\n"
        f"  clipped {s['clipped']}, slewed {s['slewed']}, reference faults {s['faults']}, "
        + out.link_summary
        + f"\n  readings: {s['readings']} usable for {s['ticks']} ticks served; left out of reports: "
          f"{s['readings_unknown_tick']} whose tick cannot be known, {s['readings_out_of_range']} out of range"
        + (f"; {s['readings_unrecorded']} not recorded (more than {ReadingQueue.MAX_QUEUED} waiting at once, or "
           "still waiting when the run ended)"
           if s.get("readings_unrecorded") else "")
        + (f"\n  python-can log: {', '.join(f'{k} {v}' for k, v in sorted(s['python_can_log'].items()))}"
           if s["python_can_log"] else "")
        + (f"\n  record: {out.record_path}" if out.record_path else "")
    )
