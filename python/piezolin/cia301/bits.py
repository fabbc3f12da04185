"""Bits on the wire and the bus budget, one definition for every link profile.

A classic CAN 2.0A data frame (11-bit identifier) with ``n`` data bytes is 47 + 8·n bits, of
which the 34 + 8·n from the start of frame to the CRC are bit-stuffed: after five equal bits
the sender inserts a sixth of the opposite value, so in the worst case one bit in four after
the first (``frame_bits``). A link's budget is the bits its frames take per tick, at the tick
rate, as a share of ``[bus] bitrate``; ``check_load`` refuses a rate above the profile's share,
naming the load and the bitrate that would carry it.
"""

from __future__ import annotations

import math


class BudgetError(ValueError):
    """A tick rate whose frames do not fit the bus (the message names the load and what would
    carry it)."""


#: Bits of a classic frame that are not bit-stuffed (CRC delimiter, ACK, end of frame,
#: interframe space) and the stuffed ones without payload (SOF, id, RTR, IDE, r0, DLC, CRC).
_FIXED_BITS, _STUFFED_BITS = 13, 34


def frame_bits(data_bytes: int) -> int:
    """Worst-case bits of a classic 11-bit data frame with ``data_bytes`` (0..8) of payload:
    47 + 8·n plus one stuff bit per four of the 34 + 8·n stuffed bits after the first."""
    if not 0 <= data_bytes <= 8:
        raise ValueError(f"a classic frame carries 0..8 bytes, got {data_bytes}")
    stuffed = _STUFFED_BITS + 8 * data_bytes
    return _FIXED_BITS + stuffed + (stuffed - 1) // 4


def load(bits_per_tick: int, rate_hz: float, bitrate: float) -> float:
    """The share of a ``bitrate`` [bit/s] bus that ``bits_per_tick`` at ``rate_hz`` take."""
    return rate_hz * bits_per_tick / bitrate


def check_load(bits_per_tick: int, rate_hz: float, bitrate: float, max_load: float, what: str) -> float:
    """The load of ``bits_per_tick`` (``what`` they are, for the message) at ``rate_hz`` on a
    ``bitrate`` bus; ``BudgetError`` when it exceeds ``max_load``, naming the load, the highest
    rate this bitrate carries and the ``[bus] bitrate`` that would carry this rate."""
    share = load(bits_per_tick, rate_hz, bitrate)
    if share > max_load:
        top_hz = max_load * bitrate / bits_per_tick
        needed = math.ceil(rate_hz * bits_per_tick / max_load)
        raise BudgetError(
            f"{rate_hz:g} Hz needs {100 * share:.0f} % of the {bitrate:.0f} bit/s bus ({what}: {bits_per_tick} bits per "
            f"tick with worst-case bit stuffing), over the {100 * max_load:.0f} % allowed: this bitrate carries at "
            f"most {top_hz:.0f} Hz; [bus] bitrate = {needed} or more would carry {rate_hz:g} Hz (above 1 Mbit/s "
            "that is a CAN FD data phase, or a simulated bus)"
        )
    return share
