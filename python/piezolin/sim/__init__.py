"""The simulated plant: offline, on the bus in-process, and as a separate process serving the
socketcand protocol on 127.0.0.1.

- ``Plant`` (``plant``): the Rust plant (DAC → HV amplifier → cantilever → sensor), ``run``
  offline.
- ``Node`` (``node``): what the transports need of a simulated node; ``make_node``: a link
  profile's node around a plant (``piezolin.profiles``: the piezolin profile's amplifier, the
  cia401 profile's I/O module).
- ``PlantBus`` (``bus``): a python-can interface, ``piezolin-sim``, with a node as the other
  party, in the caller's process.
- ``SocketcandServer`` (``socketcand``): a node behind a socketcand-protocol TCP server on
  127.0.0.1 (``piezolin plant``), for python-can's ``socketcand`` interface.
- ``PlantProcess`` (``process``): ``piezolin plant`` started as a separate process.
- ``CoupledPlant`` (``coupled``): several axes' plants whose sensors see each other's axes,
  offline.
"""

from __future__ import annotations

import time
from typing import Any

from piezolin import profiles
from piezolin.sim.bus import PlantBus
from piezolin.sim.coupled import CoupledPlant
from piezolin.sim.node import Node
from piezolin.sim.plant import IDEAL, PLANT_KEYS, Plant
from piezolin.sim.process import PlantProcess
from piezolin.sim.socketcand import LOOPBACK, SocketcandServer, format_frame, parse_send


def make_node(profile: str, plant: Plant, node_id: int | None = None, now: float | None = None,
              **options: Any) -> Node:
    """The node of the link profile named ``profile`` around ``plant`` at ``node_id`` (None: the
    profile's default), started at ``now`` (monotonic seconds; None: now). ``options`` go to the
    node (the piezolin profile's ``PlantNode``: ``heartbeat_s``, ``displacement_every``,
    ``faults``, ``tick_s``; the cia401 profile's ``Cia401Device``: ``eds``,
    ``input_um_per_count``, ``sample_after_output``, …). ``ProfileError`` for an unknown one."""
    p = profiles.get(profile)
    return p.make_node(plant, p.default_node_id if node_id is None else node_id,
                       time.monotonic() if now is None else now, **options)


__all__ = [
    "IDEAL",
    "CoupledPlant",
    "LOOPBACK",
    "PLANT_KEYS",
    "Node",
    "Plant",
    "PlantBus",
    "PlantProcess",
    "SocketcandServer",
    "format_frame",
    "make_node",
    "parse_send",
]
