"""`piezolin demo` (the paper's experiment end to end, short) and `piezolin report`."""

import json
import subprocess
import sys
from pathlib import Path

import pytest


@pytest.fixture(scope="module")
def demo_out(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("demo")
    r = subprocess.run(
        [sys.executable, "-m", "piezolin", "demo", "--out", str(out), "--frequency", "2", "--periods", "3"],
        capture_output=True, text=True, timeout=300,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    assert "compensated" in r.stdout and "paper" in r.stdout
    return out


def test_short_demo_report(demo_out: Path) -> None:
    report = json.loads((demo_out / "report.json").read_text())
    assert set(report) >= {"frequency_hz", "identified", "true", "uncompensated", "compensated", "daemon"}
    assert set(report["identified"]) == {"dp", "a", "b", "gamma", "nrmse"}
    for run in ("uncompensated", "compensated"):
        assert set(report[run]) == {"hysteresis_percent", "phase_lag_deg", "gain", "rmse_um", "max_error_um"}
    assert set(report["daemon"]) == {"rate_hz", "ticks", "missed_ticks", "lateness_p99_us"}
    u, c = report["uncompensated"], report["compensated"]
    assert u["hysteresis_percent"] > 30
    assert c["hysteresis_percent"] < u["hysteresis_percent"] / 5
    assert abs(c["gain"] - 1) < 0.05
    for name in ("fig4_identification.png", "fig5a_loops.png", "fig5b_tracking.png", "lateness.png", "report.md",
                 "params.toml"):
        assert (demo_out / name).stat().st_size > 500, name
    assert "| hysteresis % |" in (demo_out / "report.md").read_text()


def test_report_command_on_recorded_runs(demo_out: Path, tmp_path: Path) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "piezolin", "report", str(demo_out / "compensated.npz"), "--vs",
         str(demo_out / "uncompensated.npz"), "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=120,
    )
    assert r.returncode == 0, r.stderr
    result = json.loads((tmp_path / "report.json").read_text())
    assert result["frequency_hz"] == 2.0
    assert result["compensated"]["hysteresis_percent"] < result["uncompensated"]["hysteresis_percent"]
    for name in ("loops.png", "tracking.png", "lateness.png"):
        assert (tmp_path / name).exists()


def test_report_rejects_a_non_record(tmp_path: Path) -> None:
    bad = tmp_path / "x.npz"
    bad.write_bytes(b"not a zip")
    r = subprocess.run([sys.executable, "-m", "piezolin", "report", str(bad), "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "not a piezolin record" in r.stderr


def test_demo_rejects_bad_arguments(tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "piezolin", "demo", "--out", str(tmp_path), "--frequency", "50"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "frequency must be in (0, 5] Hz" in r.stderr
