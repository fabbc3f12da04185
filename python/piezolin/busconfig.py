"""The ``[bus]`` section: the keyword arguments of ``can.Bus``, checked against the chosen
python-can interface before anything is opened.

A key is accepted if the interface's bus class names it as a parameter, or if it is one of
python-can's generic keys (``GENERIC_KEYS``, which ``BusABC`` or ``can.Bus`` take for every
interface). A parameter the class needs (no default) must be given. ``bitrate``, if given, is
a whole number of bit/s > 0, so the bus-load check can be made; so is ``data_bitrate`` (CAN
FD's data phase), which needs ``fd = true`` and is at least ``bitrate``.
"""

from __future__ import annotations

import importlib
import inspect
import math
from typing import Any

import can
import can.interfaces

#: Keys python-can takes for any interface (``can.Bus``'s own and ``BusABC``'s).
GENERIC_KEYS = frozenset({
    "interface", "channel", "bitrate", "can_filters", "receive_own_messages", "ignore_config",
    "config_context", "fd", "data_bitrate", "state",
})
#: Largest bitrate accepted [bit/s] (CAN FD data phases stay below 20 Mbit/s).
MAX_BITRATE = 100_000_000


class BusConfigError(ValueError):
    """A ``[bus]`` key with a bad or unknown value (the message names it)."""


def bus_class(interface: str) -> type[can.BusABC]:
    """The python-can bus class of ``interface`` (as ``can.Bus`` would choose it)."""
    try:
        module_name, class_name = can.interfaces.BACKENDS[interface]
    except KeyError:
        raise BusConfigError(
            f"[bus] interface = {interface!r}: not a python-can interface; known: {', '.join(sorted(can.interfaces.BACKENDS))}"
        ) from None
    try:
        return getattr(importlib.import_module(module_name), class_name)  # type: ignore[no-any-return]
    except Exception as e:  # an interface module may fail to import in any way
        raise BusConfigError(f"[bus] interface = {interface!r}: cannot be loaded: {e}") from e


def check(bus: dict[str, Any]) -> None:
    """Refuses (``BusConfigError``) a ``[bus]`` table ``can.Bus`` could not take."""
    interface = bus.get("interface")
    if not isinstance(interface, str) or not interface:
        raise BusConfigError("[bus] interface is required: the python-can interface name (socketcan, socketcand, ...)")
    for key in ("bitrate", "data_bitrate"):
        b = bus.get(key, 1)
        if isinstance(b, bool) or not isinstance(b, (int, float)) or not math.isfinite(b) or b != int(b) \
                or not 0 < b <= MAX_BITRATE:
            raise BusConfigError(f"[bus] {key} = {b!r}: must be a whole number of bit/s in (0, {MAX_BITRATE}]")
    fd = bus.get("fd", False)
    if not isinstance(fd, bool):
        raise BusConfigError(f"[bus] fd = {fd!r}: must be true (CAN FD) or false")
    if "data_bitrate" in bus:
        if not fd:
            raise BusConfigError(f"[bus] data_bitrate = {bus['data_bitrate']!r}: a CAN FD data phase, needs "
                                 "[bus] fd = true")
        if bus["data_bitrate"] < bus.get("bitrate", 1_000_000):
            raise BusConfigError(f"[bus] data_bitrate = {bus['data_bitrate']!r}: must be at least [bus] bitrate "
                                 f"({bus.get('bitrate', 1_000_000)}), the arbitration's")
    cls = bus_class(interface)
    params = inspect.signature(cls.__init__).parameters
    named = {n for n, p in params.items() if n != "self" and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)}
    unknown = sorted(set(bus) - named - GENERIC_KEYS)
    if unknown:
        raise BusConfigError(
            f"[bus] unknown key(s) {', '.join(map(repr, unknown))} for interface {interface!r}; "
            f"allowed: {', '.join(sorted(named | GENERIC_KEYS))}"
        )
    missing = [n for n in named if params[n].default is inspect.Parameter.empty and n not in bus]
    if missing:
        raise BusConfigError(f"[bus] interface {interface!r} needs {', '.join(sorted(missing))}")
