"""Metrics and figures of recorded runs: ``piezolin report RECORD.npz [--vs OTHER.npz]
[--window START:END]``.

``load_run`` puts each recorded reading beside the tick whose voltage it answers
(``piezolin.readings``; interpolating the few ticks whose reading was superseded before the
tick closed) and keeps the ticks that followed the reference: not the start-up before the
first reading, nor the safe-stop ramp.

Readings that do not measure the compensator are left out of the metrics, and counted
(``Run.left_out``), by the rules of ``piezolin.readings``: those the daemon flagged (their tick
cannot be known, or the sensor's out-of-range value) and those answering a tick sent off the
schedule. On a loaded machine the last set the loop width alone (a max over readings).
Identification takes the readings by its own rule (``Run.y_sampled_um``, ``voltage_and_readings``).

``load_run`` and ``metrics`` hold the whole record in memory (about 280 bytes a tick):
``summarize``, which ``piezolin report`` uses, gives the same metrics from the record read in
chunks, and the figures from a view of it (every tick of a short steady span; min/max envelopes
and the last periods' loop of a long one).
"""

from __future__ import annotations

import json
import math
import zipfile
import zlib
from dataclasses import asdict, dataclass, field, replace
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from piezolin._native import InputError, LoopWidth, Mode, hysteresis_percent, tracking_error
from piezolin import scan
from piezolin.readings import RecordReadings, Schedule, aligned_displacement, left_out, sampled_readings, usable
from piezolin.record import RAMP, Record, RecordLike, axis_config, of_axis, open_record, reference_column

FloatArray = npt.NDArray[np.float64]


@dataclass
class Run:
    path: str
    mode: str
    rate_hz: float
    #: Tick index of each sample.
    index: npt.NDArray[np.int64]
    t_s: FloatArray
    yr: FloatArray
    u_v: FloatArray
    #: Displacement answering each tick's voltage [µm]; interpolated where ``measured`` is False.
    y_um: FloatArray
    #: Whether a reading answers the tick (False: skipped tick or lost frame, ``y_um`` filled in).
    measured: npt.NDArray[np.bool_]
    #: For identification: each reading at the tick whose end the sensor sampled it, NaN at
    #: ticks none was sampled at or where it was sampled late (``readings.sampled_readings``);
    #: nothing interpolated, nothing left out for being off schedule.
    y_sampled_um: FloatArray
    stats: dict[str, Any]
    config: dict[str, Any]
    lateness_histogram: list[tuple[int, int]]
    #: Readings of the whole record left out of the metrics, by reason (module docs).
    left_out: dict[str, int] = field(default_factory=dict)

    @property
    def frequency_hz(self) -> float | None:
        return _reference_frequency(self.config)

    def part(self, sel: npt.NDArray[np.bool_]) -> Run:
        """The run cut to the ticks ``sel`` selects (a mask over its ticks); the rest as is."""
        return replace(self, index=self.index[sel], t_s=self.t_s[sel], yr=self.yr[sel], u_v=self.u_v[sel],
                       y_um=self.y_um[sel], measured=self.measured[sel], y_sampled_um=self.y_sampled_um[sel])


@dataclass
class Metrics:
    hysteresis_percent: float
    phase_lag_deg: float
    gain: float
    rmse_um: float
    max_error_um: float
    #: ``max_error_um`` in % of the reference's peak-to-peak over the same readings (nan for a
    #: constant reference: a hold has no range to scale by).
    max_error_percent_pp: float
    #: The tick where the error is largest (its index in the record).
    max_error_tick: int
    #: Readings over the steady periods the metrics use (the rest of the ticks interpolated).
    readings: int


#: Errors numpy and zipfile raise on a damaged ``.npz``.
_DAMAGED = (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error)


def load_run(path: str | Path, axis: str | None = None) -> Run:
    """The record at ``path`` (of several axes: axis ``axis``'s); ``InputError`` naming the
    file and what is wrong with it."""
    path = Path(path)
    try:
        return _load_run(path, axis)
    except InputError:
        raise
    except _DAMAGED as e:
        raise InputError(f"{path}: not a readable piezolin record ({type(e).__name__}: {e})") from e


def _load_run(path: Path, axis: str | None) -> Run:
    try:
        z = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as e:
        raise InputError(f"{path}: not a piezolin record: {e}") from e
    if not isinstance(z, np.lib.npyio.NpzFile):
        raise InputError(f"{path}: not a piezolin record (a single array, not an .npz archive)")
    with z:
        axes = [str(a) for a in z["axes"]] if "axes" in z.files else None
        if (axes is None) != (axis is None) or (axes is not None and axis not in axes):
            held = f"the axes {', '.join(axes)}" if axes is not None else "one axis, without names"
            raise InputError(f"{path}: a record of {held}: axis = {axis!r} is not one of them")
        k = None if axes is None or axis is None else axes.index(axis)
        mode = str(z["mode"]) if "mode" in z.files else ""
        # The reference column is named for its unit; older records call it yr_um in every mode.
        ref = next((c for c in (reference_column(mode), "yr_um") if c in z.files), reference_column(mode))
        missing = {"index", ref, "u_v", "y_um", "y_tick", "flags", "stats_json", "config_json"} - set(z.files)
        if missing:
            raise InputError(f"{path}: not a piezolin record (missing {', '.join(sorted(missing))})")
        stats = json.loads(str(z["stats_json"]))
        cfg = json.loads(str(z["config_json"]))
        if not (isinstance(stats, dict) and isinstance(cfg, dict)):
            raise InputError(f"{path}: damaged record (its statistics or configuration is not a JSON object)")
        cols = {c: z[c] for c in ("index", "deadline_ns", "send_ns", "u_v", "y_um", "y_tick", "flags") if c in z.files}
        yr_col = z[ref]
        if k is not None and axis is not None:  # the axis's own columns
            cols = {c: of_axis(c, a, k) for c, a in cols.items()}
            yr_col = yr_col[:, k]
            cfg = axis_config(cfg, axis)
    n = cols["index"].size
    if n == 0 or any(c.size != n for c in (*cols.values(), yr_col)):
        raise InputError(f"{path}: the record holds no rows" if n == 0 else
                         f"{path}: damaged record (columns of different lengths)")
    index, flags, y_tick = cols["index"].astype(np.int64), cols["flags"], cols["y_tick"]
    if np.any(np.diff(index) != 1):
        raise InputError(f"{path}: damaged record (tick indices not consecutive)")
    # Records recovered by older versions lack the rate: the deadlines give it.
    rate = stats.get("rate_hz")
    if rate is None and "deadline_ns" in cols and n >= 2:
        rate = 1e9 / float(np.median(np.diff(cols["deadline_ns"].astype(np.int64)).astype(np.float64)))
    if not isinstance(rate, (int, float)) or not math.isfinite(rate) or rate <= 0:
        raise InputError(f"{path}: the record names no tick rate (stats rate_hz = {rate!r})")
    rate = float(rate)
    y_um = cols["y_um"]
    left = left_out(index, y_um, y_tick, flags)
    trust = usable(index, flags, y_tick)  # the rules' left-out readings flagged as unknown
    y_next = aligned_displacement(index, y_um, y_tick, flags=trust)
    measured = np.isfinite(aligned_displacement(index, y_um, y_tick, interpolate=False, flags=trust))
    y_sampled = sampled_readings(index, y_um, y_tick, flags, 1e9 / rate, cols.get("deadline_ns"), cols.get("send_ns"),
                                 after_output=bool(stats.get("sample_after_output", False)))
    keep = ((flags & RAMP) == 0) & np.isfinite(y_next) & np.isfinite(yr_col)
    first = int(np.argmax(keep)) if keep.any() else len(keep)
    keep[:first] = False
    # Keep one contiguous stretch of ticks (whole periods from the first reading on).
    stop = first + int(np.argmin(keep[first:])) if not keep[first:].all() else len(keep)
    sel = slice(first, stop)
    return Run(
        path=str(path), mode=mode, rate_hz=rate, index=index[sel],
        t_s=index[sel] / rate, yr=yr_col[sel].astype(np.float64), u_v=cols["u_v"][sel].astype(np.float64),
        y_um=y_next[sel], measured=measured[sel], y_sampled_um=y_sampled[sel], stats=stats, config=cfg,
        lateness_histogram=[tuple(b) for b in stats.get("lateness_histogram", [])],
        left_out=left,
    )


def voltage_and_readings(run: Run) -> tuple[FloatArray, FloatArray]:
    """``(u_v, y_um)`` for identification (``piezolin.identify``): the voltage the actuator had
    at every tick (for a skipped tick the voltage held: its reference was never sent), and the
    reading sampled at the tick's end (``Run.y_sampled_um``), NaN where there is none."""
    return run.u_v, run.y_sampled_um


def steady(run: Run, frequency_hz: float, settle_periods: float = 1.0) -> slice:
    """Whole periods after the first ``settle_periods``."""
    return slice(*_steady_bounds(run.path, len(run.yr), run.rate_hz, frequency_hz, settle_periods))


def _steady_bounds(path: str, samples: int, rate_hz: float, frequency_hz: float,
                   settle_periods: float) -> tuple[int, int]:
    """``steady``'s first and end sample of ``samples`` at ``rate_hz``."""
    _check_frequency(frequency_hz, rate_hz)
    per = rate_hz / frequency_hz
    start = int(round(settle_periods * per))
    whole = int((samples - start) // per)
    if whole < 1:
        raise InputError(
            f"{path}: {samples} usable samples at {rate_hz:g} Hz hold no whole steady period of "
            f"{frequency_hz:g} Hz after {settle_periods:g} settling period(s)"
        )
    return start, start + int(round(whole * per))


def fundamental(t_s: FloatArray, x: FloatArray, frequency_hz: float) -> complex:
    """The component of ``x`` at ``frequency_hz`` as a complex amplitude, by least squares on
    ``a·sin + b·cos + offset`` over the samples given (which need not be uniform): over whole
    periods of uniform samples it is the DFT's bin at that frequency."""
    (a, b, _), *_ = np.linalg.lstsq(_basis(t_s, frequency_hz), x, rcond=None)
    return complex(a, b)


def _basis(t_s: FloatArray, frequency_hz: float) -> FloatArray:
    """``fundamental``'s least-squares basis: ``sin``, ``cos`` and 1 at the times ``t_s``."""
    w = 2 * np.pi * frequency_hz * t_s
    return np.column_stack([np.sin(w), np.cos(w), np.ones_like(w)])


def _lag_deg_and_gain(r1: complex, y1: complex) -> tuple[float, float]:
    """Phase lag [°] and gain of the output's fundamental ``y1`` against the reference's ``r1``."""
    # A lag delays y: the reference's phase minus y's, in (-180°, 180°].
    lag = math.degrees(math.atan2((r1 / y1).imag, (r1 / y1).real)) if abs(y1) > 0 else math.nan
    return lag, abs(y1) / abs(r1) if abs(r1) > 0 else math.nan


def percent_of_range(error_um: float, range_um: float) -> float:
    """``error_um`` in % of ``range_um`` (a reference's peak-to-peak); nan if the range is 0."""
    return 100.0 * error_um / range_um if range_um > 0 else math.nan


def metrics(run: Run, frequency_hz: float, x: FloatArray | None = None) -> Metrics:
    """Tracking metrics of ``y`` against the reference (or against ``x``) over steady periods,
    from the readings alone: no interpolated sample enters any of them. Gain and phase lag come
    from the fundamental of the readings against that of the reference (``fundamental``), so
    gaps of left-out readings do not bias them."""
    s = steady(run, frequency_hz)
    ref = (run.yr if x is None else x)[s]
    y = run.y_um[s]
    t = run.t_s[s]
    m = run.measured[s]
    if np.count_nonzero(m) < 3:
        raise InputError(f"{run.path}: {np.count_nonzero(m)} usable readings over the steady periods; a loop needs 3")
    rms, mx, _ = tracking_error(ref[m], y[m])
    worst = int(np.argmax(np.abs(y[m] - ref[m])))
    lag, gain = _lag_deg_and_gain(fundamental(t, ref, frequency_hz), fundamental(t[m], y[m], frequency_hz))
    return Metrics(
        hysteresis_percent=hysteresis_percent(ref[m], y[m]),
        phase_lag_deg=lag,
        gain=gain,
        rmse_um=rms,
        max_error_um=mx,
        max_error_percent_pp=percent_of_range(mx, float(np.ptp(ref[m]))),
        max_error_tick=int(run.index[s][m][worst]),
        readings=int(np.count_nonzero(m)),
    )


# -- a record of any length, read in chunks ---------------------------------------------------

#: Rows ``summarize`` reads at a time.
CHUNK_ROWS = 1 << 17
#: The figures draw every tick of a steady span up to this long [ticks]; a longer one as
#: min/max envelopes over ``ENVELOPE_BINS`` bins, and its loop from the last whole periods
#: that fit in this many ticks (thinned when one period is longer).
DETAIL_TICKS = 100_000
ENVELOPE_BINS = 2000


@dataclass
class Trace:
    """The tracking figure's data over a steady span: every tick (``envelope`` False: ``t_s``
    the ticks' times, ``y_um`` and ``error_um`` NaN where no reading answers), or per bin of
    ticks the least and largest value (``envelope`` True: ``t_s`` the bins' middles, each
    series of shape ``(2, bins)``, NaN for a bin without a reading); and the largest error."""

    t_s: FloatArray
    yr: FloatArray
    y_um: FloatArray
    error_um: FloatArray
    envelope: bool
    #: The largest error's time [s], value y − yr [µm] and tick index.
    max_error: tuple[float, float, int]

    @classmethod
    def of_run(cls, run: Run, frequency_hz: float) -> Trace:
        """Every tick of a loaded run's steady periods."""
        s = steady(run, frequency_hz)
        m = run.measured[s]
        y = np.where(m, run.y_um[s], np.nan)
        e = y - run.yr[s]
        worst = int(np.nanargmax(np.abs(e))) if m.any() else 0
        return cls(t_s=run.t_s[s], yr=run.yr[s], y_um=y, error_um=e, envelope=False,
                   max_error=(float(run.t_s[s][worst]), float(e[worst]), int(run.index[s][worst])))


@dataclass
class Summary:
    """A record's metrics and what its figures draw (``summarize``)."""

    path: str
    mode: str
    rate_hz: float
    frequency_hz: float
    stats: dict[str, Any]
    config: dict[str, Any]
    lateness_histogram: list[tuple[int, int]]
    #: Readings of the whole record left out of the metrics, by reason (module docs).
    left_out: dict[str, int]
    metrics: Metrics
    #: The steady span the metrics cover: its first tick's time and its end [s].
    steady_s: tuple[float, float]
    #: The loop figure's readings (reference, displacement): those of every steady period, or of
    #: the last whole periods of a long span (``DETAIL_TICKS``).
    loop: tuple[FloatArray, FloatArray]
    tracking: Trace


def summarize(path: str | Path, frequency_hz: float | None = None, window_s: tuple[float, float] | None = None,
              chunk_rows: int = CHUNK_ROWS, axis: str | None = None) -> Summary:
    """``metrics(load_run(path), frequency_hz)`` without loading the record: the record is
    read in place (``piezolin.record.open_record``), ``chunk_rows`` rows at a time, in five
    passes (the skipped ticks; the readings' rules; the run's ticks; sums and the input's
    range; the loop width), in memory that does not grow with it. The numbers are
    ``metrics``' own, the readings placed by the same rules (``piezolin.readings``), the loop
    width by the same operations (``LoopWidth``); RMSE, gain and phase are sums over chunks,
    equal to rounding. ``frequency_hz`` defaults to the record's reference's; with
    ``window_s = (start, end)`` [s] the metrics and figures cover the whole steady periods in
    that part of the run, every tick of them when it is short (``DETAIL_TICKS``).
    ``axis``: of a record of several axes (``record_axes``), the one named so (its reference's
    frequency the default). ``InputError`` or ``RecordError`` (both ``ValueError``) name the
    file and the problem."""
    with open_record(path) as rec:
        if rec.axes is not None:
            if axis not in rec.axes:
                raise InputError(f"{path}: a record of the axes {', '.join(rec.axes)}: name one "
                                 f"(axis = {axis!r} is not)")
            return _summarize(rec.axis(axis), frequency_hz, window_s, chunk_rows)
        if axis is not None:
            raise InputError(f"{path}: a record of one axis, without names: axis = {axis!r} is not one")
        return _summarize(rec, frequency_hz, window_s, chunk_rows)


def record_axes(path: str | Path) -> list[str] | None:
    """The axes' names of the record at ``path``, None for one of a single axis without them."""
    with open_record(path) as rec:
        return rec.axes


def _summarize(rec: RecordLike, frequency_hz: float | None, window_s: tuple[float, float] | None,
               chunk_rows: int) -> Summary:
    path, n = str(rec.path), rec.rows
    if n == 0:
        raise InputError(f"{path}: the record holds no rows")
    index0 = int(rec.read("index", 0, 1)[0])
    rate = _rate_hz(rec, chunk_rows)
    f = frequency_hz or _reference_frequency(rec.config)
    if not f:
        raise InputError(f"{path}: the record's reference has no freq_hz: pass --frequency")
    _check_frequency(f, rate)
    # Pass 1: the skipped ticks. Pass 2: every reading through the rules.
    schedule = Schedule.of_flags(index0, n, ((first, c["flags"]) for first, c in
                                             rec.chunks(["flags"], chunk_rows=chunk_rows)))
    readings = RecordReadings(schedule)
    for first, c in rec.chunks(["index", "y_um", "y_tick", "flags"], chunk_rows=chunk_rows):
        wrong = np.flatnonzero(c["index"].astype(np.int64) != index0 + first + np.arange(c["index"].size))
        if wrong.size:
            row = first + int(wrong[0])
            raise InputError(f"{path}: damaged record (tick indices not consecutive at row {row} of {n}); "
                             f"the {row} rows before it are readable")
        readings.scan(first, c["y_um"], c["y_tick"], c["flags"])
    # Pass 3: load_run's ticks. Then the steady span.
    first, stop = _run_ticks(rec, readings, chunk_rows)
    s0, s1 = _steady_ticks(path, index0, n, rate, f, first, stop, window_s)
    # Pass 4: the sums, the input's range and the figures' data.
    fund_r, fund_y = _Fundamental(), _Fundamental()
    views = _Views(s0, s1, index0, rate, f)
    count, sq, worst, worst_at, worst_e = 0, 0.0, -1.0, s0, math.nan
    x_min, x_max = math.inf, -math.inf
    for a, yr, y in _placed(rec, readings, s0, s1, chunk_rows):
        m = np.isfinite(y)
        t = (index0 + np.arange(a, a + yr.size)) / rate
        basis = _basis(t, f)
        fund_r.add(basis, yr)
        fund_y.add(basis[m], y[m])
        views.add(a, t, yr, y)
        e = y[m] - yr[m]
        if e.size:
            count += e.size
            sq += float(np.dot(e, e))
            j = int(np.argmax(np.abs(e)))
            if abs(e[j]) > worst:
                worst, worst_at, worst_e = float(abs(e[j])), a + int(np.flatnonzero(m)[j]), float(e[j])
            x_min, x_max = min(x_min, float(yr[m].min())), max(x_max, float(yr[m].max()))
    if count < 3:
        raise InputError(f"{path}: {count} usable readings over the steady periods; a loop needs 3")
    # Pass 5: the loop width.
    width = LoopWidth(x_min, x_max)
    for _, yr, y in _placed(rec, readings, s0, s1, chunk_rows):
        m = np.isfinite(y)
        width.add(yr[m], y[m])
    lag, gain = _lag_deg_and_gain(fund_r.amplitude(), fund_y.amplitude())
    result = Metrics(hysteresis_percent=width.hysteresis_percent(), phase_lag_deg=lag, gain=gain,
                     rmse_um=math.sqrt(sq / count), max_error_um=worst,
                     max_error_percent_pp=percent_of_range(worst, x_max - x_min), max_error_tick=index0 + worst_at,
                     readings=count)
    return Summary(
        path=path, mode=rec.mode, rate_hz=rate, frequency_hz=f, stats=rec.stats, config=rec.config,
        lateness_histogram=[tuple(b) for b in rec.stats.get("lateness_histogram", [])],
        left_out=dict(readings.left_out), metrics=result, steady_s=((index0 + s0) / rate, (index0 + s1) / rate),
        loop=views.loop(), tracking=views.trace(((index0 + worst_at) / rate, worst_e, index0 + worst_at)),
    )


def _summaries(path: str | Path, frequency_hz: float | None, window_s: tuple[float, float] | None,
               chunk_rows: int) -> dict[str, Summary]:
    """The record's summary under its file's stem, or each axis's under ``STEM.AXIS``; without
    ``frequency_hz``, the axes a ``[scan]`` drives are left to its grid (``scan_grid``): a scan
    has no one frequency."""
    stem = Path(path).stem
    axes = record_axes(path)
    if axes is None:
        return {stem: summarize(path, frequency_hz, window_s, chunk_rows)}
    with open_record(path) as rec:
        scanned = 2 if rec.config.get("scan") and frequency_hz is None else 0
    return {f"{stem}.{a}": summarize(path, frequency_hz, window_s, chunk_rows, axis=a) for a in axes[scanned:]}


def _reference_frequency(config: dict[str, Any]) -> float | None:
    f = config.get("reference", {}).get("freq_hz")
    return float(f) if f else None


def _check_frequency(frequency_hz: float, rate_hz: float) -> None:
    if not (math.isfinite(frequency_hz) and 0 < frequency_hz <= rate_hz / 2):
        raise InputError(f"frequency must be a number in (0, {rate_hz / 2:g}] Hz (half the record's tick rate), "
                         f"got {frequency_hz}")


def _rate_hz(rec: RecordLike, chunk_rows: int) -> float:
    """The record's tick rate: its statistics', or (records recovered by older versions) the
    median period of its deadlines, as ``load_run`` finds them."""
    rate = rec.stats.get("rate_hz")
    if rate is None and "deadline_ns" in rec.columns and rec.rows >= 2:
        counts: dict[int, int] = {}
        last: int | None = None
        for _, c in rec.chunks(["deadline_ns"], chunk_rows=chunk_rows):
            d = c["deadline_ns"].astype(np.int64)
            diffs = np.diff(d) if last is None else np.diff(d, prepend=last)
            last = int(d[-1])
            for v, k in zip(*np.unique(diffs, return_counts=True)):
                counts[int(v)] = counts.get(int(v), 0) + int(k)
        rate = 1e9 / _median_of_counts(counts)
    if not isinstance(rate, (int, float)) or not math.isfinite(rate) or rate <= 0:
        raise InputError(f"{rec.path}: the record names no tick rate (stats rate_hz = {rate!r})")
    return float(rate)


def _median_of_counts(counts: dict[int, int]) -> float:
    """``np.median`` of the integers counted in ``counts`` (value: how many)."""
    values = sorted(counts)
    total = sum(counts.values())
    middle = [(total - 1) // 2, total // 2]
    out, seen = [], 0
    for v in values:
        seen += counts[v]
        while middle and middle[0] < seen:
            out.append(float(v))
            middle.pop(0)
    return float(np.mean(out))


def _run_ticks(rec: RecordLike, readings: RecordReadings, chunk_rows: int) -> tuple[int, int]:
    """``load_run``'s ticks, as positions ``(first, stop)``: from the first that followed the
    reference (not the ramp, a finite reference) with a reading at or around it, up to the
    first after it that did not. The whole columns are read (their CRC-32 checked)."""
    n, ref = rec.rows, rec.reference_column
    lo, hi = readings.first_placed, readings.last_placed
    first: int | None = None
    stop: int | None = None
    for start, c in rec.chunks(["flags", ref], chunk_rows=chunk_rows):
        if stop is not None or lo is None or hi is None:
            continue
        p = start + np.arange(c["flags"].size)
        keep = ((c["flags"] & RAMP) == 0) & np.isfinite(c[ref]) & (p >= lo) & (p <= hi)
        if first is None:
            if not keep.any():
                continue
            first = start + int(np.argmax(keep))
        rest_from = max(first, start)
        rest = keep[rest_from - start:]
        if not rest.all():
            stop = rest_from + int(np.argmin(rest))
    if first is None:
        return n, n
    return first, n if stop is None else stop


def _steady_ticks(path: str, index0: int, n: int, rate: float, f: float, first: int, stop: int,
                  window_s: tuple[float, float] | None) -> tuple[int, int]:
    """The positions of the steady ticks the metrics use: ``steady``'s, or those of the whole
    periods inside ``window_s`` after the run's first period."""
    if window_s is None:
        a, b = _steady_bounds(path, stop - first, rate, f, 1.0)
        return first + a, first + b
    t0, t1 = window_s
    record_s = (index0 / rate, (index0 + n) / rate)
    if not (math.isfinite(t0) and math.isfinite(t1) and t0 < t1):
        raise InputError(f"the window must be START:END in s with START < END, got {t0:g}:{t1:g}")
    if not record_s[0] <= t0 < t1 <= record_s[1]:
        raise InputError(f"{path}: the window {t0:g}:{t1:g} s is outside the record, which spans "
                         f"{record_s[0]:g}:{record_s[1]:g} s")
    per = rate / f
    settled = first + int(round(per))
    a = max(settled, math.ceil(t0 * rate) - index0)
    b = min(stop, math.ceil(t1 * rate) - index0)
    whole = int((b - a) // per) if b > a else 0
    if whole < 1:
        raise InputError(f"{path}: the window {t0:g}:{t1:g} s holds no whole steady period of {f:g} Hz (the "
                         f"run's steady ticks span {(index0 + settled) / rate:g}:{(index0 + stop) / rate:g} s)")
    return a, a + int(round(whole * per))


def _placed(rec: RecordLike, readings: RecordReadings, start: int, stop: int,
            chunk_rows: int) -> Iterator[tuple[int, FloatArray, FloatArray]]:
    """The ticks at positions ``start`` to ``stop``, a chunk at a time: ``(first position,
    reference, the reading answering each tick or NaN)``."""
    for a in range(start, stop, chunk_rows):
        b = min(a + chunk_rows, stop)
        r0, r1 = readings.rows_for(a, b)
        y = readings.placed(a, b, r0, rec.read("y_um", r0, r1), rec.read("y_tick", r0, r1), rec.read("flags", r0, r1))
        yield a, rec.read(rec.reference_column, a, b).astype(np.float64), y


class _Fundamental:
    """``fundamental`` over samples given in chunks: its least squares' normal equations, summed."""

    def __init__(self) -> None:
        self.ata = np.zeros((3, 3))
        self.atx = np.zeros(3)

    def add(self, basis: FloatArray, x: FloatArray) -> None:
        self.ata += basis.T @ basis
        self.atx += basis.T @ x

    def amplitude(self) -> complex:
        (a, b, _), *_ = np.linalg.lstsq(self.ata, self.atx, rcond=None)
        return complex(a, b)


class _Views:
    """What the figures draw of the steady ticks at positions ``s0`` to ``s1``, gathered
    chunk by chunk (``Summary.loop``, ``Summary.tracking``)."""

    def __init__(self, s0: int, s1: int, index0: int, rate_hz: float, frequency_hz: float) -> None:
        self.s0, self.s1 = s0, s1
        self.detail = s1 - s0 <= DETAIL_TICKS
        per = rate_hz / frequency_hz
        self.loop_start = s0 if self.detail else max(s0, s1 - int(round(max(1, DETAIL_TICKS // per) * per)))
        self.loop_stride = max(1, math.ceil((s1 - self.loop_start) / DETAIL_TICKS))
        self._loop: list[tuple[FloatArray, FloatArray]] = []
        if self.detail:
            self._series = np.full((4, s1 - s0), np.nan)  # t, yr, y, y − yr
        else:
            self.edges = s0 + (np.arange(ENVELOPE_BINS + 1) * (s1 - s0)) // ENVELOPE_BINS
            self.t_mid = (index0 + (self.edges[:-1] + self.edges[1:]) / 2) / rate_hz
            self.lo = np.full((3, ENVELOPE_BINS), np.inf)
            self.hi = np.full((3, ENVELOPE_BINS), -np.inf)

    def add(self, a: int, t: FloatArray, yr: FloatArray, y: FloatArray) -> None:
        """The ticks from position ``a``: their times, reference and readings (NaN: none)."""
        if self.detail:
            self._series[:, a - self.s0:a - self.s0 + t.size] = (t, yr, y, y - yr)
        else:
            series = np.vstack([yr, y, y - yr])
            bins = np.searchsorted(self.edges, a + np.arange(t.size), "right") - 1
            starts = np.flatnonzero(np.r_[True, bins[1:] != bins[:-1]])
            here = bins[starts]
            self.lo[:, here] = np.fmin(self.lo[:, here], np.fmin.reduceat(series, starts, axis=1))
            self.hi[:, here] = np.fmax(self.hi[:, here], np.fmax.reduceat(series, starts, axis=1))
        pos = a + np.arange(t.size)
        take = (pos >= self.loop_start) & ((pos - self.loop_start) % self.loop_stride == 0) & np.isfinite(y)
        if take.any():
            self._loop.append((yr[take], y[take]))

    def loop(self) -> tuple[FloatArray, FloatArray]:
        if not self._loop:
            return np.zeros(0), np.zeros(0)
        return np.concatenate([x for x, _ in self._loop]), np.concatenate([y for _, y in self._loop])

    def trace(self, max_error: tuple[float, float, int]) -> Trace:
        if self.detail:
            t, yr, y, e = self._series
            return Trace(t_s=t, yr=yr, y_um=y, error_um=e, envelope=False, max_error=max_error)
        lo = np.where(np.isfinite(self.lo), self.lo, np.nan)
        hi = np.where(np.isfinite(self.hi), self.hi, np.nan)
        return Trace(t_s=self.t_mid, yr=np.stack([lo[0], hi[0]]), y_um=np.stack([lo[1], hi[1]]),
                     error_um=np.stack([lo[2], hi[2]]), envelope=True, max_error=max_error)


def daemon_summary(run: Run | Summary) -> dict[str, Any]:
    """What the daemon said about the run (None where a recovered record does not know), and
    the readings of the whole record the metrics leave out, by reason."""
    s = run.stats
    return {"rate_hz": run.rate_hz, "ticks": s.get("ticks"), "missed_ticks": s.get("missed_ticks"),
            "lateness_p99_us": s.get("lateness_p99_us"), "readings_left_out": dict(run.left_out)}


def pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_loops(path: Path, runs: Mapping[str, Run], frequency_hz: float) -> Path:
    """Reference-to-displacement loops (the paper's Fig. 5a) over the runs' steady periods."""
    loops = {}
    for name, run in runs.items():
        s = steady(run, frequency_hz)
        m = run.measured[s]  # the readings the metrics use, nothing interpolated
        loops[name] = (run.yr[s][m], run.y_um[s][m])
    return plot_loop_readings(path, loops, frequency_hz, compensated_runs(runs))


def compensated_runs(runs: Mapping[str, Run | Summary]) -> list[str]:
    """The runs in compensated mode (all of them when none is)."""
    return [n for n, r in runs.items() if r.mode == Mode.COMPENSATED.value] or list(runs)


def plot_loop_readings(path: Path, loops: Mapping[str, tuple[FloatArray, FloatArray]], frequency_hz: float,
                       residual: list[str] | None = None) -> Path:
    """Reference-to-displacement loops from ``(yr, y)`` readings per run, and beside them the
    residual ``y − yr`` against ``yr`` of the runs named in ``residual`` (default: all): where
    the compensated runs differ, at a scale the loops cannot show."""
    plt = pyplot()
    fig, (ax, ax_r) = plt.subplots(1, 2, figsize=(12, 5.5), constrained_layout=True)
    shown = list(loops) if residual is None else residual
    lo = hi = 0.0
    for i, (name, (yr, y)) in enumerate(loops.items()):
        ax.plot(yr, y, lw=1.2, label=name, color=f"C{i}")
        if name in shown:  # an uncompensated residual would dwarf the compensated ones
            ax_r.plot(yr, y - yr, lw=0.8, label=name, color=f"C{i}")
        if yr.size:
            lo, hi = min(lo, float(yr.min())), max(hi, float(yr.max()))
    ax.plot([lo, hi], [lo, hi], "k:", lw=1, label="ideal y = yr")
    ax.set(xlabel="reference yr [µm]", ylabel="measured displacement y [µm]",
           title=f"Tracking loops at {frequency_hz:g} Hz")
    ax_r.axhline(0.0, color="k", lw=0.8, ls=":")
    ax_r.set(xlabel="reference yr [µm]", ylabel="residual y − yr [µm]", title="Residual against the reference")
    for a in (ax, ax_r):
        a.grid(True, alpha=0.3)
        a.legend(loc="upper left")
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_tracking(path: Path, runs: Mapping[str, Run], frequency_hz: float) -> Path:
    """Displacement and tracking error over the loaded runs' steady periods (the paper's Fig. 5b)."""
    return plot_traces(path, {name: Trace.of_run(run, frequency_hz) for name, run in runs.items()})


def plot_traces(path: Path, traces: Mapping[str, Trace]) -> Path:
    """Displacement and tracking error over time: every reading of a short steady span,
    min/max envelopes of a long one."""
    plt = pyplot()
    fig, (ax_y, ax_e) = plt.subplots(2, 1, figsize=(9, 6), sharex=True, constrained_layout=True)
    first = next(iter(traces.values()))
    ax_y.plot(first.t_s, first.yr.T, "k:", lw=1)
    ax_y.lines[-1].set_label("reference yr")
    for name, tr in traces.items():
        if tr.envelope:
            band = ax_y.fill_between(tr.t_s, tr.y_um[0], tr.y_um[1], step="mid", alpha=0.5, label=name)
            ax_e.fill_between(tr.t_s, tr.error_um[0], tr.error_um[1], step="mid", alpha=0.5, label=name,
                              color=band.get_facecolor())
        else:
            m = np.isfinite(tr.y_um)  # the readings the metrics use, nothing interpolated
            ax_y.plot(tr.t_s[m], tr.y_um[m], lw=1, label=name)
            ax_e.plot(tr.t_s[m], tr.error_um[m], lw=1, label=name)
        t_worst, e_worst, tick = tr.max_error
        ax_e.annotate(f"max {abs(e_worst):.3g} µm, tick {tick}", (t_worst, e_worst), fontsize=8)
    envelope = any(tr.envelope for tr in traces.values())
    ax_y.set(ylabel="displacement [µm]",
             title="Tracking over steady periods" + (f" (min/max over {ENVELOPE_BINS} bins)" if envelope else ""))
    ax_e.set(xlabel="time [s]", ylabel="error y − yr [µm]")
    for ax in (ax_y, ax_e):
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right")
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_lateness(path: Path, runs: Mapping[str, Run | Summary]) -> Path:
    """Tick-lateness histograms."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4), constrained_layout=True)
    for name, run in runs.items():
        h = np.array(run.lateness_histogram, dtype=np.float64).reshape(-1, 2)
        if h.size:
            ax.step(h[:, 0] / 1000.0 + 0.5, h[:, 1], where="mid", label=f"{name} (p99 {run.stats.get('lateness_p99_us', math.nan):.0f} µs)")
    ax.set(xscale="log", yscale="log", xlabel="tick lateness (now − deadline) [µs]", ylabel="ticks",
           title="Daemon tick lateness")
    ax.grid(True, alpha=0.3, which="both")
    if ax.get_legend_handles_labels()[0]:
        ax.legend()
    else:  # a recovered record: the daemon could not write its statistics
        ax.text(0.5, 0.5, "no lateness histogram in the record", ha="center", transform=ax.transAxes)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_grids(path: Path, raster: scan.Scan, landed: dict[str, scan.GridError]) -> Path:
    """One panel per run: the commanded pixels (grey) and where they landed (the error
    magnified so that the run's largest is two pixel pitches, the factor in the title)."""
    plt = pyplot()
    _, _, x, y = raster.pixels_um()
    pitch = raster.range_um[0] / (int(raster.pixel.max()) + 1)
    fig, axes = plt.subplots(1, len(landed), figsize=(4.2 * len(landed), 4.6), constrained_layout=True)
    for ax, (name, err) in zip(np.atleast_1d(axes), landed.items()):
        largest = float(np.nanmax(np.hypot(err.dx_um, err.dy_um)))
        gain = 2 * pitch / largest if largest > 0 else 1.0
        ax.plot(x, y, ".", color="0.75", ms=2)
        ax.plot(x + gain * err.dx_um, y + gain * err.dy_um, ".", color="C3", ms=2)
        ax.set_title(f"{name}\nlargest {err.max_percent:.2f} %, RMS {err.rms_percent:.2f} % (errors ×{gain:.3g})",
                     fontsize=9)
        ax.set_aspect("equal")
        ax.set_xlabel("x [µm]")
    np.atleast_1d(axes)[0].set_ylabel("y [µm]")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def axis_readings(rec: Record) -> tuple[FloatArray, int]:
    """Each tick's reading of each axis of a record of several (ticks × axes [µm], NaN where
    none is trusted: the rules of ``piezolin.readings``, at the tick each answers) and the
    references' lead [ticks]: reference sample ``k`` is tick ``k + lead``."""
    index = np.asarray(rec["index"]).astype(np.int64)
    cols = []
    for k in range(len(rec.axes or [])):
        flags, y_tick = np.asarray(rec["flags"][:, k]), np.asarray(rec["y_tick"][:, k])
        cols.append(aligned_displacement(index, np.asarray(rec["y_um"][:, k]), y_tick, interpolate=False,
                                         flags=usable(index, flags, y_tick)))
    return np.column_stack(cols), int(rec.stats.get("reference_lead_ticks", 0))


def scan_grid(path: str | Path) -> tuple[scan.Scan, scan.GridError] | None:
    """Where the pixels of the record's ``[scan]`` landed (its first two axes' readings against
    the scan, regenerated from the record's configuration at its rate), or None for a record
    without a scan."""
    with open_record(path) as rec:
        table = rec.config.get("scan")
        if not table or rec.axes is None or len(rec.axes) < 2:
            return None
        pattern = scan.from_table(table, float(rec.config.get("daemon", {}).get("rate_hz", 1000.0)))
        y, lead = axis_readings(rec)
    xy = np.full((pattern.samples, 2), np.nan)
    got = y[lead:lead + pattern.samples, :2]
    xy[:got.shape[0]] = got
    return pattern, scan.grid_error(pattern, xy[:, 0], xy[:, 1])


def report(record: str | Path, out_dir: str | Path, vs: str | Path | None = None,
           frequency_hz: float | None = None, window_s: tuple[float, float] | None = None,
           chunk_rows: int = CHUNK_ROWS) -> dict[str, Any]:
    """Metrics and figures of a recorded run (and of another to compare with), each record
    read in chunks (``summarize``), in memory that does not grow with it; ``window_s``
    ``(start, end)`` [s]: of the steady periods in that part of the runs. A record of several
    axes is reported axis by axis, each under ``STEM.AXIS``, at its own reference's frequency
    unless ``frequency_hz``. A record of a ``[scan]`` also gets ``STEM.grid``, where its pixels
    landed (``scan_grid``: largest and RMS distance in % of the range), and ``grid.png``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    runs = _summaries(record, frequency_hz, window_s, chunk_rows)
    f = next(iter(runs.values())).frequency_hz if runs else frequency_hz
    if vs is not None:
        # Records of one axis compare at one frequency; several axes, each at its own.
        runs.update(_summaries(vs, frequency_hz if record_axes(record) else frequency_hz or f, window_s, chunk_rows))
    result: dict[str, Any] = {"frequency_hz": f}
    if window_s is not None:
        result["window_s"] = list(window_s)
    for name, run in runs.items():
        result[name] = {**asdict(run.metrics), "steady_s": list(run.steady_s), "daemon": daemon_summary(run),
                        "mode": run.mode}
    grids = {Path(p).stem: g for p in (record, vs) if p is not None and (g := scan_grid(p)) is not None}
    for name, (_, err) in grids.items():
        result[f"{name}.grid"] = {"max_percent": err.max_percent, "rms_percent": err.rms_percent}
    if grids:
        plot_grids(out / "grid.png", next(iter(grids.values()))[0], {name: err for name, (_, err) in grids.items()})
    if runs:
        plot_loop_readings(out / "loops.png", {name: run.loop for name, run in runs.items()}, f or 0.0,
                           compensated_runs(runs))
        plot_traces(out / "tracking.png", {name: run.tracking for name, run in runs.items()})
        plot_lateness(out / "lateness.png", runs)
    (out / "report.json").write_text(json.dumps(result, indent=2) + "\n")
    return result
