"""Which tick's voltage each displacement reading answers: the one rule, used by the daemon
while it runs and by the report afterwards.

The amplifier samples its sensor when a setpoint arrives, so the reading tagged with the
sequence number of setpoint k answers the voltage of the setpoint sent before k: the tick
before it, unless ticks were skipped in between. While running, the daemon keeps the sent
ticks in ``SentTicks`` and records, with each tick's row, the latest reading (``y_um``) and
the tick it answers (``y_tick``, −1 before any). ``aligned_displacement`` then places the
recorded readings beside the ticks they answer.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from piezolin.protocol import SEQ_MODULUS
from piezolin.record import READING_FLAGS

FloatArray = npt.NDArray[np.float64]


class SentTicks:
    """The ticks whose setpoints were sent, by their sequence number (tick index mod 2¹⁶),
    each with the tick sent before it.

    A reading's tick is known only while its setpoint is among the last ``HISTORY`` ticks
    (half the sequence space): a sequence number never sent, or one whose setpoint is older,
    answers no tick the daemon can name (``answered`` gives None). A reading delayed by more
    than a whole sequence cycle (6.5 s at 10 kHz) cannot be told from a fresh one."""

    #: Ticks back from the latest setpoint within which a reading's tick is known.
    HISTORY = SEQ_MODULUS // 2

    def __init__(self) -> None:
        self._tick = [-1] * SEQ_MODULUS
        self._before = [-1] * SEQ_MODULUS
        self._last = -1

    def sent(self, index: int) -> None:
        seq = index % SEQ_MODULUS
        self._tick[seq] = index
        self._before[seq] = self._last
        self._last = index

    def answered(self, seq: int) -> int | None:
        """The tick whose voltage the reading tagged ``seq`` answers (−1: the voltage before
        the first setpoint), or None if that cannot be known."""
        seq %= SEQ_MODULUS
        k = self._tick[seq]
        if k < 0 or self._last - k >= self.HISTORY:
            return None
        return self._before[seq]


def trusted(flags: npt.NDArray[Any]) -> npt.NDArray[np.bool_]:
    """Rows whose reading can be used: no reading flag (``Y_UNKNOWN_TICK``, ``Y_OUT_OF_RANGE``)."""
    return (np.asarray(flags) & READING_FLAGS) == 0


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


def left_out_readings(y_um: npt.NDArray[Any], y_tick: npt.NDArray[Any], flags: npt.NDArray[Any]) -> int:
    """How many distinct readings of a record its flags leave out (each row repeats the latest
    reading until a newer one arrives, so a reading is counted at the first row carrying it)."""
    mark = np.asarray(flags) & READING_FLAGS
    bad = (mark != 0) & np.isfinite(y_um)
    new = np.ones(len(y_um), dtype=bool)
    new[1:] = (y_um[1:] != y_um[:-1]) | (y_tick[1:] != y_tick[:-1]) | (mark[1:] != mark[:-1])
    return int(np.count_nonzero(bad & new))
