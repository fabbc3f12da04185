"""The piezolin profile: frames of our own to a custom amplifier node, up to 10 kHz
(docs/design.md §4).

Per tick one setpoint frame (each axis's DAC code and the tick's 16-bit sequence number) and the
displacement frame answering it, which echoes the sequence number of the setpoint at whose
arrival it was sampled; NMT start and stop, the amplifier's heartbeat and EMCYs as in CiA 301.
Up to four axes share the two tick frames over CAN FD (``[bus] fd = true``): an axis's slot in
them is its place among the ``[[axis]]`` tables.

- ``frames``: the codec (``Codec``, ``Receiver``), shared by the link and the simulated node;
  ``piezolin.dbc`` beside it describes the same frames for other tools, ``piezolin-fd.dbc``
  the CAN FD tick frames of several axes.
- ``link``: the daemon's link (``PiezolinLink``, ``SentTicks``).
- ``node``: the simulated amplifier (``PlantNode``, ``Faults``).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from typing import Any

import can

from piezolin._native import MAX_RATE_HZ, ParameterError
from piezolin.cia301 import bits
from piezolin.profiles import COUPLING_OPTION, Context, PlantOption, Profile, ProfileError
from piezolin.profiles.piezolin import frames
from piezolin.profiles.piezolin.link import PiezolinLink
from piezolin.profiles.piezolin.node import Faults, PlantNode
from piezolin.sim.plant import Plant


@dataclass(frozen=True)
class Settings:
    """The link's settings: the amplifier's node id, how long it may take to come up [s], the
    axes its tick frames carry, and whether they are CAN FD frames, with the bus's arbitration
    and data bitrates [bit/s] (``[bus] bitrate``, ``data_bitrate``)."""

    node_id: int
    startup_timeout_s: float
    axes: int = 1
    fd: bool = False
    bitrate: int = 1_000_000
    data_bitrate: int = 1_000_000


def _fd(context: Context) -> tuple[bool, int]:
    """``[bus] fd`` and ``data_bitrate`` (as ``piezolin.busconfig`` checked them; the bitrate
    when not given: no faster data phase)."""
    fd = bool(context.bus.get("fd", False))
    return fd, int(context.bus.get("data_bitrate", context.bitrate))


def _slots(context: Context) -> int:
    """The axes the tick frames carry; ``ProfileError`` for an axis whose channel is not its
    slot (its place among the ``[[axis]]`` tables)."""
    for k, ax in enumerate(context.axes, start=1):
        for key in ("output", "input"):
            given = getattr(ax, key)
            if given is not None and given != k:
                raise ProfileError(f"[[axis]] {ax.name!r}: {key} = {given}: the piezolin profile's frames carry the "
                                   f"axes in the [[axis]] order, this one in slot {k}")
    return max(1, len(context.axes))


def _window(text: str) -> tuple[float, float]:
    try:
        a, b = (float(x) for x in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected START:END in seconds, got {text!r}") from None
    return a, b


#: ``piezolin plant`` fault options and the ``Faults`` field each sets.
_FAULTS = {"drop": "drop_fraction", "corrupt": "corrupt_fraction", "heartbeat_stop_s": "heartbeat_stop_s",
           "emcy_at_s": "emcy_at_s", "dropout": "dropout"}


class PiezolinProfile(Profile):
    name = "piezolin"
    description = "frames of our own to a custom amplifier node (setpoint and displacement per tick, up to 10 kHz)"
    default_node_id = frames.DEFAULT_NODE_ID
    max_bus_load = 0.80
    tick_frames = "the setpoint and the displacement answering it"
    max_axes = frames.MAX_AXES
    plant_options = (
        COUPLING_OPTION,
        PlantOption("--heartbeat-s", {"type": float, "help": "heartbeat period in s (default 0.1)"}),
        PlantOption("--displacement-every", {"type": int, "help": "answer every Nth setpoint (default 1)"}),
        PlantOption("--rate-hz", {"type": float, "help": (
            "the daemon's rate: setpoints that queued while the plant stalled take effect one tick apart, as they "
            "were sent (default: when they are read)")}),
        PlantOption("--drop", {"type": float, "help": "fault: fraction of outgoing frames dropped"}),
        PlantOption("--corrupt", {"type": float, "help": "fault: fraction of displacement frames corrupted"}),
        PlantOption("--heartbeat-stop-s", {"type": float, "help": "fault: stop heartbeats after T s"}),
        PlantOption("--emcy-at-s", {"type": float, "help": "fault: send an EMCY at T s"}),
        PlantOption("--dropout", {"type": _window, "action": "append",
                                  "help": "fault: sensor dropout START:END s (repeatable)"}),
    )

    def settings(self, device: dict[str, Any], context: Context) -> Settings:
        axes = _slots(context)
        fd, data_bitrate = _fd(context)
        if axes > 1 and not fd:
            raise ProfileError(
                f"{axes} axes: the piezolin profile's displacement frame of {axes} axes is "
                f"{frames.displacement_bytes(axes)} bytes, more than a classic frame's 8: set [bus] fd = true "
                f"(CAN FD) and [bus] data_bitrate")
        return Settings(node_id=device["node_id"], startup_timeout_s=float(context.daemon["startup_timeout_s"]),
                        axes=axes, fd=fd, bitrate=context.bitrate, data_bitrate=data_bitrate)

    def bits_per_tick(self, settings: Settings | None) -> int:
        """Classic frames' bits per tick (with CAN FD, ``check_budget`` times its two phases)."""
        return frames.TICK_BITS

    def check_budget(self, settings: Settings | None, context: Context) -> float:
        if settings is None or not settings.fd:
            return super().check_budget(settings, context)
        return bits.check_fd_load(frames.fd_tick_bits(settings.axes), context.rate_hz, settings.bitrate,
                                  settings.data_bitrate, self.max_bus_load, self.tick_frames)

    def open_link(self, settings: Settings, prepared: Any, bus: can.BusABC, logger: can.Listener | None,
                  amp_gain: float) -> PiezolinLink:
        return PiezolinLink(bus, settings.node_id, settings.startup_timeout_s, logger, settings.axes, settings.fd)

    def make_node(self, plant: Plant | list[Plant], node_id: int, now: float, **options: Any) -> PlantNode:
        try:
            return PlantNode(plant, node_id=node_id, now=now, **options)
        except ParameterError as e:
            raise ProfileError(str(e)) from e

    def node_options(self, given: dict[str, Any], seed: int | None) -> dict[str, Any]:
        options = dict(given)
        faults = {field: options.pop(k) for k, field in _FAULTS.items() if k in options}
        options["faults"] = Faults(**faults, seed=seed or 0)
        if "rate_hz" in options:
            rate = options.pop("rate_hz")
            if not 1.0 <= rate <= MAX_RATE_HZ:
                raise ProfileError(f"--rate-hz must be in [1, {MAX_RATE_HZ:g}] Hz, got {rate}")
            options["tick_s"] = 1.0 / rate
        return options

    def demo_bus(self, rate_hz: float, axes: int) -> str:
        # Several axes: CAN FD at a data bitrate real transceivers have (5 Mbit/s carries two
        # axes up to 6.8 kHz, docs/design.md §4).
        return "fd = true\ndata_bitrate = 5000000\n" if axes > 1 else ""

    def demo_plant_args(self, rate_hz: float) -> list[str]:
        # Setpoints that queue up while the plant process stalls (a loaded machine) are applied
        # one tick apart, as the daemon sent them (``PlantNode.tick_s``).
        return ["--rate-hz", f"{rate_hz:g}"]


PROFILE = PiezolinProfile()
