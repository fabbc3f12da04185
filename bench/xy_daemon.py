"""Issue 22's two-axis goals through the daemon: ``python bench/xy_daemon.py [--draws 1]
[--first-seed 0] [--hold-s 20] [--lines 20] [--line-rate-hz 2] [--range-um 60]
[--coupling-percent 5]``.

For each seed, ``piezolin plant --profile cia401 --channels 2 --random 2·seed`` (a separate
process over socketcand: the simulated CiA 401 module around two random asymmetric actuators,
plant ``j`` drawn as ``Plant.random_params(2·seed + j, rate_hz=1000)``, the axes of
``bench/xy_raster.py``'s seed, here at the module's 1 kHz) with its sensors coupled: X into Y
``--coupling-percent``, Y into X a random −3…3 %. Then, all through ``piezolin run``'s code
(``daemon.run``) on ``[[axis]]`` tables:

1. ``calibrate --axis x`` and ``--axis y`` (``--hold-s`` creep holds), each axis's model on
   its own sensor with the other at 0 V;
2. ``piezolin coupling`` from the two calibration records;
3. a ``--range-um`` square raster (``[scan] kind = "raster"``, ``--lines`` lines and pixels at
   ``--line-rate-hz``, led in from rest) with the complete models, without and with
   ``[coupling] file``: where the pixels landed (``report.scan_grid``, % of the range; goals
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

from piezolin import _toml as tomllib
from piezolin import config, coupling, daemon, record, report, scan, sim
from piezolin.calibration import calibrate

RATE_HZ = 1000.0
GOALS = {"decoupled max": 0.5, "decoupled rms": 0.2, "decoupled coupling": 0.2}

CFG = """[bus]
interface = "socketcand"
channel = "can0"
host = "127.0.0.1"
port = {port}
tcp_tune = true
[device]
profile = "cia401"
input = {{ um_per_count = 0.005 }}
sync_window_us = 900
[daemon]
rate_hz = 1000
heartbeat_timeout_s = 0.5
[amplifier]
u_min_v = -75.0
u_max_v = 75.0
{coupling}
[[axis]]
name = "x"
output = 1
input = 1
[axis.model]
{model_x}
[axis.reference]
{reference_x}
[[axis]]
name = "y"
output = 2
input = 2
[axis.model]
{model_y}
[axis.reference]
{reference_y}
"""


def write_cfg(path: Path, port: int, models: tuple[str, str], references: tuple[str, str],
              coupling_file: Path | None = None) -> Path:
    path.write_text(CFG.format(port=port, model_x=models[0], model_y=models[1], reference_x=references[0],
                               reference_y=references[1],
                               coupling="" if coupling_file is None else f'[coupling]\nfile = "{coupling_file}"'))
    return path


def draw(seed: int, args: argparse.Namespace, tmp: Path) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    k_xy, k_yx = rng.uniform(-0.03, 0.03), args.coupling_percent / 100
    row: dict[str, Any] = {"seed": seed, "k_yx": 100 * k_yx, "k_xy": 100 * k_xy}
    t0 = time.monotonic()

    def actuator() -> sim.PlantProcess:
        """The coupled actuator, at rest (a fresh plant process, as the offline bench's fresh
        plants: the simulated module keeps its plants' state between runs, and an axis driven
        hard creeps back for minutes)."""
        return sim.PlantProcess("--profile", "cia401", "--channels", "2", "--random", str(2 * seed),
                                "--random-rate-hz", str(RATE_HZ), "--coupling", f"1,{k_xy};{k_yx},1", max_seconds=3600)

    at_rest = 'kind = "sine"\namp = 0.0\nfreq_hz = 0.0'
    cal = []
    for a in ("x", "y"):
        with actuator() as plant:
            base = write_cfg(tmp / "cal.toml", plant.port, ('mode = "voltage"',) * 2, (at_rest,) * 2)
            cal.append(calibrate(base, tmp / f"{a}.toml", hold_s=args.hold_s, axis=a))
    row["families"] = "/".join(c.selection.chosen.family[:2] for c in cal if c.selection is not None)
    axes, k = coupling.from_records([c.record_path for c in cal])
    coupling_file = coupling.write_file(tmp / "coupling.toml", axes, k)
    row["err_k"] = 100 * float(np.max(np.abs(k.matrix - np.array([[1.0, k_xy], [k_yx, 1.0]]))))
    models = (f'file = "{tmp / "x.toml"}"', f'file = "{tmp / "y.toml"}"')
    raster = {"kind": "raster", "range_um": args.range_um, "lines": args.lines, "line_rate_hz": args.line_rate_hz}
    raster_s = scan.from_table(raster, RATE_HZ).samples / RATE_HZ
    n = int(RATE_HZ)
    sine = 0.5 * args.range_um * np.sin(2 * np.pi * np.arange(3 * n) / n)
    np.save(tmp / "sx.npy", sine)
    np.save(tmp / "sy.npy", np.zeros_like(sine))

    def run(name: str, refs: tuple[str, str] | None, cf: Path | None, seconds: float) -> tuple[Path, int]:
        """A run on a fresh actuator: the axes on ``refs``, or (None) on the raster's ``[scan]``."""
        with actuator() as plant:
            text = write_cfg(tmp / f"{name}.toml", plant.port, models, refs or ("", ""), cf).read_text()
            data = tomllib.loads(text)
            if refs is None:
                data["scan"] = raster
                for a in data["axis"]:
                    a.pop("reference")
            cfg = config.parse(data)
            path = tmp / f"{name}.npz"
            return path, daemon.run(cfg, duration_s=seconds, record_path=str(path)).exit_code

    for name, cf in (("full", None), ("decoupled", coupling_file)):
        rec_path, code = run(f"{name}-raster", None, cf, raster_s + 5)
        grid = report.scan_grid(rec_path)
        assert grid is not None
        row[f"{name} max"], row[f"{name} rms"] = grid[1].max_percent, grid[1].rms_percent
        refs = (f'kind = "file"\npath = "{tmp / "sx.npy"}"', f'kind = "file"\npath = "{tmp / "sy.npy"}"')
        line_path, code2 = run(f"{name}-line", refs, cf, 3 * n / RATE_HZ + 5)
        with record.open_record(line_path) as rec:
            y, lead = report.axis_readings(rec)
        y = y[lead + n:lead + 3 * n]
        ok = np.isfinite(y).all(axis=1)
        row[f"{name} coupling"] = 100 * float(np.ptp(y[ok, 1]) / np.ptp(y[ok, 0]))
        row[f"{name} exit"] = f"{code}/{code2}"
    row["seconds"] = time.monotonic() - t0
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--draws", type=int, default=1)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--hold-s", type=float, default=20.0)
    ap.add_argument("--lines", type=int, default=20)
    ap.add_argument("--line-rate-hz", type=float, default=2.0)
    ap.add_argument("--range-um", type=float, default=60.0)
    ap.add_argument("--coupling-percent", type=float, default=5.0)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="piezolin-xy-daemon-"))
    rows = []
    print("| seed | families X/Y | k_yx % / k_xy % | err_k % | full max / rms / cpl | decoupled max / rms / cpl | "
          "exits | s |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for seed in range(args.first_seed, args.first_seed + args.draws):
        (tmp / f"s{seed}").mkdir()
        r = draw(seed, args, tmp / f"s{seed}")
        rows.append(r)
        print(f"| {seed} | {r['families']} | {r['k_yx']:.2f} / {r['k_xy']:.2f} | {r['err_k']:.3f} | "
              f"{r['full max']:.3f} / {r['full rms']:.3f} / {r['full coupling']:.3f} | "
              f"{r['decoupled max']:.3f} / {r['decoupled rms']:.3f} / {r['decoupled coupling']:.3f} | "
              f"{r['full exit']}, {r['decoupled exit']} | {r['seconds']:.0f} |", flush=True)
    for key, goal in GOALS.items():
        worst = max(r[key] for r in rows)
        print(f"worst {key}: {worst:.3f} % (goal ≤ {goal:g} %) {'✔' if worst <= goal else '✘'}")


if __name__ == "__main__":
    main()
