"""The typed values and errors of the Rust/Python boundary (piezolin._native)."""

import importlib
import math
from typing import Any

import numpy as np
import pytest
from conftest import PAPER

import piezolin as pl
from piezolin import record
from piezolin.readings import NO_READING
from piezolin._native import (
    FitResult,
    Finished,
    InputError,
    LoopConfig,
    Mode,
    ParameterError,
    Phase,
    Plant,
    RtLoop,
    Stats,
    Tick,
    identify_raw,
    record_layout,
)

LOOP: dict[str, Any] = {
    "rate_hz": 2000.0, "mode": Mode.VOLTAGE, "reference": {"kind": "sine", "amp": 10.0, "freq_hz": 50.0},
    "model": None, "u_min_v": -80.0, "u_max_v": 80.0, "slew_v_per_s": math.inf, "dac_full_scale_v": 10.0,
    "amp_gain": 10.0, "ramp_v_per_s": 4000.0, "spin_us": 0.0,
}


def loop(**changes: Any) -> RtLoop:
    return RtLoop(config=LoopConfig(**{**LOOP, **changes}), rows_path=None, rows_metadata="")


def test_tick_is_a_frozen_typed_value_and_the_phases_follow_the_ramp() -> None:
    rt = loop()
    t = rt.tick(NO_READING)
    assert isinstance(t, Tick) and t.phase == Phase.RUNNING and rt.phase == Phase.RUNNING
    assert t.index == t.skipped and t.lateness_ns >= 0  # the first tick: skipped ticks came before it
    assert t.u_v == pytest.approx(10.0 * math.sin(2 * math.pi * 50.0 * t.index / 2000.0), abs=0.01)
    assert isinstance(t.code, int) and repr(t).startswith(f"Tick(index={t.index}, ") and "Phase.RUNNING" in repr(t)
    with pytest.raises(AttributeError):
        t.index = 3  # type: ignore[misc]
    rt.begin_ramp()
    phases = []
    while (t := rt.tick(NO_READING)) is not None:
        phases.append(t.phase)
    assert phases[-1] == Phase.DONE and set(phases) <= {Phase.RAMPING, Phase.DONE}
    assert rt.phase == Phase.DONE and Phase.DONE != Phase.RUNNING
    assert len({Phase.RUNNING, Phase.RUNNING, Phase.DONE}) == 2


def test_stats_and_finished_are_typed() -> None:
    rt = loop()
    for _ in range(5):
        rt.tick(NO_READING)
    st = rt.stats()
    assert isinstance(st, Stats) and st.rate_hz == 2000.0 and st.ticks == 5 and st.reference_ended is False
    assert st.lateness_p50_us <= st.lateness_p99_us <= st.lateness_max_us
    d = st.to_dict()
    assert d["ticks"] == 5 and set(d) == {
        "rate_hz", "ticks", "missed_ticks", "lateness_p50_us", "lateness_p99_us", "lateness_p999_us",
        "lateness_max_us", "lateness_mean_us", "caller_p50_us", "caller_p99_us", "clipped", "slewed", "faults",
        "ring_overflow", "rows_lost", "rows_recorded", "reference_ended", "reference_lead_ticks", "u_v", "reference"}
    assert 0 <= st.caller_p50_us <= st.caller_p99_us
    done = rt.finish(True)
    assert isinstance(done, Finished) and done.error is None and done.lost == 0
    assert done.rows == st.ticks + st.missed_ticks


def test_stats_say_the_last_reference_and_the_rows_recorded_so_far() -> None:
    rt = loop()
    assert math.isnan(rt.stats().reference) and rt.stats().rows_recorded == 0
    for _ in range(5):
        t = rt.tick(NO_READING)
    assert t is not None
    st = rt.stats()
    assert st.reference == pytest.approx(10.0 * math.sin(2 * math.pi * 50.0 * t.index / 2000.0), abs=1e-12)
    rt.begin_ramp()
    ramp = rt.tick(NO_READING)
    assert ramp is not None and ramp.index > t.index
    assert math.isnan(rt.stats().reference)  # none on the ramp
    done = rt.finish(True)
    # Counted only (no rows file): every tick up to the ramp's, those a stall of this loaded
    # machine skipped included.
    assert done.rows == ramp.index + 1


def test_mode_names_and_reference_columns() -> None:
    assert [m.value for m in (Mode.COMPENSATED, Mode.UNCOMPENSATED, Mode.VOLTAGE)] == [
        "compensated", "uncompensated", "voltage"]
    assert Mode.COMPENSATED.reference_column == "yr_um" and Mode.VOLTAGE.reference_column == "ur_v"
    assert record.reference_column("voltage") == "ur_v" and record.reference_column("") == "yr_um"
    assert LoopConfig(**LOOP).mode == Mode.VOLTAGE


@pytest.mark.parametrize(
    ("changes", "name", "value", "expected"),
    [
        ({"rate_hz": 0.0}, "rate_hz", 0.0, "a number in (0, 100000]"),
        ({"rate_hz": 200_000.0}, "rate_hz", 200_000.0, "a number in (0, 100000]"),
        ({"u_max_v": 150.0}, "u_max_v", 150.0, "within the DAC span (gain × full scale)"),
        ({"u_min_v": 5.0}, "u_min_v", 5.0, "u_min_v < 0 < u_max_v"),
        ({"amp_gain": -1.0}, "amp_gain", -1.0, "finite and > 0"),
        ({"ramp_v_per_s": 0.0}, "ramp_v_per_s", 0.0, "finite and > 0"),
        ({"spin_us": -1.0}, "spin_us", -1.0, "finite and >= 0"),
        ({"mode": Mode.COMPENSATED}, "model", None, None),
        ({"mode": Mode.COMPENSATED, "model": pl.BoucWen(dp=0.5, a=0.9, b=0.008, gamma=0.008)}, "dp", 0.5, None),
        ({"reference": {"kind": "sine", "freq_hz": 1.0}}, "reference.amp", None, None),
        ({"reference": {"kind": "sine", "amp": "big", "freq_hz": 1.0}}, "reference.amp", None, "a number"),
        ({"reference": {"kind": "square"}}, "reference.kind", None, None),
    ],
)
def test_loop_config_errors_name_the_argument(changes: dict[str, Any], name: str, value: float | None,
                                               expected: str | None) -> None:
    with pytest.raises(ParameterError) as e:
        LoopConfig(**{**LOOP, **changes})
    assert (e.value.name, e.value.value, e.value.expected) == (name, value, expected)
    assert name.removeprefix("reference.").removesuffix("_v") in str(e.value)  # the message names it too


def test_reference_kinds_use_the_configuration_names() -> None:
    tones = [[1.0, 10.0, 0.0], [0.5, 20.0, 1.0]]  # lists, as TOML gives them
    rt = loop(reference={"kind": "multisine", "tones": tones})
    assert rt.tick(NO_READING) is not None
    rt = loop(reference={"kind": "file", "values": [1.0, 2.0, 3.0], "repeat": True})
    for _ in range(10):
        t = rt.tick(NO_READING)
        assert t is not None and t.u_v == pytest.approx(1.0 + t.index % 3, abs=0.01)
    rt = loop(reference={"kind": "file", "values": [1.0]})
    while rt.tick(NO_READING) is not None:
        pass
    assert rt.stats().reference_ended
    rt = loop(reference={"kind": "socket", "initial": 2.0})
    handle = rt.live_handle()
    assert handle is not None and rt.tick(NO_READING).u_v == pytest.approx(2.0, abs=0.01)  # type: ignore[union-attr]
    with pytest.raises(ParameterError, match="tones") as e:
        LoopConfig(**{**LOOP, "reference": {"kind": "multisine", "tones": [[1.0, 2.0]]}})
    assert e.value.name == "reference.tones"


@pytest.mark.parametrize("ramp_s", [-0.1, 3600.0, math.nan, math.inf])
def test_live_ramp_range_is_checked_in_rust(ramp_s: float) -> None:
    handle = loop(reference={"kind": "socket"}).live_handle()
    assert handle is not None
    with pytest.raises(InputError, match=r"ramp_s must be in \[0, 3600\)") as e:
        handle.command(1.0, ramp_s)
    assert e.value.name == "ramp_s" and e.value.expected == "in [0, 3600)"
    handle.command(1.0, 3599.0)


def test_input_errors_carry_name_and_value(paper: pl.BoucWen) -> None:
    with pytest.raises(InputError) as e:
        paper.simulate([1.0, 2.0, math.inf])
    assert (e.value.name, e.value.value, e.value.expected) == ("u", math.inf, "finite")
    with pytest.raises(InputError) as e:
        paper.step(math.nan)
    assert e.value.name == "u" and math.isnan(e.value.value)  # type: ignore[arg-type]
    with pytest.raises(InputError) as e:
        pl.tracking_error([1.0, 2.0], [1.0])
    assert e.value.name == "reference"
    with pytest.raises(ParameterError) as pe:
        pl.BoucWen(**{**PAPER, "dp": -1.0})
    assert pe.value.name == "dp" and pe.value.value == -1.0
    assert ParameterError.name is None and InputError.value is None  # the classes' defaults


@pytest.mark.parametrize(
    "bad",
    [
        np.array([1.0 + 2.0j, 3.0]),
        [1.0, 2.0j],
        np.array(["2026-01-01", "2026-01-02"], dtype="datetime64[D]"),
        np.array([1, 2], dtype="timedelta64[s]"),
        np.ma.masked_array([1.0, 2.0, 3.0], mask=[False, True, False]),
    ],
)
def test_arrays_that_would_be_damaged_by_conversion_are_refused(paper: pl.BoucWen, bad: Any) -> None:
    with pytest.raises(InputError, match=r"^u must be ") as e:
        paper.simulate(bad)
    assert e.value.name == "u"
    assert (paper.u, paper.h) == (0.0, 0.0)


def _batch_calls() -> list[tuple[str, Any]]:
    """Every batch call: (the argument's name, a call that passes `bad` there and good arrays
    elsewhere)."""
    good = 40.0 * np.sin(np.linspace(0.0, 12.0, 400))
    fit_y = pl.BoucWen(**PAPER).simulate(good)

    def comp() -> pl.Compensator:
        return pl.Compensator(pl.BoucWen(**PAPER), u_min=-80.0, u_max=80.0)

    calls: list[tuple[str, Any]] = [
        ("u", lambda b: pl.BoucWen(**PAPER).simulate(b)),
        ("yr", lambda b: comp().compensate(b)),
        ("u_v", lambda b: Plant().run(b, 1000.0)),
        ("u", lambda b: pl.identify(b, fit_y)),
        ("y", lambda b: pl.identify(good, b)),
        ("x", lambda b: pl.hysteresis_percent(b, good)),
        ("y", lambda b: pl.hysteresis_percent(good, b)),
    ]
    for metric in (pl.tracking_error, pl.rms_error):
        calls += [("reference", lambda b, m=metric: m(b, good)), ("output", lambda b, m=metric: m(good, b))]
    for metric in (pl.gain, pl.phase_lag_deg):
        calls += [("reference", lambda b, m=metric: m(b, good, 1000.0, 10.0)),
                  ("output", lambda b, m=metric: m(good, b, 1000.0, 10.0))]
    return calls


@pytest.mark.parametrize(("name", "call"), _batch_calls())
@pytest.mark.parametrize(
    "bad",
    [
        np.array([1.0 + 2.0j] * 400),
        np.array(np.arange(400), dtype="datetime64[s]"),
        np.array(np.arange(400), dtype="timedelta64[ms]"),
        np.ma.masked_array(np.ones(400), mask=np.arange(400) % 7 == 0),
        [0.5j] * 400,
    ],
    ids=["complex", "datetime64", "timedelta64", "masked", "complex list"],
)
def test_every_batch_call_refuses_damaging_arrays_naming_the_argument(name: str, call: Any, bad: Any) -> None:
    with pytest.raises(InputError, match=rf"^{name} must be ") as e:
        call(bad)
    assert e.value.name == name


def test_array_conversion_still_takes_lists_float32_and_views(paper: pl.BoucWen) -> None:
    u = np.linspace(0.0, 40.0, 20)
    want = pl.BoucWen(**PAPER).simulate(u)
    for given in (list(u), u.astype(np.float32).astype(np.float64), np.repeat(u, 2)[::2], u.astype(np.float32)):
        got = pl.BoucWen(**PAPER).simulate(given)
        assert got.dtype == np.float64 and np.allclose(got, want, atol=1e-4)


def test_record_layout_is_the_rust_writers() -> None:
    layout = record_layout()
    assert layout["magic"] == b"piezolin rows 1\n" and layout["row_bytes"] == 64
    assert layout["flags"] == {"CLIPPED": 1, "SLEWED": 2, "FAULT": 4, "SKIPPED": 8, "RAMP": 16, "Y_UNKNOWN_TICK": 32,
                              "Y_OUT_OF_RANGE": 64}
    assert [f[0] for f in layout["fields"]] == [
        "index", "deadline_ns", "send_ns", "reference", "u_v", "y_um", "y_tick", "code", "flags"]
    assert record.ROW_DTYPE.itemsize == 64 and record.ROW_DTYPE.fields is not None
    assert record.ROW_DTYPE.fields["code"] == (np.dtype("<i2"), 56)
    assert record.ROWS_MAGIC == layout["magic"] and record.SKIPPED == 8


def test_plant_exposes_its_rust_defaults() -> None:
    d, ideal = Plant.default_params(), Plant.ideal_params()
    assert set(d) == set(ideal) and d["model"] == pl.BoucWen(**PAPER) and d["bending"] is None
    assert ideal["noise_um"] == 0.0 and ideal["creep"] == [] and math.isinf(ideal["amp_bandwidth_hz"])
    u = 40.0 * np.sin(np.linspace(0.0, 6.0, 300))
    assert np.array_equal(Plant(**d).run(u, 1000.0), Plant().run(u, 1000.0))
    # The ideal chain is the model behind the DAC (only its quantization between them).
    assert np.allclose(Plant(**ideal).run(u, 1000.0), pl.BoucWen(**PAPER).simulate(u), atol=0.05)


def test_identify_raw_returns_a_fit_result() -> None:
    u = 40.0 * np.sin(np.linspace(0.0, 4 * np.pi, 800))
    y = pl.BoucWen(**PAPER).simulate(u)
    raw = identify_raw(u, y)
    assert isinstance(raw, FitResult) and raw.samples == 800 and raw.invertible and raw.message is None
    assert raw.model.dp == pytest.approx(1.6, rel=1e-3) and raw.rmse < 1e-3
    assert set(raw.std_errors) == {"dp", "a", "b", "gamma", "offset", "h0"}


def test_benchmark_harnesses_are_outside_the_production_namespace() -> None:
    import piezolin._native as native

    assert not hasattr(native, "bare_sleep_loop") and not hasattr(native, "callback_loop")
    bench = importlib.import_module("piezolin._native._bench")
    assert callable(bench.bare_sleep_loop) and callable(bench.callback_loop)


def test_ideal_plant_is_the_bare_hysteresis_behind_the_dac() -> None:
    """`sim.IDEAL` (derived from the Rust `PlantParams::ideal`) leaves only the DAC's
    quantization in front of the true Bouc-Wen model: no amplifier dynamics, creep, lag,
    noise or sensor resolution."""
    from piezolin import sim

    plant = sim.Plant(**sim.IDEAL)
    u = 70.0 * np.sin(2 * np.pi * np.arange(2000) / 1000.0)
    y = plant.run(u, 1000.0)
    codes = np.array([plant.native.code(float(v)) for v in u])
    lsb_v = plant.native.span_v / 32767.0
    want = plant.true_model.simulate(codes * lsb_v)
    np.testing.assert_allclose(y, want, atol=1e-9)
    assert set(sim.IDEAL) < set(sim.PLANT_KEYS)
