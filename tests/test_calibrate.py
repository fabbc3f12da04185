"""`piezolin calibrate` against `piezolin plant` (separate processes), then a step held with the
model it wrote: the record shows the creep compensated, relative to rest whatever the sensor's
zero offset."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import piezolin as pl
from piezolin import _toml as tomllib
from piezolin import calibration, report, sim
from piezolin.identification import load_model
from piezolin.model_file import FAMILIES
from piezolin.sim.process import PlantProcess

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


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
    # The default plant with a sensor reading -5.9 µm at rest, a watchdog that a stall of the
    # loaded test machine does not trip, and setpoints that queued while it stalled applied a
    # tick apart, as sent (``--rate-hz``, as the demo's): the step's first tick asks for 80 V
    # (the lag's inverse), and a plant that applied it for microseconds only would be left on
    # another branch of its hysteresis than the compensator's model, 20 µm off for the whole
    # hold (seen once in two runs with one core kept busy).
    plant_cfg = tmp_path / "plant.toml"
    plant_cfg.write_text("[plant]\nwatchdog_s = 3.0\noffset_um = -5.9\n")
    with PlantProcess("--config", str(plant_cfg), "--rate-hz", "1000", max_seconds=300) as plant:
        cfg = tmp_path / "amp.toml"
        cfg.write_text(config_text(plant.port))
        model_path = tmp_path / "model.toml"
        r = piezolin("calibrate", str(cfg), "--out", str(model_path), "--hold-s", "10",
                     "--plot", str(tmp_path / "cal.png"), timeout=240)
        assert r.returncode == 0, r.stderr + r.stdout
        assert "held-out validation" in r.stdout and "creep" in r.stdout and "lag" in r.stdout
        assert (tmp_path / "cal.png").stat().st_size > 0
        model = load_model(model_path)
        assert isinstance(model, pl.Model)
        # The Python API gives the same model from the same record (without its held-out end),
        # of the family chosen, held invertible within the amplifier's limits as calibrate does.
        # The default plant is symmetric: the paper's family is chosen (the others fit it no
        # better on the held-out part).
        saved = tomllib.loads(model_path.read_text())
        assert saved["selection"]["chosen"] == "bouc-wen" and saved["selection"]["forced"] is False
        assert set(saved["selection"]) == {"chosen", "forced", *FAMILIES}
        assert "model families fitted, bouc-wen chosen" in r.stdout, r.stdout
        u, y = pl.load_record(tmp_path / "model.calibration.npz")
        n_id = u.size - round(calibration.VALIDATION_S * 1000.0)
        fit = pl.identify(u[:n_id], y[:n_id], fs=1000.0, creep=True, dynamics=True, model="bouc-wen",
                          voltage_range_v=(-80.0, 80.0))
        assert fit.model == model
        assert f"dynamics fitted on {len(fit.dynamics_steps)} of the 12 edges of the 6 steps" in r.stdout, r.stdout
        assert model.lag_tau_s == pytest.approx(1e-3, rel=0.1)
        assert model.bending is None  # the default plant has none
        # The sensor's offset is written beside the model, and the daemon takes it off.
        offset_um = tomllib.loads(model_path.read_text())["sensor"]["offset_um"]
        assert offset_um == pytest.approx(-5.9, abs=0.1), offset_um
        assert f"sensor offset {offset_um:.4g} µm" in r.stdout
        step = tmp_path / "step.toml"
        step.write_text(config_text(plant.port) + '\n[model]\nmode = "compensated"\nfile = "model.toml"\n\n'
                        '[reference]\nkind = "sine"\namp = 0.0\nfreq_hz = 0.0\noffset = 60.0\n')
        r = piezolin("run", str(step), "--quiet", "--duration", "8", "--record", str(tmp_path / "step.npz"), timeout=60)
        assert r.returncode == 0, r.stderr + r.stdout
    rec = report.load_run(tmp_path / "step.npz")
    assert rec.stats["sensor_offset_um"] == offset_um
    # The readings that answer their ticks, as the metrics take them (Run.y_um also holds those
    # the record flags untrusted: at the end of a loaded run, seen for the last 25 ticks).
    held = (rec.t_s >= 1.0) & rec.measured
    assert rec.t_s[-1] > 7.0
    # The plant creeps 1.5 %/decade: about 1 µm of the 60 µm step from 1 s to 8 s; the reference
    # and the recorded readings are relative to rest.
    err = rec.y_um[held] - rec.yr[held]
    assert np.max(np.abs(err)) < 0.2, np.max(np.abs(err))


def test_calibration_fits_every_step_on_the_readings_that_exist() -> None:
    # The default plant (noise, creep, 1 ms lag behind the 5 kHz amplifier) through the
    # calibration signal at 1 kHz, offline; then 3 % of the readings missing in gaps of 1 to 5
    # ticks spread over the record (a loaded machine's skipped ticks): the dynamics are still
    # fitted on every edge of the six steps, and the model hardly moves.
    rate = 1000.0
    u = pl.calibration_signal(rate, 80.0, step_v=5.0, hold_s=10.0)
    y = sim.Plant(seed=3).run(u, rate)
    n_id = u.size - round(calibration.VALIDATION_S * rate)
    whole = pl.identify(u[:n_id], y[:n_id], fs=rate, creep=True, dynamics=True)
    edges = [int(round((calibration.REST_S + calibration.SINES_S + (i + 1) * calibration.STEP_HOLD_S) * rate))
             for i in range(2 * calibration.DYNAMICS_STEPS)]
    assert whole.dynamics_steps == edges
    gaps = y.copy()
    rng = np.random.default_rng(1)
    k = 0
    while k < gaps.size:
        if rng.random() < 0.01:
            n = int(rng.integers(1, 6))
            gaps[k:k + n] = np.nan
            k += n
        k += 1
    for e in edges[::3]:  # and in some steps' windows, one right after the edge
        gaps[e + 1:e + 4] = np.nan
    assert 0.02 < np.mean(np.isnan(gaps)) < 0.05
    holed = pl.identify(u[:n_id], gaps[:n_id], fs=rate, creep=True, dynamics=True)
    assert holed.dynamics_steps == edges
    assert isinstance(whole.model, pl.Model) and isinstance(holed.model, pl.Model)
    assert whole.model.lag_tau_s == pytest.approx(1e-3, rel=0.02)
    assert holed.model.lag_tau_s == pytest.approx(whole.model.lag_tau_s, rel=0.01)
    assert holed.model.hysteresis.dp == pytest.approx(whole.model.hysteresis.dp, rel=1e-3)
    # With nine tenths of every step's window missing, the refusal says why.
    for e in edges:
        gaps[e:e + 90] = np.nan
    with pytest.raises(pl.InputError, match=r"none of the 12 voltage step\(s\) .* has readings for 20 % of the 0.1 s"):
        pl.identify(u[:n_id], gaps[:n_id], fs=rate, creep=True, dynamics=True)


def test_the_10_khz_recipe_calibrates_the_bending_mode(tmp_path: Path) -> None:
    # The README's 10 kHz recipe, short: `examples/sim10k.toml` as written (its port the test
    # plant's, and no CPU pinned: on a loaded test machine the CPU it names may be the busy
    # one) against `piezolin plant --rate-hz 10000 --bending 800:0.02`, 10 s holds. Whatever
    # ticks a loaded machine skips, the model has the plant's lag and mode.
    text = (EXAMPLES / "sim10k.toml").read_text()
    assert "\ncpu = 0 " in text and "port = 29536\n" in text and "heartbeat_timeout_s = 1.0" in text
    with PlantProcess("--rate-hz", "10000", "--bending", "800:0.02", max_seconds=400) as plant:
        cfg = tmp_path / "sim10k.toml"
        # and a heartbeat timeout that a stall of a loaded test machine does not reach
        cfg.write_text(text.replace("port = 29536\n", f"port = {plant.port}\n").replace("\ncpu = 0 ", "\n# cpu = 0 ")
                       .replace("heartbeat_timeout_s = 1.0", "heartbeat_timeout_s = 2.0"))
        model_path = tmp_path / "model.toml"
        r = piezolin("calibrate", str(cfg), "--out", str(model_path), "--hold-s", "10", "--model", "bouc-wen",
                     timeout=360)
    assert r.returncode == 0, r.stderr + r.stdout
    model = load_model(model_path)
    assert isinstance(model, pl.Model) and model.bending is not None
    freq_hz, damping = model.bending
    assert freq_hz == pytest.approx(800.0, rel=0.02) and damping == pytest.approx(0.02, rel=0.3)
    assert model.lag_tau_s == pytest.approx(1e-3, rel=0.15)
    # Every tick of the 69 s signal is in the record, a skipped one as a flagged row.
    with np.load(tmp_path / "model.calibration.npz") as z:
        index = z["index"]
    assert index[0] == 0 and np.all(np.diff(index) == 1) and index.size >= calibration.duration_s(10.0) * 10_000
