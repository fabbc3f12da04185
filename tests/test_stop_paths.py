"""Every way a run stops, end to end through the daemon, each with a check of what the plant
saw (its voltage back at 0 V, NMT stop received) besides the daemon's own record; and the
plant's fault injection (drop, corrupt, dropout) reaching the daemon.

The plant here is the in-process one (``PlantBus`` around a ``PlantNode`` the test holds),
handed to the daemon in place of the bus its configuration names."""

from __future__ import annotations

import json
import os
import signal
import socket
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
from test_daemon import assert_complete, load, run_cli, write_cfg

from piezolin import config, daemon, record, sim
from piezolin.profiles.piezolin import frames as proto
from piezolin.cia301 import nmt
from piezolin.profiles.piezolin.node import Faults, PlantNode

SINE = 'kind = "sine"\namp = 60.0\nfreq_hz = 1.0'


def ideal_node(faults: Faults | None = None, **plant: Any) -> PlantNode:
    """The ideal plant's node. Its watchdog (unless ``plant`` sets one) is 5 s: in this process
    a stall of the loaded machine is a real setpoint gap, and these tests are not about it."""
    return PlantNode(sim.Plant(**{**sim.IDEAL, "watchdog_s": 5.0, **plant}), faults=faults)


class CountingBus(sim.PlantBus):
    """The in-process plant, counting every send the daemon tries; with ``fail_at = k`` the
    k-th send (0: the NMT start) and every one after it fail as a dead adapter's would."""

    def __init__(self, node: PlantNode, fail_at: int | None = None) -> None:
        super().__init__("stop-paths", node=node)
        self.fail_at = fail_at
        self.attempts: list[can.Message] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.attempts.append(msg)
        if self.fail_at is not None and len(self.attempts) > self.fail_at:
            raise can.CanOperationError("adapter gone (injected)")
        super().send(msg, timeout)


def run_on(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, bus: sim.PlantBus, *, duration: float | None = 1.0,
           reference: str = SINE, daemon_keys: str = "", progress: Callable[[float], None] | None = None,
           on_ready: Callable[[], None] | None = None) -> tuple[daemon.Outcome, dict | None]:
    """The daemon against ``bus``; its outcome and record (None if it wrote none).
    ``daemon_keys``: extra ``[daemon]`` lines."""
    cfg_path = write_cfg(tmp_path / "c.toml", bus='interface = "piezolin-sim"\nchannel = "stop-paths"',
                         reference=reference)
    cfg_path.write_text(cfg_path.read_text().replace("[daemon]\n", f"[daemon]\n{daemon_keys}\n", 1))
    monkeypatch.setattr(daemon, "open_bus", lambda _cfg: bus)
    rec_path = tmp_path / "r.npz"
    out = daemon.run(config.load(cfg_path), duration_s=duration, record_path=str(rec_path), progress=progress,
                     on_ready=on_ready)
    return out, (load(rec_path) if rec_path.exists() else None)


def assert_ramped_down_and_stopped(out: daemon.Outcome, rec: dict | None, node: PlantNode,
                                   followed: bool = True) -> None:
    """The safe stop as both ends saw it: the record ends on the ramp at 0 V and the plant
    holds 0 V, stopped by NMT. ``followed = False``: the plant was not taking setpoints; then
    stopped, it brings itself to 0 V."""
    assert rec is not None, out.reason
    assert_complete(rec)
    ramp = (rec["flags"] & record.RAMP) != 0
    assert ramp[-1] and rec["u_v"][-1] == 0.0
    assert np.all(np.abs(np.diff(rec["u_v"][ramp])) <= 80.0 / 0.2 / 1000 + 1e-9), "a ramp, not a jump"
    assert node.state == nmt.STOPPED, "NMT stop received"
    if not followed:
        node.plant.native.advance(1.0)
    assert node.plant.voltage_v == 0.0


def test_sigint_ramps_down_and_stops_the_amplifier(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    node = ideal_node()

    def interrupt(elapsed_s: float) -> None:
        if elapsed_s >= 0.3:
            os.kill(os.getpid(), signal.SIGINT)  # as Ctrl-C would; the daemon's handler is installed

    before = signal.getsignal(signal.SIGINT)
    out, rec = run_on(tmp_path, monkeypatch, sim.PlantBus("stop-paths", node=node), duration=30.0,
                      daemon_keys="status_period_s = 0.05", progress=interrupt)
    assert (out.exit_code, out.reason) == (0, "signal SIGINT")
    assert_ramped_down_and_stopped(out, rec, node)
    assert rec is not None and np.abs(rec["u_v"]).max() > 10.0  # it was moving when interrupted
    assert signal.getsignal(signal.SIGINT) is before, "the handler is put back"


def test_live_stop_command_ramps_down(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    sock_path = str(tmp_path / "live.sock")
    ready = threading.Event()
    replies: list[dict] = []

    def client() -> None:
        assert ready.wait(60.0), "the daemon never became ready"
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.connect(sock_path)
            f = s.makefile("rw")
            for line in ('{"cmd": "move", "y_um": 30.0, "ramp_s": 0.05}', '{"cmd": "stop"}'):
                f.write(line + "\n")
                f.flush()
                replies.append(json.loads(f.readline()))

    t = threading.Thread(target=client)
    t.start()
    node = ideal_node()
    out, rec = run_on(tmp_path, monkeypatch, sim.PlantBus("stop-paths", node=node), duration=60.0,
                      reference=f'kind = "socket"\nsocket = "{sock_path}"\nstall_timeout_s = 30.0', on_ready=ready.set)
    t.join(30.0)
    assert [r["ok"] for r in replies] == [True, True]
    assert (out.exit_code, out.reason) == (0, "stop command")
    assert_ramped_down_and_stopped(out, rec, node)
    assert rec is not None and rec["index"].size < 30_000  # the stop, not the 60 s duration


def test_amplifier_leaving_operational_stops_safely(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    node = ideal_node()

    def reset_amplifier(elapsed_s: float) -> None:
        if elapsed_s >= 0.3 and node.state == nmt.OPERATIONAL:
            node.state = nmt.PRE_OPERATIONAL  # as after a reset: its next heartbeat says so

    out, rec = run_on(tmp_path, monkeypatch, sim.PlantBus("stop-paths", node=node), duration=30.0,
                      daemon_keys="status_period_s = 0.05", progress=reset_amplifier)
    assert out.exit_code == daemon.EXIT_SAFETY
    assert out.reason == "amplifier left operational state (NMT state 0x7F)"
    assert_ramped_down_and_stopped(out, rec, node, followed=False)
    assert rec is not None and rec["index"].size < 5000


@pytest.mark.parametrize(
    ("plant", "reference", "code"),
    [
        # The actuator's safe voltage set below what the daemon may send.
        ({"overvoltage_v": 30.0}, SINE, proto.EMCY_OVERVOLTAGE),
        # The amplifier's rails below it.
        ({"amp_limit_v": 30.0}, SINE, proto.EMCY_SATURATION),
        # A watchdog shorter than the tick: every setpoint arrives "late".
        ({"watchdog_s": 0.0005}, SINE, proto.EMCY_WATCHDOG),
    ],
    ids=["over-voltage", "saturation", "watchdog"],
)
def test_emcy_from_the_amplifier_stops_safely(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                              plant: dict, reference: str, code: int) -> None:
    node = ideal_node(**plant)
    out, rec = run_on(tmp_path, monkeypatch, sim.PlantBus("stop-paths", node=node), duration=30.0,
                      reference=reference)
    assert out.exit_code == daemon.EXIT_SAFETY
    assert out.reason == f"EMCY 0x{code:04X} from the amplifier"
    assert rec is not None and rec["stats"]["reason"] == out.reason
    assert_ramped_down_and_stopped(out, rec, node)
    assert rec["index"].size < 5000


def test_send_failure_at_start_is_a_startup_error_with_nothing_recorded(tmp_path: Path,
                                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    node = ideal_node()
    bus = CountingBus(node, fail_at=0)
    out, rec = run_on(tmp_path, monkeypatch, bus)
    assert out.exit_code == daemon.EXIT_STARTUP
    assert out.reason.startswith("bus send failed: ") and "adapter gone" in out.reason
    assert rec is None and not (tmp_path / "r.npz.rows").exists()
    assert node.state == nmt.PRE_OPERATIONAL and node.setpoints == 0


def test_send_failure_mid_run_stops_sending_at_once(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    node = ideal_node()
    bus = CountingBus(node, fail_at=301)  # NMT start, 300 setpoints, then the adapter is gone
    out, rec = run_on(tmp_path, monkeypatch, bus, duration=30.0)
    assert out.exit_code == daemon.EXIT_BUS
    assert out.reason.startswith("bus send failed: ") and "adapter gone" in out.reason
    assert len(bus.attempts) == 302, "nothing tried after the failed send (no ramp, no NMT stop)"
    assert rec is not None
    sent = (rec["flags"] & record.SKIPPED) == 0
    assert sent.sum() == 300 and not sent[-1] and rec["send_ns"][-1] == 0
    assert node.setpoints == 300


def test_send_failure_at_rest_keeps_the_stops_reason_and_says_it(tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    # 0.1 Hz in voltage mode, SIGTERM after the first tick: NMT start, 5 V, the ramp's 1 V and
    # 0 V, then the adapter is gone at the rest's first 0 V: the actuator is already at 0 V.
    node = ideal_node()
    bus = CountingBus(node, fail_at=4)
    cfg_path = write_cfg(tmp_path / "c.toml", bus='interface = "piezolin-sim"\nchannel = "stop-paths"', rate=0.1,
                         mode="voltage", reference='kind = "sine"\namp = 0.0\nfreq_hz = 0.0\noffset = 5.0')
    monkeypatch.setattr(daemon, "open_bus", lambda _cfg: bus)

    def progress(_elapsed_s: float) -> None:
        if not signalled:
            signalled.append(True)
            os.kill(os.getpid(), signal.SIGTERM)

    signalled: list[bool] = []
    out = daemon.run(config.load(cfg_path), duration_s=None, record_path=str(tmp_path / "r.npz"), progress=progress)
    assert out.exit_code == daemon.EXIT_BUS, out.reason
    assert out.reason.startswith("signal SIGTERM; bus send failed at rest, at 0 V: ") and "adapter gone" in out.reason
    assert len(bus.attempts) == 5, "nothing tried after the failed send (no NMT stop)"
    rec = load(tmp_path / "r.npz")
    assert list(rec["u_v"][(rec["flags"] & record.SKIPPED) == 0]) == [5.0, 1.0, 0.0]
    assert node.setpoints == 3


def test_bus_that_cannot_be_opened_is_exit_4_naming_it(tmp_path: Path) -> None:
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cfg = write_cfg(tmp_path / "c.toml", port=port)
    r = run_cli(cfg, "--duration", "1", "--record", str(tmp_path / "r.npz"), timeout=60)
    assert r.returncode == 4, r.stdout + r.stderr
    assert "cannot open the bus" in r.stderr and f"'port': {port}" in r.stderr
    assert not (tmp_path / "r.npz").exists() and not (tmp_path / "r.npz.rows").exists()


def fresh_readings(rec: dict) -> np.ndarray:
    """Whether each row's reading is new (its ``y_tick`` moved on)."""
    return np.concatenate([[rec["y_tick"][0] >= 0], np.diff(rec["y_tick"]) != 0])


def sent(rec: dict) -> np.ndarray:
    """Whether each row's setpoint was sent (a loaded machine skips some ticks: no setpoint,
    no answer)."""
    return (rec["flags"] & record.SKIPPED) == 0


def test_corrupted_frames_reach_the_daemon_counted_and_never_used(tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    node = ideal_node(Faults(corrupt_fraction=0.3, seed=5))
    out, rec = run_on(tmp_path, monkeypatch, sim.PlantBus("stop-paths", node=node), duration=1.0)
    assert out.exit_code == 0, out.reason
    assert rec is not None
    malformed = out.stats["frame_errors"].get("malformed", 0)
    n = int(sent(rec).sum())  # each sent setpoint is answered by one displacement frame
    assert 0.2 * n < malformed < 0.4 * n, (malformed, n)
    # A corrupted reading is dropped: about 70 % of the sent ticks get a new one, every one on
    # the plant's hysteresis loop (the ideal plant's readings are within the ±80 V loop's ±130 µm).
    fresh = fresh_readings(rec) & sent(rec)
    assert 0.6 * n < fresh.sum() < 0.8 * n
    assert np.all(np.abs(rec["y_um"][fresh]) < 130.0)


def test_dropped_frames_reach_the_daemon_as_lost(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    node = ideal_node(Faults(drop_fraction=0.2, seed=3))
    out, rec = run_on(tmp_path, monkeypatch, sim.PlantBus("stop-paths", node=node), duration=1.0)
    assert out.exit_code == 0, out.reason  # 20 % of heartbeats lost is no heartbeat loss
    assert rec is not None
    n = int(sent(rec).sum())
    # The sequence gaps count the dropped displacements and the ticks skipped (nothing sent).
    dropped = out.stats["frames_lost"] - out.stats["missed_ticks"]
    assert 0.1 * n < dropped < 0.3 * n, (out.stats["frames_lost"], out.stats["missed_ticks"], n)
    assert 0.7 * n < (fresh_readings(rec) & sent(rec)).sum() < 0.9 * n


def test_sensor_dropout_holds_the_last_reading(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    node = ideal_node(Faults(dropout=[(0.4, 0.7)]))
    out, rec = run_on(tmp_path, monkeypatch, sim.PlantBus("stop-paths", node=node), duration=1.2)
    assert out.exit_code == 0, out.reason
    assert rec is not None
    # When the plant took each setpoint, on its clock (CLOCK_MONOTONIC, from the node's start):
    # just before the send returned (send_ns), however late the tick ran on a loaded machine.
    t = rec["send_ns"] * 1e-9 - node.t0
    fresh = fresh_readings(rec)
    inside = sent(rec) & (t > 0.45) & (t < 0.65)
    # (The first setpoint's reading answers none, y_tick −1 as before any reading: left out.)
    first = rec["index"][sent(rec)][0]
    outside = sent(rec) & (rec["index"] > first) & (t > 0.1) & ((t < 0.35) | (t > 0.8))
    assert not fresh[inside].any(), "no reading within the dropout"
    stale = np.flatnonzero(outside & ~fresh)
    assert stale.size == 0, ("a reading every sent tick outside it", [
        (int(rec["index"][i]), round(float(t[i]), 4), rec["y_tick"][max(i - 3, 0):i + 2].tolist(),
         rec["flags"][max(i - 3, 0):i + 2].tolist()) for i in stale[:5]])
    held = rec["y_um"][inside]
    assert np.all(held == held[0]), "the last reading before the dropout is held"


def test_record_ring_overflow_fails_the_run_saying_how_many_rows(tmp_path: Path,
                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    # A 2-row ring at 5 kHz: the writer, sleeping 2 ms whenever it finds the ring empty, comes
    # back to ~10 rows each time, and the ring drops all but 2.
    from piezolin._native import RtLoop

    def tiny_ring(cfg: config.Config, rows_path: Path | None) -> RtLoop:
        return RtLoop(config=cfg.loop, rows_path=rows_path, ring=2,
                      rows_metadata=record.rows_metadata(cfg.raw, cfg.model_mode) if rows_path is not None else "")

    monkeypatch.setattr(daemon, "make_loop", tiny_ring)
    node = ideal_node()
    # The simulated bus has no bit timing; 5 Mbit/s lets 5 kHz pass the bus-load check.
    cfg_path = write_cfg(tmp_path / "c.toml", bus='interface = "piezolin-sim"\nchannel = "stop-paths"\nbitrate = 5000000',
                         rate=5000)
    monkeypatch.setattr(daemon, "open_bus", lambda _cfg: sim.PlantBus("stop-paths", node=node))
    out = daemon.run(config.load(cfg_path), duration_s=0.5, record_path=str(tmp_path / "r.npz"))
    lost = out.stats["ring_overflow"]
    assert lost > 0
    assert out.exit_code == daemon.EXIT_SAFETY
    assert f"record ring overflowed: {lost} rows lost" in out.reason
    rec = load(tmp_path / "r.npz")
    assert rec["index"].size + lost == out.stats["ticks"] + out.stats["missed_ticks"]  # every tick kept or counted
    assert rec["stats"]["ring_overflow"] == lost and rec["stats"]["exit_code"] == 1
    assert node.state == nmt.STOPPED and node.plant.voltage_v == 0.0  # the run itself stopped safely


def test_a_signal_while_stopping_does_not_cut_the_stop_short(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # A second Ctrl-C (or a SIGTERM from a supervisor) arriving while NMT stop goes out and the
    # record is written: the stop is already under way, so it must finish, not raise.
    stop = daemon._Session.stop

    def signalled_stop(self: Any, *args: Any, **kwargs: Any) -> None:
        os.kill(os.getpid(), signal.SIGINT)
        stop(self, *args, **kwargs)

    monkeypatch.setattr(daemon._Session, "stop", signalled_stop)
    from test_daemon import run_in_process

    out = run_in_process(tmp_path, "signal-in-stop", duration=0.2)
    assert out.exit_code == 0 and out.reason == "duration reached", out.reason
    assert out.record_path is not None
    rec = load(tmp_path / "r.npz")
    assert_complete(rec)
    assert rec["u_v"][-1] == 0.0
