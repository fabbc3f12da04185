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
lines and pixels, ``--line-rate-hz``), led in from rest, on a fresh plant, the four ways
``piezolin demo --xy`` runs through the daemon, here computed in this process:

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
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

import piezolin as pl
from piezolin import coupling, scan
from piezolin.demo.xy import COUPLING, MODES, U_MAX_V
from piezolin.sim import CoupledPlant, Plant

FloatArray = npt.NDArray[np.float64]

@dataclass(frozen=True)
class XyCalibration:
    """Each axis's fit on its own sensor, its mean slope [µm/V] and the coupling found."""

    fits: list[pl.Fit]
    slopes_um_per_v: list[float]
    coupling: coupling.Coupling

    @property
    def offsets_um(self) -> FloatArray:
        return np.array([f.offset for f in self.fits])


class XyActuator:
    """Axes' plant parameters and a coupling matrix; ``run`` drives a fresh ``CoupledPlant``
    (from rest) with voltages (samples × axes) at ``fs``."""

    def __init__(self, params: list[dict[str, Any]], k: npt.ArrayLike) -> None:
        self.params, self.k = params, np.asarray(k, dtype=np.float64)

    @staticmethod
    def random(seed: int, fs: float, k: npt.ArrayLike = COUPLING) -> XyActuator:
        """Axis ``j`` the random actuator of seed ``2·seed + j`` drawn for ``fs``."""
        return XyActuator([Plant.random_params(2 * seed + j, rate_hz=fs) for j in range(2)], k)

    def run(self, u_v: FloatArray, fs: float) -> FloatArray:
        return CoupledPlant([Plant(**p) for p in self.params], self.k).run(u_v, fs)


def calibrate(actuator: XyActuator, fs: float, hold_s: float) -> XyCalibration:
    """``calibration_signal`` on each axis in turn, the other at 0 V, every sensor read."""
    u = pl.calibration_signal(fs, U_MAX_V, step_v=5.0, hold_s=hold_s)
    records, fits, slopes = [], [], []
    for j in range(len(actuator.params)):
        v = np.zeros((u.size, len(actuator.params)))
        v[:, j] = u
        y = actuator.run(v, fs)
        records.append(y)
        fit = pl.identify(u, y[:, j], fs=fs, creep=True, dynamics=True, model="auto",
                          voltage_range_v=(-U_MAX_V, U_MAX_V))
        fits.append(fit)
        slopes.append(float(np.polyfit(u, y[:, j], 1)[0]))
    return XyCalibration(fits, slopes, coupling.identify_coupling(records))


def voltages(cal: XyCalibration, mode: str, refs_um: FloatArray, fs: float) -> tuple[FloatArray, int]:
    """The voltages (samples × axes) for the references (samples × axes, what the sensors
    should read relative to rest) in ``mode`` (one of ``MODES``), and the lead they begin
    with: as the daemon leads a previewed reference, the references' first sample held for
    the longest preview of the axes' compensators (the same lead on every axis, so that they
    stay in step); the readings of the lead's samples are not the references'."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    if mode == "uncompensated":
        return np.clip(refs_um / np.array(cal.slopes_um_per_v), -U_MAX_V, U_MAX_V), 0
    if mode == "complete, decoupled":
        refs_um = cal.coupling.decouple(refs_um)
    comps = []
    for fit in cal.fits:
        model = fit.model
        assert isinstance(model, pl.Model)
        m = pl.Model(model.hysteresis, input_map=model.input_map) if mode == "hysteresis only" else model
        comps.append(pl.Compensator(m, u_min=-U_MAX_V, u_max=U_MAX_V, fs=fs))
    lead = max(c.lead_samples for c in comps)
    led = np.concatenate((np.repeat(refs_um[:1], lead, axis=0), refs_um))
    return np.column_stack([c.compensate(led[:, j]) for j, c in enumerate(comps)]), lead


def measure(actuator: XyActuator, cal: XyCalibration, raster: scan.Scan, fs: float,
            mode: str) -> tuple[scan.GridError, float, FloatArray]:
    """``mode``'s grid error on ``raster``, the coupling left [%] (Y's sensor over a 1 Hz X
    line of the raster's width with Y's reference at 0, peak-to-peak in % of X's, its second
    and third periods) and the raster's readings relative to rest (samples × axes)."""

    def readings(refs: FloatArray) -> FloatArray:
        u, lead = voltages(cal, mode, refs, fs)
        return actuator.run(u, fs)[lead:] - cal.offsets_um

    y = readings(np.column_stack((raster.x_um, raster.y_um)))
    err = scan.grid_error(raster, y[:, 0], y[:, 1])
    n = int(round(fs))
    line = np.column_stack((0.5 * raster.range_um[0] * np.sin(2 * np.pi * np.arange(3 * n) / n), np.zeros(3 * n)))
    yl = readings(line)[n:]
    return err, 100 * float(np.ptp(yl[:, 1]) / np.ptp(yl[:, 0])), y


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
