"""The live reference's control surface: JSON lines on a Unix-domain socket."""

from __future__ import annotations

import json
import math
import os
import socket
import threading
from typing import Any


class LiveControl:
    """The live-control surface: a Unix-domain socket (mode 0600) taking JSON lines.

    ``{"cmd": "move", "y_um": 12.5, "ramp_s": 0.2}`` (or ``"u_v"`` in voltage mode),
    ``{"cmd": "status"}``, ``{"cmd": "stop"}``. Malformed lines get an error reply and change
    nothing. Nothing listens on a network port."""

    def __init__(self, path: str, handle: Any, status: Any, on_stop: Any) -> None:
        self.path = path
        self.handle, self.status, self.on_stop = handle, status, on_stop
        if os.path.exists(path):
            os.unlink(path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        old = os.umask(0o177)
        try:
            self.sock.bind(path)
        finally:
            os.umask(old)
        os.chmod(path, 0o600)
        self.sock.listen(4)
        self.sock.settimeout(0.1)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="piezolin-live", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.sock.close()
        if os.path.exists(self.path):
            os.unlink(self.path)

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            threading.Thread(target=self._client, args=(conn,), daemon=True).start()

    def _client(self, conn: socket.socket) -> None:
        conn.settimeout(0.2)
        buf = b""
        with conn:
            while not self._stop.is_set():
                try:
                    chunk = conn.recv(4096)
                except TimeoutError:
                    continue
                except OSError:
                    return
                if not chunk:
                    return
                buf += chunk
                while b"\n" in buf:
                    line, buf = buf.split(b"\n", 1)
                    reply = self.command(line)
                    try:
                        conn.sendall((json.dumps(reply) + "\n").encode())
                    except OSError:
                        return

    def command(self, line: bytes) -> dict[str, Any]:
        try:
            msg = json.loads(line)
            if not isinstance(msg, dict):
                raise ValueError("a command is a JSON object")
            cmd = msg.get("cmd")
            if cmd == "move":
                target = msg.get("y_um", msg.get("u_v"))
                ramp = msg.get("ramp_s", 0.0)
                if not isinstance(target, (int, float)) or isinstance(target, bool) or not math.isfinite(target):
                    raise ValueError(f"move needs a finite y_um (or u_v), got {target!r}")
                if not isinstance(ramp, (int, float)) or isinstance(ramp, bool) or not (0 <= ramp < 3600):
                    raise ValueError(f"ramp_s must be in [0, 3600), got {ramp!r}")
                self.handle.command(float(target), float(ramp))
                return {"ok": True}
            if cmd == "status":
                self.handle.touch()
                return {"ok": True, **self.status()}
            if cmd == "stop":
                self.on_stop("stop command")
                return {"ok": True}
            raise ValueError(f"unknown cmd {cmd!r}; use move, status or stop")
        except (ValueError, TypeError) as e:
            return {"ok": False, "error": str(e)}
