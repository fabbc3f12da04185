"""Object dictionary: the CiA 301 communication objects, loading an EDS with ``canopen``, and a
device's values with the SDO access checks that do not depend on the object."""

from __future__ import annotations

from pathlib import Path

from canopen.objectdictionary import ObjectDictionary, ODArray, ODRecord, ODVariable, import_od

from piezolin.cia301 import sdo

# CiA 301 communication objects.
DEVICE_TYPE = 0x1000
ERROR_REGISTER = 0x1001
COB_ID_SYNC = 0x1005
CYCLE_PERIOD = 0x1006  # µs
SYNC_WINDOW = 0x1007  # µs
DEVICE_NAME = 0x1008
COB_ID_EMCY = 0x1014
CONSUMER_HEARTBEAT = 0x1016  # entries node << 16 | ms
PRODUCER_HEARTBEAT = 0x1017  # ms
IDENTITY = 0x1018
SYNC_OVERFLOW = 0x1019  # 0 = SYNC without counter, 2..240
ERROR_BEHAVIOUR = 0x1029  # sub 1: communication error
RPDO_COMM = 0x1400  # + PDO number - 1
RPDO_MAP = 0x1600
TPDO_COMM = 0x1800
TPDO_MAP = 0x1A00

#: 0x1029 sub 1 values: what a communication error does to the NMT state.
ERROR_TO_PRE_OPERATIONAL, ERROR_NO_CHANGE, ERROR_TO_STOPPED = 0, 1, 2

Value = int | float | str | bytes


class OdError(ValueError):
    """An EDS that cannot be read or lacks an object the profile needs."""


def name(index: int, sub: int) -> str:
    """An object as ``0x6411:01``."""
    return f"0x{index:04X}:{sub:02X}"


def load(eds: str | Path, node_id: int) -> ObjectDictionary:
    """The object dictionary in the EDS file ``eds`` with ``$NODEID`` = ``node_id``."""
    path = Path(eds)
    if not path.is_file():
        raise OdError(f"EDS {path}: no such file")
    try:
        return import_od(str(path), node_id)
    except Exception as e:  # canopen raises configparser, ValueError and its own errors
        raise OdError(f"EDS {path}: cannot be read ({e})") from e


def variable(od: ObjectDictionary, index: int, sub: int) -> ODVariable:
    """The entry at ``index:sub``; ``OdError`` naming it when the dictionary lacks it."""
    if index not in od:
        raise OdError(f"the object dictionary has no object 0x{index:04X}")
    obj = od[index]
    if isinstance(obj, ODVariable):
        if sub != 0:
            raise OdError(f"the object dictionary has no {name(index, sub)} (0x{index:04X} is a single value)")
        return obj
    if sub not in obj.subindices:
        raise OdError(f"the object dictionary has no {name(index, sub)}")
    var: ODVariable = obj.subindices[sub]
    return var


def subindices(od: ObjectDictionary, index: int) -> list[int]:
    """The sub-indices ``index`` defines ([0] for a single value)."""
    obj = od[index]
    return sorted(obj.subindices) if isinstance(obj, (ODArray, ODRecord)) else [0]


def entries(od: ObjectDictionary) -> list[ODVariable]:
    """Every entry the dictionary defines, in index order."""
    out: list[ODVariable] = []
    for index in sorted(od.indices):
        obj = od[index]
        if isinstance(obj, (ODArray, ODRecord)):
            out += [obj.subindices[s] for s in sorted(obj.subindices)]
        else:
            out.append(obj)
    return out


def default(var: ODVariable) -> Value:
    if var.default is not None:
        v: Value = var.default
        return v
    return "" if var.data_type == 0x9 else 0


class Values:
    """The device's current values of every entry of ``od``, with the SDO access checks that
    do not depend on the object (existence, access type, length). Object-specific rules
    (PDO configuration, value ranges) are the device's."""

    def __init__(self, od: ObjectDictionary) -> None:
        self.od = od
        self._v: dict[tuple[int, int], Value] = {}
        self.reset(0x0000, 0x10000)

    def reset(self, lo: int, hi: int) -> None:
        """Every entry with ``lo <= index < hi`` back to its EDS default."""
        for var in entries(self.od):
            if lo <= var.index < hi:
                self._v[(var.index, var.subindex)] = default(var)

    def __getitem__(self, key: tuple[int, int]) -> Value:
        return self._v[key]

    def __setitem__(self, key: tuple[int, int], value: Value) -> None:
        self._v[key] = value

    def number(self, index: int, sub: int = 0) -> int:
        v = self._v[(index, sub)]
        return int(v) if not isinstance(v, (str, bytes)) else 0

    def entry(self, index: int, sub: int) -> ODVariable:
        """The entry for an SDO access; ``SdoAbort`` for an unknown object or sub-index."""
        if index not in self.od:
            raise sdo.SdoAbort(sdo.ABORT_NO_OBJECT)
        try:
            return variable(self.od, index, sub)
        except OdError:
            raise sdo.SdoAbort(sdo.ABORT_NO_SUBINDEX) from None

    def upload(self, index: int, sub: int) -> bytes:
        var = self.entry(index, sub)
        if not var.readable:
            raise sdo.SdoAbort(sdo.ABORT_WRITE_ONLY)
        return var.encode_raw(self._v[(index, sub)])

    def decode_download(self, index: int, sub: int, data: bytes) -> Value:
        """The value an SDO download of ``data`` would store; ``SdoAbort`` when the entry is
        not writable or ``data`` has the wrong length for its type."""
        var = self.entry(index, sub)
        if not var.writable:
            raise sdo.SdoAbort(sdo.ABORT_READ_ONLY)
        if var.fixed_size:
            size = len(var) // 8
            if len(data) > size:
                raise sdo.SdoAbort(sdo.ABORT_LENGTH_HIGH)
            if len(data) < size:
                raise sdo.SdoAbort(sdo.ABORT_LENGTH_LOW)
        value = var.decode_raw(bytes(data))
        if isinstance(value, bytearray):
            value = bytes(value)
        return value
