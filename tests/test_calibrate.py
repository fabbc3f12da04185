"""`piezolin calibrate` against `piezolin plant` (separate processes), then a step held with the
model it wrote: the record shows the creep compensated."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import piezolin as pl
from piezolin import calibration, report
from piezolin.identification import load_model
from piezolin.sim.process import PlantProcess


def config_text(port: int, rate: float = 1000.0) -> str:
    # 1 kHz, as the demo: 500 Hz calibrations identified the plant's 1 ms lag up to 18 % long
    # (2 ms ticks resolve it poorly behind the 5 kHz amplifier).
    # A generous heartbeat timeout: a minute-long run on a loaded machine must not stop for a stall.
    return (f'[bus]\ninterface = "socketcand"\nchannel = "can0"\nhost = "127.0.0.1"\nport = {port}\ntcp_tune = true\n\n'
            f"[daemon]\nrate_hz = {rate}\nstartup_timeout_s = 5.0\nheartbeat_timeout_s = 2.0\n\n"
            "[amplifier]\nu_min_v = -80.0\nu_max_v = 80.0\nslew_v_per_s = 1e5\n")


def piezolin(*args: str, timeout: float) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "piezolin", *args], capture_output=True, text=True, timeout=timeout)


def test_calibrate_then_hold_a_step_without_creep(tmp_path: Path) -> None:
    # The default plant, with a watchdog that a stall of the loaded test machine does not trip.
    plant_cfg = tmp_path / "plant.toml"
    plant_cfg.write_text("[plant]\nwatchdog_s = 3.0\n")
    with PlantProcess("--config", str(plant_cfg), max_seconds=300) as plant:
        cfg = tmp_path / "amp.toml"
        cfg.write_text(config_text(plant.port))
        model_path = tmp_path / "model.toml"
        r = piezolin("calibrate", str(cfg), "--out", str(model_path), "--hold-s", "10",
                     "--plot", str(tmp_path / "cal.png"), timeout=240)
        if "dynamics steps was measured cleanly" in r.stderr:
            # The designed refusal when the loaded machine skipped ticks during the step.
            pytest.skip(f"machine too loaded for a clean calibration record: {r.stderr.strip().splitlines()[-1]}")
        assert r.returncode == 0, r.stderr + r.stdout
        assert "held-out validation" in r.stdout and "creep" in r.stdout and "lag" in r.stdout
        # Every step measured cleanly fitted the dynamics, and the report says how many.
        rec = report.load_run(tmp_path / "model.calibration.npz")
        clean = calibration.clean_dynamics_steps(rec.index, rec.u_v, rec.measured, 1000.0, tmp_path)
        assert f"dynamics fitted on {len(clean)} of the 6 steps" in r.stdout, r.stdout
        assert (tmp_path / "cal.png").stat().st_size > 0
        model = load_model(model_path)
        assert isinstance(model, pl.Model)
        assert model.lag_tau_s == pytest.approx(1e-3, rel=0.1)
        assert model.bending is None  # the default plant has none
        step = tmp_path / "step.toml"
        step.write_text(config_text(plant.port) + '\n[model]\nmode = "compensated"\nfile = "model.toml"\n\n'
                        '[reference]\nkind = "sine"\namp = 0.0\nfreq_hz = 0.0\noffset = 60.0\n')
        r = piezolin("run", str(step), "--quiet", "--duration", "8", "--record", str(tmp_path / "step.npz"), timeout=60)
        assert r.returncode == 0, r.stderr + r.stdout
    rec = report.load_run(tmp_path / "step.npz")
    held = rec.t_s >= 1.0
    assert rec.t_s[-1] > 7.0
    # The plant creeps 1.5 %/decade: about 1 µm of the 60 µm step from 1 s to 8 s.
    err = rec.y_um[held] - rec.yr[held]
    assert np.max(np.abs(err)) < 0.2, np.max(np.abs(err))


def test_calibration_fits_the_dynamics_on_the_cleanly_measured_steps(tmp_path: Path) -> None:
    rate = 1000.0
    u = pl.calibration_signal(rate, 80.0, step_v=5.0, hold_s=10.0)
    index = np.arange(u.size, dtype=np.int64)
    measured = np.ones(u.size, dtype=bool)
    edges = [int(round((calibration.REST_S + calibration.SINES_S + (2 * i + 1) * calibration.STEP_HOLD_S) * rate))
             for i in range(calibration.DYNAMICS_STEPS)]
    assert all(u[e - 1] == 0.0 and u[e] == 5.0 for e in edges)
    path = tmp_path / "r.npz"
    assert calibration.clean_dynamics_steps(index, u, measured, rate, path) == edges
    measured[edges[0] + 5] = False  # one reading lost 5 ms after the first edge
    measured[edges[1] + 40:edges[1] + 55] = False  # 15 % of the second's 0.1 s, after its first 20 ms
    measured[edges[2] + 30:edges[2] + 35] = False  # 5 %, after the first 20 ms: clean enough
    assert calibration.clean_dynamics_steps(index, u, measured, rate, path) == edges[2:]
    # At a rate where the parts do not round alike, the edges still are the rising ones.
    for odd in (333.0, 1001.0):
        uo = pl.calibration_signal(odd, 80.0, step_v=5.0, hold_s=10.0)
        ks = calibration.clean_dynamics_steps(np.arange(uo.size, dtype=np.int64), uo, np.ones(uo.size, dtype=bool),
                                              odd, path)
        assert len(ks) == calibration.DYNAMICS_STEPS
        for i, k in enumerate(ks):
            assert uo[k - 1] == 0.0 and uo[k] == 5.0
            nominal = (calibration.REST_S + calibration.SINES_S + (2 * i + 1) * calibration.STEP_HOLD_S) * odd
            assert abs(k - nominal) < 20, (i, k, nominal)
    # A skipped tick at the edge holds 0 V one tick longer: the step is where the voltage moved.
    late = u.copy()
    late[edges[2]] = 0.0
    assert calibration.clean_dynamics_steps(index, late, measured, rate, path) == [edges[2] + 1, *edges[3:]]
    measured[edges[2] + 1] = measured[edges[3] + 19] = False
    for e in edges[4:]:
        measured[e] = False
    with pytest.raises(calibration.CalibrationError,
                       match=r"r\.npz: none of the 6 dynamics steps was measured cleanly .*missing: 1 %, 15 %, 6 %, 1 %, 1 %, 1 %"):
        calibration.clean_dynamics_steps(index, u, measured, rate, path)
