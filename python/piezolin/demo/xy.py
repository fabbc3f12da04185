"""``piezolin demo --xy``: a raster on a simulated XY actuator whose axes are coupled, through
the daemon.

1. the actuator: ``piezolin plant --channels 2 --random 2·seed --coupling K`` in a process of
   its own over socketcand (the piezolin profile's amplifier over CAN FD: one setpoint and one
   displacement frame carry both axes), two random asymmetric actuators with 5 % of X in Y's
   sensor and −2 % of Y in X's; a fresh process for every run, so each starts from rest (an
   axis driven hard creeps back for minutes);
2. ``piezolin calibrate --axis x`` and ``--axis y`` (``calibration.calibrate``): each axis's
   complete model on its own sensor with the other at 0 V, both sensors recorded; ``piezolin
   coupling`` (``coupling.from_records``) from the two records;
3. a square raster (``[scan] kind = "raster"``, led in from rest) in each of ``MODES``:
   ``uncompensated`` (``U = r/dp``, each axis's model's dp), ``hysteresis only`` (each
   calibrated model's static part: its hysteresis behind its input map), ``complete`` and
   ``complete, decoupled`` (``[coupling] file``); for each, where the pixels landed
   (``report.scan_grid``) and the coupling left (Y's sensor over a 1 Hz X sine of the range
   with Y's reference 0, peak-to-peak in % of X's);
4. ``report.json``, ``report.md`` and ``xy_grid.png``, the grid each run drew.

``XyRig`` runs one actuator's calibration and runs (``bench/xy_daemon.py`` draws many).
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from piezolin import config, coupling, daemon, profiles, record, report, scan, sim
from piezolin.calibration import Calibration, calibrate
from piezolin.demo.runs import LINK, plant_args
from piezolin.model_file import model_lines, read_model_file, toml_value

U_MAX_V = 75.0
#: The demo's coupling: sensor i reads Σ_j K[i][j]·z_j (X into Y 5 %, Y into X −2 %).
COUPLING = ((1.0, -0.02), (0.05, 1.0))
MODES = ("uncompensated", "hysteresis only", "complete", "complete, decoupled")
#: The model tables of a complete model that the static model ("hysteresis only") leaves out.
_DYNAMIC_KEYS = ("creep", "lag_tau_s", "dead_time_s", "bending")


@dataclass(frozen=True)
class XySchedule:
    """The demo's sizes: the daemon's ``rate_hz`` [Hz], the calibration's creep holds
    ``hold_s`` [s], a raster of ``lines`` lines (and pixels per line) at ``line_rate_hz`` over
    ``range_um``."""

    rate_hz: float
    hold_s: float
    lines: int
    line_rate_hz: float
    range_um: float

    @property
    def raster(self) -> dict[str, Any]:
        """The raster's ``[scan]`` table."""
        return {"kind": "raster", "range_um": self.range_um, "lines": self.lines, "line_rate_hz": self.line_rate_hz}


#: 5 kHz: two axes on the piezolin profile fit a 1 Mbit/s CAN FD bus with a 5 Mbit/s data phase.
XY_FULL = XySchedule(rate_hz=5000.0, hold_s=20.0, lines=60, line_rate_hz=10.0, range_um=60.0)
XY_QUICK = XySchedule(rate_hz=2000.0, hold_s=10.0, lines=20, line_rate_hz=10.0, range_um=60.0)

#: A run of the two axes (``runs.LINK``'s keys and u_max, tables).
CFG = LINK + """
[amplifier]
u_min_v = -{u_max}
u_max_v = {u_max}
{tables}
"""

_AT_REST = 'kind = "sine"\namp = 0.0\nfreq_hz = 0.0'


class XyRig:
    """One coupled XY actuator (``seed``, coupling matrix ``k``) behind ``profile``'s simulated
    node, and the daemon's runs against it at ``schedule``'s rate; files go to ``work``."""

    def __init__(self, work: Path, schedule: XySchedule, seed: int = 0, k: Any = COUPLING,
                 profile: str = profiles.DEFAULT) -> None:
        self.work, self.schedule, self.seed, self.profile = work, schedule, seed, profile
        self.k = np.asarray(k, dtype=np.float64)
        work.mkdir(parents=True, exist_ok=True)

    def plant(self) -> sim.PlantProcess:
        """The actuator at rest, a fresh ``piezolin plant`` process (plant ``j`` is
        ``Plant.random_params(2·seed + j)``, drawn for the rate)."""
        k = ";".join(",".join(f"{v:g}" for v in row) for row in self.k)
        return sim.PlantProcess(*plant_args(self.profile, self.schedule.rate_hz, random_seed=2 * self.seed),
                                "--channels", "2", "--coupling", k, max_seconds=3600)

    def write(self, name: str, port: int, models: tuple[str, str], references: tuple[str, str] | None,
              coupling_file: Path | None = None) -> Path:
        """The configuration ``name.toml``: the axes' ``[axis.model]`` lines, their
        ``[axis.reference]`` lines or (None) the raster's ``[scan]``."""
        p = profiles.get(self.profile)
        rate = self.schedule.rate_hz
        tables = "" if coupling_file is None else f'[coupling]\nfile = "{coupling_file}"\n'
        if references is None:
            tables += "[scan]\n" + "\n".join(f"{k} = {toml_value(v)}" for k, v in self.schedule.raster.items()) + "\n"
        for axis, model, ref in zip(("x", "y"), models, references or ("", "")):
            tables += f'\n[[axis]]\nname = "{axis}"\n[axis.model]\n{model}\n'
            tables += f"[axis.reference]\n{ref}\n" if references is not None else ""
        path = self.work / f"{name}.toml"
        path.write_text(CFG.format(port=port, bus=p.demo_bus(rate, 2), device=p.demo_device(rate), rate=f"{rate:g}",
                                   u_max=U_MAX_V, tables=tables))
        return path

    def calibrate(self, axis: str) -> Calibration:
        """``piezolin calibrate --axis AXIS``: its model file ``AXIS.toml``."""
        with self.plant() as plant:
            base = self.write(f"calibrate-{axis}", plant.port, ('mode = "voltage"',) * 2, (_AT_REST,) * 2)
            return calibrate(base, self.work / f"{axis}.toml", hold_s=self.schedule.hold_s, axis=axis)

    def run(self, name: str, models: tuple[str, str], references: tuple[str, str] | None,
            coupling_file: Path | None, seconds: float) -> Path:
        """A run of the daemon (``piezolin run``'s code) on a fresh actuator: its record."""
        with self.plant() as plant:
            cfg = config.load(self.write(name, plant.port, models, references, coupling_file))
            path = self.work / f"{name}.npz"
            out = daemon.run(cfg, duration_s=seconds, record_path=str(path))
        if out.exit_code != 0:
            raise RuntimeError(f"the {name} run ended with exit {out.exit_code}: {out.reason}")
        return path

    def raster(self, name: str, models: tuple[str, str], coupling_file: Path | None) -> tuple[scan.Scan, scan.GridError]:
        """The raster in ``models``: the scan and where its pixels landed."""
        fs = self.schedule.rate_hz
        seconds = scan.from_table(self.schedule.raster, fs).samples / fs + 5.0
        grid = report.scan_grid(self.run(f"{name}-raster", models, None, coupling_file, seconds))
        assert grid is not None  # the record of a [scan]
        return grid

    def coupling_left(self, name: str, models: tuple[str, str], coupling_file: Path | None) -> float:
        """Y's sensor over a 1 Hz X sine of the range (three periods, the last two read) with
        Y's reference 0, peak-to-peak in % of X's."""
        n = int(round(self.schedule.rate_hz))
        sine = 0.5 * self.schedule.range_um * np.sin(2 * np.pi * np.arange(3 * n) / n)
        np.save(self.work / "line-x.npy", sine)
        np.save(self.work / "line-y.npy", np.zeros_like(sine))
        refs = (f'kind = "file"\npath = "{self.work / "line-x.npy"}"', f'kind = "file"\npath = "{self.work / "line-y.npy"}"')
        with record.open_record(self.run(f"{name}-line", models, refs, coupling_file, 3.0 + 5.0)) as rec:
            y, lead = report.axis_readings(rec)
        y = y[lead + n:lead + 3 * n]
        ok = np.isfinite(y).all(axis=1)
        return 100 * float(np.ptp(y[ok, 1]) / np.ptp(y[ok, 0]))


def static_model_file(complete: Path, out: Path) -> Path:
    """The model file ``complete`` without its creep and dynamics: the static model (its
    hysteresis behind its input map), the same sensor offset."""
    model, offset_um = read_model_file(complete)
    lines = ["# the static part of " + complete.name,
             *model_lines({k: v for k, v in model.items() if k not in _DYNAMIC_KEYS})]
    if offset_um is not None:
        lines += ["", "[sensor]", f"offset_um = {toml_value(offset_um)}"]
    out.write_text("\n".join(lines) + "\n")
    return out


def run_xy(out_dir: Path, schedule: XySchedule = XY_FULL, seed: int = 0) -> dict[str, Any]:
    t0 = time.monotonic()
    rig = XyRig(out_dir / "work", schedule, seed)

    def say(text: str) -> None:
        print(f"  {text} ({time.monotonic() - t0:.0f} s)", file=sys.stderr, flush=True)

    print(f"piezolin demo --xy: two coupled random actuators (seed {seed}) behind a piezolin plant process, "
          f"{schedule.rate_hz:g} Hz over CAN FD", file=sys.stderr)
    cals = []
    for axis in ("x", "y"):
        cals.append(rig.calibrate(axis))
        say(f"calibrate --axis {axis}: {cals[-1].selection.chosen.family}, validation RMSE "
            f"{cals[-1].validation_rmse_um:.3f} µm")
    axes, k = coupling.from_records([c.record_path for c in cals])
    coupling_file = coupling.write_file(rig.work / "coupling.toml", axes, k)
    say(f"coupling: X into Y {100 * k.matrix[1, 0]:.3f} %, Y into X {100 * k.matrix[0, 1]:.3f} %")
    files = {a: rig.work / f"{a}.toml" for a in ("x", "y")}
    static = {a: static_model_file(f, rig.work / f"{a}-static.toml") for a, f in files.items()}
    models = {
        "uncompensated": (f'mode = "uncompensated"\nfile = "{files["x"]}"', f'mode = "uncompensated"\nfile = "{files["y"]}"'),
        "hysteresis only": (f'file = "{static["x"]}"', f'file = "{static["y"]}"'),
        "complete": (f'file = "{files["x"]}"', f'file = "{files["y"]}"'),
    }
    models["complete, decoupled"] = models["complete"]
    runs: dict[str, Any] = {}
    landed = {}
    pattern = None
    for mode in MODES:
        cf = coupling_file if mode == "complete, decoupled" else None
        name = mode.replace(",", "").replace(" ", "-")
        pattern, err = rig.raster(name, models[mode], cf)
        left = rig.coupling_left(name, models[mode], cf)
        runs[mode] = {"grid_max_percent": err.max_percent, "grid_rms_percent": err.rms_percent,
                      "coupling_percent": left}
        landed[mode] = err
        say(f"{mode:20} grid largest {err.max_percent:.3f} %, RMS {err.rms_percent:.3f} % of "
            f"{schedule.range_um:g} µm; coupling left {left:.3f} %")
    assert pattern is not None
    result: dict[str, Any] = {
        "rate_hz": schedule.rate_hz,
        "raster": schedule.raster,
        "families": [c.selection.chosen.family for c in cals],
        "coupling_true": rig.k.tolist(),
        "coupling_identified": k.matrix.tolist(),
        **runs,
        "elapsed_s": time.monotonic() - t0,
    }
    report.plot_grids(out_dir / "xy_grid.png", pattern, landed)
    (out_dir / "report.json").write_text(json.dumps(result, indent=2) + "\n")
    (out_dir / "report.md").write_text(markdown(result))
    return result


def markdown(r: dict[str, Any]) -> str:
    k = np.array(r["coupling_identified"])
    lines = [
        "# piezolin demo --xy",
        "",
        f"A {r['raster']['range_um']:g} × {r['raster']['range_um']:g} µm raster, {r['raster']['lines']} lines at "
        f"{r['raster']['line_rate_hz']:g} lines/s, through the daemon at {r['rate_hz']:g} Hz, on two coupled random "
        f"actuators ({' / '.join(r['families'])}) behind a simulated amplifier. Coupling identified: X into Y "
        f"{100 * k[1, 0]:.3f} %, Y into X {100 * k[0, 1]:.3f} %.",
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
