"""BoucWen from Python: parameters, stepping, batch simulation, state, copying, errors."""

import copy
import pickle
import sys
import threading
import time

import numpy as np
import pytest
from conftest import PAPER, sine

import piezolin as pl


def test_parameters_and_repr(paper: pl.BoucWen) -> None:
    assert (paper.dp, paper.a, paper.b, paper.gamma, paper.n) == (1.6, 0.9, 0.008, 0.008, 1.0)
    assert paper.params() == {**PAPER, "n": 1.0}
    assert repr(paper) == "BoucWen(dp=1.6, a=0.9, b=0.008, gamma=0.008, n=1.0)"
    assert eval(repr(paper), {"BoucWen": pl.BoucWen}) == paper


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"dp": 0.0}, "dp"),
        ({"dp": -1.0}, "dp"),
        ({"a": float("nan")}, "a"),
        ({"b": -0.01}, "b"),
        ({"b": 0.0, "gamma": 0.0}, "gamma"),
        ({"gamma": float("inf")}, "gamma"),
    ],
)
def test_bad_parameters_raise_parameter_error_naming_them(kwargs: dict, name: str) -> None:
    with pytest.raises(pl.ParameterError, match=rf"^{name} must be"):
        pl.BoucWen(**{**PAPER, **kwargs})


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [({"b": 1e308}, "b"), ({"gamma": 1e308}, "gamma"), ({"a": 1e306}, "a"), ({"dp": 1e305}, "dp"),
     ({"b": 0.0, "gamma": 1e-320}, "gamma")],
)
def test_parameters_that_would_overflow_in_range_are_refused(kwargs: dict, name: str) -> None:
    with pytest.raises(pl.ParameterError, match=rf"^{name} must be .*finite") as e:
        pl.BoucWen(**{**PAPER, **kwargs})
    assert e.value.name == name


def test_bad_n() -> None:
    with pytest.raises(pl.ParameterError, match=r"n must be >= 1, got 0.5"):
        pl.BoucWen(**PAPER, n=0.5)
    assert issubclass(pl.ParameterError, ValueError)
    assert issubclass(pl.InputError, ValueError)


def test_starts_at_rest_and_steps(paper: pl.BoucWen) -> None:
    assert (paper.u, paper.h, paper.y) == (0.0, 0.0, 0.0)
    y = paper.step(10.0)
    assert paper.u == 10.0
    assert y == pytest.approx(1.6 * 10 - paper.h)
    assert 0 < paper.h < 0.9 * 10  # the state lags the linear part
    paper.reset()
    assert (paper.u, paper.h) == (0.0, 0.0)


def test_simulate_matches_step_and_leaves_the_model_as_it_was(paper: pl.BoucWen) -> None:
    u = sine(80, 0.1, 100, 2)
    y = paper.simulate(u)
    other = pl.BoucWen(**PAPER)
    ys = np.array([other.step(x) for x in u])
    np.testing.assert_array_equal(y, ys)
    assert (paper.u, paper.h) == (0.0, 0.0)  # a value: simulating it did not move it
    np.testing.assert_array_equal(paper.simulate(u), y)
    # From a state reached by stepping, it runs on from there: one long run.
    whole = pl.BoucWen(**PAPER).simulate(np.concatenate([u, u]))
    np.testing.assert_array_equal(other.simulate(u), whole[len(u) :])
    assert other.u == u[-1]


def test_paper_loop_is_about_fifty_percent(paper: pl.BoucWen) -> None:
    u = sine(80, 0.1, 1000, 2)
    y = paper.simulate(u)
    half = len(u) // 2
    assert pl.hysteresis_percent(u[half:], y[half:]) == pytest.approx(50.5, abs=0.5)


def test_rate_independence(paper: pl.BoucWen) -> None:
    # The same 0.1 Hz loop sampled at 10 Hz and 10 kHz agrees at the shared instants.
    coarse = paper.simulate(sine(80, 0.1, 10, 1.5))
    fine = pl.BoucWen(**PAPER).simulate(sine(80, 0.1, 10_000, 1.5))
    np.testing.assert_allclose(coarse, fine[::1000], rtol=0, atol=1e-9)


@pytest.mark.parametrize(
    "u",
    [
        [0.0, 10.0, -5.0],
        np.array([0.0, 10.0, -5.0], dtype=np.float32),
        np.array([0, 10, -5]),
        np.array([0.0, 99.0, 10.0, 99.0, -5.0, 99.0])[::2],  # non-contiguous
        (0.0, 10.0, -5.0),
    ],
)
def test_simulate_accepts_array_likes(u: object) -> None:
    y = pl.BoucWen(**PAPER).simulate(u)
    assert isinstance(y, np.ndarray) and y.dtype == np.float64 and y.shape == (3,)
    np.testing.assert_array_equal(y, pl.BoucWen(**PAPER).simulate(np.array([0.0, 10.0, -5.0])))


def test_simulate_empty(paper: pl.BoucWen) -> None:
    y = paper.simulate(np.array([]))
    assert y.shape == (0,) and y.dtype == np.float64


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_simulate_names_first_non_finite_index_and_changes_nothing(paper: pl.BoucWen, bad: float) -> None:
    paper.step(5.0)
    state = (paper.u, paper.h)
    with pytest.raises(pl.InputError, match=r"u\[2\] is (NaN|inf|-inf)"):
        paper.simulate([1.0, 2.0, bad, 4.0, bad])
    assert (paper.u, paper.h) == state


def test_simulate_rejects_wrong_shape_and_non_numbers(paper: pl.BoucWen) -> None:
    with pytest.raises(pl.InputError, match=r"u must be 1-D, got an array of shape \[2, 2\]"):
        paper.simulate(np.zeros((2, 2)))
    with pytest.raises(pl.InputError, match=r"u must be 1-D"):
        paper.simulate(3.0)
    with pytest.raises(pl.InputError, match=r"u must be a 1-D array of numbers"):
        paper.simulate(["a", "b"])


def test_step_rejects_non_finite(paper: pl.BoucWen) -> None:
    paper.step(3.0)
    with pytest.raises(pl.InputError, match=r"u is NaN"):
        paper.step(float("nan"))
    assert paper.u == 3.0


def test_copy_and_pickle_keep_parameters_and_state(paper: pl.BoucWen) -> None:
    for u in sine(60, 1, 100, 0.3):
        paper.step(u)
    for clone in (copy.copy(paper), copy.deepcopy(paper), pickle.loads(pickle.dumps(paper))):
        assert clone == paper and clone is not paper
        assert (clone.u, clone.h) == (paper.u, paper.h)
        assert clone.step(1.0) == pl.BoucWen.__copy__(paper).step(1.0)
    assert paper != pl.BoucWen(**PAPER)


def test_set_state() -> None:
    m = pl.BoucWen(**PAPER)
    m.set_state(10.0, 5.0)
    assert (m.u, m.h, m.y) == (10.0, 5.0, 11.0)
    with pytest.raises(pl.ParameterError, match="h must be finite"):
        m.set_state(0.0, float("nan"))


def test_general_n_runs_and_is_odd() -> None:
    m = pl.BoucWen(dp=1.6, a=0.5, b=0.003, gamma=0.006, n=1.5)
    u = sine(70, 1, 200, 1.5)
    y = m.simulate(u)
    y_neg = pl.BoucWen(dp=1.6, a=0.5, b=0.003, gamma=0.006, n=1.5).simulate(-u)
    np.testing.assert_allclose(y, -y_neg, atol=1e-12)


def test_simulate_releases_the_gil() -> None:
    """While a long batch runs, another Python thread can run. With a switch interval far
    longer than the test, this thread never hands the GIL over between bytecodes: the other
    thread (which sleeps, so it asks for the GIL again and again) runs only while this one
    waits with it released, i.e. inside ``simulate``. A simulate holding the GIL lets it run
    never; one releasing it lets it run as soon as the OS schedules it, so a few tries (under
    a bound no loaded machine reaches) are enough."""
    u = sine(80, 1, 1000, 3000)  # 3 M samples
    ran = [0]
    done = threading.Event()

    def other() -> None:
        while not done.is_set():
            ran[0] += 1
            time.sleep(1e-4)  # releases the GIL; coming back asks for it

    interval = sys.getswitchinterval()
    sys.setswitchinterval(60.0)
    t = threading.Thread(target=other)
    try:
        t.start()
        for _ in range(20):
            model = pl.BoucWen(**PAPER)
            before = ran[0]
            model.simulate(u)
            if ran[0] > before:
                break
        during = ran[0] - before
    finally:
        done.set()
        sys.setswitchinterval(interval)
        t.join()
    assert during > 0, "the other thread never ran during simulate"
