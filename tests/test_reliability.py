"""Issue 13, the daemon's side: every stop path ends at 0 V with NMT stop sent, bad input is
refused before NMT start, the live socket and the bus cannot starve the loop.

What the amplifier saw is checked on the amplifier's side: the plant process prints, when the
daemon leaves, the NMT state and the last setpoint code it was left at; the in-process plant's
node is read directly."""

from __future__ import annotations

import json
import logging
import math
import os
import select
import signal
import socket
import stat
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
from test_daemon import EXAMPLES, assert_ended_on_the_ramp, load, plant, run_cli, start_run, wait_rows, write_cfg  # noqa: F401 - plant is a fixture

from piezolin import config, daemon, link, live, record, sim
from piezolin.profiles.piezolin import frames as proto
from piezolin.cia301 import nmt
from piezolin.profiles.piezolin.link import PiezolinLink
from piezolin.profiles.piezolin.node import Faults, PlantNode

SINE = 'kind = "sine"\namp = 60.0\nfreq_hz = 1.0'
STOPPED = "NMT state 0x04, last setpoint code 0,"


def plant_saw(p: sim.PlantProcess) -> str:
    """What the plant process printed once it was stopped (its session summaries)."""
    p.stop()
    assert p.proc.stdout is not None
    return p.proc.stdout.read()


class Captured:
    """The daemon's in-process bus (``piezolin-sim``), kept for the test to look at its node."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch, node: PlantNode | None = None) -> None:
        self.bus: sim.PlantBus | None = None
        real = daemon.open_bus

        def open_bus(cfg: config.Config) -> can.BusABC:
            self.bus = sim.PlantBus(cfg.bus["channel"], node=node) if node is not None else real(cfg)  # type: ignore[assignment]
            return self.bus  # type: ignore[return-value]

        monkeypatch.setattr(daemon, "open_bus", open_bus)

    @property
    def node(self) -> PlantNode:
        assert self.bus is not None, "the bus was never opened"
        return self.bus.node


def sim_cfg(tmp_path: Path, reference: str = SINE, extra: str = "", rate: float = 1000, mode: str = "compensated",
            bus_extra: str = "") -> config.Config:
    path = write_cfg(tmp_path / "c.toml", bus=f'interface = "piezolin-sim"\nchannel = "rel"\nideal = true{bus_extra}',
                     rate=rate, mode=mode, reference=reference, extra=extra)
    return config.load(path)


def assert_brought_down(node: PlantNode) -> None:
    assert node.state == nmt.STOPPED, "NMT stop reached the amplifier"
    assert node.last_code == 0, "the last setpoint was 0 V"


# --- Defect 1: a receive error stops like a safety stop ------------------------------------


@pytest.mark.parametrize("line", [
    r"< frame 190 1.0 GG >",          # not hex
    r"< frame 190 1.0 0\xff01 >",     # a non-ASCII byte
    r"< frame 190 1.0 >",             # no data field
    r"< frame 190 soon 0001020304 >",  # not a timestamp
])
def test_receive_error_ramps_down_and_sends_nmt_stop(tmp_path: Path, plant, line: str) -> None:  # type: ignore[no-untyped-def]
    p = plant("--inject-line", f"1.0:{line}")
    cfg = write_cfg(tmp_path / "c.toml", port=p.port)
    rec_path = tmp_path / "r.npz"
    r = run_cli(cfg, "--duration", "20", "--record", str(rec_path))
    assert r.returncode == 1, r.stdout + r.stderr
    assert "bus receive failed" in r.stderr and "stopped receiving" in r.stderr
    rec = load(rec_path)
    reason = rec["stats"]["reason"]
    assert reason.startswith("bus receive failed: CanError: Failed to receive:") and "\n" not in reason
    assert "Traceback" not in reason
    assert_ended_on_the_ramp(rec)  # the fault comes near 0 V (1 s into a 1 Hz sine): a short ramp
    assert rec["index"].size < 10_000  # stopped at the fault, not at the duration
    assert STOPPED in plant_saw(p)


# --- Defect 2 and 9: the live socket ----------------------------------------------------------


class FakeHandle:
    def __init__(self) -> None:
        self.commands: list[tuple[float, float]] = []

    def command(self, target: float, ramp_s: float) -> None:
        self.commands.append((target, ramp_s))

    def touch(self) -> None:
        pass


def strict_json(text: str) -> Any:
    def no_constant(c: str) -> None:
        raise AssertionError(f"not JSON: {c}")

    return json.loads(text, parse_constant=no_constant)


def make_live(tmp_path: Path, mode: str = "compensated", status: dict[str, Any] | None = None
              ) -> tuple[live.LiveControl, FakeHandle, list[str]]:
    handle, stops = FakeHandle(), []
    lc = live.LiveControl(str(tmp_path / "live.sock"), mode)
    lc.serve(handle, lambda: dict(status or {}), stops.append)
    return lc, handle, stops


def ask(f: Any, line: str | bytes) -> Any:
    f.write(line if isinstance(line, bytes) else line.encode())
    f.write(b"\n")
    f.flush()
    return strict_json(f.readline().decode())


def test_live_bad_json_gets_an_error_reply_and_the_client_goes_on(tmp_path: Path) -> None:
    lc, handle, _ = make_live(tmp_path, status={"y_um": math.nan, "ticks": 0, "lateness_p99_us": math.inf})
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.connect(lc.path)
            f = s.makefile("rwb")
            huge = ask(f, '{"cmd": "move", "y_um": ' + "9" * 400 + "}")
            assert huge["ok"] is False and "finite y_um" in huge["error"]
            deep = ask(f, "[" * 2000 + "]" * 2000)  # within the line limit, beyond the parser's depth
            assert deep == {"ok": False, "error": "JSON nested too deeply"}
            assert ask(f, '{"cmd": "move", "u_v": 10.0}') == {
                "ok": False, "error": "move in compensated mode takes y_um, not u_v"}
            status = ask(f, '{"cmd": "status"}')  # before any reading: null, not NaN
            assert status == {"ok": True, "y_um": None, "ticks": 0, "lateness_p99_us": None}
            assert ask(f, '{"cmd": "move", "y_um": 5.0, "ramp_s": 0.1}') == {"ok": True}
        assert handle.commands == [(5.0, 0.1)]
    finally:
        lc.close()


def test_live_many_lines_at_once_are_all_answered_in_order(tmp_path: Path) -> None:
    """A client that writes 5000 commands while it reads the replies more slowly gets every
    reply in order: the server waits for it to read rather than dropping it. 5000 replies are
    more than a Unix socket buffers, so the server's socket fills whatever the machine's load."""
    lc, handle, _ = make_live(tmp_path)
    n = 5000
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.settimeout(60.0)
            s.connect(lc.path)
            lines = b"".join(b'{"cmd": "move", "y_um": %d}\n' % i for i in range(n))
            writer = threading.Thread(target=s.sendall, args=(lines,), daemon=True)
            writer.start()
            f = s.makefile("rb")
            replies = [strict_json(f.readline().decode()) for _ in range(n)]
            writer.join(60.0)
        assert replies == [{"ok": True}] * n
        assert handle.commands == [(float(i), 0.0) for i in range(n)]
    finally:
        lc.close()


def test_live_client_that_never_reads_is_dropped_and_the_others_are_served(tmp_path: Path) -> None:
    """A client that sends commands and never reads its replies holds its slot only
    ``stall_s``; meanwhile (and after) another client is answered."""
    lc, handle, _ = make_live(tmp_path)
    lc.stall_s = 5.0  # long beside the other client's exchange, short for a test
    n = 3000  # more replies than a Unix socket buffers
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as stuck, \
                socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as other:
            stuck.settimeout(60.0)
            stuck.connect(lc.path)
            stuck.sendall(b"".join(b'{"cmd": "move", "y_um": %d}\n' % i for i in range(n)))
            other.settimeout(60.0)
            other.connect(lc.path)
            hangup = select.poll()  # the server's close, seen without reading (reading would unblock it)
            hangup.register(stuck, select.POLLRDHUP)
            assert ask(other.makefile("rwb"), '{"cmd": "move", "y_um": -1}') == {"ok": True}
            assert not hangup.poll(0), "the stuck client was dropped before its stall time"
            assert hangup.poll(60_000), "the server kept a client that does not read"
            got = b""
            try:
                while chunk := stuck.recv(65536):  # the replies that fitted, then the end
                    got += chunk
            except ConnectionResetError:
                pass
            answered = got.count(b"\n")
            assert 0 < answered < n
            assert got == b'{"ok": true}\n' * answered
            # Its commands were carried out up to the reply that did not fit, and no further.
            assert (-1.0, 0.0) in handle.commands and answered + 1 <= len(handle.commands) <= answered + 2
    finally:
        lc.close()


def test_live_voltage_mode_refuses_y_um(tmp_path: Path) -> None:
    lc, handle, _ = make_live(tmp_path, mode="voltage")
    try:
        assert lc.command(b'{"cmd": "move", "y_um": 3}') == {
            "ok": False, "error": "move in voltage mode takes u_v, not y_um"}
        assert lc.command(b'{"cmd": "move", "u_v": 3}') == {"ok": True}
        assert handle.commands == [(3.0, 0.0)]
    finally:
        lc.close()


def test_live_line_too_long_is_refused_and_the_client_dropped(tmp_path: Path) -> None:
    lc, _, stops = make_live(tmp_path)
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.connect(lc.path)
            sent = 0
            with pytest.raises((BrokenPipeError, ConnectionResetError)):
                for _ in range(10):  # 10 × 1 MiB, no newline: the server stops reading long before
                    s.sendall(b"x" * (1 << 20))
                    sent += 1
            assert sent < 10
            reply = s.makefile("rb").readline()
            assert strict_json(reply.decode()) == {"ok": False, "error": f"line longer than {live.MAX_LINE} bytes; closing"}
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:  # the server lives on
            s.connect(lc.path)
            assert ask(s.makefile("rwb"), '{"cmd": "stop"}') == {"ok": True}
        assert stops == ["stop command"]
    finally:
        lc.close()


def test_live_flood_does_not_stop_the_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """End to end: a client flooding the socket without newlines is dropped, the loop runs
    on, and another client's stop command ends the run on the safe ramp."""
    sock_path = tmp_path / "live.sock"
    results: dict[str, Any] = {}

    def flood_then_stop() -> None:
        import time

        for _ in range(6000):  # the socket is bound once the loop is made (bounded: 60 s)
            if sock_path.exists():
                break
            time.sleep(0.01)
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.connect(str(sock_path))
            try:
                for _ in range(10):
                    s.sendall(b"y" * (1 << 20))
                results["flood"] = "all sent"
            except OSError as e:
                results["flood"] = type(e).__name__
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.connect(str(sock_path))
            f = s.makefile("rwb")
            results["move"] = ask(f, '{"cmd": "move", "y_um": 10.0, "ramp_s": 0.1}')
            results["stop"] = ask(f, '{"cmd": "stop"}')

    cap = Captured(monkeypatch)
    cfg = sim_cfg(tmp_path, reference=f'kind = "socket"\nsocket = "{sock_path}"\nstall_timeout_s = 30.0')
    t = threading.Thread(target=flood_then_stop)
    t.start()
    out = daemon.run(cfg, duration_s=60.0, record_path=str(tmp_path / "r.npz"))
    t.join(10)
    assert results == {"flood": results["flood"], "move": {"ok": True}, "stop": {"ok": True}}
    assert results["flood"] in ("BrokenPipeError", "ConnectionResetError")
    assert out.exit_code == 0 and out.reason == "stop command", out.reason
    assert_brought_down(cap.node)
    assert not sock_path.exists()


# --- Defects 3 and 5: the socket path, everything opened before NMT start ------------------


def test_socket_path_on_a_regular_file_is_refused_and_the_file_kept(tmp_path: Path,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    notes = tmp_path / "notes.txt"
    notes.write_text("keep me")
    cap = Captured(monkeypatch)
    out = daemon.run(sim_cfg(tmp_path, reference=f'kind = "socket"\nsocket = "{notes}"'),
                     duration_s=1.0, record_path=str(tmp_path / "r.npz"))
    assert out.exit_code == 2
    assert out.reason.startswith(f"[reference] socket = '{notes}'") and "not a socket" in out.reason
    assert notes.read_text() == "keep me"
    assert cap.bus is None  # refused before the bus was opened: nothing was sent
    assert not (tmp_path / "r.npz.rows").exists() and not (tmp_path / "r.npz").exists()


def test_socket_path_in_a_missing_directory_is_refused_before_nmt_start(tmp_path: Path) -> None:
    path = tmp_path / "no-such-dir" / "live.sock"
    cfg = write_cfg(tmp_path / "c.toml", bus='interface = "piezolin-sim"\nchannel = "rel"',
                    reference=f'kind = "socket"\nsocket = "{path}"')
    r = run_cli(cfg, "--duration", "1", "--record", str(tmp_path / "r.npz"), timeout=30)
    assert r.returncode == 2, r.stdout + r.stderr
    assert f"[reference] socket = '{path}'" in r.stderr and "No such file or directory" in r.stderr
    assert list(tmp_path.iterdir()) == [tmp_path / "c.toml"]  # no record, no rows file


def test_stale_socket_is_replaced_and_a_live_one_refused(tmp_path: Path) -> None:
    path = tmp_path / "live.sock"
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(path))
    stale.close()  # the file stays, nobody listens: what a killed daemon leaves
    lc = live.LiveControl(str(path), "compensated")
    try:
        with pytest.raises(live.LiveSocketError, match="another process is listening"):
            live.LiveControl(str(path), "compensated")
    finally:
        lc.close()
    assert not path.exists()


@pytest.mark.parametrize("long_dir", [False, True], ids=["renamed-into-place", "path-near-the-limit"])
def test_the_socket_file_appears_only_once_it_takes_connections(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, long_dir: bool) -> None:
    """A client that waits for the file and then connects must not be refused: the file must
    not be at its path before the socket listens. Near the kernel's 107-byte limit the private
    name does not fit, and the socket is bound at the path itself (still made, still 0600)."""
    where = tmp_path
    if long_dir:
        where = tmp_path / ("d" * (106 - len(f"{tmp_path}/") - len("/live.sock")))
        where.mkdir()
    path = where / "live.sock"
    assert not long_dir or len(str(path)) == 106  # the private name, 2 + pid digits longer, does not fit
    at_listen: list[bool] = []

    class Watched(socket.socket):
        def listen(self, *backlog: int) -> None:
            at_listen.append(path.exists())
            super().listen(*backlog)

    monkeypatch.setattr(live.socket, "socket", Watched)
    lc = live.LiveControl(str(path), "compensated")
    monkeypatch.undo()
    try:
        assert at_listen == [long_dir], at_listen
        assert stat.S_ISSOCK(os.lstat(path).st_mode) and stat.S_IMODE(os.lstat(path).st_mode) == 0o600
        assert sorted(p.name for p in where.iterdir()) == ["live.sock"]  # no private name left
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as c:
            c.connect(str(path))
    finally:
        lc.close()
    assert not path.exists()


# --- Defect 4: multisine from TOML --------------------------------------------------------


def test_multisine_from_toml_runs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cap = Captured(monkeypatch)
    cfg = sim_cfg(tmp_path, reference='kind = "multisine"\ntones = [[20.0, 1.0, 0.0], [10.0, 3.0, 0.5]]')
    out = daemon.run(cfg, duration_s=0.5, record_path=str(tmp_path / "r.npz"))
    assert out.exit_code == 0, out.reason
    rec = load(tmp_path / "r.npz")
    t = rec["index"][:100] / 1000.0
    want = 20.0 * np.sin(2 * np.pi * t) + 10.0 * np.sin(2 * np.pi * 3.0 * t + 0.5)
    assert np.allclose(rec["yr_um"][:100], want, atol=1e-9)
    assert_brought_down(cap.node)


def test_bad_tones_are_refused_before_the_bus_opens(tmp_path: Path) -> None:
    cfg = write_cfg(tmp_path / "c.toml", port=1, reference='kind = "multisine"\ntones = [[20.0, "fast", 0.0]]')
    r = run_cli(cfg, timeout=30)
    assert r.returncode == 2 and "[reference] tones = [[20.0, 'fast', 0.0]]" in r.stderr, r.stderr


# --- Defect 6: [bus] and [daemon] cpu -------------------------------------------------------


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (("tcp_tune = true", "tcp_tune = true\nbitrate = 0"), "[bus] bitrate = 0: must be a whole number"),
        (("tcp_tune = true", "tcp_tune = true\nbitrate = inf"), "[bus] bitrate = inf: must be a whole number"),
        (("tcp_tune = true", "tcp_tune = true\nbitrate = -500000"), "[bus] bitrate = -500000: must be"),
        (('channel = "can0"\n', ""), "[bus] interface 'socketcand' needs channel"),
        (("tcp_tune = true", "tcp_tuen = true"), "[bus] unknown key(s) 'tcp_tuen' for interface 'socketcand'"),
        (('interface = "socketcand"', 'interface = "sockettcand"'), "[bus] interface = 'sockettcand': not a python-can"),
        (("[daemon]", "[daemon]\nrt = true\ncpu = 99999"), "[daemon] cpu = 99999: not a CPU this process may run on"),
        (("[daemon]", "[daemon]\ncpu = 99999"), "[daemon] cpu = 99999: not a CPU this process may run on"),
    ],
)
def test_bad_bus_and_cpu_are_refused_naming_the_key(tmp_path: Path, edit: tuple[str, str], message: str) -> None:
    cfg = write_cfg(tmp_path / "c.toml", port=1)
    cfg.write_text(cfg.read_text().replace(*edit, 1))
    r = run_cli(cfg, timeout=30)
    assert r.returncode == 2, r.stdout + r.stderr
    assert message in r.stderr and "Traceback" not in r.stderr


def test_cpu_from_the_command_line_is_checked_too(tmp_path: Path) -> None:
    for rt in (["--rt"], []):
        r = run_cli(write_cfg(tmp_path / "c.toml", port=1), *rt, "--cpu", "99999", timeout=30)
        assert r.returncode == 2 and "[daemon] cpu = 99999" in r.stderr, r.stderr


def test_generic_and_interface_keys_are_accepted() -> None:
    cfg = config.load(EXAMPLES / "can0.toml")  # socketcan with bitrate
    assert cfg.bus["bitrate"] == 1_000_000
    config.parse({**_minimal(), "bus": {"interface": "virtual", "channel": "x", "receive_own_messages": False,
                                        "rx_queue_size": 4, "can_filters": None}})


def _minimal() -> dict[str, Any]:
    return {"model": {"mode": "voltage"}, "reference": {"kind": "sine", "amp": 1.0, "freq_hz": 1.0}}


# --- Risks: signals, the rows of a killed run -------------------------------------------------


@pytest.mark.parametrize("sig", [signal.SIGHUP, signal.SIGQUIT])
def test_sighup_and_sigquit_stop_like_sigterm(tmp_path: Path, plant, sig: signal.Signals) -> None:  # type: ignore[no-untyped-def]
    p = plant()
    rec_path = tmp_path / "r.npz"
    proc = start_run(write_cfg(tmp_path / "c.toml", port=p.port), rec_path)
    wait_rows(proc, tmp_path / "r.npz.rows", 500)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert f"signal {sig.name}" in out
    rec = load(rec_path)
    assert rec["u_v"][-1] == 0.0 and rec["index"].size >= 500
    assert STOPPED in plant_saw(p)


def test_sigint_during_the_startup_wait_is_honoured_at_once(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # The amplifier on the bus is node 0x11: the daemon (node 0x10) waits for a heartbeat
    # that never comes; SIGINT arrives once its NMT start is on the bus.
    node = PlantNode(sim.Plant(**sim.IDEAL), node_id=0x11)
    cap = Captured(monkeypatch, node)
    nmt_sent = threading.Event()
    real_handle = node.handle

    def handle(msg: can.Message, now: float) -> list[can.Message]:
        if msg.arbitration_id == nmt.COB_ID:
            nmt_sent.set()
        return real_handle(msg, now)

    node.handle = handle  # type: ignore[method-assign]
    cfg = sim_cfg(tmp_path)
    cfg.daemon["startup_timeout_s"] = 60.0

    def interrupt() -> None:
        assert nmt_sent.wait(30)
        os.kill(os.getpid(), signal.SIGINT)

    t = threading.Thread(target=interrupt)
    t.start()
    out = daemon.run(cfg, duration_s=10.0, record_path=str(tmp_path / "r.npz"))
    t.join(5)
    assert out.exit_code == 0 and out.reason == "signal SIGINT (before the first setpoint)", out.reason
    assert cap.node.setpoints == 0
    assert not (tmp_path / "r.npz").exists() and not (tmp_path / "r.npz.rows").exists()


def test_rows_of_a_killed_run_are_never_overwritten(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    rows = tmp_path / "r.npz.rows"
    rows.write_bytes(record.ROWS_MAGIC + b"rows of a run that was killed")
    cap = Captured(monkeypatch)
    out = daemon.run(sim_cfg(tmp_path), duration_s=1.0, record_path=str(tmp_path / "r.npz"))
    assert out.exit_code == 2
    assert str(rows) in out.reason and f"piezolin recover {rows}" in out.reason
    assert rows.read_bytes() == record.ROWS_MAGIC + b"rows of a run that was killed"
    assert cap.bus is None


# --- Risks: the bus: filters, the drain, EMCY, the ramp, python-can's loggers ------------------


class QueueBus(can.BusABC):
    """A bus whose received frames are a list given in advance."""

    def __init__(self, frames: list[can.Message], filters_at_source: bool = False) -> None:
        self.frames = list(frames)
        self.applied: Any = "never"
        self.filters_at_source = filters_at_source
        super().__init__("queue")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        pass

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return (self.frames.pop(0) if self.frames else None), False


class FilteringBus(QueueBus):
    def _apply_filters(self, filters: Any) -> None:
        self.applied = filters


def piezolin_link(bus: can.BusABC) -> PiezolinLink:
    return PiezolinLink(bus, proto.DEFAULT_NODE_ID, startup_timeout_s=1.0)


def test_link_filters_at_the_source_where_the_interface_can() -> None:
    codec = proto.Codec()
    bus = FilteringBus([])
    piezolin_link(bus)
    listened = (codec.displacement_id, codec.heartbeat_id, codec.emcy_id, codec.monitor_id)
    assert sorted(f["can_id"] for f in bus.applied) == sorted(listened)
    plain = QueueBus([])
    piezolin_link(plain)
    assert plain.applied == "never" and plain.filters is None  # filtered in the link instead
    # The cia401 link's cycle ids go the same way; filters the [bus] table set are left alone.
    bus = FilteringBus([])
    link.filter_at_source(bus, (0x1A0, 0x720))
    assert [(f["can_id"], f["can_mask"], f["extended"]) for f in bus.applied] == [(0x1A0, 0x7FF, False),
                                                                                 (0x720, 0x7FF, False)]
    own = [{"can_id": 0x300, "can_mask": 0x700, "extended": False}]
    bus = FilteringBus([])
    bus.set_filters(own)  # type: ignore[arg-type]
    link.filter_at_source(bus, (0x1A0,))
    assert bus.filters == own and bus.applied == own


def test_drain_goes_by_time_not_frame_count_and_skips_other_ids() -> None:
    codec = proto.Codec()
    garbage = [can.Message(arbitration_id=0x123, data=b"\0" * 8, is_extended_id=False) for _ in range(500)]
    beat = codec.encode(proto.Heartbeat(nmt.OPERATIONAL))
    emcy = codec.encode(proto.Emcy(proto.EMCY_OVERVOLTAGE, 1))
    lk = piezolin_link(QueueBus([*garbage, beat, *garbage, emcy]))
    _, events = lk.drain(budget_s=10.0)
    assert events == [link.Heartbeat(nmt.OPERATIONAL), link.Emergency(proto.EMCY_OVERVOLTAGE, 1)]
    assert lk.ignored == 1000 and lk.rx.error_count == 0
    lk = piezolin_link(QueueBus([*garbage, beat]))
    lk.drain(budget_s=0.0)  # no budget: one frame, the rest waits for the next drain
    assert lk.ignored == 1 and len(lk.bus.frames) == 500  # type: ignore[attr-defined]


def test_short_emcy_with_an_error_code_is_acted_on_and_counted() -> None:
    codec = proto.Codec()
    rx = proto.Receiver(codec)
    f = rx.accept(can.Message(arbitration_id=codec.emcy_id, data=b"\x10\x32\x05", is_extended_id=False))
    assert f == proto.Emcy(proto.EMCY_OVERVOLTAGE, 5, b"") and rx.errors == {"emcy_length": 1}
    assert rx.accept(can.Message(arbitration_id=codec.emcy_id, data=b"\0\0\0", is_extended_id=False)) is None
    assert rx.errors == {"emcy_length": 1, "malformed": 1}


class GarbageNode(PlantNode):
    """The amplifier, with ``garbage`` frames of a foreign id after every answer, and its EMCY
    sent 3 bytes long."""

    garbage = 20

    def _emit(self, frames: list[proto.Frame], now: float) -> list[can.Message]:
        out = super()._emit(frames, now)
        for m in out:
            if m.arbitration_id == self.codec.emcy_id:
                m.data, m.dlc = m.data[:3], 3
        junk = [can.Message(arbitration_id=0x123, data=b"\xee" * 8, is_extended_id=False, timestamp=now)
                for _ in range(self.garbage)]
        return out + junk if frames else out


def test_garbage_flood_and_short_emcy_stop_safely(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    node = GarbageNode(sim.Plant(**sim.IDEAL), faults=Faults(emcy_at_s=0.5))
    cap = Captured(monkeypatch, node)
    out = daemon.run(sim_cfg(tmp_path), duration_s=20.0, record_path=str(tmp_path / "r.npz"))
    assert out.exit_code == 1 and out.reason == "EMCY 0xFF00 from the amplifier", out.reason
    assert out.stats["frame_errors"] == {"emcy_length": 1}
    assert out.stats["frames_ignored"] > 10 * GarbageNode.garbage
    rec = load(tmp_path / "r.npz")
    assert rec["u_v"][-1] == 0.0 and rec["index"].size < 10_000
    assert_brought_down(cap.node)


def test_safe_ramp_is_no_faster_than_the_slew_limit(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    sim_cfg(tmp_path, mode="voltage", reference='kind = "sine"\namp = 0.0\nfreq_hz = 1.0\noffset = 40.0')
    path = tmp_path / "c.toml"  # the safe ramp alone would take 80 V / 0.2 s = 400 V/s
    path.write_text(path.read_text().replace("u_max_v = 80.0\n", "u_max_v = 80.0\nslew_v_per_s = 50.0\n"))
    cfg = config.load(path)
    assert config.safe_ramp_v_per_s(cfg.amplifier, cfg.daemon) == 50.0
    cap = Captured(monkeypatch)
    out = daemon.run(cfg, duration_s=1.0, record_path=str(tmp_path / "r.npz"))
    assert out.exit_code == 0, out.reason
    rec = load(tmp_path / "r.npz")
    ramp = np.flatnonzero(rec["flags"] & record.RAMP)
    steps = -np.diff(rec["u_v"][ramp[0] - 1:])
    assert steps.max() <= 50.0 / 1000 + 1e-9 and rec["u_v"][-1] == 0.0
    # Up from 0 V at the same limit (0.8 s to 40 V, less where a loaded machine skipped ticks:
    # a skipped tick moves nothing), then down in as many ticks sent as the voltage reached.
    u_start = rec["u_v"][ramp[0] - 1]
    assert 20.0 <= u_start <= 40.0
    assert ramp.size >= u_start / (50.0 / 1000) - 2
    assert_brought_down(cap.node)


def test_python_can_log_records_are_counted_and_incomplete_reads_shown_at_debug(
        caplog: pytest.LogCaptureFixture) -> None:
    src = logging.getLogger("can.interfaces.socketcand.socketcand")
    with caplog.at_level(logging.DEBUG, logger="piezolin.can"), link.CanLogRouter() as router:
        src.warning("Got incomplete message => waiting for more data")
        src.warning("Got incomplete message => waiting for more data")
        src.error("Failed to receive: boom")
    assert router.counts == {"socketcand_incomplete_read": 2, "error": 1}
    levels = [(r.levelname, r.getMessage()[:10]) for r in caplog.records]
    assert levels == [("DEBUG", "Got incomp"), ("DEBUG", "Got incomp"), ("ERROR", "Failed to ")]
    assert logging.getLogger("can").propagate  # given back after the run


def test_run_statistics_count_python_can_log_records(tmp_path: Path, plant) -> None:  # type: ignore[no-untyped-def]
    p = plant()
    rec_path = tmp_path / "r.npz"
    r = run_cli(write_cfg(tmp_path / "c.toml", port=p.port), "--duration", "1", "--record", str(rec_path))
    assert r.returncode == 0, r.stderr
    stats = load(rec_path)["stats"]
    assert isinstance(stats["python_can_log"], dict) and isinstance(stats["frames_ignored"], int)
    assert "incomplete message" not in r.stderr.lower()
    assert STOPPED in plant_saw(p)


def test_plant_summary_names_what_it_was_left_at(tmp_path: Path, plant) -> None:  # type: ignore[no-untyped-def]
    """The independent check itself: a daemon killed outright leaves the plant operational."""
    p = plant()
    proc = start_run(write_cfg(tmp_path / "c.toml", port=p.port), tmp_path / "r.npz")
    wait_rows(proc, tmp_path / "r.npz.rows", 300)
    proc.kill()
    proc.wait(10)
    assert "session ended: NMT state 0x05" in plant_saw(p)

