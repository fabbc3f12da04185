"""`piezolin demo --xy --quick`: a raster on a simulated coupled XY actuator through the daemon
(a separate amplifier process of two axes over CAN FD); the grid a microscope user reads, before
and after the coupling is taken out."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
from test_demo import run_demo


@pytest.fixture(scope="module")
def xy_out(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return run_demo(tmp_path_factory.mktemp("xy"), "--xy", "--quick", says=("complete and decoupled",), timeout_s=900)


def test_the_coupling_is_found_and_taken_out_of_the_raster(xy_out: Path) -> None:
    r = json.loads((xy_out / "report.json").read_text())
    k = r["coupling_identified"]
    assert abs(k[1][0] - 0.05) < 0.001 and abs(k[0][1] + 0.02) < 0.001, k  # the demo's 5 % and −2 %
    # Measured (2 kHz, 20 lines): coupling 5.02-5.03 % in every run but the decoupled one
    # (0.06 %), grid largest 27.3 / 6.9 / 2.6 / 0.26 %, RMS 15.4 / 5.0 / 1.6 / 0.09 %: issue 22's
    # goals for the decoupled run are 0.5 % and 0.2 %, coupling 0.2 %.
    for mode in ("uncompensated", "hysteresis only", "complete"):
        assert 4.8 < r[mode]["coupling_percent"] < 5.3, (mode, r[mode])
    d = r["complete, decoupled"]
    assert d["coupling_percent"] <= 0.2 and d["grid_max_percent"] <= 0.5 and d["grid_rms_percent"] <= 0.2, d
    grid = [r[m]["grid_max_percent"] for m in ("uncompensated", "hysteresis only", "complete", "complete, decoupled")]
    assert grid == sorted(grid, reverse=True), grid  # each step of compensation draws a truer grid
    assert (xy_out / "xy_grid.png").stat().st_size > 10_000
    assert "| complete, decoupled |" in (xy_out / "report.md").read_text()


@pytest.mark.parametrize("extra, named", [(["--paper"], "--paper"), (["--frequency", "1"], "--frequency"),
                                          (["--periods", "2"], "--periods"), (["--ideal-plant"], "--ideal-plant"),
                                          (["--profile", "piezolin"], "--profile")])
def test_xy_refuses_the_daemons_options_naming_them(extra: list[str], named: str, tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "piezolin", "demo", "--xy", *extra, "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and named in r.stderr and "not with --xy" in r.stderr, r.stderr
