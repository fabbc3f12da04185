"""The daemon's link to the node it drives, whatever the profile: the ``Link`` every profile
implements, what a drain finds (``Reading``s, ``Heartbeat``s, ``Emergency``s), the link's
statistics, and the plumbing every link shares (the one send choke point with the CAN log,
receiving, filters at the source, python-can's log records).

A profile (``piezolin.profiles``) makes its ``Link`` for an open bus. The daemon then calls,
without knowing the profile: ``start`` (the node brought up: nothing is sent to the actuator
before), per tick ``send_setpoint(tick)`` and ``drain(budget_s)``, and at the end
``stop_node()``, ``stats()`` and ``close()``.
"""

from __future__ import annotations

import logging
import threading
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass
from typing import Any, Union

import can

from piezolin._native import Tick
from piezolin.cia301 import nmt
from piezolin.cia301.emcy import Emergency
from piezolin.readings import Readings

log = logging.getLogger("piezolin.daemon")

__all__ = [
    "BusFailure",
    "CanLogRouter",
    "Emergency",
    "Event",
    "Heartbeat",
    "Link",
    "LinkStats",
    "StartupError",
    "filter_at_source",
    "filters_at_source",
]


class BusFailure(RuntimeError):
    """Receiving from the bus failed (python-can's error in the message)."""


class StartupError(RuntimeError):
    """The node could not be brought up (exit 3): nothing was sent to the actuator. The message
    names what failed (an object and its SDO abort, a missing heartbeat, a failed send)."""


@dataclass(frozen=True)
class Heartbeat:
    """The node's heartbeat: its NMT state (``piezolin.cia301.nmt``)."""

    state: int

    @property
    def operational(self) -> bool:
        return self.state == nmt.OPERATIONAL

    def __str__(self) -> str:
        return f"NMT state 0x{self.state:02X} ({nmt.STATE_NAMES.get(self.state, 'unknown')})"


#: What a drain finds besides readings.
Event = Union[Heartbeat, Emergency]


@dataclass
class LinkStats:
    """A link's counters for the run's statistics; each profile's link extends it."""

    #: Frames of ids the link does not listen to, dropped unread (not counted where the
    #: interface filters at the source).
    frames_ignored: int = 0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def summary(self) -> str:
        """One line for ``piezolin run``'s summary."""
        return f"frames of other ids {self.frames_ignored}"


class Link(ABC):
    """One node over ``bus``, every frame sent or received logged to ``logger`` (a
    ``can.Logger``) if there is one. ``send`` is the one place frames leave through."""

    def __init__(self, bus: can.BusABC, logger: can.Listener | None = None) -> None:
        self.bus = bus
        self.logger = logger
        #: Whether ``start`` sent anything (then ``stop_node`` sends NMT stop).
        self.started = False
        self._log_lock = threading.Lock()

    @abstractmethod
    def start(self, stop_requested: Callable[[], bool]) -> bool:
        """Brings the node up (operational, ready for setpoints); ``StartupError`` naming what
        failed, nothing sent to the actuator. False, the node left as it is, if
        ``stop_requested()`` turned true while waiting."""

    @abstractmethod
    def send_setpoint(self, tick: Tick) -> None:
        """The tick's setpoint (``tick.index``, ``tick.code``, ``tick.u_v``; several axes:
        ``tick.codes``, ``tick.u_vs``) on the bus; python-can's error if a send failed."""

    @abstractmethod
    def drain(self, budget_s: float) -> tuple[list[Readings], list[Event]]:
        """Whatever has arrived, without waiting, for at most ``budget_s`` of this thread's time
        (a flood cannot starve the tick; what is left waits for the next drain): every reading in
        arrival order (``piezolin.readings.reading``; a link of several axes: a tuple of one
        per axis), and the node's heartbeats and EMCYs in order. ``BusFailure`` if receiving
        failed."""

    @abstractmethod
    def stop_node(self) -> None:
        """The last words: NMT stop once ``start`` sent anything (a failure is logged, not
        raised)."""

    @abstractmethod
    def stats(self) -> LinkStats:
        """The link's counters."""

    def close(self) -> None:
        """Stops the log (flushing it) and shuts the bus down."""
        if self.logger is not None:
            with self._log_lock:
                self.logger.stop()
        self.bus.shutdown()

    # -- the frames -------------------------------------------------------------------------

    def send(self, msg: can.Message) -> None:
        """Sends and logs ``msg``; python-can's error (``can.CanError``, ``OSError``) if the
        send failed (then nothing is logged)."""
        self.bus.send(msg)
        self.log_frame(msg)

    def send_quiet(self, msg: can.Message, what: str) -> None:
        """``send``, a failure logged as a warning naming ``what`` instead of raised (for the
        last words)."""
        try:
            self.send(msg)
        except (can.CanError, OSError) as e:
            log.warning("could not send %s: %s", what, e)

    def send_nmt(self, command: int, node_id: int) -> None:
        """An NMT command to ``node_id``; ``started`` from here on."""
        self.started = True
        self.send(can.Message(arbitration_id=nmt.COB_ID, data=nmt.command(command, node_id), is_extended_id=False))

    def recv(self, timeout_s: float) -> can.Message | None:
        """The next frame received within ``timeout_s`` (logged), or None. ``BusFailure`` if
        receiving failed (python-can raised: a lost connection, a line it cannot parse)."""
        try:
            msg = self.bus.recv(timeout=timeout_s)
        except Exception as e:  # an interface may raise anything on bad input
            raise BusFailure(f"bus receive failed: {type(e).__name__}: {_first_line(e)}") from e
        if msg is not None:
            self.log_frame(msg)
        return msg

    def log_frame(self, msg: can.Message) -> None:
        """``msg`` to the CAN log, if there is one (any thread may log); one of more than 8
        bytes as the CAN FD frame it is."""
        if self.logger is not None:
            if len(msg.data) > 8:
                msg.is_fd = True  # python-can's socketcand client drops the flag, not the bytes
            with self._log_lock:
                self.logger(msg)


def _first_line(e: Exception) -> str:
    """An error's message without the traceback some interfaces put in it (socketcand's)."""
    text = str(e).split("Traceback (most recent call last)")[0].strip()
    return text.splitlines()[0] if text else type(e).__name__


def filters_at_source(bus: can.BusABC) -> bool:
    """Whether ``bus`` applies ``can_filters`` before python-can sees the frames (its class
    implements ``_apply_filters``: socketcan in the kernel, several adapters in hardware)."""
    return type(bus)._apply_filters is not can.BusABC._apply_filters


def filter_at_source(bus: can.BusABC, ids: Iterable[int]) -> None:
    """Lets only the standard frames of ``ids`` through, where ``bus`` filters at the source
    and its configuration set no filters of its own; elsewhere the link drops the other ids
    itself (python-can would filter in ``recv`` and make ``recv(0)`` return None on a filtered
    frame as if nothing were left)."""
    if filters_at_source(bus) and bus.filters is None:
        bus.set_filters([{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids])


class CanLogRouter(logging.Handler):
    """python-can's log records during a run (those its loggers' levels let through: warnings
    and above by default), counted by kind (``counts``) and passed on to
    ``piezolin.can``: the socketcand interface's "Got incomplete message" warnings (an
    ordinary partial TCP read) at debug level, anything else at its own level.

    ``with CanLogRouter() as router:`` takes over the ``can`` logger for the block."""

    INCOMPLETE = "incomplete message"

    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.counts: dict[str, int] = {}
        self._target = logging.getLogger("piezolin.can")
        self._source = logging.getLogger("can")
        self._saved_propagate = True

    def emit(self, record: logging.LogRecord) -> None:
        text = record.getMessage()
        if self.INCOMPLETE in text.lower():
            kind = "socketcand_incomplete_read"
            record.levelno, record.levelname = logging.DEBUG, "DEBUG"
        else:
            kind = record.levelname.lower()
        self.counts[kind] = self.counts.get(kind, 0) + 1
        if self._target.isEnabledFor(record.levelno):
            self._target.handle(record)

    def __enter__(self) -> CanLogRouter:
        self._saved_propagate = self._source.propagate
        self._source.addHandler(self)
        self._source.propagate = False
        return self

    def __exit__(self, *exc: object) -> None:
        self._source.removeHandler(self)
        self._source.propagate = self._saved_propagate
