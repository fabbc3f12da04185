"""The piezolin profile: frames of our own to a custom amplifier node, up to 10 kHz
(docs/design.md §4).

Per tick one setpoint frame (the DAC code and the tick's 16-bit sequence number) and the
displacement frame answering it, which echoes the sequence number of the setpoint at whose
arrival it was sampled; NMT start and stop, the amplifier's heartbeat and EMCYs as in CiA 301.

- ``frames``: the codec (``Codec``, ``Receiver``), shared by the link and the simulated node;
  ``piezolin.dbc`` beside it describes the same frames for other tools.
- ``link``: the daemon's link (``PiezolinLink``, ``SentTicks``).
- ``node``: the simulated amplifier (``PlantNode``, ``Faults``).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from typing import Any

import can

from piezolin._native import MAX_RATE_HZ, ParameterError
from piezolin.profiles import Context, PlantOption, Profile, ProfileError
from piezolin.profiles.piezolin import frames
from piezolin.profiles.piezolin.link import PiezolinLink
from piezolin.profiles.piezolin.node import Faults, PlantNode
from piezolin.sim.plant import Plant


@dataclass(frozen=True)
class Settings:
    """The link's settings: the amplifier's node id and how long it may take to come up [s]."""

    node_id: int
    startup_timeout_s: float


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
    plant_options = (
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
        return Settings(node_id=device["node_id"], startup_timeout_s=float(context.daemon["startup_timeout_s"]))

    def bits_per_tick(self, settings: Any) -> int:
        return frames.TICK_BITS

    def open_link(self, settings: Settings, prepared: Any, bus: can.BusABC, logger: can.Listener | None,
                  amp_gain: float) -> PiezolinLink:
        return PiezolinLink(bus, settings.node_id, settings.startup_timeout_s, logger)

    def make_node(self, plant: Plant | list[Plant], node_id: int, now: float, **options: Any) -> PlantNode:
        if isinstance(plant, list):
            if len(plant) != 1:
                raise ProfileError(f"the {self.name} profile's node drives one axis, not {len(plant)}")
            plant = plant[0]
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

    def demo_plant_args(self, rate_hz: float) -> list[str]:
        # Setpoints that queue up while the plant process stalls (a loaded machine) are applied
        # one tick apart, as the daemon sent them (``PlantNode.tick_s``).
        return ["--rate-hz", f"{rate_hz:g}"]


PROFILE = PiezolinProfile()
