"""Identification: recovery, noise, offsets, records that start mid-loop, files, CLI, errors."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import PAPER, sine

import piezolin as pl


def record(params: dict, fs: float = 1000.0, periods: float = 3, noise_um: float = 0.0, offset_um: float = 0.0,
           skip_s: float = 0.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The paper's excitation (80 V sine at 0.1 Hz) through a known model."""
    n_skip = int(skip_s * fs)
    u = sine(80, 0.1, fs, periods + skip_s * 0.1)
    y = pl.BoucWen(**params).simulate(u)
    y = y + offset_um + np.random.default_rng(seed).normal(0, noise_um, y.size) if noise_um else y + offset_um
    return u[n_skip:], y[n_skip:]


@pytest.mark.parametrize(
    "params",
    [PAPER, {"dp": 1.2, "a": 0.5, "b": 0.012, "gamma": 0.004}, {"dp": 2.0, "a": 1.1, "b": 0.003, "gamma": 0.009}],
)
def test_recovers_noise_free_parameters(params: dict) -> None:
    u, y = record(params, fs=200, periods=2)
    fit = pl.identify(u, y)
    got = fit.model.to_dict()
    for k, v in params.items():
        assert got[k] == pytest.approx(v, rel=1e-6), k
    assert got["n"] == 1.0 and fit.invertible and fit.message is None
    assert fit.rmse < 5e-13 and fit.r2 > 1 - 1e-12  # rounding: 1.2e-14 to 4.9e-14 µm measured


def test_noise_offset_and_mid_loop_start() -> None:
    u, y = record(PAPER, noise_um=0.010, offset_um=1.0, skip_s=2.5, seed=3)
    fit = pl.identify(u, y)
    got = fit.model.to_dict()
    for k, v in PAPER.items():
        assert got[k] == pytest.approx(v, rel=0.01), k
    assert fit.offset == pytest.approx(1.0, abs=0.01)
    assert fit.h0 != pytest.approx(0.0, abs=0.1)  # starts mid-loop, and the fit knows
    assert fit.rmse == pytest.approx(0.010, rel=0.10)
    assert set(fit.std_errors) == {"dp", "a", "b", "gamma", "offset", "h0"}
    assert all(0 < v < 0.01 * max(abs(got.get(k, 1.0)), 1.0) for k, v in fit.std_errors.items() if k in got)


def test_free_exponent() -> None:
    params = {"dp": 1.6, "a": 0.6, "b": 0.004, "gamma": 0.006, "n": 1.3}
    u = sine(70, 0.1, 50, 2)
    y = pl.BoucWen(**params).simulate(u)
    fit = pl.identify(u, y, n="free")
    assert fit.model.n == pytest.approx(1.3, rel=1e-4)
    assert "n" in fit.std_errors


def test_non_invertible_fit_is_flagged() -> None:
    u, y = record({"dp": 0.8, "a": 0.9, "b": 0.008, "gamma": 0.008}, fs=100, periods=2)
    fit = pl.identify(u, y)
    assert not fit.invertible
    assert "not invertible" in (fit.message or "")
    with pytest.raises(pl.ParameterError):
        pl.Compensator(fit.model, u_min=-80, u_max=80)


def test_errors_name_the_problem() -> None:
    ramp = np.linspace(0, 80, 100)
    with pytest.raises(pl.InputError, match="reverses direction 0 time"):
        pl.identify(ramp, ramp)
    with pytest.raises(pl.InputError, match="u and y must have the same length, got 100 and 99"):
        pl.identify(ramp, ramp[:99])
    bad = ramp.copy()
    bad[17] = np.inf  # NaN is a missing reading; an infinity is no reading at all
    with pytest.raises(pl.InputError, match=r"y\[17\] is inf"):
        pl.identify(ramp, bad)
    u, y = record(PAPER, fs=100, periods=2)
    with pytest.raises(pl.InputError, match=r"y holds 0 readings \(its other samples are NaN: missing\), too few"):
        pl.identify(u, np.full(u.size, np.nan))
    with pytest.raises(pl.InputError, match=r"u\[3\] is NaN"):
        pl.identify(np.where(np.arange(u.size) == 3, np.nan, u), y)
    with pytest.raises(pl.InputError, match=r"u is constant \(5 V\)"):
        pl.identify(np.full(50, 5.0), np.zeros(50))
    u, y = record(PAPER, fs=100, periods=2)
    with pytest.raises(pl.IdentificationError, match="did not converge in 1 iterations"):
        pl.identify(u, y, max_iterations=1)
    with pytest.raises(pl.ParameterError, match="n must be"):
        pl.identify(u, y, n="fixed")  # type: ignore[arg-type]


def test_save_and_load_round_trip(tmp_path: Path) -> None:
    u, y = record(PAPER, fs=100, periods=2, noise_um=0.01)
    fit = pl.identify(u, y)
    path = fit.save(tmp_path / "params.toml")
    m = pl.load_model(path)
    assert m == fit.model
    assert pl.BoucWen.from_dict(fit.to_dict()["model"]) == fit.model
    assert fit.to_dict()["fit"]["samples"] == len(u)


def test_load_model_errors(tmp_path: Path) -> None:
    p = tmp_path / "m.toml"
    p.write_text("[model]\ndp = 1.6\na = 0.9\nb = 0.008\n")
    with pytest.raises(pl.ParameterError, match='missing model parameter "gamma"'):
        pl.load_model(p)
    p.write_text("[model]\ndp = -1.6\na = 0.9\nb = 0.008\ngamma = 0.008\n")
    with pytest.raises(pl.ParameterError, match="dp must be > 0"):
        pl.load_model(p)
    p.write_text("[model]\ndp = 1.6\na = 0.9\nb = 0.008\ngamma = 0.008\ndelta = 1\n")
    with pytest.raises(pl.ParameterError, match=r"unknown key\(s\) in \[model\]: delta"):
        pl.load_model(p)
    p.write_text("[model]\ndp = 1.6\na = 0.9\nb = 0.008\ngamma = 0.008\nbeta = 1\n")
    with pytest.raises(pl.ParameterError, match=r"\[model\] beta: not a parameter of the bouc-wen family"):
        pl.load_model(p)
    p.write_text("dp = 1.6\n")
    with pytest.raises(pl.ParameterError, match=r"no \[model\] table"):
        pl.load_model(p)


def test_cli_identify_paper_record(tmp_path: Path) -> None:
    # The acceptance run: 80 V, 0.1 Hz sine, 3 periods, 1 kHz, 10 nm noise.
    u, y = record(PAPER, noise_um=0.010, seed=5)
    csv = tmp_path / "rec.csv"
    t = np.arange(u.size) / 1000.0
    np.savetxt(csv, np.column_stack([t, u, y]), delimiter=",", header="t_s,u_v,y_um", comments="")
    out, png = tmp_path / "params.toml", tmp_path / "fit.png"
    r = subprocess.run(
        [sys.executable, "-m", "piezolin", "identify", str(csv), "--out", str(out), "--plot", str(png)],
        capture_output=True, text=True, timeout=120,
    )
    assert r.returncode == 0, r.stderr
    assert "RMSE" in r.stdout and "invertible" in r.stdout and "usable as compensator" in r.stdout
    m = pl.load_model(out)
    for k, v in PAPER.items():
        assert getattr(m, k) == pytest.approx(v, rel=0.01)
    assert png.stat().st_size > 10_000
    # .npz works too.
    npz = tmp_path / "rec.npz"
    np.savez(npz, u_v=u, y_um=y)
    r = subprocess.run([sys.executable, "-m", "piezolin", "identify", str(npz), "--out", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr


def test_poor_fit_is_not_called_usable(tmp_path: Path) -> None:
    # An invertible model fitted to a record mostly noise: the verdict follows the fit's quality.
    u, y = record(PAPER, fs=200, periods=2, noise_um=60.0, seed=3)
    fit = pl.identify(u, y)
    assert fit.nrmse > pl.identification.MAX_NRMSE
    assert not fit.usable and any("NRMSE" in p and "R²" in p for p in fit.problems)
    assert "usable as compensator: invertible" not in fit.report()
    assert "NOT usable as compensator: the fit explains too little" in fit.report()
    assert fit.to_dict()["fit"]["usable"] is False
    npz = tmp_path / "noisy.npz"
    np.savez(npz, u_v=u, y_um=y)
    r = subprocess.run([sys.executable, "-m", "piezolin", "identify", str(npz), "--out", str(tmp_path / "p.toml")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 3, r.stderr
    assert "NOT usable as compensator" in r.stdout and "NRMSE" in r.stdout
    good = pl.identify(*record(PAPER, fs=200, periods=2, noise_um=0.01))
    assert good.usable and good.problems == []


def test_cli_identify_bad_record(tmp_path: Path) -> None:
    csv = tmp_path / "bad.csv"
    csv.write_text("u,y\n1,2\n")
    r = subprocess.run([sys.executable, "-m", "piezolin", "identify", str(csv), "--out", str(tmp_path / "p.toml")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 3  # the record cannot give a model
    assert "no model written" in r.stderr and "missing column(s) u_v, y_um" in r.stderr
    assert not (tmp_path / "p.toml").exists()
    # Too short for creep: named, exit 3, nothing written.
    u, y = record(PAPER, fs=200, periods=2, noise_um=0.01)
    np.savez(tmp_path / "short.npz", u_v=u, y_um=y)
    r = subprocess.run([sys.executable, "-m", "piezolin", "identify", str(tmp_path / "short.npz"), "--creep",
                        "--fs", "200", "--out", str(tmp_path / "p.toml")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 3 and "creep cannot be identified" in r.stderr, r.stderr
    assert not (tmp_path / "p.toml").exists()
