"""A simulated node (any ``piezolin.sim.Node``) behind a socketcand-protocol TCP server
on 127.0.0.1, which python-can's ``socketcand`` interface connects to as to a real socketcand
daemon (``piezolin plant``)."""

from __future__ import annotations

import logging
import selectors
import socket
import threading
import time
from collections.abc import Callable

import can

from piezolin.cia301 import bits
from piezolin.sim.node import Node

log = logging.getLogger("piezolin.sim")

LOOPBACK = "127.0.0.1"
#: Longest ``< … >`` item kept while waiting for its end [characters].
MAX_ITEM = 4096
#: Longest wait for a frame in a session [s]: the node is looked at (polled) at least this
#: often while its process runs (``piezolin.profiles.piezolin.node.STALL_S`` counts on it).
POLL_S = 0.00025


class SocketcandServer:
    """A node behind the socketcand protocol on 127.0.0.1 (one client at a time).

    ``keep_node`` False: each client gets a new node from ``make_node`` (the piezolin profile's
    amplifier, fresh for every run). True: one node for the server's life, polled while no
    client is connected too, as a powered module on a bus stays (the CiA 401 module: its
    heartbeat consumer notices a master that died and drives its fail-safe output; what it
    sends while nobody listens is lost).

    Frames sent are stamped with the wall-clock time they leave (``time.time()``), as
    socketcand stamps frames with their reception time.

    The handshake is the one python-can's client expects: ``< hi >``, then ``< ok >`` for
    ``< open CH >`` and for ``< rawmode >``, each in its own write; nothing else is sent until
    the client sends its first frame or 0.2 s have passed, so the last ``< ok >`` is read alone.
    """

    def __init__(self, make_node: Callable[[], Node], port: int = 0, channel: str = "can0",
                 keep_node: bool = False, inject: list[tuple[float, bytes]] | None = None,
                 on_session_end: Callable[[Node], None] | None = None) -> None:
        self.make_node = make_node
        self.channel = channel
        #: Fault injection: raw bytes written to the client at these times [s] after the
        #: handshake, as they are (malformed lines, non-ASCII bytes), in time order.
        self.inject = sorted(inject or [])
        self.on_session_end = on_session_end
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._sock.bind((LOOPBACK, port))
        self._sock.listen(1)
        self.port: int = self._sock.getsockname()[1]
        self._stop = threading.Event()
        self.keep_node = keep_node
        self.node: Node | None = make_node() if keep_node else None

    def stop(self) -> None:
        self._stop.set()

    def serve(self, max_seconds: float | None = None) -> None:
        """Serves clients until ``stop()`` or ``max_seconds``."""
        deadline = None if max_seconds is None else time.monotonic() + max_seconds
        idle_poll_s = 0.05 if self.node is None else min(0.01, self.node.heartbeat_s / 10.0)
        self._sock.settimeout(idle_poll_s)
        try:
            while not self._stop.is_set() and (deadline is None or time.monotonic() < deadline):
                try:
                    conn, _ = self._sock.accept()
                except TimeoutError:
                    if self.keep_node and self.node is not None:
                        self.node.poll(time.monotonic())  # nobody listens: its frames are lost
                    continue
                with conn:
                    self._session(conn, deadline)
        finally:
            self._sock.close()

    def _session(self, conn: socket.socket, deadline: float | None) -> None:
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn.settimeout(2.0)
        try:
            conn.sendall(b"< hi >")
            buf = self._expect(conn, b"< open ", b"")
            conn.sendall(b"< ok >")
            buf = self._expect(conn, b"< rawmode >", buf)
            conn.sendall(b"< ok >")
        except (OSError, ConnectionError) as e:
            log.warning("socketcand handshake failed: %s", e)
            return
        if not self.keep_node or self.node is None:
            self.node = self.make_node()
        node = self.node
        t0 = time.monotonic()
        quiet_until = t0 + 0.2
        inject = list(self.inject)
        talking = False
        conn.setblocking(False)
        sel = selectors.DefaultSelector()
        sel.register(conn, selectors.EVENT_READ)
        # Memory stays flat however long the session (it grew by 2-5 MB/min at 10 kHz, all of it
        # outside Python's objects: heap fragmentation): each read goes into one reused buffer
        # (``recv(65536)`` allocated 64 KiB per read and shrank it to the few bytes read), and
        # is split into its ``< … >`` items in one pass (slicing items off the front one by one
        # copied the rest of the text at every item whenever the plant fell behind).
        # ``pending``: what arrived after the last complete item.
        pending = buf.decode("ascii", "replace")
        arrived = True  # the handshake's last read may hold frames already
        rbuf = bytearray(65536)
        rview = memoryview(rbuf)
        try:
            while not self._stop.is_set() and (deadline is None or time.monotonic() < deadline):
                if sel.select(timeout=POLL_S):
                    try:
                        n = conn.recv_into(rbuf)
                    except BlockingIOError:
                        n = -1
                    if n == 0:
                        return
                    if n > 0:
                        pending += str(rview[:n], "ascii", "replace")
                        arrived = True
                pieces: list[str] = []
                if arrived:
                    arrived = False
                    end = pending.rfind(">")
                    if end >= 0:
                        pieces = pending[:end].split(">")
                        pending = pending[end + 1 :]
                    elif len(pending) > MAX_ITEM:
                        pending = ""  # not the protocol: no item is that long
                now = time.monotonic()
                out: list[can.Message] = []
                for piece in pieces:
                    start = piece.rfind("<")
                    msg = parse_send(piece[start:]) if start >= 0 else None
                    if msg is not None:
                        talking = True
                        # Each frame at its own time: frames that came in one TCP read must
                        # not arrive at the same instant, or the plant would hold the first
                        # setpoint for no time at all (and answer the next one with the
                        # voltage before it).
                        now = time.monotonic()
                        out += node.handle(msg, now)
                if talking or now >= quiet_until:
                    talking = True
                    out += node.poll(now)
                if out:
                    sent_at = time.time()
                    for m in out:
                        m.timestamp = sent_at
                    conn.sendall("".join(format_frame(m) for m in out).encode("ascii"))
                while inject and now - t0 >= inject[0][0]:
                    conn.sendall(inject.pop(0)[1])
        except (ConnectionError, OSError) as e:
            log.info("client gone: %s", e)
        finally:
            sel.close()
            if self.on_session_end is not None:
                self.on_session_end(node)

    @staticmethod
    def _expect(conn: socket.socket, token: bytes, buf: bytes) -> bytes:
        end_by = time.monotonic() + 5.0
        while True:
            i = buf.find(token)
            if i >= 0:
                j = buf.find(b">", i)
                if j >= 0:
                    return buf[j + 1 :]
            if time.monotonic() > end_by:
                raise ConnectionError(f"expected {token!r}, got {buf!r}")
            chunk = conn.recv(4096)
            if not chunk:
                raise ConnectionError("client closed during handshake")
            buf += chunk


def parse_send(item: str) -> can.Message | None:
    """``< send ID LEN B0 B1 … >`` (hex) as a message, or None for anything else. A length
    above 8 (one of CAN FD's) is a CAN FD frame: python-can's socketcand client writes one so,
    without its flags, and reads the answers' ``< frame >`` lines of any length (a socketcand
    daemon for classic CAN refuses them)."""
    parts = item.strip("<> ").split()
    if len(parts) < 3 or parts[0] != "send":
        return None
    try:
        can_id = int(parts[1], 16)
        n = int(parts[2], 16)
        data = bytes(int(b, 16) for b in parts[3 : 3 + n])
    except ValueError:
        return None
    if len(data) != n or n not in bits.FD_LENGTHS:
        return None
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=len(parts[1]) > 3, is_fd=n > 8)


def format_frame(msg: can.Message) -> str:
    """A message as socketcand's ``< frame ID SEC.USEC HEXBYTES >``."""
    ident = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
    ts = msg.timestamp or time.time()
    return f"< frame {ident} {ts:.6f} {bytes(msg.data).hex().upper()} >"
