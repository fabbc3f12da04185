"""Displacement readings and every rule about trusting them, in one place.

A ``Reading`` (``piezolin._native``: ``y_um`` [µm], ``tick``, ``flags``) is what a link makes of
a sensor frame: the value, the tick whose voltage it answers and the flags that say whether it
can be trusted. The links decide *which* tick (each profile by its own wire: sequence numbers,
SYNC counts) and hand the result to ``reading``, which sets the flags by the rules below; the
daemon queues readings for the record (``ReadingQueue``) and passes each to the real-time loop
as one value. Afterwards the report applies the same rules to the record (``usable``).

The rules:

- **unknown tick** (``Y_UNKNOWN_TICK``): the link cannot tell which tick the reading answers (a
  sequence number never sent or too old, a TPDO after its synchronous window or while the SYNC
  count is lost). Recorded with ``tick`` −1, left out of every metric.
- **out of range** (``Y_OUT_OF_RANGE``): the raw value is at either end of its wire format
  (``at_range_end``), the sensor's "out of range", not a displacement. Recorded, left out.
- **off schedule** (the report's, from the record): a reading answering tick ``k`` unless ticks
  ``k − 2`` to ``k + 1`` were all sent. After skipped ticks the voltage jumps (over two ticks
  when the slew limit cuts it) and the reading shows the actuator's step response through its
  lag; a skipped ``k + 1`` holds ``k``'s voltage for two ticks or more, so the reading lacks the
  lag every other reading has. Both say how the machine kept time, not how well the model
  compensates. Left out and counted.

Identification asks a different question: not how well the reference was tracked but how the
actuator answers the voltage it had. Its input is that voltage at every tick (a skipped tick's:
the voltage held), so a reading after skipped ticks is as good as any other once it sits at the
tick whose end the sensor sampled it (``sampled_tick``): the off-schedule rule does not apply.
One rule does (``sampled_readings``):

- **sampled late**: the setpoint whose arrival sampled the reading left the daemon later after
  its deadline than the record's median setpoint, by more than ``LATE_SAMPLE_PERIODS`` of a
  period: the sensor read the actuator that much after the tick's end, and the response had
  moved on (it reads as less lag). A setpoint sent after skipped ticks usually is.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable
from typing import Any, NamedTuple, Union

import numpy as np
import numpy.typing as npt

from piezolin._native import Reading
from piezolin.record import READING_FLAGS, SKIPPED, Y_OUT_OF_RANGE, Y_UNKNOWN_TICK

FloatArray = npt.NDArray[np.float64]

__all__ = [
    "NO_READING",
    "Reading",
    "ReadingQueue",
    "Readings",
    "RecordReadings",
    "Schedule",
    "aligned_displacement",
    "at_range_end",
    "first_axis",
    "left_out",
    "off_schedule",
    "reading",
    "sampled_readings",
    "sampled_tick",
    "trusted",
    "usable",
]

#: No reading yet (or no new one): the loop keeps the latest it took.
NO_READING = Reading(math.nan)


def at_range_end(raw: int, bits: int) -> bool:
    """Whether the raw integer ``raw`` of a ``bits``-bit signed wire field is at either end of
    its range: a sensor's "out of range", not a value."""
    top = (1 << (bits - 1)) - 1
    return raw == top or raw == -top - 1


#: What a link's drain returns per sensor frame: one ``Reading``, or for a link driving several
#: axes a tuple of one per axis (the axes' order), all answering the same tick.
Readings = Union[Reading, tuple[Reading, ...]]


def first_axis(r: Readings) -> Reading:
    """The first axis's reading of ``r``."""
    return r[0] if isinstance(r, tuple) else r


def _flags(r: Readings) -> int:
    """Every reading flag any axis of ``r`` has."""
    if isinstance(r, tuple):
        flags = 0
        for x in r:
            flags |= x.flags
        return flags
    return r.flags


def reading(y_um: float, tick: int | None, *, out_of_range: bool = False) -> Reading:
    """The reading of ``y_um`` [µm] answering ``tick`` (−1: the voltage before the first
    setpoint; None: the link cannot tell), flagged by the rules above."""
    flags = 0
    if tick is None:
        flags |= Y_UNKNOWN_TICK
    if out_of_range:
        flags |= Y_OUT_OF_RANGE
    return Reading(y_um, -1 if tick is None else tick, flags)


class ReadingQueue:
    """The readings the daemon took in, queued for the record one per row (a row holds one
    reading, and a late tick can find several waiting: each is recorded, the oldest first, with
    the tick it answers), and counted as recorded: those it could use, those whose tick cannot
    be known and those out of range (both flagged in the record), and those not recorded: the
    queue could not hold them (``MAX_QUEUED``; a burst that long), or the loop ended before a
    row took them. Answers to the setpoints of the rest at 0 V after a run still queued
    when it ends are dropped (``forget_from``), not counted as unrecorded; those its rows took
    count as any reading."""

    #: Readings waiting for a row at most; ticks without a fresh reading (skipped ticks, lost
    #: frames) empty the queue again.
    MAX_QUEUED = 256

    def __init__(self, axes: int = 1) -> None:
        self.fresh = self.unknown_tick = self.out_of_range = self.unrecorded = 0
        self.queued: deque[Readings] = deque()
        #: The newest reading taken in, for the status (a tuple of one per axis of several).
        self.latest: Readings = NO_READING if axes == 1 else (NO_READING,) * axes

    def take(self, r: Readings) -> None:
        """Queues ``r``; the oldest is dropped (and counted) when the queue is full."""
        if len(self.queued) >= self.MAX_QUEUED:
            self.queued.popleft()
            self.unrecorded += 1
        self.queued.append(r)
        self.latest = r

    def next(self) -> Readings:
        """The oldest queued reading, for the row being recorded (the queue must not be empty).
        Several axes' readings count once (a frame's), by the flags of any of them."""
        r = self.queued.popleft()
        flags = _flags(r)
        self.unknown_tick += bool(flags & Y_UNKNOWN_TICK)
        self.out_of_range += bool(flags & Y_OUT_OF_RANGE)
        self.fresh += not flags
        return r

    def forget_from(self, tick: int) -> None:
        """Drops the queued readings of ticks from ``tick`` on: those of the rest after the
        run, still waiting when it ended."""
        self.queued = deque(r for r in self.queued if first_axis(r).tick < tick)

    def stats(self) -> dict[str, int]:
        return {"readings": self.fresh, "readings_unknown_tick": self.unknown_tick,
                "readings_out_of_range": self.out_of_range,
                "readings_unrecorded": self.unrecorded + len(self.queued)}


# -- the record's readings ------------------------------------------------------------------


def trusted(flags: npt.NDArray[Any]) -> npt.NDArray[np.bool_]:
    """Rows whose reading can be used: no reading flag (``Y_UNKNOWN_TICK``, ``Y_OUT_OF_RANGE``)."""
    return (np.asarray(flags) & READING_FLAGS) == 0


def off_schedule(index: npt.NDArray[Any], flags: npt.NDArray[Any], y_tick: npt.NDArray[Any]) -> npt.NDArray[np.bool_]:
    """Rows whose reading answers a tick sent off the schedule (the rule above): tick ``k``
    unless ``k − 2`` to ``k + 1`` were all sent. Readings of ticks before the record's first
    are not judged."""
    n = index.size
    sent = (np.asarray(flags) & SKIPPED) == 0
    on_schedule = sent.copy()
    on_schedule[:2] = False
    on_schedule[2:] &= sent[1:-1] & sent[:-2]
    on_schedule[:-1] &= sent[1:]
    return (y_tick >= index[0]) & ~on_schedule[np.clip(y_tick - index[0], 0, n - 1)]


def sampled_tick(index: npt.NDArray[Any], flags: npt.NDArray[Any], y_tick: npt.NDArray[Any]) -> npt.NDArray[np.int64]:
    """The tick at whose end each row's reading was sampled [tick index]. A reading answers the
    voltage of the last setpoint sent before the one whose arrival sampled it (``y_tick``); when
    ticks were skipped in between, the actuator held that voltage through them and the sample
    was taken at the end of the last one: the tick before the next one sent after ``y_tick``.
    Readings of ticks outside the record, or of its last tick sent, keep ``y_tick``."""
    y_tick = np.asarray(y_tick, dtype=np.int64)
    sent = np.flatnonzero((np.asarray(flags) & SKIPPED) == 0)
    k = y_tick - int(index[0])
    next_sent = np.searchsorted(sent, k, side="right")
    moved = (k >= 0) & (k < index.size) & (next_sent < sent.size)
    out = y_tick.copy()
    out[moved] = int(index[0]) + sent[next_sent[moved]] - 1
    return out


#: How much later than the record's median a setpoint may leave the daemon after its deadline
#: and the reading its arrival sampled still be used for identification [periods].
LATE_SAMPLE_PERIODS = 0.5


def sampled_readings(index: npt.NDArray[Any], y_um: npt.NDArray[Any], y_tick: npt.NDArray[Any],
                     flags: npt.NDArray[Any], period_ns: float, deadline_ns: npt.NDArray[Any] | None = None,
                     send_ns: npt.NDArray[Any] | None = None, after_output: bool = False) -> FloatArray:
    """The readings for identification: each trusted one at the tick whose end it was sampled
    at (``sampled_tick``), NaN at ticks none was; with the record's ``deadline_ns`` and
    ``send_ns`` [ns], those sampled late (the rule above, ``period_ns`` the tick period) are
    left out. Nothing is interpolated. ``after_output``: the sensor sampled each reading after
    its own tick's output took effect (a CiA 401 module with ``sample_after_output``), so it
    stays at the tick it answers, and that tick's setpoint is the one judged late."""
    at = np.asarray(y_tick, dtype=np.int64) if after_output else sampled_tick(index, flags, y_tick)
    if deadline_ns is not None and send_ns is not None:
        sent = (np.asarray(flags) & SKIPPED) == 0
        latency = np.asarray(send_ns, dtype=np.int64) - np.asarray(deadline_ns, dtype=np.int64)
        if sent.any():
            late = sent & (latency > np.median(latency[sent]) + LATE_SAMPLE_PERIODS * period_ns)
            # The row of the setpoint whose arrival (or SYNC) sampled it.
            trigger = at - int(index[0]) + (0 if after_output else 1)
            inside = (trigger >= 0) & (trigger < index.size)
            flags = np.where(inside & late[np.clip(trigger, 0, index.size - 1)], flags | Y_UNKNOWN_TICK, flags)
    return aligned_displacement(index, y_um, at, interpolate=False, flags=flags)


def usable(index: npt.NDArray[Any], flags: npt.NDArray[Any], y_tick: npt.NDArray[Any]) -> npt.NDArray[Any]:
    """The record's flags with every row whose reading the rules leave out flagged
    ``Y_UNKNOWN_TICK`` (off-schedule ones too), for ``aligned_displacement``."""
    return np.where(off_schedule(index, flags, y_tick), flags | Y_UNKNOWN_TICK, flags)


def aligned_displacement(index: npt.NDArray[Any], y_um: npt.NDArray[Any], y_tick: npt.NDArray[Any],
                         interpolate: bool = True, flags: npt.NDArray[Any] | None = None) -> FloatArray:
    """Each recorded reading placed at the tick whose voltage it answers. Ticks no reading
    answers (skipped ticks, lost frames) are NaN, or with ``interpolate`` filled in linearly
    between two readings (for metrics that need uniform sampling); before the first or after
    the last reading they stay NaN. With the record's ``flags``, readings flagged untrustworthy
    (``trusted``) answer no tick."""
    out = np.full(index.size, np.nan)
    ok = (y_tick >= index[0]) & (y_tick <= index[-1]) & np.isfinite(y_um)
    if flags is not None:
        ok &= trusted(flags)
    out[(y_tick[ok] - index[0]).astype(np.int64)] = y_um[ok]
    have = np.flatnonzero(np.isfinite(out))
    if interpolate and have.size >= 2:
        span = np.arange(have[0], have[-1] + 1)
        out[span] = np.interp(span, have, out[have])
    return out


def left_out(index: npt.NDArray[Any], y_um: npt.NDArray[Any], y_tick: npt.NDArray[Any],
             flags: npt.NDArray[Any]) -> dict[str, int]:
    """How many distinct readings of a record the rules leave out, by rule: ``unknown_tick``,
    ``out_of_range``, ``off_schedule`` (a reading off schedule and flagged counts as flagged)."""
    off = off_schedule(index, flags, y_tick) & trusted(flags)
    return {
        "unknown_tick": _distinct(y_um, y_tick, flags & Y_UNKNOWN_TICK),
        "out_of_range": _distinct(y_um, y_tick, flags & Y_OUT_OF_RANGE),
        "off_schedule": _distinct(y_um, y_tick, np.where(off, Y_UNKNOWN_TICK, 0)),
    }


def _distinct(y_um: npt.NDArray[Any], y_tick: npt.NDArray[Any], mark: npt.NDArray[Any],
              before: tuple[float, int, int] | None = None) -> int:
    """How many distinct readings carry a non-zero ``mark`` (each row repeats the latest
    reading until a newer one arrives, so a reading is counted at the first row carrying it);
    ``before``: the ``(y_um, y_tick, mark)`` of the row before the first, if any."""
    mark = np.asarray(mark)
    bad = (mark != 0) & np.isfinite(y_um)
    new = np.ones(len(y_um), dtype=bool)
    new[1:] = (y_um[1:] != y_um[:-1]) | (y_tick[1:] != y_tick[:-1]) | (mark[1:] != mark[:-1])
    if before is not None and len(y_um):
        new[0] = (y_um[0] != before[0]) | (y_tick[0] != before[1]) | (mark[0] != before[2])
    return int(np.count_nonzero(bad & new))


# -- the same rules over a record read in chunks ----------------------------------------------
#
# A long record does not fit in memory (36 M rows an hour at 10 kHz), so ``piezolin report``
# reads it in chunks (``piezolin.record.Record.chunks``). The rules above look across rows: a
# reading is judged by the ticks around the one it answers, and placed at that tick, which
# another chunk may hold. What they need of the whole record is small: the skipped ticks
# (``Schedule``) and the few readings recorded far from their tick (``RecordReadings``).


class Schedule:
    """Which ticks of a record were sent, kept as the positions of the skipped ones: enough to
    judge ``off_schedule`` for a reading of any tick while the record is read in chunks."""

    def __init__(self, first_index: int, rows: int, skipped: npt.NDArray[np.int64]) -> None:
        #: The record's first tick index and its rows.
        self.first_index, self.rows = first_index, rows
        #: Positions (rows from the first) of the skipped ticks, in order.
        self.skipped = skipped

    @classmethod
    def of_flags(cls, first_index: int, rows: int,
                 chunks: Iterable[tuple[int, npt.NDArray[Any]]]) -> Schedule:
        """The schedule from the record's ``flags`` column in chunks ``(first row, flags)``, in order."""
        parts = [first + np.flatnonzero((np.asarray(flags) & SKIPPED) != 0) for first, flags in chunks]
        return cls(first_index, rows, np.concatenate(parts).astype(np.int64) if parts else np.zeros(0, np.int64))

    def off_schedule(self, y_tick: npt.NDArray[Any]) -> npt.NDArray[np.bool_]:
        """``off_schedule(index, flags, y_tick)`` of the whole record, for these rows' ``y_tick``:
        tick ``k`` (clipped to the record) is on schedule unless a tick in ``k − 2`` to
        ``k + 1`` was skipped or ``k`` is among the record's first two."""
        y_tick = np.asarray(y_tick, dtype=np.int64)
        k = np.clip(y_tick - self.first_index, 0, self.rows - 1)
        off = k < 2
        if not k.size:
            return off
        # Most ticks lie around the middle row's: judged from a window of the schedule, the
        # others one by one.
        mid = int(k[k.size // 2])
        lo, hi = max(0, mid - 2 * k.size), min(self.rows, mid + 2 * k.size)
        inside = (k >= lo) & (k < hi)
        skipped = self.skipped[np.searchsorted(self.skipped, lo - 2):np.searchsorted(self.skipped, hi + 1)]
        near_skipped = np.zeros(hi - lo + 4, dtype=bool)  # positions lo − 2 to hi + 1
        for shift in (-1, 0, 1, 2):  # skipped tick q puts q − 1 to q + 2 off schedule
            at = skipped + shift - lo + 2
            near_skipped[at[(at >= 0) & (at < near_skipped.size)]] = True
        off[inside] |= near_skipped[k[inside] - lo + 2]
        out = k[~inside]
        off[~inside] |= np.searchsorted(self.skipped, out + 1, "right") > np.searchsorted(self.skipped, out - 2, "left")
        return (y_tick >= self.first_index) & off

    def placeable(self, y_um: npt.NDArray[Any], y_tick: npt.NDArray[Any],
                  flags: npt.NDArray[Any]) -> npt.NDArray[np.bool_]:
        """Rows whose reading ``aligned_displacement`` places with the flags ``usable`` gives:
        a finite reading of a tick of the record, neither flagged nor off schedule."""
        y_tick = np.asarray(y_tick, dtype=np.int64)
        return ((y_tick >= self.first_index) & (y_tick <= self.first_index + self.rows - 1) & np.isfinite(y_um)
                & trusted(flags) & ~self.off_schedule(y_tick))


class RecordReadings:
    """The rules above over a record read in chunks, in two steps. ``scan`` every row, in
    order: it counts ``left_out``, finds the first and last tick a usable reading answers and
    keeps aside the readings recorded more than ``NEAR_ROWS`` rows from their tick (a rare
    backlog). Then ``placed`` gives, for any range of ticks, what
    ``aligned_displacement(..., interpolate=False, flags=usable(...))`` gives there, from the
    rows around the range (``rows_for``) and the readings kept aside.

    A row that repeats the reading of the row before it (the record's rows carry the latest
    reading until a newer one arrives) places the same value at the same tick as that row, so
    it is never kept aside: memory grows with the readings recorded far from their tick, not
    with the record."""

    #: Rows from its tick within which a reading's row is looked for.
    NEAR_ROWS = 4096

    def __init__(self, schedule: Schedule) -> None:
        self.schedule = schedule
        #: ``left_out`` of the rows scanned.
        self.left_out = {"unknown_tick": 0, "out_of_range": 0, "off_schedule": 0}
        #: Positions (rows from the first) of the first and last tick a usable reading answers.
        self.first_placed: int | None = None
        self.last_placed: int | None = None
        self._last: _Row | None = None
        self._far_parts: list[tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], FloatArray]] = []
        self._far: tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], FloatArray] | None = None

    def scan(self, first_row: int, y_um: npt.NDArray[Any], y_tick: npt.NDArray[Any], flags: npt.NDArray[Any]) -> None:
        """The next chunk of rows, starting at row ``first_row``."""
        if not len(y_um):
            return
        y_tick = np.asarray(y_tick, dtype=np.int64)
        y_um = np.asarray(y_um, dtype=np.float64)
        reading_flags = np.asarray(flags) & READING_FLAGS
        off = self.schedule.off_schedule(y_tick) & trusted(flags)
        marks = {"unknown_tick": flags & Y_UNKNOWN_TICK, "out_of_range": flags & Y_OUT_OF_RANGE,
                 "off_schedule": np.where(off, Y_UNKNOWN_TICK, 0)}
        last = self._last
        for key, mark in marks.items():
            self.left_out[key] += _distinct(y_um, y_tick, mark,
                                            None if last is None else (last.y_um, last.y_tick, last.marks[key]))
        # Rows carrying the same reading as the row before them.
        bits = y_um.view(np.int64)
        repeat = np.zeros(len(y_um), dtype=bool)
        repeat[1:] = (bits[1:] == bits[:-1]) & (y_tick[1:] == y_tick[:-1]) & (reading_flags[1:] == reading_flags[:-1])
        if last is not None:
            repeat[0] = (bits[0] == last.bits) & (y_tick[0] == last.y_tick) & (reading_flags[0] == last.reading_flags)
        self._last = _Row(float(y_um[-1]), int(bits[-1]), int(y_tick[-1]), int(reading_flags[-1]),
                          {key: int(mark[-1]) for key, mark in marks.items()})
        ok = self.schedule.placeable(y_um, y_tick, flags)
        if not ok.any():
            return
        k = y_tick - self.schedule.first_index
        rows = first_row + np.arange(len(y_um))
        lo, hi = int(k[ok].min()), int(k[ok].max())
        self.first_placed = lo if self.first_placed is None else min(self.first_placed, lo)
        self.last_placed = hi if self.last_placed is None else max(self.last_placed, hi)
        far = ok & ~repeat & (np.abs(rows - k) > self.NEAR_ROWS)
        if far.any():
            self._far_parts.append((rows[far], k[far], y_um[far]))
            self._far = None

    def rows_for(self, start: int, stop: int) -> tuple[int, int]:
        """The rows ``placed`` needs for the ticks at positions ``start`` to ``stop``."""
        return max(0, start - self.NEAR_ROWS), min(self.schedule.rows, stop + self.NEAR_ROWS)

    def placed(self, start: int, stop: int, first_row: int, y_um: npt.NDArray[Any], y_tick: npt.NDArray[Any],
               flags: npt.NDArray[Any]) -> FloatArray:
        """The readings answering the ticks at positions ``start`` to ``stop`` (NaN: none), as
        ``aligned_displacement`` places them, from the rows ``rows_for(start, stop)`` (their
        columns, the first being row ``first_row``) after every row was ``scan``ned."""
        y_tick = np.asarray(y_tick, dtype=np.int64)
        k = y_tick - self.schedule.first_index
        rows = first_row + np.arange(len(y_tick))
        near = self.schedule.placeable(y_um, y_tick, flags) & (k >= start) & (k < stop) \
            & (np.abs(rows - k) <= self.NEAR_ROWS)
        far_rows, far_k, far_y = self._far_readings()
        lo, hi = np.searchsorted(far_k, start, "left"), np.searchsorted(far_k, stop, "left")
        out = np.full(stop - start, np.nan)
        if lo == hi:
            out[k[near] - start] = np.asarray(y_um, dtype=np.float64)[near]
            return out
        row = np.concatenate([rows[near], far_rows[lo:hi]])
        order = np.argsort(row, kind="stable")  # the last row answering a tick wins, as there
        out[np.concatenate([k[near], far_k[lo:hi]])[order] - start] = \
            np.concatenate([np.asarray(y_um, dtype=np.float64)[near], far_y[lo:hi]])[order]
        return out

    def _far_readings(self) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], FloatArray]:
        """The readings kept aside, ordered by tick (rows in order within a tick)."""
        if self._far is None:
            parts = self._far_parts
            rows = np.concatenate([p[0] for p in parts]) if parts else np.zeros(0, np.int64)
            k = np.concatenate([p[1] for p in parts]) if parts else np.zeros(0, np.int64)
            y = np.concatenate([p[2] for p in parts]) if parts else np.zeros(0)
            order = np.argsort(k, kind="stable")
            self._far = (rows[order], k[order], y[order])
        return self._far


class _Row(NamedTuple):
    """The last row ``RecordReadings.scan`` saw: what the next chunk's first row is compared with."""

    y_um: float
    bits: int
    y_tick: int
    reading_flags: int
    marks: dict[str, int]
