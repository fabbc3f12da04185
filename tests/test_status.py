"""``piezolin status``: a running daemon asked over its control socket (``[daemon] socket``, for
any reference kind), once, as JSON and refreshed; no daemon there; ``--plot`` without a display;
and the control socket's own rules."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_daemon import wait_ready, write_cfg

from piezolin import config, live, status


def piezolin_status(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "piezolin", "status", *args], capture_output=True, text=True,
                          timeout=60, env=env)


def test_status_of_a_running_daemon(tmp_path: Path) -> None:
    sock = tmp_path / "control.sock"
    cfg = write_cfg(tmp_path / "c.toml", bus='interface = "piezolin-sim"\nchannel = "status"\nideal = true')
    cfg.write_text(cfg.read_text().replace("[daemon]\n", f'[daemon]\nsocket = "{sock}"\nstatus_period_s = 0.1\n', 1))
    rec = tmp_path / "r.npz"
    proc = subprocess.Popen([sys.executable, "-m", "piezolin", "run", str(cfg), "--quiet", "--duration", "60",
                             "--record", str(rec)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_ready(proc)
        r = piezolin_status(str(sock), "--json")
        assert r.returncode == 0, r.stderr
        s = json.loads(r.stdout)
        assert (s["phase"], s["pid"], s["profile"], s["mode"], s["rate_hz"]) == (
            "running", proc.pid, "piezolin", "compensated", 1000.0)
        assert s["record"] == str(rec) and s["stop_reason"] is None and s["rows_lost"] == 0
        for key in ("ticks", "missed_ticks", "lateness_p99_us", "yr_um", "u_v", "y_um", "rows", "elapsed_s"):
            assert key in s, key
        r = piezolin_status(str(sock))
        assert r.returncode == 0, r.stderr
        lines = r.stdout.splitlines()
        assert lines[0] == f"piezolin daemon at {sock}: running, pid {proc.pid}, piezolin link, compensated mode"
        assert lines[1].startswith("  rate       1000 Hz for ") and " ticks, " in lines[1] and "lateness p99" in lines[1]
        assert lines[2].startswith("  last       reference ") and " µm, voltage " in lines[2]
        assert lines[3].startswith(f"  record     {rec}: ") and lines[3].endswith(" rows, 0 lost")
        r = piezolin_status(str(sock), "--watch", "--count", "3", "--interval", "0.2")
        assert r.returncode == 0, r.stderr
        watched = r.stdout.splitlines()
        assert len(watched) == 3 and all(" running  ticks " in w and " yr_um " in w for w in watched), watched
        ticks = [int(w.split(" ticks ")[1].split()[0]) for w in watched]
        assert ticks == sorted(ticks) and ticks[-1] > ticks[0]  # refreshed, not repeated
        r = piezolin_status(str(sock), "--watch", "--json", "--count", "2", "--interval", "0.1")
        assert [json.loads(x)["phase"] for x in r.stdout.splitlines()] == ["running", "running"]
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as c:  # the same socket stops it
            c.settimeout(30)
            c.connect(str(sock))
            c.sendall(b'{"cmd": "move", "y_um": 5}\n{"cmd": "stop"}\n')
            f = c.makefile("rb")
            refused, stopped = json.loads(f.readline()), json.loads(f.readline())
        assert refused == {"ok": False, "error": 'move needs a live reference ([reference] kind = "socket"); this '
                                                 "run's socket answers status and stop"}
        assert stopped == {"ok": True}
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=30)
    assert proc.returncode == 0 and "stopped: stop command" in out, err
    assert not sock.exists()
    r = piezolin_status(str(sock))
    assert r.returncode == 1 and r.stdout == ""
    assert r.stderr == (f"piezolin status: no daemon at {sock}: no such socket (is it running, with [daemon] "
                        f"socket = '{sock}'?)\n")


def test_status_without_a_daemon_says_so(tmp_path: Path) -> None:
    r = piezolin_status()  # the documented default
    assert r.returncode == 1 and status.DEFAULT_SOCKET in r.stderr and "Traceback" not in r.stderr
    stale = tmp_path / "stale.sock"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(str(stale))
    s.close()  # the file a killed daemon leaves
    r = piezolin_status(str(stale), "--watch")
    assert r.returncode == 1 and r.stderr == (f"piezolin status: no daemon at {stale}: nobody listens on the "
                                              "socket (a daemon that ended left it)\n")
    r = piezolin_status(str(tmp_path), "--interval", "0")
    assert r.returncode == 2 and "--interval must be a finite number of s > 0, got 0.0" in r.stderr


def test_plot_without_a_display_is_a_clear_error(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    r = piezolin_status(str(tmp_path / "any.sock"), "--plot", env=env)
    assert r.returncode == 1
    assert r.stderr == ("piezolin status: --plot needs a display: neither DISPLAY nor WAYLAND_DISPLAY is set "
                        "(over ssh: ssh -X)\n")


def test_status_without_a_live_reference_refuses_moves(tmp_path: Path) -> None:
    stops: list[str] = []
    lc = live.LiveControl(str(tmp_path / "c.sock"), "voltage")
    lc.serve(None, lambda: {"phase": "running", "ur_v": 1.5}, stops.append)
    try:
        assert lc.command(b'{"cmd": "status"}') == {"ok": True, "phase": "running", "ur_v": 1.5}
        assert lc.command(b'{"cmd": "move", "u_v": 3}')["ok"] is False
        assert status.ask(lc.path) == {"phase": "running", "ur_v": 1.5}
        assert lc.command(b'{"cmd": "stop"}') == {"ok": True} and stops == ["stop command"]
    finally:
        lc.close()
    assert "reference +1.500 V" in status.describe({"phase": "running", "ur_v": 1.5}, "x")


def test_daemon_socket_with_a_socket_reference_is_refused(tmp_path: Path) -> None:
    cfg = write_cfg(tmp_path / "c.toml", port=1, reference=f'kind = "socket"\nsocket = "{tmp_path / "live.sock"}"')
    cfg.write_text(cfg.read_text().replace("[daemon]\n", f'[daemon]\nsocket = "{tmp_path / "d.sock"}"\n', 1))
    with pytest.raises(config.ConfigError, match=r"\[daemon\] socket = '.*d.sock': not with \[reference\] kind = "
                                                 r"\"socket\", whose socket \(\[reference\] socket = '.*live.sock'\) "
                                                 "answers status and stop too"):
        config.load(cfg)
    cfg.write_text(cfg.read_text().replace('kind = "socket"', 'kind = "sine"\namp = 1.0\nfreq_hz = 1.0'))
    assert config.control_socket(config.load(cfg)) == ("[daemon] socket", str(tmp_path / "d.sock"))


def test_status_of_several_axes_gives_each_axis(tmp_path: Path) -> None:
    """Two axes on one amplifier (CAN FD): the reply and the printed status name each axis with
    its own reference, voltage and reading."""
    sock = tmp_path / "xy.sock"
    cfg = tmp_path / "xy.toml"
    axis = '[[axis]]\nname = "{}"\n[axis.model]\nmode = "voltage"\n[axis.reference]\nkind = "sine"\namp = 0.0\n' \
           'freq_hz = 0.0\noffset = {}\n'
    cfg.write_text('[bus]\ninterface = "piezolin-sim"\nchannel = "status-xy"\nideal = true\nchannels = 2\nfd = true\n'
                   f'data_bitrate = 5000000\n\n[daemon]\nrate_hz = 1000\nsocket = "{sock}"\nstatus_period_s = 0.05\n\n'
                   + axis.format("x", 20.0) + axis.format("y", -10.0))
    proc = subprocess.Popen([sys.executable, "-m", "piezolin", "run", str(cfg), "--quiet", "--duration", "60"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_ready(proc)
        end = time.monotonic() + 30.0
        s = status.ask(str(sock))
        while not (all(isinstance(a["y_um"], float) for a in s["axes"]) and s["rows"] > 20):  # NaN: null
            assert time.monotonic() < end, s  # a snapshot every 50 ms: one with both axes' readings
            time.sleep(0.02)
            s = status.ask(str(sock))
        got = [(a["name"], a["ur_v"], a["u_v"]) for a in s["axes"]]
        assert got == [("x", 20.0, 20.0), ("y", -10.0, -10.0)], s
        ys = [a["y_um"] for a in s["axes"]]
        assert ys[0] > 10.0 and ys[1] < -5.0, s  # each sensor its own axis's (the ideal plant's ~1.6 µm/V)
        assert (s["ur_v"], s["u_v"], s["y_um"]) == (20.0, 20.0, ys[0])  # the top level: the first axis
        lines = piezolin_status(str(sock)).stdout.splitlines()
        assert lines[2].startswith("  axis x     reference +20.000 V, voltage +20.000 V, reading +"), lines
        assert lines[3].startswith("  axis y     reference -10.000 V, voltage -10.000 V, reading -"), lines
        assert lines[4].startswith("  record     none: "), lines
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as c:
            c.settimeout(30)
            c.connect(str(sock))
            c.sendall(b'{"cmd": "stop"}\n')
            assert json.loads(c.makefile("rb").readline()) == {"ok": True}
        proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=30)
    assert proc.returncode == 0
