"""Issue 22's two-axis goals through the daemon: ``python bench/xy_daemon.py [--draws 1]
[--first-seed 0] [--profile piezolin] [--rate-hz 5000] [--hold-s 20] [--lines 60]
[--line-rate-hz 10] [--range-um 60] [--coupling-percent 5]``.

For each seed, ``piezolin demo --xy``'s rig (``piezolin.demo.xy.XyRig``) on a coupled actuator
of that seed: ``piezolin plant --profile PROFILE --channels 2 --random 2·seed`` (a separate
process over socketcand, a fresh one for every run; plant ``j`` is
``Plant.random_params(2·seed + j)`` drawn for the rate) with its sensors coupled, X into Y
``--coupling-percent``, Y into X a random −3…3 %. Then, all through ``piezolin run``'s code:

1. ``calibrate --axis x`` and ``--axis y`` (``--hold-s`` creep holds);
2. ``piezolin coupling`` from the two calibration records;
3. the ``[scan]`` raster with the complete models, without (``full``) and with ``[coupling]
   file`` (``decoupled``): where the pixels landed (``report.scan_grid``, % of the range; goals
   ≤ 0.5 % largest, ≤ 0.2 % RMS, decoupled);
4. the coupling left: Y's sensor over a 1 Hz X sine of the range with Y's reference 0,
   peak-to-peak in % of X's (goal ≤ 0.2 %, from 5 %), without and with the decoupling.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from piezolin import coupling, profiles
from piezolin.demo.xy import XyRig, XySchedule

GOALS = {"decoupled max": 0.5, "decoupled rms": 0.2, "decoupled coupling": 0.2}


def draw(seed: int, args: argparse.Namespace, work: Path) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    k_xy, k_yx = rng.uniform(-0.03, 0.03), args.coupling_percent / 100
    schedule = XySchedule(rate_hz=args.rate_hz, hold_s=args.hold_s, lines=args.lines, line_rate_hz=args.line_rate_hz,
                          range_um=args.range_um)
    rig = XyRig(work, schedule, seed, [[1.0, k_xy], [k_yx, 1.0]], args.profile)
    row: dict[str, Any] = {"seed": seed, "k_yx": 100 * k_yx, "k_xy": 100 * k_xy}
    t0 = time.monotonic()
    cal = [rig.calibrate(a) for a in ("x", "y")]
    row["families"] = "/".join(c.selection.chosen.family[:2] for c in cal)
    axes, k = coupling.from_records([c.record_path for c in cal])
    coupling_file = coupling.write_file(work / "coupling.toml", axes, k)
    row["err_k"] = 100 * float(np.max(np.abs(k.matrix - rig.k)))
    models = (f'file = "{work / "x.toml"}"', f'file = "{work / "y.toml"}"')
    for name, cf in (("full", None), ("decoupled", coupling_file)):
        _, grid = rig.raster(name, models, cf)
        row[f"{name} max"], row[f"{name} rms"] = grid.max_percent, grid.rms_percent
        row[f"{name} coupling"] = rig.coupling_left(name, models, cf)
    row["seconds"] = time.monotonic() - t0
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--draws", type=int, default=1)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--profile", choices=profiles.names(), default=profiles.DEFAULT)
    ap.add_argument("--rate-hz", type=float, default=5000.0)
    ap.add_argument("--hold-s", type=float, default=20.0)
    ap.add_argument("--lines", type=int, default=60)
    ap.add_argument("--line-rate-hz", type=float, default=10.0)
    ap.add_argument("--range-um", type=float, default=60.0)
    ap.add_argument("--coupling-percent", type=float, default=5.0)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="piezolin-xy-daemon-"))
    rows = []
    print(f"{args.profile}, {args.rate_hz:g} Hz, {args.range_um:g} µm raster of {args.lines} lines at "
          f"{args.line_rate_hz:g} lines/s")
    print("| seed | families X/Y | k_yx % / k_xy % | err_k % | full max / rms / cpl | decoupled max / rms / cpl | s |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for seed in range(args.first_seed, args.first_seed + args.draws):
        r = draw(seed, args, tmp / f"s{seed}")
        rows.append(r)
        print(f"| {seed} | {r['families']} | {r['k_yx']:.2f} / {r['k_xy']:.2f} | {r['err_k']:.3f} | "
              f"{r['full max']:.3f} / {r['full rms']:.3f} / {r['full coupling']:.3f} | "
              f"{r['decoupled max']:.3f} / {r['decoupled rms']:.3f} / {r['decoupled coupling']:.3f} | "
              f"{r['seconds']:.0f} |", flush=True)
    for key, goal in GOALS.items():
        v = np.array([r[key] for r in rows])
        print(f"{key}: median {np.median(v):.3f} %, worst {v.max():.3f} % (seed {rows[int(np.argmax(v))]['seed']}; "
              f"goal ≤ {goal:g} %) {'✔' if v.max() <= goal else '✘'}")


if __name__ == "__main__":
    main()
