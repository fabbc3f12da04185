"""The hysteresis families from Python: the asymmetric generalized Bouc-Wen and the
Prandtl–Ishlinskii model with asymmetric plays, each behind an optional field-dependent gain and
a dead time; their compensators, model files, and the simulated plant made of them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import piezolin as pl
from piezolin import config, sim
from piezolin.model_file import load_model, model_dict, model_from_dict

FS = 10_000.0
PAPER = pl.BoucWen(dp=1.6, a=0.9, b=0.008, gamma=0.008)
#: Flores, Aldana & Rakotondrabe's actuator: bounded and invertible for unipolar drive.
FLORES = pl.GeneralizedBoucWen.flores()
PLAYS = pl.PrandtlIshlinskii(1.0, [(1.0, 0.5, 0.2), (5.0, 4.0, 0.3), (20.0, 18.0, 0.1), (40.0, 35.0, 0.05)])


def voltages(lo: float, hi: float, n: int = 20_000) -> np.ndarray:
    """A sweep with reversals and minor loops within [lo, hi] V, at rest first."""
    t = np.arange(n) / FS
    mid, amp = (lo + hi) / 2, (hi - lo) / 2
    u = mid + amp * np.sin(2 * np.pi * 3 * t) * np.linspace(1.0, 0.3, n) + 0.1 * amp * np.sin(2 * np.pi * 37 * t)
    return np.clip(np.concatenate((np.linspace(0.0, u[0], 500), u)), lo, hi)


def test_the_papers_model_is_the_generalized_one_with_beta0_gamma_and_beta1_b() -> None:
    as_general = pl.GeneralizedBoucWen(1.6, 0.9, [0.008, 0.008, 0, 0, 0, 0, 0])
    u = 80 * np.sin(2 * np.pi * np.arange(3000) / 1000.0)
    np.testing.assert_allclose(pl.Model(as_general).simulate(u, 1000.0), PAPER.simulate(u), rtol=0, atol=1e-9)


@pytest.mark.parametrize(("hysteresis", "limits", "extra"), [
    (FLORES, (0.0, 150.0), {}),
    (FLORES, (0.0, 150.0), {"lag_tau_s": 1e-3, "dead_time_s": 2e-4, "creep": [(0.02, 1.0)]}),
    (PLAYS, (-100.0, 100.0), {"input_map": (1e-4, 5e-6)}),
    (PLAYS, (-100.0, 100.0), {"input_map": (1e-4, 5e-6), "lag_tau_s": 5e-4, "dead_time_s": 1e-4}),
    (PAPER, (-100.0, 100.0), {"input_map": (-2e-4, 8e-6), "lag_tau_s": 1e-3}),
])
def test_each_family_compensates_its_own_model_exactly(hysteresis: object, limits: tuple[float, float],
                                                       extra: dict) -> None:
    # The reference is what the model itself does with a voltage sweep inside the limits, so
    # every sample is reachable; the lag inverted exactly, the dead time (whole samples)
    # previewed.
    model = pl.Model(hysteresis, voltage_range_v=limits, **extra)  # type: ignore[arg-type]
    yr = model.simulate(voltages(limits[0] + 2.0, limits[1] - 2.0), FS)
    comp = pl.Compensator(model, u_min=limits[0], u_max=limits[1], fs=FS, smoothing_s=0.0)
    assert comp.margin_um_per_v > 0 and comp.delay_s == pytest.approx(extra.get("dead_time_s", 0.0))
    y = model.simulate(comp.compensate(yr), FS)
    assert np.max(np.abs(y - yr)[:-5]) < 1e-7  # the preview holds the last sample past the end


def test_a_model_not_invertible_within_the_limits_is_refused_naming_the_condition() -> None:
    # Flores' actuator rising through negative voltages with h > 0 has Φ < 0: unbounded.
    with pytest.raises(pl.ParameterError, match=r"generalized Bouc-Wen: .*rising, h > 0, u < 0") as e:
        pl.Model(FLORES, voltage_range_v=(-150.0, 150.0))
    assert e.value.name == "hysteresis"
    with pytest.raises(pl.ParameterError, match="hysteresis must be a BoucWen, GeneralizedBoucWen or PrandtlIshlinskii"):
        pl.Model("paper")  # type: ignore[arg-type]
    with pytest.raises(pl.ParameterError, match="plays.r_up_v"):
        pl.PrandtlIshlinskii(1.0, [(5.0, 5.0, 0.1), (1.0, 1.0, 0.1)])  # thresholds not sorted


def test_model_files_keep_every_family_and_part(tmp_path: Path) -> None:
    models = [
        pl.Model(FLORES, voltage_range_v=(0.0, 150.0), lag_tau_s=1e-3, dead_time_s=2e-4, creep=[(0.01, 1.0)]),
        pl.Model(PLAYS, input_map=(1e-4, 5e-6), voltage_range_v=(-100.0, 100.0), bending=(800.0, 0.02)),
        pl.Model(PAPER, input_map=(-2e-4, 8e-6)),
    ]
    for i, m in enumerate(models):
        assert model_from_dict(model_dict(m)) == m
        fit = pl.Fit(model=m, offset=0.0, h0=0.0, rmse=0.0, nrmse=0.0, r2=1.0, iterations=0, std_errors={},
                     invertible=True, invertibility_bound=0.0, message=None, samples=0)
        assert load_model(fit.save(tmp_path / f"m{i}.toml")) == m
    assert model_dict(PAPER) == PAPER.to_dict()  # the paper's model alone is written as it always was


@pytest.mark.parametrize(("table", "message"), [
    ({"family": "preisach", "dp": 1.6}, r"\[model\] family = 'preisach': must be bouc-wen, generalized-bouc-wen, "
                                        r"prandtl-ishlinskii"),
    ({"family": "generalized-bouc-wen", "dp": 1.6, "beta": [0.0] * 7}, r"missing model parameter \"alpha\""),
    ({"family": "prandtl-ishlinskii", "p0_um_per_v": 1.0, "r_up_v": [1.0], "r_down_v": [1.0],
      "weight_um_per_v": [0.1], "gamma": 0.1}, r"\[model\] gamma: not a parameter of the prandtl-ishlinskii family"),
    ({"dp": 1.6, "a": 0.9, "b": 0.008, "gamma": 0.008, "input_map": {"c2_per_v": 1e-4}},
     r"\[model.input_map\] needs exactly the numbers c2_per_v and c3_per_v2"),
    ({"dp": 1.6, "a": 0.9, "b": 0.008, "gamma": 0.008, "hysteresis": 1}, r"unknown key\(s\) in \[model\]: hysteresis"),
])
def test_a_bad_model_file_is_refused_naming_the_key(tmp_path: Path, table: dict, message: str) -> None:
    with pytest.raises(pl.ParameterError, match=message):
        model_from_dict(table)
    # Through the daemon's configuration: a ConfigError (exit 2) naming the file and the key.
    lines = [f"{k} = {v!r}".replace("'", '"').replace("True", "true") for k, v in table.items()
             if not isinstance(v, dict)]
    tables = [f"\n[model.{k}]\n" + "\n".join(f"{a} = {b!r}" for a, b in v.items()) for k, v in table.items()
              if isinstance(v, dict)]
    (tmp_path / "m.toml").write_text("[model]\n" + "\n".join(lines) + "".join(tables) + "\n")
    data = {"bus": {"interface": "virtual"}, "model": {"file": "m.toml"},
            "reference": {"kind": "sine", "amp": 1.0, "freq_hz": 1.0}}
    with pytest.raises(config.ConfigError, match=r"\[model\] file = 'm.toml': .*" + message.removeprefix(r"\[model\] ")):
        config.parse(data, base=tmp_path)


def test_the_daemons_configuration_takes_a_family_inline_and_runs_its_compensator() -> None:
    data = {"bus": {"interface": "virtual"},
            "amplifier": {"u_min_v": -80.0, "u_max_v": 80.0},
            "model": {"family": "prandtl-ishlinskii", "p0_um_per_v": 1.0, "r_up_v": [1.0, 5.0],
                      "r_down_v": [0.5, 4.0], "weight_um_per_v": [0.2, 0.3]},
            "reference": {"kind": "sine", "amp": 40.0, "freq_hz": 1.0}}
    cfg = config.parse(data)
    assert isinstance(cfg.model, pl.Model) and cfg.model.family == "prandtl-ishlinskii"
    assert cfg.loop.measure_tick_cost_s() > 0


def test_random_actuators_are_seeded_asymmetric_and_compensable() -> None:
    a, b = sim.Plant.random_params(11), sim.Plant.random_params(11)
    assert a.keys() == set(sim.PLANT_KEYS) and model_dict(a["model"]) == model_dict(b["model"])
    families = {pl.Model(sim.Plant.random_params(s)["model"]).family for s in range(12)}
    assert families == {"generalized-bouc-wen", "prandtl-ishlinskii"}
    for seed in range(4):
        p = sim.Plant.random_params(seed, rate_hz=FS)
        assert p["input_map"] is not None and 0 <= p["dead_time_s"] <= 3 / FS + 1e-12
        model = pl.Model(p["model"], input_map=p["input_map"], voltage_range_v=(-100.0, 100.0))
        assert pl.Compensator(model, u_min=-80.0, u_max=80.0).margin_um_per_v > 0
    plant = sim.Plant.random(5)
    y = plant.run(voltages(-75.0, 75.0, 5000), FS)
    assert np.all(np.isfinite(y)) and np.ptp(y) > 50.0
