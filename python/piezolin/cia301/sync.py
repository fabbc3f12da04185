"""SYNC: COB-ID 0x080 (0x1005), no payload, or one counter byte 1..overflow (0x1019 = 2..240;
0 = no counter byte)."""

from __future__ import annotations

COB_ID = 0x080
OVERFLOW_MIN, OVERFLOW_MAX = 2, 240


class SyncError(ValueError):
    pass


def check_overflow(overflow: int) -> int:
    """``overflow`` if it is a valid 0x1019 value (0 or 2..240)."""
    if overflow != 0 and not OVERFLOW_MIN <= overflow <= OVERFLOW_MAX:
        raise SyncError(f"SYNC counter overflow (0x1019) must be 0 or 2..240, got {overflow}")
    return overflow


def payload(counter: int | None) -> bytes:
    return b"" if counter is None else bytes([counter])


class Producer:
    """The SYNC producer's counter: the k-th SYNC (k = 0, 1, …) carries ``k % overflow + 1``
    (CiA 301: the counter starts at 1 and wraps after ``overflow``); no byte when 0."""

    def __init__(self, overflow: int) -> None:
        self.overflow = check_overflow(overflow)
        self.sent = 0

    def next(self) -> tuple[int, bytes]:
        """The index of the SYNC about to be sent and its payload."""
        k = self.sent
        self.sent += 1
        return k, payload(self.counter_of(k))

    def counter_of(self, k: int) -> int | None:
        return k % self.overflow + 1 if self.overflow else None
