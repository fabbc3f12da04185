"""The simulated amplifier-and-cantilever plant: offline, on the bus in-process, and as a
separate process serving the socketcand protocol on 127.0.0.1.

- ``Plant`` (``plant``): the Rust plant (DAC → HV amplifier → cantilever → sensor), ``run``
  offline; ``Faults``: what the plant on the bus can inject.
- ``PlantNode`` (``node``): the amplifier's side of the CAN protocol around a ``Plant``,
  transport-free (``handle(msg, now)`` and ``poll(now)`` return frames to send).
- ``PlantBus`` (``bus``): a python-can interface, ``piezolin-sim``, with a ``PlantNode`` as the
  other node, in the caller's process.
- ``SocketcandServer`` (``socketcand``): a ``PlantNode`` behind a socketcand-protocol TCP
  server on 127.0.0.1 (``piezolin plant``), for python-can's ``socketcand`` interface.
- ``PlantProcess`` (``process``): ``piezolin plant`` started as a separate process.
"""

from piezolin.sim.bus import PlantBus
from piezolin.sim.node import PlantNode
from piezolin.sim.plant import IDEAL, PLANT_KEYS, Faults, Plant
from piezolin.sim.process import PlantProcess
from piezolin.sim.socketcand import LOOPBACK, SocketcandServer, format_frame, parse_send

__all__ = [
    "IDEAL",
    "LOOPBACK",
    "PLANT_KEYS",
    "Faults",
    "Plant",
    "PlantBus",
    "PlantNode",
    "PlantProcess",
    "SocketcandServer",
    "format_frame",
    "parse_send",
]
