"""The daemon's TOML configuration: every key checked at start, unknown keys refused.

Sections: ``[bus]`` (passed to ``can.Bus`` as is), ``[device]`` (the node the daemon drives and
the link profile it speaks), ``[daemon]``, ``[amplifier]``, ``[model]``, ``[sensor]``,
``[reference]``, ``[record]``, ``[coupling]``, ``[scan]``. Errors name the key, the value and
the allowed range.

Several axes: one to ``MAX_AXES`` (the Rust loop's, 4) ``[[axis]]`` tables instead of ``[model]``, ``[sensor]`` and
``[reference]``, each with its ``name``, its ``output`` and ``input`` channels (what they number
is the profile's: a CiA 401 module's analog channels) and its own ``[axis.model]``,
``[axis.sensor]``, ``[axis.reference]`` and, over ``[amplifier]``, ``[axis.amplifier]`` (the
keys of those sections). Every axis runs in the same mode. Each axis is checked as a
single-axis configuration is, and its errors name it (``[[axis]] "y": [axis.reference] ...``).

References are positions relative to rest (the actuator at 0 V, relaxed) and readings are
recorded so: the sensor's reading at rest, ``[sensor] offset_um`` here or in the model file
(``piezolin calibrate`` writes the one it identified there), is taken off each one.

This module owns the keys' names, types and the defaults no Rust rule uses. The physical rules
of a run (the rate limit, voltage limits inside the DAC span, an invertible model, what each
reference kind needs, and their defaults) belong to the Rust loop: ``parse`` builds its
``LoopConfig`` once and turns the error's ``name`` into the ``[section] key`` it came from
(``LOOP_KEYS``). ``[device]`` belongs to the link profile it names (``piezolin.profiles``): its
keys, their defaults and checks, and the bus budget.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from piezolin import _toml as tomllib
from piezolin import busconfig, profiles
from piezolin._native import DAC_DEFAULTS, MAX_AXES, BoucWen, LoopConfig, Mode, Model, ParameterError
from piezolin.checks import BOOL, NODE_ID, NUMBER, STR, Check, num, one_of
from piezolin.cia301.bits import BudgetError
from piezolin.coupling import Coupling, read_file
from piezolin.model_file import BOUC_WEN_KEYS, MODEL_KEYS, model_from_dict, read_model_file
from piezolin.scan import SCAN_KEYS, Scan
from piezolin.scan import from_table as scan_from_table


class ConfigError(ParameterError):
    """A configuration key with a bad or unknown value."""


#: ``[device]``'s own keys; the rest are its profile's (``Profile.device_keys``).
DEVICE_KEYS: dict[str, Check] = {"profile": (lambda v: isinstance(v, str), "a profile name"), "node_id": NODE_ID}

SCHEMA: dict[str, dict[str, Check]] = {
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
        # The control socket (status, stop) of a run whose reference is not a live one.
        "socket": STR,
    },
    "amplifier": {
        "dac_full_scale_v": num(0, 1000, lo_open=True),
        "gain": num(0, 1000, lo_open=True),
        "u_min_v": num(-10_000, 0, hi_open=True),
        "u_max_v": num(0, 10_000, lo_open=True),
        "slew_v_per_s": num(0, math.inf, lo_open=True, inf_ok=True),
    },
    "model": {
        "mode": one_of("compensated", "uncompensated", "voltage"),
        "file": STR,
        # The model's own keys, inline: the paper's numbers checked here, every key by the model
        # (``piezolin.model_file``, which names a bad one).
        **{k: (lambda v: True, "a model parameter") for k in MODEL_KEYS},
        **{k: num(-1e9, 1e9) for k in BOUC_WEN_KEYS},
    },
    "sensor": {"offset_um": num(-1e6, 1e6)},
    "reference": {
        "kind": one_of("sine", "triangle", "multisine", "chirp", "file", "socket"),
        "amp": num(-1e6, 1e6),
        "freq_hz": num(0, 1e5),
        "offset": num(-1e6, 1e6),
        "phase_rad": num(-1e3, 1e3),
        "tones": (lambda v: isinstance(v, list) and len(v) > 0 and all(
                      isinstance(t, list) and len(t) == 3 and all(num(-1e6, 1e6)[0](x) for x in t) for t in v),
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
    # The first two axes' references as a scan pattern (piezolin.scan, which checks the values).
    "scan": {k: (lambda v: True, "a scan parameter") for k in (
        "kind", "range_um", "approach_s", *{key for keys in SCAN_KEYS.values() for key in keys})},
    # The axes' cross-coupling (with [[axis]] tables): the matrix, or the file `piezolin coupling` wrote.
    "coupling": {
        "matrix": (lambda v: isinstance(v, list) and all(isinstance(row, list) and all(
                       isinstance(x, (int, float)) and not isinstance(x, bool) for x in row) for row in v),
                   "rows of numbers, one per axis (e.g. [[1.0, 0.02], [0.05, 1.0]])"),
        "file": STR,
    },
}

#: The defaults of the keys no Rust rule owns (the DAC's are the Rust ``Dac``'s, the reference
#: kinds' are the Rust loop's).
DEFAULTS: dict[str, dict[str, Any]] = {
    "daemon": {
        "rate_hz": 1000.0, "safe_ramp_s": 0.2, "heartbeat_timeout_s": 0.3,
        "startup_timeout_s": 2.0, "spin_us": 50.0, "rt": False, "status_period_s": 0.5,
    },
    "amplifier": {"dac_full_scale_v": DAC_DEFAULTS["dac_full_scale_v"], "gain": DAC_DEFAULTS["amp_gain"],
                  "u_min_v": -80.0, "u_max_v": 80.0, "slew_v_per_s": math.inf},
    "model": {"mode": "compensated"},
    "sensor": {},
    "reference": {"stall_timeout_s": 5.0},
    "record": {},
    "coupling": {},
    "scan": {},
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
    **{k: ("model", k) for k in BOUC_WEN_KEYS},
}


#: An ``[[axis]]`` table's keys besides its sections (``AXIS_SECTIONS``).
AXIS_KEYS: dict[str, Check] = {
    "name": (lambda v: isinstance(v, str) and v.isidentifier(), "a name of letters, digits and _ (e.g. \"x\")"),
    "output": (lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 1, "a channel number >= 1"),
    "input": (lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 1, "a channel number >= 1"),
}
#: The sections an ``[[axis]]`` table holds as its own.
AXIS_SECTIONS = ("model", "sensor", "reference", "amplifier")
#: The ``[amplifier]`` keys every axis shares (the link's scaling of the setpoints).
SHARED_AMPLIFIER_KEYS = ("gain", "dac_full_scale_v")


@dataclass
class Axis:
    """One axis of a run: what its reference, model and amplifier are, as its loop checked them."""

    #: The ``[[axis]]`` table's name ("" for a configuration without ``[[axis]]``).
    name: str
    #: Its channels as given (the profile says what they number; None: not given).
    output: int | None
    input: int | None
    model: BoucWen | Model | None
    sensor_offset_um: float
    reference: dict[str, Any]
    amplifier: dict[str, Any]
    loop: LoopConfig


@dataclass
class Config:
    bus: dict[str, Any]
    #: ``profile`` and ``node_id`` (the driven node's), always; the profile's keys as given.
    device: dict[str, Any]
    daemon: dict[str, Any]
    record: dict[str, Any]
    #: The link profile ``[device] profile`` names.
    profile: profiles.Profile
    #: That profile's settings of the link (``Profile.settings``).
    link_settings: Any
    #: The share of ``[bus] bitrate`` the tick's frames take (worst case).
    bus_load: float
    #: Every axis, in the ``[[axis]]`` tables' order (one, unnamed, without them).
    axes: list[Axis]
    source: Path | None = None
    raw: dict[str, Any] = field(default_factory=dict)
    #: The axes' cross-coupling, removed from the references before the compensators (None:
    #: none given).
    coupling: Coupling | None = None
    #: ``[scan]``'s pattern, which the first two axes follow (None: each axis its own reference).
    scan: Scan | None = None

    # One axis's settings, the first's: a configuration without ``[[axis]]`` has no other.

    @property
    def amplifier(self) -> dict[str, Any]:
        return self.axes[0].amplifier

    @property
    def model_mode(self) -> str:
        """``compensated``, ``uncompensated`` or ``voltage``: every axis's."""
        return str(self.axes[0].loop.mode.value)

    @property
    def model(self) -> BoucWen | Model | None:
        return self.axes[0].model

    @property
    def sensor_offset_um(self) -> float:
        """The sensor's reading at rest [µm], taken off every reading (``[sensor] offset_um``
        or the model file's; 0 if neither gives one)."""
        return self.axes[0].sensor_offset_um

    @property
    def reference(self) -> dict[str, Any]:
        return self.axes[0].reference

    @property
    def loop(self) -> LoopConfig:
        """The run's settings as the real-time loop checked them."""
        return self.axes[0].loop

    @property
    def named_axes(self) -> bool:
        """Whether the configuration has ``[[axis]]`` tables (its record then has one column
        per axis for each per-axis column)."""
        return bool(self.axes and self.axes[0].name)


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
    unknown = set(data) - set(SCHEMA) - {"bus", "device", "axis"}
    if unknown:
        raise ConfigError(f"unknown section(s) [{'], ['.join(sorted(unknown))}]; allowed: [bus], [device], "
                          f"[{'], ['.join(SCHEMA)}], [[axis]]")
    if not isinstance(data.get("bus"), dict) or not data["bus"]:
        raise ConfigError("[bus] is required: the keyword arguments of can.Bus (interface, channel, ...)")
    try:
        busconfig.check(data["bus"])
    except busconfig.BusConfigError as e:
        raise ConfigError(str(e)) from e
    sections: dict[str, dict[str, Any]] = {}
    for name, schema in SCHEMA.items():
        sections[name] = {**DEFAULTS[name], **_checked(name, data.get(name, {}), schema)}
    profile, device = _device(data.get("device", {}), sections["daemon"])
    d = sections["daemon"]
    pattern = _scan(sections["scan"], data, d) if sections["scan"] else None
    axes = _axes(data, sections, base, pattern) if "axis" in data else [_axis("", None, None, sections, base)]
    if len(axes) > profile.max_axes:
        raise ConfigError(f"[[axis]]: {len(axes)} axes, but the {profile.name} profile drives "
                          f"{profile.max_axes} at most")
    first = axes[0]
    channels = tuple(profiles.AxisContext(a.name, a.output, a.input, a.amplifier) for a in axes) if first.name else ()
    context = profiles.Context(daemon=d, amplifier=first.amplifier, bus=dict(data["bus"]), base=base, axes=channels)
    try:
        settings = profile.settings(device, context)
    except profiles.ProfileError as e:
        raise ConfigError(str(e)) from e
    try:
        load_ = profile.check_budget(settings, context)
    except BudgetError as e:
        raise ConfigError(f"[daemon] rate_hz = {d['rate_hz']:g}: {e}") from e
    coupling = _coupling(sections["coupling"], axes, base) if sections["coupling"] else None
    return Config(bus=dict(data["bus"]), device=device, daemon=d, record=sections["record"], profile=profile,
                  link_settings=settings, bus_load=load_, axes=axes, source=source, raw=data, coupling=coupling,
                  scan=pattern)


def _scan(table: dict[str, Any], data: dict[str, Any], d: dict[str, Any]) -> Scan:
    """``[scan]``'s pattern at the daemon's rate (the first two ``[[axis]]`` tables follow it)."""
    if not isinstance(data.get("axis"), list) or len(data["axis"]) < 2:
        raise ConfigError("[scan]: only with two or more [[axis]] tables (the first two follow the scan: X, then Y)")
    try:
        return scan_from_table(table, float(d["rate_hz"]))
    except (ParameterError, ValueError, TypeError) as e:
        raise ConfigError(f"[scan] {e}") from e


def _coupling(c: dict[str, Any], axes: list[Axis], base: Path) -> Coupling:
    """``[coupling]``'s matrix (given, or the file ``piezolin coupling`` wrote, for these axes),
    checked for the run's axes."""
    if not axes[0].name or len(axes) < 2:
        raise ConfigError("[coupling]: only with two or more [[axis]] tables")
    if ("matrix" in c) == ("file" in c):
        raise ConfigError("[coupling]: give either matrix or file (written by `piezolin coupling`)")
    names = [a.name for a in axes]
    if "file" in c:
        try:
            file_axes, coupling = read_file(base / c["file"])
        except (OSError, ValueError) as e:
            raise ConfigError(f"[coupling] file = {c['file']!r}: {e}") from e
        if file_axes != names:
            raise ConfigError(f"[coupling] file = {c['file']!r}: its axes are {file_axes}, the [[axis]] tables' "
                              f"{names}")
    else:
        try:
            coupling = Coupling(np.array(c["matrix"], dtype=np.float64))
        except (ParameterError, ValueError) as e:
            raise ConfigError(f"[coupling] matrix = {c['matrix']!r}: {e}") from e
        if coupling.axes != len(axes):
            raise ConfigError(f"[coupling] matrix: {coupling.axes} × {coupling.axes} for the {len(axes)} axes {names}")
    if axes[0].loop.mode == Mode.VOLTAGE:
        raise ConfigError("[coupling]: the axes run in voltage mode, whose references are voltages; the decoupling "
                          "turns displacements into displacements")
    return coupling


def _axes(data: dict[str, Any], sections: dict[str, dict[str, Any]], base: Path,
          pattern: Scan | None) -> list[Axis]:
    """The ``[[axis]]`` tables' axes, each checked as a configuration of one axis is; with a
    ``pattern`` the first two follow its X and Y samples."""
    tables = data["axis"]
    if not isinstance(tables, list) or not 1 <= len(tables) <= MAX_AXES or not all(isinstance(t, dict) for t in tables):
        raise ConfigError(f"[[axis]]: 1 to {MAX_AXES} tables (one per axis), got "
                          f"{len(tables) if isinstance(tables, list) else repr(tables)}")
    shared = [s for s in ("model", "sensor", "reference") if s in data]
    if shared:
        raise ConfigError(f"[{'], ['.join(shared)}] with [[axis]] tables: give each axis its own "
                          f"[axis.{'], [axis.'.join(shared)}]")
    axes: list[Axis] = []
    for k, t in enumerate(tables):
        where = f"[[axis]] {t['name']!r}" if isinstance(t.get("name"), str) else f"[[axis]] number {k + 1}"
        try:
            own = _checked("axis", {key: v for key, v in t.items() if key not in AXIS_SECTIONS}, AXIS_KEYS)
            if "name" not in own:
                raise ConfigError("name is required (e.g. name = \"x\")")
            axis_sections = dict(sections)
            for name in AXIS_SECTIONS:
                checked = _checked(name, t.get(name, {}), SCHEMA[name])
                base_section = sections["amplifier"] if name == "amplifier" else DEFAULTS[name]
                axis_sections[name] = {**base_section, **checked}
            if pattern is not None and k < 2:
                if "reference" in t:
                    raise ConfigError(f"[axis.reference] with [scan]: the scan gives the first two axes' references "
                                      f"(X, Y); this axis is its {'XY'[k]}")
                axis_sections["reference"] = {**DEFAULTS["reference"], "kind": "file", "path": "[scan]",
                                              "values": (pattern.x_um, pattern.y_um)[k]}
            axis = _axis(own["name"], own.get("output"), own.get("input"), axis_sections, base)
        except ConfigError as e:
            raise ConfigError(f"{where}: {_in_axis(str(e))}") from e
        axes.append(axis)
    _check_axes(axes)
    return axes


def _in_axis(message: str) -> str:
    """A single-axis section's error said of the ``[[axis]]`` table's own section."""
    for name in AXIS_SECTIONS:
        message = message.replace(f"[{name}]", f"[axis.{name}]")
    return message


def _check_axes(axes: list[Axis]) -> None:
    """Names and channels differ between axes; every axis runs in the first's mode, its
    amplifier with the first's gain and DAC scale."""

    def where(a: Axis) -> str:
        return f"[[axis]] {a.name!r}"

    for key in ("name", "output", "input"):
        seen: dict[Any, int] = {}
        for number, a in enumerate(axes, start=1):
            v = getattr(a, key)
            if v is not None and v in seen:
                raise ConfigError(f"[[axis]] number {number}: {key} = {v!r}, the same as [[axis]] number {seen[v]}'s: "
                                  "each axis needs its own")
            seen[v] = number
    mode = axes[0].loop.mode
    for a in axes[1:]:
        if a.loop.mode != mode:
            raise ConfigError(f"{where(a)}: [axis.model] mode = {a.loop.mode.value!r}, but {where(axes[0])} runs "
                              f"{mode.value!r}: every axis runs in the same mode")
        for key in SHARED_AMPLIFIER_KEYS:
            if a.amplifier[key] != axes[0].amplifier[key]:
                raise ConfigError(f"{where(a)}: [axis.amplifier] {key} = {a.amplifier[key]!r}, but {where(axes[0])} "
                                  f"has {axes[0].amplifier[key]!r}: every axis's amplifier has the same {key} (the "
                                  "link scales every setpoint by it); the limits and slew rate may differ")


def _axis(name: str, output: int | None, input_: int | None, sections: dict[str, dict[str, Any]],
          base: Path) -> Axis:
    """One axis from its ``[model]``, ``[sensor]``, ``[reference]`` and ``[amplifier]``
    sections (a single-axis configuration's, or an ``[[axis]]`` table's)."""
    d, m, r = sections["daemon"], sections["model"], dict(sections["reference"])
    model, file_offset_um = _model(m, base)
    sensor_offset_um = _sensor_offset_um(sections["sensor"], file_offset_um, m.get("file"))
    _check_bending(model, d["rate_hz"])
    if "kind" not in r:
        raise ConfigError("[reference] kind is required: sine, triangle, multisine, chirp, file or socket")
    python_key = PYTHON_REFERENCE_KEYS.get(r["kind"])
    if python_key is not None and python_key not in r:
        raise ConfigError(f"[reference] kind = {r['kind']!r} needs {python_key}")
    if r["kind"] == "file" and "values" not in r:  # a scan's axis has its samples already
        r["values"] = _reference_file(base / r["path"])
    if r["kind"] == "socket" and "socket" in d:
        raise ConfigError(f"[daemon] socket = {d['socket']!r}: not with [reference] kind = \"socket\", whose socket "
                          f"([reference] socket = {r['socket']!r}) answers status and stop too; give that one only")
    if r["kind"] == "socket" and name:
        raise ConfigError("[reference] kind = \"socket\": a live reference drives a configuration of one axis "
                          "without [[axis]] tables only")
    loop = _loop({**sections, "reference": r}, model, sensor_offset_um)
    return Axis(name=name, output=output, input=input_, model=model, sensor_offset_um=sensor_offset_um,
                reference=r, amplifier=sections["amplifier"], loop=loop)


def _checked(name: str, given: Any, schema: dict[str, Check]) -> dict[str, Any]:
    """``[name]`` as given, each key known to ``schema`` and its value passing its check."""
    if not isinstance(given, dict):
        raise ConfigError(f"[{name}] must be a table")
    for key, value in given.items():
        if key not in schema:
            raise ConfigError(f"[{name}] unknown key {key!r}; allowed: {', '.join(schema)}")
        ok, text = schema[key]
        if not ok(value):
            raise ConfigError(f"[{name}] {key} = {value!r}: must be {text}")
    return dict(given)


def _device(given: Any, d: dict[str, Any]) -> tuple[profiles.Profile, dict[str, Any]]:
    """The profile ``[device]`` names and the table with its ``node_id``, every key checked
    against the profile's; the deprecated ``[daemon] node_id`` taken as ``[device] node_id``
    (with a warning)."""
    if not isinstance(given, dict):
        raise ConfigError("[device] must be a table")
    name = given.get("profile", profiles.DEFAULT)
    try:
        profile = profiles.get(name) if isinstance(name, str) else None
    except profiles.ProfileError:
        profile = None
    if profile is None:
        raise ConfigError(f"[device] profile = {name!r}: must be {' or '.join(profiles.names())}")
    schema = {**DEVICE_KEYS, **profile.device_keys}
    for key in given:
        others = [p for p in profiles.names() if key in profiles.get(p).device_keys]
        if key not in schema and others:
            raise ConfigError(f"[device] {key}: only for profile = \"{others[0]}\" (profile is \"{profile.name}\")")
    dev = {"profile": profile.name, **_checked("device", given, schema)}
    old = d.pop("node_id", None)
    if old is not None:
        if "node_id" in dev:
            raise ConfigError("[daemon] node_id and [device] node_id are both given: keep [device] node_id only")
        warnings.warn("[daemon] node_id is deprecated: write it as [device] node_id", FutureWarning, stacklevel=3)
        dev["node_id"] = old
    dev.setdefault("node_id", profile.default_node_id)
    return profile, dev


def control_socket(cfg: Config) -> tuple[str, str] | None:
    """The run's control socket (``piezolin.live``: status and stop, and moves for a live
    reference) as its ``[section] key`` and path: a socket reference's, else ``[daemon] socket``;
    None without either."""
    if cfg.reference["kind"] == "socket":
        return "[reference] socket", cfg.reference["socket"]
    if "socket" in cfg.daemon:
        return "[daemon] socket", cfg.daemon["socket"]
    return None


def safe_ramp_v_per_s(a: dict[str, Any], d: dict[str, Any]) -> float:
    """The safe stop's ramp rate [V/s] from the ``[amplifier]`` and ``[daemon]`` sections: the
    full span over ``safe_ramp_s``, or ``slew_v_per_s`` if that is slower."""
    span = max(abs(a["u_min_v"]), abs(a["u_max_v"]))
    return float(min(span / d["safe_ramp_s"], a["slew_v_per_s"]))


def _sensor_offset_um(sensor: dict[str, Any], in_file: float | None, file: str | None) -> float:
    """The sensor's reading at rest [µm]: ``[sensor] offset_um`` or the model file's, not both."""
    if in_file is not None and "offset_um" in sensor:
        raise ConfigError(f"[sensor] offset_um = {sensor['offset_um']!r} and the model file {file!r} "
                          f"([sensor] offset_um = {in_file!r}) both give the sensor's offset: keep one")
    return float(sensor.get("offset_um", 0.0 if in_file is None else in_file))


def _loop(sections: dict[str, dict[str, Any]], model: BoucWen | Model | None, sensor_offset_um: float) -> LoopConfig:
    """The loop's settings; the loop's refusal as a ``ConfigError`` naming the key."""
    d, a, r = sections["daemon"], sections["amplifier"], sections["reference"]
    try:
        return LoopConfig(
            rate_hz=d["rate_hz"], mode=getattr(Mode, sections["model"]["mode"].upper()), reference=r, model=model,
            u_min_v=a["u_min_v"], u_max_v=a["u_max_v"], slew_v_per_s=a["slew_v_per_s"],
            dac_full_scale_v=a["dac_full_scale_v"], amp_gain=a["gain"],
            ramp_v_per_s=safe_ramp_v_per_s(a, d), spin_us=d["spin_us"], sensor_offset_um=sensor_offset_um,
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


def _model(m: dict[str, Any], base: Path) -> tuple[BoucWen | Model | None, float | None]:
    """The model, and the sensor offset its file gives (None: none)."""
    inline = {k: m[k] for k in MODEL_KEYS if k in m}
    if "file" in m and inline:
        raise ConfigError("[model] give either file or inline parameters, not both")
    if "file" in m:
        return _model_file(m["file"], base)
    if not inline:
        return None, None
    try:
        return model_from_dict(inline), None
    except ParameterError as e:
        raise ConfigError(str(e) if str(e).startswith("[model]") else f"[model] {e}") from e


def _model_file(name: str, base: Path) -> tuple[BoucWen | Model, float | None]:
    """The model in file ``name`` (a ``BoucWen``, or a ``Model`` of any family or with more
    than hysteresis), the paper's values held to the ranges inline values are (the rest are
    checked by ``Model``, which names them), and the file's ``[sensor] offset_um``."""
    path = base / name
    try:
        table, offset_um = read_model_file(path)
    except ParameterError as e:
        raise ConfigError(f"[model] file = {name!r}: {e}") from e
    for key, value in table.items():
        if key not in SCHEMA["model"]:
            continue
        ok, text = SCHEMA["model"][key]
        if not ok(value):
            raise ConfigError(f"[model] file = {name!r}: {key} = {value!r} in {path}: must be {text}")
    try:
        return model_from_dict(table), offset_um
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
