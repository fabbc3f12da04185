"""The simulated plant as a python-can interface in the caller's process.

Registered as the ``piezolin-sim`` interface (an entry point in the ``can.interface`` group),
so a configuration selects it as it would a real adapter::

    [bus]
    interface = "piezolin-sim"
    channel = "sim"
    ideal = true        # optional: the bare hysteresis behind the DAC (``IDEAL``)
    profile = "cia401"  # optional: the link profile whose node it is (default: piezolin.profiles.DEFAULT)
    node_id = 0x20      # optional: as ``[device] node_id`` (default: the profile's)
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import can

from piezolin import profiles
from piezolin.sim.node import Node
from piezolin.sim.plant import IDEAL, Plant


class PlantBus(can.BusABC):
    """A bus with one other node on it (any ``Node``: a link profile's simulated node).

    ``send()`` hands the frame to the node, which answers at once: its answers are queued
    before ``send()`` returns, so the plant's work runs in the sender's thread and adds a few
    µs of Python to the send, instead of a second Python thread taking the GIL from the
    sender at every frame (at 10 kHz that hand-over cost tens of µs each way).
    ``_recv_internal()`` returns the queued answers. The node's own frames (heartbeats,
    monitor, EMCY) come from the node's ``poll``: every send polls it, and a receiver finding
    nothing queued polls it once every ``poll_s``, waiting for a send in between. No thread
    of its own runs, so nothing runs while nobody uses the bus; the plant catches up on the
    elapsed time at the next call, as it does between any two frames.

    ``node``: the node to talk to (default: ``profile``'s node with ``node_id`` around the
    default plant, or the ideal one with ``ideal``, see ``piezolin.profiles``; ``channels``
    plants, one per axis, their noise seeds 0, 1, …, as ``piezolin plant --channels``, their
    sensors coupled by ``coupling`` as ``--coupling`` does); ``clock``:
    the monotonic seconds the node is driven with (tests pass a fake one, with a node made at
    the same ``now``); any further keyword argument is ``BusABC``'s."""

    def __init__(self, channel: Any = "piezolin-sim", can_filters: Any = None, *, node: Node | None = None,
                 ideal: bool = False, profile: str = profiles.DEFAULT, node_id: int | None = None,
                 channels: int = 1, coupling: Any = None, clock: Callable[[], float] = time.monotonic,
                 **kwargs: Any) -> None:
        self._clock = clock
        if node is None:
            p = profiles.get(profile)
            plants = [Plant(**(IDEAL if ideal else {}), **({"seed": k} if k else {})) for k in range(channels)]
            node = p.make_node(plants[0] if channels == 1 else plants,
                               p.default_node_id if node_id is None else node_id, clock(),
                               **({} if coupling is None else {"coupling": coupling}))
        self.node = node
        self.channel = channel
        self.channel_info = f"piezolin simulated plant (node 0x{self.node.node_id:02X}) on {channel!r}"
        #: Longest time the node goes unpolled while a receiver waits [s].
        self.poll_s = min(self.node.heartbeat_s / 10.0, 0.01)
        self._answers: deque[can.Message] = deque()
        self._ready = threading.Condition()
        self._polled = clock()
        super().__init__(channel, can_filters, **kwargs)  # last, as python-can asks

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._is_shutdown:
            raise can.CanOperationError("the simulated plant's bus is shut down")
        with self._ready:
            now = self._clock()
            out = self.node.handle(msg, now)
            out += self.node.poll(now)
            self._queue(out, now)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        end = None if timeout is None else self._clock() + timeout
        with self._ready:
            while True:
                if self._answers:
                    return self._answers.popleft(), False
                now = self._clock()
                if now - self._polled >= self.poll_s:
                    self._queue(self.node.poll(now), now)
                    continue
                wait = self._polled + self.poll_s - now
                if end is not None:
                    if now >= end:
                        return None, False
                    wait = min(wait, end - now)
                self._ready.wait(wait)

    def _queue(self, answers: list[can.Message], polled_at: float) -> None:
        """Queues the node's answers (stamped with the wall-clock time of reception, as
        python-can's interfaces stamp received frames); the caller holds ``_ready``."""
        self._polled = polled_at
        if answers:
            wall = time.time()
            for m in answers:
                m.timestamp = wall
                m.channel = self.channel
            self._answers.extend(answers)
            self._ready.notify_all()

    def shutdown(self) -> None:
        with self._ready:
            self._answers.clear()
        super().shutdown()
