"""``piezolin status``: what a running daemon is doing, asked over its control socket
(``piezolin.live``: ``{"cmd": "status"}``), once, refreshed (``watch``) or as a live plot of
reference and reading (``plot``).

The daemon has a control socket when its configuration gives one: ``[daemon] socket``, or a
live reference's ``[reference] socket``. ``DEFAULT_SOCKET`` is the one the example service
(``examples/piezolin.service``, ``RuntimeDirectory=piezolin``) configures. The daemon refreshes
what it answers every ``[daemon] status_period_s``.
"""

from __future__ import annotations

import json
import math
import os
import socket
import sys
import time
from collections import deque
from typing import Any, TextIO

from piezolin import live

#: The control socket ``piezolin status`` asks when given none.
DEFAULT_SOCKET = "/run/piezolin/piezolin.sock"


class NoDaemon(Exception):
    """No daemon answers at the socket (the message says what was found there)."""


def ask(path: str, timeout_s: float = 5.0) -> dict[str, Any]:
    """The status reply of the daemon at ``path`` (its keys, without ``ok``); ``NoDaemon``
    saying why not."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout_s)
        try:
            s.connect(path)
            s.sendall(b'{"cmd": "status"}\n')
            line = s.makefile("rb").readline(live.MAX_LINE * 16)
        except FileNotFoundError:
            raise NoDaemon(f"no daemon at {path}: no such socket (is it running, with [daemon] socket = {path!r}?)") from None
        except ConnectionRefusedError:
            raise NoDaemon(f"no daemon at {path}: nobody listens on the socket (a daemon that ended left it)") from None
        except PermissionError:
            raise NoDaemon(f"{path}: permission denied (the socket is its daemon's user's only, mode 0600)") from None
        except TimeoutError:
            raise NoDaemon(f"no answer from {path} within {timeout_s:g} s") from None
        except OSError as e:
            raise NoDaemon(f"{path}: {e.strerror or e}") from None
    try:
        reply = json.loads(line)
    except ValueError:
        raise NoDaemon(f"{path}: not a piezolin daemon's answer: {line[:80]!r}") from None
    if not isinstance(reply, dict) or reply.get("ok") is not True:
        raise NoDaemon(f"{path}: the daemon refused: {reply.get('error') if isinstance(reply, dict) else reply!r}")
    reply.pop("ok")
    return reply


def _num(v: Any, fmt: str, unit: str = "") -> str:
    return "–" if not isinstance(v, (int, float)) or (isinstance(v, float) and not math.isfinite(v)) else \
        f"{v:{fmt}}{unit}"


def reference_key(s: dict[str, Any]) -> str:
    """The reply's reference key: ``ur_v`` in voltage mode, else ``yr_um``."""
    return "ur_v" if "ur_v" in s else "yr_um"


def describe(s: dict[str, Any], path: str) -> str:
    """The reply as a few lines for a person (the last values of each axis of several)."""
    ref = reference_key(s)
    unit = " V" if ref == "ur_v" else " µm"
    stop = f" (stopping: {s['stop_reason']})" if s.get("stop_reason") else ""
    values = [(f"axis {a.get('name', '?')}", a) for a in s["axes"]] if s.get("axes") else [("last", s)]
    return "\n".join([
        f"piezolin daemon at {path}: {s.get('phase', '?')}{stop}, pid {s.get('pid', '?')}, "
        f"{s.get('profile', '?')} link, {s.get('mode', '?')} mode",
        f"  rate       {_num(s.get('rate_hz'), 'g', ' Hz')} for {_num(s.get('elapsed_s'), '.1f', ' s')}: "
        f"{_num(s.get('ticks'), 'd')} ticks, {_num(s.get('missed_ticks'), 'd')} missed, "
        f"lateness p99 {_num(s.get('lateness_p99_us'), '.1f', ' µs')}",
        *[f"  {label:10} reference {_num(v.get(ref), '+.3f', unit)}, voltage {_num(v.get('u_v'), '+.3f', ' V')}, "
          f"reading {_num(v.get('y_um'), '+.3f', ' µm')}" for label, v in values],
        f"  record     {s.get('record') or 'none'}: {_num(s.get('rows'), 'd')} rows, "
        f"{_num(s.get('rows_lost'), 'd')} lost",
    ])


def line(s: dict[str, Any]) -> str:
    """The reply as one line (``--watch``)."""
    ref = reference_key(s)
    return (f"{time.strftime('%H:%M:%S')} {s.get('phase', '?'):8} ticks {_num(s.get('ticks'), 'd')} "
            f"missed {_num(s.get('missed_ticks'), 'd')} p99 {_num(s.get('lateness_p99_us'), '.0f', ' µs')} "
            f"{ref} {_num(s.get(ref), '+.3f')} u_v {_num(s.get('u_v'), '+.2f')} y_um {_num(s.get('y_um'), '+.3f')} "
            f"rows {_num(s.get('rows'), 'd')}")


def watch(path: str, interval_s: float, count: int | None, as_json: bool, out: TextIO = sys.stdout) -> None:
    """A line (or a JSON object) per ``interval_s`` until ``count`` of them (None: until
    Ctrl-C); ``NoDaemon`` once it does not answer."""
    n = 0
    while count is None or n < count:
        s = ask(path)
        print(json.dumps(s) if as_json else line(s), file=out, flush=True)
        n += 1
        if count is None or n < count:
            time.sleep(interval_s)


def display_problem(environ: dict[str, str] | None = None) -> str | None:
    """Why a plot window cannot open here (no display), or None."""
    env = os.environ if environ is None else environ
    if sys.platform.startswith("linux") and not (env.get("DISPLAY") or env.get("WAYLAND_DISPLAY")):
        return "--plot needs a display: neither DISPLAY nor WAYLAND_DISPLAY is set (over ssh: ssh -X)"
    return None


def plot(path: str, interval_s: float, count: int | None, history: int = 600) -> None:
    """A window plotting the reference and the reading as the daemon reports them, the last
    ``history`` replies, refreshed every ``interval_s`` until it is closed, Ctrl-C or ``count``
    replies. ``RuntimeError`` without a display or an interactive matplotlib backend."""
    problem = display_problem()
    if problem is not None:
        raise RuntimeError(problem)
    try:
        import matplotlib.pyplot as plt
    except ImportError:
        raise RuntimeError("--plot needs matplotlib: pip install 'piezolin[plot]'") from None
    if plt.get_backend().lower() in ("agg", "pdf", "ps", "svg", "cairo", "template"):
        raise RuntimeError(f"--plot needs an interactive matplotlib backend, not {plt.get_backend()!r} "
                           "(install tkinter or PyQt, or set MPLBACKEND)")
    first = ask(path)
    ref = reference_key(first)
    t: deque[float] = deque(maxlen=history)
    r: deque[float] = deque(maxlen=history)
    y: deque[float] = deque(maxlen=history)
    fig, ax = plt.subplots()
    (ref_line,) = ax.plot([], [], label=f"reference {ref}")
    (y_line,) = ax.plot([], [], label="reading y_um")
    ax.set_xlabel("run time [s]")
    ax.legend(loc="upper left")
    fig.canvas.manager.set_window_title(f"piezolin status {path}")  # type: ignore[union-attr]
    plt.show(block=False)

    def add(s: dict[str, Any]) -> None:
        t.append(_float(s.get("elapsed_s")))
        r.append(_float(s.get(ref)))
        y.append(_float(s.get("y_um")))

    add(first)
    n = 1
    while plt.fignum_exists(fig.number) and (count is None or n < count):
        ref_line.set_data(t, r)
        y_line.set_data(t, y)
        ax.relim()
        ax.autoscale_view()
        plt.pause(interval_s)
        add(ask(path))
        n += 1


def _float(v: Any) -> float:
    return float(v) if isinstance(v, (int, float)) else math.nan
