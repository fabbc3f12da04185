"""`piezolin demo` (offline): the paper's experiment, figures and report."""

import json
import subprocess
import sys
from pathlib import Path


def test_demo_cli(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    r = subprocess.run(
        [sys.executable, "-m", "piezolin", "demo", "--out", str(out), "--frequency", "1", "--rate", "500"],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    assert "hysteresis" in r.stdout
    report = json.loads((out / "report.json").read_text())
    assert 45 < report["actuator_hysteresis_percent"] < 55
    assert report["uncompensated"]["hysteresis_percent"] > 30
    assert report["compensated"]["hysteresis_percent"] < 0.01
    assert abs(report["compensated"]["gain"] - 1) < 1e-9
    assert (out / "loops.png").stat().st_size > 10_000


def test_demo_rejects_bad_arguments(tmp_path: Path) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "piezolin", "demo", "--out", str(tmp_path), "--frequency", "600"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2
    assert "frequency=600.0 Hz" in r.stderr
