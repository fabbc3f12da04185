"""Which node the simulated plant is on the bus: the link profile it speaks.

- ``piezolin``: ``PlantNode``, the fast profile's amplifier (setpoint and displacement frames of
  our own, up to 10 kHz).
- ``cia401``: ``Cia401Device``, a standard CiA 401 analog I/O module between the daemon and the
  same amplifier and sensor (SYNC-driven PDOs, SDO configuration).
"""

from __future__ import annotations

import time
from typing import Any

from piezolin import protocol as proto
from piezolin.cia401 import device as cia401_device
from piezolin.sim.node import Node, PlantNode
from piezolin.sim.plant import Plant

PROFILES = ("piezolin", "cia401")
#: The node id each profile's simulated node takes unless told otherwise.
DEFAULT_NODE_ID = {"piezolin": proto.DEFAULT_NODE_ID, "cia401": cia401_device.DEFAULT_NODE_ID}


def check_profile(profile: str) -> str:
    """``profile`` if it is one of ``PROFILES``; ``ValueError`` naming it otherwise."""
    if profile not in PROFILES:
        raise ValueError(f"profile must be {' or '.join(PROFILES)}, got {profile!r}")
    return profile


def make_node(profile: str, plant: Plant, node_id: int | None = None, now: float | None = None,
              **options: Any) -> Node:
    """The ``profile``'s node around ``plant`` at ``node_id`` (None: the profile's default),
    started at ``now`` (monotonic seconds; None: now). ``options`` go to the node's
    constructor (``PlantNode``: ``heartbeat_s``, ``displacement_every``, ``faults``;
    ``Cia401Device``: ``eds``, ``input_um_per_count``, ``sample_after_output``, …)."""
    check_profile(profile)
    node_id = DEFAULT_NODE_ID[profile] if node_id is None else node_id
    now = time.monotonic() if now is None else now
    if profile == "cia401":
        return cia401_device.Cia401Device(plant, node_id=node_id, now=now, **options)
    return PlantNode(plant, node_id=node_id, now=now, **options)
