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

FloatArray = npt.NDArray[np.float64]


class SentTicks:
    """The ticks whose setpoints were sent, by the sequence number (tick index mod 256) of
    the setpoint after each."""

    def __init__(self) -> None:
        self._before = [-1] * 256
        self._last = -1

    def sent(self, index: int) -> None:
        self._before[index & 0xFF] = self._last
        self._last = index

    def answered(self, seq: int) -> int:
        """The tick whose voltage the reading tagged ``seq`` answers (−1: the voltage before
        the first setpoint)."""
        return self._before[seq & 0xFF]


def aligned_displacement(index: npt.NDArray[Any], y_um: npt.NDArray[Any], y_tick: npt.NDArray[Any],
                         interpolate: bool = True) -> FloatArray:
    """Each recorded reading placed at the tick whose voltage it answers. Ticks no reading
    answers (skipped ticks, lost frames) are NaN, or with ``interpolate`` filled in linearly
    between two readings (for metrics that need uniform sampling); before the first or after
    the last reading they stay NaN."""
    out = np.full(index.size, np.nan)
    ok = (y_tick >= index[0]) & (y_tick <= index[-1]) & np.isfinite(y_um)
    out[(y_tick[ok] - index[0]).astype(np.int64)] = y_um[ok]
    have = np.flatnonzero(np.isfinite(out))
    if interpolate and have.size >= 2:
        span = np.arange(have[0], have[-1] + 1)
        out[span] = np.interp(span, have, out[have])
    return out
