"""The service manager's notifications (``piezolin.notify``, systemd's sd_notify protocol): what
``piezolin run`` sends to a fake ``$NOTIFY_SOCKET`` and when, the watchdog's keep-alive gaps
under a busy core, and the environment that asks for nothing, or for something unusable."""

from __future__ import annotations

import os
import socket
import struct
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from test_daemon import write_cfg

from piezolin import daemon, notify

#: SO_TIMESTAMPNS (Linux): the kernel stamps each datagram when it is queued, so a test process
#: descheduled by the busy core does not stretch the gaps it measures.
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)


class Manager:
    """A fake service manager: a datagram socket at ``address`` (a path, or ``@name``), each
    datagram kept with the kernel's receive time [s] (CLOCK_REALTIME)."""

    def __init__(self, address: str) -> None:
        self.address = address
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        self.sock.bind("\0" + address[1:] if address.startswith("@") else address)
        self.received: list[tuple[float, list[str]]] = []

    def take(self, timeout_s: float) -> bool:
        """Takes the datagrams that arrive within ``timeout_s``; whether any did."""
        self.sock.settimeout(timeout_s)
        got = False
        while True:
            try:
                data, anc, _, _ = self.sock.recvmsg(4096, socket.CMSG_SPACE(16))
            except (TimeoutError, BlockingIOError):
                return got
            stamp = time.time()  # where the kernel gives no timestamp
            for level, kind, payload in anc:
                if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS:
                    sec, nsec = struct.unpack("qq", payload[:16])
                    stamp = sec + nsec * 1e-9
            self.received.append((stamp, data.decode().split("\n")))
            got = True
            self.sock.settimeout(0.0)

    def keys(self) -> list[str]:
        return [line for _, lines in self.received for line in lines]

    def times_of(self, line: str) -> list[float]:
        return [t for t, lines in self.received if line in lines]

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def manager(tmp_path: Path) -> Iterator[Manager]:
    m = Manager(str(tmp_path / "notify.sock"))
    yield m
    m.close()


def sim_cfg(tmp_path: Path, daemon_keys: str = "") -> Path:
    cfg = write_cfg(tmp_path / "c.toml", bus='interface = "piezolin-sim"\nchannel = "notify"\nideal = true')
    cfg.write_text(cfg.read_text().replace("[daemon]\n", f"[daemon]\n{daemon_keys}\n", 1))
    return cfg


def run_notified(cfg: Path, manager: Manager, env: dict[str, str], *args: str,
                 timeout_s: float = 120.0) -> subprocess.CompletedProcess[str]:
    """``piezolin run`` with ``env`` added, the manager taking its datagrams while it runs."""
    proc = subprocess.Popen([sys.executable, "-m", "piezolin", "run", str(cfg), *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, **env})
    end = time.monotonic() + timeout_s
    try:
        while proc.poll() is None:
            assert time.monotonic() < end, f"the daemon still runs after {timeout_s} s"
            manager.take(0.2)
        manager.take(0.2)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=30)
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def test_watchdog_keep_alives_stay_within_half_the_period_under_a_busy_core(tmp_path: Path,
                                                                            manager: Manager) -> None:
    watchdog_s = 0.4
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])  # one core kept busy
    try:
        r = run_notified(sim_cfg(tmp_path, "status_period_s = 0.25"), manager,
                         {"NOTIFY_SOCKET": manager.address, "WATCHDOG_USEC": str(int(watchdog_s * 1e6))},
                         "--quiet", "--duration", "4", "--record", str(tmp_path / "r.npz"))
    finally:
        busy.kill()
        busy.wait(30)
    assert r.returncode == 0, r.stderr
    keys = manager.keys()
    ready, stopping = keys.index("READY=1"), keys.index("STOPPING=1")
    assert keys[0].startswith("STATUS=starting: 1000 Hz, the piezolin link") and 0 < ready < stopping
    assert keys.count("READY=1") == keys.count("STOPPING=1") == 1
    # From READY=1 (which carries the first keep-alive) to STOPPING=1: never more than half
    # the watchdog period without one, and about one per quarter period, not a flood.
    pings = manager.times_of("WATCHDOG=1")
    t_ready, t_stop = manager.times_of("READY=1")[0], manager.times_of("STOPPING=1")[0]
    assert pings[0] == t_ready
    gaps = [b - a for a, b in zip(pings, [*[p for p in pings if p <= t_stop], t_stop][1:])]
    print(f"keep-alive gaps: max {max(gaps) * 1e3:.1f} ms over {len(gaps)}")
    assert max(gaps) < watchdog_s / 2, max(gaps)
    running_s = t_stop - t_ready
    assert running_s > 3.5 and len(pings) <= running_s / (watchdog_s / 4) * 1.5 + 2, (len(pings), running_s)
    assert keys[ready:ready + 3] == ["READY=1", "WATCHDOG=1", "STATUS=running: 1000 Hz"]
    statuses = [k for k in keys[ready + 3:stopping] if k.startswith("STATUS=running: ")]
    assert len(statuses) >= 10 and all(" ticks, " in s and " missed, " in s and " µm" in s for s in statuses)
    assert [k for k in keys if k.startswith("STATUS=stopping")] == ["STATUS=stopping: duration reached"]


def test_no_watchdog_keep_alive_for_another_process(tmp_path: Path, manager: Manager) -> None:
    r = run_notified(sim_cfg(tmp_path), manager, {"NOTIFY_SOCKET": manager.address, "WATCHDOG_USEC": "400000",
                                                  "WATCHDOG_PID": "1"}, "--quiet", "--duration", "0.5")
    assert r.returncode == 0, r.stderr
    keys = manager.keys()
    assert "READY=1" in keys and "STOPPING=1" in keys and "WATCHDOG=1" not in keys


def test_an_unreachable_notify_socket_is_one_warning_and_the_run_goes_on(tmp_path: Path) -> None:
    gone = tmp_path / "nobody.sock"
    r = subprocess.run([sys.executable, "-m", "piezolin", "run", str(sim_cfg(tmp_path)), "--quiet", "--duration",
                        "1"], capture_output=True, text=True, timeout=120,
                       env={**os.environ, "NOTIFY_SOCKET": str(gone), "WATCHDOG_USEC": "100000"})
    assert r.returncode == 0, r.stderr
    warnings = [line for line in r.stderr.splitlines() if "warning" in line]
    assert warnings == [f"piezolin: warning: the service manager's socket NOTIFY_SOCKET = '{gone}' cannot be "
                        "reached (No such file or directory); running on without its notifications"]
    assert "duration reached" in r.stdout


def test_the_abstract_namespace_is_reached(tmp_path: Path) -> None:
    m = Manager(f"@piezolin-test-{os.getpid()}")
    try:
        n = notify.from_environment({"NOTIFY_SOCKET": m.address})
        assert n is not None and n.watchdog_interval_s is None
        assert n.ready("running: 1000 Hz") and n.stopping("stopping: signal SIGTERM\nsecond line")
        n.close()
        assert m.take(5.0)
        m.take(0.5)
        assert m.keys() == ["READY=1", "STATUS=running: 1000 Hz", "STOPPING=1", "STATUS=stopping: signal SIGTERM second line"]
    finally:
        m.close()


def test_without_notify_socket_nothing_is_opened(monkeypatch: pytest.MonkeyPatch) -> None:
    def no_socket(*_args: object, **_kw: object) -> None:
        raise AssertionError("a socket was opened")

    monkeypatch.setattr(notify.socket, "socket", no_socket)
    assert notify.from_environment({}) is None
    assert notify.from_environment({"NOTIFY_SOCKET": "", "WATCHDOG_USEC": "1000000"}) is None


@pytest.mark.parametrize(("env", "watchdog_usec", "warning"), [
    ({"WATCHDOG_USEC": "2000000"}, 2_000_000, None),
    ({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid())}, 2_000_000, None),
    ({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "1"}, None, None),
    ({"WATCHDOG_USEC": "soon"}, None, "WATCHDOG_USEC = 'soon': not a whole number of µs > 0"),
    ({"WATCHDOG_USEC": "0"}, None, "WATCHDOG_USEC = '0': not a whole number of µs > 0"),
    ({"WATCHDOG_USEC": "5", "WATCHDOG_PID": "me"}, None, "WATCHDOG_PID = 'me': not a process id"),
])
def test_the_watchdog_is_for_the_process_it_names(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                  env: dict[str, str], watchdog_usec: int | None,
                                                  warning: str | None) -> None:
    n = notify.from_environment({"NOTIFY_SOCKET": str(tmp_path / "n.sock"), **env})
    assert n is not None and n.watchdog_usec == watchdog_usec
    if watchdog_usec is not None:
        assert n.watchdog_interval_s == pytest.approx(watchdog_usec * 1e-6 * notify.WATCHDOG_PING_SHARE)
    n.close()
    err = capsys.readouterr().err
    assert (warning in err) if warning else err == ""


def test_a_notify_socket_that_is_not_an_address_is_a_warning(capsys: pytest.CaptureFixture[str]) -> None:
    assert notify.from_environment({"NOTIFY_SOCKET": "run/notify"}) is None
    assert "NOTIFY_SOCKET = 'run/notify': not an absolute path or an @abstract name" in capsys.readouterr().err


def test_stopping_is_sent_once_and_first_when_the_start_fails(tmp_path: Path, manager: Manager) -> None:
    # A node that never answers: exit 3 without READY=1, the stop said once.
    cfg = write_cfg(tmp_path / "c.toml", bus='interface = "virtual"\nchannel = "nobody-home-notify"')
    cfg.write_text(cfg.read_text().replace("startup_timeout_s = 3.0", "startup_timeout_s = 0.3"))
    r = run_notified(cfg, manager, {"NOTIFY_SOCKET": manager.address, "WATCHDOG_USEC": "400000"}, "--quiet")
    assert r.returncode == daemon.EXIT_STARTUP, r.stderr
    keys = manager.keys()
    assert "READY=1" not in keys and "WATCHDOG=1" not in keys
    assert keys.count("STOPPING=1") == 1 and any("no operational heartbeat" in k for k in keys)
