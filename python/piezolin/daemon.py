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
"""

from __future__ import annotations

import gc
import json
import logging
import math
import os
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from piezolin import protocol as proto
from piezolin import record
from piezolin._native import Phase, RtLoop, Stats, request_realtime
from piezolin.config import Config

log = logging.getLogger("piezolin.daemon")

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
    pass


class BusFailure(RuntimeError):
    pass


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


class LiveControl:
    """The live-control surface: a Unix-domain socket (mode 0600) taking JSON lines.

    ``{"cmd": "move", "y_um": 12.5, "ramp_s": 0.2}`` (or ``"u_v"`` in voltage mode),
    ``{"cmd": "status"}``, ``{"cmd": "stop"}``. Malformed lines get an error reply and change
    nothing. Nothing listens on a network port."""

    def __init__(self, path: str, handle: Any, status: Any, on_stop: Any) -> None:
        self.path = path
        self.handle, self.status, self.on_stop = handle, status, on_stop
        if os.path.exists(path):
            os.unlink(path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        old = os.umask(0o177)
        try:
            self.sock.bind(path)
        finally:
            os.umask(old)
        os.chmod(path, 0o600)
        self.sock.listen(4)
        self.sock.settimeout(0.1)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="piezolin-live", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.sock.close()
        if os.path.exists(self.path):
            os.unlink(self.path)

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            threading.Thread(target=self._client, args=(conn,), daemon=True).start()

    def _client(self, conn: socket.socket) -> None:
        conn.settimeout(0.2)
        buf = b""
        with conn:
            while not self._stop.is_set():
                try:
                    chunk = conn.recv(4096)
                except TimeoutError:
                    continue
                except OSError:
                    return
                if not chunk:
                    return
                buf += chunk
                while b"\n" in buf:
                    line, buf = buf.split(b"\n", 1)
                    reply = self.command(line)
                    try:
                        conn.sendall((json.dumps(reply) + "\n").encode())
                    except OSError:
                        return

    def command(self, line: bytes) -> dict[str, Any]:
        try:
            msg = json.loads(line)
            if not isinstance(msg, dict):
                raise ValueError("a command is a JSON object")
            cmd = msg.get("cmd")
            if cmd == "move":
                target = msg.get("y_um", msg.get("u_v"))
                ramp = msg.get("ramp_s", 0.0)
                if not isinstance(target, (int, float)) or isinstance(target, bool) or not math.isfinite(target):
                    raise ValueError(f"move needs a finite y_um (or u_v), got {target!r}")
                if not isinstance(ramp, (int, float)) or isinstance(ramp, bool):
                    raise ValueError(f"ramp_s must be a number, got {ramp!r}")
                self.handle.command(float(target), float(ramp))  # the loop checks its range
                return {"ok": True}
            if cmd == "status":
                self.handle.touch()
                return {"ok": True, **self.status()}
            if cmd == "stop":
                self.on_stop("stop command")
                return {"ok": True}
            raise ValueError(f"unknown cmd {cmd!r}; use move, status or stop")
        except (ValueError, TypeError) as e:
            return {"ok": False, "error": str(e)}


class SentTicks:
    """Which tick's voltage a displacement reading answers.

    The amplifier samples the sensor when a setpoint arrives, so the reading tagged with the
    sequence number of setpoint k answers the voltage of the setpoint sent before k: the tick
    before it, unless ticks were skipped in between."""

    def __init__(self) -> None:
        self._before = [-1] * 256
        self._last = -1

    def sent(self, index: int) -> None:
        self._before[index & 0xFF] = self._last
        self._last = index

    def answered(self, seq: int) -> int:
        """The tick whose voltage the reading tagged ``seq`` answers (−1: the voltage before
        the first setpoint)."""
        return self._before[seq & 0xFF]


def run(cfg: Config, duration_s: float | None = None, record_path: str | None = None,
        status_stream: Any = None, progress: Any = None) -> Outcome:
    """Runs the daemon until a stop; returns the outcome (the record is written).
    ``progress(elapsed_s)`` is called every status period, off the tick's critical part."""
    d = cfg.daemon
    record_path = record_path or cfg.record.get("path")
    if d.get("rt"):
        for line in request_realtime(80, d.get("cpu")):
            print(f"piezolin run: {line}", file=sys.stderr)
    codec = proto.Codec(d["node_id"])
    rx = proto.Receiver(codec)
    out = Outcome()
    stop_reason: list[tuple[str, int]] = []

    def request_stop(reason: str, code: int = EXIT_OK) -> None:
        if not stop_reason:
            stop_reason.append((reason, code))

    rows_path = record.rows_path_for(record_path) if record_path else None
    if rows_path is not None:
        try:  # before anything is sent: a record that cannot be written stops the start
            rows_path.touch()
        except OSError as e:
            return Outcome(EXIT_CONFIG, f"cannot write the record beside {record_path}: {e}")

    def abandon(out: Outcome) -> Outcome:
        if rows_path is not None:
            rows_path.unlink(missing_ok=True)
        return out

    try:
        logger = can.Logger(cfg.record["can_log"]) if cfg.record.get("can_log") else None
    except (ValueError, OSError) as e:
        return abandon(Outcome(EXIT_CONFIG, f"[record] can_log = {cfg.record['can_log']!r}: {e}"))
    try:
        bus = open_bus(cfg)
    except (can.CanError, OSError, ValueError) as e:
        if logger is not None:
            logger.stop()
        return abandon(Outcome(EXIT_BUS, f"cannot open the bus {cfg.bus}: {e}"))
    old_handlers = {s: signal.signal(s, lambda n, _f: request_stop(f"signal {signal.Signals(n).name}"))
                    for s in (signal.SIGINT, signal.SIGTERM)}
    rt: RtLoop | None = None
    live: LiveControl | None = None
    sent_last = False
    # No cyclic garbage collection on the tick path: a full collection takes milliseconds.
    # The loop's objects die by reference count; collection resumes when the run ends.
    gc_was_enabled = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        _start(bus, codec, rx, d["startup_timeout_s"], logger)
        rt = make_loop(cfg, rows_path)
        live_handle = rt.live_handle()
        if live_handle is not None:
            snapshot: dict[str, Any] = {}
            live = LiveControl(cfg.reference["socket"], live_handle, lambda: dict(snapshot),
                               lambda r: request_stop(r))
        hb_timeout = d["heartbeat_timeout_s"]
        last_hb = time.monotonic()
        y_um = math.nan
        y_tick = -1
        sent = SentTicks()
        started = time.monotonic()
        next_status = started
        status_period = d["status_period_s"]
        while True:
            t = rt.tick(y_um, y_tick)
            if t is None:
                break
            msg = codec.encode(proto.Setpoint((t.code,), t.index & 0xFF))
            try:
                bus.send(msg)
                sent_last = True
                sent.sent(t.index)
            except (can.CanError, OSError) as e:
                sent_last = False
                out.exit_code, out.reason = EXIT_BUS, f"bus send failed: {e}"
                break
            if logger is not None:
                logger(msg)
            try:
                y_new, y_seq, events = _drain(bus, rx, logger)
            except BusFailure as e:
                out.exit_code, out.reason = EXIT_BUS, str(e)
                break
            now = time.monotonic()
            if not math.isnan(y_new):
                y_um = y_new
                y_tick = sent.answered(y_seq)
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
                stall = cfg.reference["stall_timeout_s"]
                age = live_handle.age_s()
                if age > stall:
                    request_stop(f"live source stalled (no command for {age:.1f} s)", EXIT_SAFETY)
            if stop_reason and t.phase == Phase.RUNNING:
                rt.begin_ramp()
            if now >= next_status:
                next_status = now + status_period
                st = rt.stats()
                if st.rows_lost:
                    # The record can no longer be kept (disk full, file size limit): stop
                    # safely rather than run on unrecorded. What was written stays on disk.
                    request_stop(f"the record stopped: {st.rows_lost} rows could not be written", EXIT_SAFETY)
                if live is not None:
                    snapshot.update(st.to_dict(), y_um=y_um)
                if status_stream is not None:
                    _status_line(status_stream, st, t.u_v, y_um)
                if progress is not None:
                    progress(now - started)
        if rt.stats().reference_ended:
            request_stop("reference ended")
        if out.exit_code == EXIT_OK and stop_reason:
            out.reason, out.exit_code = stop_reason[0]
        if out.exit_code != EXIT_BUS:
            _send_quiet(bus, codec.encode(proto.Nmt(proto.NMT_STOP, d["node_id"])), logger)
    except StartupError as e:
        out.exit_code, out.reason = EXIT_STARTUP, str(e)
        _send_quiet(bus, codec.encode(proto.Nmt(proto.NMT_STOP, d["node_id"])), logger)
    finally:
        if gc_was_enabled:
            gc.enable()
        if live is not None:
            live.close()
        for s, h in old_handlers.items():
            signal.signal(s, h)
        if rt is not None:
            done = rt.finish(sent_last)
            out.stats = {**rt.stats().to_dict(), "frame_errors": dict(rx.errors), "frames_lost": rx.lost,
                         "rows": done.rows, "rows_lost": done.lost}
            if out.stats["ring_overflow"]:
                out.failed(f"record ring overflowed: {out.stats['ring_overflow']} rows lost")
            if done.error:
                out.failed(f"{done.error}: {done.lost} rows lost")
            out.stats["lateness_histogram"] = rt.lateness_histogram()
            if record_path and rows_path is not None:
                try:
                    out.record_path = write_record(record_path, rows_path, out, cfg)
                except OSError as e:
                    out.failed(f"the .npz record could not be written ({e}); every row recorded is in {rows_path}: "
                               f"`piezolin recover {rows_path}` makes the record once there is room")
        else:  # stopped before the first tick: nothing to record
            abandon(out)
        if logger is not None:
            logger.stop()
        bus.shutdown()
    return out


def _start(bus: can.BusABC, codec: proto.Codec, rx: proto.Receiver, timeout_s: float, logger: Any) -> None:
    """NMT start, then wait for the amplifier's operational heartbeat."""
    msg = codec.encode(proto.Nmt(proto.NMT_START, codec.node_id))
    try:
        bus.send(msg)
        if logger is not None:
            logger(msg)
    except (can.CanError, OSError) as e:
        raise StartupError(f"bus send failed: {e}") from e
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        m = bus.recv(timeout=0.05)
        if m is None:
            continue
        if logger is not None:
            logger(m)
        f = rx.accept(m)
        if isinstance(f, proto.Heartbeat) and f.state == proto.STATE_OPERATIONAL:
            return
    raise StartupError(
        f"no operational heartbeat from node 0x{codec.node_id:02X} within {timeout_s:g} s; no setpoint was sent"
    )


def _drain(bus: can.BusABC, rx: proto.Receiver, logger: Any) -> tuple[float, int, list[tuple[str, int]]]:
    y = math.nan
    seq = -1
    events: list[tuple[str, int]] = []
    for _ in range(64):  # bounded: a flood cannot starve the tick
        try:
            m = bus.recv(timeout=0.0)
        except (can.CanError, OSError) as e:
            raise BusFailure(f"bus receive failed: {e}") from e
        if m is None:
            break
        if logger is not None:
            logger(m)
        f = rx.accept(m)
        if isinstance(f, proto.Displacement):
            y, seq = f.nm[0] / 1000.0, f.seq
        elif isinstance(f, proto.Heartbeat):
            events.append(("heartbeat", f.state))
        elif isinstance(f, proto.Emcy) and f.error_code != proto.EMCY_NO_ERROR:
            events.append(("emcy", f.error_code))
    return y, seq, events


def _send_quiet(bus: can.BusABC, msg: can.Message, logger: Any) -> None:
    try:
        bus.send(msg)
        if logger is not None:
            logger(msg)
    except (can.CanError, OSError) as e:
        log.warning("could not send %s: %s", msg, e)


def _status_line(stream: Any, st: Stats, u_v: float, y_um: float) -> None:
    stream.write(
        f"\r{st.rate_hz:g} Hz  ticks {st.ticks}  missed {st.missed_ticks}  "
        f"p99 {st.lateness_p99_us:.0f} µs  clipped {st.clipped}  u {u_v:+7.2f} V  y {y_um:+8.3f} µm   "
    )
    stream.flush()


def write_record(path: str | Path, rows_path: Path, out: Outcome, cfg: Config) -> str:
    """The run's ``.npz`` record from its rows file (removed once the record is written)."""
    columns, _ = record.read_rows(rows_path)
    stats = {**out.stats, "exit_code": out.exit_code, "reason": out.reason}
    written = record.write_npz(path, columns, stats, cfg.raw, cfg.model_mode)
    del columns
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
        f"frame errors {sum(s['frame_errors'].values())}, frames lost {s['frames_lost']}"
        + (f"\n  record: {out.record_path}" if out.record_path else "")
    )
