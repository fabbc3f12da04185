"""The daemon's link to the amplifier: the bus, the protocol's codec and the optional CAN log.
Every frame the daemon sends or receives passes through here, and is logged here."""

from __future__ import annotations

import logging
import math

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
    and what was lost)."""

    def __init__(self, bus: can.BusABC, codec: proto.Codec, logger: can.Listener | None = None) -> None:
        self.bus = bus
        self.codec = codec
        self.rx = proto.Receiver(codec)
        self.logger = logger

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
        """The next frame received within ``timeout_s`` (logged), or None."""
        try:
            msg = self.bus.recv(timeout=timeout_s)
        except (can.CanError, OSError) as e:
            raise BusFailure(f"bus receive failed: {e}") from e
        if msg is not None:
            self._log(msg)
        return msg

    def drain(self, limit: int = 64) -> tuple[float, int, list[Event]]:
        """Whatever has arrived, without waiting (at most ``limit`` frames, so that a flood
        cannot starve the tick): the latest displacement [µm] and its sequence number (NaN,
        −1 if none), and the heartbeats and EMCYs in order."""
        y = math.nan
        seq = -1
        events: list[Event] = []
        for _ in range(limit):
            m = self.recv(0.0)
            if m is None:
                break
            f = self.rx.accept(m)
            if isinstance(f, proto.Displacement):
                y, seq = f.nm[0] / 1000.0, f.seq
            elif isinstance(f, proto.Heartbeat):
                events.append(("heartbeat", f.state))
            elif isinstance(f, proto.Emcy) and f.error_code != proto.EMCY_NO_ERROR:
                events.append(("emcy", f.error_code))
        return y, seq, events

    def close(self) -> None:
        """Stops the log (flushing it) and shuts the bus down."""
        if self.logger is not None:
            self.logger.stop()
        self.bus.shutdown()

    def _log(self, msg: can.Message) -> None:
        if self.logger is not None:
            self.logger(msg)
