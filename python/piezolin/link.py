"""The daemon's link to the amplifier: the bus, the protocol's codec and the optional CAN log.
Every frame the daemon sends or receives passes through here, and is logged here."""

from __future__ import annotations

import logging
import math
import time

import can

from piezolin import protocol as proto

log = logging.getLogger("piezolin.daemon")

#: What a drain found besides readings: ``("heartbeat", NMT state)`` or ``("emcy", error code)``.
Event = tuple[str, int]


class BusFailure(RuntimeError):
    """Receiving from the bus failed (python-can's error in the message)."""


class Link:
    """Frames to and from one amplifier node over ``bus``, each logged to ``logger`` (a
    ``can.Logger``) if there is one. ``rx`` decodes what arrives (and counts what it rejects
    and what was lost).

    Only the frames the daemon listens to (``listened_ids``) are taken: where the interface
    filters at the source (in the kernel or the adapter: it implements python-can's
    ``_apply_filters``) the bus is given them as ``can_filters``; elsewhere python-can would
    filter in ``recv`` and make ``recv(0)`` return None on a filtered frame as if nothing were
    left, so the other ids are dropped here instead, before any decoding."""

    def __init__(self, bus: can.BusABC, codec: proto.Codec, logger: can.Listener | None = None) -> None:
        self.bus = bus
        self.codec = codec
        self.rx = proto.Receiver(codec)
        self.logger = logger
        self.listened_ids = frozenset(listened_ids(codec))
        #: Frames of other ids dropped here (not counted where the source filters them).
        self.ignored = 0
        if filters_at_source(bus) and bus.filters is None:
            bus.set_filters([{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in sorted(self.listened_ids)])

    def send(self, frame: proto.Frame) -> None:
        """Encodes, sends and logs ``frame``; python-can's error (``can.CanError``,
        ``OSError``) if the send failed (then nothing is logged)."""
        msg = self.codec.encode(frame)
        self.bus.send(msg)
        self._log(msg)

    def send_quiet(self, frame: proto.Frame) -> None:
        """``send``, with a failure logged as a warning instead of raised (for the last words)."""
        try:
            self.send(frame)
        except (can.CanError, OSError) as e:
            log.warning("could not send %s: %s", frame, e)

    def recv(self, timeout_s: float) -> can.Message | None:
        """The next frame received within ``timeout_s`` (logged), or None. ``BusFailure`` if
        receiving failed (python-can raised: a lost connection, a line it cannot parse)."""
        try:
            msg = self.bus.recv(timeout=timeout_s)
        except Exception as e:  # an interface may raise anything on bad input
            raise BusFailure(f"bus receive failed: {type(e).__name__}: {_first_line(e)}") from e
        if msg is not None:
            self._log(msg)
        return msg

    def drain(self, budget_s: float) -> tuple[float, int, list[Event]]:
        """Whatever has arrived, without waiting, for at most ``budget_s`` of this thread's
        time (so that a flood cannot starve the tick; what is left waits for the next drain):
        the latest displacement [µm] and its sequence number (NaN, −1 if none), and the
        heartbeats and EMCYs in order."""
        y = math.nan
        seq = -1
        events: list[Event] = []
        end = time.perf_counter() + budget_s
        listened = self.listened_ids
        while True:
            m = self.recv(0.0)
            if m is None:
                break
            if m.arbitration_id not in listened or m.is_extended_id:
                self.ignored += 1
            else:
                f = self.rx.accept(m)
                if isinstance(f, proto.Displacement):
                    y, seq = f.nm[0] / 1000.0, f.seq
                elif isinstance(f, proto.Heartbeat):
                    events.append(("heartbeat", f.state))
                elif isinstance(f, proto.Emcy) and f.error_code != proto.EMCY_NO_ERROR:
                    events.append(("emcy", f.error_code))
            if time.perf_counter() >= end:
                break
        return y, seq, events

    def close(self) -> None:
        """Stops the log (flushing it) and shuts the bus down."""
        if self.logger is not None:
            self.logger.stop()
        self.bus.shutdown()

    def _log(self, msg: can.Message) -> None:
        if self.logger is not None:
            self.logger(msg)


def _first_line(e: Exception) -> str:
    """An error's message without the traceback some interfaces put in it (socketcand's)."""
    text = str(e).split("Traceback (most recent call last)")[0].strip()
    return text.splitlines()[0] if text else type(e).__name__


def listened_ids(codec: proto.Codec) -> tuple[int, ...]:
    """The ids the daemon reads: displacement, heartbeat, EMCY (and monitor, decoded and counted)."""
    return (codec.displacement_id, codec.heartbeat_id, codec.emcy_id, codec.monitor_id)


def filters_at_source(bus: can.BusABC) -> bool:
    """Whether ``bus`` applies ``can_filters`` before python-can sees the frames (its class
    implements ``_apply_filters``: socketcan in the kernel, several adapters in hardware)."""
    return type(bus)._apply_filters is not can.BusABC._apply_filters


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
