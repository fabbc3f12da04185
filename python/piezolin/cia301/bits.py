"""Bits on the wire and the bus budget, one definition for every link profile.

A classic CAN 2.0A data frame (11-bit identifier) with ``n`` data bytes is 47 + 8·n bits, of
which the 34 + 8·n from the start of frame to the CRC are bit-stuffed: after five equal bits
the sender inserts a sixth of the opposite value, so in the worst case one bit in four after
the first (``frame_bits``). A link's budget is the bits its frames take per tick, at the tick
rate, as a share of ``[bus] bitrate``; ``check_load`` refuses a rate above the profile's share,
naming the load and the bitrate that would carry it.

A CAN FD frame (``fd_frame_bits``) carries up to 64 bytes in the lengths ``FD_LENGTHS``; with
the bit-rate switch its arbitration and its end run at ``[bus] bitrate`` and the rest (ESI,
DLC, data, stuff count, CRC) at ``[bus] data_bitrate``, so its time on the bus is
``nominal / bitrate + data / data_bitrate`` (``check_fd_load``).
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


#: The payload lengths a CAN FD frame can have [bytes] (DLC 0–15).
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
#: A CAN FD frame's bits at the nominal bitrate: SOF, 11-bit id, RRS, IDE, FDF, res, BRS
#: (17, stuffed: 4 more at worst), then CRC delimiter, ACK slot and delimiter, EOF, IFS (13).
_FD_NOMINAL_BITS = 17 + 4 + 13


def fd_length(data_bytes: int) -> int:
    """The shortest CAN FD payload that holds ``data_bytes`` (0..64) [bytes]."""
    for n in FD_LENGTHS:
        if n >= data_bytes >= 0:
            return n
    raise ValueError(f"a CAN FD frame carries 0..64 bytes, got {data_bytes}")


def fd_frame_bits(data_bytes: int) -> tuple[int, int]:
    """Worst-case bits of a CAN FD 11-bit data frame with the bit-rate switch and
    ``data_bytes`` (one of ``FD_LENGTHS``): ``(nominal, data)``, the bits at the arbitration
    bitrate and at the data bitrate. The data phase is ESI and DLC (5) and the payload, stuffed
    one bit in four at worst, the stuff count (4) and the CRC (17 bits up to 16 bytes, 21
    above), with a fixed stuff bit before every four of those."""
    if data_bytes not in FD_LENGTHS:
        raise ValueError(f"a CAN FD frame carries one of {FD_LENGTHS} bytes, got {data_bytes}")
    stuffed = 5 + 8 * data_bytes
    crc = 17 if data_bytes <= 16 else 21
    return _FD_NOMINAL_BITS, stuffed + stuffed // 4 + 4 + crc + math.ceil((4 + crc) / 4)


def check_fd_load(frames: list[tuple[int, int]], rate_hz: float, bitrate: float, data_bitrate: float,
                  max_load: float, what: str) -> float:
    """The load of the CAN FD ``frames`` (each ``fd_frame_bits``) sent every tick at
    ``rate_hz`` with ``bitrate`` for arbitration and ``data_bitrate`` for data; ``BudgetError``
    when above ``max_load``, naming the load, the highest rate and the ``[bus] data_bitrate``
    that would carry this rate (or that none would: the arbitration alone takes too long)."""
    nominal = sum(f[0] for f in frames)
    data = sum(f[1] for f in frames)
    tick_s = nominal / bitrate + data / data_bitrate
    share = rate_hz * tick_s
    if share > max_load:
        room_s = max_load / rate_hz - nominal / bitrate
        fix = (f"[bus] data_bitrate = {math.ceil(data / room_s)} or more would carry {rate_hz:g} Hz" if room_s > 0
               else f"no data bitrate carries {rate_hz:g} Hz: the arbitration phases alone ({nominal} bits) take "
                    f"{100 * rate_hz * nominal / bitrate:.0f} % at [bus] bitrate = {bitrate:.0f}")
        raise BudgetError(
            f"{rate_hz:g} Hz needs {100 * share:.0f} % of the CAN FD bus at {bitrate:.0f} / {data_bitrate:.0f} bit/s "
            f"({what}: {nominal} + {data} bits per tick with worst-case bit stuffing), over the "
            f"{100 * max_load:.0f} % allowed: it carries at most {max_load / tick_s:.0f} Hz; {fix}"
        )
    return share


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
