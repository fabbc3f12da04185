"""Model files: the ``[model]`` table that ``Fit.save`` writes and ``load_model``, the daemon's
``[model] file`` and its inline ``[model]`` keys read (units in the key names or below).

    [model]
    family = "generalized-bouc-wen"    # bouc-wen (default), generalized-bouc-wen, prandtl-ishlinskii
    dp = 1.6                           # the family's own keys (FAMILY_KEYS)
    alpha = 0.9
    beta = [0.0, 0.0032, 0.0035, -0.001, -0.0003, -0.0002, 0.0004]
    voltage_range_v = [0.0, 150.0]     # the voltages the model is valid for (default ±10 kV)
    lag_tau_s = 0.001                  # a first-order lag [s]
    dead_time_s = 0.0002               # a pure delay of the output [s]

    [model.input_map]                  # the field-dependent gain φ(U) = U + c2·U² + c3·U³
    c2_per_v = 2e-4
    c3_per_v2 = 1e-5

    [model.creep]                      # creep modes: arrays of one length
    k_um_per_v = [0.01, 0.02]
    tau_s = [1.0, 10.0]

    [model.bending]                    # the first bending mode
    freq_hz = 800.0
    damping = 0.02

    [sensor]                           # the sensor it was identified with (optional)
    offset_um = -5.9                   # its reading with the actuator at rest

References are positions relative to rest (0 V, relaxed), and the daemon records readings so:
it takes ``[sensor] offset_um`` off each one. A file with the paper's Bouc-Wen keys alone (``dp, a, b, gamma[, n]``) is a ``BoucWen``; any
other a ``Model``. Errors name the key at fault.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from piezolin import _toml as tomllib
from piezolin._native import BoucWen, GeneralizedBoucWen, Model, ParameterError, PrandtlIshlinskii

#: Each family's name in ``[model] family`` and ``identify(model=…)``, its class and keys.
FAMILIES: dict[str, tuple[type[Any], tuple[str, ...]]] = {
    "bouc-wen": (BoucWen, ("dp", "a", "b", "gamma", "n")),
    "generalized-bouc-wen": (GeneralizedBoucWen, ("dp", "alpha", "beta")),
    "prandtl-ishlinskii": (PrandtlIshlinskii, ("p0_um_per_v", "r_up_v", "r_down_v", "weight_um_per_v")),
}
DEFAULT_FAMILY = "bouc-wen"
#: The keys beside the family's: scalars in ``[model]`` and the tables ``[model.input_map]``,
#: ``[model.creep]`` and ``[model.bending]``.
MODEL_PART_KEYS = ("family", "voltage_range_v", "lag_tau_s", "dead_time_s", "input_map", "creep", "bending")
#: Every key a ``[model]`` table may hold (besides the daemon's ``mode`` and ``file``).
MODEL_KEYS = tuple(dict.fromkeys([k for _, keys in FAMILIES.values() for k in keys] + list(MODEL_PART_KEYS)))
#: The paper's Bouc-Wen keys (a file of these alone is a ``BoucWen``).
BOUC_WEN_KEYS = FAMILIES["bouc-wen"][1]

Hysteresis = BoucWen | GeneralizedBoucWen | PrandtlIshlinskii


def family_of(hysteresis: Hysteresis) -> str:
    """The family name of a hysteresis object."""
    return next(name for name, (cls, _) in FAMILIES.items() if isinstance(hysteresis, cls))


def model_dict(model: BoucWen | GeneralizedBoucWen | PrandtlIshlinskii | Model) -> dict[str, Any]:
    """The model file's ``[model]`` content: ``family`` (unless the paper's), the family's keys,
    then the model's other parts where it has them (a hysteresis alone: its family and keys)."""
    if isinstance(model, BoucWen):
        return dict(model.to_dict())
    if not isinstance(model, Model):
        return {"family": family_of(model), **model.to_dict()}
    d: dict[str, Any] = {}
    if model.family != DEFAULT_FAMILY:
        d["family"] = model.family
    d.update(model.hysteresis.to_dict())
    lo, hi = model.voltage_range_v
    if math.isfinite(lo) and math.isfinite(hi) and (lo, hi) != _DEFAULT_RANGE_V:
        d["voltage_range_v"] = [lo, hi]
    if model.lag_tau_s:
        d["lag_tau_s"] = model.lag_tau_s
    if model.dead_time_s:
        d["dead_time_s"] = model.dead_time_s
    if model.input_map is not None:
        d["input_map"] = {"c2_per_v": model.input_map[0], "c3_per_v2": model.input_map[1]}
    if model.creep:
        d["creep"] = {"k_um_per_v": [k for k, _ in model.creep], "tau_s": [t for _, t in model.creep]}
    if model.bending is not None:
        d["bending"] = {"freq_hz": model.bending[0], "damping": model.bending[1]}
    return d


#: A ``Model``'s voltage range when none is given [V].
_DEFAULT_RANGE_V = Model(BoucWen(1.0, 0.0, 1.0, 0.0)).voltage_range_v


def model_from_dict(d: dict[str, Any]) -> BoucWen | Model:
    """``model_dict`` reversed: a ``BoucWen`` when only the paper's keys are present, else a
    ``Model``. Errors name the bad key."""
    unknown = set(d) - set(MODEL_KEYS)
    if unknown:
        raise ParameterError(f"unknown key(s) in [model]: {', '.join(sorted(unknown))}")
    family = d.get("family", DEFAULT_FAMILY)
    if family not in FAMILIES:
        raise ParameterError(f"[model] family = {family!r}: must be {', '.join(FAMILIES)}")
    cls, keys = FAMILIES[family]
    others = sorted(k for name, (_, ks) in FAMILIES.items() if name != family for k in ks if k not in keys and k in d)
    if others:
        raise ParameterError(f"[model] {', '.join(others)}: not a parameter of the {family} family (family = "
                             f"{family!r} takes {', '.join(keys)})")
    hysteresis = cls.from_dict({k: d[k] for k in keys if k in d})
    if family == DEFAULT_FAMILY and set(d) <= set(BOUC_WEN_KEYS):
        return hysteresis
    creep = d.get("creep", {})
    if not isinstance(creep, dict) or (creep and set(creep) != {"k_um_per_v", "tau_s"}):
        raise ParameterError("[model.creep] needs exactly the arrays k_um_per_v and tau_s")
    k, tau = creep.get("k_um_per_v", []), creep.get("tau_s", [])
    if not (isinstance(k, list) and isinstance(tau, list) and len(k) == len(tau)):
        raise ParameterError(f"[model.creep] k_um_per_v and tau_s must be arrays of one length, got {k!r} and {tau!r}")
    bending = _pair(d, "bending", ("freq_hz", "damping"))
    input_map = _pair(d, "input_map", ("c2_per_v", "c3_per_v2"))
    range_v = d.get("voltage_range_v")
    if range_v is not None and not (isinstance(range_v, list) and len(range_v) == 2 and all(_number(x) for x in range_v)):
        raise ParameterError(f"[model] voltage_range_v must be [lo, hi] in V, got {range_v!r}")
    for name in ("lag_tau_s", "dead_time_s"):
        if name in d and not _number(d[name]):
            raise ParameterError(f"[model] {name} must be a number of seconds, got {d[name]!r}")
    try:
        return Model(hysteresis, creep=[(float(a), float(b)) for a, b in zip(k, tau)],
                     lag_tau_s=None if d.get("lag_tau_s") is None else float(d["lag_tau_s"]), bending=bending,
                     input_map=input_map, dead_time_s=float(d.get("dead_time_s", 0.0)),
                     voltage_range_v=None if range_v is None else (float(range_v[0]), float(range_v[1])))
    except (TypeError, ValueError) as e:
        raise ParameterError(f"[model] {e}") from e


def _number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _pair(d: dict[str, Any], table: str, keys: tuple[str, str]) -> tuple[float, float] | None:
    """``[model.TABLE]`` with exactly ``keys`` as a pair of numbers (None when absent)."""
    t = d.get(table)
    if t is None:
        return None
    if not isinstance(t, dict) or set(t) != set(keys) or not all(_number(t[k]) for k in keys):
        raise ParameterError(f"[model.{table}] needs exactly the numbers {' and '.join(keys)}, got {t!r}")
    return float(t[keys[0]]), float(t[keys[1]])


def read_model_table(path: str | Path) -> dict[str, Any]:
    """The ``[model]`` table of a model file as written (``ParameterError`` naming the file
    if it cannot be read, is not TOML or has no such table; unknown keys are refused by
    ``model_from_dict``, naming them)."""
    return read_model_file(path)[0]


def read_model_file(path: str | Path) -> tuple[dict[str, Any], float | None]:
    """The ``[model]`` table of a model file and its ``[sensor] offset_um`` (None if the file
    has none); ``ParameterError`` naming the file and the key at fault."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except OSError as e:
        raise ParameterError(f"cannot read the model file {path}: {e}") from e
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ParameterError(f"{path}: not valid TOML: {e}") from e
    if "model" not in data or not isinstance(data["model"], dict):
        raise ParameterError(f"{path}: no [model] table (e.g. dp, a, b, gamma)")
    unknown = set(data["model"]) - set(MODEL_KEYS)
    if unknown:
        raise ParameterError(f"{path}: unknown key(s) in [model]: {', '.join(sorted(unknown))}")
    table: dict[str, Any] = data["model"]
    return table, _sensor_offset_um(path, data.get("sensor"))


def _sensor_offset_um(path: Path, sensor: Any) -> float | None:
    if sensor is None:
        return None
    if not isinstance(sensor, dict) or set(sensor) - {"offset_um"}:
        raise ParameterError(f"{path}: [sensor] holds offset_um only, got {sensor!r}")
    if "offset_um" not in sensor:
        return None
    v = sensor["offset_um"]
    if not _number(v) or not math.isfinite(v) or abs(v) > 1e6:
        raise ParameterError(f"{path}: [sensor] offset_um = {v!r}: must be a number of µm within ±1e6")
    return float(v)


def load_model(path: str | Path) -> BoucWen | Model:
    """Reads a model file written by ``Fit.save`` (or any TOML with a ``[model]`` table): a
    ``BoucWen`` when it holds only the paper's hysteresis, else a ``Model``."""
    table = read_model_table(path)
    try:
        return model_from_dict(table)
    except ParameterError as e:
        raise ParameterError(f"{path}: {e}") from e


def model_lines(model: dict[str, Any]) -> list[str]:
    """A ``[model]`` table (``model_dict``'s, or a model file's) as the lines of a model file:
    ``[model]`` with its keys, then each sub-table (``[model.creep]``, …)."""
    lines = ["[model]"] + [f"{k} = {toml_value(v)}" for k, v in model.items() if not isinstance(v, dict)]
    for table, values in model.items():
        if isinstance(values, dict):
            lines += ["", f"[model.{table}]"] + [f"{k} = {toml_value(v)}" for k, v in values.items()]
    return lines


def toml_value(v: object) -> str:
    """A value as TOML (numbers, booleans, lists of them)."""
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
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
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    raise TypeError(f"cannot write {v!r} to TOML")
