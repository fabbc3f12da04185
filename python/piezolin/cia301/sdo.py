"""SDO: abort codes with their meanings, and a transport-free SDO server (expedited and
segmented upload/download; block transfers are refused).

Frames: the client sends on 0x600 + N, the server answers on 0x580 + N, 8 bytes each:
``[command, index lo, index hi, sub, 4 data bytes]`` to start a transfer, ``[command, 7 data
bytes]`` per segment, ``[0x80, index lo, index hi, sub, abort code LE32]`` to abort.
"""

from __future__ import annotations

import struct
from typing import Protocol

REQUEST_COB_ID = 0x600  # + N, client → server
RESPONSE_COB_ID = 0x580  # + N, server → client

# Command specifiers (top 3 bits of byte 0).
_CCS_DOWNLOAD_SEGMENT, _CCS_DOWNLOAD, _CCS_UPLOAD, _CCS_UPLOAD_SEGMENT = 0, 1, 2, 3
_CS_ABORT, _CCS_BLOCK_UPLOAD, _CCS_BLOCK_DOWNLOAD = 4, 5, 6
_SCS_UPLOAD_SEGMENT, _SCS_DOWNLOAD_SEGMENT, _SCS_UPLOAD, _SCS_DOWNLOAD = 0, 1, 2, 3
_TOGGLE, _EXPEDITED, _SIZED, _LAST = 0x10, 0x02, 0x01, 0x01

ABORT_TOGGLE = 0x05030000
ABORT_TIMEOUT = 0x05040000
ABORT_COMMAND = 0x05040001
ABORT_UNSUPPORTED = 0x06010000
ABORT_WRITE_ONLY = 0x06010001
ABORT_READ_ONLY = 0x06010002
ABORT_NO_OBJECT = 0x06020000
ABORT_NOT_MAPPABLE = 0x06040041
ABORT_PDO_TOO_LONG = 0x06040042
ABORT_INCOMPATIBLE = 0x06040043
ABORT_LENGTH = 0x06070010
ABORT_LENGTH_HIGH = 0x06070012
ABORT_LENGTH_LOW = 0x06070013
ABORT_NO_SUBINDEX = 0x06090011
ABORT_VALUE = 0x06090030
ABORT_GENERAL = 0x08000000
ABORT_DEVICE_STATE = 0x08000022
ABORT_NO_DATA = 0x08000024

#: What each abort code means (CiA 301 §7.2.4.3.17), in short.
MEANINGS = {
    ABORT_TOGGLE: "toggle bit not alternated",
    ABORT_TIMEOUT: "SDO protocol timed out",
    ABORT_COMMAND: "command specifier not valid or unknown",
    ABORT_UNSUPPORTED: "unsupported access to an object",
    ABORT_WRITE_ONLY: "attempt to read a write-only object",
    ABORT_READ_ONLY: "attempt to write a read-only object",
    ABORT_NO_OBJECT: "object does not exist in the object dictionary",
    ABORT_NOT_MAPPABLE: "object cannot be mapped to the PDO",
    ABORT_PDO_TOO_LONG: "mapped objects exceed the PDO length",
    ABORT_INCOMPATIBLE: "general parameter incompatibility",
    ABORT_LENGTH: "data type does not match, length of service parameter does not match",
    ABORT_LENGTH_HIGH: "data type does not match, length of service parameter too high",
    ABORT_LENGTH_LOW: "data type does not match, length of service parameter too low",
    ABORT_NO_SUBINDEX: "sub-index does not exist",
    ABORT_VALUE: "invalid value for parameter",
    ABORT_GENERAL: "general error",
    ABORT_DEVICE_STATE: "data cannot be transferred or stored because of the present device state",
    ABORT_NO_DATA: "no data available",
}


def meaning(code: int) -> str:
    """The abort code as ``0x06020000 (object does not exist …)``."""
    return f"0x{code:08X} ({MEANINGS.get(code, 'unknown abort code')})"


class SdoAbort(Exception):
    """An SDO transfer the server refuses, with its abort code."""

    def __init__(self, code: int) -> None:
        super().__init__(meaning(code))
        self.code = code


class Dictionary(Protocol):
    """What the server reads and writes: raise ``SdoAbort`` to refuse."""

    def upload(self, index: int, sub: int) -> bytes: ...
    def check_download(self, index: int, sub: int) -> None: ...
    def download(self, index: int, sub: int, data: bytes) -> None: ...


_HEAD = struct.Struct("<BHB")


class SdoServer:
    """One SDO server channel: ``handle(request)`` returns the 8-byte response payload.

    A download is applied when its last byte has arrived; a segmented download is checked for
    a writable object at its start, so an unwritable object aborts before any segment."""

    def __init__(self, dictionary: Dictionary) -> None:
        self.dictionary = dictionary
        self._index = 0
        self._sub = 0
        self._toggle = 0
        self._upload: bytearray | None = None
        self._download: bytearray | None = None
        self._size: int | None = None

    def handle(self, request: bytes) -> bytes:
        if len(request) != 8:
            return self._abort(ABORT_COMMAND)
        ccs = request[0] >> 5
        if ccs == _CS_ABORT:
            self._upload = self._download = None
            return b""
        try:
            if ccs == _CCS_UPLOAD:
                return self._init_upload(request)
            if ccs == _CCS_UPLOAD_SEGMENT:
                return self._upload_segment(request)
            if ccs == _CCS_DOWNLOAD:
                return self._init_download(request)
            if ccs == _CCS_DOWNLOAD_SEGMENT:
                return self._download_segment(request)
            if ccs in (_CCS_BLOCK_UPLOAD, _CCS_BLOCK_DOWNLOAD):
                _, self._index, self._sub = _HEAD.unpack_from(request)
            raise SdoAbort(ABORT_COMMAND)
        except SdoAbort as e:
            self._upload = self._download = None
            return self._abort(e.code)

    def _init_upload(self, request: bytes) -> bytes:
        _, self._index, self._sub = _HEAD.unpack_from(request)
        data = self.dictionary.upload(self._index, self._sub)
        if not data:
            raise SdoAbort(ABORT_NO_DATA)
        if len(data) <= 4:
            cmd = _SCS_UPLOAD << 5 | (4 - len(data)) << 2 | _EXPEDITED | _SIZED
            return _HEAD.pack(cmd, self._index, self._sub) + data.ljust(4, b"\0")
        self._upload, self._toggle = bytearray(data), 0
        return _HEAD.pack(_SCS_UPLOAD << 5 | _SIZED, self._index, self._sub) + struct.pack("<L", len(data))

    def _upload_segment(self, request: bytes) -> bytes:
        if self._upload is None:
            raise SdoAbort(ABORT_COMMAND)
        if request[0] & _TOGGLE != self._toggle:
            raise SdoAbort(ABORT_TOGGLE)
        chunk, self._upload = self._upload[:7], self._upload[7:]
        last = not self._upload
        cmd = _SCS_UPLOAD_SEGMENT << 5 | self._toggle | (7 - len(chunk)) << 1 | (_LAST if last else 0)
        self._toggle ^= _TOGGLE
        if last:
            self._upload = None
        return bytes([cmd]) + bytes(chunk).ljust(7, b"\0")

    def _init_download(self, request: bytes) -> bytes:
        cmd, self._index, self._sub = _HEAD.unpack_from(request)
        if cmd & _EXPEDITED:
            n = 4 - (cmd >> 2 & 3) if cmd & _SIZED else 4
            self.dictionary.download(self._index, self._sub, request[4 : 4 + n])
        else:
            self.dictionary.check_download(self._index, self._sub)
            self._size = struct.unpack_from("<L", request, 4)[0] if cmd & _SIZED else None
            self._download, self._toggle = bytearray(), 0
        return _HEAD.pack(_SCS_DOWNLOAD << 5, self._index, self._sub) + bytes(4)

    def _download_segment(self, request: bytes) -> bytes:
        if self._download is None:
            raise SdoAbort(ABORT_COMMAND)
        cmd = request[0]
        if cmd & _TOGGLE != self._toggle:
            raise SdoAbort(ABORT_TOGGLE)
        self._download += request[1 : 8 - (cmd >> 1 & 7)]
        response = bytes([_SCS_DOWNLOAD_SEGMENT << 5 | self._toggle]) + bytes(7)
        self._toggle ^= _TOGGLE
        if cmd & _LAST:
            data, self._download = bytes(self._download), None
            if self._size is not None and len(data) != self._size:
                raise SdoAbort(ABORT_LENGTH)
            self.dictionary.download(self._index, self._sub, data)
        return response

    def _abort(self, code: int) -> bytes:
        return _HEAD.pack(_CS_ABORT << 5, self._index, self._sub) + struct.pack("<L", code)
