"""NMT: commands (0x000 ``[command, node]``, node 0 = all), states, the boot-up and heartbeat
frames (0x700 + N ``[state]``, boot-up ``[0x00]``) and the heartbeat consumer (0x1016)."""

from __future__ import annotations

from dataclasses import dataclass

COB_ID = 0x000
HEARTBEAT_COB_ID = 0x700  # + N

START, STOP, ENTER_PRE_OPERATIONAL, RESET_NODE, RESET_COMMUNICATION = 0x01, 0x02, 0x80, 0x81, 0x82
BOOT_UP, STOPPED, OPERATIONAL, PRE_OPERATIONAL = 0x00, 0x04, 0x05, 0x7F

STATE_NAMES = {BOOT_UP: "boot-up", STOPPED: "stopped", OPERATIONAL: "operational", PRE_OPERATIONAL: "pre-operational"}


def command(cmd: int, node: int) -> bytes:
    """The NMT frame's payload."""
    return bytes([cmd, node])


def heartbeat(state: int) -> bytes:
    """A heartbeat (or, with ``BOOT_UP``, the boot-up message) payload."""
    return bytes([state])


def consumer_entry(node: int, time_ms: int) -> int:
    """A 0x1016 entry: watch ``node``'s heartbeat, expiring after ``time_ms`` (0 = off)."""
    return (node & 0x7F) << 16 | (time_ms & 0xFFFF)


@dataclass
class _Watch:
    time_s: float
    last_s: float | None = None
    expired: bool = False


class HeartbeatConsumer:
    """Watches the heartbeats of the nodes in 0x1016. Monitoring of a node starts with its
    first heartbeat (CiA 301); it expires once per silence longer than the consumer time."""

    def __init__(self) -> None:
        self._watch: dict[int, _Watch] = {}

    def configure(self, entries: list[int]) -> None:
        """From the 0x1016 entries; restarts monitoring."""
        self._watch = {}
        for e in entries:
            node, ms = e >> 16 & 0x7F, e & 0xFFFF
            if node and ms:
                self._watch[node] = _Watch(ms / 1000.0)

    def heard(self, node: int, now: float) -> bool:
        """A heartbeat from ``node``; True when it ends an expired silence."""
        w = self._watch.get(node)
        if w is None:
            return False
        w.last_s = now
        was, w.expired = w.expired, False
        return was

    def expired(self, now: float) -> list[int]:
        """Nodes whose silence passed their consumer time since the last call."""
        out = []
        for node, w in self._watch.items():
            if w.last_s is not None and not w.expired and now - w.last_s > w.time_s:
                w.expired = True
                out.append(node)
        return out
