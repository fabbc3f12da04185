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
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np
import numpy.typing as npt

from piezolin._native import Reading
from piezolin.record import READING_FLAGS, SKIPPED, Y_OUT_OF_RANGE, Y_UNKNOWN_TICK

FloatArray = npt.NDArray[np.float64]

__all__ = [
    "NO_READING",
    "Reading",
    "ReadingQueue",
    "aligned_displacement",
    "at_range_end",
    "left_out",
    "off_schedule",
    "reading",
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
    row took them."""

    #: Readings waiting for a row at most; ticks without a fresh reading (skipped ticks, lost
    #: frames) empty the queue again.
    MAX_QUEUED = 256

    def __init__(self) -> None:
        self.fresh = self.unknown_tick = self.out_of_range = self.unrecorded = 0
        self.queued: deque[Reading] = deque()
        #: The newest reading taken in (for the status).
        self.latest = NO_READING

    def take(self, r: Reading) -> None:
        """Queues ``r``; the oldest is dropped (and counted) when the queue is full."""
        if len(self.queued) >= self.MAX_QUEUED:
            self.queued.popleft()
            self.unrecorded += 1
        self.queued.append(r)
        self.latest = r

    def next(self) -> Reading:
        """The oldest queued reading, for the row being recorded (the queue must not be empty)."""
        r = self.queued.popleft()
        flags = r.flags
        self.unknown_tick += bool(flags & Y_UNKNOWN_TICK)
        self.out_of_range += bool(flags & Y_OUT_OF_RANGE)
        self.fresh += not flags
        return r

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


def _distinct(y_um: npt.NDArray[Any], y_tick: npt.NDArray[Any], mark: npt.NDArray[Any]) -> int:
    """How many distinct readings carry a non-zero ``mark`` (each row repeats the latest
    reading until a newer one arrives, so a reading is counted at the first row carrying it)."""
    mark = np.asarray(mark)
    bad = (mark != 0) & np.isfinite(y_um)
    new = np.ones(len(y_um), dtype=bool)
    new[1:] = (y_um[1:] != y_um[:-1]) | (y_tick[1:] != y_tick[:-1]) | (mark[1:] != mark[:-1])
    return int(np.count_nonzero(bad & new))
