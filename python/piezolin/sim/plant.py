"""The simulated plant: DAC → HV amplifier → cantilever → sensor (the Rust ``Plant``)."""

from __future__ import annotations

from piezolin import _toml as tomllib
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from piezolin._native import ParameterError
from piezolin.model_file import DEFAULT_FAMILY, FAMILIES, Hysteresis
from piezolin._native import Plant as _NativePlant

FloatArray = npt.NDArray[np.float64]

#: Keyword arguments of ``Plant``; what is left out keeps the default plant's value (the
#: Rust ``PlantParams::default``, documented there with where each value comes from).
PLANT_KEYS = tuple(_NativePlant.default_params())
_DEFAULTS = _NativePlant.default_params()
#: Settings that turn the plant into the bare hysteresis behind the DAC: the keys where the
#: Rust ``PlantParams::ideal`` differs from the default plant.
IDEAL: dict[str, Any] = {k: v for k, v in _NativePlant.ideal_params().items() if v != _DEFAULTS[k]}


class Plant:
    """The simulated plant. Keyword arguments: see ``PLANT_KEYS``; ``model`` may be any
    hysteresis family (``BoucWen``, ``GeneralizedBoucWen``, ``PrandtlIshlinskii``) or a dict of
    its parameters (with ``family``, the model file's name, unless the paper's), ``input_map``
    ``(c2_per_v, c3_per_v2)`` or a dict, ``creep`` a list of ``(gain, tau_s)`` or of
    ``{"gain":, "tau_s":}``, ``bending`` ``(freq_hz, damping)`` or a dict, or None,
    ``dead_time_s`` a pure delay of the displacement [s]. ``Plant.random(seed)`` draws a
    realistic asymmetric actuator."""

    def __init__(self, **params: Any) -> None:
        unknown = set(params) - set(PLANT_KEYS)
        if unknown:
            raise ParameterError(f"unknown plant parameter(s): {', '.join(sorted(unknown))}")
        p = dict(params)
        if isinstance(p.get("model"), dict):  # {"family": ..., the family's keys}; the paper's by default
            table = dict(p["model"])
            family = table.pop("family", DEFAULT_FAMILY)
            if family not in FAMILIES:
                raise ParameterError(f"model family = {family!r}: must be {', '.join(FAMILIES)}")
            p["model"] = FAMILIES[family][0].from_dict(table)
        if isinstance(p.get("input_map"), dict):
            p["input_map"] = (p["input_map"]["c2_per_v"], p["input_map"]["c3_per_v2"])
        if p.get("creep") is not None:
            p["creep"] = [(m["gain"], m["tau_s"]) if isinstance(m, dict) else tuple(m) for m in p["creep"]]
        if isinstance(p.get("bending"), dict):
            p["bending"] = (p["bending"]["freq_hz"], p["bending"]["damping"])
        self.params = p
        self._p = _NativePlant(**p)

    @staticmethod
    def random_params(seed: int, *, rate_hz: float = 10_000.0, range_v: float = 75.0,
                      hysteresis: Literal["generalized-bouc-wen", "plays"] | None = None) -> dict[str, Any]:
        """A random actuator's keyword arguments, drawn from realistic ranges: a field-dependent
        gain, an asymmetric generalized Bouc-Wen or asymmetric play operators (``hysteresis``:
        one of them, None: either), irregular creep 0.5–3 %/decade, a 0.2–3 ms lag, 0–3 samples
        of dead time at ``rate_hz``, a bending mode from 300 Hz to a tenth of ``rate_hz``, 1–20
        nm of noise, sized for ±``range_v`` [V]; deterministic per ``seed``
        (``piezolin_sim::RandomActuator``)."""
        return _NativePlant.random_params(seed, rate_hz=rate_hz, range_v=range_v, hysteresis=hysteresis)

    @classmethod
    def random(cls, seed: int, *, rate_hz: float = 10_000.0, range_v: float = 75.0,
               hysteresis: Literal["generalized-bouc-wen", "plays"] | None = None, **overrides: Any) -> Plant:
        """The random actuator of ``random_params`` (``overrides`` replace its values)."""
        return cls(**{**cls.random_params(seed, rate_hz=rate_hz, range_v=range_v, hysteresis=hysteresis),
                      **overrides})

    @classmethod
    def from_toml(cls, path: str | Path, **overrides: Any) -> Plant:
        """Reads a ``[plant]`` table (keys as the keyword arguments, ``[plant.model]``,
        ``[plant.input_map]``, ``[[plant.creep]]``, ``[plant.bending]``)."""
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text())
        except tomllib.TOMLDecodeError as e:
            raise ParameterError(f"{path}: not valid TOML: {e}") from e
        table = data.get("plant")
        if not isinstance(table, dict):
            raise ParameterError(f"{path}: no [plant] table")
        try:
            return cls(**{**table, **overrides})
        except ParameterError as e:
            raise ParameterError(f"{path}: {e}") from e

    def run(self, u_v: npt.ArrayLike, fs: float) -> FloatArray:
        """Offline: each voltage [V] held for 1/fs [s] as a DAC code; sensor readings [µm]."""
        return self._p.run(u_v, fs)

    def step(self, u_v: float, dt_s: float) -> float:
        """One sample of voltage [V] held for dt_s [s]; the sensor reading [µm]."""
        return self._p.step(u_v, dt_s)

    @property
    def native(self) -> _NativePlant:
        return self._p

    @property
    def voltage_v(self) -> float:
        return self._p.voltage_v

    @property
    def y_true_um(self) -> float:
        return self._p.y_true_um

    @property
    def true_model(self) -> Hysteresis:
        """The plant's true hysteresis (at rest)."""
        return self._p.model
