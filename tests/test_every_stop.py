"""Every way a run stops, for both link profiles, each checked at the device: the piezolin
amplifier node's last setpoint code and NMT state, the simulated CiA 401 module's output count
and NMT state. Each ends at 0 V with NMT stop sent: SIGINT, SIGTERM, SIGHUP, SIGQUIT, a lost
heartbeat, an EMCY from the node, a failed receive, the duration, a ``stop`` command on the
control socket, and a record running out of room. In the daemon's process (the simulated node
on the ``piezolin-sim`` bus, faults injected on that bus), and for the signals also as
separate processes (``piezolin run`` against ``piezolin plant``)."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
import test_cia401_daemon as cia
import test_daemon as pz
from test_daemon import assert_complete, assert_ended_on_the_ramp, load, wait_ready, wait_rows

from piezolin import config, daemon, record, sim
from piezolin.cia301 import emcy, nmt
from piezolin.profiles.cia401.device import Cia401Device
from piezolin.profiles.piezolin.node import PlantNode

PROFILES = ("piezolin", "cia401")
SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT)
#: When a fault is injected or a signal sent, into the run [s].
FAULT_AT_S = 0.3


def node_for(profile: str) -> PlantNode | Cia401Device:
    """The profile's simulated node around the ideal plant (the piezolin amplifier's setpoint
    watchdog at 5 s: a stall of a loaded machine is not what these tests are about)."""
    if profile == "cia401":
        return Cia401Device(sim.Plant(**sim.IDEAL), now=time.monotonic())
    return PlantNode(sim.Plant(**{**sim.IDEAL, "watchdog_s": 5.0}))


def output_of(node: PlantNode | Cia401Device) -> int:
    """What the device drives: the amplifier's last setpoint code, the module's output count."""
    return node.output_count() if isinstance(node, Cia401Device) else node.last_code


def cfg_for(profile: str, tmp_path: Path, daemon_keys: str = "") -> Path:
    """A 1 kHz run of a 60 µm / 60 V sine (in the daemon's process; the bus is the test's)."""
    if profile == "cia401":
        path = cia.write_cfg(tmp_path / "c.toml", cia.in_process_bus())
    else:
        path = pz.write_cfg(tmp_path / "c.toml", bus='interface = "piezolin-sim"\nchannel = "every-stop"')
    path.write_text(path.read_text().replace("[daemon]\n", f"[daemon]\nstatus_period_s = 0.05\n{daemon_keys}\n", 1))
    return path


class FaultBus(sim.PlantBus):
    """The node on the in-process bus; once ``armed``, ``fault`` happens: ``heartbeat`` drops
    the node's heartbeats, ``emcy`` delivers an EMCY from the node (0xFF00, generic error),
    ``receive`` makes every receive fail as an unplugged adapter's does."""

    def __init__(self, node: PlantNode | Cia401Device, fault: str | None = None) -> None:
        super().__init__("every-stop", node=node)
        self.fault = fault
        self.armed = False
        self.emcy_sent = False
        self.heartbeats_dropped = 0

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self.armed and self.fault == "receive":
            raise can.CanOperationError("adapter gone (injected)")
        if self.armed and self.fault == "emcy" and not self.emcy_sent:
            self.emcy_sent = True
            return can.Message(arbitration_id=emcy.COB_ID + self.node.node_id, data=emcy.payload(0xFF00, 0x81),
                               is_extended_id=False, timestamp=time.time()), False
        while True:
            msg, filtered = super()._recv_internal(timeout)
            if (self.armed and self.fault == "heartbeat" and msg is not None
                    and msg.arbitration_id == nmt.HEARTBEAT_COB_ID + self.node.node_id):
                self.heartbeats_dropped += 1
                continue
            return msg, filtered


def run_in_process(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, profile: str, fault: str | None = None,
                   at: Callable[[], None] | None = None, duration_s: float = 30.0, daemon_keys: str = "",
                   on_ready: Callable[[], None] | None = None) -> tuple[daemon.Outcome, dict[str, Any], FaultBus]:
    """The daemon against the profile's node; ``at()`` (or arming ``fault``) once the run is
    ``FAULT_AT_S`` in. Its outcome, record and bus."""
    bus = FaultBus(node_for(profile), fault)
    monkeypatch.setattr(daemon, "open_bus", lambda _cfg: bus)
    done = []

    def progress(elapsed_s: float) -> None:
        if elapsed_s >= FAULT_AT_S and not done:
            done.append(elapsed_s)
            bus.armed = True
            if at is not None:
                at()

    rec_path = tmp_path / "r.npz"
    out = daemon.run(config.load(cfg_for(profile, tmp_path, daemon_keys)), duration_s=duration_s,
                     record_path=str(rec_path), progress=progress, on_ready=on_ready)
    assert rec_path.exists(), out.reason
    return out, load(rec_path), bus


def assert_at_0_v_and_stopped(rec: dict[str, Any], node: PlantNode | Cia401Device) -> None:
    """The record ends on the safe ramp at 0 V, every tick in it; the device holds 0 V, stopped
    by NMT."""
    assert_complete(rec)
    assert_ended_on_the_ramp(rec)
    ramp = (rec["flags"] & record.RAMP) != 0
    assert np.all(np.abs(np.diff(rec["u_v"][ramp])) <= 80.0 / 0.2 / 1000 + 1e-9), "a ramp, not a jump"
    assert node.state == nmt.STOPPED, f"NMT stop reached the device: {node.describe()}"
    assert output_of(node) == 0, f"the device was left at 0 V: {node.describe()}"


@pytest.mark.parametrize("profile", PROFILES)
@pytest.mark.parametrize("sig", SIGNALS, ids=[s.name for s in SIGNALS])
def test_a_signal_ramps_down_and_stops_the_device(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, profile: str,
                                                  sig: signal.Signals) -> None:
    before = signal.getsignal(sig)
    out, rec, bus = run_in_process(tmp_path, monkeypatch, profile, at=lambda: os.kill(os.getpid(), sig))
    assert (out.exit_code, out.reason) == (0, f"signal {sig.name}")
    assert_at_0_v_and_stopped(rec, bus.node)
    assert np.abs(rec["u_v"]).max() > 10.0  # it was moving when signalled
    assert signal.getsignal(sig) is before, "the handler is put back"


@pytest.mark.parametrize("profile", PROFILES)
@pytest.mark.parametrize(("fault", "reason"), [
    ("heartbeat", "heartbeat lost (none for "),
    ("emcy", "EMCY 0xFF00 from the amplifier"),
    ("receive", "bus receive failed: CanOperationError: adapter gone (injected); stopped receiving"),
])
def test_a_fault_ramps_down_and_stops_the_device(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, profile: str,
                                                 fault: str, reason: str) -> None:
    out, rec, bus = run_in_process(tmp_path, monkeypatch, profile, fault)
    assert out.exit_code == daemon.EXIT_SAFETY and out.reason.startswith(reason), out.reason
    assert rec["stats"]["reason"] == out.reason
    assert_at_0_v_and_stopped(rec, bus.node)
    assert rec["index"].size < 5000  # the fault, not the 30 s duration
    if fault == "heartbeat":
        assert bus.heartbeats_dropped > 0


@pytest.mark.parametrize("profile", PROFILES)
def test_the_duration_ramps_down_and_stops_the_device(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                      profile: str) -> None:
    out, rec, bus = run_in_process(tmp_path, monkeypatch, profile, duration_s=1.0)
    assert (out.exit_code, out.reason) == (0, "duration reached")
    assert_at_0_v_and_stopped(rec, bus.node)


@pytest.mark.parametrize("profile", PROFILES)
def test_a_stop_command_on_the_control_socket_ramps_down_and_stops_the_device(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, profile: str) -> None:
    sock_path = tmp_path / "control.sock"
    ready = threading.Event()
    replies: list[dict[str, Any]] = []

    def client() -> None:
        if not ready.wait(60.0):
            return
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.settimeout(30.0)
            s.connect(str(sock_path))
            f = s.makefile("rwb")
            for line in (b'{"cmd": "status"}\n', b'{"cmd": "stop"}\n'):
                f.write(line)
                f.flush()
                replies.append(json.loads(f.readline()))

    t = threading.Thread(target=client)
    t.start()
    try:
        out, rec, bus = run_in_process(tmp_path, monkeypatch, profile, duration_s=60.0,
                                       daemon_keys=f'socket = "{sock_path}"', on_ready=ready.set)
    finally:
        ready.set()
        t.join(60.0)
    assert [r["ok"] for r in replies] == [True, True], replies
    assert (replies[0]["phase"], replies[0]["profile"]) == ("running", profile)
    assert (out.exit_code, out.reason) == (0, "stop command")
    assert_at_0_v_and_stopped(rec, bus.node)
    assert rec["index"].size < 30_000 and not sock_path.exists()


@pytest.mark.parametrize("profile", PROFILES)
def test_a_record_out_of_room_stops_while_the_ramp_still_fits(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                             profile: str) -> None:
    # A file system (or file size limit) with room for 800 rows beyond what the stop keeps.
    reserve = record.ramp_reserve_bytes(1000.0, 0.05, 0.2)
    limit = 4096 + 800 * 64 + reserve
    monkeypatch.setattr(record, "room_bytes", lambda rows_path: limit - rows_path.stat().st_size)
    out, rec, bus = run_in_process(tmp_path, monkeypatch, profile)
    assert out.exit_code == daemon.EXIT_SAFETY and out.reason.startswith("the record is running out of room: "), \
        out.reason
    assert f"for {tmp_path / 'r.npz.rows'}, less than the" in out.reason
    assert_at_0_v_and_stopped(rec, bus.node)  # every row, down the ramp to 0 V
    assert rec["stats"]["rows_lost"] == 0 and 4096 + 64 * rec["index"].size <= limit


@pytest.mark.parametrize("profile", PROFILES)
@pytest.mark.parametrize("sig", SIGNALS, ids=[s.name for s in SIGNALS])
def test_a_signal_to_the_daemon_process_stops_the_plant_process(tmp_path: Path, profile: str,
                                                                sig: signal.Signals) -> None:
    with sim.PlantProcess("--profile", profile, "--ideal", max_seconds=120) as p:
        cfg = (cia.write_cfg(tmp_path / "c.toml", cia.socketcand_bus(p.port)) if profile == "cia401"
               else pz.write_cfg(tmp_path / "c.toml", port=p.port))
        rec_path = tmp_path / "r.npz"
        proc = subprocess.Popen([sys.executable, "-m", "piezolin", "run", str(cfg), "--quiet", "--record",
                                 str(rec_path)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            wait_ready(proc)
            wait_rows(proc, tmp_path / "r.npz.rows", 300)
            proc.send_signal(sig)
            out, err = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate(timeout=30)
        assert proc.returncode == 0 and f"stopped: signal {sig.name}" in out, err
        p.stop()
        assert p.proc.stdout is not None
        saw = p.proc.stdout.read()
    # What the plant process printed when the daemon left: stopped, at 0 V.
    ended = [line for line in saw.splitlines() if "session ended: " in line]
    want = "NMT state 0x04, output count 0," if profile == "cia401" else "NMT state 0x04, last setpoint code 0,"
    assert len(ended) == 1 and want in ended[0], saw
    rec = load(rec_path)
    assert_complete(rec)
    assert_ended_on_the_ramp(rec)
