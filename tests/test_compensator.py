"""Compensator from Python: zero-delay tracking, limits, faults, errors."""

import numpy as np
import pytest
from conftest import PAPER, sine

import piezolin as pl


def test_round_trip_is_exact(paper: pl.BoucWen) -> None:
    c = pl.Compensator(paper, u_min=-80, u_max=80)
    yr = sine(80, 0.1, 1000, 2)
    u = c.compensate(yr)
    y = pl.BoucWen(**PAPER).simulate(u)
    assert np.max(np.abs(y - yr)) < 3e-13  # rounding: 2.8e-14 µm measured
    assert np.all(np.abs(u) <= 80)


def test_compensator_copies_the_model(paper: pl.BoucWen) -> None:
    c = pl.Compensator(paper, u_min=-80, u_max=80)
    c.step(10.0)
    assert paper.u == 0.0  # the caller's model is untouched
    assert c.model.u != 0.0 and c.model.y == pytest.approx(10.0, abs=1e-12)


def test_delay_variant_is_worse(paper: pl.BoucWen) -> None:
    yr = sine(80, 0.1, 1000, 1)
    errs = {}
    for delayed in (False, True):
        c = pl.Compensator(paper, u_min=-80, u_max=80, delayed=delayed)
        assert c.delayed is delayed
        y = pl.BoucWen(**PAPER).simulate(c.compensate(yr))
        errs[delayed] = np.max(np.abs(y - yr))
    assert errs[False] < 3e-13  # rounding: 2.8e-14 µm measured
    assert 0.02 < errs[True] < 0.2  # bench/README.md, "Accuracy of the model and the compensator"


def test_step_equals_batch(paper: pl.BoucWen) -> None:
    yr = sine(50, 1, 200, 1.5)
    a = pl.Compensator(paper, u_min=-80, u_max=80)
    b = pl.Compensator(paper, u_min=-80, u_max=80)
    np.testing.assert_array_equal(a.compensate(yr), [b.step(r) for r in yr])


def test_clipping_holds_limits_and_counts(paper: pl.BoucWen) -> None:
    c = pl.Compensator(paper, u_min=-30, u_max=30)
    yr = sine(80, 1, 200, 2)
    u = c.compensate(yr)
    assert u.max() == 30 and u.min() == -30
    assert c.clipped > 0
    # The internal model advanced with the applied voltage: it equals a model fed u.
    m = pl.BoucWen(**PAPER)
    for v in u:
        m.step(v)
    assert c.model.u == m.u
    assert c.model.h == pytest.approx(m.h, rel=1e-12)


def test_non_finite_step_holds_last_voltage_and_counts(paper: pl.BoucWen) -> None:
    c = pl.Compensator(paper, u_min=-80, u_max=80)
    u = c.step(20.0)
    for bad in (float("nan"), float("inf"), float("-inf")):
        assert c.step(bad) == u
    assert c.faults == 3
    assert c.model.y == pytest.approx(20.0)
    c.reset()
    assert (c.faults, c.clipped, c.model.u) == (0, 0, 0.0)


def test_compensate_rejects_non_finite_and_changes_nothing(paper: pl.BoucWen) -> None:
    c = pl.Compensator(paper, u_min=-80, u_max=80)
    c.step(5.0)
    before = c.model
    with pytest.raises(pl.InputError, match=r"yr\[1\] is NaN"):
        c.compensate([1.0, np.nan])
    assert c.model == before


def test_refuses_non_invertible_model_with_bound() -> None:
    m = pl.BoucWen(dp=0.8, a=0.9, b=0.008, gamma=0.008)
    with pytest.raises(pl.ParameterError, match=r"dp = 0.8 µm/V must exceed sup dh/dU = 0.9 µm/V"):
        pl.Compensator(m, u_min=-80, u_max=80)


@pytest.mark.parametrize(("lo", "hi"), [(10, 10), (80, -80), (float("nan"), 80)])
def test_refuses_bad_limits(paper: pl.BoucWen, lo: float, hi: float) -> None:
    with pytest.raises(pl.ParameterError, match=r"u_min < u_max"):
        pl.Compensator(paper, u_min=lo, u_max=hi)


def test_limits_are_keyword_only(paper: pl.BoucWen) -> None:
    with pytest.raises(TypeError):
        pl.Compensator(paper, -80, 80)  # type: ignore[misc]
    c = pl.Compensator(paper, u_min=-80, u_max=80)
    assert (c.u_min, c.u_max) == (-80, 80)
    assert repr(c).startswith("Compensator(BoucWen(dp=1.6")
