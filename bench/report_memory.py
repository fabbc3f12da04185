"""Wall time and peak resident memory of ``piezolin report`` on long records (issue #24).

A synthetic 10 kHz record (by default an hour: 36 M rows, 2.1 GB) is written through the
record's own code (``record.write_npz`` from generated chunks, as a run's rows file becomes its
record), then ``piezolin report`` runs on it as a subprocess, its peak RSS taken from
``os.wait4``. On a shorter record (default 3 minutes) the full load (``report.load_run`` and
``report.metrics`` with the figures, what ``piezolin report`` did before it read in chunks) is
measured beside it, and both give their metrics.

    .venv/bin/python bench/report_memory.py [--minutes 60] [--full-load-minutes 3] [--dir /tmp]

The records are deleted afterwards (``--keep`` keeps them).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from piezolin import record

RATE_HZ = 10_000.0
FREQ_HZ = 1.0
#: Two ticks skipped every SKIP_EVERY (a loaded machine), a reading out of range every
#: OUT_OF_RANGE_EVERY rows, the safe ramp over the last RAMP_S.
SKIP_EVERY, SKIPPED_IN_A_ROW = 100_003, 2
OUT_OF_RANGE_EVERY = 50_021
RAMP_S = 0.2


def _true_y_um(tick: npt.NDArray[np.int64]) -> npt.NDArray[np.float64]:
    """The actuator's displacement answering ``tick``: a loop lagging the reference, and a
    deterministic noise of ±10 nm (a function of the tick, so every chunk agrees)."""
    w = 2 * np.pi * FREQ_HZ * tick / RATE_HZ
    noise = (np.sin(tick * 78.233) * 43758.5453) % 1.0 - 0.5
    return 78.0 * np.sin(w - 0.05) + 2.0 * np.cos(w) + 0.02 * noise


def synthetic_rows(n: int) -> Callable[[int, int], dict[str, npt.NDArray[Any]]]:
    """The rows ``start`` to ``stop`` of an ``n``-row record of an 80 µm, 1 Hz sine at 10 kHz,
    each row carrying the reading answering the tick before it (a skipped tick is answered by
    none: its row and the next repeat the latest reading)."""
    ramp_from = n - int(RAMP_S * RATE_HZ)

    def rows(start: int, stop: int) -> dict[str, npt.NDArray[Any]]:
        i = np.arange(start, stop, dtype=np.int64)
        skipped = (i % SKIP_EVERY) < SKIPPED_IN_A_ROW
        prev_skipped = ((i - 1) % SKIP_EVERY) < SKIPPED_IN_A_ROW
        y_tick = np.where(prev_skipped, (i - 1) - (i - 1) % SKIP_EVERY - 1, i - 1)
        y_um = np.where(y_tick >= 0, _true_y_um(y_tick), np.nan)
        flags = np.where(skipped, record.SKIPPED, 0) | np.where(i >= ramp_from, record.RAMP, 0)
        out_of_range = (i % OUT_OF_RANGE_EVERY) == 7
        y_um[out_of_range] = -2147483.648
        flags = (flags | np.where(out_of_range, record.Y_OUT_OF_RANGE, 0)).astype(np.uint8)
        yr = 80.0 * np.sin(2 * np.pi * FREQ_HZ * i / RATE_HZ)
        deadline = (i * 100_000).astype(np.uint64)
        return {"index": i.astype(np.uint64), "deadline_ns": deadline, "send_ns": deadline + 7_000, "yr_um": yr,
                "u_v": yr / 1.6, "code": np.round(yr / 1.6 / 100.0 * 32767).astype(np.int16), "y_um": y_um,
                "y_tick": y_tick, "flags": flags}

    return rows


class _LazyColumn:
    """One column of the synthetic record, made chunk by chunk when ``write_npz`` slices it."""

    def __init__(self, name: str, n: int, rows: Callable[[int, int], dict[str, npt.NDArray[Any]]]) -> None:
        self.name, self.n, self.rows = name, n, rows

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, s: slice) -> npt.NDArray[Any]:
        start, stop, _ = s.indices(self.n)
        return self.rows(start, stop)[self.name]


def write_record(path: Path, minutes: float) -> tuple[int, float]:
    """The synthetic record of ``minutes`` at 10 kHz: its rows and the seconds writing took."""
    n = int(minutes * 60 * RATE_HZ)
    rows = synthetic_rows(n)
    cols: dict[str, Any] = {name: _LazyColumn(name, n, rows) for name in record.column_names("compensated")}
    stats = {"rate_hz": RATE_HZ, "ticks": n, "missed_ticks": int(n // SKIP_EVERY * SKIPPED_IN_A_ROW),
             "lateness_p99_us": 30.0, "lateness_histogram": [[10_000, n - 10], [40_000, 10]]}
    config = {"reference": {"kind": "sine", "amp": 80.0, "freq_hz": FREQ_HZ}, "daemon": {"rate_hz": RATE_HZ}}
    t0 = time.monotonic()
    record.write_npz(path, cols, stats, config, "compensated")
    return n, time.monotonic() - t0


def run_child(argv: list[str]) -> tuple[float, float, str]:
    """Wall time [s], peak RSS [MB] (``os.wait4``: this child's own, not the largest of all
    children) and stdout of the subprocess ``argv``, which must exit 0."""
    t0 = time.monotonic()
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen(argv, stdout=out, stderr=err, text=True)
        _, status, usage = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(status)
        wall = time.monotonic() - t0
        out.seek(0)
        err.seek(0)
        if proc.returncode != 0:
            raise RuntimeError(f"{' '.join(argv[:5])}… exited {proc.returncode}: {err.read().strip()[-500:]}")
        return wall, usage.ru_maxrss / 1024, out.read()


FULL_LOAD = """
import json, sys
from pathlib import Path
from piezolin import report
run = report.load_run(sys.argv[1])
m = report.metrics(run, run.frequency_hz)
out = Path(sys.argv[2]); out.mkdir(exist_ok=True)
report.plot_loops(out / "loops.png", {"run": run}, run.frequency_hz)
report.plot_tracking(out / "tracking.png", {"run": run}, run.frequency_hz)
report.plot_lateness(out / "lateness.png", {"run": run})
print(json.dumps({"run": m.__dict__}))
"""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=60.0, help="the long record [min] (default 60: 36 M rows)")
    ap.add_argument("--full-load-minutes", type=float, default=3.0,
                    help="the record the full load is measured on too [min] (default 3; 0: none)")
    ap.add_argument("--dir", default=None, help="where the records go (default: a temporary directory)")
    ap.add_argument("--keep", action="store_true", help="keep the records")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="piezolin-report-bench-", dir=args.dir))
    need_gb = args.minutes * 60 * RATE_HZ * 59 / 1e9 * 1.05
    free_gb = shutil.disk_usage(work).free / 1e9
    if free_gb < need_gb + 1:
        print(f"{work}: {free_gb:.1f} GB free, the record needs {need_gb:.1f} GB", file=sys.stderr)
        return 2
    report_cmd = [sys.executable, "-m", "piezolin", "report"]
    rows = []
    try:
        sizes = [m for m in (args.full_load_minutes, args.minutes) if m > 0]
        for minutes in sizes:
            path = work / f"run_{minutes:g}min.npz"
            n, write_s = write_record(path, minutes)
            gb = path.stat().st_size / 1e9
            wall, rss, out = run_child([*report_cmd, str(path), "--out", str(work / f"report_{minutes:g}")])
            m = json.loads(out)[path.stem]
            rows.append(("piezolin report (chunks)", minutes, n, gb, write_s, wall, rss, m))
            if minutes == args.full_load_minutes:
                wall, rss, out = run_child([sys.executable, "-c", FULL_LOAD, str(path), str(work / "full")])
                rows.append(("full load (before #24)", minutes, n, gb, write_s, wall, rss, json.loads(out)["run"]))
            if not args.keep:
                path.unlink()
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    print(f"\n{'path':26} {'min':>5} {'rows':>11} {'GB':>6} {'write s':>8} {'report s':>9} {'peak RSS MB':>12} "
          f"{'B/row':>6}  hysteresis %, phase °, gain, RMSE µm")
    for what, minutes, n, gb, write_s, wall, rss, m in rows:
        print(f"{what:26} {minutes:5g} {n:11d} {gb:6.2f} {write_s:8.1f} {wall:9.1f} {rss:12.0f} "
              f"{rss * 2**20 / n:6.0f}  {m['hysteresis_percent']:.12g}, {m['phase_lag_deg']:.12g}, "
              f"{m['gain']:.12g}, {m['rmse_um']:.12g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
