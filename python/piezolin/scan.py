"""Scan references for two axes: raster, spiral and Lissajous patterns, sampled at ``fs_hz``.

A ``Scan`` holds, per sample, the reference of each axis [µm] and where in the pattern it is:
the line (``line``) and the pixel along it (``pixel``), -1 between pixels (a raster's
turnarounds; a spiral's or a Lissajous figure's samples are all pixels of one line). The
pattern is centred on ``centre_um`` and spans ``range_um`` on each axis; a reference given to
a compensator per axis (``Compensator.compensate(scan.x_um)``) and the readings of both axes
give ``grid_error``: where each commanded pixel landed against where it should, in % of the
scan range, the figure a microscope user reads.

- ``raster``: the fast axis (x) a triangle with smoothed turnarounds (constant acceleration
  over ``turn_s``, so the velocity has no jump a bending mode rings on), one line per sweep,
  ``pixels`` per line on its constant-velocity part; the slow axis (y) steps to the next line
  during each turnaround along a half cosine (``slow="step"``) or ramps at a constant rate
  through the frame (``slow="ramp"``). Pixels are the centres of a grid of cells that fills
  the range: column ``p`` at ``(p + ½)·rx/pixels``, row ``k`` at ``(k + ½)·ry/lines`` from the
  range's corner.
- ``spiral``: an Archimedean spiral out from the centre to the range's edge in
  ``duration_s``, at constant angular or constant linear velocity.
- ``lissajous``: ``x = sin(2π·fx·t)``, ``y = sin(2π·fy·t + phase)`` scaled to the range.
"""

from __future__ import annotations

import math
import numbers
import operator
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from piezolin._native import InputError, ParameterError

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

#: The fewest samples a turnaround may take (fewer and the raster's reversal is a corner).
MIN_TURN_SAMPLES = 4
#: The fewest samples of a pixel on a raster's sweep (one leaves pixels empty by rounding).
MIN_PIXEL_SAMPLES = 2


@dataclass(frozen=True, eq=False)
class Scan:
    """A two-axis reference and where each sample is in the pattern (see the module)."""

    fs_hz: float
    x_um: FloatArray
    y_um: FloatArray
    #: The line of each sample (-1 where none: a raster's turnarounds).
    line: IntArray
    #: The pixel along its line (-1 where none).
    pixel: IntArray
    #: The span of each axis [µm] (the error's denominator).
    range_um: tuple[float, float]

    @property
    def samples(self) -> int:
        return int(self.x_um.size)

    def from_rest(self, approach_s: float = 0.5) -> Scan:
        """The scan led in from rest (both axes at 0 µm) to its first point along a half cosine
        of ``approach_s``: a compensator started at rest then never sees a jump."""
        n = max(1, int(round(_positive("approach_s", approach_s) * self.fs_hz)))
        w = 0.5 * (1 - np.cos(np.linspace(0.0, np.pi, n, endpoint=False)))
        none = np.full(n, -1, np.int64)
        return Scan(self.fs_hz, np.concatenate((self.x_um[0] * w, self.x_um)),
                    np.concatenate((self.y_um[0] * w, self.y_um)), np.concatenate((none, self.line)),
                    np.concatenate((none, self.pixel)), self.range_um)

    def _pixel_of_sample(self) -> tuple[npt.NDArray[np.bool_], IntArray, IntArray]:
        """The samples on a pixel, the index of each one's pixel among the scan's pixels (in
        order of line, then pixel), and each pixel's first sample."""
        on = self.pixel >= 0
        key = self.line[on] * (int(self.pixel.max()) + 1) + self.pixel[on]
        _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
        return on, inverse, np.flatnonzero(on)[first]

    def pixels_um(self) -> tuple[IntArray, IntArray, FloatArray, FloatArray]:
        """Each pixel commanded, once, in order of line then pixel: ``(line, pixel, x_um,
        y_um)``, the reference at the pixel's samples averaged (a raster's pixel lasts one or
        more samples)."""
        on, inverse, first = self._pixel_of_sample()
        count = np.bincount(inverse).astype(np.float64)
        x = np.bincount(inverse, weights=self.x_um[on]) / count
        y = np.bincount(inverse, weights=self.y_um[on]) / count
        return self.line[first], self.pixel[first], x, y


@dataclass(frozen=True, eq=False)
class GridError:
    """Where the commanded pixels landed: per pixel (in ``Scan.pixels_um``'s order) the reading
    minus the reference [µm], averaged over the pixel's samples (NaN for a pixel without a
    reading), and the largest and RMS distance over the pixels read, in % of the scan range
    (the larger axis span)."""

    dx_um: FloatArray
    dy_um: FloatArray
    max_percent: float
    rms_percent: float


def _real(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise ParameterError(f"{name} must be a finite number, got {value!r}")
    return float(value)


def _positive(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not (0 < float(value) < math.inf):
        raise ParameterError(f"{name} must be finite and > 0, got {value!r}")
    return float(value)


def _count(name: str, value: Any, least: int) -> int:
    try:
        n = operator.index(value)
    except TypeError:
        n = None
    if isinstance(value, bool) or n is None or n < least:
        raise ParameterError(f"{name} must be an integer >= {least}, got {value!r}")
    return n


def _pair(name: str, value: Any, check: Any) -> tuple[float, float]:
    """``value`` as (x, y): one number for both, or a pair."""
    if isinstance(value, numbers.Real):
        v = check(name, value)
        return v, v
    if not isinstance(value, (tuple, list)) or len(value) != 2:
        raise ParameterError(f"{name} must be a number or an (x, y) pair, got {value!r}")
    return check(f"{name} (x)", value[0]), check(f"{name} (y)", value[1])


def _samples(n: int, what: str) -> int:
    if n < 2:
        raise ParameterError(f"{what} gives {n} sample(s): a scan needs at least 2")
    return n


def raster(fs_hz: float, range_um: float | tuple[float, float], *, lines: int, line_rate_hz: float,
           pixels: int | None = None, turn_s: float | None = None, slow: Literal["step", "ramp"] = "step",
           centre_um: tuple[float, float] = (0.0, 0.0)) -> Scan:
    """A raster frame of ``lines`` lines at ``line_rate_hz`` lines/s (one sweep each, forward
    and back in turn), starting at its first reversal at rest: ``pixels`` per line (default
    ``lines``) on each sweep's constant-velocity part, at least ``MIN_PIXEL_SAMPLES`` samples
    each; ``turn_s`` the turnaround (default a fifth of a line, at least
    ``MIN_TURN_SAMPLES`` samples), in which the slow axis steps (``"step"``), or the slow
    axis ramping at a constant rate through the frame (``"ramp"``: its velocity steps at the
    frame's start and end). The fast axis reverses at rest ``v·turn_s/4`` beyond the range
    on each side (``v`` the sweep's speed); ``Scan.from_rest`` leads into the first reversal."""
    fs = _positive("fs_hz", fs_hz)
    rx, ry = _pair("range_um", range_um, _positive)
    cx, cy = _pair("centre_um", centre_um, _real)
    lines = _count("lines", lines, 2)
    pixels = lines if pixels is None else _count("pixels", pixels, 2)
    line_s = 1.0 / _positive("line_rate_hz", line_rate_hz)
    turn = 0.2 * line_s if turn_s is None else _positive("turn_s", turn_s)
    if turn >= line_s:
        raise ParameterError(f"turn_s = {turn!r} must be shorter than a line (1/line_rate_hz = {line_s:g} s)")
    if turn * fs < MIN_TURN_SAMPLES:
        raise ParameterError(f"turn_s = {turn!r} is {turn * fs:.3g} samples at {fs:g} Hz: a turnaround needs at "
                             f"least {MIN_TURN_SAMPLES}")
    if slow not in ("step", "ramp"):
        raise ParameterError(f"slow must be 'step' or 'ramp', got {slow!r}")
    sweep_s = line_s - turn  # the constant-velocity part of a line
    if sweep_s * fs < MIN_PIXEL_SAMPLES * pixels:
        raise ParameterError(f"{pixels} pixels need {MIN_PIXEL_SAMPLES * pixels} samples per line's sweep, and "
                             f"{sweep_s:g} s at {fs:g} Hz has {sweep_s * fs:.0f}: lower line_rate_hz or pixels, "
                             "or raise fs_hz")
    v = rx / sweep_s  # the sweep's speed [µm/s]
    a = 2 * v / turn  # the turnaround's deceleration and acceleration [µm/s²]
    # Each line: half a turnaround (accelerating from the previous sweep's reversal), the
    # sweep, half a turnaround (decelerating to the reversal); the x overshoot at each end is
    # v²/(2a) = v·turn/4 beyond the range.
    over = v * turn / 4
    t = np.arange(int(round(lines * line_s * fs))) / fs
    k = np.minimum((t / line_s).astype(np.int64), lines - 1)  # the line each sample belongs to
    tau = t - k * line_s  # time into the line [s]
    half = turn / 2
    # Distance along the line from its reversal, in [0, rx + 2·over].
    s = np.where(tau < half, 0.5 * a * tau**2,
                 np.where(tau < half + sweep_s, over + v * (tau - half),
                          rx + 2 * over - 0.5 * a * np.maximum(line_s - tau, 0.0) ** 2))
    forward = k % 2 == 0
    x = np.where(forward, -rx / 2 - over + s, rx / 2 + over - s)
    pitch = ry / lines
    if slow == "step":
        # The turnaround from line k−1 to k spans kL − turn/2 … kL + turn/2: there y moves to
        # line k's row along a half cosine.
        u = (t + half) / line_s
        passed = np.floor(u)
        into = np.clip((u - passed) * line_s / turn, 0.0, 1.0)
        level = np.minimum(np.where(passed >= 1, passed - 1 + 0.5 * (1 - np.cos(np.pi * into)), 0.0), lines - 1)
    else:
        level = t / line_s - 0.5  # line k's middle at its row
    y = -ry / 2 + pitch * (level + 0.5)
    # Pixels on the sweep: pixel p over s − over in [p, p + 1)·rx/pixels, numbered along x.
    on_sweep = (tau >= half) & (tau < half + sweep_s)
    p = np.floor((s - over) / rx * pixels).astype(np.int64)
    p = np.where(forward, p, pixels - 1 - p)
    pixel = np.where(on_sweep & (p >= 0) & (p < pixels), p, -1)
    line = np.where(pixel >= 0, k, -1)
    return Scan(fs, x + cx, y + cy, line, pixel, (rx, ry))


def spiral(fs_hz: float, range_um: float | tuple[float, float], *, turns: int, duration_s: float,
           velocity: Literal["angular", "linear"] = "angular", centre_um: tuple[float, float] = (0.0, 0.0)) -> Scan:
    """An Archimedean spiral of ``turns`` turns out from the centre to the range's edge in
    ``duration_s``: constant angular velocity (``"angular"``) or constant linear velocity
    (``"linear"``, the radius then grows as √t). Each sample is a pixel of line 0, numbered in
    order."""
    fs = _positive("fs_hz", fs_hz)
    rx, ry = _pair("range_um", range_um, _positive)
    cx, cy = _pair("centre_um", centre_um, _real)
    turns = _count("turns", turns, 1)
    T = _positive("duration_s", duration_s)
    if velocity not in ("angular", "linear"):
        raise ParameterError(f"velocity must be 'angular' or 'linear', got {velocity!r}")
    n = _samples(int(round(T * fs)) + 1, f"duration_s = {T!r} at {fs:g} Hz")
    share = np.linspace(0.0, 1.0, n)  # of the duration
    frac = share if velocity == "angular" else np.sqrt(share)  # r ∝ θ; θ ∝ t or √t
    theta = 2 * np.pi * turns * frac
    x = 0.5 * rx * frac * np.cos(theta)
    y = 0.5 * ry * frac * np.sin(theta)
    return Scan(fs, x + cx, y + cy, np.zeros(n, np.int64), np.arange(n, dtype=np.int64), (rx, ry))


def lissajous(fs_hz: float, range_um: float | tuple[float, float], *, fx_hz: float, fy_hz: float,
              duration_s: float, phase_rad: float = math.pi / 2, centre_um: tuple[float, float] = (0.0, 0.0)) -> Scan:
    """``x = rx/2·sin(2π·fx·t)``, ``y = ry/2·sin(2π·fy·t + phase_rad)`` for ``duration_s``;
    each sample a pixel of line 0, numbered in order. The figure repeats after
    ``1/gcd(fx, fy)`` s for commensurate frequencies."""
    fs = _positive("fs_hz", fs_hz)
    rx, ry = _pair("range_um", range_um, _positive)
    cx, cy = _pair("centre_um", centre_um, _real)
    fx, fy = _positive("fx_hz", fx_hz), _positive("fy_hz", fy_hz)
    phase = _real("phase_rad", phase_rad)
    T = _positive("duration_s", duration_s)
    if max(fx, fy) >= fs / 4:
        raise ParameterError(f"fx_hz and fy_hz must be below a quarter of fs_hz = {fs:g} Hz, got {fx:g}, {fy:g}")
    n = _samples(int(round(T * fs)), f"duration_s = {T!r} at {fs:g} Hz")
    t = np.arange(n) / fs
    x = 0.5 * rx * np.sin(2 * np.pi * fx * t)
    y = 0.5 * ry * np.sin(2 * np.pi * fy * t + phase)
    return Scan(fs, x + cx, y + cy, np.zeros(n, np.int64), np.arange(n, dtype=np.int64), (rx, ry))


#: ``[scan]``'s keys by kind (besides ``kind``, ``range_um`` and ``approach_s``): each scan
#: function's keyword arguments.
SCAN_KEYS = {
    "raster": ("lines", "line_rate_hz", "pixels", "turn_s", "slow"),
    "spiral": ("turns", "duration_s", "velocity"),
    "lissajous": ("fx_hz", "fy_hz", "duration_s", "phase_rad"),
}


def from_table(table: dict[str, Any], fs_hz: float) -> Scan:
    """The scan a ``[scan]`` table describes at ``fs_hz`` (the daemon's rate), led in from
    rest over ``approach_s`` (default 0.5 s): ``kind`` (raster, spiral, lissajous),
    ``range_um`` (one span or ``[x, y]``) and that kind's keyword arguments (``SCAN_KEYS``).
    ``ParameterError`` naming a missing, unknown or bad key."""
    t = dict(table)
    kind = t.pop("kind", None)
    if kind not in SCAN_KEYS:
        raise ParameterError(f"kind = {kind!r}: must be one of {', '.join(SCAN_KEYS)}")
    if "range_um" not in t:
        raise ParameterError("range_um is required (the scan's span [µm], or [x, y])")
    rng = t.pop("range_um")
    approach_s = t.pop("approach_s", 0.5)
    unknown = set(t) - set(SCAN_KEYS[kind])
    if unknown:
        raise ParameterError(f"unknown key(s) {', '.join(sorted(unknown))} for kind = {kind!r}; allowed: "
                             f"{', '.join(SCAN_KEYS[kind])}")
    span = tuple(rng) if isinstance(rng, list) else rng
    try:
        if kind == "raster":
            pattern = raster(fs_hz, span, **t)
        elif kind == "spiral":
            pattern = spiral(fs_hz, span, **t)
        else:
            pattern = lissajous(fs_hz, span, **t)
    except TypeError as e:  # a required keyword missing
        raise ParameterError(f"kind = {kind!r}: {e}") from e
    return pattern.from_rest(approach_s)


def grid_error(scan: Scan, x_um: npt.ArrayLike, y_um: npt.ArrayLike) -> GridError:
    """Where each pixel of ``scan`` landed: the readings ``x_um``, ``y_um`` (one per sample of
    the scan, NaN where none) averaged over each pixel's samples that have both, against the
    reference there. ``InputError`` when no pixel has a reading."""
    xr, yr = np.asarray(x_um, np.float64), np.asarray(y_um, np.float64)
    if xr.shape != scan.x_um.shape or yr.shape != scan.y_um.shape:
        raise ParameterError(f"readings of {xr.shape} and {yr.shape} samples for a scan of {scan.samples}")
    on, inverse, first = scan._pixel_of_sample()
    ex, ey = xr[on] - scan.x_um[on], yr[on] - scan.y_um[on]
    ok = np.isfinite(ex) & np.isfinite(ey)
    if not ok.any():
        raise InputError("no reading at any pixel of the scan")
    count = np.bincount(inverse[ok], minlength=first.size).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        dx = np.bincount(inverse[ok], weights=ex[ok], minlength=first.size) / count
        dy = np.bincount(inverse[ok], weights=ey[ok], minlength=first.size) / count
    dist = np.hypot(dx, dy)[count > 0]
    span = max(scan.range_um)
    return GridError(dx, dy, float(100 * dist.max() / span), float(100 * np.sqrt(np.mean(dist**2)) / span))
