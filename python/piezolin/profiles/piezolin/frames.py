"""The piezolin profile's frames (docs/design.md §4), shared by the daemon's link and the
simulated amplifier node.

11-bit ids, node id N (default 0x10):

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

Several axes (``axes`` 2..4) need CAN FD (``fd``): the setpoint and displacement frames keep the
first axis's field and the sequence where one axis has them and append the other axes' fields
(int16 codes, int32 nm) after the sequence, zero-padded to the next FD length
(``setpoint_bytes``, ``displacement_bytes``). With ``fd`` these two tick frames are CAN FD
frames with the bit-rate switch (one axis: the classic frames' bytes); NMT, monitor, EMCY and
heartbeat stay classic CiA 301 frames.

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


#: The most axes one node drives (one setpoint and one displacement frame for all).
MAX_AXES = 4


def setpoint_bytes(axes: int, fd: bool = False) -> int:
    """The setpoint frame's payload [bytes]: ``axes`` int16 codes and the uint16 sequence
    (4 for one axis), padded to a CAN FD length with ``fd``."""
    return bits.fd_length(2 * axes + 2) if fd else 2 * axes + 2


def displacement_bytes(axes: int, fd: bool = False) -> int:
    """The displacement frame's payload [bytes]: ``axes`` int32 readings and the uint16
    sequence (6 for one axis), padded to a CAN FD length with ``fd``."""
    return bits.fd_length(4 * axes + 2) if fd else 4 * axes + 2


#: One classic axis's tick: the setpoint (95 bits) and the displacement answering it (115
#: bits), stuff bits included (``piezolin.cia301.bits``).
SETPOINT_BYTES, DISPLACEMENT_BYTES = setpoint_bytes(1), displacement_bytes(1)
TICK_BITS = bits.frame_bits(SETPOINT_BYTES) + bits.frame_bits(DISPLACEMENT_BYTES)


def fd_tick_bits(axes: int) -> list[tuple[int, int]]:
    """The tick's two CAN FD frames' worst-case ``(nominal, data)`` bits (``bits.fd_frame_bits``)."""
    return [bits.fd_frame_bits(setpoint_bytes(axes, True)), bits.fd_frame_bits(displacement_bytes(axes, True))]


class Codec:
    """Encodes and decodes the protocol's frames for one node."""

    def __init__(self, node_id: int = DEFAULT_NODE_ID, axes: int = 1, fd: bool = False) -> None:
        if not 1 <= node_id <= 0x7F:
            raise ProtocolError(f"node id must be 1..127, got {node_id}")
        if not 1 <= axes <= MAX_AXES:
            raise ProtocolError(f"{axes} axes: a node drives 1..{MAX_AXES}")
        if axes > 1 and not fd:
            raise ProtocolError(f"{axes} axes: one axis per classic frame, 2..{MAX_AXES} need CAN FD")
        self.node_id = node_id
        self.axes = axes
        self.fd = fd
        self.setpoint_id = 0x200 + node_id
        self.displacement_id = 0x180 + node_id
        self.monitor_id = 0x280 + node_id
        self.emcy_id = emcy.COB_ID + node_id
        self.heartbeat_id = nmt.HEARTBEAT_COB_ID + node_id
        more = axes - 1
        self.setpoint_bytes, self.displacement_bytes = setpoint_bytes(axes, fd), displacement_bytes(axes, fd)
        self._sp = struct.Struct(f"<hH{more}h{self.setpoint_bytes - 2 * axes - 2}x")
        self._disp = struct.Struct(f"<iH{more}i{self.displacement_bytes - 4 * axes - 2}x")
        #: The setpoint's payload written into a message's data in place: ``(buffer, 0, code₁,
        #: seq, code₂, …)`` (``Setpoint`` bytes).
        self.pack_setpoint_into = self._sp.pack_into
        #: A displacement payload's ``(nm₁, seq, nm₂, …)``, in wire order (``Displacement`` bytes).
        self.unpack_displacement = self._disp.unpack

    def message(self, arbitration_id: int, data: bytes | bytearray, tick_frame: bool = True) -> can.Message:
        """A frame: a tick frame (setpoint, displacement) of this codec's kind, CAN FD with the
        bit-rate switch or classic; any other classic."""
        fd = self.fd and tick_frame
        return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False, is_fd=fd,
                           bitrate_switch=fd)

    def encode(self, frame: Frame) -> can.Message:
        if isinstance(frame, Nmt):
            return self.message(nmt.COB_ID, nmt.command(frame.command, frame.node), tick_frame=False)
        if isinstance(frame, (Setpoint, Displacement)) and len(_values(frame)) != self.axes:
            raise ProtocolError(f"{self.axes} axes per frame, got {frame!r}")
        if isinstance(frame, Setpoint):
            first, *more = frame.codes
            return self.message(self.setpoint_id, self._sp.pack(first, frame.seq % SEQ_MODULUS, *more))
        if isinstance(frame, Displacement):
            first, *more = frame.nm
            return self.message(self.displacement_id, self._disp.pack(first, frame.seq % SEQ_MODULUS, *more))
        if isinstance(frame, Monitor):
            return self.message(self.monitor_id, struct.pack("<hB", frame.code, frame.status), tick_frame=False)
        if isinstance(frame, Emcy):
            return self.message(self.emcy_id, emcy.payload(frame.error_code, frame.register, frame.data[:5]), tick_frame=False)
        if isinstance(frame, Heartbeat):
            return self.message(self.heartbeat_id, bytes([frame.state]), tick_frame=False)
        raise ProtocolError(f"not a protocol frame: {frame!r}")

    def decode(self, msg: can.Message) -> Frame:
        """The frame in ``msg``; ``ProtocolError`` naming the problem otherwise."""
        if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            raise ProtocolError(f"id 0x{msg.arbitration_id:X}: not an 11-bit data frame")
        i, d = msg.arbitration_id, bytes(msg.data)

        def need(n: int, what: str) -> None:
            if len(d) != n:
                raise ProtocolError(f"{what} frame 0x{i:03X}: {len(d)} bytes, expected {n}")

        if i == nmt.COB_ID:
            need(2, "NMT")
            return Nmt(d[0], d[1])
        if i == self.setpoint_id:
            need(self._sp.size, "setpoint")
            first, seq, *more = self._sp.unpack(d)
            return Setpoint((first, *more), seq)
        if i == self.displacement_id:
            need(self._disp.size, "displacement")
            first, seq, *more = self._disp.unpack(d)
            return Displacement((first, *more), seq)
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

    def displacement(self, msg: can.Message) -> tuple[int, ...] | None:
        """``accept`` for a frame on the displacement id, without making the frame: its
        ``(nm₁, seq, nm₂, …)`` (``Codec.unpack_displacement``), or None when ``accept`` would
        give none (then counted as it counts). The daemon's tick reads one per tick."""
        d = msg.data
        if len(d) != self.codec.displacement_bytes or msg.is_extended_id or msg.is_error_frame \
                or msg.is_remote_frame:
            self.accept(msg)  # rejected there, counted and logged
            return None
        fields = self.codec.unpack_displacement(d)
        seq = fields[1]
        last = self._last_seq.get(Displacement)
        if last is not None:
            delta = (seq - last) % SEQ_MODULUS
            if delta == 0:
                self._reject("sequence", f"Displacement seq {seq} repeated")
                return None
            self.lost += delta - 1
        self._last_seq[Displacement] = seq
        return fields

    def reset_sequence(self) -> None:
        self._last_seq.clear()

    def _reject(self, kind: str, why: str) -> None:
        self.errors[kind] = self.errors.get(kind, 0) + 1
        now = time.monotonic()
        if now - self._last_log >= 1.0:
            self._last_log = now
            log.warning("rejected frame (%s, %d so far): %s", kind, self.error_count, why)
