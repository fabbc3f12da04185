"""Asymmetric actuators: every family fitted to the calibration record, the one that predicts
its held-out end kept, and its compensator tracking where the paper's symmetric model does not.

The complaint: on a stack with a field-dependent gain the paper's model gave no compensator at
all, and on one whose loops are not Bouc-Wen it left 5-10 % of the reference's peak-to-peak.
Offline (no daemon) at 1 kHz, on two seeded random actuators of the plant's family."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import piezolin as pl
from piezolin import _toml as tomllib
from piezolin import calibration, selection
from piezolin.selection import NoUsableModel
from piezolin.sim import Plant

FS = 1000.0
LIMIT_V = 80.0


def calibration_record(params: dict[str, object]) -> tuple[np.ndarray, np.ndarray]:
    u = pl.calibration_signal(FS, LIMIT_V, step_v=5.0, hold_s=10.0)
    return u, Plant(**params).run(u, FS)


def largest_error_percent_pp(params: dict[str, object], model: pl.Model, offset_um: float, yr: np.ndarray) -> float:
    comp = pl.Compensator(model, u_min=-LIMIT_V, u_max=LIMIT_V, fs=FS)
    y = Plant(**params).run(comp.compensate(yr), FS) - offset_um
    assert comp.clipped == 0
    steady = slice(int(FS), yr.size)  # after the first period
    return float(100 * np.max(np.abs(y[steady] - yr[steady])) / np.ptp(yr[steady]))


@pytest.mark.parametrize("seed, hysteresis, family", [(7, "generalized-bouc-wen", "generalized-bouc-wen"),
                                                      (3, "plays", "prandtl-ishlinskii")])
def test_an_asymmetric_actuator_gets_its_family_and_tracks_within_one_percent(
        seed: int, hysteresis: str, family: str, tmp_path: Path) -> None:
    params = Plant.random_params(seed, rate_hz=FS, hysteresis=hysteresis)  # type: ignore[arg-type]
    u, y = calibration_record(params)
    fit = pl.identify(u, y, fs=FS, creep=True, dynamics=True, model="auto", voltage_range_v=(-LIMIT_V, LIMIT_V))
    assert fit.selection is not None and not fit.selection.forced
    assert fit.selection.chosen.family == family, fit.selection.table()
    assert [c.family for c in fit.selection.candidates] == ["bouc-wen", "generalized-bouc-wen", "prandtl-ishlinskii"]
    assert fit.usable and fit.margin_um_per_v > 0 and isinstance(fit.model, pl.Model)
    assert fit.model.family == family and fit.model.input_map is not None
    table = fit.selection.table()
    assert f"{family} chosen" in table and "← chosen" in table and "validation RMSE" in table
    # 1 Hz, 120 µm peak-to-peak about 0 (within reach of both actuators at 80 V): the goal is
    # 1 % of the peak-to-peak; measured 0.04 % (seed 7) and 0.54 % (seed 3).
    yr = 60.0 * np.sin(2 * np.pi * np.arange(int(3 * FS)) / FS)
    chosen = largest_error_percent_pp(params, fit.model, fit.offset, yr)
    assert chosen < 1.0, table
    # The paper's symmetric model, forced, predicts the held-out part worse.
    paper = next(c for c in fit.selection.candidates if c.family == "bouc-wen")
    assert paper.validation_rmse_um > 2 * fit.selection.chosen.validation_rmse_um, table
    # The model file names the family and keeps every family's figures.
    path = fit.save(tmp_path / "model.toml", selection=fit.selection)
    saved = tomllib.loads(path.read_text())
    assert saved["model"]["family"] == family and saved["selection"]["chosen"] == family
    assert set(saved["selection"]["bouc-wen"]) >= {"validation_rmse_um", "margin_um_per_v", "cost_ns_per_sample"}
    assert pl.load_model(path) == fit.model


def test_a_forced_family_is_kept_and_said_so() -> None:
    params = Plant.random_params(7, rate_hz=FS, hysteresis="generalized-bouc-wen")
    u, y = calibration_record(params)
    fit = pl.identify(u, y, fs=FS, creep=True, dynamics=True, model="auto", voltage_range_v=(-LIMIT_V, LIMIT_V))
    forced = selection.select(u, y, u.size - round(calibration.VALIDATION_S * FS), fs=FS, u_min_v=-LIMIT_V,
                                 u_max_v=LIMIT_V, model="prandtl-ishlinskii", creep=True, dynamics=True)
    assert forced.forced and forced.chosen.family == "prandtl-ishlinskii" and len(forced.candidates) == 1
    assert "prandtl-ishlinskii chosen (forced)" in forced.table()
    assert forced.chosen.fit.model.family == "prandtl-ishlinskii"
    assert fit.selection is not None and fit.selection.chosen.family != "prandtl-ishlinskii"


def test_no_usable_model_says_why_for_each_family() -> None:
    # Readings that do not follow the voltage at all: no family explains them.
    u = pl.calibration_signal(FS, LIMIT_V, step_v=5.0, hold_s=10.0)
    y = np.random.default_rng(1).normal(0.0, 20.0, u.size)
    with pytest.raises(NoUsableModel) as e:
        pl.identify(u, y, fs=FS, creep=True, dynamics=True, model="auto", voltage_range_v=(-LIMIT_V, LIMIT_V))
    assert isinstance(e.value, pl.InputError)
    for family in ("bouc-wen", "generalized-bouc-wen", "prandtl-ishlinskii"):
        assert f"{family}: " in str(e.value), str(e.value)


@pytest.mark.parametrize("bad, message", [
    ({"model": "preisach"}, "model = 'preisach': must be 'auto' or one of bouc-wen, generalized-bouc-wen"),
    ({"model": "auto"}, "model='auto' validates on the record's end and needs the sample rate fs"),
    ({"model": "generalized-bouc-wen"}, "identifying the generalized-bouc-wen family, an input map or a voltage range "
                                        "needs the sample rate fs"),
    ({"fs": FS, "voltage_range_v": (80.0, -80.0)}, "voltage_range_v must be (lo, hi) in V with lo < hi, got (80.0, -80.0)"),
    ({"fs": FS, "model": "prandtl-ishlinskii", "plays": 0}, "plays must be an integer >= 1, got 0"),
])
def test_identify_names_a_bad_family_option(bad: dict[str, object], message: str) -> None:
    u = 50.0 * np.sin(2 * np.pi * np.arange(2000) / FS)
    with pytest.raises(pl.ParameterError) as e:
        pl.identify(u, u, **bad)  # type: ignore[arg-type]
    assert message in str(e.value)


def test_the_dead_time_is_fitted_and_can_be_left_out() -> None:
    # 1.9 samples of dead time behind a 1.3 ms lag: recovered by default; with dead_time=False
    # the lag alone is fitted, and takes the delay.
    params = Plant.random_params(1, rate_hz=FS, hysteresis="generalized-bouc-wen")
    u, y = calibration_record(params)
    kw = dict(fs=FS, creep=True, dynamics=True, model="generalized-bouc-wen", voltage_range_v=(-LIMIT_V, LIMIT_V))
    fitted = pl.identify(u, y, **kw)  # type: ignore[arg-type]
    assert isinstance(fitted.model, pl.Model)
    assert fitted.model.dead_time_s * FS == pytest.approx(params["dead_time_s"] * FS, abs=0.1)  # type: ignore[operator]
    assert fitted.model.lag_tau_s == pytest.approx(params["lag_tau_s"], rel=0.05)
    lag_only = pl.identify(u, y, dead_time=False, **kw)  # type: ignore[arg-type]
    assert isinstance(lag_only.model, pl.Model) and lag_only.model.dead_time_s == 0.0
    assert lag_only.model.lag_tau_s > fitted.model.lag_tau_s


@pytest.mark.parametrize("centre_um", [40.0, -40.0])
def test_offset_sines_from_rest_track_within_one_percent_on_irregular_plays(centre_um: float) -> None:
    # The complaint: a stack of plays whose asymmetry changes sign from one width to the next
    # (seed 16), calibrated as usual, tracked 1 Hz sines of 40 µm about ±40 µm from rest 1.5-1.7 %
    # off, a constant offset: the wide plays those loops never reach keep the state the first
    # stroke left them in, which only their fitted shifts tell. Measured: 0.41 / 0.45 %.
    params = Plant.random_params(16, rate_hz=FS, hysteresis="plays")
    u, y = calibration_record(params)
    fit = pl.identify(u, y, fs=FS, creep=True, dynamics=True, model="prandtl-ishlinskii",
                      voltage_range_v=(-LIMIT_V, LIMIT_V))
    assert isinstance(fit.model, pl.Model)
    comp = pl.Compensator(fit.model, u_min=-LIMIT_V, u_max=LIMIT_V, fs=FS)
    ramp = centre_um * np.sin(np.pi / 2 * np.arange(int(0.5 * FS)) / (0.5 * FS)) ** 2
    yr = np.concatenate((ramp, centre_um + 40.0 * np.sin(2 * np.pi * np.arange(int(3 * FS)) / FS)))
    lead = comp.lead_samples  # the daemon's: the reference's start held for the preview
    y = Plant(**params).run(comp.compensate(np.concatenate((np.full(lead, 0.0), yr))), FS)[lead:] - fit.offset
    steady = slice(ramp.size + int(FS), yr.size)  # after the first period
    assert comp.clipped == 0
    assert 100 * np.max(np.abs(y[steady] - yr[steady])) / np.ptp(yr[steady]) < 1.0
