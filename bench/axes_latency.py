"""The daemon's tick with 1, 2 and 4 axes on one CiA 401 module or one piezolin-profile amplifier
over CAN FD (the in-process simulated node, ideal plants), beside a bare clock_nanosleep loop
measured in the same run.

Run: `python bench/axes_latency.py [--seconds 20] [--rate-hz 1000] [--profile cia401|piezolin]`.
For each axis count it
runs `daemon.run` on `[[axis]]` tables (compensated sines, one per axis) and prints the tick
lateness p50/p99, its ratio to the bare loop's p99, the missed ticks, whether every tick has
its row, and the caller's time per tick (from a tick's return to the next call into Rust: the
frames built and sent, the bus drained, the checks; the in-process module answers in the
sender's thread, so this includes its Python and its plants, one per axis).

At 10 kHz (`--rate-hz 10000`) the CiA 401 cycle of four axes is 335 bits, 3.35 Mbit/s, and the
piezolin profile's two CAN FD frames' arbitration alone 68 µs at 1 Mbit/s: the runs declare a
10 Mbit/s link (40 Mbit/s data phase), which no CAN bus is; they measure the daemon, not a bus.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from piezolin import config, daemon, record
from piezolin._native._bench import bare_sleep_loop

SPIN_US = 50.0
AXES = (1, 2, 4)


def axes_config(axes: int, rate_hz: float, profile: str) -> dict[str, object]:
    """``axes`` compensated sines (60 µm at 1 Hz, phases apart) on the in-process node."""
    bitrate = 1_000_000 if rate_hz <= 1000 else 10_000_000
    tables = [{"name": f"a{k}", "model": {"mode": "compensated", "dp": 1.6, "a": 0.9, "b": 0.008, "gamma": 0.008},
               "reference": {"kind": "sine", "amp": 60.0, "freq_hz": 1.0, "phase_rad": 1.5 * k}}
              for k in range(axes)]
    bus: dict[str, object] = {"interface": "piezolin-sim", "channel": f"axes-bench-{axes}", "profile": profile,
                              "ideal": True, "channels": axes, "bitrate": bitrate}
    if profile == "piezolin":
        bus.update(fd=True, data_bitrate=4 * bitrate)
        device: dict[str, object] = {}
    else:
        device = {"profile": "cia401", "input": {"um_per_count": 0.005}, "sync_window_us": round(0.9e6 / rate_hz)}
    return {
        "bus": bus,
        "device": device,
        "daemon": {"rate_hz": rate_hz, "spin_us": SPIN_US},
        "amplifier": {"u_min_v": -80.0, "u_max_v": 80.0},
        "axis": tables,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--rate-hz", type=float, default=1000.0)
    ap.add_argument("--profile", choices=("cia401", "piezolin"), default="cia401")
    args = ap.parse_args()
    rate, secs = args.rate_hz, args.seconds
    tmp = Path(tempfile.mkdtemp(prefix="piezolin-axes-bench-"))
    bare = bare_sleep_loop(rate, int(secs * rate), SPIN_US)
    print(f"{args.profile}, {rate:g} Hz, {secs:g} s per run")
    print(f"{'run':24}{'p50 µs':>8}{'p99 µs':>8}{'p99/bare':>9}{'missed':>14}{'complete':>9}"
          f"{'caller p50 µs':>14}{'caller p99 µs':>14}")
    of = f"{bare['missed']}/{bare['ticks'] + bare['missed']}"
    print(f"{'bare clock_nanosleep':24}{bare['p50_us']:8.1f}{bare['p99_us']:8.1f}{'':9}{of:>14}")
    for axes in AXES:
        path = tmp / f"axes{axes}.npz"
        out = daemon.run(config.parse(axes_config(axes, rate, args.profile)), duration_s=secs, record_path=str(path))
        st = out.stats
        with record.open_record(path) as rec:
            index = rec["index"]
            complete = bool(index[0] == 0 and np.all(np.diff(index.astype(np.int64)) == 1))
            of = f"{st['missed_ticks']}/{rec.rows}"
        print(f"{f'{axes} ' + ('axes' if axes > 1 else 'axis'):24}{st['lateness_p50_us']:8.1f}"
              f"{st['lateness_p99_us']:8.1f}{st['lateness_p99_us'] / max(bare['p99_us'], 1e-9):9.2f}{of:>14}"
              f"{str(complete):>9}{st['caller_p50_us']:14.1f}{st['caller_p99_us']:14.1f}  (exit {out.exit_code})")


if __name__ == "__main__":
    main()
