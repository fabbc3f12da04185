"""The daemon's TOML configuration: every key checked at start, unknown keys refused.

Sections: ``[bus]`` (passed to ``can.Bus`` as is), ``[device]`` (the node the daemon drives and
the link profile it speaks), ``[daemon]``, ``[amplifier]``, ``[model]``, ``[reference]``,
``[record]``. Errors name the key, the value and the allowed range.

This module owns the keys' names, types and defaults. The physical rules of a run (the rate
limit, voltage limits inside the DAC span, an invertible model, what each reference kind needs)
belong to the Rust loop: ``parse`` builds its ``LoopConfig`` once and turns the error's
``name`` into the ``[section] key`` it came from (``LOOP_KEYS``). The cia401 profile's
``[device]`` keys are checked by ``piezolin.cia401.master.Link``.
"""

from __future__ import annotations

import math
import tomllib
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import numpy.typing as npt

from piezolin import busconfig, protocol
from piezolin._native import BoucWen, LoopConfig, Mode, Model, ParameterError
from piezolin.cia401 import master as cia401
from piezolin.identification import MODEL_KEYS, model_from_dict, read_model_table

#: Largest share of the bus the fast profile (setpoints and the displacements answering them) may take (docs/design.md §4).
MAX_BUS_LOAD = 0.80
#: Largest share of the bus the CiA 401 cycle (SYNC + RPDO + TPDO) may take (docs/design.md §8).
MAX_CIA401_BUS_LOAD = 0.40
#: The link profiles of ``[device] profile``: our own fast frames, or a CiA 401 I/O module.
PROFILES = ("piezolin", "cia401")
DEFAULT_NODE_ID = {"piezolin": protocol.DEFAULT_NODE_ID, "cia401": cia401.Link.node_id}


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
NODE_ID = (lambda v: isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= 127, "an integer in [1, 127]")
INT = (lambda v: isinstance(v, int) and not isinstance(v, bool), "an integer")
TABLE = (lambda v: isinstance(v, dict), "a table, e.g. { channel = 1 }")

SCHEMA: dict[str, dict[str, tuple[Check, str]]] = {
    "device": {
        "profile": (lambda v: v in PROFILES, " or ".join(PROFILES)),
        "node_id": NODE_ID,
        # The rest: the cia401 profile's (``piezolin.cia401.master.Link``, which checks the values).
        "daemon_node_id": NODE_ID,
        "eds": STR,
        "configure": BOOL,
        "output": TABLE,
        "input": TABLE,
        "sync_counter": INT,
        "sync_window_us": INT,
        "heartbeat_ms": INT,
        "consumer_heartbeat_ms": INT,
        "sample_after_output": BOOL,
        "measure_sampling": BOOL,
        "measure_step_v": num(-1000, 1000),
        "error_behaviour": INT,
        "rpdo": INT,
        "rpdo_cob_id": INT,
        "tpdo": INT,
        "tpdo_cob_id": INT,
    },
    "daemon": {
        "rate_hz": NUMBER,  # its range is the loop's rule (LoopConfig)
        # Deprecated: the node id is ``[device] node_id``; still read for the piezolin profile.
        "node_id": NODE_ID,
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
        "tones": (lambda v: isinstance(v, list) and len(v) > 0 and all(
                      isinstance(t, list) and len(t) == 3 and all(_num(-1e6, 1e6)(x) for x in t) for t in v),
                  "a non-empty list of [amp, freq_hz, phase_rad] (numbers)"),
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
    "device": {"profile": "piezolin"},
    "daemon": {
        "rate_hz": 1000.0, "safe_ramp_s": 0.2, "heartbeat_timeout_s": 0.3,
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
    #: ``profile`` and ``node_id`` (the driven node's), always; the cia401 profile's keys as given.
    device: dict[str, Any]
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
    #: The cia401 profile's link settings (None for the piezolin profile).
    cia401: cia401.Link | None = None
    #: The module's EDS, relative paths resolved against the configuration's directory
    #: (None: the simulated module's, shipped with piezolin).
    eds: Path | None = None

    @property
    def profile(self) -> str:
        return str(self.device["profile"])

    @property
    def bitrate(self) -> int:
        return int(self.bus.get("bitrate", 1_000_000))

    def bus_load(self) -> float:
        """The share of the bus the piezolin profile takes: setpoints and the displacements
        answering them."""
        return protocol.bus_load(self.daemon["rate_hz"], self.bitrate)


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
    try:
        busconfig.check(data["bus"])
    except busconfig.BusConfigError as e:
        raise ConfigError(str(e)) from e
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
    device = _device(sections["device"], d)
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
    cfg = Config(bus=dict(data["bus"]), device=device, daemon=d, amplifier=a, model_mode=m["mode"], model=model,
                 reference=r, record=sections["record"], loop=loop, source=source, raw=data)
    if cfg.profile == "cia401":
        cfg.cia401 = _cia401_link(device, d, a)
        cfg.eds = base / device["eds"] if "eds" in device else None
        try:
            cia401.check_budget(cfg.cia401, cfg.bitrate, MAX_CIA401_BUS_LOAD)
        except cia401.BudgetError as e:
            raise ConfigError(f"[daemon] rate_hz = {d['rate_hz']:g}: {e}") from e
        return cfg
    load_ = cfg.bus_load()
    if load_ > MAX_BUS_LOAD:
        raise ConfigError(
            f"[daemon] rate_hz = {d['rate_hz']:g}: the setpoints and the displacements answering them take "
            f"{100 * load_:.0f} % of the {cfg.bitrate} bit/s bus ([bus] bitrate); at most "
            f"{100 * MAX_BUS_LOAD:.0f} % is allowed"
        )
    return cfg


def _device(dev: dict[str, Any], d: dict[str, Any]) -> dict[str, Any]:
    """``[device]`` with its ``node_id``, taking the deprecated ``[daemon] node_id`` for the
    piezolin profile (with a warning)."""
    profile = dev["profile"]
    if profile == "piezolin":
        extra = sorted(set(dev) - {"profile", "node_id"})
        if extra:
            raise ConfigError(f"[device] {', '.join(extra)}: only for profile = \"cia401\" (profile is \"piezolin\")")
    old = d.pop("node_id", None)
    if old is not None:
        if "node_id" in dev:
            raise ConfigError("[daemon] node_id and [device] node_id are both given: keep [device] node_id only")
        if profile != "piezolin":
            raise ConfigError(f"[daemon] node_id: profile = \"{profile}\" takes the node id as [device] node_id")
        warnings.warn("[daemon] node_id is deprecated: write it as [device] node_id", FutureWarning, stacklevel=3)
        dev["node_id"] = old
    dev.setdefault("node_id", DEFAULT_NODE_ID[profile])
    return dev


def _cia401_link(dev: dict[str, Any], d: dict[str, Any], a: dict[str, Any]) -> cia401.Link:
    """The cia401 profile's link from ``[device]`` (values checked by ``cia401.Link``) and
    ``[daemon]``, checked against ``[daemon]`` and ``[amplifier]``."""
    table = {k: v for k, v in dev.items() if k != "daemon_node_id"}
    own = dev.get("daemon_node_id", cia401.Link.daemon_node_id)
    try:
        link = cia401.Link.from_table({**table, "startup_timeout_s": d["startup_timeout_s"]}, d["rate_hz"], own)
    except (ValueError, TypeError) as e:
        raise ConfigError(str(e) if str(e).startswith("[device]") else f"[device] {e}") from e
    if d["heartbeat_timeout_s"] * 1000.0 <= link.heartbeat_ms:
        raise ConfigError(
            f"[daemon] heartbeat_timeout_s = {d['heartbeat_timeout_s']:g}: must be longer than the module's "
            f"heartbeat period, [device] heartbeat_ms = {link.heartbeat_ms}"
        )
    span_v = max(abs(a["u_min_v"]), abs(a["u_max_v"])) / a["gain"]
    if span_v > link.output.full_scale_v:
        raise ConfigError(
            f"[amplifier] u_min_v/u_max_v: ±{span_v * a['gain']:g} V needs ±{span_v:g} V at the amplifier's input "
            f"(gain {a['gain']:g}), beyond the module's [device] output full_scale_v = {link.output.full_scale_v:g}"
        )
    return link


def safe_ramp_v_per_s(a: dict[str, Any], d: dict[str, Any]) -> float:
    """The safe stop's ramp rate [V/s] from the ``[amplifier]`` and ``[daemon]`` sections: the
    full span over ``safe_ramp_s``, or ``slew_v_per_s`` if that is slower."""
    span = max(abs(a["u_min_v"]), abs(a["u_max_v"]))
    return float(min(span / d["safe_ramp_s"], a["slew_v_per_s"]))


def _loop(sections: dict[str, dict[str, Any]], model: BoucWen | Model | None) -> LoopConfig:
    """The loop's settings; the loop's refusal as a ``ConfigError`` naming the key."""
    d, a, r = sections["daemon"], sections["amplifier"], sections["reference"]
    try:
        return LoopConfig(
            rate_hz=d["rate_hz"], mode=getattr(Mode, sections["model"]["mode"].upper()), reference=r, model=model,
            u_min_v=a["u_min_v"], u_max_v=a["u_max_v"], slew_v_per_s=a["slew_v_per_s"],
            dac_full_scale_v=a["dac_full_scale_v"], amp_gain=a["gain"],
            ramp_v_per_s=safe_ramp_v_per_s(a, d), spin_us=d["spin_us"],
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
    if "file" in m:
        return _model_file(m["file"], base)
    if not inline:
        return None
    try:
        return BoucWen.from_dict(inline)
    except ParameterError as e:
        raise ConfigError(f"[model] {e}") from e


def _model_file(name: str, base: Path) -> BoucWen | Model:
    """The model in file ``name`` (a ``BoucWen``, or a ``Model`` when it has creep or
    dynamics), its hysteresis values held to the ranges inline values are (the creep and
    dynamics values are checked by ``Model``, which names them)."""
    path = base / name
    try:
        table = read_model_table(path)
    except ParameterError as e:
        raise ConfigError(f"[model] file = {name!r}: {e}") from e
    for key, value in table.items():
        if key not in SCHEMA["model"]:
            continue
        ok, text = SCHEMA["model"][key]
        if not ok(value):
            raise ConfigError(f"[model] file = {name!r}: {key} = {value!r} in {path}: must be {text}")
    try:
        return model_from_dict(table)
    except ParameterError as e:
        raise ConfigError(f"[model] file = {name!r}: {path}: {e}") from e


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
