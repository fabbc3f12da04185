"""End-to-end latency benchmark of the daemon, beside a bare clock_nanosleep loop measured in
the same run.

Run: `python bench/daemon_latency.py [--seconds 60]`. It measures, one after the other:
  1. a bare periodic clock_nanosleep loop (Rust, no work, the daemon's scheduler and skip
     policy) at 1 kHz and 10 kHz,
  2. `piezolin run` over socketcand against `piezolin plant` (separate processes) at 1 kHz and
     at 10 kHz, and at 10 kHz again with each process pinned to a CPU of its own (the daemon's
     `--cpu`, the plant's `--cpu`; on a machine with two CPUs or more),
  3. the daemon at 10 kHz on the in-process plant's bus (``piezolin-sim``),
  4. the two ways a tick can reach the bus, on the same per-tick work (a setpoint sent on the
     in-process plant's bus, its answer drained): a Python thread waiting on the
     Rust deadline with the GIL released (the daemon's design) and a Rust thread calling into
     Python per tick,
and prints tick-lateness p50/p99/max, missed ticks and record completeness for each, with the
p99 ratio to the bare loop at the same rate (goal: within 1.5x).
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import can
import numpy as np

from piezolin import config, daemon, sim
from piezolin._native._bench import bare_sleep_loop, callback_loop
from piezolin.profiles.piezolin import frames
from piezolin.profiles.piezolin.link import PiezolinLink

SPIN_US = 50.0
#: The simulated transports have no bit timing. A setpoint and its displacement answer take
#: 210 bits per tick with worst-case stuffing (docs/design.md §4): 10 kHz is 210 % of a 1 Mbit/s
#: classic CAN bus, which the daemon refuses. These runs declare a 5 Mbit/s link (42 %), which no
#: classic CAN bus is: they measure the daemon, not a bus.
SIM_BITRATE = 5_000_000
CFG = """[bus]
{bus}
bitrate = {bitrate}
[daemon]
rate_hz = {rate}
spin_us = 50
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


def rows_ok(path: Path) -> tuple[int, bool]:
    with np.load(path) as z:
        idx = z["index"]
        return int(idx.size), bool(idx[0] == 0 and np.all(np.diff(idx) == 1))


def socketcand_run(tmp: Path, rate: int, secs: float,
                   cpus: tuple[int, int] | None = None) -> tuple[dict[str, Any], int, bool, int]:
    """`piezolin run` against `piezolin plant`, separate processes, pinned to ``cpus`` (the
    daemon's, the plant's) if given; (stats, rows, complete, exit)."""
    daemon_pin, plant_pin = ((), ()) if cpus is None else (("--cpu", str(cpus[0])), ("--cpu", str(cpus[1])))
    name = f"sock{rate}" + ("" if cpus is None else "pinned")
    cfg_path, rec = tmp / f"{name}.toml", tmp / f"{name}.npz"
    with sim.PlantProcess(*plant_pin, max_seconds=secs + 60) as plant:
        bus = f'interface = "socketcand"\nchannel = "can0"\nhost = "127.0.0.1"\nport = {plant.port}\ntcp_tune = true'
        cfg_path.write_text(CFG.format(bus=bus, rate=rate, bitrate=SIM_BITRATE))
        r = subprocess.run([sys.executable, "-m", "piezolin", "run", str(cfg_path), "--quiet", "--duration",
                            str(secs), "--record", str(rec), *daemon_pin], capture_output=True, text=True)
    if not rec.exists():
        sys.exit(f"piezolin run wrote no record (exit {r.returncode}): {r.stderr}")
    with np.load(rec) as z:
        st = json.loads(str(z["stats_json"]))
    return (st, *rows_ok(rec), r.returncode)


def design_comparison(rate: float, secs: float) -> dict[str, dict[str, float]]:
    """Both tick-to-bus designs on the same work; lateness at wake-up and at the call."""
    out = {}
    bus = can.Bus(interface="piezolin-sim", channel="bench-design", ignore_config=True)
    link = PiezolinLink(bus, frames.DEFAULT_NODE_ID, startup_timeout_s=2.0)
    link.start(lambda: False)

    def work(index: int) -> None:
        link.send(link.codec.encode(frames.Setpoint((index % 4000,), index % frames.SEQ_MODULUS)))
        link.drain(0.5 / rate)  # half a period, as the daemon (daemon.DRAIN_SHARE)

    gc.disable()
    try:
        for name, rust_thread in (("Python thread waits on the Rust deadline", False),
                                  ("Rust thread calls into Python per tick", True)):
            out[name] = callback_loop(rate, int(secs * rate), work, SPIN_US, rust_thread)
    finally:
        gc.enable()
        link.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    args = ap.parse_args()
    secs = args.seconds
    tmp = Path(tempfile.mkdtemp(prefix="piezolin-bench-"))
    # As long as the daemon's runs: this VM's latency comes in bursts, and a shorter window
    # would miss them.
    bare = {rate: bare_sleep_loop(rate, int(secs * rate), SPIN_US) for rate in (1000.0, 10_000.0)}

    results = []
    for sock_rate in (1000, 10_000):
        st, n, complete, code = socketcand_run(tmp, sock_rate, secs)
        results.append((f"{sock_rate // 1000} kHz, socketcand, separate processes", float(sock_rate), st, n, complete,
                        code))
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) >= 2:
        st, n, complete, code = socketcand_run(tmp, 10_000, secs, (cpus[0], cpus[1]))
        results.append((f"10 kHz, socketcand, on CPUs {cpus[0]} and {cpus[1]}", 10_000.0, st, n, complete, code))

    cfg_path = tmp / "virt.toml"
    cfg_path.write_text(CFG.format(bus='interface = "piezolin-sim"\nchannel = "bench10k"', rate=10_000,
                                  bitrate=SIM_BITRATE))
    rec = tmp / "virt.npz"
    out = daemon.run(config.load(cfg_path), duration_s=secs, record_path=str(rec))
    results.append(("10 kHz, piezolin-sim bus, plant in-process", 10_000.0, out.stats, *rows_ok(rec), out.exit_code))

    design_secs = min(secs, 10.0)
    designs = design_comparison(10_000.0, design_secs)

    print(f"{'run':44}{'p50 µs':>8}{'p99 µs':>8}{'max µs':>8}{'missed':>14}{'rows':>9}{'complete':>9}{'p99/bare':>9}")
    for bare_rate, b in bare.items():
        of = f"{b['missed']}/{b['ticks'] + b['missed']}"
        print(f"{'bare clock_nanosleep ' + f'{bare_rate / 1000:g} kHz':44}{b['p50_us']:8.1f}{b['p99_us']:8.1f}"
              f"{b['max_us']:8.1f}{of:>14}")
    for name, rate, st, n, complete, code in results:
        ratio = st["lateness_p99_us"] / max(bare[rate]["p99_us"], 1e-9)
        of = f"{st['missed_ticks']}/{n}"
        print(f"{name:44}{st['lateness_p50_us']:8.1f}{st['lateness_p99_us']:8.1f}{st['lateness_max_us']:8.1f}"
              f"{of:>14}{n:9d}{str(complete):>9}{ratio:9.2f}  (exit {code})")
    print(f"\ndesign comparison, 10 kHz, {design_secs:g} s each: lateness at wake-up | deadline to the call with the GIL")
    for name, d in designs.items():
        of = f"{d['missed']}/{d['ticks'] + d['missed']}"
        print(f"{name:44}{d['p50_us']:8.1f}{d['p99_us']:8.1f}{d['max_us']:8.1f}{of:>14}   |"
              f"{d['call_p50_us']:8.1f}{d['call_p99_us']:8.1f}{d['call_max_us']:8.1f}")


if __name__ == "__main__":
    main()
