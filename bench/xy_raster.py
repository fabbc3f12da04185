"""Issue 22's raster goals offline (no daemon, no bus), on random coupled XY actuators:
``python bench/xy_raster.py [--draws 5] [--rate-hz 10000] [--lines 60] [--line-rate-hz 10]
[--range-um 60] [--coupling-percent 5] [--hold-s 20] [--first-seed 0]``.

For each seed, two random actuators (``Plant.random_params(2·seed + j, rate_hz=fs)``, the
asymmetric family of issue 20) are the X and Y axes of a ``CoupledPlant``: X into Y's sensor
``--coupling-percent`` (5 %), Y into X's a random −3…3 %. Calibration as ``piezolin
calibrate`` does it, one axis at a time with the other at 0 V and both sensors read
(``calibration_signal(fs, 75 V, step_v=5 V, hold_s)``): each axis's model identified on its
own sensor (``identify(..., model="auto")``), the coupling from the same two records
(``identify_coupling``). Then a ``--range-um`` square raster (``scan.raster``, ``--lines``
lines and pixels, ``--line-rate-hz``), led in from rest, on a fresh plant, the four ways of
``piezolin demo --xy`` (``piezolin.demo.xy``, whose calibration and runs this calls):

- ``open``: uncompensated, ``U = r / slope`` (each axis's slope of its own sensor on its
  voltage over its calibration record);
- ``hyst``: each axis's static model only (its hysteresis behind its input map, no creep or
  dynamics: what the paper's static compensator does);
- ``full``: the complete compensators, the references as they are;
- ``decoupled``: the complete compensators behind ``Coupling.decouple``.

Reported per run: the largest and RMS distance of the pixels from where they should be
(``grid_error``, % of the range; goals ≤ 0.5 % and ≤ 0.2 % for ``decoupled``), and the
coupling left: Y's sensor over a 1 Hz X sine of the range with Y's reference 0, peak-to-peak
in % of X's (goal ≤ 0.2 %, from the coupling set).
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

from piezolin import scan
from piezolin.demo.xy import MODES, XyActuator, calibrate, measure

GOALS = {"complete, decoupled max": 0.5, "complete, decoupled rms": 0.2, "complete, decoupled coupling": 0.2}
SHORT = {"uncompensated": "open", "hysteresis only": "hyst", "complete": "full", "complete, decoupled": "decoupled"}


def draw(seed: int, args: argparse.Namespace) -> dict[str, Any]:
    fs = args.rate_hz
    rng = np.random.default_rng(seed)
    k = np.array([[1.0, rng.uniform(-0.03, 0.03)], [args.coupling_percent / 100, 1.0]])
    actuator = XyActuator.random(seed, fs, k)
    cal = calibrate(actuator, fs, args.hold_s)
    row: dict[str, Any] = {"seed": seed, "families": "/".join(f.selection.chosen.family[:2] for f in cal.fits
                                                             if f.selection is not None),
                           "k_yx": 100 * k[1, 0], "k_xy": 100 * k[0, 1],
                           "err_k": 100 * float(np.max(np.abs(cal.coupling.matrix - k)))}
    raster = scan.raster(fs, args.range_um, lines=args.lines, line_rate_hz=args.line_rate_hz).from_rest()
    for mode in MODES:
        err, left, _ = measure(actuator, cal, raster, fs, mode)
        row[f"{mode} max"], row[f"{mode} rms"], row[f"{mode} coupling"] = err.max_percent, err.rms_percent, left
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--draws", type=int, default=5)
    ap.add_argument("--rate-hz", type=float, default=10_000.0)
    ap.add_argument("--lines", type=int, default=60)
    ap.add_argument("--line-rate-hz", type=float, default=10.0)
    ap.add_argument("--range-um", type=float, default=60.0)
    ap.add_argument("--coupling-percent", type=float, default=5.0)
    ap.add_argument("--hold-s", type=float, default=20.0, help="the calibration's creep holds [s]")
    ap.add_argument("--first-seed", type=int, default=0)
    args = ap.parse_args()
    cols = [f"{m} {q}" for m in MODES for q in ("max", "rms", "coupling")]
    print(f"{args.draws} draws from seed {args.first_seed}, {args.rate_hz:g} Hz, {args.range_um:g} µm raster, "
          f"{args.lines} lines at {args.line_rate_hz:g} lines/s; max / rms: pixels' distance % of the range; "
          "coupling: Y's sensor over a 1 Hz X line, % of X's p-p; k_yx / k_xy: the coupling set %, err_k: "
          "the largest error of the identified matrix, %")
    short = [f"{SHORT[m]} {q}" for m in MODES for q in ("max", "rms", "coupling")]
    print(f"{'seed':>4} {'fam':5} {'k_yx':>5} {'k_xy':>5} {'err_k':>6} " + " ".join(f"{c:>14}" for c in short))
    rows = []
    for seed in range(args.first_seed, args.first_seed + args.draws):
        r = draw(seed, args)
        rows.append(r)
        print(f"{r['seed']:4} {r['families']:5} {r['k_yx']:5.2f} {r['k_xy']:5.2f} {r['err_k']:6.3f} "
              + " ".join(f"{r[c]:14.3f}" for c in cols), flush=True)
    for c, name in zip(cols, short):
        v = np.array([r[c] for r in rows])
        worst = int(np.argmax(v))
        g = GOALS.get(c)
        print(f"  {name:18} median {np.median(v):8.3f}  worst {v[worst]:8.3f} (seed {rows[worst]['seed']})"
              + (f"  goal ≤ {g:g} %" if g is not None else ""))


if __name__ == "__main__":
    main()
