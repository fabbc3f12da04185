"""The complete model from Python: Model, its Compensator, identify with creep and dynamics,
calibration_signal and model files."""

import copy
import re

import numpy as np
import pytest
from conftest import PAPER, sine

import piezolin as pl
from piezolin import calibration
from piezolin.identification import load_model, model_from_dict

FS = 10_000.0
CREEP = [(0.048, 5.0), (0.032, 50.0)]
MODE = (800.0, 0.02)


def full(paper: pl.BoucWen, bending: tuple[float, float] | None = MODE) -> pl.Model:
    return pl.Model(paper, creep=CREEP, lag_tau_s=1e-3, bending=bending)


def test_hysteresis_only_model_is_boucwen(paper: pl.BoucWen) -> None:
    u = sine(80.0, 2.0, 1000.0, 3)
    m = pl.Model(paper)
    assert np.array_equal(m.simulate(u, 1000.0), copy.copy(paper).simulate(u))
    assert (m.creep, m.lag_tau_s, m.bending) == ([], None, None)
    assert m.u == 0.0  # a value: simulating it did not move it


def test_parts_and_plain_data_round_trip(paper: pl.BoucWen) -> None:
    m = full(paper)
    assert m.hysteresis == paper and m.creep == CREEP and m.lag_tau_s == 1e-3 and m.bending == MODE
    assert m.creep_dc_gain_um_per_v == pytest.approx(0.08)
    assert model_from_dict(m.to_dict()["hysteresis"]) == paper
    d = {**PAPER, "lag_tau_s": 1e-3, "creep": {"k_um_per_v": [0.048, 0.032], "tau_s": [5.0, 50.0]},
         "bending": {"freq_hz": 800.0, "damping": 0.02}}
    assert model_from_dict(d) == m
    assert "creep=<2 modes>, lag_tau_s=0.001, bending=(800.0, 0.02)" in repr(m)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"lag_tau_s": -1e-3}, "lag_tau_s"),
        ({"creep": [(0.01, 0.0)]}, "creep.tau_s"),
        ({"creep": [(float("nan"), 1.0)]}, "creep.k_um_per_v"),
        ({"bending": (800.0, 1.5)}, "bending.damping"),
        ({"bending": (-1.0, 0.02)}, "bending.freq_hz"),
    ],
)
def test_bad_parts_are_named(paper: pl.BoucWen, kwargs: dict, name: str) -> None:
    with pytest.raises(pl.ParameterError, match=rf"^{name}") as e:
        pl.Model(paper, **kwargs)
    assert e.value.name == name


def test_creep_and_lag_are_inverted_exactly(paper: pl.BoucWen) -> None:
    m = full(paper, bending=None)
    comp = pl.Compensator(m, u_min=-1e3, u_max=1e3, fs=FS, smoothing_s=0.0)
    assert comp.delay_s == 0.0
    yr = sine(60.0, 3.0, FS, 4) + 10.0 * np.arange(int(4 * FS / 3)) / FS
    y = full(paper, bending=None).simulate(comp.compensate(yr), FS)
    assert np.max(np.abs(y - yr)) < 2e-13  # rounding: 1.6e-14 µm measured


def test_batch_output_is_on_time_and_step_is_late_by_delay_s(paper: pl.BoucWen) -> None:
    yr = sine(60.0, 5.0, FS, 6)
    comp = pl.Compensator(full(paper), u_min=-80.0, u_max=80.0, fs=FS)
    d = comp.delay_s
    assert 0.5e-3 < d < 1.5e-3  # the moving average's 0.2 ms and the ZVD's one damped period
    y_batch = full(paper).simulate(comp.compensate(yr), FS)
    last = slice(len(yr) // 2, None)
    assert pl.phase_lag_deg(yr[last], y_batch[last], FS, 5.0) == pytest.approx(0.0, abs=0.1)
    causal = pl.Compensator(full(paper), u_min=-80.0, u_max=80.0, fs=FS)
    y_step = full(paper).simulate(np.array([causal.step(r) for r in yr]), FS)
    assert pl.phase_lag_deg(yr[last], y_step[last], FS, 5.0) == pytest.approx(360 * 5.0 * d, rel=0.05)


def test_one_sample_step_rings_little(paper: pl.BoucWen) -> None:
    comp = pl.Compensator(full(paper), u_min=-80.0, u_max=80.0, fs=FS)
    yr = np.r_[np.zeros(100), np.full(1000, 10.0)]
    y = full(paper).simulate(comp.compensate(yr), FS)
    after = y[100 + 50:]  # 5 ms after the step
    assert np.ptp(after) < 0.02 * 10.0


def test_a_slew_limited_amplifier_is_followed_not_wound_up(paper: pl.BoucWen) -> None:
    # A 60 µm step through an amplifier that slews 2 V per sample: the compensator that knows
    # the slew rate sends only what the amplifier can do and its model follows it, so the
    # actuator ends on the step; one that does not know leaves the actuator on another branch
    # of its hysteresis (the voltage it asked for overshot and came back, the amplifier's rose
    # once), far off the step for good.
    slew_v_per_s = 20_000.0
    yr = np.r_[np.zeros(100), np.full(3000, 60.0)]

    def amplifier(u: np.ndarray) -> np.ndarray:
        out, last, most = np.empty_like(u), 0.0, slew_v_per_s / FS
        for i, x in enumerate(u):
            last = min(max(x, last - most), last + most)
            out[i] = last
        return out

    aware = pl.Compensator(full(paper), u_min=-80.0, u_max=80.0, fs=FS, slew_v_per_s=slew_v_per_s)
    u = aware.compensate(yr)
    assert np.array_equal(amplifier(u), u) and aware.slewed > 10
    assert abs(full(paper).simulate(u, FS)[-1] - 60.0) < 1e-3
    unaware = pl.Compensator(full(paper), u_min=-80.0, u_max=80.0, fs=FS)
    asked = unaware.compensate(yr)
    assert np.max(np.abs(np.diff(asked))) > 4 * slew_v_per_s / FS and unaware.slewed == 0
    assert abs(full(paper).simulate(amplifier(asked), FS)[-1] - 60.0) > 1.0
    aware.reset()
    assert aware.slewed == 0 and aware.step(0.0) == 0.0


def test_compensator_refusals(paper: pl.BoucWen) -> None:
    with pytest.raises(pl.ParameterError, match="fs") as e:
        pl.Compensator(full(paper), u_min=-80.0, u_max=80.0)
    assert e.value.name == "fs"
    pl.Compensator(pl.Model(paper), u_min=-80.0, u_max=80.0)  # hysteresis only: no rate needed
    with pytest.raises(pl.ParameterError, match="positive-real"):
        pl.Compensator(pl.Model(paper, creep=[(-0.01, 5.0)]), u_min=-80.0, u_max=80.0, fs=FS)
    with pytest.raises(pl.ParameterError, match="delayed"):
        pl.Compensator(full(paper), u_min=-80.0, u_max=80.0, fs=FS, delayed=True)
    with pytest.raises(pl.ParameterError, match="shaper"):
        pl.Compensator(full(paper), u_min=-80.0, u_max=80.0, fs=FS, shaper="notch")  # type: ignore[arg-type]
    with pytest.raises(pl.ParameterError, match="BoucWen or a Model"):
        pl.Compensator(PAPER, u_min=-80.0, u_max=80.0)  # type: ignore[arg-type]
    with pytest.raises(pl.ParameterError, match="not invertible|dp"):
        pl.Compensator(pl.Model(pl.BoucWen(0.8, 0.9, 0.008, 0.008)), u_min=-80.0, u_max=80.0)
    with pytest.raises(pl.ParameterError, match=r"^slew_v_per_s must be > 0 V/s, got -5") as e:
        pl.Compensator(full(paper), u_min=-80.0, u_max=80.0, fs=FS, slew_v_per_s=-5.0)
    assert e.value.name == "slew_v_per_s"
    with pytest.raises(pl.ParameterError, match=r"^slew_v_per_s = 10000 needs a sample rate"):
        pl.Compensator(paper, u_min=-80.0, u_max=80.0, slew_v_per_s=1e4)
    with pytest.raises(pl.ParameterError, match=r"^slew_v_per_s = 10000 needs the sample rate fs") as e:
        pl.Compensator(pl.Model(paper), u_min=-80.0, u_max=80.0, slew_v_per_s=1e4)
    assert e.value.name == "fs"
    with pytest.raises(pl.ParameterError, match="smoothing_s") as e:
        pl.Compensator(full(paper), u_min=-80.0, u_max=80.0, fs=FS, smoothing_s=-1e-3)
    assert e.value.name == "smoothing_s"


def test_calibration_signal_shape() -> None:
    u = pl.calibration_signal(1000.0, 60.0)
    assert u[0] == 0.0 and abs(u[-1]) < 1e-9
    assert np.max(np.abs(u)) == pytest.approx(60.0, rel=1e-3)
    assert u.size / 1000.0 <= 600.0
    assert pl.calibration_signal(1000.0, hold_s=180.0).size <= 600_000
    with pytest.raises(pl.ParameterError, match="hold_s"):
        pl.calibration_signal(1000.0, hold_s=5.0)
    with pytest.raises(pl.ParameterError, match="fs_hz"):
        pl.calibration_signal(0.0)
    with pytest.raises(pl.ParameterError, match="step_v"):
        pl.calibration_signal(1000.0, 10.0, step_v=20.0)


def test_identify_recovers_creep_lag_and_bending(paper: pl.BoucWen) -> None:
    true = full(pl.BoucWen(**{**PAPER, "gamma": 0.005}))
    u = pl.calibration_signal(FS, 80.0, step_v=5.0, hold_s=20.0)
    y = copy.copy(true).simulate(u, FS)
    fit = pl.identify(u, y, fs=FS, creep=[5.0, 50.0], dynamics=True, step_max_v=5.0)
    m = fit.model
    assert isinstance(m, pl.Model)
    assert m.lag_tau_s == pytest.approx(1e-3, rel=0.01)
    assert m.bending is not None
    assert m.bending[0] == pytest.approx(800.0, rel=0.01) and m.bending[1] == pytest.approx(0.02, rel=0.01)
    for (k, tau), (k_true, tau_true) in zip(m.creep, CREEP):
        assert tau == tau_true and k == pytest.approx(k_true, rel=0.01)
    h = m.hysteresis
    assert (h.dp, h.a, h.b, h.gamma) == pytest.approx((1.6, 0.9, 0.008, 0.005), rel=0.01)
    assert "creep" in fit.report() and "bending mode" in fit.report()


def test_identify_without_resonance_fits_a_lag_alone(paper: pl.BoucWen) -> None:
    fs = 2000.0
    true = full(paper, bending=None)
    u = pl.calibration_signal(fs, 80.0, step_v=5.0, hold_s=12.0)
    fit = pl.identify(u, copy.copy(true).simulate(u, fs), fs=fs, creep=True, dynamics=True, step_max_v=5.0)
    assert isinstance(fit.model, pl.Model)
    assert fit.model.bending is None
    assert fit.model.lag_tau_s == pytest.approx(1e-3, rel=0.01)


def test_identify_refuses_records_missing_a_part(paper: pl.BoucWen) -> None:
    u = sine(80.0, 1.0, 1000.0, 3)
    y = copy.copy(paper).simulate(u)
    with pytest.raises(pl.InputError, match="hold"):
        pl.identify(u, y, fs=1000.0, creep=True)
    with pytest.raises(pl.InputError, match="step"):
        pl.identify(u, y, fs=1000.0, dynamics=True)
    with pytest.raises(pl.ParameterError, match="fs"):
        pl.identify(u, y, creep=True)
    assert isinstance(pl.identify(u, y).model, pl.BoucWen)  # today's call, today's result


def test_model_file_round_trip(tmp_path, paper: pl.BoucWen) -> None:
    m = full(paper)
    u = sine(80.0, 1.0, 1000.0, 3)
    fit = pl.identify(u, copy.copy(paper).simulate(u))
    fit.model = m
    path = fit.save(tmp_path / "model.toml")
    text = path.read_text()
    assert "[model.creep]" in text and "[model.bending]" in text and "lag_tau_s = 0.001" in text
    assert load_model(path) == m
    (tmp_path / "bad.toml").write_text("[model]\ndp = 1.6\na = 0.9\nb = 0.008\ngamma = 0.008\nlag = 1\n")
    with pytest.raises(pl.ParameterError, match="unknown key.*lag"):
        load_model(tmp_path / "bad.toml")


def test_config_loads_the_complete_model_and_refuses_a_mode_too_fast_for_the_rate(tmp_path, paper: pl.BoucWen) -> None:
    from piezolin import config

    u = sine(80.0, 1.0, 1000.0, 3)
    fit = pl.identify(u, copy.copy(paper).simulate(u))
    fit.model = full(paper)
    fit.save(tmp_path / "model.toml")
    data = {
        "bus": {"interface": "virtual", "channel": "full-model", "bitrate": 5_000_000},
        "daemon": {"rate_hz": 10_000},
        "amplifier": {"u_min_v": -80.0, "u_max_v": 80.0, "slew_v_per_s": 1e5},
        "model": {"mode": "compensated", "file": "model.toml"},
        "reference": {"kind": "sine", "amp": 60.0, "freq_hz": 1.0},
    }
    cfg = config.parse(data, base=tmp_path)
    assert cfg.model == full(paper)
    assert cfg.loop.delay_s == pytest.approx(pl.Compensator(full(paper), u_min=-80.0, u_max=80.0, fs=1e4).delay_s)
    data["model"]["mode"] = "uncompensated"
    assert config.parse(data, base=tmp_path).loop.delay_s == 0.0
    data["model"]["mode"] = "compensated"
    data["daemon"] = {"rate_hz": 5000}
    with pytest.raises(config.ConfigError, match=r"bending mode at 800 Hz is above a tenth of \[daemon\] rate_hz = 5000"):
        config.parse(data, base=tmp_path)


def test_a_creep_mode_the_holds_show_is_not_extrapolated() -> None:
    """Creep that departs from the law within the holds (here a mode of 5.8 s, a third of the
    20 s holds, four times the law's gain) is fitted there, not taken for the law and
    extrapolated over the decades the holds never saw: a 60 µm step held five holds long
    stays put, where with the gain shared from a tenth of the hold up (2 s) it was 0.5 µm off
    (bench/README.md, "Holds of 600 s")."""
    from piezolin._native import Plant as NativePlant
    from piezolin.sim import Plant

    fs = 1000.0
    creep = [(4 * k, tau) if 5 < tau < 6 else (k, tau) for k, tau in NativePlant.default_params()["creep"]]
    u = pl.calibration_signal(fs, 80.0, step_v=5.0, hold_s=20.0)
    y = Plant(seed=3, creep=creep).run(u, fs)
    fit = pl.identify(u, y, fs=fs, creep=True, dynamics=True)
    assert isinstance(fit.model, pl.Model)
    comp = pl.Compensator(fit.model, u_min=-80.0, u_max=80.0, fs=fs)
    yr = np.concatenate((np.zeros(int(0.5 * fs)), np.full(int(100 * fs), 60.0)))
    e = Plant(seed=4, creep=creep).run(comp.compensate(yr), fs) - yr
    assert abs(float(np.mean(e[-10_000:]))) < 0.1


def test_creep_tail_extrapolates_the_law_past_the_calibration_holds() -> None:
    """A calibration with 20 s holds on the default plant (creep 1.5 %/decade out to hours),
    then a 60 µm step held 300 s with the complete compensator: with the law extrapolated to
    10⁴ s the step stays put, without it the slow creep shows. Measured: 0.003 µm against
    0.68 µm at 290-300 s."""
    from piezolin.sim import Plant

    fs = 1000.0
    u = pl.calibration_signal(fs, 80.0, step_v=5.0, hold_s=20.0)
    y = Plant(seed=3).run(u, fs)
    pre = int(0.5 * fs)
    yr = np.concatenate((np.zeros(pre), np.full(int(300 * fs), 60.0)))
    drift = {}
    for tail in (None, 1e4):
        fit = pl.identify(u, y, fs=fs, creep=True, dynamics=True, creep_tail_s=tail)
        assert isinstance(fit.model, pl.Model)
        comp = pl.Compensator(fit.model, u_min=-80.0, u_max=80.0, fs=fs)
        e = Plant(seed=4).run(comp.compensate(yr), fs) - yr
        drift[tail] = float(np.mean(e[-10_000:]))
    assert abs(drift[1e4]) < 0.1 < abs(drift[None]), drift
    with pytest.raises(pl.ParameterError, match="creep_tail_s must be a time in .* got 'long'"):
        pl.identify(u, y, fs=fs, creep=True, creep_tail_s="long")  # type: ignore[arg-type]
    for bad in (-3, True, 2.5, u.size):
        with pytest.raises(pl.ParameterError, match=rf"steps_at must hold .* got {bad!r} in \[{bad!r}\]"):
            pl.identify(u, y, fs=fs, creep=True, dynamics=True, steps_at=[bad])  # type: ignore[list-item]
    first = int(round((calibration.REST_S + calibration.SINES_S + calibration.STEP_HOLD_S) * fs))
    assert u[first - 1] == 0.0 and u[first] == 5.0
    with pytest.raises(pl.InputError, match=f"steps_at: {first + 1} is not the first sample of a voltage step"):
        pl.identify(u, y, fs=fs, creep=True, dynamics=True, step_max_v=5.0, steps_at=[first, first + 1])
    for not_a_sequence in (5, "12", np.array(7)):
        with pytest.raises(pl.ParameterError, match=f"steps_at must be a sequence .* got {re.escape(repr(not_a_sequence))}"):
            pl.identify(u, y, fs=fs, creep=True, dynamics=True, steps_at=not_a_sequence)  # type: ignore[arg-type]


def test_calibrated_model_compensates_5_to_20_hz_behind_a_ringing_mode() -> None:
    """The complaint: calibrated on the default plant with its 800 Hz, ζ = 0.02 bending mode
    (which rings for 0.15 s after every step), the complete compensator left a loop at 5-20 Hz,
    because the creep fit waited for the ringing to end and missed the 10-30 ms creep modes.
    Measured on this test's record (20 s holds; the bench's 2-minute holds gave 1.1-1.4 %):
    1.3-1.9 % and 0.3-0.5° of phase before, 0.09-0.11 % and within 0.012° after. With today's
    seeded noise (deterministic: the same every run) and the dead time fitted by default (0.045
    samples here: the amplifier's 5 kHz pole), 0.095-0.119 % and within 0.012°; without it
    0.088-0.092 % and within 0.0066°. The bounds (0.12 %, 0.015°) are barely above the first:
    the goal is 0.5 %."""
    from piezolin.sim import Plant

    u = pl.calibration_signal(FS, 80.0, step_v=5.0, hold_s=20.0)
    fit = pl.identify(u, Plant(bending=MODE, seed=5).run(u, FS), fs=FS, creep=True, dynamics=True, step_max_v=5.0)
    assert isinstance(fit.model, pl.Model)
    for f in (5.0, 10.0, 20.0):
        n = int(4 * FS / f)
        yr = 60.0 * np.sin(2 * np.pi * f * np.arange(n) / FS)
        comp = pl.Compensator(fit.model, u_min=-80.0, u_max=80.0, fs=FS)
        y = Plant(bending=MODE, seed=6).run(comp.compensate(yr), FS)
        last = slice(int(FS / f), n - int(FS / f))
        assert pl.hysteresis_percent(yr[last], y[last]) < 0.12, f
        assert abs(pl.phase_lag_deg(yr[last], y[last], FS, f)) < 0.015, f


def test_the_daemon_begins_a_previewed_sine_where_it_starts_not_where_it_is_a_preview_later(
        tmp_path, paper: pl.BoucWen) -> None:
    """The complaint: with the complete compensator, a 50 Hz sine run by the daemon begins with
    a voltage jump (the first tick computed from the sine a preview later: here 2.5 ms, 21 µm
    on), which the amplifier's slew cuts and a bending mode rings on. The daemon begins the
    reference the preview's ticks into the run, its start value held until then: the first
    voltage is the start's, and the record holds that lead and then the sine, on time."""
    from piezolin import config, daemon

    rate = 2000.0
    model = pl.Model(paper, lag_tau_s=2e-3, dead_time_s=2e-3)  # 1 tick of average, 4 of dead time
    fit = pl.identify(sine(80.0, 1.0, 1000.0, 3), copy.copy(paper).simulate(sine(80.0, 1.0, 1000.0, 3)))
    fit.model = model
    fit.save(tmp_path / "model.toml")
    (tmp_path / "c.toml").write_text(
        '[bus]\ninterface = "piezolin-sim"\nchannel = "lead-in"\nideal = true\n\n'
        f"[daemon]\nrate_hz = {rate:g}\nstartup_timeout_s = 3.0\nheartbeat_timeout_s = 0.5\n\n"
        '[amplifier]\nu_min_v = -80.0\nu_max_v = 80.0\n\n[model]\nmode = "compensated"\nfile = "model.toml"\n\n'
        '[reference]\nkind = "sine"\namp = 30.0\nfreq_hz = 50.0\n')
    out = daemon.run(config.load(tmp_path / "c.toml"), duration_s=0.3, record_path=str(tmp_path / "r.npz"))
    assert out.exit_code == 0, out.reason
    lead = pl.Compensator(model, u_min=-80.0, u_max=80.0, fs=rate).lead_samples  # the delay: 5 whole ticks
    assert out.stats["reference_lead_ticks"] == lead == 5, out.stats
    with np.load(tmp_path / "r.npz") as z:
        yr, u = z["yr_um"], z["u_v"]
    assert np.all(yr[:lead] == 0.0)
    k = np.arange(200)
    assert np.allclose(yr[lead:lead + 200], 30.0 * np.sin(2 * np.pi * 50.0 * k / rate), atol=1e-9)
    # Without the lead the first voltage would answer the sine 2.5 ms on: 35 V, at once.
    assert abs(u[0]) < 0.5, u[:lead + 20]


def test_flat_gain_brings_a_50_hz_sine_up_to_its_amplitude(paper: pl.BoucWen) -> None:
    """The complaint: a 50 Hz scan line through the complete compensator comes out 2 % short
    (the shaper for a 420 Hz mode and the moving average, against the mode's own lift).
    ``flat_gain=True`` brings it within a few tenths of a per cent, at the cost of a step that
    overshoots by about 3 %; a BoucWen's compensator has no prefilter to flatten."""
    model = pl.Model(paper, lag_tau_s=1e-3, bending=(420.0, 0.03))
    amp, f = 40.0, 50.0
    for flat_gain, lo, hi in ((False, 0.975, 0.985), (True, 0.997, 1.003)):
        comp = pl.Compensator(model, u_min=-1e3, u_max=1e3, fs=FS, flat_gain=flat_gain)
        lead = comp.lead_samples
        yr = np.concatenate((np.zeros(lead), sine(amp, f, FS, 20)))
        y = model.simulate(comp.compensate(yr), FS)[lead:]
        s = slice(int(FS / f) * 2, int(FS / f) * 18)
        assert lo < pl.gain(yr[lead:][s], y[s], FS, f) < hi, flat_gain
        comp.reset()
        step = np.concatenate((np.zeros(lead + 100), np.full(2000, 10.0)))
        over = model.simulate(comp.compensate(step), FS).max() / 10.0 - 1.0
        assert (0.02 < over < 0.04) if flat_gain else over < 0.002, (flat_gain, over)
    with pytest.raises(pl.ParameterError, match="flat_gain") as e:
        pl.Compensator(paper, u_min=-80.0, u_max=80.0, flat_gain=True)
    assert e.value.name == "flat_gain"
