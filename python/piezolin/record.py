"""The daemon's per-tick record: the rows file a run streams, the ``.npz`` it becomes, and
``open_record``, which reads an ``.npz`` record in place.

During a run the Rust writer streams one 64-byte row per tick to a *rows file* beside the
record (``RUN.npz.rows``), flushed every few ms: a run of any length needs no memory for its
record, and a daemon killed outright (SIGKILL, power loss of the host aside) leaves every row
but the last few ms on disk. When the run stops, the rows become the ``.npz`` record (one array
per column, the run's statistics and configuration as JSON) and the rows file is removed;
``piezolin recover RUN.npz.rows`` makes the ``.npz`` from a rows file a killed run left.

Rows file: ``ROWS_MAGIC``, the header's length in bytes (little-endian u64, a multiple of 64),
JSON metadata (``config``, ``mode``, ``sensor_offset_um``, and ``axes`` for a run of
``[[axis]]`` tables), zero padding; then ``ROW_DTYPE`` rows. The layout (magic, row size,
fields, flag bits) comes from the Rust writer (``_native.record_layout``).

Several axes: the rows file holds one row per axis per tick, axis by axis. In the record the
tick's own columns (``TICK_COLUMNS``: index and times) stay 1-D; every other column is 2-D,
ticks × axes, under the same name, and ``axes`` holds the axes' names. A record of one axis
without ``[[axis]]`` tables has no ``axes`` and only 1-D columns.
"""

from __future__ import annotations

import io
import json
import math
import os
import struct
import zipfile
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Union

import numpy as np
import numpy.typing as npt

from piezolin import _native

#: The rows file's layout, defined once in Rust (``piezolin_rt::record``).
LAYOUT = _native.record_layout()
ROWS_MAGIC: bytes = LAYOUT["magic"]
#: One tick, as ``piezolin_rt::record::Row::to_le_bytes`` writes it. Its ``reference`` column
#: is named for what it holds when it becomes a record column (``reference_column``).
ROW_DTYPE = np.dtype({
    "names": [name for name, _, _ in LAYOUT["fields"]],
    "formats": [dtype for _, dtype, _ in LAYOUT["fields"]],
    "offsets": [offset for _, _, offset in LAYOUT["fields"]],
    "itemsize": LAYOUT["row_bytes"],
})
#: ``flags`` bits (``piezolin_rt::record::all_flags``): the pipeline's, then the reading's.
FLAGS: dict[str, int] = LAYOUT["flags"]
CLIPPED, SLEWED, FAULT, SKIPPED, RAMP = (FLAGS[k] for k in ("CLIPPED", "SLEWED", "FAULT", "SKIPPED", "RAMP"))
#: The row's reading answers a tick that cannot be known (``y_tick`` −1); it is the sensor's
#: out-of-range value (±2³¹ nm), not a displacement. Reports leave such readings out.
Y_UNKNOWN_TICK, Y_OUT_OF_RANGE = FLAGS["Y_UNKNOWN_TICK"], FLAGS["Y_OUT_OF_RANGE"]
READING_FLAGS = Y_UNKNOWN_TICK | Y_OUT_OF_RANGE


def reference_column(mode: str) -> str:
    """The reference column's name in a record of ``mode``: ``yr_um`` (a displacement [µm]) or,
    in voltage mode, ``ur_v`` (a voltage [V]). Records written before the split call it
    ``yr_um`` in every mode; readers fall back to it."""
    m = getattr(_native.Mode, mode.upper(), None)
    return m.reference_column if isinstance(m, _native.Mode) else "yr_um"


#: The columns a tick has once, whatever its axes: 1-D in every record.
TICK_COLUMNS = ("index", "deadline_ns", "send_ns")
#: The member naming the axes of a record of ``[[axis]]`` tables.
_AXES = "axes"


def column_names(mode: str) -> tuple[str, ...]:
    """The record's per-tick columns in ``mode`` (``.npz`` arrays of the same names)."""
    return ("index", "deadline_ns", "send_ns", reference_column(mode), "u_v", "code", "y_um", "y_tick", "flags")


class RecordError(ValueError):
    """A rows file or a record that is not one, or is damaged."""


def rows_path_for(record_path: str | Path) -> Path:
    """Where the rows of the record at ``record_path`` are streamed during a run."""
    p = Path(record_path)
    return p.with_name(p.name + ".rows")


#: What the Rust writer may hold unwritten besides the ring (its file buffer) [bytes].
WRITER_BUFFER_BYTES = 1 << 16


def room_bytes(rows_path: Path) -> float:
    """How far the rows file at ``rows_path`` can still grow [bytes]: the free space of its
    file system (for an unprivileged writer) or, if smaller, what the process's file size
    limit (``RLIMIT_FSIZE``) leaves it; inf where neither is known."""
    import resource

    room = math.inf
    try:
        st = os.statvfs(rows_path.parent)
        room = float(st.f_bavail * st.f_frsize)
    except OSError:
        pass
    limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
    if limit != resource.RLIM_INFINITY:
        try:
            room = min(room, float(limit - rows_path.stat().st_size))
        except OSError:
            pass
    return room


def ramp_reserve_bytes(rows_per_s: float, check_period_s: float, ramp_s: float) -> float:
    """The room [bytes] a run checking ``room_bytes`` every ``check_period_s`` keeps so that a
    stop asked for then still records its safe ramp (``ramp_s`` long) whole, at ``rows_per_s``:
    twice the rows of a check period and the ramp (a stalled writer catches up in bursts), and
    the writer's buffer."""
    return 2.0 * rows_per_s * (check_period_s + ramp_s) * LAYOUT["row_bytes"] + WRITER_BUFFER_BYTES


def rows_metadata(config: dict[str, Any], mode: str, sensor_offset_um: float | list[float] = 0.0,
                  axes: list[str] | None = None) -> str:
    """The JSON the daemon puts in a rows file's header: its configuration as given, the mode,
    the sensor offset [µm] it took off every reading (from the config or the model file; one
    per axis with ``axes``) and, for a run of ``[[axis]]`` tables, the axes' names (``axes``
    rows per tick)."""
    meta: dict[str, Any] = {"config": config, "mode": mode, "sensor_offset_um": sensor_offset_um}
    if axes is not None:
        meta["axes"] = list(axes)
    return json.dumps(meta, default=str)


def _axes_of(meta: dict[str, Any], path: Path) -> list[str] | None:
    """The axes' names a rows file's metadata gives (None: one axis, 1-D columns)."""
    axes = meta.get("axes")
    if axes is None:
        return None
    if not (isinstance(axes, list) and axes and all(isinstance(a, str) for a in axes)):
        raise RecordError(f"{path}: damaged header metadata (axes = {axes!r}: not a list of names)")
    return axes


def _read_header(path: Path) -> tuple[int, int, dict[str, Any]]:
    """A rows file's header length [bytes], whole rows and metadata; ``RecordError`` naming
    the file if it is not one or is damaged."""
    with open(path, "rb") as f:
        head = f.read(24)
        if len(head) < 24 or head[:16] != ROWS_MAGIC:
            raise RecordError(f"{path}: not a piezolin rows file (no {ROWS_MAGIC!r} header)")
        header_len = int.from_bytes(head[16:24], "little")
        size = os.fstat(f.fileno()).st_size
        if header_len < 24 or header_len % 64 or header_len > size:
            raise RecordError(f"{path}: damaged header (length {header_len}, file {size} bytes)")
        meta_bytes = f.read(header_len - 24).rstrip(b"\0")
    try:
        meta = json.loads(meta_bytes) if meta_bytes else {}
    except ValueError as e:
        raise RecordError(f"{path}: damaged header metadata: {e}") from e
    if not isinstance(meta, dict):
        raise RecordError(f"{path}: damaged header metadata (not a JSON object)")
    return header_len, (size - header_len) // ROW_DTYPE.itemsize, meta


def _column_names(mode: str) -> dict[str, str]:
    """Row field name → record column name."""
    names = dict(zip(ROW_DTYPE.names or (), ROW_DTYPE.names or ()))
    names["reference"] = reference_column(mode)
    return names


def read_rows(path: str | Path) -> tuple[dict[str, npt.NDArray[Any]], dict[str, Any]]:
    """The columns of a rows file (views of a read-only memory map: nothing is loaded), named
    as ``column_names(mode)`` for the header's mode (several axes: ticks × axes, the tick's own
    columns 1-D), and its header's metadata. A partial last row or tick (a write cut short) is
    left out."""
    path = Path(path)
    header_len, n, meta = _read_header(path)
    axes = _axes_of(meta, path)
    width = 1 if axes is None else len(axes)
    ticks = n // width
    if ticks == 0:
        rows: npt.NDArray[Any] = np.zeros((0, width), ROW_DTYPE)
    else:
        rows = np.memmap(path, dtype=ROW_DTYPE, mode="r", offset=header_len, shape=(ticks, width))
    names = _column_names(str(meta.get("mode", "")))
    return {names[c]: _axis_column(rows, c, axes) for c in ROW_DTYPE.names or ()}, meta


def _axis_column(rows: npt.NDArray[Any], field: str, axes: list[str] | None) -> npt.NDArray[Any]:
    """Field ``field`` of ``rows`` (ticks × axes) as its record column: 1-D for a tick's own
    columns and for a record without axes, ticks × axes otherwise."""
    column = rows[field]
    return column[:, 0] if axes is None or field in TICK_COLUMNS else column


def write_npz(path: str | Path, columns: dict[str, npt.NDArray[Any]], stats: dict[str, Any],
              config: dict[str, Any], mode: str, axes: list[str] | None = None) -> str:
    """The record as ``.npz`` from ``columns`` (arrays in memory or memory maps; with ``axes``,
    the axes' names, the per-axis columns ticks × axes), written to a temporary file and
    renamed, so a reader never sees half a file."""
    n = len(columns["index"])

    def chunks(name: str) -> Iterator[npt.NDArray[Any]]:
        for start in range(0, n, CHUNK_ROWS):
            yield np.asarray(columns[name][start:start + CHUNK_ROWS])

    dtypes = {c: np.asarray(columns[c][:0]).dtype for c in column_names(mode)}
    return _write_npz(Path(path), n, dtypes, chunks, stats, config, mode, axes)


def rows_to_npz(rows_path: str | Path, out: str | Path, stats: dict[str, Any]) -> str:
    """The ``.npz`` record from a rows file, column by column, each read in chunks of
    ``CHUNK_ROWS`` rows: memory stays flat whatever the run's length (the page cache aside)."""
    rows_path = Path(rows_path)
    header_len, n, meta = _read_header(rows_path)
    mode = str(meta.get("mode", ""))
    names = _column_names(mode)
    axes = _axes_of(meta, rows_path)
    width = 1 if axes is None else len(axes)

    def chunks(name: str) -> Iterator[npt.NDArray[Any]]:
        field = next(k for k, v in names.items() if v == name)
        for rows in _row_chunks(rows_path, header_len, n // width, width):
            yield _axis_column(rows, field, axes)

    dtypes = {names[c]: ROW_DTYPE.fields[c][0] for c in ROW_DTYPE.names or ()}  # type: ignore[index]
    return _write_npz(Path(out), n // width, dtypes, chunks, stats, meta.get("config", {}), mode, axes)


#: Rows per chunk when a record is copied column by column (64 Ki rows: 4 MiB of rows).
CHUNK_ROWS = 1 << 16


def _row_chunks(path: Path, header_len: int, ticks: int, width: int = 1) -> Iterator[npt.NDArray[Any]]:
    """The first ``ticks`` ticks of a rows file of ``width`` rows per tick, ``CHUNK_ROWS``
    ticks at a time as arrays of ticks × ``width`` rows, read (not memory-mapped, so the
    process's resident memory stays one chunk whatever the file's size)."""
    size = ROW_DTYPE.itemsize * width
    with open(path, "rb") as f:
        f.seek(header_len)
        for start in range(0, ticks, CHUNK_ROWS):
            count = min(CHUNK_ROWS, ticks - start)
            data = f.read(count * size)
            if len(data) < count * size:
                raise RecordError(f"{path}: shrank while being read ({start} of {ticks} ticks)")
            yield np.frombuffer(data, dtype=ROW_DTYPE, count=count * width).reshape(count, width)


def _write_npz(path: Path, n: int, dtypes: dict[str, np.dtype[Any]],
               chunks: Callable[[str], Iterator[npt.NDArray[Any]]], stats: dict[str, Any],
               config: dict[str, Any], mode: str, axes: list[str] | None = None) -> str:
    """The record of ``n`` ticks (``axes``: the axes' names, the per-axis columns ticks × axes)."""
    tmp = path.with_name(path.name + ".tmp.npz")
    small = {"stats_json": np.array(json.dumps(stats, default=str)),
             "config_json": np.array(json.dumps(config, default=str)), "mode": np.array(mode)}
    if axes is not None:
        small[_AXES] = np.array(axes)
    try:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
            for name in column_names(mode):
                with zf.open(f"{name}.npy", "w", force_zip64=True) as f:
                    shape = (n,) if axes is None or name in TICK_COLUMNS else (n, len(axes))
                    header = {"descr": np.lib.format.dtype_to_descr(np.dtype(dtypes[name])),
                              "fortran_order": False, "shape": shape}
                    np.lib.format.write_array_header_2_0(f, header)
                    for chunk in chunks(name):
                        f.write(np.ascontiguousarray(chunk, dtype=dtypes[name]).tobytes())
            for name, value in small.items():
                with zf.open(f"{name}.npy", "w") as f:
                    np.lib.format.write_array(f, value, allow_pickle=False)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return str(path)


def recover(rows_path: str | Path, out: str | Path | None = None) -> str:
    """The ``.npz`` record from the rows file of a run that was killed before it could write
    it (default: the rows file's name without ``.rows``). The statistics say so."""
    rows_path = Path(rows_path)
    header_len, n, meta = _read_header(rows_path)
    if out is None:
        out = rows_path.with_suffix("") if rows_path.suffix == ".rows" else rows_path.with_name(rows_path.name + ".npz")
    axes = _axes_of(meta, rows_path)
    n //= 1 if axes is None else len(axes)  # ticks
    if n == 0:
        raise RecordError(f"{rows_path}: no rows to recover (the run stopped before its first tick was written)")
    skipped = 0
    first_deadline = last_deadline = 0
    for i, rows in enumerate(_row_chunks(rows_path, header_len, n, 1 if axes is None else len(axes))):
        first = rows[:, 0]
        skipped += int(np.count_nonzero(first["flags"] & SKIPPED))
        first_deadline = int(first["deadline_ns"][0]) if i == 0 else first_deadline
        last_deadline = int(first["deadline_ns"][-1])
    stats = {
        "reason": f"recovered from {rows_path.name}: the run ended without writing its record",
        "exit_code": None,
        "rows": n,
        "missed_ticks": skipped,
        "ticks": n - skipped,
        # One per axis in a record of [[axis]] tables.
        "sensor_offset_um": meta.get("sensor_offset_um", 0.0) if axes else float(meta.get("sensor_offset_um", 0.0)),
        # One row per deadline, skipped ones included: the deadlines give the rate.
        "rate_hz": 1e9 * (n - 1) / (last_deadline - first_deadline) if last_deadline > first_deadline
        else float(meta.get("config", {}).get("daemon", {}).get("rate_hz", 1000.0)),
    }
    return rows_to_npz(rows_path, out, stats)


# -- a record read in place --------------------------------------------------------------------

#: The members every record holds (the reference column besides, ``Record.reference_column``).
REQUIRED = ("index", "u_v", "y_um", "y_tick", "flags", "stats_json", "config_json")
_SMALL = ("stats_json", "config_json", "mode")
_LOCAL_HEADER = struct.Struct("<4s5H3I2H")  # a zip member's local header (30 bytes)
_LOCAL_MAGIC = b"PK\x03\x04"


@dataclass(frozen=True)
class _Column:
    """Where a per-tick column lies in the ``.npz`` file."""

    info: zipfile.ZipInfo
    dtype: np.dtype[Any]
    rows: int
    #: The shape of one row: ``()`` for a 1-D column, ``(axes,)`` for a per-axis one.
    tail: tuple[int, ...]
    #: The member's ``.npy`` header (the zip's CRC-32 covers it and the array).
    header: bytes
    #: Where the array's first byte is in the file; None for a compressed member (not
    #: written by piezolin), read through ``zipfile``.
    data_offset: int | None


class Record:
    """A ``.npz`` record opened in place by ``open_record``: the statistics, configuration and
    mode are read, the per-tick columns only when asked for, as a read-only memory map of the
    whole column (``record["y_um"]``, nothing read until touched) or as copies of row ranges
    (``read``, ``chunks``). ``.npz`` members are stored uncompressed, so each column is one
    contiguous array in the file. Use as a context manager, or ``close``."""

    def __init__(self, path: Path, zf: zipfile.ZipFile, columns: dict[str, _Column], stats: dict[str, Any],
                 config: dict[str, Any], mode: str, axes: list[str] | None = None) -> None:
        self.path, self._zip, self._columns = path, zf, columns
        self.stats, self.config, self.mode = stats, config, mode
        self._file = open(path, "rb")  # noqa: SIM115 (closed by close)
        #: Rows (ticks) in the record.
        self.rows = columns["index"].rows
        #: The axes' names of a run of ``[[axis]]`` tables (its per-axis columns are ticks ×
        #: axes), None for one axis without them.
        self.axes = axes
        #: The reference column's name: ``yr_um`` [µm] or ``ur_v`` [V] (``reference_column``);
        #: records written before the split call it ``yr_um`` in every mode.
        self.reference_column = next((c for c in (reference_column(mode), "yr_um") if c in columns),
                                     reference_column(mode))

    @property
    def columns(self) -> tuple[str, ...]:
        """The per-tick columns the record holds (``column_names(mode)`` for one written by piezolin)."""
        return tuple(self._columns)

    def __getitem__(self, name: str) -> npt.NDArray[Any]:
        """The column ``name`` as a read-only memory map (a compressed member: read whole)."""
        c = self._column(name)
        if c.data_offset is None or c.rows == 0:
            return self.read(name)
        return np.memmap(self.path, dtype=c.dtype, mode="r", offset=c.data_offset, shape=(c.rows, *c.tail))

    def read(self, name: str, start: int = 0, stop: int | None = None) -> npt.NDArray[Any]:
        """Rows ``start`` to ``stop`` (default: the end) of column ``name``, read into memory."""
        c = self._column(name)
        start, stop = max(0, start), c.rows if stop is None else min(stop, c.rows)
        return next(self._stream(c, start, max(start, stop), max(1, stop - start)), np.zeros((0, *c.tail), c.dtype))

    def chunks(self, names: tuple[str, ...] | list[str], start: int = 0, stop: int | None = None,
               chunk_rows: int = CHUNK_ROWS) -> Iterator[tuple[int, dict[str, npt.NDArray[Any]]]]:
        """Rows ``start`` to ``stop`` of the columns ``names``, ``chunk_rows`` at a time, each
        read into memory (so the process's resident memory stays a chunk): ``(first row,
        {name: array})``. A pass over whole columns checks each one's CRC-32 at its end
        (``RecordError`` naming a damaged one)."""
        stop = self.rows if stop is None else min(stop, self.rows)
        cols = [self._column(n) for n in names]
        whole = start == 0 and stop == self.rows
        crcs = [zlib.crc32(c.header) for c in cols]
        streams = [self._stream(c, start, stop, chunk_rows) for c in cols]
        for first in range(start, stop, chunk_rows):
            arrays = [next(s) for s in streams]
            if whole:
                crcs = [zlib.crc32(a.data, crc) for a, crc in zip(arrays, crcs)]
            yield first, dict(zip(names, arrays))
        for name, c, crc in zip(names, cols, crcs):
            if whole and crc != c.info.CRC:
                raise RecordError(f"{self.path}: damaged record: column {name} ({c.rows} rows) fails its CRC-32 "
                                  "check (its bytes changed after it was written)")

    def axis(self, name: str) -> AxisRecord:
        """Axis ``name`` of a record of several, read as a record of one (``AxisRecord``);
        ``KeyError`` naming the axes it has."""
        if self.axes is None or name not in self.axes:
            raise KeyError(f"{self.path}: no axis {name!r} (it holds {', '.join(self.axes or ['one, unnamed'])})")
        return AxisRecord(self, name)

    def close(self) -> None:
        self._file.close()
        self._zip.close()

    def __enter__(self) -> Record:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _column(self, name: str) -> _Column:
        if name not in self._columns:
            raise KeyError(f"{self.path}: no column {name!r} (it holds {', '.join(self._columns)})")
        return self._columns[name]

    def _stream(self, c: _Column, start: int, stop: int, chunk_rows: int) -> Iterator[npt.NDArray[Any]]:
        """Rows ``start`` to ``stop`` of ``c``, ``chunk_rows`` at a time."""
        size = c.dtype.itemsize * math.prod(c.tail)
        f: Any = self._file if c.data_offset is not None else self._zip.open(c.info)
        try:
            for first in range(start, stop, chunk_rows):
                # The file is shared by the columns read side by side: each chunk seeks.
                f.seek((len(c.header) if c.data_offset is None else c.data_offset) + first * size)
                out = np.empty((min(chunk_rows, stop - first), *c.tail), c.dtype)
                got = f.readinto(out.view(np.uint8))
                if got != out.nbytes:
                    raise RecordError(f"{self.path}: truncated record: column {c.info.filename} ends at row "
                                      f"{first + got // size} of {c.rows}")
                yield out
        finally:
            if c.data_offset is None:
                f.close()


def of_axis(name: str, column: npt.NDArray[Any], k: int) -> npt.NDArray[Any]:
    """Axis ``k``'s part of the record column ``name`` (ticks × axes), or the column itself
    for one of the tick's own (``TICK_COLUMNS``)."""
    return column if name in TICK_COLUMNS else column[:, k]


def axis_config(config: dict[str, Any], name: str) -> dict[str, Any]:
    """A run's configuration as one axis's: its ``[[axis]]`` table's sections (``reference``,
    ``model``, …) in place of the shared ones, the other axes' tables left out."""
    own = next((t for t in config.get("axis", []) if isinstance(t, dict) and t.get("name") == name), {})
    return {**{k: v for k, v in config.items() if k != "axis"}, **own}


class AxisRecord:
    """One axis of a record of several (``Record.axis``): the record's interface (``rows``,
    ``columns``, ``record[name]``, ``read``, ``chunks``, ``stats``, ``mode``,
    ``reference_column``) with every per-axis column 1-D, this axis's; ``config`` is the run's
    with this axis's ``[[axis]]`` sections (``reference``, ``model``, …) as its own."""

    def __init__(self, record: Record, name: str) -> None:
        assert record.axes is not None
        self.record, self.name, self._k = record, name, record.axes.index(name)
        self.path, self.rows, self.stats, self.mode = record.path, record.rows, record.stats, record.mode
        self.reference_column, self.columns = record.reference_column, record.columns
        self.config = axis_config(record.config, name)

    def _one(self, name: str, a: npt.NDArray[Any]) -> npt.NDArray[Any]:
        return of_axis(name, a, self._k)

    def __getitem__(self, name: str) -> npt.NDArray[Any]:
        return self._one(name, self.record[name])

    def read(self, name: str, start: int = 0, stop: int | None = None) -> npt.NDArray[Any]:
        return np.ascontiguousarray(self._one(name, self.record.read(name, start, stop)))

    def chunks(self, names: tuple[str, ...] | list[str], start: int = 0, stop: int | None = None,
               chunk_rows: int = CHUNK_ROWS) -> Iterator[tuple[int, dict[str, npt.NDArray[Any]]]]:
        for first, c in self.record.chunks(names, start, stop, chunk_rows):
            yield first, {n: np.ascontiguousarray(self._one(n, a)) for n, a in c.items()}


#: A record read in place: the whole of one axis, or one axis of several.
RecordLike = Union[Record, AxisRecord]


def open_record(path: str | Path) -> Record:
    """The ``.npz`` record at ``path``, opened in place (``Record``): nothing per tick is read
    until asked for. ``RecordError`` (a ``ValueError``) names the file and what is wrong with
    it, and for a damaged one how many rows can still be read."""
    path = Path(path)
    try:
        zf = zipfile.ZipFile(path)
    except zipfile.BadZipFile as e:
        raise RecordError(_not_a_zip(path)) from e
    try:
        return _open(path, zf)
    except BaseException:
        zf.close()
        raise


def _open(path: Path, zf: zipfile.ZipFile) -> Record:
    members = {Path(i.filename).stem: i for i in zf.infolist() if i.filename.endswith(".npy")}
    try:
        small = {name: np.load(io.BytesIO(zf.read(members[name])), allow_pickle=False)
                 for name in (*_SMALL, _AXES) if name in members}
        stats = json.loads(str(small.get("stats_json", "{}")))
        config = json.loads(str(small.get("config_json", "{}")))
    except (ValueError, zipfile.BadZipFile, zlib.error, EOFError) as e:
        raise RecordError(f"{path}: damaged record (its statistics, configuration or mode: {e})") from e
    mode = str(small.get("mode", ""))
    axes = [str(a) for a in small[_AXES]] if _AXES in small else None
    ref = next((c for c in (reference_column(mode), "yr_um") if c in members), reference_column(mode))
    missing = {*REQUIRED, ref} - set(members)
    if missing:
        raise RecordError(f"{path}: not a piezolin record (missing {', '.join(sorted(missing))})")
    if not (isinstance(stats, dict) and isinstance(config, dict)):
        raise RecordError(f"{path}: damaged record (its statistics or configuration is not a JSON object)")
    size = path.stat().st_size
    with open(path, "rb") as f:
        columns = {name: _locate(path, f, zf, info, size) for name, info in members.items()
                   if name in (*column_names(mode), "yr_um")}  # other members are not ticks
    lengths = {name: c.rows for name, c in columns.items()}
    if len(set(lengths.values())) > 1:
        shown = ", ".join(f"{k} {v}" for k, v in lengths.items())
        raise RecordError(f"{path}: damaged record (columns of different lengths: {shown}); "
                          f"{min(lengths.values())} rows readable in every column")
    for name, c in columns.items():
        want = () if axes is None or name in TICK_COLUMNS else (len(axes),)
        if c.tail != want:
            raise RecordError(f"{path}: damaged record (column {name} has rows of shape {c.tail}, expected {want} "
                              f"for {'no axes' if axes is None else f'the axes {axes}'})")
    return Record(path, zf, columns, stats, config, mode, axes)


def _locate(path: Path, f: Any, zf: zipfile.ZipFile, info: zipfile.ZipInfo, size: int) -> _Column:
    """Where the array of member ``info`` lies, from its local header and ``.npy`` header."""
    if info.compress_type == zipfile.ZIP_STORED:
        f.seek(info.header_offset)
        head = f.read(_LOCAL_HEADER.size)
        if len(head) < _LOCAL_HEADER.size or head[:4] != _LOCAL_MAGIC:
            raise RecordError(f"{path}: damaged record (member {info.filename} has no local header)")
        *_, name_len, extra_len = _LOCAL_HEADER.unpack(head)
        start = info.header_offset + _LOCAL_HEADER.size + name_len + extra_len
        f.seek(start)
        dtype, rows, tail, header = _npy_header(path, info, f)
        data_offset: int | None = start + len(header)
        need = len(header) + rows * dtype.itemsize * math.prod(tail)
        if start + info.file_size > size or need != info.file_size:
            raise RecordError(f"{path}: damaged record (member {info.filename} holds {info.file_size} bytes, its "
                              f"header's {rows} rows need {need}, and the file ends {size - start} bytes after "
                              f"its start)")
    else:
        with zf.open(info) as m:
            dtype, rows, tail, header = _npy_header(path, info, m)
        data_offset = None
    return _Column(info, dtype, rows, tail, header, data_offset)


def _npy_header(path: Path, info: zipfile.ZipInfo, f: Any) -> tuple[np.dtype[Any], int, tuple[int, ...], bytes]:
    """A column's dtype, length and row shape (``()``, or ``(axes,)`` for a per-axis column)
    from the ``.npy`` header ``f`` is at, and the header's bytes."""
    at = f.tell()
    try:
        version = np.lib.format.read_magic(f)
        read = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}[version]
        shape, fortran, dtype = read(f)
    except (ValueError, KeyError, EOFError) as e:
        raise RecordError(f"{path}: damaged record (member {info.filename}: not a readable .npy array: {e})") from e
    if not 1 <= len(shape) <= 2 or fortran or dtype.hasobject:
        raise RecordError(f"{path}: damaged record (member {info.filename}: an array of shape {shape}, {dtype}, "
                          "not a column)")
    end = f.tell()
    f.seek(at)
    return dtype, int(shape[0]), tuple(int(x) for x in shape[1:]), f.read(end - at)


def _not_a_zip(path: Path) -> str:
    """Why ``path`` does not open as a zip archive, and what is left of a record cut short."""
    with open(path, "rb") as f:
        if f.read(4) != _LOCAL_MAGIC:
            return f"{path}: not a piezolin record (not an .npz archive)"
    parts = _members_of_truncated(path)
    size = path.stat().st_size
    expected = column_names("voltage" if "ur_v" in parts else "") + _SMALL
    rows = {name: parts.get(name, (0, 0))[0] for name in expected if name not in _SMALL}
    declared = max((of for _, of in parts.values()), default=0)
    whole = [name for name, (got, of) in parts.items() if got == of]
    cut = [f"{name} ({got} rows)" for name, (got, of) in parts.items() if got < of]
    missing = [name for name in expected if name not in parts]
    return (f"{path}: truncated record ({size} bytes, no zip directory at its end): {min(rows.values())} of "
            f"{declared} rows readable in every column; whole: {', '.join(whole) or 'none'}; "
            f"cut: {', '.join(cut) or 'none'}; missing: {', '.join(missing) or 'none'}")


def _members_of_truncated(path: Path) -> dict[str, tuple[int, int]]:
    """The ``.npy`` members a zip file cut short still holds, walked through their local
    headers: ``{name: (rows present, rows it holds)}``."""
    out: dict[str, tuple[int, int]] = {}
    size = path.stat().st_size
    with open(path, "rb") as f:
        at = 0
        while True:
            f.seek(at)
            head = f.read(_LOCAL_HEADER.size)
            if len(head) < _LOCAL_HEADER.size or head[:4] != _LOCAL_MAGIC:
                return out
            _, _, _, method, _, _, _, csize, _, name_len, extra_len = _LOCAL_HEADER.unpack(head)
            name = f.read(name_len).decode("utf-8", "replace")
            extra = f.read(extra_len)
            if csize == 0xFFFFFFFF and extra[:2] == b"\x01\x00" and len(extra) >= 20:
                csize = int.from_bytes(extra[12:20], "little")  # zip64: file size, then compressed size
            start = at + _LOCAL_HEADER.size + name_len + extra_len
            if method != zipfile.ZIP_STORED or not name.endswith(".npy"):
                at = start + csize
                continue
            try:
                f.seek(start)
                version = np.lib.format.read_magic(f)
                shape, _, dtype = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                                   else np.lib.format.read_array_header_2_0)(f)
            except (ValueError, EOFError):
                return out
            of = int(shape[0]) if len(shape) in (1, 2) else 0
            present = (min(size, start + csize) - f.tell()) // max(1, dtype.itemsize * math.prod(shape[1:]))
            out[name[:-4]] = (max(0, min(of, present)), of)
            at = start + csize
