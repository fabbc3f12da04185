"""`piezolin demo --paper` (the paper's experiment end to end, short), `piezolin demo --quick`
(complete open-loop compensation, short) and `piezolin report`."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest


#: What README.md and docs/design.md §6 claim for `make demo` (1 Hz, default plant: hysteresis,
#: the logarithmic creep law of 1.5 %/decade, 1 ms lag, noise) and the range this test allows.
#: Measured on 2026-12-14 on this 2-core VM, three runs: compensated hysteresis 0.58-1.06 %
#: (the static model leaves what the plant's fast creep modes do at 1 Hz), gain 1.0027, phase
#: lag 0.07°, RMSE 0.23 µm; uncompensated 41.8 %. Earlier, on the plant with two creep modes,
#: the same demo measured 0.22-0.28 % with and without a busy loop, and under heavier load
#: (20-43 % of ticks skipped) the uncompensated loop came out 24-41 %, phase lag 8.3-11.5°,
#: gain 0.549-0.593, measured from fewer readings: the margins below keep room for that.
CLAIMS = {
    # metric: (claimed, allowed)
    "uncompensated hysteresis %": (42.0, (20.0, 45.0)),
    "compensated hysteresis %": (0.8, (0.0, 1.6)),
    "uncompensated phase lag deg": (9.6, (7.0, 13.0)),
    "compensated phase lag deg": (0.07, (-0.3, 0.3)),
    "uncompensated gain": (0.54, (0.50, 0.61)),
    "compensated gain": (1.003, (0.99, 1.015)),
    "compensated RMSE um": (0.23, (0.0, 0.5)),
}
#: Identified against true parameters: the static fit absorbs the plant's creep and 1 ms lag
#: (which the static model lacks), a bias that repeats from run to run (measured, three runs:
#: dp +6.5 %, A +8.3 to +8.4 %, B +0.1 to +0.2 %, Γ −14 to −15 %; the same beside two busy
#: loops, 5-10 % of ticks skipped). A loaded CI machine delays and bunches the plant process's
#: setpoints, which reads as more lag and moves the bias the same way (measured once: dp +8.3 %,
#: A +10.3 %, B −2.0 %, Γ −20.4 %): the margins hold that with room.
PARAMETER_TOLERANCE = {"dp": 0.12, "a": 0.15, "b": 0.10, "gamma": 0.27}


def run_demo(out: Path, *args: str, says: tuple[str, ...], timeout_s: float) -> Path:
    """``piezolin demo ARGS --out OUT`` in its own process, as a user runs it: exit 0, every
    one of ``says`` in what it printed; ``out``."""
    r = subprocess.run([sys.executable, "-m", "piezolin", "demo", *args, "--out", str(out)],
                       capture_output=True, text=True, timeout=timeout_s)
    assert r.returncode == 0, r.stdout + r.stderr
    assert all(s in r.stdout for s in says), r.stdout
    return out


@pytest.fixture(scope="module")
def demo_out(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return run_demo(tmp_path_factory.mktemp("demo"), "--paper", "--frequency", "1", "--periods", "3",
                    says=("compensated", "paper"), timeout_s=300)


def test_short_demo_report(demo_out: Path) -> None:
    report = json.loads((demo_out / "report.json").read_text())
    assert set(report) >= {"frequency_hz", "identified", "true", "uncompensated", "compensated", "daemon"}
    assert set(report["identified"]) == {"dp", "a", "b", "gamma", "nrmse"}
    for run in ("uncompensated", "compensated"):
        assert set(report[run]) == {"hysteresis_percent", "phase_lag_deg", "gain", "rmse_um", "max_error_um",
                                    "max_error_percent_pp", "max_error_tick", "readings"}
    assert set(report["daemon"]) == {"rate_hz", "ticks", "missed_ticks", "lateness_p99_us", "readings_left_out"}
    for name in ("fig4_identification.png", "fig5a_loops.png", "fig5b_tracking.png", "lateness.png", "report.md",
                 "params.toml"):
        assert (demo_out / name).stat().st_size > 500, name
    assert "| hysteresis % |" in (demo_out / "report.md").read_text()


def test_demo_holds_the_readmes_claims(demo_out: Path) -> None:
    r = json.loads((demo_out / "report.json").read_text())
    u, c = r["uncompensated"], r["compensated"]
    got = {
        "uncompensated hysteresis %": u["hysteresis_percent"], "compensated hysteresis %": c["hysteresis_percent"],
        "uncompensated phase lag deg": u["phase_lag_deg"], "compensated phase lag deg": c["phase_lag_deg"],
        "uncompensated gain": u["gain"], "compensated gain": c["gain"], "compensated RMSE um": c["rmse_um"],
    }
    outside = {k: (v, CLAIMS[k]) for k, v in got.items() if not CLAIMS[k][1][0] <= v <= CLAIMS[k][1][1]}
    assert not outside, f"outside the claims' margins (got, (claimed, allowed)): {outside}; daemon {r['daemon']}"
    # The metrics agree with each other: the largest error is within a few RMSE of noise-free
    # tracking, and the report says at which tick it is.
    assert c["max_error_um"] <= 8 * c["rmse_um"], c
    # The readings counted are of the steady periods' ticks that were sent (a loaded machine
    # skips ticks, and leaves out the readings around them): never one interpolated in a gap.
    from piezolin import record, report

    run = report.load_run(demo_out / "compensated.npz")
    window = run.index[report.steady(run, 1.0)]
    with np.load(demo_out / "compensated.npz") as z:
        at = np.isin(z["index"], window)
        sent = int(np.count_nonzero(at & ((z["flags"] & record.SKIPPED) == 0)))
    assert 3 <= c["readings"] <= sent, (c, sent)


def test_demo_identifies_the_plants_true_parameters(demo_out: Path) -> None:
    r = json.loads((demo_out / "report.json").read_text())
    off = {k: r["identified"][k] / r["true"][k] - 1 for k in PARAMETER_TOLERANCE}
    assert all(abs(off[k]) <= PARAMETER_TOLERANCE[k] for k in off), (off, r["identified"], r["true"])


def test_report_command_on_recorded_runs(demo_out: Path, tmp_path: Path) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "piezolin", "report", str(demo_out / "compensated.npz"), "--vs",
         str(demo_out / "uncompensated.npz"), "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=120,
    )
    assert r.returncode == 0, r.stderr
    result = json.loads((tmp_path / "report.json").read_text())
    assert result["frequency_hz"] == 1.0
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
    r = subprocess.run([sys.executable, "-m", "piezolin", "demo", "--paper", "--out", str(tmp_path), "--frequency", "50"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "frequency must be in (0, 5] Hz" in r.stderr


#: What `piezolin demo --quick` (calibration holds of 10 s, step held 10 s, sweep 0.5-20 Hz)
#: shows, and the bound this test holds it to. Measured on 2026-12-14 on this 2-core VM,
#: complete / hysteresis-only / uncompensated: 1 Hz sine 0.07-0.20 / 0.60 / 41.8 %; step error
#: at the end 0.007-0.076 / 2.5 / −25 µm, largest |error| from 1 s 0.05-0.11 / 2.5 / 26 µm;
#: sweep, segments without a skipped tick, worst 0.09-0.67 / 14 / 46 % (20 Hz), phase lag at
#: 20 Hz −0.03-0.19° / 4.0° / 11.8°. The sweep's bound is on the median over its four
#: segments: the actuator's answer to the voltage jump after a skipped tick is the
#: scheduler's, not the compensator's, and where it lands decides what it does (two skipped
#: at 20 Hz made 3.9 %; under a busy core, 23-57 skipped per segment left 0.09-0.61 %); the
#: phase, from a fit over the segment, is kept as it is.
#: Since the demo runs on a random asymmetric actuator (``complete.DEMO_ACTUATOR_SEED``: a
#: generalized Bouc-Wen one, lag 0.28 ms, dead time 0.14 ms), measured on 2026-12-18 with two
#: other processes keeping both cores busy (9-15 % of the ticks skipped): complete 1 Hz within
#: the bound, 20 Hz phase 0.15°; hysteresis-only 20 Hz 4.0 % (the actuator's short lag).
QUICK_CLAIMS = {
    "complete 1 Hz hysteresis %": (0.0, 0.2),
    "complete step max |error| um": (0.0, 0.14),
    "complete sweep median hysteresis %": (0.0, 0.4),
    "complete 20 Hz phase lag deg": (-0.3, 0.3),
    # What the complete model adds must show: creep and dynamics left by the static model.
    "hysteresis step error at end um": (1.0, 5.0),
    "hysteresis 20 Hz hysteresis %": (2.0, 30.0),
    "uncompensated 1 Hz hysteresis %": (20.0, 50.0),
}


@pytest.fixture(scope="module")
def complete_out(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return run_demo(tmp_path_factory.mktemp("complete"), "--quick", says=("complete open-loop compensation",),
                    timeout_s=900)


def test_complete_demo_report_and_figures(complete_out: Path) -> None:
    r = json.loads((complete_out / "report.json").read_text())
    modes = {"uncompensated", "hysteresis", "complete"}
    assert set(r["sine"]) == set(r["step_hold"]) == set(r["sweep"]) == modes
    for mode in modes:
        assert set(r["step_hold"][mode]) == {"hold_s", "err_at_1s_um", "err_at_10s_um", "err_at_end_um",
                                             "max_abs_err_from_1s_um"}
        assert r["step_hold"][mode]["hold_s"] >= 10.0
        assert list(r["sweep"][mode]) == ["0.5", "2", "10", "20"]
    complete = r["models"]["complete"]
    # The demo's actuator is asymmetric behind a field-dependent gain: the generalized Bouc-Wen
    # is chosen (the paper's family predicts the held-out part 30x worse), its map fitted; the
    # lag within what the actuator's lag and dead time add up to (0.28 + 0.14 ms).
    assert r["selection"]["chosen"] == complete["family"] == "generalized-bouc-wen", r["selection"]
    assert set(r["selection"]) == {"chosen", "forced", "bouc-wen", "generalized-bouc-wen", "prandtl-ishlinskii"}
    assert "input_map" in complete
    true_delay_s = r["true"]["lag_tau_s"] + r["true"]["dead_time_s"]
    assert 0.5 * true_delay_s < complete["lag_tau_s"] + complete.get("dead_time_s", 0.0) < 1.5 * true_delay_s
    # The dead time fitted with it: 0.14 samples at 1 kHz, where a search blind to the level
    # before each step found 1.5-1.7 and the compensator led by that much.
    assert complete.get("dead_time_s", 0.0) < r["true"]["dead_time_s"] + 0.3e-3
    assert len(complete["creep"]["tau_s"]) > 3
    # The held-out validation: on the demo's actuator measured 0.025 % of the span with both
    # cores busy (2026-12-18); the bound is 2x that.
    assert 0 < complete["validation"]["rmse_um"] < 0.0005 * complete["validation"]["span_um"]
    for name in ("calibration.png", "identification.png", "loops.png", "step_hold.png", "sweep.png", "lateness.png",
                 "complete.toml", "hysteresis.toml"):
        assert (complete_out / name).stat().st_size > 500, name
    assert "| largest |error| from 1 s µm |" in (complete_out / "report.md").read_text()


def test_complete_demo_holds_its_claims(complete_out: Path) -> None:
    r = json.loads((complete_out / "report.json").read_text())
    s, st, sw = r["sine"], r["step_hold"], r["sweep"]
    got = {
        "complete 1 Hz hysteresis %": s["complete"]["hysteresis_percent"],
        "complete step max |error| um": st["complete"]["max_abs_err_from_1s_um"],
        "complete sweep median hysteresis %": float(np.median([v["hysteresis_percent"] for v in sw["complete"].values()])),
        "complete 20 Hz phase lag deg": sw["complete"]["20"]["phase_lag_deg"],
        "hysteresis step error at end um": st["hysteresis"]["err_at_end_um"],
        "hysteresis 20 Hz hysteresis %": sw["hysteresis"]["20"]["hysteresis_percent"],
        "uncompensated 1 Hz hysteresis %": s["uncompensated"]["hysteresis_percent"],
    }
    outside = {k: (v, QUICK_CLAIMS[k]) for k, v in got.items() if not QUICK_CLAIMS[k][0] <= v <= QUICK_CLAIMS[k][1]}
    assert not outside, f"outside the claims' bounds (got, allowed): {outside}; daemon {r['daemon']}"


def test_sweep_segments_and_their_metrics() -> None:
    """The sweep's segments hold whole periods from 0 to 0, and each is measured on its own:
    a run whose displacement is the reference two ticks late, starting two ticks into the
    record (as a daemon's first reading does), shows per frequency the lag 2 ticks make."""

    from piezolin import report
    from piezolin.demo import complete

    schedule = complete.Schedule(10.0, 10.0, ((0.1, 2), (2.0, 3), (20.0, 4)))
    rate = 1000.0
    ref, segments = complete.sweep_reference(schedule, rate)
    assert [(f, b - a) for f, a, b in segments] == [(0.1, 20_000), (2.0, 1500), (20.0, 200)]
    assert segments[0][1] == round(complete.SWEEP_LEAD_S * rate) and segments[-1][2] == ref.size
    assert np.all(ref[: segments[0][1]] == 0) and np.max(np.abs(ref)) == pytest.approx(complete.SWEEP_UM, rel=1e-3)
    index = np.arange(2, ref.size)
    y = ref[index - 2]
    run = report.Run(path="synthetic", mode="compensated", rate_hz=rate, index=index, t_s=index / rate, yr=ref[index],
                     u_v=y / 1.6, y_um=y, measured=np.ones(index.size, dtype=bool), y_sampled_um=y, stats={}, config={},
                     lateness_histogram=[])
    got = complete.sweep_metrics(run, segments)
    assert list(got) == ["0.1", "2", "20"]
    for f in (0.1, 2.0, 20.0):
        assert got[f"{f:g}"]["phase_lag_deg"] == pytest.approx(360 * f * 2 / rate, rel=1e-3)
        assert got[f"{f:g}"]["gain"] == pytest.approx(1.0, abs=1e-3)


def test_step_hold_metrics() -> None:
    """Errors of a held step at 1 s, 10 s and the end, averaged over ±50 ms, and the largest
    from 1 s on: on an error that grows as 0.01 µm/s over a 20 s hold, with the readings of
    one stretch lost."""

    from piezolin import report
    from piezolin.demo import complete

    rate = 1000.0
    index = np.arange(1, 20_001)
    t = index / rate
    measured = np.ones(index.size, dtype=bool)
    measured[5000:6000] = False
    yr = np.full(index.size, 60.0)
    run = report.Run(path="synthetic", mode="compensated", rate_hz=rate, index=index, t_s=t, yr=yr, u_v=yr / 1.6,
                     y_um=yr + 0.01 * t, measured=measured, y_sampled_um=np.where(measured, yr + 0.01 * t, np.nan),
                     stats={}, config={}, lateness_histogram=[])
    m = complete.step_metrics(run)
    assert m["hold_s"] == pytest.approx(20.0)
    assert m["err_at_1s_um"] == pytest.approx(0.01, rel=1e-3) and m["err_at_10s_um"] == pytest.approx(0.1, rel=1e-3)
    assert m["err_at_end_um"] == pytest.approx(0.01 * (20.0 - 0.05), rel=1e-3)
    assert m["max_abs_err_from_1s_um"] == pytest.approx(0.2)
