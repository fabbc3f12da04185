"""The piezolin profile's frames (docs/design.md §4), shared by the daemon's link and the
simulated amplifier node.

Classic frames, 11-bit ids, node id N (default 0x10):

=================  ===========  =====================  ==========================================
frame              id           direction              payload
=================  ===========  =====================  ==========================================
NMT                0x000        daemon → amp           ``[0x01, N]`` start, ``[0x02, N]`` stop
setpoint RPDO1     0x200 + N    daemon → amp           int16 LE DAC code, uint16 LE sequence
displacement TPDO1 0x180 + N    amp/sensor → daemon    int32 LE displacement [nm], uint16 LE sequence
monitor TPDO2      0x280 + N    amp → daemon           int16 LE output-voltage code, uint8 status
EMCY               0x080 + N    amp → daemon           uint16 error code, uint8 register, 5 bytes
heartbeat          0x700 + N    amp → daemon           uint8 NMT state
=================  ===========  =====================  ==========================================

The sequence is the setpoint's tick index modulo 2¹⁶ (``SEQ_MODULUS``), and a displacement
frame echoes the sequence of the setpoint it was sampled at: it wraps after 6.5 s at 10 kHz, so
no plausible stall makes two readings with the same number ambiguous.

``Codec.decode`` rejects malformed frames (wrong length, unknown id) with ``ProtocolError``;
``Receiver`` wraps it for a live loop: it never raises, counts and logs each rejected frame, and
also rejects repeated sequence numbers while counting gaps as lost frames. An EMCY of the wrong
length with a non-zero error code is the exception: it is acted on (and counted).
"""

from __future__ import annotations

import logging
import struct
import time
from dataclasses import dataclass, field
from typing import Union

import can

from piezolin.cia301 import bits, emcy, nmt

log = logging.getLogger("piezolin.profiles.piezolin")

DEFAULT_NODE_ID = 0x10
#: Monitor status bits (see ``piezolin._native.Plant.status_bits``).
STATUS_ENABLED, STATUS_SATURATED, STATUS_OVERVOLTAGE, STATUS_WATCHDOG = 1, 2, 4, 8
#: The amplifier's emergency codes: CiA 301's over-voltage and RPDO timeout (its setpoint
#: watchdog), and two of its own (manufacturer-specific, 0xFFxx).
EMCY_OVERVOLTAGE = 0x3210
EMCY_SATURATION = 0xFF01
EMCY_WATCHDOG = emcy.RPDO_TIMEOUT
EMCY_INJECTED = 0xFF00  # fault injection
#: Sequence numbers count ticks modulo this (a uint16 on the wire).
SEQ_MODULUS = 1 << 16
#: The displacement's wire field [bits]: a signed nm count, whose ends mean "out of range".
DISPLACEMENT_BITS = 32


class ProtocolError(ValueError):
    """A frame that does not belong to the protocol or is malformed."""


@dataclass(frozen=True)
class Nmt:
    command: int
    node: int


@dataclass(frozen=True)
class Setpoint:
    codes: tuple[int, ...]
    seq: int


@dataclass(frozen=True)
class Displacement:
    nm: tuple[int, ...]
    seq: int

    @property
    def um(self) -> tuple[float, ...]:
        return tuple(v / 1000.0 for v in self.nm)


@dataclass(frozen=True)
class Monitor:
    code: int
    status: int


@dataclass(frozen=True)
class Emcy:
    error_code: int
    register: int
    data: bytes = b"\0\0\0\0\0"


@dataclass(frozen=True)
class Heartbeat:
    state: int


Frame = Union[Nmt, Setpoint, Displacement, Monitor, Emcy, Heartbeat]


#: Payload bytes of the frames sent every tick: the setpoint (int16 code, uint16 sequence)
#: and the displacement answering it (int32 nm, uint16 sequence).
SETPOINT_BYTES, DISPLACEMENT_BYTES = 4, 6


#: Worst-case bits on the bus per tick: a setpoint (95 bits) and the displacement answering it
#: (115 bits), stuff bits included (``piezolin.cia301.bits``).
TICK_BITS = bits.frame_bits(SETPOINT_BYTES) + bits.frame_bits(DISPLACEMENT_BYTES)


class Codec:
    """Encodes and decodes the protocol's frames for one node."""

    def __init__(self, node_id: int = DEFAULT_NODE_ID) -> None:
        if not 1 <= node_id <= 0x7F:
            raise ProtocolError(f"node id must be 1..127, got {node_id}")
        self.node_id = node_id
        self.setpoint_id = 0x200 + node_id
        self.displacement_id = 0x180 + node_id
        self.monitor_id = 0x280 + node_id
        self.emcy_id = emcy.COB_ID + node_id
        self.heartbeat_id = nmt.HEARTBEAT_COB_ID + node_id
        # One channel: a second int32 reading beside the 16-bit sequence would need 10 bytes.
        self._sp = struct.Struct("<hH")
        self._disp = struct.Struct("<iH")
        #: The setpoint's payload written into a message's data in place (``Setpoint`` bytes).
        self.pack_setpoint_into = self._sp.pack_into
        #: A displacement payload's ``(nm, seq)`` (``Displacement`` bytes).
        self.unpack_displacement = self._disp.unpack

    def encode(self, frame: Frame) -> can.Message:
        if isinstance(frame, Nmt):
            return _msg(nmt.COB_ID, nmt.command(frame.command, frame.node))
        if isinstance(frame, (Setpoint, Displacement)) and len(_values(frame)) != 1:
            raise ProtocolError(f"one channel per frame, got {frame!r}")
        if isinstance(frame, Setpoint):
            return _msg(self.setpoint_id, self._sp.pack(*frame.codes, frame.seq % SEQ_MODULUS))
        if isinstance(frame, Displacement):
            return _msg(self.displacement_id, self._disp.pack(*frame.nm, frame.seq % SEQ_MODULUS))
        if isinstance(frame, Monitor):
            return _msg(self.monitor_id, struct.pack("<hB", frame.code, frame.status))
        if isinstance(frame, Emcy):
            return _msg(self.emcy_id, emcy.payload(frame.error_code, frame.register, frame.data[:5]))
        if isinstance(frame, Heartbeat):
            return _msg(self.heartbeat_id, bytes([frame.state]))
        raise ProtocolError(f"not a protocol frame: {frame!r}")

    def decode(self, msg: can.Message) -> Frame:
        """The frame in ``msg``; ``ProtocolError`` naming the problem otherwise."""
        if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            raise ProtocolError(f"id 0x{msg.arbitration_id:X}: not a classic 11-bit data frame")
        i, d = msg.arbitration_id, bytes(msg.data)

        def need(n: int, what: str) -> None:
            if len(d) != n:
                raise ProtocolError(f"{what} frame 0x{i:03X}: {len(d)} bytes, expected {n}")

        if i == nmt.COB_ID:
            need(2, "NMT")
            return Nmt(d[0], d[1])
        if i == self.setpoint_id:
            need(self._sp.size, "setpoint")
            *codes, seq = self._sp.unpack(d)
            return Setpoint(tuple(codes), seq)
        if i == self.displacement_id:
            need(self._disp.size, "displacement")
            *nm, seq = self._disp.unpack(d)
            return Displacement(tuple(nm), seq)
        if i == self.monitor_id:
            need(3, "monitor")
            code, status = struct.unpack("<hB", d)
            return Monitor(code, status)
        if i == self.emcy_id:
            need(8, "EMCY")
            code, reg, info = emcy.decode(d)
            return Emcy(code, reg, info)
        if i == self.heartbeat_id:
            need(1, "heartbeat")
            return Heartbeat(d[0])
        raise ProtocolError(f"unknown id 0x{i:03X} for node 0x{self.node_id:02X}")


def _values(frame: Setpoint | Displacement) -> tuple[int, ...]:
    return frame.codes if isinstance(frame, Setpoint) else frame.nm


def _msg(arbitration_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)


@dataclass
class Receiver:
    """Decodes frames in a live loop without ever raising: rejected frames are counted by
    reason and logged (at most once a second), repeated sequence numbers are rejected and gaps
    are counted as lost frames (or ticks the sender skipped)."""

    codec: Codec
    errors: dict[str, int] = field(default_factory=dict)
    lost: int = 0
    _last_seq: dict[type, int] = field(default_factory=dict)
    _last_log: float = 0.0

    @property
    def error_count(self) -> int:
        return sum(self.errors.values())

    def accept(self, msg: can.Message) -> Frame | None:
        try:
            frame = self.codec.decode(msg)
        except ProtocolError as e:
            emcy = self._short_emcy(msg)
            if emcy is not None:
                self._reject("emcy_length", f"{e}; acted on its error code 0x{emcy.error_code:04X}")
                return emcy
            self._reject("malformed", str(e))
            return None
        if isinstance(frame, (Setpoint, Displacement)):
            last = self._last_seq.get(type(frame))
            if last is not None:
                # CAN does not reorder frames, so any step but 0 (a repeat) is a gap of lost
                # frames (or skipped ticks: the sender's sequence follows its tick index).
                delta = (frame.seq - last) % SEQ_MODULUS
                if delta == 0:
                    self._reject("sequence", f"{type(frame).__name__} seq {frame.seq} repeated")
                    return None
                self.lost += delta - 1
            self._last_seq[type(frame)] = frame.seq
        return frame

    def _short_emcy(self, msg: can.Message) -> Emcy | None:
        """An EMCY of the wrong length whose error code is there and not 0x0000: an
        amplifier reporting an error badly is still reporting one (counted as ``emcy_length``,
        read by ``piezolin.cia301.emcy.read``)."""
        if msg.arbitration_id != self.codec.emcy_id or msg.is_extended_id or msg.is_remote_frame:
            return None
        e = emcy.read(msg.data)
        if e is None or not e.is_error:
            return None
        return Emcy(e.code, e.register, e.info)

    def displacement(self, msg: can.Message) -> tuple[int, int] | None:
        """``accept`` for a frame on the displacement id, without making the frame: its
        ``(nm, seq)``, or None when ``accept`` would give none (then counted as it counts).
        The daemon's tick reads one per tick."""
        d = msg.data
        if len(d) != DISPLACEMENT_BYTES or msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            self.accept(msg)  # rejected there, counted and logged
            return None
        nm, seq = self.codec.unpack_displacement(d)
        last = self._last_seq.get(Displacement)
        if last is not None:
            delta = (seq - last) % SEQ_MODULUS
            if delta == 0:
                self._reject("sequence", f"Displacement seq {seq} repeated")
                return None
            self.lost += delta - 1
        self._last_seq[Displacement] = seq
        return nm, seq

    def reset_sequence(self) -> None:
        self._last_seq.clear()

    def _reject(self, kind: str, why: str) -> None:
        self.errors[kind] = self.errors.get(kind, 0) + 1
        now = time.monotonic()
        if now - self._last_log >= 1.0:
            self._last_log = now
            log.warning("rejected frame (%s, %d so far): %s", kind, self.error_count, why)
