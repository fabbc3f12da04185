"""``piezolin demo --xy``: a raster on a simulated XY actuator whose axes are coupled, offline
(the plants run in this process: the daemon drives only one axis so far).

1. two random actuators (``Plant.random_params``, asymmetric) are the X and Y axes of a
   ``CoupledPlant``, 5 % of X in Y's sensor and −2 % of Y in X's;
2. calibration as ``piezolin calibrate`` does it, one axis at a time with the other at 0 V and
   both sensors read: each axis's complete model on its own sensor, the coupling matrix from
   the same two records (``identify_coupling``);
3. a square raster (``scan.raster``) led in from rest, on a fresh actuator each time:
   ``uncompensated`` (each axis's mean slope), ``hysteresis only`` (the static models),
   ``complete`` (the complete models) and ``complete, decoupled`` (behind
   ``Coupling.decouple``); for each, where the grid's pixels landed (``grid_error``) and the
   coupling left (Y's sensor over a 1 Hz X line, in % of X's);
4. ``report.json``, ``report.md`` and ``xy_grid.png``, the grid each run drew.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

import piezolin as pl
from piezolin import coupling, report, scan
from piezolin.sim import CoupledPlant, Plant

FloatArray = npt.NDArray[np.float64]
U_MAX_V = 75.0
#: The demo's coupling: sensor i reads Σ_j K[i][j]·z_j (X into Y 5 %, Y into X −2 %).
COUPLING = ((1.0, -0.02), (0.05, 1.0))
MODES = ("uncompensated", "hysteresis only", "complete", "complete, decoupled")


@dataclass(frozen=True)
class XySchedule:
    """The demo's sizes: ``rate_hz`` samples/s, the calibration's creep holds ``hold_s`` [s],
    a raster of ``lines`` lines (and pixels per line) at ``line_rate_hz`` over ``range_um``."""

    rate_hz: float
    hold_s: float
    lines: int
    line_rate_hz: float
    range_um: float


XY_FULL = XySchedule(rate_hz=10_000.0, hold_s=20.0, lines=60, line_rate_hz=10.0, range_um=60.0)
XY_QUICK = XySchedule(rate_hz=2_000.0, hold_s=10.0, lines=20, line_rate_hz=10.0, range_um=60.0)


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


def run_xy(out_dir: Path, schedule: XySchedule = XY_FULL, seed: int = 0) -> dict[str, Any]:
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    fs = schedule.rate_hz
    actuator = XyActuator.random(seed, fs)
    print(f"piezolin demo --xy: two coupled random actuators (seed {seed}), {fs:g} samples/s, offline",
          file=sys.stderr)
    cal = calibrate(actuator, fs, schedule.hold_s)
    raster = scan.raster(fs, schedule.range_um, lines=schedule.lines,
                         line_rate_hz=schedule.line_rate_hz).from_rest()
    runs: dict[str, Any] = {}
    landed = {}
    for mode in MODES:
        err, left, y = measure(actuator, cal, raster, fs, mode)
        runs[mode] = {"grid_max_percent": err.max_percent, "grid_rms_percent": err.rms_percent,
                      "coupling_percent": left}
        landed[mode] = err
        print(f"  {mode:20} grid largest {err.max_percent:.3f} %, RMS {err.rms_percent:.3f} % of "
              f"{schedule.range_um:g} µm; coupling left {left:.3f} %", file=sys.stderr)
    result: dict[str, Any] = {
        "rate_hz": fs,
        "raster": {"range_um": schedule.range_um, "lines": schedule.lines, "line_rate_hz": schedule.line_rate_hz},
        "families": [f.selection.chosen.family if f.selection is not None else "" for f in cal.fits],
        "coupling_true": actuator.k.tolist(),
        "coupling_identified": cal.coupling.matrix.tolist(),
        **runs,
        "elapsed_s": time.monotonic() - t0,
    }
    report.plot_grids(out_dir / "xy_grid.png", raster, landed)
    (out_dir / "report.json").write_text(json.dumps(result, indent=2) + "\n")
    (out_dir / "report.md").write_text(markdown(result))
    return result


def markdown(r: dict[str, Any]) -> str:
    k = np.array(r["coupling_identified"])
    lines = [
        "# piezolin demo --xy",
        "",
        f"A {r['raster']['range_um']:g} × {r['raster']['range_um']:g} µm raster, {r['raster']['lines']} lines at "
        f"{r['raster']['line_rate_hz']:g} lines/s, {r['rate_hz']:g} samples/s, on two coupled random actuators "
        f"({' / '.join(r['families'])}), offline. Coupling identified: X into Y {100 * k[1, 0]:.3f} %, "
        f"Y into X {100 * k[0, 1]:.3f} %.",
        "",
        "| run | grid largest % of range | grid RMS % | coupling left % |",
        "| --- | --- | --- | --- |",
    ]
    lines += [f"| {m} | {r[m]['grid_max_percent']:.3f} | {r[m]['grid_rms_percent']:.3f} | "
              f"{r[m]['coupling_percent']:.3f} |" for m in MODES]
    lines += ["", "![grid](xy_grid.png)", ""]
    return "\n".join(lines)


def format_summary(r: dict[str, Any]) -> str:
    m = r["complete, decoupled"]
    u = r["uncompensated"]
    return (f"piezolin demo --xy: grid largest {u['grid_max_percent']:.2f} % uncompensated → "
            f"{m['grid_max_percent']:.3f} % complete and decoupled (RMS {m['grid_rms_percent']:.3f} %), "
            f"coupling {u['coupling_percent']:.2f} % → {m['coupling_percent']:.3f} %")
