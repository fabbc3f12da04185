"""Metrics and figures of recorded runs: ``piezolin report RECORD.npz [--vs OTHER.npz]``.

``load_run`` puts each recorded reading beside the tick whose voltage it answers
(``piezolin.readings``; interpolating the few ticks whose reading was superseded before the
tick closed) and keeps the ticks that followed the reference: not the start-up before the
first reading, nor the safe-stop ramp.

Readings that do not measure the compensator are left out of the metrics, and counted
(``Run.left_out``), by the rules of ``piezolin.readings``: those the daemon flagged (their tick
cannot be known, or the sensor's out-of-range value) and those answering a tick sent off the
schedule. On a loaded machine the last set the loop width alone (a max over readings).
"""

from __future__ import annotations

import json
import math
import zipfile
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from piezolin._native import InputError, Mode, hysteresis_percent, tracking_error
from piezolin.readings import aligned_displacement, left_out, usable
from piezolin.record import RAMP, reference_column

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
    stats: dict[str, Any]
    config: dict[str, Any]
    lateness_histogram: list[tuple[int, int]]
    #: Readings of the whole record left out of the metrics, by reason (module docs).
    left_out: dict[str, int] = field(default_factory=dict)

    @property
    def frequency_hz(self) -> float | None:
        f = self.config.get("reference", {}).get("freq_hz")
        return float(f) if f else None


@dataclass
class Metrics:
    hysteresis_percent: float
    phase_lag_deg: float
    gain: float
    rmse_um: float
    max_error_um: float
    #: The tick where the error is largest (its index in the record).
    max_error_tick: int
    #: Readings over the steady periods the metrics use (the rest of the ticks interpolated).
    readings: int


#: Errors numpy and zipfile raise on a damaged ``.npz``.
_DAMAGED = (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error)


def load_run(path: str | Path) -> Run:
    """The record at ``path``; ``InputError`` naming the file and what is wrong with it."""
    path = Path(path)
    try:
        return _load_run(path)
    except InputError:
        raise
    except _DAMAGED as e:
        raise InputError(f"{path}: not a readable piezolin record ({type(e).__name__}: {e})") from e


def _load_run(path: Path) -> Run:
    try:
        z = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as e:
        raise InputError(f"{path}: not a piezolin record: {e}") from e
    if not isinstance(z, np.lib.npyio.NpzFile):
        raise InputError(f"{path}: not a piezolin record (a single array, not an .npz archive)")
    with z:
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
        cols = {c: z[c] for c in ("index", "deadline_ns", "u_v", "y_um", "y_tick", "flags") if c in z.files}
        yr_col = z[ref]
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
        rate = 1e9 / float(np.median(np.diff(cols["deadline_ns"].astype(np.int64))))
    if not isinstance(rate, (int, float)) or not math.isfinite(rate) or rate <= 0:
        raise InputError(f"{path}: the record names no tick rate (stats rate_hz = {rate!r})")
    rate = float(rate)
    y_um = cols["y_um"]
    left = left_out(index, y_um, y_tick, flags)
    trust = usable(index, flags, y_tick)  # the rules' left-out readings flagged as unknown
    y_next = aligned_displacement(index, y_um, y_tick, flags=trust)
    measured = np.isfinite(aligned_displacement(index, y_um, y_tick, interpolate=False, flags=trust))
    keep = ((flags & RAMP) == 0) & np.isfinite(y_next) & np.isfinite(yr_col)
    first = int(np.argmax(keep)) if keep.any() else len(keep)
    keep[:first] = False
    # Keep one contiguous stretch of ticks (whole periods from the first reading on).
    stop = first + int(np.argmin(keep[first:])) if not keep[first:].all() else len(keep)
    sel = slice(first, stop)
    return Run(
        path=str(path), mode=mode, rate_hz=rate, index=index[sel],
        t_s=index[sel] / rate, yr=yr_col[sel].astype(np.float64), u_v=cols["u_v"][sel].astype(np.float64),
        y_um=y_next[sel], measured=measured[sel], stats=stats, config=cfg,
        lateness_histogram=[tuple(b) for b in stats.get("lateness_histogram", [])],
        left_out=left,
    )


def voltage_and_readings(run: Run) -> tuple[FloatArray, FloatArray]:
    """``(u_v, y_um)`` for identification (``piezolin.identify``): the voltage the actuator had
    at every tick (for a skipped tick the voltage held: its reference was never sent), and the
    usable reading answering it, NaN where there is none (nothing interpolated)."""
    return run.u_v, np.where(run.measured, run.y_um, np.nan)


def steady(run: Run, frequency_hz: float, settle_periods: float = 1.0) -> slice:
    """Whole periods after the first ``settle_periods``."""
    if not (math.isfinite(frequency_hz) and 0 < frequency_hz <= run.rate_hz / 2):
        raise InputError(f"frequency must be a number in (0, {run.rate_hz / 2:g}] Hz (half the record's tick rate), "
                         f"got {frequency_hz}")
    per = run.rate_hz / frequency_hz
    start = int(round(settle_periods * per))
    whole = int((len(run.yr) - start) // per)
    if whole < 1:
        raise InputError(
            f"{run.path}: {len(run.yr)} usable samples at {run.rate_hz:g} Hz hold no whole steady period of "
            f"{frequency_hz:g} Hz after {settle_periods:g} settling period(s)"
        )
    return slice(start, start + int(round(whole * per)))


def fundamental(t_s: FloatArray, x: FloatArray, frequency_hz: float) -> complex:
    """The component of ``x`` at ``frequency_hz`` as a complex amplitude, by least squares on
    ``a·sin + b·cos + offset`` over the samples given (which need not be uniform): over whole
    periods of uniform samples it is the DFT's bin at that frequency."""
    w = 2 * np.pi * frequency_hz * t_s
    basis = np.column_stack([np.sin(w), np.cos(w), np.ones_like(w)])
    (a, b, _), *_ = np.linalg.lstsq(basis, x, rcond=None)
    return complex(a, b)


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
    r1, y1 = fundamental(t, ref, frequency_hz), fundamental(t[m], y[m], frequency_hz)
    # A lag delays y: the reference's phase minus y's, in (-180°, 180°].
    lag = math.degrees(math.atan2((r1 / y1).imag, (r1 / y1).real)) if abs(y1) > 0 else math.nan
    return Metrics(
        hysteresis_percent=hysteresis_percent(ref[m], y[m]),
        phase_lag_deg=lag,
        gain=abs(y1) / abs(r1) if abs(r1) > 0 else math.nan,
        rmse_um=rms,
        max_error_um=mx,
        max_error_tick=int(run.index[s][m][worst]),
        readings=int(np.count_nonzero(m)),
    )


def daemon_summary(run: Run) -> dict[str, Any]:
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


def plot_loops(path: Path, runs: dict[str, Run], frequency_hz: float) -> Path:
    """Reference-to-displacement loops (the paper's Fig. 5a), and beside them the residual
    ``y − yr`` against ``yr`` of the compensated runs: where they differ, at a scale the loops
    cannot show."""
    plt = pyplot()
    fig, (ax, ax_r) = plt.subplots(1, 2, figsize=(12, 5.5), constrained_layout=True)
    compensated = [n for n, r in runs.items() if r.mode == Mode.COMPENSATED.value] or list(runs)
    lo = hi = 0.0
    for i, (name, run) in enumerate(runs.items()):
        s = steady(run, frequency_hz)
        m = run.measured[s]  # the readings the metrics use, nothing interpolated
        yr, y = run.yr[s][m], run.y_um[s][m]
        ax.plot(yr, y, lw=1.2, label=name, color=f"C{i}")
        if name in compensated:  # the uncompensated residual would dwarf theirs
            ax_r.plot(yr, y - yr, lw=0.8, label=name, color=f"C{i}")
        lo, hi = min(lo, run.yr[s].min()), max(hi, run.yr[s].max())
    ax.plot([lo, hi], [lo, hi], "k:", lw=1, label="ideal y = yr")
    ax.set(xlabel="reference yr [µm]", ylabel="measured displacement y [µm]",
           title=f"Tracking loops at {frequency_hz:g} Hz")
    ax_r.axhline(0.0, color="k", lw=0.8, ls=":")
    ax_r.set(xlabel="reference yr [µm]", ylabel="residual y − yr [µm]",
             title="Residual against the reference (compensated runs)")
    for a in (ax, ax_r):
        a.grid(True, alpha=0.3)
        a.legend(loc="upper left")
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_tracking(path: Path, runs: dict[str, Run], frequency_hz: float) -> Path:
    """Displacement and tracking error over time (the paper's Fig. 5b)."""
    plt = pyplot()
    fig, (ax_y, ax_e) = plt.subplots(2, 1, figsize=(9, 6), sharex=True, constrained_layout=True)
    first = next(iter(runs.values()))
    s0 = steady(first, frequency_hz)
    ax_y.plot(first.t_s[s0], first.yr[s0], "k:", lw=1, label="reference yr")
    for name, run in runs.items():
        s = steady(run, frequency_hz)
        m = run.measured[s]  # the readings the metrics use, nothing interpolated
        t, y, e = run.t_s[s][m], run.y_um[s][m], (run.y_um[s] - run.yr[s])[m]
        ax_y.plot(t, y, lw=1, label=name)
        ax_e.plot(t, e, lw=1, label=name)
        worst = int(np.argmax(np.abs(e)))
        ax_e.annotate(f"max {abs(e[worst]):.3g} µm, tick {run.index[s][m][worst]}", (t[worst], e[worst]),
                      fontsize=8)
    ax_y.set(ylabel="displacement [µm]", title="Tracking over steady periods")
    ax_e.set(xlabel="time [s]", ylabel="error y − yr [µm]")
    for ax in (ax_y, ax_e):
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right")
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_lateness(path: Path, runs: dict[str, Run]) -> Path:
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


def report(record: str | Path, out_dir: str | Path, vs: str | Path | None = None,
           frequency_hz: float | None = None) -> dict[str, Any]:
    """Metrics and figures of a recorded run (and of another to compare with)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    runs = {Path(record).stem: load_run(record)}
    if vs is not None:
        runs[Path(vs).stem] = load_run(vs)
    f = frequency_hz or next(iter(runs.values())).frequency_hz
    if not f:
        raise InputError("the record's reference has no freq_hz: pass --frequency")
    result: dict[str, Any] = {"frequency_hz": f}
    for name, run in runs.items():
        result[name] = {**asdict(metrics(run, f)), "daemon": daemon_summary(run), "mode": run.mode}
    plot_loops(out / "loops.png", runs, f)
    plot_tracking(out / "tracking.png", runs, f)
    plot_lateness(out / "lateness.png", runs)
    (out / "report.json").write_text(json.dumps(result, indent=2) + "\n")
    return result
