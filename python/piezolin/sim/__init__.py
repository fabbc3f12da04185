"""The simulated amplifier-and-cantilever plant: offline, on the bus in-process, and as a
separate process serving the socketcand protocol on 127.0.0.1.

- ``Plant`` (``plant``): the Rust plant (DAC → HV amplifier → cantilever → sensor), ``run``
  offline; ``Faults``: what the plant on the bus can inject.
- ``PlantNode`` (``node``): the amplifier's side of the CAN protocol around a ``Plant``,
  transport-free (``handle(msg, now)`` and ``poll(now)`` return frames to send).
- ``Node`` (``node``): what the transports need of a node; ``make_node`` (``profiles``): the
  node of a link profile, ``piezolin`` (a ``PlantNode``) or ``cia401`` (the plant behind a
  simulated CiA 401 I/O module, ``piezolin.cia401.device.Cia401Device``).
- ``PlantBus`` (``bus``): a python-can interface, ``piezolin-sim``, with a ``PlantNode`` as the
  other node, in the caller's process.
- ``SocketcandServer`` (``socketcand``): a node behind a socketcand-protocol TCP
  server on 127.0.0.1 (``piezolin plant``), for python-can's ``socketcand`` interface.
- ``PlantProcess`` (``process``): ``piezolin plant`` started as a separate process.
"""

from piezolin.sim.bus import PlantBus
from piezolin.sim.node import Node, PlantNode
from piezolin.sim.plant import IDEAL, PLANT_KEYS, Faults, Plant
from piezolin.sim.process import PlantProcess
from piezolin.sim.profiles import DEFAULT_NODE_ID, PROFILES, make_node
from piezolin.sim.socketcand import LOOPBACK, SocketcandServer, format_frame, parse_send

__all__ = [
    "DEFAULT_NODE_ID",
    "IDEAL",
    "LOOPBACK",
    "PROFILES",
    "PLANT_KEYS",
    "Faults",
    "Node",
    "Plant",
    "PlantBus",
    "PlantNode",
    "PlantProcess",
    "SocketcandServer",
    "format_frame",
    "make_node",
    "parse_send",
]
