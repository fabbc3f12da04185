"""The daemon's TOML configuration: every key checked at start, unknown keys refused.

Sections: ``[bus]`` (passed to ``can.Bus`` as is), ``[daemon]``, ``[amplifier]``, ``[model]``,
``[reference]``, ``[record]``. Errors name the key, the value and the allowed range.

This module owns the keys' names, types and defaults. The physical rules of a run (the rate
limit, voltage limits inside the DAC span, an invertible model, what each reference kind needs)
belong to the Rust loop: ``parse`` builds its ``LoopConfig`` once and turns the error's
``name`` into the ``[section] key`` it came from (``LOOP_KEYS``).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import numpy.typing as npt

from piezolin import protocol
from piezolin._native import BoucWen, LoopConfig, Mode, Model, ParameterError
from piezolin.identification import MODEL_KEYS, load_model

#: Largest share of the bus the setpoint stream may take (DESIGN.md §4).
MAX_BUS_LOAD = 0.80


class ConfigError(ParameterError):
    """A configuration key with a bad or unknown value."""


Check = Callable[[Any], bool]


def _num(lo: float, hi: float, lo_open: bool = False, hi_open: bool = False, inf_ok: bool = False) -> Check:
    def ok(v: Any) -> bool:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            return False
        if math.isnan(v) or (math.isinf(v) and not inf_ok):
            return False
        return (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)

    return ok


def _range_text(lo: float, hi: float, lo_open: bool = False, hi_open: bool = False, inf_ok: bool = False) -> str:
    return f"a number in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}" + (" (inf allowed)" if inf_ok else "")


def num(lo: float, hi: float, **kw: bool) -> tuple[Check, str]:
    return _num(lo, hi, **kw), _range_text(lo, hi, **kw)


STR = (lambda v: isinstance(v, str) and v != "", "a non-empty string")
NUMBER = (lambda v: isinstance(v, (int, float)) and not isinstance(v, bool) and not math.isnan(v), "a number")
BOOL = (lambda v: isinstance(v, bool), "true or false")

SCHEMA: dict[str, dict[str, tuple[Check, str]]] = {
    "daemon": {
        "rate_hz": NUMBER,  # its range is the loop's rule (LoopConfig)
        "node_id": (lambda v: isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= 127, "an integer in [1, 127]"),
        "safe_ramp_s": num(0, 60, lo_open=True),
        "heartbeat_timeout_s": num(0, 60, lo_open=True),
        "startup_timeout_s": num(0, 60, lo_open=True),
        "spin_us": num(0, 1000),
        "rt": BOOL,
        "cpu": (lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 0, "a CPU number >= 0"),
        "status_period_s": num(0, 60, lo_open=True),
    },
    "amplifier": {
        "dac_full_scale_v": num(0, 1000, lo_open=True),
        "gain": num(0, 1000, lo_open=True),
        "u_min_v": num(-10_000, 0, hi_open=True),
        "u_max_v": num(0, 10_000, lo_open=True),
        "slew_v_per_s": num(0, math.inf, lo_open=True, inf_ok=True),
    },
    "model": {
        "mode": (lambda v: v in ("compensated", "uncompensated", "voltage"), "compensated, uncompensated or voltage"),
        "file": STR,
        **{k: num(-1e9, 1e9) for k in MODEL_KEYS},
    },
    "reference": {
        "kind": (lambda v: v in ("sine", "triangle", "multisine", "chirp", "file", "socket"),
                 "sine, triangle, multisine, chirp, file or socket"),
        "amp": num(-1e6, 1e6),
        "freq_hz": num(0, 1e5),
        "offset": num(-1e6, 1e6),
        "phase_rad": num(-1e3, 1e3),
        "tones": (lambda v: isinstance(v, list) and len(v) > 0 and all(isinstance(t, list) and len(t) == 3 for t in v),
                  "a list of [amp, freq_hz, phase_rad]"),
        "f0_hz": num(0, 1e5),
        "f1_hz": num(0, 1e5),
        "duration_s": num(0, 1e7, lo_open=True),
        "path": STR,
        "repeat": BOOL,
        "socket": STR,
        "stall_timeout_s": num(0, 3600, lo_open=True),
        "initial": num(-1e6, 1e6),
    },
    "record": {"path": STR, "can_log": STR},
}

DEFAULTS: dict[str, dict[str, Any]] = {
    "daemon": {
        "rate_hz": 1000.0, "node_id": protocol.DEFAULT_NODE_ID, "safe_ramp_s": 0.2, "heartbeat_timeout_s": 0.3,
        "startup_timeout_s": 2.0, "spin_us": 50.0, "rt": False, "status_period_s": 0.5,
    },
    "amplifier": {"dac_full_scale_v": 10.0, "gain": 10.0, "u_min_v": -80.0, "u_max_v": 80.0, "slew_v_per_s": math.inf},
    "model": {"mode": "compensated"},
    "reference": {"offset": 0.0, "phase_rad": 0.0, "repeat": False, "stall_timeout_s": 5.0, "initial": 0.0},
    "record": {},
}

#: The reference keys only Python reads (the loop is handed the samples and the socket's start).
PYTHON_REFERENCE_KEYS = {"file": "path", "socket": "socket"}

#: ``LoopConfig`` argument (an error's ``name``) -> the ``(section, key)`` it comes from.
LOOP_KEYS: dict[str, tuple[str, str]] = {
    "rate_hz": ("daemon", "rate_hz"),
    "spin_us": ("daemon", "spin_us"),
    "ramp_v_per_s": ("daemon", "safe_ramp_s"),
    "u_min_v": ("amplifier", "u_min_v"),
    "u_max_v": ("amplifier", "u_max_v"),
    "slew_v_per_s": ("amplifier", "slew_v_per_s"),
    "dac_full_scale_v": ("amplifier", "dac_full_scale_v"),
    "amp_gain": ("amplifier", "gain"),
    "mode": ("model", "mode"),
    "model": ("model", "mode"),
    **{k: ("model", k) for k in MODEL_KEYS},
}


@dataclass
class Config:
    bus: dict[str, Any]
    daemon: dict[str, Any]
    amplifier: dict[str, Any]
    model_mode: str
    model: BoucWen | Model | None
    reference: dict[str, Any]
    record: dict[str, Any]
    #: The run's settings as the real-time loop checked them.
    loop: LoopConfig
    source: Path | None = None
    raw: dict[str, Any] = field(default_factory=dict)

    def bus_load(self) -> float:
        bitrate = int(self.bus.get("bitrate", 1_000_000))
        return protocol.bus_load(self.daemon["rate_hz"], 1, bitrate)


def load(path: str | Path) -> Config:
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except OSError as e:
        raise ConfigError(f"cannot read configuration {path}: {e}") from e
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from e
    return parse(data, base=path.parent, source=path)


def parse(data: dict[str, Any], base: Path = Path("."), source: Path | None = None) -> Config:
    unknown = set(data) - set(SCHEMA) - {"bus"}
    if unknown:
        raise ConfigError(f"unknown section(s) [{'], ['.join(sorted(unknown))}]; allowed: [bus], [{'], ['.join(SCHEMA)}]")
    if not isinstance(data.get("bus"), dict) or not data["bus"]:
        raise ConfigError("[bus] is required: the keyword arguments of can.Bus (interface, channel, ...)")
    sections: dict[str, dict[str, Any]] = {}
    for name, schema in SCHEMA.items():
        given = data.get(name, {})
        if not isinstance(given, dict):
            raise ConfigError(f"[{name}] must be a table")
        for key, value in given.items():
            if key not in schema:
                raise ConfigError(f"[{name}] unknown key {key!r}; allowed: {', '.join(schema)}")
            ok, text = schema[key]
            if not ok(value):
                raise ConfigError(f"[{name}] {key} = {value!r}: must be {text}")
        sections[name] = {**DEFAULTS[name], **given}
    d, a, m, r = sections["daemon"], sections["amplifier"], sections["model"], sections["reference"]
    model = _model(m, base)
    _check_bending(model, d["rate_hz"])
    if "kind" not in r:
        raise ConfigError("[reference] kind is required: sine, triangle, multisine, chirp, file or socket")
    python_key = PYTHON_REFERENCE_KEYS.get(r["kind"])
    if python_key is not None and python_key not in r:
        raise ConfigError(f"[reference] kind = {r['kind']!r} needs {python_key}")
    if r["kind"] == "file":
        r["values"] = _reference_file(base / r["path"])
    loop = _loop(sections, model)
    cfg = Config(bus=dict(data["bus"]), daemon=d, amplifier=a, model_mode=m["mode"], model=model,
                 reference=r, record=sections["record"], loop=loop, source=source, raw=data)
    load_ = cfg.bus_load()
    if load_ > MAX_BUS_LOAD:
        raise ConfigError(
            f"[daemon] rate_hz = {d['rate_hz']:g}: the setpoint stream alone takes {100 * load_:.0f} % of the "
            f"{int(cfg.bus.get('bitrate', 1_000_000))} bit/s bus; at most {100 * MAX_BUS_LOAD:.0f} % is allowed"
        )
    return cfg


def _loop(sections: dict[str, dict[str, Any]], model: BoucWen | Model | None) -> LoopConfig:
    """The loop's settings; the loop's refusal as a ``ConfigError`` naming the key."""
    d, a, r = sections["daemon"], sections["amplifier"], sections["reference"]
    try:
        return LoopConfig(
            rate_hz=d["rate_hz"], mode=getattr(Mode, sections["model"]["mode"].upper()), reference=r, model=model,
            u_min_v=a["u_min_v"], u_max_v=a["u_max_v"], slew_v_per_s=a["slew_v_per_s"],
            dac_full_scale_v=a["dac_full_scale_v"], amp_gain=a["gain"],
            ramp_v_per_s=max(abs(a["u_min_v"]), abs(a["u_max_v"])) / d["safe_ramp_s"], spin_us=d["spin_us"],
        )
    except ParameterError as e:
        raise _loop_error(e, sections) from e


def _loop_error(e: ParameterError, sections: dict[str, dict[str, Any]]) -> ConfigError:
    """The loop's error said as the configuration key it comes from."""
    name = e.name or ""
    if name == "model":
        mode = sections["model"]["mode"]
        return ConfigError(f"[model] mode = {mode!r} needs a model: file = \"params.toml\" or inline dp, a, b, gamma")
    if name.startswith("reference."):
        section, key = "reference", name.removeprefix("reference.")
        if key not in sections["reference"]:
            return ConfigError(f"[reference] kind = {sections['reference']['kind']!r} needs {key}")
    elif name in LOOP_KEYS:
        section, key = LOOP_KEYS[name]
    else:
        return ConfigError(str(e))
    given = sections[section].get(key)
    if e.expected is not None and key == name.removeprefix("reference.") and given is not None:
        return ConfigError(f"[{section}] {key} = {given!r}: must be {e.expected}")
    return ConfigError(f"[{section}] {e}")


#: The fastest bending mode the loop can shape, as a share of its tick rate: the shaper needs
#: several samples per damped period to place its impulses.
MAX_BENDING_SHARE = 0.1


def _check_bending(model: BoucWen | Model | None, rate_hz: Any) -> None:
    if not isinstance(model, Model) or model.bending is None or not isinstance(rate_hz, (int, float)):
        return
    f = model.bending[0]
    if f > MAX_BENDING_SHARE * rate_hz:
        raise ConfigError(
            f"[model] bending mode at {f:g} Hz is above a tenth of [daemon] rate_hz = {rate_hz:g}: it cannot be "
            f"compensated at this rate; raise rate_hz to at least {f / MAX_BENDING_SHARE:g} Hz"
        )


def _model(m: dict[str, Any], base: Path) -> BoucWen | Model | None:
    inline = {k: m[k] for k in MODEL_KEYS if k in m}
    if "file" in m and inline:
        raise ConfigError("[model] give either file or inline parameters, not both")
    try:
        if "file" in m:
            return load_model(base / m["file"])
        if inline:
            return BoucWen.from_dict(inline)
    except ParameterError as e:
        raise ConfigError(f"[model] {e}") from e
    return None


def _reference_file(path: Path) -> npt.NDArray[np.float64]:
    try:
        if path.suffix == ".npy":
            v = np.load(path, allow_pickle=False)
        else:
            v = np.loadtxt(path, delimiter=",", ndmin=1)
    except (OSError, ValueError) as e:
        raise ConfigError(f"[reference] path = {str(path)!r}: {e}") from e
    v = np.asarray(v, dtype=np.float64)
    if v.ndim != 1 or v.size == 0:
        raise ConfigError(f"[reference] path = {str(path)!r}: need a non-empty 1-D series, got shape {v.shape}")
    # Non-finite samples are kept: the loop holds the last voltage on each and counts it.
    return v
