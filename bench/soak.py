"""Soak: ``piezolin run`` for a long time, as a service runs it (issue #23). Not part of
``make test``.

Two runs, one after the other, each a separate ``piezolin run`` process under a fake service
manager (``$NOTIFY_SOCKET``, ``$WATCHDOG_USEC``) with a control socket (``[daemon] socket``):

1. 10 kHz against the in-process plant (``[bus] interface = "piezolin-sim"``),
2. 1 kHz over socketcand against a ``piezolin plant`` process,

both the ideal plant behind its true model: what ``piezolin report`` finds measures the
daemon's timekeeping over the hour, not the static model's creep (which over an hour smears
the loop of the default plant).

Every ``--sample-s`` (a minute) it prints the daemon's resident memory (and the plant
process's), and what ``piezolin status`` says (ticks, missed ticks, rows recorded); memory
grows until the record ring's 16 MiB have been written through once (``RING_ROWS``; with
``--rt``, ``mlockall`` makes them resident at once), flat after. At the end:
rows recorded against ticks, missed ticks, the lateness quantiles, the largest gap between two
watchdog keep-alives, and ``piezolin report`` on the record.

    .venv/bin/python bench/soak.py [--minutes 60] [--only 10k-sim|1k-socketcand] [--dir /tmp] [--keep]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from piezolin import record, sim, status

#: The daemon's configuration (``str.format`` keys: bus, rate, socket).
CFG = """[bus]
{bus}

[daemon]
rate_hz = {rate}
socket = "{socket}"
status_period_s = 0.5
# A plant process on a shared machine pauses now and then: ride out its heartbeat's gaps.
heartbeat_timeout_s = 2.0
startup_timeout_s = 5.0

[amplifier]
u_min_v = -80.0
u_max_v = 80.0

[model]
mode = "compensated"
dp = 1.6
a = 0.9
b = 0.008
gamma = 0.008

[reference]
kind = "sine"
amp = 60.0
freq_hz = 1.0
"""
#: The simulated bus has no bit timing: 5 Mbit/s lets 10 kHz pass the bus-load check.
SIM_BUS = 'interface = "piezolin-sim"\nchannel = "soak"\nideal = true\nbitrate = 5000000'
SOCKETCAND_BUS = 'interface = "socketcand"\nchannel = "can0"\nhost = "127.0.0.1"\nport = {port}\ntcp_tune = true'
#: The service manager's watchdog period for the runs [µs].
WATCHDOG_USEC = 2_000_000
#: The record ring's rows (docs/design.md, "The record"): 16 MiB whose pages become resident as
#: the first rows pass through them, 26 s at 10 kHz, 4.4 min at 1 kHz. Memory is judged after.
RING_ROWS = 1 << 18


@dataclass
class Manager:
    """A fake service manager on ``path``: the keep-alives' receive times [s], and when READY=1
    and STOPPING=1 came."""

    path: Path
    pings: list[float] = field(default_factory=list)
    ready_at: float | None = None
    stopping_at: float | None = None

    def __post_init__(self) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(self.path))
        self.sock.settimeout(0.5)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            now = time.monotonic()
            lines = data.decode().split("\n")
            if "READY=1" in lines:
                self.ready_at = now
            if "STOPPING=1" in lines and self.stopping_at is None:
                self.stopping_at = now
            if "WATCHDOG=1" in lines:
                self.pings.append(now)

    def max_gap_s(self) -> float:
        """The largest gap between keep-alives from READY=1 to STOPPING=1 [s]."""
        end = self.stopping_at if self.stopping_at is not None else time.monotonic()
        times = [t for t in self.pings if t <= end] + [end]
        return max((b - a for a, b in zip(times, times[1:])), default=float("nan"))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.sock.close()


def rss_mb(pid: int) -> float:
    """Resident memory of process ``pid`` [MB] (``/proc/PID/status``)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def soak(name: str, rate_hz: float, bus: str, minutes: float, sample_s: float, work: Path,
         plant: sim.PlantProcess | None) -> dict[str, Any]:
    """One run of ``minutes``; what it measured."""
    sock, rec = work / f"{name}.sock", work / f"{name}.npz"
    cfg = work / f"{name}.toml"
    cfg.write_text(CFG.format(bus=bus, rate=rate_hz, socket=sock))
    manager = Manager(work / f"{name}.notify")
    env = {**os.environ, "NOTIFY_SOCKET": str(manager.path), "WATCHDOG_USEC": str(WATCHDOG_USEC)}
    proc = subprocess.Popen([sys.executable, "-m", "piezolin", "run", str(cfg), "--quiet", "--duration",
                             str(minutes * 60), "--record", str(rec)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)
    samples: list[tuple[float, float, float, dict[str, Any]]] = []
    print(f"\n{name}: {rate_hz:g} Hz for {minutes:g} min (pid {proc.pid})", flush=True)
    print(f"  {'min':>5} {'daemon RSS MB':>13} {'plant RSS MB':>12} {'ticks':>10} {'missed':>8} {'rows':>10} "
          f"{'p99 µs':>7}", flush=True)
    try:
        end = time.monotonic() + 120
        while manager.ready_at is None:
            if proc.poll() is not None or time.monotonic() > end:
                raise RuntimeError(f"{name}: the daemon did not become ready: {proc.communicate()[1][-2000:]}")
            time.sleep(0.1)
        started = manager.ready_at
        next_sample = started + min(10.0, sample_s)  # a first sample once it has settled
        while proc.poll() is None:
            now = time.monotonic()
            if now >= next_sample:
                try:
                    s = status.ask(str(sock))
                except status.NoDaemon:
                    break  # the run is ending
                row = ((now - started) / 60, rss_mb(proc.pid), rss_mb(plant.proc.pid) if plant else float("nan"), s)
                samples.append(row)
                print(f"  {row[0]:5.1f} {row[1]:13.1f} {row[2]:12.1f} {s['ticks']:10d} {s['missed_ticks']:8d} "
                      f"{s['rows']:10d} {s['lateness_p99_us']:7.0f}", flush=True)
                next_sample += sample_s
            time.sleep(0.2)
        out, err = proc.communicate(timeout=600)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=60)
        manager.close()
    if proc.returncode != 0:
        raise RuntimeError(f"{name}: piezolin run exited {proc.returncode}: {err[-2000:]}")
    with record.open_record(rec) as r:
        st = dict(r.stats)
        rows = r.rows
        contiguous = rows > 0 and int(r["index"][0]) == 0 and int(r["index"][-1]) == rows - 1
    report_dir = work / f"{name}-report"
    rep = subprocess.run([sys.executable, "-m", "piezolin", "report", str(rec), "--out", str(report_dir)],
                         capture_output=True, text=True, timeout=3600)
    if rep.returncode != 0:
        raise RuntimeError(f"{name}: piezolin report exited {rep.returncode}: {rep.stderr[-2000:]}")
    metrics = json.loads(rep.stdout)[rec.stem]
    rss = [x[1] for x in samples]
    # Memory once the record ring has been written through (``RING_ROWS``) against the last sample.
    settled = next((i for i, x in enumerate(samples) if x[3]["ticks"] + x[3]["missed_ticks"] >= RING_ROWS), None)
    return {
        "name": name, "rate_hz": rate_hz, "minutes": minutes, "reason": st["reason"], "rows": rows,
        "ticks": st["ticks"], "missed_ticks": st["missed_ticks"], "rows_lost": st["rows_lost"],
        "ring_overflow": st["ring_overflow"], "every_tick_recorded": contiguous and rows == st["ticks"] + st["missed_ticks"],
        "lateness_us": {q: st[f"lateness_{q}_us"] for q in ("p50", "p99", "p999", "max")},
        "rss_mb": rss,
        "rss_mb_per_min_once_the_ring_is_full": ((rss[-1] - rss[settled]) / (samples[-1][0] - samples[settled][0])
                                                 if settled is not None and samples[-1][0] > samples[settled][0]
                                                 else None),
        "watchdog_max_gap_s": manager.max_gap_s(), "watchdog_pings": len(manager.pings),
        "report": {k: metrics[k] for k in ("hysteresis_percent", "phase_lag_deg", "gain", "rmse_um") if k in metrics},
        "summary": out.strip().splitlines(),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=60.0, help="each run's length [min] (default 60)")
    ap.add_argument("--sample-s", type=float, default=60.0, help="how often memory and status are sampled [s]")
    ap.add_argument("--only", choices=("10k-sim", "1k-socketcand"), default=None, help="one of the two runs")
    ap.add_argument("--dir", default=None, help="where the records go (default: a temporary directory)")
    ap.add_argument("--keep", action="store_true", help="keep the records and reports")
    args = ap.parse_args()
    if not args.minutes > 0 or not args.sample_s > 0:
        ap.error(f"--minutes and --sample-s must be > 0, got {args.minutes} and {args.sample_s}")
    work = Path(tempfile.mkdtemp(prefix="piezolin-soak-", dir=args.dir))
    need_gb = args.minutes * 60 * 10_000 * (64 + 59) / 1e9 * 1.1  # the 10 kHz rows file and its .npz
    if shutil.disk_usage(work).free / 1e9 < need_gb:
        print(f"{work}: less than the {need_gb:.1f} GB the 10 kHz record needs", file=sys.stderr)
        return 2
    results = []
    try:
        if args.only in (None, "10k-sim"):
            results.append(soak("10k-sim", 10_000, SIM_BUS, args.minutes, args.sample_s, work, None))
        if args.only in (None, "1k-socketcand"):
            with sim.PlantProcess("--ideal", "--rate-hz", "1000", max_seconds=args.minutes * 60 + 600) as plant:
                results.append(soak("1k-socketcand", 1000, SOCKETCAND_BUS.format(port=plant.port), args.minutes,
                                    args.sample_s, work, plant))
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    for r in results:
        print(f"\n{r['name']}: {r['minutes']:g} min at {r['rate_hz']:g} Hz, stopped: {r['reason']}")
        print(f"  rows {r['rows']} = ticks {r['ticks']} + missed {r['missed_ticks']}: {r['every_tick_recorded']} "
              f"(rows lost {r['rows_lost']}, ring overflow {r['ring_overflow']})")
        lat = r["lateness_us"]
        print(f"  lateness p50 {lat['p50']:.1f} µs, p99 {lat['p99']:.1f} µs, p99.9 {lat['p999']:.1f} µs, "
              f"max {lat['max']:.1f} µs")
        if r["rss_mb"]:
            slope = r["rss_mb_per_min_once_the_ring_is_full"]
            print(f"  daemon RSS {', '.join(f'{x:.1f}' for x in r['rss_mb'])} MB"
                  + (f" ({slope:+.3f} MB/min once the record ring is full)" if slope is not None else ""))
        print(f"  watchdog: {r['watchdog_pings']} keep-alives, largest gap {r['watchdog_max_gap_s'] * 1e3:.0f} ms "
              f"(WATCHDOG_USEC {WATCHDOG_USEC / 1e6:g} s: at most {WATCHDOG_USEC / 2e6:g} s allowed)")
        print("  piezolin report: " + ", ".join(f"{k} {v:.4g}" for k, v in r["report"].items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
