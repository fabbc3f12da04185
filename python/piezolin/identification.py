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
import dataclasses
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
    FAMILIES,
    Hysteresis,
    family_of,
    load_model,
    model_dict,
    model_from_dict,
    model_lines,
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
#: With the law extrapolated (``creep_tail_s``), the creep modes from this share of the longest
#: hold up share one gain. A faster mode rises 95 % or more within the hold and is fitted on
#: its own; slower ones the holds cannot tell apart. Sharing from a tenth instead averaged the
#: last decade the holds do show into the extrapolation, which on irregular creep (a random
#: actuator's) moved long holds off (``bench/README.md``, "Random actuators").
CREEP_SHARED_FROM_HOLD = 1.0 / 3.0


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
    #: sup dh/dU from rest [µm/V] (the paper's family; nan for the others).
    invertibility_bound: float
    #: Why the model cannot serve as a compensator, or None.
    message: str | None
    samples: int
    #: The first samples of the steps the dynamics were fitted on (empty without dynamics).
    dynamics_steps: list[int] = field(default_factory=list)
    #: The least slope of the static model over the voltages it was held invertible over
    #: [µm/V] (``dp − sup dh/dU`` for the paper's family): > 0 to compensate.
    margin_um_per_v: float = math.nan
    #: With ``identify(model="auto")``: every family's validation and the one chosen.
    selection: Selection | None = None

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
                "margin_um_per_v": self.margin_um_per_v,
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
        lines = ["# piezolin: identified actuator model (voltage in V, displacement in µm, time in s)",
                 *model_lines(d["model"])]
        lines += ["", "[fit]"]
        fit = d["fit"]
        lines += [f"{k} = {toml_value(v)}" for k, v in fit.items() if not isinstance(v, dict)]
        lines += ["", "[fit.std_errors]"]
        lines += [f"{_toml_key(k)} = {toml_value(v)}" for k, v in fit["std_errors"].items()]
        if validation:
            lines += ["", "[validation]"] + [f"{k} = {toml_value(float(v))}" for k, v in validation.items()]
        if selection is not None:
            lines += ["", "[selection]  # every family fitted; the chosen one: selection.select says how",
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
            if isinstance(v, list) and all(isinstance(x, (int, float)) for x in v):
                rows.append(f"  {k:6} = [{', '.join(f'{x:.4g}' for x in v)}] {units.get(k, '')}")
            elif isinstance(v, list):
                rows.append(f"  {k:6} = {len(v)} {k}")
            else:
                err = f" ± {se[k]:.3g}" if k in se else " (fixed)"
                rows.append(f"  {k:6} = {v:.6g}{err} {units.get(k, '')}")

        def pm(name: str) -> str:
            return f" ± {se[name]:.3g}" if name in se else ""

        rows.append(f"  offset = {self.offset:.6g}{pm('offset')} µm, h0 = {self.h0:.6g}{pm('h0')} µm")
        if isinstance(self.model, Model):
            rows += _dynamics_rows(self.model)
        rows.append(f"  RMSE {self.rmse:.4g} µm, NRMSE {self.nrmse:.3g}, R² {self.r2:.8f}")
        if self.invertible and isinstance(h, BoucWen) and math.isfinite(self.invertibility_bound):
            rows.append(f"  invertible: dp > sup dh/dU = {self.invertibility_bound:.4g} µm/V")
        elif self.invertible:
            rows.append(f"  invertible: least slope {self.margin_um_per_v:.4g} µm/V > 0")
        if self.usable:
            rows.append(f"  usable as compensator: invertible, NRMSE {self.nrmse:.3g} <= {MAX_NRMSE:g}")
        else:
            rows += [f"  NOT usable as compensator: {p}" for p in self.problems]
        return "\n".join(rows)


def _toml_key(k: str) -> str:
    """``k`` as a TOML key: bare if it can be (``dp``), quoted otherwise (``"beta[3]"``)."""
    return k if k and all(c.isascii() and (c.isalnum() or c in "_-") for c in k) else json.dumps(k)


def _dynamics_rows(m: Model) -> list[str]:
    rows = []
    if m.input_map is not None:
        rows.append(f"  input map φ(U) = U + c2·U² + c3·U³: c2 = {m.input_map[0]:.4g} 1/V, c3 = {m.input_map[1]:.4g} 1/V²")
    if m.creep:
        modes = ", ".join(f"{k:.3g}@{tau:.3g}s" for k, tau in m.creep if k > 0) or "all zero"
        rows.append(f"  creep  = {m.creep_dc_gain_um_per_v:.4g} µm/V in all ({len(m.creep)} modes; k@τ: {modes})")
    if m.lag_tau_s:
        rows.append(f"  lag    = {m.lag_tau_s * 1e3:.4g} ms")
    if m.bending is not None:
        rows.append(f"  bending mode {m.bending[0]:.5g} Hz, ζ = {m.bending[1]:.3g}")
    if m.dead_time_s:
        rows.append(f"  dead time {m.dead_time_s * 1e6:.4g} µs")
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
    model: str | None = None,
    input_map: bool | None = None,
    dead_time: bool = True,
    voltage_range_v: tuple[float, float] | None = None,
    plays: int | None = None,
    validation_s: float | None = None,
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
    constants go on to ``creep_tail_s`` and every mode from ``T · CREEP_SHARED_FROM_HOLD`` (a
    third) up shares one gain, the one the holds' slowest part shows (a record cannot tell modes
    slower than its holds apart;
    the law, as vendors state it, holds over many decades). ``dynamics=True`` fits a
    first-order lag and, with ``bending``, a bending mode, together on the record's steps with
    0.1 s of constant voltage on both sides: by default every step of the record's smallest
    size (``calibration_signal``'s dynamics steps; its larger steps are the creep holds', which
    the amplifier slews), at most ``step_max_v`` [V] if given, or the steps whose first
    samples are ``steps_at`` (``InputError`` naming the first that is no such step). A step is
    fitted where a fifth of its window or more was read; missing readings are left out, never
    interpolated (interpolated just after an edge they read as extra lag). Several steps
    matter: at 1 kHz a 1 ms lag fitted on one step scatters by a few per cent with the sensor
    noise, and ``n`` steps divide that by ``√n`` or more. ``Fit.dynamics_steps`` names those
    fitted. A fitted mode damped ``NO_RESONANCE_DAMPING`` or more has no resonance, and one above
    ``config.MAX_BENDING_SHARE`` of ``fs`` cannot be compensated at that rate: both are
    refitted as a lag alone. The record must start at rest.

    Memory (the static fit): the record itself as float64, 16 bytes per sample (``u`` and ``y`` are used in
    place when they already are contiguous float64 arrays, copied otherwise), and nothing more
    per sample: each iteration streams the record through the model and its perturbed copies
    and accumulates the normal equations as it goes (a 2 M-sample record peaked 0.2 MB above
    its arrays; the former Jacobian-matrix version took 120 bytes per sample, 6 GB at 50 M).
    Time grows linearly with the length (about 8 simulations of the record per iteration).

    ``model`` is the hysteresis family (``model_file.FAMILIES``; None: ``"bouc-wen"``, the
    paper's): ``"generalized-bouc-wen"`` for loops asymmetric about their centre line,
    ``"prandtl-ishlinskii"`` (``plays`` asymmetric play operators) for loops of any shape. A
    family other than the paper's always gives a ``Model`` and needs ``fs``. ``input_map``
    also fits the field-dependent gain ``φ(U) = U + c2·U² + c3·U³`` (None: for every family but
    the paper's static fit). ``dead_time`` (with ``dynamics``) fits a pure delay with the
    lag (False: the lag alone, which then takes the delay and comes out about that much longer).
    ``voltage_range_v`` ``(lo, hi)``
    [V]: the voltages the model must be invertible over (None: the record's); a compensator's
    limits should lie within it. ``Fit.margin_um_per_v`` is how far from not invertible it is.
    ``model="auto"`` fits every family on all but the record's last ``validation_s`` [s] (None:
    ``calibration.VALIDATION_S``, ``calibration_signal``'s held-out end) and keeps the one
    ``selection.select`` chooses, within ``voltage_range_v`` (None: the record's range), as
    ``piezolin calibrate`` does; ``Fit.selection`` holds every family's figures, and
    ``selection.NoUsableModel`` (an ``InputError``) says why when no family can compensate.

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
    family = "bouc-wen" if model is None else model
    if family == "auto":
        return _identify_auto(u, y, fs, validation_s, voltage_range_v,
                              dict(n=n, max_iterations=max_iterations, creep=creep, dynamics=dynamics, bending=bending,
                                   step_max_v=step_max_v, min_hold_s=min_hold_s, steps_at=steps_at,
                                   creep_tail_s=creep_tail_s, input_map=input_map, dead_time=dead_time, plays=plays))
    if family not in FAMILIES:
        raise ParameterError(f"model = {model!r}: must be 'auto' or one of {', '.join(FAMILIES)}")
    static = creep is False and not dynamics
    if input_map is None:
        input_map = not (family == "bouc-wen" and static)
    if static and family == "bouc-wen" and not input_map and voltage_range_v is None:
        raw = identify_raw(u, y, max_iterations=max_iterations, **n_kw)
        return _fit(raw.model, raw)
    if fs is None or isinstance(fs, bool) or not isinstance(fs, (int, float)) or not (0 < fs < math.inf):
        what = "creep or dynamics" if not static else f"the {family} family, an input map or a voltage range"
        raise ParameterError(f"identifying {what} needs the sample rate fs > 0 Hz, got {fs!r}")
    if voltage_range_v is not None:
        lo, hi = voltage_range_v
        if not (isinstance(lo, (int, float)) and isinstance(hi, (int, float)) and lo < hi):
            raise ParameterError(f"voltage_range_v must be (lo, hi) in V with lo < hi, got {voltage_range_v!r}")
        voltage_range_v = (float(lo), float(hi))
    if plays is not None and (isinstance(plays, bool) or not isinstance(plays, int) or plays < 1):
        raise ParameterError(f"plays must be an integer >= 1, got {plays!r}")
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
            shared_from = longest * CREEP_SHARED_FROM_HOLD
    elif creep is False:
        taus = []
    else:
        taus = [float(t) for t in creep]
    kw: dict[str, Any] = dict(fs=float(fs), creep_taus_s=taus, creep_shared_from_s=shared_from, lag=dynamics,
                              step_max_v=step_max_v,
                              steps_at=[int(k) for k in steps], min_hold_s=min_hold_s, max_iterations=max_iterations,
                              family=family, input_map=input_map,
                              dead_time=bool(dead_time) and dynamics,
                              voltage_range_v=voltage_range_v, plays=plays, **n_kw)
    kw["bending"] = dynamics and bending
    fitted, raw = identify_model_raw(u_arr, y, **kw)
    from piezolin.config import MAX_BENDING_SHARE

    # A mode damped like no resonance, or too fast for the rate to compensate (and to resolve:
    # at 1 kHz an actuator without one gave a 416 Hz "mode"), is refitted as a lag alone.
    if fitted.bending is not None and (fitted.bending[1] >= NO_RESONANCE_DAMPING
                                       or fitted.bending[0] > MAX_BENDING_SHARE * fs):
        kw["bending"] = False
        fitted, raw = identify_model_raw(u_arr, y, **kw)
    return _fit(fitted, raw)


def _identify_auto(u: npt.ArrayLike, y: npt.ArrayLike, fs: float | None, validation_s: float | None,
                   voltage_range_v: tuple[float, float] | None, kw: dict[str, Any]) -> Fit:
    """``identify(model="auto")``: every family fitted, the one ``selection.select`` keeps."""
    from piezolin.calibration import VALIDATION_S
    from piezolin.selection import select

    if fs is None or isinstance(fs, bool) or not isinstance(fs, (int, float)) or not (0 < fs < math.inf):
        raise ParameterError(f"model='auto' validates on the record's end and needs the sample rate fs > 0 Hz, got {fs!r}")
    seconds = VALIDATION_S if validation_s is None else validation_s
    if isinstance(seconds, bool) or not isinstance(seconds, (int, float)) or not 0 < seconds < math.inf:
        raise ParameterError(f"validation_s must be a time > 0 s, got {validation_s!r}")
    u_arr, y_arr = np.asarray(u, dtype=np.float64), np.asarray(y, dtype=np.float64)
    n_fit = u_arr.size - round(seconds * fs)
    if u_arr.size == 0 or not np.all(np.isfinite(u_arr)):
        raise InputError(f"u must be a non-empty record of finite voltages (got {u_arr.size} samples)")
    lo, hi = voltage_range_v if voltage_range_v is not None else (float(np.min(u_arr)), float(np.max(u_arr)))
    sel = select(u_arr, y_arr, n_fit, fs=float(fs), u_min_v=lo, u_max_v=hi, **kw)
    return dataclasses.replace(sel.chosen.fit, selection=sel)


def _fit(model: Any, raw: FitResult) -> Fit:
    return Fit(model=model, offset=raw.offset, h0=raw.h0, rmse=raw.rmse, nrmse=raw.nrmse, r2=raw.r2,
               iterations=raw.iterations, std_errors=raw.std_errors, invertible=raw.invertible,
               invertibility_bound=raw.invertibility_bound, message=raw.message, samples=raw.samples,
               dynamics_steps=list(raw.steps), margin_um_per_v=raw.margin_um_per_v)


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
    the reading sampled at its end, NaN where none is usable (``report.voltage_and_readings``),
    as ``identify`` takes them."""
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
    voltage at every tick and the reading sampled at its end (``report.load_run``), since its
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
