"""The daemon's control socket: JSON lines on a Unix-domain socket. It answers ``status`` and
``stop`` for any run that has one (``[daemon] socket``, or a live reference's ``[reference]
socket``) and, for a live reference, ``move``.

One thread serves every client with a selector, doing a bounded piece of work between two
system calls (each of which lets the tick's thread take the GIL): at most ``MAX_READ`` bytes
read and ``MAX_LINES_PER_READ`` lines answered per client at a time, lines no longer than
``MAX_LINE`` bytes (a longer one gets an error reply and the client is dropped), newlines
searched only in what arrived since the last search.

Replies go out as the client reads them: while a client's reply is still queued (its socket
buffer full because it has not read), that client's further lines wait, unread, in the kernel;
the others are served as usual. A client that leaves a reply unread for ``STALL_S`` is dropped.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import selectors
import socket
import stat
import threading
import time
from collections.abc import Callable
from typing import Any

#: Longest command line accepted [bytes], newline excluded.
MAX_LINE = 4096
#: Bytes read from one client at a time.
MAX_READ = 4096
#: Lines answered for one client before the others (and the tick) get a turn.
MAX_LINES_PER_READ = 8
#: Clients connected at once; more are answered with an error and closed.
MAX_CLIENTS = 8
#: A client that leaves a reply unread this long [s] is dropped (its slot freed).
STALL_S = 10.0


class LiveSocketError(ValueError):
    """The socket path cannot be used (the message names the path)."""


def _clear_stale_socket(path: str) -> None:
    """Removes ``path`` if it is a socket nobody listens on; refuses anything else there."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return
    if not stat.S_ISSOCK(st.st_mode):
        raise LiveSocketError(f"{path} exists and is not a socket (left as it is); choose another path")
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    probe.settimeout(0.5)
    try:
        probe.connect(path)
    except (ConnectionRefusedError, FileNotFoundError):
        os.unlink(path)  # a socket a dead process left
        return
    except OSError as e:
        raise LiveSocketError(f"{path}: cannot tell whether the socket there is in use: {e}") from e
    finally:
        probe.close()
    raise LiveSocketError(f"{path}: another process is listening on this socket")


def _listening_socket(path: str) -> socket.socket:
    """A Unix socket (mode 0600) listening at ``path``; ``LiveSocketError`` naming the path if
    it cannot be made.

    Bound under a private name beside ``path`` and renamed onto it once listening, so that the
    file appears only when connections are taken: a client that waits for the file to exist
    never meets a bound socket that still refuses it. Where the private name cannot be bound
    (it is longer, and the kernel limits socket paths to 107 bytes) it binds ``path`` itself,
    which leaves that short window open."""
    private = os.path.join(os.path.dirname(path), f".{os.path.basename(path)}.{os.getpid()}")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    old = os.umask(0o177)
    bound: str | None = None
    try:
        try:
            sock.bind(private)
            bound = private
        except OSError:
            sock.bind(path)
            bound = path
        os.chmod(bound, 0o600)
        sock.listen(4)
        if bound != path:
            os.rename(bound, path)
    except OSError as e:
        sock.close()
        if bound is not None:  # made here (a stale one at ``path`` was cleared before)
            with contextlib.suppress(OSError):
                os.unlink(bound)
        raise LiveSocketError(f"cannot make the socket {path}: {e.strerror or e}") from e
    finally:
        os.umask(old)
    return sock


def json_safe(value: Any) -> Any:
    """``value`` with every non-finite float as None, so that the reply is valid JSON."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value


class _Client:
    def __init__(self, conn: socket.socket) -> None:
        self.conn = conn
        self.buf = bytearray()
        self.scanned = 0  # bytes of ``buf`` known to hold no newline
        self.out = bytearray()  # reply bytes the client has not taken yet
        self.waiting = False  # watched for writability (``out`` could not all go out)
        self.blocked_since = 0.0  # monotonic time [s] of the last progress while ``out`` is queued


class LiveControl:
    """The control surface: a Unix-domain socket (mode 0600) taking JSON lines.

    ``{"cmd": "move", "y_um": 12.5, "ramp_s": 0.2}`` (``"u_v"`` instead in voltage mode; the
    other key is refused; only with a live reference), ``{"cmd": "status"}``,
    ``{"cmd": "stop"}``. Malformed lines get an error reply and change nothing. Nothing listens
    on a network port.

    Made in two steps so that the socket is bound before the amplifier starts: the
    constructor binds ``path`` (``LiveSocketError`` if it cannot: a missing directory, a file
    that is not a stale socket), ``serve`` starts answering."""

    def __init__(self, path: str, mode: str) -> None:
        self.path = path
        self.target_key = "u_v" if mode == "voltage" else "y_um"
        self.other_key = "y_um" if mode == "voltage" else "u_v"
        self.mode = mode
        _clear_stale_socket(path)
        self.sock = _listening_socket(path)
        self.sock.setblocking(False)
        self.handle: Any = None
        self.status: Callable[[], dict[str, Any]] = dict
        self.on_stop: Callable[[str], None] = lambda _r: None
        self.stall_s = STALL_S
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def serve(self, handle: Any, status: Callable[[], dict[str, Any]], on_stop: Callable[[str], None]) -> None:
        """Starts answering: moves go to ``handle`` (a ``LiveHandle``; None: the reference is
        not live, and moves are refused), ``status`` gives the status reply, ``on_stop(reason)``
        is the stop command's."""
        self.handle, self.status, self.on_stop = handle, status, on_stop
        self._thread = threading.Thread(target=self._serve, name="piezolin-live", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        self.sock.close()
        try:
            if stat.S_ISSOCK(os.lstat(self.path).st_mode):
                os.unlink(self.path)
        except FileNotFoundError:
            pass

    def _serve(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self.sock, selectors.EVENT_READ, None)
        clients: dict[socket.socket, _Client] = {}
        pending: set[_Client] = set()  # clients with whole lines not yet answered and no reply queued
        try:
            while not self._stop.is_set():
                for key, events in sel.select(timeout=0.0 if pending else 0.1):
                    if key.data is None:
                        self._accept(sel, clients)
                        continue
                    c = key.data
                    if events & selectors.EVENT_WRITE:  # the client took (some of) its reply
                        if not self._flush(sel, c) or (not c.out and not self._answer(sel, c, pending)):
                            self._drop(sel, clients, pending, c)
                    elif c not in pending:  # a client's unanswered lines first: its buffer stays bounded
                        if not self._read(c) or not self._answer(sel, c, pending):
                            self._drop(sel, clients, pending, c)
                for c in list(pending):
                    if not self._answer(sel, c, pending):
                        self._drop(sel, clients, pending, c)
                now = time.monotonic()
                for c in [c for c in clients.values() if c.out and now - c.blocked_since > self.stall_s]:
                    self._drop(sel, clients, pending, c)
        finally:
            for c in list(clients.values()):
                c.conn.close()
            sel.close()

    def _accept(self, sel: selectors.BaseSelector, clients: dict[socket.socket, _Client]) -> None:
        try:
            conn, _ = self.sock.accept()
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._stop.set()
            return
        conn.setblocking(False)
        if len(clients) >= MAX_CLIENTS:
            _send_last(conn, {"ok": False, "error": f"at most {MAX_CLIENTS} clients at once"})
            conn.close()
            return
        c = _Client(conn)
        clients[conn] = c
        sel.register(conn, selectors.EVENT_READ, c)

    @staticmethod
    def _drop(sel: selectors.BaseSelector, clients: dict[socket.socket, _Client], pending: set[_Client],
              c: _Client) -> None:
        pending.discard(c)
        if clients.pop(c.conn, None) is not None:
            sel.unregister(c.conn)
        c.conn.close()

    @staticmethod
    def _read(c: _Client) -> bool:
        """Reads what one client sent (at most ``MAX_READ`` bytes); False once it has gone."""
        try:
            chunk = c.conn.recv(MAX_READ)
        except (BlockingIOError, InterruptedError):
            return True
        except OSError:
            return False
        if not chunk:
            return False
        c.buf += chunk
        return True

    def _answer(self, sel: selectors.BaseSelector, c: _Client, pending: set[_Client]) -> bool:
        """Answers up to ``MAX_LINES_PER_READ`` whole lines of ``c``, stopping early while a
        reply is queued; False to drop the client."""
        for _ in range(MAX_LINES_PER_READ):
            i = c.buf.find(b"\n", c.scanned)
            if i < 0:
                c.scanned = len(c.buf)
                pending.discard(c)
                if len(c.buf) > MAX_LINE:
                    _send_last(c.conn, {"ok": False, "error": f"line longer than {MAX_LINE} bytes; closing"})
                    return False
                return True
            if i > MAX_LINE:
                _send_last(c.conn, {"ok": False, "error": f"line longer than {MAX_LINE} bytes; closing"})
                return False
            line = bytes(c.buf[:i])
            del c.buf[: i + 1]
            c.scanned = 0
            c.out += _encode(self.command(line))
            if not self._flush(sel, c):
                return False
            if c.out:  # the client's socket is full: its next lines wait until it reads
                pending.discard(c)
                return True
        pending.add(c)
        return True

    @staticmethod
    def _flush(sel: selectors.BaseSelector, c: _Client) -> bool:
        """Sends what the client can take of its queued reply, watching for writability while
        some is left; False if the client has gone."""
        was_blocked = c.waiting
        try:
            sent = c.conn.send(c.out)
        except (BlockingIOError, InterruptedError):
            sent = 0
        except OSError:
            return False
        del c.out[:sent]
        if c.out and (sent or not was_blocked):
            c.blocked_since = time.monotonic()  # a stall is counted from the last progress
        if bool(c.out) != was_blocked:
            c.waiting = bool(c.out)
            sel.modify(c.conn, selectors.EVENT_WRITE if c.waiting else selectors.EVENT_READ, c)
        return True

    def command(self, line: bytes) -> dict[str, Any]:
        """The reply to one command line (never raises)."""
        try:
            msg = json.loads(line)
            if not isinstance(msg, dict):
                raise ValueError("a command is a JSON object")
            cmd = msg.get("cmd")
            if cmd == "move":
                if self.handle is None:
                    raise ValueError("move needs a live reference ([reference] kind = \"socket\"); this run's "
                                     "socket answers status and stop")
                if self.other_key in msg:
                    raise ValueError(f"move in {self.mode} mode takes {self.target_key}, not {self.other_key}")
                target: Any = msg.get(self.target_key)
                ramp: Any = msg.get("ramp_s", 0.0)
                if not _finite_number(target):
                    raise ValueError(f"move needs a finite {self.target_key}, got {_short(target)}")
                if not _finite_number(ramp) or not 0 <= ramp < 3600:
                    raise ValueError(f"ramp_s must be in [0, 3600), got {_short(ramp)}")
                self.handle.command(float(target), float(ramp))
                return {"ok": True}
            if cmd == "status":
                if self.handle is not None:
                    self.handle.touch()
                return {"ok": True, **self.status()}
            if cmd == "stop":
                self.on_stop("stop command")
                return {"ok": True}
            raise ValueError(f"unknown cmd {_short(cmd)}; use move, status or stop")
        except RecursionError:
            return {"ok": False, "error": "JSON nested too deeply"}
        except Exception as e:  # any bad line gets a reply, the server lives on
            return {"ok": False, "error": str(e) or type(e).__name__}


def _encode(reply: dict[str, Any]) -> bytes:
    return (json.dumps(json_safe(reply), allow_nan=False) + "\n").encode()


def _send_last(conn: socket.socket, reply: dict[str, Any]) -> None:
    """Best effort, for a client about to be closed: what does not fit its socket is lost."""
    try:
        conn.send(_encode(reply))
    except OSError:
        pass


def _finite_number(v: Any) -> bool:
    """A JSON number a float holds finitely (a 400-digit integer does not)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    try:
        return math.isfinite(float(v))
    except OverflowError:
        return False


def _short(v: Any) -> str:
    text = repr(v)
    return text if len(text) <= 40 else f"{text[:37]}..."
