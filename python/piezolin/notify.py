"""The service manager's notifications (systemd's sd_notify protocol, sd_notify(3)).

A service started with ``Type=notify`` finds the manager's socket in ``$NOTIFY_SOCKET``: an
``AF_UNIX`` datagram socket, a path, or a name in the abstract namespace when it starts with
``@``. Each datagram is newline-separated ``KEY=VALUE`` lines: ``READY=1`` once start-up is
done, ``STATUS=…`` (what ``systemctl status`` shows), ``WATCHDOG=1`` (the keep-alive the manager
expects at least every ``$WATCHDOG_USEC`` µs, meant for the process ``$WATCHDOG_PID`` names, if
set) and ``STOPPING=1`` when the stop begins.

``from_environment()`` is None without ``$NOTIFY_SOCKET``: then nothing changes, not even a
socket is opened. A socket that cannot be reached costs one warning on stderr; the run goes on
and later datagrams are tried again (the manager may come back). Datagrams never block: one the
manager's queue cannot take is dropped and counted.
"""

from __future__ import annotations

import os
import socket
import sys
from collections.abc import Mapping
from typing import TextIO

#: The share of ``$WATCHDOG_USEC`` between two keep-alives. sd_watchdog_enabled(3) asks for
#: half; a quarter leaves the other quarter for a loop iteration that comes late.
WATCHDOG_PING_SHARE = 0.25


class Notifier:
    """The datagram socket to the service manager at ``address`` (``$NOTIFY_SOCKET``'s value).
    ``watchdog_usec``: the manager's watchdog period [µs] for this process (None: it expects no
    keep-alive). Warnings go to ``warn_to``."""

    def __init__(self, address: str, watchdog_usec: int | None = None, warn_to: TextIO | None = None) -> None:
        if not (address.startswith("/") or (address.startswith("@") and len(address) > 1)):
            raise ValueError(f"NOTIFY_SOCKET = {address!r}: not an absolute path or an @abstract name")
        self.address = address
        self._target = "\0" + address[1:] if address.startswith("@") else address
        self.watchdog_usec = watchdog_usec
        self._warn_to = warn_to
        self._warned = False
        #: Datagrams the manager did not get (unreachable socket, full queue).
        self.failed = 0
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC | socket.SOCK_NONBLOCK)

    @property
    def watchdog_interval_s(self) -> float | None:
        """How often to send ``WATCHDOG=1`` [s], or None when no keep-alive is expected."""
        if self.watchdog_usec is None:
            return None
        return WATCHDOG_PING_SHARE * self.watchdog_usec * 1e-6

    def send(self, *lines: str) -> bool:
        """One datagram of ``lines`` (``KEY=VALUE`` each); whether the manager got it."""
        try:
            self._sock.sendto("\n".join(lines).encode(), self._target)
            return True
        except OSError as e:
            self.failed += 1
            if not self._warned:
                self._warned = True
                print(f"piezolin: warning: the service manager's socket NOTIFY_SOCKET = {self.address!r} cannot be "
                      f"reached ({e.strerror or e}); running on without its notifications",
                      file=self._warn_to or sys.stderr, flush=True)
            return False

    def ready(self, status: str) -> bool:
        """Start-up done (``READY=1``), with the first keep-alive and ``status``."""
        return self.send("READY=1", *(["WATCHDOG=1"] if self.watchdog_usec is not None else []), _status(status))

    def watchdog(self) -> bool:
        return self.send("WATCHDOG=1")

    def status(self, text: str) -> bool:
        return self.send(_status(text))

    def stopping(self, status: str) -> bool:
        """The stop begins (``STOPPING=1``), saying why."""
        return self.send("STOPPING=1", _status(status))

    def close(self) -> None:
        self._sock.close()


def _status(text: str) -> str:
    """``STATUS=`` with ``text`` on one line (a newline would start another key)."""
    return "STATUS=" + " ".join(text.split())


def from_environment(environ: Mapping[str, str] | None = None, warn_to: TextIO | None = None) -> Notifier | None:
    """The notifier ``environ`` (default ``os.environ``) asks for, or None without
    ``$NOTIFY_SOCKET`` (no socket is opened). A ``$NOTIFY_SOCKET`` or ``$WATCHDOG_USEC`` that
    cannot be used is one warning naming its value; the run goes on without it."""
    env = os.environ if environ is None else environ
    address = env.get("NOTIFY_SOCKET", "")
    if not address:
        return None
    out = warn_to or sys.stderr
    try:
        watchdog_usec = _watchdog_usec(env)
    except ValueError as e:
        print(f"piezolin: warning: {e}; running on without the watchdog's keep-alive", file=out, flush=True)
        watchdog_usec = None
    try:
        return Notifier(address, watchdog_usec, warn_to)
    except ValueError as e:
        print(f"piezolin: warning: {e}; running on without the service manager's notifications", file=out, flush=True)
        return None


def _watchdog_usec(env: Mapping[str, str]) -> int | None:
    """``$WATCHDOG_USEC`` when the keep-alive is meant for this process (``$WATCHDOG_PID``
    unset or this process), else None; ``ValueError`` naming a value that is not a number."""
    text = env.get("WATCHDOG_USEC", "")
    if not text:
        return None
    pid = env.get("WATCHDOG_PID", "")
    if pid:
        if not pid.isdigit():
            raise ValueError(f"WATCHDOG_PID = {pid!r}: not a process id")
        if int(pid) != os.getpid():
            return None
    if not text.isdigit() or int(text) == 0:
        raise ValueError(f"WATCHDOG_USEC = {text!r}: not a whole number of µs > 0")
    return int(text)
