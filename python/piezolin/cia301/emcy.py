"""EMCY: 0x080 + N (0x1014), ``[code LE16, error register (0x1001), 5 manufacturer bytes]``."""

from __future__ import annotations

import struct
from dataclasses import dataclass

COB_ID = 0x080  # + N

NO_ERROR = 0x0000  # error reset
HEARTBEAT = 0x8130  # life guard or heartbeat error
PDO_TOO_SHORT = 0x8210  # PDO not processed due to length error
PDO_TOO_LONG = 0x8220  # PDO length exceeded
SYNC_LENGTH = 0x8240  # unexpected SYNC data length
RPDO_TIMEOUT = 0x8250  # RPDO timeout (the setpoints stopped)

MEANINGS = {
    NO_ERROR: "error reset or no error",
    HEARTBEAT: "heartbeat error",
    PDO_TOO_SHORT: "PDO not processed due to length error",
    PDO_TOO_LONG: "PDO length exceeded",
    SYNC_LENGTH: "unexpected SYNC data length",
    RPDO_TIMEOUT: "RPDO timeout",
}

# Error register bits.
REGISTER_GENERIC = 0x01
REGISTER_COMMUNICATION = 0x10


def payload(code: int, register: int, info: bytes = b"") -> bytes:
    """The EMCY payload; ``info`` fills the manufacturer bytes (zero-padded to 5)."""
    if len(info) > 5:
        raise ValueError(f"EMCY manufacturer data is at most 5 bytes, got {len(info)}")
    return struct.pack("<HB", code, register) + info.ljust(5, b"\0")


def decode(data: bytes) -> tuple[int, int, bytes]:
    """``(code, register, manufacturer bytes)``."""
    if len(data) != 8:
        raise ValueError(f"EMCY frame of {len(data)} bytes, expected 8")
    code, register = struct.unpack_from("<HB", data)
    return code, register, bytes(data[3:])


@dataclass(frozen=True)
class Emergency:
    """An EMCY as received: its error code, error register and manufacturer bytes;
    ``well_formed`` False for a frame of another length than 8 whose code was still read."""

    code: int
    register: int
    info: bytes = b"\0\0\0\0\0"
    well_formed: bool = True

    @property
    def is_error(self) -> bool:
        """Whether it reports an error (code 0x0000 is the error reset)."""
        return self.code != NO_ERROR

    def __str__(self) -> str:
        meaning = MEANINGS.get(self.code)
        return f"EMCY 0x{self.code:04X}" + (f" ({meaning})" if meaning else "")


def read(data: bytes | bytearray) -> Emergency | None:
    """The EMCY in ``data``, leniently: an 8-byte frame as ``decode`` reads it, a frame of
    another length with at least its 2-byte code as not ``well_formed`` (a node reporting an
    error badly still reports one), None when even the code is missing."""
    data = bytes(data)
    if len(data) == 8:
        code, register, info = decode(data)
        return Emergency(code, register, info)
    if len(data) < 2:
        return None
    return Emergency(int.from_bytes(data[:2], "little"), data[2] if len(data) > 2 else 0, data[3:8], False)
