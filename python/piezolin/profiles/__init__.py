"""Link profiles: how the daemon talks to the node that drives the actuator.

A profile is a package in this folder (or a third-party package that registers itself in the
``piezolin.profiles`` entry-point group, as python-can's interfaces do) whose ``PROFILE`` is a
``Profile``: it owns its ``[device]`` keys and their defaults, its bus budget, its link (start-up,
the tick's frames, the readings and events it drains, the stop, its statistics) and its
simulated node. The daemon, the configuration, the command line and the demos use a profile
through ``get(name)`` only and never name one. Adding a profile is one folder.

Built in:

- ``piezolin``: frames of our own to a custom amplifier node, up to 10 kHz.
- ``cia401``: a standard CiA 301/401 analog I/O module, SYNC-driven PDOs set up over SDO.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.metadata
import pkgutil
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import can

from piezolin.cia301 import bits

if TYPE_CHECKING:
    from piezolin.link import Link
    from piezolin.sim.node import Node
    from piezolin.sim.plant import Plant

#: The profile a configuration without ``[device] profile`` speaks.
DEFAULT = "piezolin"
#: The entry-point group third-party profiles register in (``name = "module:PROFILE"``).
ENTRY_POINT_GROUP = "piezolin.profiles"

#: A ``[device]`` key's check and the text saying what it must be.
Check = tuple[Callable[[Any], bool], str]


class ProfileError(ValueError):
    """An unknown profile, or a profile's setting that cannot be used (the message names it)."""


@dataclass(frozen=True)
class AxisContext:
    """One ``[[axis]]`` table as a profile's settings see it: its name, its channels as given
    (None: not given; what a channel number means is the profile's, e.g. a CiA 401 module's
    analog output and input) and its ``[amplifier]`` keys (``[axis.amplifier]`` over
    ``[amplifier]``)."""

    name: str
    output: int | None
    input: int | None
    amplifier: dict[str, Any]


@dataclass(frozen=True)
class Context:
    """What a profile's settings may depend on beyond ``[device]``: the other sections as
    checked (``[daemon]``, ``[amplifier]``, ``[bus]``), the configuration's directory and its
    ``[[axis]]`` tables' channels (empty for a configuration of one axis without them)."""

    daemon: dict[str, Any]
    amplifier: dict[str, Any]
    bus: dict[str, Any]
    base: Path = Path(".")
    axes: tuple[AxisContext, ...] = ()

    @property
    def rate_hz(self) -> float:
        return float(self.daemon["rate_hz"])

    @property
    def bitrate(self) -> int:
        """``[bus] bitrate`` [bit/s] (python-can's default, 1 Mbit/s, when not given)."""
        return int(self.bus.get("bitrate", 1_000_000))


@dataclass(frozen=True)
class PlantOption:
    """A ``piezolin plant`` option of one profile's simulated node: ``--flag`` and the
    ``argparse`` keyword arguments (``dest`` is the flag's name with underscores)."""

    flag: str
    kwargs: dict[str, Any] = field(default_factory=dict)

    @property
    def dest(self) -> str:
        return self.flag.removeprefix("--").replace("-", "_")


def parse_matrix(text: str) -> list[list[float]]:
    """``'1,0.02;0.05,1'`` as rows of numbers (``Coupling`` checks the matrix itself)."""
    try:
        return [[float(x) for x in row.split(",")] for row in text.split(";")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected rows of numbers, entries by ',' and rows by ';', e.g. "
                                         f"'1,0.02;0.05,1', got {text!r}") from None


#: ``piezolin plant --coupling K`` for a profile whose node drives several plants (its
#: ``make_node`` takes ``coupling``): the sensors' coupling matrix.
COUPLING_OPTION = PlantOption("--coupling", {"type": parse_matrix, "default": None, "metavar": "K", "help": (
    "with --channels N: the sensors' coupling matrix, N rows of N gains, rows by ';', e.g. "
    "'1,0.02;0.05,1' (Y's sensor reads 5 %% of X; default: none)")})


class Profile(ABC):
    """One link profile. Subclasses set the class attributes and implement the methods."""

    #: The name in ``[device] profile`` and ``--profile``.
    name: ClassVar[str]
    #: One line saying what it drives.
    description: ClassVar[str]
    #: The node id of the driven node (and of the simulated one) unless ``[device] node_id``.
    default_node_id: ClassVar[int]
    #: ``[device]`` keys beyond ``profile`` and ``node_id``, with their checks.
    device_keys: ClassVar[dict[str, Check]] = {}
    #: The largest share of ``[bus] bitrate`` the tick's frames may take.
    max_bus_load: ClassVar[float]
    #: What the tick's frames are, for the budget's message.
    tick_frames: ClassVar[str]
    #: Options of ``piezolin plant`` for this profile's simulated node.
    plant_options: ClassVar[tuple[PlantOption, ...]] = ()
    #: Whether one simulated node serves every client of a plant process (a powered module
    #: stays on the bus between runs), instead of a fresh one per client.
    node_outlives_session: ClassVar[bool] = False
    #: The most ``[[axis]]`` tables its link drives in one tick.
    max_axes: ClassVar[int] = 1

    # -- configuration ------------------------------------------------------------------------

    @abstractmethod
    def settings(self, device: dict[str, Any], context: Context) -> Any:
        """The link's settings from ``[device]`` (``node_id`` set, the other keys as given and
        type-checked by ``device_keys``); ``ProfileError`` naming the ``[section] key`` whose
        value cannot be used."""

    @abstractmethod
    def bits_per_tick(self, settings: Any) -> int:
        """Worst-case bits on the bus per tick (``piezolin.cia301.bits.frame_bits``)."""

    def check_budget(self, settings: Any, context: Context) -> float:
        """The tick's share of the bus; ``bits.BudgetError`` naming the load and the bitrate that
        would carry it when above ``max_bus_load``."""
        return bits.check_load(self.bits_per_tick(settings), context.rate_hz, context.bitrate, self.max_bus_load,
                               self.tick_frames)

    # -- the run ------------------------------------------------------------------------------

    def prepare(self, settings: Any) -> Any:
        """What the link needs that can be refused before the bus opens (a device description);
        ``piezolin.link.StartupError`` naming it. None by default."""
        return None

    @abstractmethod
    def open_link(self, settings: Any, prepared: Any, bus: can.BusABC, logger: can.Listener | None,
                  amp_gain: float) -> Link:
        """The daemon's link over the open ``bus`` (``amp_gain``: the amplifier's V/V, for
        profiles that command the amplifier's input voltage)."""

    # -- the simulated node -------------------------------------------------------------------

    @abstractmethod
    def make_node(self, plant: Plant | list[Plant], node_id: int, now: float, **options: Any) -> Node:
        """The simulated node around ``plant`` (a list: one plant per axis, at most
        ``max_axes``; ``ProfileError`` for more) at ``node_id``, started at ``now`` (monotonic
        seconds); ``options`` as ``node_options`` makes them."""

    def node_options(self, given: dict[str, Any], seed: int | None) -> dict[str, Any]:
        """``make_node`` options from the ``plant_options`` given on the command line (by
        ``dest``; ``seed``: the plant's seed, for fault injection). As given by default."""
        return dict(given)

    # -- the demos ----------------------------------------------------------------------------

    def demo_device(self, rate_hz: float) -> str:
        """The ``[device]`` table of a demo configuration against this profile's simulated
        node (``piezolin plant --profile NAME``), empty for the defaults."""
        return ""

    def demo_bus(self, rate_hz: float, axes: int) -> str:
        """Extra ``[bus]`` lines of a demo configuration of ``axes`` axes at ``rate_hz``
        against this profile's simulated node, empty for none."""
        return ""

    def demo_plant_args(self, rate_hz: float) -> list[str]:
        """Extra ``piezolin plant`` arguments for a demo run at ``rate_hz``."""
        return []


_registry: dict[str, Profile] | None = None


def _load() -> dict[str, Profile]:
    """Every profile: the packages of this folder, then the entry points."""
    global _registry
    if _registry is None:
        found: dict[str, Profile] = {}
        for info in sorted(pkgutil.iter_modules(__path__), key=lambda i: i.name):
            if info.ispkg:
                module = importlib.import_module(f"{__name__}.{info.name}")
                _add(found, getattr(module, "PROFILE"), module.__name__)
        for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
            _add(found, ep.load(), ep.value)
        _registry = found
    return _registry


def _add(found: dict[str, Profile], profile: object, where: str) -> None:
    if not isinstance(profile, Profile):
        raise ProfileError(f"{where}: PROFILE is not a piezolin.profiles.Profile")
    if profile.name in found:
        raise ProfileError(f"{where}: a profile named {profile.name!r} is already registered")
    found[profile.name] = profile


def names() -> list[str]:
    """The registered profiles' names, the default first."""
    return sorted(_load(), key=lambda n: (n != DEFAULT, n))


def get(name: str) -> Profile:
    """The profile called ``name``; ``ProfileError`` naming it and the known ones otherwise."""
    registry = _load()
    if name not in registry:
        raise ProfileError(f"unknown profile {name!r}; known: {', '.join(names())}")
    return registry[name]
