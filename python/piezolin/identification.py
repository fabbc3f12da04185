"""Parameter identification from measured voltage/displacement records, and model files.

``identify(u, y)`` fits the static Bouc-Wen model to a record of any length and rate by
minimizing the simulation (output) error, estimating an output offset and the initial state
too. ``identify(u, y, fs=fs, creep=True, dynamics=True)`` fits the complete ``Model``
(creep, lag, bending mode, then the hysteresis on what is left). ``Fit.save`` writes a TOML
parameter file that ``load_model`` and the daemon read; ``Fit.usable`` says whether the model
can serve as a compensator (invertible *and* a close enough fit) and ``Fit.problems`` why not.
"""

from __future__ import annotations

import copy
import json
import math
from piezolin import _toml as tomllib
from dataclasses import dataclass, field
from pathlib import Path
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import numpy.typing as npt

from piezolin.model_file import (
    Hysteresis,
    family_of,
    load_model,
    model_dict,
    model_from_dict,
    read_model_table,
    toml_value,
)
from piezolin._native import (
    BoucWen,
    FitResult,
    InputError,
    Model,
    ParameterError,
    identify_defaults,
    identify_model_raw,
    identify_raw,
)

if TYPE_CHECKING:
    from piezolin.selection import Selection

FloatArray = npt.NDArray[np.float64]
#: The identification's defaults, defined once in the Rust core: ``max_iterations``,
#: ``min_hold_s`` [s], ``step_window_s`` [s], ``step_max_v`` [V].
DEFAULTS = identify_defaults()
#: The largest NRMSE (rmse / std(y)) of a fit usable as a compensator: the model then explains
#: the record to within a tenth of its spread (R² = 1 − NRMSE² ≥ 0.99).
MAX_NRMSE = 0.1
#: Creep time constants per decade when ``identify`` picks them (one per decade let the
#: hysteresis fit drift when the true τ fall between grid points).
CREEP_TAUS_PER_DECADE = 3
#: A fitted bending mode damped this much or more is not a vibration to shape (a cantilever's
#: first mode has ζ of a few %): the dynamics are refitted as a lag alone.
NO_RESONANCE_DAMPING = 0.3
#: How far the creep law is extrapolated beyond a record's longest hold [s] by default
#: (``identify``'s ``creep_tail_s``): three hours. Measured offline on the default plant (1 kHz,
#: holds of 30 s), a 60 µm step held 600 s stayed within 0.05 µm with it and drifted 1.0 µm
#: without.
CREEP_TAIL_S = 1e4


@dataclass
class Fit:
    """An identified model and how well it fits the record."""

    #: The hysteresis alone (``identify`` without ``creep``/``dynamics``), or the whole model.
    model: BoucWen | Model
    #: Output offset c [µm]: the record is y ≈ dp·u − h + c.
    offset: float
    #: Hysteresis state at the record's first sample [µm].
    h0: float
    #: RMS output error [µm].
    rmse: float
    #: rmse / std(y).
    nrmse: float
    #: 1 − SSR/SST.
    r2: float
    iterations: int
    #: One-sigma standard errors from the Jacobian, by parameter name.
    std_errors: dict[str, float]
    #: Whether dp > sup dh/dU, i.e. the model can serve as a compensator.
    invertible: bool
    #: sup dh/dU from rest [µm/V].
    invertibility_bound: float
    #: Why the model cannot serve as a compensator, or None.
    message: str | None
    samples: int
    #: The first samples of the steps the dynamics were fitted on (empty without dynamics).
    dynamics_steps: list[int] = field(default_factory=list)

    @property
    def problems(self) -> list[str]:
        """Why the model should not serve as a compensator: not invertible, or a fit that
        explains too little of the record (NRMSE above ``MAX_NRMSE``). Empty if usable."""
        out = [] if self.invertible else [self.message or "the model is not invertible"]
        if not self.nrmse <= MAX_NRMSE:  # NaN is not a fit either
            out.append(f"the fit explains too little of the record: NRMSE {self.nrmse:.3g} > {MAX_NRMSE:g} "
                       f"(R² {self.r2:.4g} < {1 - MAX_NRMSE ** 2:g}); check the record's columns and units, "
                       f"or whether the actuator is static Bouc-Wen at all (try --free-n)")
        return out

    @property
    def usable(self) -> bool:
        """Whether the model can serve as a compensator: invertible and a close fit."""
        return not self.problems

    @property
    def hysteresis(self) -> Hysteresis:
        """The hysteresis part, at rest (a ``BoucWen``, ``GeneralizedBoucWen`` or
        ``PrandtlIshlinskii``)."""
        return self.model if isinstance(self.model, BoucWen) else self.model.hysteresis

    def to_dict(self) -> dict[str, Any]:
        """Plain data: ``{"model": {dp, a, b, gamma, n[, lag_tau_s, creep, bending]}, "fit": {...}}``
        (``creep`` as ``{"k_um_per_v": [...], "tau_s": [...]}``, ``bending`` as
        ``{"freq_hz", "damping"}``, each only when the model has it)."""
        return {
            "model": model_dict(self.model),
            "fit": {
                "offset_um": self.offset,
                "h0_um": self.h0,
                "rmse_um": self.rmse,
                "nrmse": self.nrmse,
                "r2": self.r2,
                "iterations": self.iterations,
                "samples": self.samples,
                "invertible": self.invertible,
                "usable": self.usable,
                "invertibility_bound_um_per_v": self.invertibility_bound,
                "std_errors": dict(self.std_errors),
            },
        }

    def save(self, path: str | Path, validation: dict[str, float] | None = None, *,
             recorded_offset_um: float = 0.0, selection: Selection | None = None) -> Path:
        """Writes the parameters and the fit report as TOML; ``load_model`` reads it back.
        ``validation``: how the model did on data it was not fitted to (``piezolin calibrate``'s
        held-out part), written as a ``[validation]`` table. ``[sensor] offset_um`` is the
        sensor's reading at rest, which the daemon takes off every reading: the offset fitted
        plus ``recorded_offset_um`` [µm], the one already taken off the record's readings.
        ``selection``: every family's validation, as ``[selection]`` and a table per family."""
        path = Path(path)
        d = self.to_dict()
        lines = ["# piezolin: identified actuator model (voltage in V, displacement in µm, time in s)", "[model]"]
        lines += [f"{k} = {toml_value(v)}" for k, v in d["model"].items() if not isinstance(v, dict)]
        for table, values in d["model"].items():
            if isinstance(values, dict):
                lines += ["", f"[model.{table}]"] + [f"{k} = {toml_value(v)}" for k, v in values.items()]
        lines += ["", "[fit]"]
        fit = d["fit"]
        lines += [f"{k} = {toml_value(v)}" for k, v in fit.items() if not isinstance(v, dict)]
        lines += ["", "[fit.std_errors]"]
        lines += [f"{k} = {toml_value(v)}" for k, v in fit["std_errors"].items()]
        if validation:
            lines += ["", "[validation]"] + [f"{k} = {toml_value(float(v))}" for k, v in validation.items()]
        if selection is not None:
            lines += ["", "[selection]  # every family fitted; the chosen one has the lowest validation RMSE",
                      f'chosen = "{selection.chosen.family}"', f"forced = {toml_value(selection.forced)}"]
            for c in selection.candidates:
                lines += ["", f"[selection.{c.family}]"]
                lines += [f"{k} = {toml_value(float(v))}" for k, v in c.figures().items()]
                if c.problem is not None:
                    lines.append(f"problem = {json.dumps(c.problem)}")
        lines += ["", "[sensor]  # its reading at rest: references and recorded readings are relative to rest",
                  f"offset_um = {toml_value(recorded_offset_um + self.offset)}"]
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text("\n".join(lines) + "\n")
        tmp.replace(path)
        return path

    def report(self) -> str:
        """A human-readable summary."""
        h = self.hysteresis
        se = self.std_errors
        rows = [f"identified from {self.samples} samples in {self.iterations} iterations, {family_of(h)} hysteresis:"]
        units = {"dp": "µm/V", "a": "µm/V", "b": "1/V", "gamma": "1/V", "n": "", "alpha": "µm/V", "beta": "1/V"}
        for k, v in h.to_dict().items():
            if isinstance(v, list):
                rows.append(f"  {k:6} = [{', '.join(f'{x:.4g}' for x in v)}] {units.get(k, '')}")
            else:
                err = f" ± {se[k]:.3g}" if k in se else " (fixed)"
                rows.append(f"  {k:6} = {v:.6g}{err} {units.get(k, '')}")
        rows.append(f"  offset = {self.offset:.6g} ± {se['offset']:.3g} µm, h0 = {self.h0:.6g} ± {se['h0']:.3g} µm")
        if isinstance(self.model, Model):
            rows += _dynamics_rows(self.model)
        rows.append(f"  RMSE {self.rmse:.4g} µm, NRMSE {self.nrmse:.3g}, R² {self.r2:.8f}")
        if self.invertible:
            rows.append(f"  invertible: dp > sup dh/dU = {self.invertibility_bound:.4g} µm/V")
        if self.usable:
            rows.append(f"  usable as compensator: invertible, NRMSE {self.nrmse:.3g} <= {MAX_NRMSE:g}")
        else:
            rows += [f"  NOT usable as compensator: {p}" for p in self.problems]
        return "\n".join(rows)


def _dynamics_rows(m: Model) -> list[str]:
    rows = []
    if m.creep:
        modes = ", ".join(f"{k:.3g}@{tau:.3g}s" for k, tau in m.creep if k > 0) or "all zero"
        rows.append(f"  creep  = {m.creep_dc_gain_um_per_v:.4g} µm/V in all ({len(m.creep)} modes; k@τ: {modes})")
    if m.lag_tau_s:
        rows.append(f"  lag    = {m.lag_tau_s * 1e3:.4g} ms")
    if m.bending is not None:
        rows.append(f"  bending mode {m.bending[0]:.5g} Hz, ζ = {m.bending[1]:.3g}")
    return rows


def identify(
    u: npt.ArrayLike,
    y: npt.ArrayLike,
    n: float | Literal["free"] | None = None,
    *,
    max_iterations: int | None = None,
    fs: float | None = None,
    creep: bool | Sequence[float] = False,
    dynamics: bool = False,
    bending: bool = True,
    step_max_v: float | None = None,
    min_hold_s: float | None = None,
    steps_at: Sequence[int] | None = None,
    creep_tail_s: float | None = CREEP_TAIL_S,
) -> Fit:
    """Identifies the actuator from voltages ``u`` [V] and displacements ``y`` [µm], ``y`` NaN
    where a reading is missing (skipped ticks, lost frames: the voltage held then is still in
    ``u``, and the model runs through it as the actuator did; ``load_record`` gives a daemon's
    record so). The defaults are ``piezolin calibrate``'s: the same record gives the same model.

    Without ``creep`` and ``dynamics`` it fits the static Bouc-Wen model (``Fit.model`` is a
    ``BoucWen``) to a record of any rate. ``n=None`` fits the paper's model (n = 1, exact
    integration); a number holds n there; ``"free"`` estimates n too.

    With ``creep`` and/or ``dynamics`` (both need the sample rate ``fs`` [Hz]) it fits the
    complete model and ``Fit.model`` is a ``Model``: ``creep=True`` fits creep gains on
    ``CREEP_TAUS_PER_DECADE`` time constants per decade from 10 ms to the longest hold (a
    sequence gives the time constants [s] instead); the record then needs a hold of at least
    ``min_hold_s``. ``creep_tail_s`` (with ``creep=True``; default ``CREEP_TAIL_S``, None: none)
    extrapolates the logarithmic creep law beyond the record's longest hold ``T``: the time
    constants go on to ``creep_tail_s`` and every mode from ``T / 10`` up shares one gain, the
    one the record's last decade shows (a record cannot tell modes slower than its holds apart;
    the law, as vendors state it, holds over many decades). ``dynamics=True`` fits a
    first-order lag and, with ``bending``, a bending mode, together on the record's steps with
    0.1 s of constant voltage on both sides: by default every step of the record's smallest
    size (``calibration_signal``'s dynamics steps; its larger steps are the creep holds', which
    the amplifier slews), at most ``step_max_v`` [V] if given, or the steps whose first
    samples are ``steps_at`` (``InputError`` naming the first that is no such step). A step is
    fitted where half of its window or more was read; missing readings are left out, never
    interpolated (interpolated just after an edge they read as extra lag). Several steps
    matter: at 1 kHz a 1 ms lag fitted on one step scatters by a few per cent with the sensor
    noise, and ``n`` steps divide that by ``√n`` or more. ``Fit.dynamics_steps`` names those
    fitted. A fitted mode damped ``NO_RESONANCE_DAMPING`` or more has no resonance and is
    refitted as a lag alone. The record must start at rest.

    Memory (the static fit): the record itself as float64, 16 bytes per sample (``u`` and ``y`` are used in
    place when they already are contiguous float64 arrays, copied otherwise), and nothing more
    per sample: each iteration streams the record through the model and its perturbed copies
    and accumulates the normal equations as it goes (a 2 M-sample record peaked 0.2 MB above
    its arrays; the former Jacobian-matrix version took 120 bytes per sample, 6 GB at 50 M).
    Time grows linearly with the length (about 8 simulations of the record per iteration).

    Raises ``InputError`` naming what is wrong with the record (lengths, non-finite samples,
    constant input, fewer than two reversals, no long hold, no step) and
    ``IdentificationError`` when the fit does not converge.
    """
    if n == "free":
        n_kw: dict[str, Any] = {"free_n": True}
    elif n is None or (isinstance(n, (int, float)) and not isinstance(n, bool)):
        n_kw = {"n": 1.0 if n is None else float(n)}
    else:
        raise ParameterError(f"n must be None, a number >= 1 or 'free', got {n!r}")
    if creep is False and not dynamics:
        raw = identify_raw(u, y, max_iterations=max_iterations, **n_kw)
        return _fit(raw.model, raw)
    if fs is None or isinstance(fs, bool) or not isinstance(fs, (int, float)) or not (0 < fs < math.inf):
        raise ParameterError(f"identifying creep or dynamics needs the sample rate fs > 0 Hz, got {fs!r}")
    if min_hold_s is None:
        min_hold_s = DEFAULTS["min_hold_s"]
    u_arr = np.asarray(u, dtype=np.float64)
    shared_from = None
    if creep_tail_s is not None:
        if isinstance(creep_tail_s, bool) or not isinstance(creep_tail_s, (int, float)) or not 0 < creep_tail_s <= 1e6:
            raise ParameterError(f"creep_tail_s must be a time in (0, 1e6] s, got {creep_tail_s!r}")
    if steps_at is not None and (isinstance(steps_at, (str, bytes)) or not isinstance(steps_at, (Sequence, np.ndarray))
                                 or np.ndim(steps_at) != 1):
        raise ParameterError(f"steps_at must be a sequence of steps' first samples, got {steps_at!r}")
    steps = [] if steps_at is None else list(steps_at)
    for k in steps:
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 1 <= k < u_arr.size:
            raise ParameterError(f"steps_at must hold the indices of steps' first samples (integers in [1, "
                                 f"{u_arr.size}), the record's length), got {k!r} in {steps_at!r}")
    if creep is True:
        longest = _longest_hold_s(u_arr, fs)
        taus = _creep_taus(min(max(longest, 0.01), 1e4)) if longest >= min_hold_s else [1.0]
        if creep_tail_s is not None and longest >= min_hold_s and creep_tail_s > longest:
            taus = _creep_taus(creep_tail_s)
            shared_from = longest / 10
    elif creep is False:
        taus = []
    else:
        taus = [float(t) for t in creep]
    kw: dict[str, Any] = dict(fs=float(fs), creep_taus_s=taus, creep_shared_from_s=shared_from, lag=dynamics,
                              step_max_v=step_max_v,
                              steps_at=[int(k) for k in steps], min_hold_s=min_hold_s, max_iterations=max_iterations, **n_kw)
    model, raw = identify_model_raw(u_arr, y, bending=dynamics and bending, **kw)
    if model.bending is not None and model.bending[1] >= NO_RESONANCE_DAMPING:
        model, raw = identify_model_raw(u_arr, y, bending=False, **kw)
    return _fit(model, raw)


def _fit(model: BoucWen | Model, raw: FitResult) -> Fit:
    return Fit(model=model, offset=raw.offset, h0=raw.h0, rmse=raw.rmse, nrmse=raw.nrmse, r2=raw.r2,
               iterations=raw.iterations, std_errors=raw.std_errors, invertible=raw.invertible,
               invertibility_bound=raw.invertibility_bound, message=raw.message, samples=raw.samples,
               dynamics_steps=list(raw.steps))


def _creep_taus(tau_max_s: float) -> list[float]:
    """``CREEP_TAUS_PER_DECADE`` time constants per decade from 10 ms to ``tau_max_s``."""
    decades = max(math.log10(tau_max_s / 0.01), 0.0)
    count = round(decades * CREEP_TAUS_PER_DECADE)
    return [0.01 * 10 ** (i / CREEP_TAUS_PER_DECADE) for i in range(count + 1)]


def _longest_hold_s(u: FloatArray, fs: float) -> float:
    """The longest run of one constant voltage in ``u`` [s]."""
    if u.size == 0:
        return 0.0
    change = np.flatnonzero(np.diff(u) != 0)
    edges = np.concatenate(([-1], change, [u.size - 1]))
    return float(np.max(np.diff(edges))) / fs


def load_record(path: str | Path) -> tuple[FloatArray, FloatArray]:
    """A voltage/displacement record: CSV with columns ``u_v`` and ``y_um`` (others ignored),
    or ``.npz`` with arrays ``u_v`` and ``y_um``; of a daemon's record, every tick's voltage and
    its reading, NaN where none is usable (``report.voltage_and_readings``), as ``identify``
    takes them."""
    path = Path(path)
    if path.suffix == ".npz":
        return _load_npz(path)
    with path.open() as f:
        header = f.readline().strip().split(",")
    cols = [c.strip() for c in header]
    missing = [k for k in ("u_v", "y_um") if k not in cols]
    if missing:
        raise InputError(f"{path}: missing column(s) {', '.join(missing)}; header is {', '.join(cols)}")
    try:
        data = np.loadtxt(path, delimiter=",", skiprows=1, usecols=(cols.index("u_v"), cols.index("y_um")), ndmin=2)
    except ValueError as e:
        raise InputError(f"{path}: {e}") from e
    return data[:, 0].copy(), data[:, 1].copy()


def _load_npz(path: Path) -> tuple[FloatArray, FloatArray]:
    """``u_v`` and ``y_um`` of an ``.npz``; of a daemon's record (``y_tick`` beside them), the
    voltage at every tick and the reading answering it (``report.load_run``), since its
    ``y_um`` column holds the latest reading when each tick closed."""
    import zipfile

    from piezolin import report

    try:
        with np.load(path, allow_pickle=False) as z:
            files = list(z.files)
            daemon_record = {"y_tick", "flags", "index"} <= set(files)
            if not daemon_record:
                missing = [k for k in ("u_v", "y_um") if k not in files]
                if missing:
                    raise InputError(f"{path}: missing array(s) {', '.join(missing)}; found {', '.join(files)}")
                return np.asarray(z["u_v"], dtype=np.float64), np.asarray(z["y_um"], dtype=np.float64)
    except InputError:
        raise
    except (OSError, ValueError, EOFError, KeyError, TypeError, zipfile.BadZipFile) as e:
        raise InputError(f"{path}: not a readable .npz record ({type(e).__name__}: {e})") from e
    return report.voltage_and_readings(report.load_run(path))


def recorded_sensor_offset_um(path: str | Path) -> float:
    """The sensor offset [µm] the daemon took off the readings of the record at ``path`` (0
    for a record of another kind): ``Fit.save(..., recorded_offset_um=)`` adds it back."""
    path = Path(path)
    if path.suffix != ".npz":
        return 0.0
    with np.load(path, allow_pickle=False) as z:
        if "stats_json" not in z.files:
            return 0.0
        return float(json.loads(str(z["stats_json"])).get("sensor_offset_um", 0.0))


def plot_fit(path: str | Path, u: FloatArray, y: FloatArray, fit: Fit, fs: float | None = None) -> Path:
    """Measured and model loops on one axis (the paper's Fig. 4); a ``Model`` needs the
    record's rate ``fs`` [Hz]."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if isinstance(fit.model, Model):
        if fs is None:
            raise ParameterError("plot_fit needs the record's rate fs for a Model")
        y_model = copy.copy(fit.model).simulate(u, fs) + fit.offset
    else:
        m = BoucWen.from_dict(fit.model.to_dict())
        m.set_state(float(u[0]), fit.h0)
        y_model = m.simulate(u) + fit.offset
    fig, ax = plt.subplots(figsize=(6.5, 5), constrained_layout=True)
    ax.plot(u, y, ".", ms=1.5, color="0.6", label="measured")
    ax.plot(u, y_model, "-", lw=1.2, color="C3", label=f"model (RMSE {fit.rmse * 1e3:.1f} nm)")
    ax.set(xlabel="voltage U [V]", ylabel="displacement y [µm]", title="Identification: measured and model loops")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper left")
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
