"""``piezolin run``: the real-time compensator daemon.

The tick's timing belongs to Rust (``RtLoop``): each ``tick()`` waits for the next absolute
deadline with the GIL released and returns the DAC code to send. This thread then hands the
setpoint frame to python-can, drains whatever the amplifier sent (displacements, heartbeats,
EMCY) without blocking, and checks the stop conditions. One thread owns the bus, so nothing
contends for the GIL on the tick path. (The other design, a Rust thread owning the deadlines
and calling into Python per tick, measured the same lateness on the same work
(``bench/daemon_latency.py``), but Python runs signal handlers only on the main thread, which
would then sit blocked in the join: SIGINT/SIGTERM would wait for the run to end.)

Stops: SIGINT/SIGTERM, the duration, the end of a file reference or a ``stop`` command ramp to
0 V over the safe ramp, send NMT stop and exit 0. A lost heartbeat, an EMCY or a stalled live
source do the same and exit 1 with the reason. A failed send stops sending at once and exits
4 with python-can's error. The record is written after every kind of stop; the rows are on
disk all along (``piezolin.record``).

A run is a ``_Session``: ``open`` (rows file, CAN log, bus), ``start`` (the amplifier up),
``loop`` (the ticks), ``stop`` (the amplifier down, the record written). Every frame goes
through its ``Link`` (``piezolin.link``), which logs it; which tick a reading answers is
``piezolin.alignment``'s.
"""

from __future__ import annotations

import contextlib
import gc
import math
import signal
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from piezolin import protocol as proto
from piezolin import record
from piezolin._native import LiveHandle, Phase, RtLoop, Stats, request_realtime
from piezolin.alignment import SentTicks
from piezolin.config import Config
from piezolin.link import BusFailure, Link
from piezolin.live import LiveControl

EXIT_OK, EXIT_SAFETY, EXIT_CONFIG, EXIT_STARTUP, EXIT_BUS = 0, 1, 2, 3, 4


@dataclass
class Outcome:
    exit_code: int = EXIT_OK
    reason: str = ""
    stats: dict[str, Any] = field(default_factory=dict)
    record_path: str | None = None

    def failed(self, reason: str) -> None:
        """A failure found after the stop (the record's): exit non-zero, reason appended."""
        self.exit_code = self.exit_code or EXIT_SAFETY
        self.reason = f"{self.reason}; {reason}" if self.reason else reason


class StartupError(RuntimeError):
    """The amplifier did not come up: no setpoint was sent."""


def make_loop(cfg: Config, rows_path: Path | None) -> RtLoop:
    """The real-time loop for ``cfg``, streaming its rows to ``rows_path`` (None: counted only)."""
    return RtLoop(
        config=cfg.loop, rows_path=rows_path,
        rows_metadata=record.rows_metadata(cfg.raw, cfg.model_mode) if rows_path is not None else "",
    )


def open_bus(cfg: Config) -> can.BusABC:
    kwargs = dict(cfg.bus)
    kwargs.setdefault("ignore_config", True)
    return can.Bus(**kwargs)


def run(cfg: Config, duration_s: float | None = None, record_path: str | None = None,
        status_stream: Any = None, progress: Any = None) -> Outcome:
    """Runs the daemon until a stop; returns the outcome (the record is written).
    ``progress(elapsed_s)`` is called every status period, off the tick's critical part."""
    d = cfg.daemon
    if d.get("rt"):
        for line in request_realtime(80, d.get("cpu")):
            print(f"piezolin run: {line}", file=sys.stderr)
    try:
        session = _Session.open(cfg, record_path or cfg.record.get("path"))
    except _Refused as e:
        return e.outcome
    try:
        with _stop_signals(session.request_stop), _no_cyclic_gc():
            try:
                session.start()
                session.loop(duration_s, status_stream, progress)
            except StartupError as e:
                session.out.exit_code, session.out.reason = EXIT_STARTUP, str(e)
    finally:
        session.stop()
    return session.out


class _Refused(Exception):
    """The run did not open: nothing was sent; ``outcome`` says why."""

    def __init__(self, outcome: Outcome) -> None:
        super().__init__(outcome.reason)
        self.outcome = outcome


@contextlib.contextmanager
def _stop_signals(request_stop: Callable[[str], None]) -> Iterator[None]:
    """SIGINT and SIGTERM request the safe stop while the run lasts."""
    old = {s: signal.signal(s, lambda n, _f: request_stop(f"signal {signal.Signals(n).name}"))
           for s in (signal.SIGINT, signal.SIGTERM)}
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
    """One run: ``open`` (the record's rows file, the CAN log, the bus), ``start`` (the
    amplifier operational, the real-time loop made), ``loop`` (the ticks until a stop),
    ``stop`` (the amplifier stopped, the record written, everything closed)."""

    def __init__(self, cfg: Config, record_path: str | None, rows_path: Path | None, link: Link) -> None:
        self.cfg = cfg
        self.record_path = record_path
        self.rows_path = rows_path
        self.link = link
        self.out = Outcome()
        self.rt: RtLoop | None = None
        self.live_handle: LiveHandle | None = None
        self.live: LiveControl | None = None
        #: What the live socket's ``status`` answers, refreshed every status period.
        self.snapshot: dict[str, Any] = {}
        #: Whether the last tick's setpoint reached the bus.
        self.sent_last = False
        self.readings = _Readings()
        self._stop_reason: tuple[str, int] | None = None

    @classmethod
    def open(cls, cfg: Config, record_path: str | None) -> _Session:
        """Opens what the run writes to and the bus; ``_Refused`` (nothing left behind) if any
        of them cannot be opened."""
        rows_path = record.rows_path_for(record_path) if record_path else None
        if rows_path is not None:
            try:  # before anything is sent: a record that cannot be written stops the start
                rows_path.touch()
            except OSError as e:
                raise _Refused(Outcome(EXIT_CONFIG, f"cannot write the record beside {record_path}: {e}")) from e

        def refuse(out: Outcome) -> _Refused:
            if rows_path is not None:
                rows_path.unlink(missing_ok=True)
            return _Refused(out)

        try:
            logger = can.Logger(cfg.record["can_log"]) if cfg.record.get("can_log") else None
        except (ValueError, OSError) as e:
            raise refuse(Outcome(EXIT_CONFIG, f"[record] can_log = {cfg.record['can_log']!r}: {e}")) from e
        try:
            bus = open_bus(cfg)
        except (can.CanError, OSError, ValueError) as e:
            if logger is not None:
                logger.stop()
            raise refuse(Outcome(EXIT_BUS, f"cannot open the bus {cfg.bus}: {e}")) from e
        return cls(cfg, record_path, rows_path, Link(bus, proto.Codec(cfg.daemon["node_id"]), logger))

    def request_stop(self, reason: str, code: int = EXIT_OK) -> None:
        """Asks for the safe stop; the first reason given is the run's."""
        if self._stop_reason is None:
            self._stop_reason = (reason, code)

    def start(self) -> None:
        """NMT start, the amplifier's operational heartbeat awaited (``StartupError`` if none
        comes within the startup timeout), then the real-time loop and the live socket."""
        link, timeout_s = self.link, self.cfg.daemon["startup_timeout_s"]
        node_id = link.codec.node_id
        try:
            link.send(proto.Nmt(proto.NMT_START, node_id))
            end = time.monotonic() + timeout_s
            while True:
                if time.monotonic() >= end:
                    raise StartupError(
                        f"no operational heartbeat from node 0x{node_id:02X} within {timeout_s:g} s; no setpoint was sent"
                    )
                m = link.recv(0.05)
                if m is None:
                    continue
                f = link.rx.accept(m)
                if isinstance(f, proto.Heartbeat) and f.state == proto.STATE_OPERATIONAL:
                    break
        except BusFailure as e:
            raise StartupError(str(e)) from e
        except (can.CanError, OSError) as e:
            raise StartupError(f"bus send failed: {e}") from e
        self.rt = make_loop(self.cfg, self.rows_path)
        self.live_handle = self.rt.live_handle()
        if self.live_handle is not None:
            self.live = LiveControl(self.cfg.reference["socket"], self.live_handle, lambda: dict(self.snapshot),
                                    lambda r: self.request_stop(r))

    def loop(self, duration_s: float | None, status_stream: Any, progress: Any) -> None:
        """Ticks until the loop ends (after the safe ramp) or the bus fails; the outcome's
        exit code and reason are set."""
        rt, link, out, cfg = self.rt, self.link, self.out, self.cfg
        assert rt is not None
        d = cfg.daemon
        live_handle = self.live_handle
        stall = cfg.reference["stall_timeout_s"]
        hb_timeout = d["heartbeat_timeout_s"]
        status_period = d["status_period_s"]
        request_stop = self.request_stop
        last_hb = time.monotonic()
        y_um = math.nan
        y_tick = -1
        y_flags = 0
        sent = SentTicks()
        readings = self.readings
        started = time.monotonic()
        next_status = started
        while True:
            t = rt.tick(y_um, y_tick, y_flags)
            if t is None:
                break
            try:
                link.send(proto.Setpoint((t.code,), t.index % proto.SEQ_MODULUS))
                self.sent_last = True
                sent.sent(t.index)
            except (can.CanError, OSError) as e:
                self.sent_last = False
                out.exit_code, out.reason = EXIT_BUS, f"bus send failed: {e}"
                break
            try:
                y_new, y_seq, events = link.drain()
            except BusFailure as e:
                out.exit_code, out.reason = EXIT_BUS, str(e)
                break
            now = time.monotonic()
            if not math.isnan(y_new):
                y_um = y_new
                y_tick, y_flags = readings.classify(y_new, sent.answered(y_seq))
            for kind, value in events:
                if kind == "heartbeat":
                    last_hb = now
                    if value != proto.STATE_OPERATIONAL:
                        request_stop(f"amplifier left operational state (NMT state 0x{value:02X})", EXIT_SAFETY)
                elif kind == "emcy":
                    request_stop(f"EMCY 0x{value:04X} from the amplifier", EXIT_SAFETY)
            if now - last_hb > hb_timeout:
                request_stop(f"heartbeat lost (none for {now - last_hb:.3f} s)", EXIT_SAFETY)
            if duration_s is not None and now - started >= duration_s:
                request_stop("duration reached")
            if live_handle is not None:
                age = live_handle.age_s()
                if age > stall:
                    request_stop(f"live source stalled (no command for {age:.1f} s)", EXIT_SAFETY)
            if self._stop_reason is not None and t.phase == Phase.RUNNING:
                rt.begin_ramp()
            if now >= next_status:
                next_status = now + status_period
                st = rt.stats()
                if st.rows_lost:
                    # The record can no longer be kept (disk full, file size limit): stop
                    # safely rather than run on unrecorded. What was written stays on disk.
                    request_stop(f"the record stopped: {st.rows_lost} rows could not be written", EXIT_SAFETY)
                if self.live is not None:
                    self.snapshot.update(st.to_dict(), y_um=y_um)
                if status_stream is not None:
                    _status_line(status_stream, st, t.u_v, y_um)
                if progress is not None:
                    progress(now - started)
        if rt.stats().reference_ended:
            request_stop("reference ended")
        if out.exit_code == EXIT_OK and self._stop_reason is not None:
            out.reason, out.exit_code = self._stop_reason

    def stop(self) -> None:
        """NMT stop (unless the bus failed), then the record from the loop's rows (none if no
        tick ran), then the live socket, the CAN log and the bus closed."""
        out, link, rt = self.out, self.link, self.rt
        if out.exit_code != EXIT_BUS:
            link.send_quiet(proto.Nmt(proto.NMT_STOP, link.codec.node_id))
        if self.live is not None:
            self.live.close()
        if rt is not None:
            done = rt.finish(self.sent_last)
            out.stats = {**rt.stats().to_dict(), "frame_errors": dict(link.rx.errors), "frames_lost": link.rx.lost,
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


class _Readings:
    """Counts the readings the daemon took in: those it could use, those whose tick cannot
    be known and those at the sensor's out-of-range value (both flagged in the record)."""

    def __init__(self) -> None:
        self.fresh = self.unknown_tick = self.out_of_range = 0

    def classify(self, y_um: float, answered: int | None) -> tuple[int, int]:
        """The ``y_tick`` and reading flags to record for a new reading ``y_um`` answering the
        tick ``answered`` (None: cannot be known)."""
        flags = 0
        if answered is None:
            flags |= record.Y_UNKNOWN_TICK
            self.unknown_tick += 1
        if round(y_um * 1000.0) in proto.NM_OUT_OF_RANGE:
            flags |= record.Y_OUT_OF_RANGE
            self.out_of_range += 1
        if not flags:
            self.fresh += 1
        return (-1 if answered is None else answered), flags

    def stats(self) -> dict[str, int]:
        return {"readings": self.fresh, "readings_unknown_tick": self.unknown_tick,
                "readings_out_of_range": self.out_of_range}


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
        f"p99.9 {s['lateness_p999_us']:.1f} µs, max {s['lateness_max_us']:.1f} µs\n"
        f"  clipped {s['clipped']}, slewed {s['slewed']}, reference faults {s['faults']}, "
        f"frame errors {sum(s['frame_errors'].values())}, frames lost {s['frames_lost']}\n"
        f"  readings: {s['readings']} usable for {s['ticks']} ticks served; left out of reports: "
        f"{s['readings_unknown_tick']} whose tick cannot be known, {s['readings_out_of_range']} out of range"
        + (f"\n  record: {out.record_path}" if out.record_path else "")
    )
