"""The daemon's per-tick record.

During a run the Rust writer streams one 64-byte row per tick to a *rows file* beside the
record (``RUN.npz.rows``), flushed every few ms: a run of any length needs no memory for its
record, and a daemon killed outright (SIGKILL, power loss of the host aside) leaves every row
but the last few ms on disk. When the run stops, the rows become the ``.npz`` record (one array
per column, the run's statistics and configuration as JSON) and the rows file is removed;
``piezolin recover RUN.npz.rows`` makes the ``.npz`` from a rows file a killed run left.

Rows file: ``ROWS_MAGIC``, the header's length in bytes (little-endian u64, a multiple of 64),
JSON metadata (``config``, ``mode``), zero padding; then ``ROW_DTYPE`` rows. The layout
(magic, row size, fields, flag bits) comes from the Rust writer (``_native.record_layout``).
"""

from __future__ import annotations

import json
import os
import zipfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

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


def column_names(mode: str) -> tuple[str, ...]:
    """The record's per-tick columns in ``mode`` (``.npz`` arrays of the same names)."""
    return ("index", "deadline_ns", "send_ns", reference_column(mode), "u_v", "code", "y_um", "y_tick", "flags")


class RecordError(ValueError):
    """A rows file that is not one, or is damaged."""


def rows_path_for(record_path: str | Path) -> Path:
    """Where the rows of the record at ``record_path`` are streamed during a run."""
    p = Path(record_path)
    return p.with_name(p.name + ".rows")


def rows_metadata(config: dict[str, Any], mode: str) -> str:
    """The JSON the daemon puts in a rows file's header."""
    return json.dumps({"config": config, "mode": mode}, default=str)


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
    as ``column_names(mode)`` for the header's mode, and its header's metadata. A partial last row
    (a write cut short) is left out."""
    path = Path(path)
    header_len, n, meta = _read_header(path)
    if n == 0:
        rows: npt.NDArray[Any] = np.zeros(0, ROW_DTYPE)
    else:
        rows = np.memmap(path, dtype=ROW_DTYPE, mode="r", offset=header_len, shape=(n,))
    names = _column_names(str(meta.get("mode", "")))
    return {names[c]: rows[c] for c in ROW_DTYPE.names or ()}, meta


def write_npz(path: str | Path, columns: dict[str, npt.NDArray[Any]], stats: dict[str, Any],
              config: dict[str, Any], mode: str) -> str:
    """The record as ``.npz`` from ``columns`` (arrays in memory or memory maps), written to a
    temporary file and renamed, so a reader never sees half a file."""
    n = len(columns["index"])

    def chunks(name: str) -> Iterator[npt.NDArray[Any]]:
        for start in range(0, n, CHUNK_ROWS):
            yield np.asarray(columns[name][start:start + CHUNK_ROWS])

    dtypes = {c: np.asarray(columns[c][:0]).dtype for c in column_names(mode)}
    return _write_npz(Path(path), n, dtypes, chunks, stats, config, mode)


def rows_to_npz(rows_path: str | Path, out: str | Path, stats: dict[str, Any]) -> str:
    """The ``.npz`` record from a rows file, column by column, each read in chunks of
    ``CHUNK_ROWS`` rows: memory stays flat whatever the run's length (the page cache aside)."""
    rows_path = Path(rows_path)
    header_len, n, meta = _read_header(rows_path)
    mode = str(meta.get("mode", ""))
    names = _column_names(mode)

    def chunks(name: str) -> Iterator[npt.NDArray[Any]]:
        field = next(k for k, v in names.items() if v == name)
        for rows in _row_chunks(rows_path, header_len, n):
            yield rows[field]

    dtypes = {names[c]: ROW_DTYPE.fields[c][0] for c in ROW_DTYPE.names or ()}  # type: ignore[index]
    return _write_npz(Path(out), n, dtypes, chunks, stats, meta.get("config", {}), mode)


#: Rows per chunk when a record is copied column by column (64 Ki rows: 4 MiB of rows).
CHUNK_ROWS = 1 << 16


def _row_chunks(path: Path, header_len: int, n: int) -> Iterator[npt.NDArray[Any]]:
    """The ``n`` rows of a rows file, ``CHUNK_ROWS`` at a time, read (not memory-mapped, so
    the process's resident memory stays one chunk whatever the file's size)."""
    with open(path, "rb") as f:
        f.seek(header_len)
        for start in range(0, n, CHUNK_ROWS):
            count = min(CHUNK_ROWS, n - start)
            data = f.read(count * ROW_DTYPE.itemsize)
            if len(data) < count * ROW_DTYPE.itemsize:
                raise RecordError(f"{path}: shrank while being read ({start} of {n} rows)")
            yield np.frombuffer(data, dtype=ROW_DTYPE, count=count)


def _write_npz(path: Path, n: int, dtypes: dict[str, np.dtype[Any]],
               chunks: Callable[[str], Iterator[npt.NDArray[Any]]], stats: dict[str, Any],
               config: dict[str, Any], mode: str) -> str:
    tmp = path.with_name(path.name + ".tmp.npz")
    small = {"stats_json": np.array(json.dumps(stats, default=str)),
             "config_json": np.array(json.dumps(config, default=str)), "mode": np.array(mode)}
    try:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
            for name in column_names(mode):
                with zf.open(f"{name}.npy", "w", force_zip64=True) as f:
                    header = {"descr": np.lib.format.dtype_to_descr(np.dtype(dtypes[name])),
                              "fortran_order": False, "shape": (n,)}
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
    if n == 0:
        raise RecordError(f"{rows_path}: no rows to recover (the run stopped before its first tick was written)")
    skipped = 0
    first_deadline = last_deadline = 0
    for i, rows in enumerate(_row_chunks(rows_path, header_len, n)):
        skipped += int(np.count_nonzero(rows["flags"] & SKIPPED))
        first_deadline = int(rows["deadline_ns"][0]) if i == 0 else first_deadline
        last_deadline = int(rows["deadline_ns"][-1])
    stats = {
        "reason": f"recovered from {rows_path.name}: the run ended without writing its record",
        "exit_code": None,
        "rows": n,
        "missed_ticks": skipped,
        "ticks": n - skipped,
        # One row per deadline, skipped ones included: the deadlines give the rate.
        "rate_hz": 1e9 * (n - 1) / (last_deadline - first_deadline) if last_deadline > first_deadline
        else float(meta.get("config", {}).get("daemon", {}).get("rate_hz", 1000.0)),
    }
    return rows_to_npz(rows_path, out, stats)
