"""Two axes offline: scan references (raster, spiral, Lissajous) with their pixel indices, the
cross-coupling of a scanner's axes identified and removed in front of the per-axis
compensators, and where the commanded grid landed.

The complaint: on an XY scanner a few % of X shows in Y, and a raster's lines bend by that
much; a microscope user reads it as a distorted image."""

from __future__ import annotations

import numpy as np
import pytest

import piezolin as pl
from piezolin import coupling, scan
from piezolin.sim import IDEAL, CoupledPlant, Plant

FS = 1000.0


def test_a_raster_puts_each_line_on_its_row_and_each_pixel_on_its_column() -> None:
    s = scan.raster(10_000.0, (60.0, 40.0), lines=20, line_rate_hz=10.0, pixels=30)
    line, pixel, x, y = s.pixels_um()
    assert line.size == 20 * 30 and set(line) == set(range(20)) and set(pixel) == set(range(30))
    # Rows: every pixel of line k at −20 + (k + ½)·2 µm, the centres of 20 cells filling the
    # 40 µm (the slow axis steps in the turnarounds).
    assert np.allclose(y, -20.0 + (line + 0.5) * 2.0, atol=1e-9)
    # Columns: pixel p at −30 + (p + 0.5)·2 µm on the sweep, both directions, within the
    # samples' quantization (a pixel is 26.7 samples of 0.075 µm here).
    assert np.max(np.abs(x - (-30.0 + (pixel + 0.5) * 2.0))) < 0.1
    # Forward and back in turn: x rises along even lines and falls along odd ones.
    at = s.line >= 0
    dx = np.diff(s.x_um)[at[1:] & at[:-1] & (s.line[1:] == s.line[:-1])]
    lines_of = s.line[1:][at[1:] & at[:-1] & (s.line[1:] == s.line[:-1])]
    assert np.all(dx[lines_of % 2 == 0] > 0) and np.all(dx[lines_of % 2 == 1] < 0)
    # Smoothed turnarounds: the acceleration is bounded (no jump in velocity), on both axes.
    v = 60.0 / (0.1 * 0.8)  # the sweep's speed, µm/s
    a_max = 2 * v / 0.02
    dt = 1e-4
    assert np.max(np.abs(np.diff(s.x_um, 2))) <= a_max * dt**2 * 1.01
    assert np.max(np.abs(np.diff(s.y_um, 2))) < 0.5 * np.pi**2 * 2.0 / (0.02 / dt) ** 2 * 1.01
    # Every pixel of every line has its samples, at the least a sweep allows (2 per pixel).
    dense = scan.raster(10_000.0, 60.0, lines=3, line_rate_hz=10.0, pixels=400)
    assert dense.pixels_um()[0].size == 3 * 400
    # Led in from rest: starts at 0 and never jumps.
    led = s.from_rest(0.2)
    assert led.x_um[0] == 0.0 and led.y_um[0] == 0.0 and led.samples == s.samples + 2000
    assert np.max(np.abs(np.diff(led.x_um))) <= 0.0751


def test_a_ramping_slow_axis_and_the_other_patterns_cover_the_range() -> None:
    r = scan.raster(10_000.0, 60.0, lines=10, line_rate_hz=20.0, slow="ramp")
    # A constant rate through the frame: each line's pixels centred on its row, the last too.
    assert np.ptp(np.diff(r.y_um)) < 1e-9
    line, _, _, y = r.pixels_um()
    assert np.allclose([y[line == k].mean() for k in range(10)], -30.0 + (np.arange(10) + 0.5) * 6.0, atol=0.01)
    for velocity in ("angular", "linear"):
        # 1.9996 s at 10 kHz is not a whole number of samples: the spiral still ends at the edge.
        sp = scan.spiral(10_000.0, 60.0, turns=8, duration_s=1.99996, velocity=velocity)  # type: ignore[arg-type]
        radius = np.hypot(sp.x_um, sp.y_um)
        assert radius[0] == 0.0 and radius[-1] == pytest.approx(30.0) and np.all(np.diff(radius) >= 0)
        assert np.array_equal(sp.pixel, np.arange(sp.samples))
    linear = scan.spiral(10_000.0, 60.0, turns=8, duration_s=2.0, velocity="linear")
    speed = np.hypot(np.diff(linear.x_um), np.diff(linear.y_um))[2000:]  # constant once out of the centre
    assert np.ptp(speed) / np.mean(speed) < 0.05
    li = scan.lissajous(10_000.0, (60.0, 20.0), fx_hz=10.0, fy_hz=11.0, duration_s=1.0)
    assert li.x_um.max() == pytest.approx(30.0, abs=1e-3) and li.y_um.max() == pytest.approx(10.0, abs=1e-3)


@pytest.mark.parametrize("call, message", [
    (lambda: scan.raster(1000.0, 60.0, lines=50, line_rate_hz=10.0), "50 pixels need 100 samples per line's sweep"),
    (lambda: scan.raster(1000.0, 60.0, lines=1, line_rate_hz=10.0), "lines must be an integer >= 2, got 1"),
    (lambda: scan.raster(1000.0, 60.0, lines=4, line_rate_hz=10.0, turn_s=0.2), "turn_s = 0.2 must be shorter"),
    (lambda: scan.raster(1000.0, -5.0, lines=4, line_rate_hz=1.0), "range_um must be finite and > 0, got -5.0"),
    (lambda: scan.lissajous(1000.0, 60.0, fx_hz=300.0, fy_hz=11.0, duration_s=1.0), "below a quarter of fs_hz"),
    (lambda: scan.spiral(1000.0, 60.0, turns=0, duration_s=1.0), "turns must be an integer >= 1, got 0"),
    (lambda: scan.raster(1000.0, 60.0, lines=4, line_rate_hz=10.0, turn_s=0.002), "turn_s = 0.002 is 2 samples"),
    (lambda: scan.raster(1000.0, 60.0, lines=4, line_rate_hz=10.0, centre_um=(float("nan"), 0.0)),
     "centre_um (x) must be a finite number, got nan"),
    (lambda: scan.raster(1000.0, (60.0, 1.0, 2.0), lines=4, line_rate_hz=10.0), "range_um must be a number or an (x, y) pair"),
    (lambda: scan.lissajous(1000.0, 60.0, fx_hz=10.0, fy_hz=11.0, duration_s=1e-4), "a scan needs at least 2"),
    (lambda: scan.lissajous(1000.0, 60.0, fx_hz=10.0, fy_hz=11.0, duration_s=1.0, phase_rad=float("nan")),
     "phase_rad must be a finite number, got nan"),
])
def test_bad_scan_parameters_are_refused_naming_the_value(call: object, message: str) -> None:
    with pytest.raises(pl.ParameterError) as e:
        call()  # type: ignore[operator]
    assert message in str(e.value)


def hysteresis_axes() -> list[Plant]:
    # Two hysteresis-only axes behind the DAC (no creep or dynamics: the static compensator
    # is then exact), with different gains.
    quiet = {**IDEAL, "noise_um": 0.005}
    return [Plant(**quiet, seed=1), Plant(**quiet, seed=2, model=pl.BoucWen(dp=1.3, a=0.7, b=0.008, gamma=0.008))]


K = [[1.0, -0.02], [0.05, 1.0]]


def test_the_coupling_is_identified_from_one_axis_driven_at_a_time() -> None:
    plant = CoupledPlant(hysteresis_axes(), K)
    u = 60.0 * np.sin(2 * np.pi * np.arange(int(2 * FS)) / FS)
    records = []
    for j in range(2):
        v = np.zeros((u.size, 2))
        v[:, j] = u
        records.append(plant.run(v, FS))
    got = coupling.identify_coupling(records)
    assert np.allclose(got.matrix, K, atol=2e-4), got.matrix
    assert np.allclose(got.percent(), [[0.0, -2.0], [5.0, 0.0]], atol=0.02)


def test_decoupled_references_take_the_coupling_out_of_a_line_scan() -> None:
    # A 1 Hz, 60 µm line along X with Y held at 0: uncorrected, Y's sensor shows 5 % of X;
    # with the references decoupled in front of the per-axis compensators, at most 0.2 %
    # (measured: 5.03 % and 0.12 %, the rest the sensors' noise).
    axes = hysteresis_axes()
    c = coupling.Coupling(np.array(K))
    r = np.column_stack((30.0 * np.sin(2 * np.pi * np.arange(int(3 * FS)) / FS), np.zeros(int(3 * FS))))
    models = [p.true_model for p in axes]

    def y_share(refs: np.ndarray) -> float:
        comps = [pl.Compensator(m, u_min=-80.0, u_max=80.0) for m in models]
        u = np.column_stack([comp.compensate(refs[:, j]) for j, comp in enumerate(comps)])
        y = CoupledPlant(hysteresis_axes(), K).run(u, FS)[int(FS):]  # a fresh actuator, from rest
        return float(100 * np.ptp(y[:, 1]) / np.ptp(y[:, 0]))

    assert y_share(r) == pytest.approx(5.0, abs=0.3)
    assert y_share(c.decouple(r)) <= 0.2


def test_grid_error_measures_where_the_pixels_landed() -> None:
    s = scan.raster(10_000.0, 50.0, lines=10, line_rate_hz=10.0)
    shifted = scan.grid_error(s, s.x_um + 0.3, s.y_um - 0.4)  # 0.5 µm off everywhere: 1 % of 50 µm
    assert shifted.max_percent == pytest.approx(1.0) and shifted.rms_percent == pytest.approx(1.0)
    assert shifted.dx_um.size == 100
    bent = s.y_um + 0.05 * s.x_um  # Y sees 5 % of X: the lines tilt, ±1.125 µm at the end pixels
    tilted = scan.grid_error(s, s.x_um, bent)
    assert tilted.max_percent == pytest.approx(100 * 0.05 * 22.5 / 50, rel=0.01)
    # A pixel without a reading stays in its place (NaN), the others are measured.
    missing = s.y_um - 0.4
    missing[(s.line == 3) & (s.pixel == 7)] = np.nan
    partial = scan.grid_error(s, s.x_um + 0.3, missing)
    assert partial.dx_um.size == 100 and np.isnan(partial.dx_um[3 * 10 + 7]) and partial.max_percent == pytest.approx(1.0)
    with pytest.raises(pl.InputError, match="no reading at any pixel"):
        scan.grid_error(s, s.x_um, np.full(s.samples, np.nan))


@pytest.mark.parametrize("matrix, message", [
    ([[1.0, 1.0], [1.0, 1.0]], "singular or nearly so"),
    ([[1.0, 0.1], [0.1, 0.9]], "coupling[1][1] = 0.9 must be 1"),
    ([[1.0, float("nan")], [0.0, 1.0]], "coupling[0][1] = nan must be finite"),
    ([[1.0, 0.0, 0.0]], "must be square with 1 to 4 axes, got shape (1, 3)"),
])
def test_a_bad_coupling_matrix_is_refused_naming_the_entry(matrix: list[list[float]], message: str) -> None:
    with pytest.raises(pl.ParameterError) as e:
        coupling.Coupling(np.array(matrix))
    assert message in str(e.value)


def test_a_coupling_keeps_the_matrix_it_checked() -> None:
    k = np.array(K)
    c = coupling.Coupling(k)
    k[1, 0] = 0.5  # the caller's array changes afterwards: the coupling does not
    assert c.matrix[1, 0] == K[1][0]
    with pytest.raises(ValueError, match="read-only"):
        c.matrix[1, 0] = 0.5
    with pytest.raises(pl.ParameterError, match="square array of numbers"):
        CoupledPlant(hysteresis_axes(), [["x", 0.0], [0.0, 1.0]])


def test_a_record_whose_axis_did_not_move_is_refused_naming_it() -> None:
    moving = np.column_stack((np.linspace(0, 50, 100), np.linspace(0, 2.5, 100)))
    still = np.zeros((100, 2))
    with pytest.raises(pl.InputError, match="record 1: axis 1's own sensor moved 0 µm, less than 1 µm"):
        coupling.identify_coupling([moving, still])
    with pytest.raises(pl.InputError, match="record 1: axis 1's own sensor has no reading"):
        coupling.identify_coupling([moving, np.full((100, 2), np.nan)])


def test_a_non_finite_reference_is_refused_before_it_reaches_every_axis() -> None:
    r = np.zeros((10, 2))
    r[4, 0] = np.inf
    with pytest.raises(pl.InputError, match="reference sample 4 of axis 0 is inf"):
        coupling.Coupling(np.array(K)).decouple(r)
