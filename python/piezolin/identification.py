"""Parameter identification from measured voltage/displacement records, and model files.

``identify(u, y)`` fits the static Bouc-Wen model to a record of any length and rate by
minimizing the simulation (output) error, estimating an output offset and the initial state
too. ``Fit.save`` writes a TOML parameter file that ``load_model`` and the daemon read;
``Fit.usable`` says whether the model can serve as a compensator (invertible *and* a close
enough fit) and ``Fit.problems`` why not.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from piezolin._native import BoucWen, InputError, ParameterError, identify_raw

FloatArray = npt.NDArray[np.float64]
MODEL_KEYS = ("dp", "a", "b", "gamma", "n")
#: The largest NRMSE (rmse / std(y)) of a fit usable as a compensator: the model then explains
#: the record to within a tenth of its spread (R² = 1 − NRMSE² ≥ 0.99).
MAX_NRMSE = 0.1


@dataclass
class Fit:
    """An identified model and how well it fits the record."""

    model: BoucWen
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

    def to_dict(self) -> dict[str, Any]:
        """Plain data: ``{"model": {dp, a, b, gamma, n}, "fit": {...}}``."""
        return {
            "model": self.model.to_dict(),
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

    def save(self, path: str | Path) -> Path:
        """Writes the parameters and the fit report as TOML; ``load_model`` reads it back."""
        path = Path(path)
        d = self.to_dict()
        lines = ["# piezolin: identified static Bouc-Wen model (voltage in V, displacement in µm)", "[model]"]
        lines += [f"{k} = {_toml(v)}" for k, v in d["model"].items()]
        lines += ["", "[fit]"]
        fit = d["fit"]
        lines += [f"{k} = {_toml(v)}" for k, v in fit.items() if not isinstance(v, dict)]
        lines += ["", "[fit.std_errors]"]
        lines += [f"{k} = {_toml(v)}" for k, v in fit["std_errors"].items()]
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text("\n".join(lines) + "\n")
        tmp.replace(path)
        return path

    def report(self) -> str:
        """A human-readable summary."""
        m = self.model.to_dict()
        se = self.std_errors
        rows = [f"identified from {self.samples} samples in {self.iterations} iterations:"]
        units = {"dp": "µm/V", "a": "µm/V", "b": "1/V", "gamma": "1/V", "n": ""}
        for k in MODEL_KEYS:
            err = f" ± {se[k]:.3g}" if k in se else " (fixed)"
            rows.append(f"  {k:6} = {m[k]:.6g}{err} {units[k]}")
        rows.append(f"  offset = {self.offset:.6g} ± {se['offset']:.3g} µm, h0 = {self.h0:.6g} ± {se['h0']:.3g} µm")
        rows.append(f"  RMSE {self.rmse:.4g} µm, NRMSE {self.nrmse:.3g}, R² {self.r2:.8f}")
        if self.invertible:
            rows.append(f"  invertible: dp > sup dh/dU = {self.invertibility_bound:.4g} µm/V")
        if self.usable:
            rows.append(f"  usable as compensator: invertible, NRMSE {self.nrmse:.3g} <= {MAX_NRMSE:g}")
        else:
            rows += [f"  NOT usable as compensator: {p}" for p in self.problems]
        return "\n".join(rows)


def _toml(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    raise TypeError(f"cannot write {v!r} to TOML")


def identify(
    u: npt.ArrayLike,
    y: npt.ArrayLike,
    n: float | Literal["free"] | None = None,
    *,
    max_iterations: int = 200,
) -> Fit:
    """Identifies the static Bouc-Wen model from voltages ``u`` [V] and displacements ``y`` [µm].

    ``n=None`` fits the paper's model (n = 1, exact integration); a number holds n there;
    ``"free"`` estimates n too.

    Memory: the record itself as float64, 16 bytes per sample (``u`` and ``y`` are used in
    place when they already are contiguous float64 arrays, copied otherwise), and nothing more
    per sample: each iteration streams the record through the model and its perturbed copies
    and accumulates the normal equations as it goes (a 2 M-sample record peaked 0.2 MB above
    its arrays; the former Jacobian-matrix version took 120 bytes per sample, 6 GB at 50 M).
    Time grows linearly with the length (about 8 simulations of the record per iteration). Raises ``InputError`` naming what is wrong with the record
    (lengths, non-finite samples, constant input, fewer than two reversals) and
    ``IdentificationError`` when the fit does not converge.
    """
    if n == "free":
        raw = identify_raw(u, y, free_n=True, max_iterations=max_iterations)
    elif n is None or isinstance(n, (int, float)):
        raw = identify_raw(u, y, n=1.0 if n is None else float(n), max_iterations=max_iterations)
    else:
        raise ParameterError(f"n must be None, a number >= 1 or 'free', got {n!r}")
    return Fit(model=raw.model, offset=raw.offset, h0=raw.h0, rmse=raw.rmse, nrmse=raw.nrmse, r2=raw.r2,
               iterations=raw.iterations, std_errors=raw.std_errors, invertible=raw.invertible,
               invertibility_bound=raw.invertibility_bound, message=raw.message, samples=raw.samples)


def read_model_table(path: str | Path) -> dict[str, Any]:
    """The ``[model]`` table of a model file as written (``ParameterError`` naming the file
    if it cannot be read, is not TOML, has no such table or has keys other than
    dp, a, b, gamma, n)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except OSError as e:
        raise ParameterError(f"cannot read the model file {path}: {e}") from e
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ParameterError(f"{path}: not valid TOML: {e}") from e
    if "model" not in data or not isinstance(data["model"], dict):
        raise ParameterError(f"{path}: no [model] table with dp, a, b, gamma")
    unknown = set(data["model"]) - set(MODEL_KEYS)
    if unknown:
        raise ParameterError(f"{path}: unknown key(s) in [model]: {', '.join(sorted(unknown))}")
    table: dict[str, Any] = data["model"]
    return table


def load_model(path: str | Path) -> BoucWen:
    """Reads a model file written by ``Fit.save`` (or any TOML with a ``[model]`` table)."""
    table = read_model_table(path)
    try:
        return BoucWen.from_dict(table)
    except ParameterError as e:
        raise ParameterError(f"{path}: {e}") from e


def load_record(path: str | Path) -> tuple[FloatArray, FloatArray]:
    """A voltage/displacement record: CSV with columns ``u_v`` and ``y_um`` (others ignored),
    or ``.npz`` with arrays ``u_v`` and ``y_um``."""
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
    voltage at each tick a usable reading answers and that reading (``report.load_run``),
    since its ``y_um`` column holds the latest reading when each tick closed."""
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


def plot_fit(path: str | Path, u: FloatArray, y: FloatArray, fit: Fit) -> Path:
    """Measured and model loops on one axis (the paper's Fig. 4)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
