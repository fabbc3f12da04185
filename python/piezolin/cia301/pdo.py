"""PDOs: mapping entries, the configuration rules a device enforces, and packing payloads.

An RPDO n has its communication parameters at 0x1400 + n − 1 (sub 1 COB-ID, sub 2
transmission type) and its mapping at 0x1600 + n − 1 (sub 0 count, sub 1.. entries
``index << 16 | sub << 8 | bits``); a TPDO at 0x1800/0x1A00 + n − 1 (sub 3 inhibit time
[100 µs], sub 5 event timer [ms]). Rules (CiA 301): PDO parameters change only in
PRE-OPERATIONAL; the COB-ID and the mapping only while the PDO is disabled (COB-ID bit 31);
mapping entries only while sub 0 = 0, then sub 0 = count.
"""

from __future__ import annotations

from dataclasses import dataclass

from piezolin.cia301 import od, sdo

COB_ID_DISABLED = 1 << 31
COB_ID_EXTENDED = 1 << 29
#: Transmission types: 0 acyclic synchronous, 1..240 every n-th SYNC, 254/255 event-driven.
SYNC_ACYCLIC, SYNC_MAX, EVENT_MANUFACTURER, EVENT_PROFILE = 0, 240, 254, 255
MAX_BITS = 64


def is_synchronous(transmission_type: int) -> bool:
    return transmission_type <= SYNC_MAX


@dataclass(frozen=True)
class Entry:
    """One mapped object."""

    index: int
    sub: int
    bits: int

    @classmethod
    def decode(cls, value: int) -> Entry:
        return cls(value >> 16 & 0xFFFF, value >> 8 & 0xFF, value & 0xFF)

    def encode(self) -> int:
        return self.index << 16 | self.sub << 8 | self.bits

    def __str__(self) -> str:
        return f"{od.name(self.index, self.sub)} ({self.bits} bits)"


@dataclass(frozen=True)
class Pdo:
    """Where one PDO's parameters live: ``Pdo.rpdo(2)`` or ``Pdo.tpdo(2)``."""

    receive: bool
    number: int

    @classmethod
    def rpdo(cls, number: int) -> Pdo:
        return cls(True, number)

    @classmethod
    def tpdo(cls, number: int) -> Pdo:
        return cls(False, number)

    def __post_init__(self) -> None:
        if not 1 <= self.number <= 512:
            raise ValueError(f"PDO number must be 1..512, got {self.number}")

    @property
    def comm(self) -> int:
        return (od.RPDO_COMM if self.receive else od.TPDO_COMM) + self.number - 1

    @property
    def mapping(self) -> int:
        return (od.RPDO_MAP if self.receive else od.TPDO_MAP) + self.number - 1

    @property
    def label(self) -> str:
        return f"{'RPDO' if self.receive else 'TPDO'}{self.number}"

    def default_cob_id(self, node_id: int) -> int:
        """The CiA 301 pre-defined connection set (PDOs 1..4): TPDOn 0x80 + 0x100·n + N,
        RPDOn 0x100 + 0x100·n + N."""
        return (0x100 if self.receive else 0x80) + 0x100 * self.number + node_id


def find(index: int) -> Pdo | None:
    """The PDO whose communication or mapping object ``index`` is."""
    for base, receive in ((od.RPDO_COMM, True), (od.RPDO_MAP, True), (od.TPDO_COMM, False), (od.TPDO_MAP, False)):
        if base <= index < base + 0x200:
            return Pdo(receive, index - base + 1)
    return None


def entries(values: od.Values, p: Pdo) -> list[Entry]:
    n = values.number(p.mapping, 0)
    return [Entry.decode(values.number(p.mapping, s)) for s in range(1, n + 1)]


def length_bytes(mapped: list[Entry]) -> int:
    return sum(e.bits for e in mapped) // 8


def check_write(values: od.Values, index: int, sub: int, value: int, pre_operational: bool) -> None:
    """``SdoAbort`` when writing ``value`` to ``index:sub`` breaks a PDO configuration rule
    (nothing for objects that are not PDO parameters)."""
    p = find(index)
    if p is None:
        return
    if not pre_operational:
        raise sdo.SdoAbort(sdo.ABORT_DEVICE_STATE)
    cob_id = values.number(p.comm, 1)
    enabled = not cob_id & COB_ID_DISABLED
    if index == p.comm:
        if sub == 1:
            if value & COB_ID_EXTENDED:
                raise sdo.SdoAbort(sdo.ABORT_VALUE)
            if enabled and value & 0x7FF != cob_id & 0x7FF:
                raise sdo.SdoAbort(sdo.ABORT_VALUE)
            if not value & COB_ID_DISABLED and length_bytes(entries(values, p)) == 0:
                raise sdo.SdoAbort(sdo.ABORT_INCOMPATIBLE)
        elif sub == 2 and SYNC_MAX < value < EVENT_MANUFACTURER:
            raise sdo.SdoAbort(sdo.ABORT_VALUE)
        return
    if enabled:
        raise sdo.SdoAbort(sdo.ABORT_UNSUPPORTED)
    if sub == 0:
        slots = len(od.subindices(values.od, p.mapping)) - 1
        if value > slots:
            raise sdo.SdoAbort(sdo.ABORT_VALUE)
        mapped = [Entry.decode(values.number(p.mapping, s)) for s in range(1, value + 1)]
        for e in mapped:
            _check_mappable(values, p, e)
        if sum(e.bits for e in mapped) > MAX_BITS:
            raise sdo.SdoAbort(sdo.ABORT_PDO_TOO_LONG)
        return
    if values.number(p.mapping, 0) != 0:
        raise sdo.SdoAbort(sdo.ABORT_UNSUPPORTED)
    if value:
        _check_mappable(values, p, Entry.decode(value))


def _check_mappable(values: od.Values, p: Pdo, e: Entry) -> None:
    try:
        var = od.variable(values.od, e.index, e.sub)
    except od.OdError:
        raise sdo.SdoAbort(sdo.ABORT_NOT_MAPPABLE) from None
    usable = var.writable if p.receive else var.readable
    if not (var.pdo_mappable and usable and var.fixed_size and len(var) == e.bits):
        raise sdo.SdoAbort(sdo.ABORT_NOT_MAPPABLE)


def pack(values: od.Values, mapped: list[Entry]) -> bytes:
    """A TPDO's payload: the mapped values in order."""
    return b"".join(od.variable(values.od, e.index, e.sub).encode_raw(values[(e.index, e.sub)]) for e in mapped)


def unpack(values: od.Values, mapped: list[Entry], data: bytes) -> list[tuple[Entry, od.Value]]:
    """An RPDO's payload (exactly ``length_bytes(mapped)`` long) split into its values."""
    out: list[tuple[Entry, od.Value]] = []
    at = 0
    for e in mapped:
        n = e.bits // 8
        value = od.variable(values.od, e.index, e.sub).decode_raw(data[at : at + n])
        out.append((e, value if not isinstance(value, bytearray) else bytes(value)))
        at += n
    return out
