"""End-to-end latency benchmark of the daemon, beside a bare clock_nanosleep loop measured in
the same run.

Run: `python bench/daemon_latency.py [--seconds 60]`. It measures, one after the other:
  1. a bare periodic clock_nanosleep loop (Rust, no work) at 1 kHz and 10 kHz,
  2. `piezolin run` at 1 kHz over socketcand against `piezolin plant` (separate processes),
  3. the daemon at 10 kHz on python-can's virtual bus with the plant in the same process,
and prints tick-lateness p50/p99/max, missed ticks and record completeness for each, with the
p99 ratio to the bare loop at the same rate (goal: within 1.5×).
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from piezolin import config, daemon, sim
from piezolin._native import bare_sleep_loop

CFG = """[bus]
{bus}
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    args = ap.parse_args()
    secs = args.seconds
    tmp = Path(tempfile.mkdtemp(prefix="piezolin-bench-"))
    results = []
    bare = {rate: bare_sleep_loop(rate, int(min(secs, 10) * rate), 50.0) for rate in (1000.0, 10_000.0)}

    plant = subprocess.Popen([sys.executable, "-m", "piezolin", "plant", "--port", "0", "--max-seconds", str(secs + 60)],
                             stdout=subprocess.PIPE, text=True)
    assert plant.stdout is not None
    port = int(plant.stdout.readline().split("127.0.0.1:")[1].split()[0])
    cfg_path = tmp / "sock.toml"
    cfg_path.write_text(CFG.format(bus=f'interface = "socketcand"\nchannel = "can0"\nhost = "127.0.0.1"\nport = {port}\ntcp_tune = true', rate=1000))
    rec = tmp / "sock.npz"
    r = subprocess.run([sys.executable, "-m", "piezolin", "run", str(cfg_path), "--quiet", "--duration", str(secs),
                        "--record", str(rec)], capture_output=True, text=True)
    plant.send_signal(signal.SIGTERM)
    plant.wait(10)
    with np.load(rec) as z:
        st = json.loads(str(z["stats_json"]))
    results.append(("1 kHz, socketcand, separate processes", 1000.0, st, *rows_ok(rec), r.returncode))

    cfg_path = tmp / "virt.toml"
    cfg_path.write_text(CFG.format(bus='interface = "virtual"\nchannel = "bench10k"', rate=10_000))
    rec = tmp / "virt.npz"
    with sim.VirtualPlant(sim.PlantNode(sim.Plant()), channel="bench10k"):
        out = daemon.run(config.load(cfg_path), duration_s=secs, record_path=str(rec))
    results.append(("10 kHz, virtual bus, plant in-process", 10_000.0, out.stats, *rows_ok(rec), out.exit_code))

    print(f"{'run':40}{'p50 µs':>9}{'p99 µs':>9}{'max µs':>9}{'missed':>8}{'rows':>9}{'complete':>10}{'p99/bare':>10}")
    for rate, (p50, p99, mx) in bare.items():
        print(f"{'bare clock_nanosleep ' + f'{rate / 1000:g} kHz':40}{p50:9.1f}{p99:9.1f}{mx:9.1f}")
    for name, rate, st, n, complete, code in results:
        ratio = st["lateness_p99_us"] / max(bare[rate][1], 1e-9)
        print(f"{name:40}{st['lateness_p50_us']:9.1f}{st['lateness_p99_us']:9.1f}{st['lateness_max_us']:9.1f}"
              f"{st['missed_ticks']:8d}{n:9d}{str(complete):>10}{ratio:10.2f}  (exit {code})")


if __name__ == "__main__":
    main()
