"""What the transports (``PlantBus``, ``SocketcandServer``) need of a simulated node: each link
profile's node (``piezolin.profiles``) is one."""

from __future__ import annotations

from typing import Protocol

import can


class Node(Protocol):
    """A simulated node as the transports drive it. Times are monotonic seconds."""

    @property
    def node_id(self) -> int: ...

    @property
    def heartbeat_s(self) -> float:
        """How often ``poll`` needs calling when no frames arrive [s]."""
        ...

    def handle(self, msg: can.Message, now: float) -> list[can.Message]:
        """Frames to send in answer to ``msg`` received at ``now``."""
        ...

    def poll(self, now: float) -> list[can.Message]:
        """Frames due at ``now`` without any frame received."""
        ...

    def describe(self) -> str:
        """Where the node was left (its NMT state and what it last applied), for whoever
        watches the plant."""
        ...
