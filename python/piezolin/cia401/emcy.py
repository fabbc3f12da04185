"""EMCY: 0x080 + N (0x1014), ``[code LE16, error register (0x1001), 5 manufacturer bytes]``."""

from __future__ import annotations

import struct

COB_ID = 0x080  # + N

NO_ERROR = 0x0000  # error reset
HEARTBEAT = 0x8130  # life guard or heartbeat error
PDO_TOO_SHORT = 0x8210  # PDO not processed due to length error
PDO_TOO_LONG = 0x8220  # PDO length exceeded
SYNC_LENGTH = 0x8240  # unexpected SYNC data length

MEANINGS = {
    NO_ERROR: "error reset or no error",
    HEARTBEAT: "heartbeat error",
    PDO_TOO_SHORT: "PDO not processed due to length error",
    PDO_TOO_LONG: "PDO length exceeded",
    SYNC_LENGTH: "unexpected SYNC data length",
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
