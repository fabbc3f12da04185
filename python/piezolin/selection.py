"""Selection by validation: every hysteresis family fitted to the same record, and the one kept
that predicts best the part of the record no fit saw.

A family's fit error on its own data favours the family with the most parameters; the held-out
part (``piezolin calibrate``'s last ``VALIDATION_S``: sines, minor loops and a hold the fits
never saw) does not. A family is a candidate only if its model can compensate: invertible
within the voltage limits (a margin > 0) and a close fit (``Fit.problems`` empty). Among the
candidates the simplest family (``FAMILIES`` order: the paper's Bouc-Wen, the generalized
Bouc-Wen, Prandtl–Ishlinskii) whose validation RMSE is within ``SIMPLER_WITHIN`` of the lowest
wins: a family with more parameters must predict clearly better to be kept, since one that
nests a simpler one always fits a little better. The table beside it says what each family gave,
so the choice can be checked, and ``model=FAMILY`` forces one.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from piezolin._native import Compensator, IdentificationError, InputError, Model, ParameterError
from piezolin.model_file import FAMILIES

FloatArray = npt.NDArray[np.float64]

#: ``identify(model=…)``'s choices: a family's name, or ``AUTO`` (selection by validation).
AUTO = "auto"
#: Samples the complete compensator's cost per sample is measured over (best of ``COST_REPEATS``).
COST_SAMPLES = 20_000
COST_REPEATS = 3
#: A simpler family is kept when its validation RMSE is at most this much (relative) above the
#: lowest one.
SIMPLER_WITHIN = 0.1


class NoUsableModel(InputError):
    """No family gave a model that can compensate this record's actuator; the message names
    each family and why."""


@dataclass(frozen=True)
class Candidate:
    """One family's fit and how it did on the held-out part."""

    family: str
    #: The fit (None: the family could not be fitted; ``problem`` says why).
    fit: Any
    #: The model's RMS and largest |error| against the held-out readings [µm].
    validation_rmse_um: float
    validation_max_error_um: float
    #: The least slope of the model's static part within the voltage limits [µm/V]: how far it
    #: is from not being invertible (nan: not fitted or not invertible).
    margin_um_per_v: float
    #: Its complete compensator's time per sample on this machine [ns] (nan: none).
    cost_ns_per_sample: float
    #: Why it cannot compensate (None: it can).
    problem: str | None

    @property
    def usable(self) -> bool:
        return self.problem is None

    def figures(self) -> dict[str, float]:
        """The table's numbers by name (nan where there is none)."""
        return {"validation_rmse_um": self.validation_rmse_um, "validation_max_error_um": self.validation_max_error_um,
                "margin_um_per_v": self.margin_um_per_v, "cost_ns_per_sample": self.cost_ns_per_sample}


@dataclass(frozen=True)
class Selection:
    """Every family's candidate, in ``FAMILIES`` order, and the one chosen."""

    candidates: list[Candidate]
    chosen: Candidate
    #: Whether the choice was forced (``model=FAMILY``) rather than made by validation.
    forced: bool

    def table(self) -> str:
        """The candidates as a text table, the chosen one marked."""
        head = (f"  {'family':22}{'validation RMSE µm':>20}{'largest error µm':>18}{'margin µm/V':>13}"
                f"{'ns/sample':>11}  ")
        rows = [head]
        for c in self.candidates:
            mark = "← chosen" if c is self.chosen else ("" if c.usable else f"not usable: {c.problem}")
            rows.append(f"  {c.family:22}{_num(c.validation_rmse_um, '.4g'):>20}"
                        f"{_num(c.validation_max_error_um, '.4g'):>18}{_num(c.margin_um_per_v, '.3g'):>13}"
                        f"{_num(c.cost_ns_per_sample, '.0f'):>11}  {mark}")
        how = ("forced" if self.forced else
               f"the simplest usable family within {SIMPLER_WITHIN:.0%} of the lowest validation RMSE")
        return "\n".join([f"model families fitted, {self.chosen.family} chosen ({how}):", *rows])


def _num(v: float, fmt: str) -> str:
    return "–" if not math.isfinite(v) else format(v, fmt)


def select(u: FloatArray, y: FloatArray, n_fit: int, *, fs: float, u_min_v: float, u_max_v: float,
           model: str = AUTO, **identify_kw: Any) -> Selection:
    """Fits each family (``model``: all with ``AUTO``, else that one) to the first ``n_fit``
    samples of the record ``u`` [V], ``y`` [µm] (NaN: no reading) with ``identify(...,
    **identify_kw)``, validates each on the rest and chooses. ``u_min_v``/``u_max_v``: the
    limits the compensator will hold (its invertibility is checked within them).

    Raises ``NoUsableModel`` (an ``InputError``) naming each family's problem when none can
    compensate (a forced family included), ``ParameterError`` for an unknown ``model``."""
    from piezolin.identification import identify

    if model != AUTO and model not in FAMILIES:
        raise ParameterError(f"model = {model!r}: must be {AUTO!r} or one of {', '.join(FAMILIES)}")
    if not 0 < n_fit < u.size:
        raise InputError(f"the fitted part ({n_fit} samples) must leave a held-out part of the record "
                         f"({u.size} samples)")
    held_out = y[n_fit:]
    read = np.isfinite(held_out)
    if np.count_nonzero(read) < 3:
        raise InputError(f"the held-out part has {np.count_nonzero(read)} readings; validation needs 3")
    families = list(FAMILIES) if model == AUTO else [model]
    # Each fit held invertible where the compensator will drive it.
    identify_kw = {"voltage_range_v": (u_min_v, u_max_v), **identify_kw}
    candidates = [_candidate(f, identify, u, y, n_fit, read, fs, u_min_v, u_max_v, identify_kw) for f in families]
    usable = [c for c in candidates if c.usable]
    if not usable:
        raise NoUsableModel("no model family can compensate this actuator: "
                            + "; ".join(f"{c.family}: {c.problem}" for c in candidates))
    best = min(c.validation_rmse_um for c in usable)
    chosen = next(c for c in usable if c.validation_rmse_um <= best * (1 + SIMPLER_WITHIN))
    return Selection(candidates=candidates, chosen=chosen, forced=model != AUTO)


def _candidate(family: str, identify: Any, u: FloatArray, y: FloatArray, n_fit: int, read: npt.NDArray[np.bool_],
               fs: float, u_min_v: float, u_max_v: float, identify_kw: dict[str, Any]) -> Candidate:
    nan = math.nan
    try:
        fit = identify(u[:n_fit], y[:n_fit], fs=fs, model=family, **identify_kw)
    except (InputError, IdentificationError) as e:
        return Candidate(family, None, nan, nan, nan, nan, f"not fitted: {e}")
    simulated = fit.model.simulate(u, fs) if isinstance(fit.model, Model) else fit.model.simulate(u)
    err = (simulated[n_fit:] + fit.offset - y[n_fit:])[read]
    rmse, worst = float(np.sqrt(np.mean(err**2))), float(np.max(np.abs(err)))
    problems = list(fit.problems)
    margin = cost = nan
    try:
        comp = Compensator(fit.model, u_min=u_min_v, u_max=u_max_v, fs=fs if isinstance(fit.model, Model) else None)
    except ParameterError as e:
        problems.append(f"not invertible within [{u_min_v:g}, {u_max_v:g}] V: {e}")
    else:
        margin = comp.margin_um_per_v
        # A reference the actuator can follow: the model's own response to a sine within the limits.
        sine_v = 0.8 * min(-u_min_v, u_max_v) * np.sin(2 * np.pi * np.arange(COST_SAMPLES) / fs)
        reachable = fit.model.simulate(sine_v, fs) if isinstance(fit.model, Model) else fit.model.simulate(sine_v)
        cost = _cost_ns_per_sample(comp, reachable)
    return Candidate(family, fit, rmse, worst, margin, cost, "; ".join(problems) or None)


def _cost_ns_per_sample(comp: Compensator, yr: FloatArray) -> float:
    """The compensator's time per sample on the reference ``yr`` [µm], the best of
    ``COST_REPEATS`` runs (a figure for the table, not a guarantee)."""
    best = math.inf
    for _ in range(COST_REPEATS):
        comp.reset()
        t0 = time.perf_counter_ns()
        comp.compensate(yr)
        best = min(best, time.perf_counter_ns() - t0)
    comp.reset()
    return best / COST_SAMPLES
