"""Metrics: hysteresis %, phase lag, gain, tracking error."""

import numpy as np
import pytest
from conftest import sine

import piezolin as pl


def test_ellipse_width() -> None:
    t = np.arange(4000) / 4000
    x = np.sin(2 * np.pi * t)
    y = 2.0 * np.sin(2 * np.pi * t - 0.4)
    assert pl.hysteresis_percent(x, y) == pytest.approx(200 * np.sin(0.4), abs=0.1)
    assert pl.hysteresis_percent(x, y, span=True) == pytest.approx(100 * np.sin(0.4), abs=0.1)
    assert pl.hysteresis_percent(x, 3 * x) == pytest.approx(0, abs=1e-9)


def test_phase_and_gain() -> None:
    fs, f = 1000.0, 2.0
    k = np.arange(2000)
    r = 3 * np.sin(2 * np.pi * f * k / fs)
    o = 1.5 * np.sin(2 * np.pi * f * k / fs - np.deg2rad(16))
    assert pl.phase_lag_deg(r, o, fs, f) == pytest.approx(16, abs=1e-9)
    assert pl.gain(r, o, fs, f) == pytest.approx(0.5, abs=1e-12)


def test_tracking_error() -> None:
    r = np.array([1.0, -1.0, 1.0, -1.0])
    o = np.array([1.5, -1.0, 1.0, -1.5])
    rms, mx, nrmse = pl.tracking_error(r, o)
    assert rms == pytest.approx(np.sqrt(0.125))
    assert mx == 0.5
    assert nrmse == pytest.approx(rms / np.std(r))
    assert pl.rms_error(r, o) == rms


def test_errors_name_the_problem() -> None:
    with pytest.raises(pl.InputError, match=r"y\[1\] is NaN"):
        pl.hysteresis_percent([0, 1, 2], [0, np.nan, 1])
    with pytest.raises(pl.InputError, match=r"reference and output must have the same length, got 3 and 2"):
        pl.rms_error([1, 2, 3], [1, 2])
    with pytest.raises(pl.InputError, match=r"needs at least 20"):
        pl.gain(np.ones(10), np.ones(10), 10.0, 0.5)
    with pytest.raises(pl.InputError, match=r"f must be finite, > 0 Hz and below fs/2, got 6"):
        pl.phase_lag_deg(np.ones(10), np.ones(10), 10.0, 6.0)
    with pytest.raises(pl.InputError, match=r"fundamental amplitude is 0"):
        pl.gain(np.zeros(100), np.ones(100), 10.0, 1.0)


def test_uncompensated_paper_loop_lags() -> None:
    # Hysteresis shows as a phase lag of the fundamental; the compensator removes it.
    fs, f = 1000.0, 0.1
    yr = sine(80, f, fs, 2)
    m = pl.BoucWen(dp=1.6, a=0.9, b=0.008, gamma=0.008)
    y_open = m.simulate(yr / 1.6)
    last = slice(len(yr) // 2, None)
    assert 5 < pl.phase_lag_deg(yr[last], y_open[last], fs, f) < 20
    c = pl.Compensator(pl.BoucWen(dp=1.6, a=0.9, b=0.008, gamma=0.008), u_min=-80, u_max=80)
    y = pl.BoucWen(dp=1.6, a=0.9, b=0.008, gamma=0.008).simulate(c.compensate(yr))
    # Exact up to rounding: measured 5.5e-16° and 3.6e-14 %.
    assert abs(pl.phase_lag_deg(yr[last], y[last], fs, f)) < 6e-15
    assert pl.hysteresis_percent(yr[last], y[last]) < 4e-13


def test_loop_width_in_parts_is_hysteresis_percent() -> None:
    """`LoopWidth` (two passes over a long series: its range, then its parts) gives the number
    `hysteresis_percent` gives on the whole, to the last bit; errors name the sample."""
    from piezolin._native import InputError, LoopWidth

    t = np.linspace(0, 3, 3001)
    x, y = np.sin(2 * np.pi * t), np.sin(2 * np.pi * t - 0.3) + 0.01 * np.cos(40 * t)
    for span in (False, True):
        width = LoopWidth(float(x.min()), float(x.max()))
        for a in range(0, x.size, 250):
            width.add(x[a:a + 250], y[a:a + 250])
        assert width.samples == x.size
        assert width.hysteresis_percent(span=span) == pl.hysteresis_percent(x, y, span=span)
    with pytest.raises(InputError, match=r"x\[3002\] is NaN"):
        width.add([0.0, np.nan], [0.0, 0.0])
    with pytest.raises(InputError, match="x must be within"):
        width.add([2.0], [0.0])
    with pytest.raises(InputError, match="x has 0 samples, needs at least 3"):
        LoopWidth(0.0, 1.0).hysteresis_percent()
