"""The simulated plant: offline, as a protocol node, as the in-process ``piezolin-sim`` bus, and
as a separate socketcand process that a python-can client drives."""

import math
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest
from conftest import PAPER, sine

import piezolin as pl
from piezolin._native import Plant as NativePlant
from piezolin.profiles.piezolin import frames as proto
from piezolin import sim
from piezolin.cia301 import nmt
from piezolin.profiles.piezolin.node import Faults, PlantNode


def test_ideal_plant_is_the_model_through_the_dac() -> None:
    plant = sim.Plant(**sim.IDEAL)
    u = sine(80, 0.1, 1000, 1.5)
    y = plant.run(u, 1000.0)
    lsb_v = 100.0 / 32767
    y_model = pl.BoucWen(**PAPER).simulate(u)
    assert np.max(np.abs(y - y_model)) <= lsb_v * (1.6 + 0.9)
    y_quant = pl.BoucWen(**PAPER).simulate(np.round(u / lsb_v) * lsb_v)
    np.testing.assert_allclose(y, y_quant, atol=1e-9)


def test_default_plant_has_hysteresis_lag_creep_and_noise() -> None:
    plant = sim.Plant()
    u = sine(80, 1.0, 1000, 3)
    y = plant.run(u, 1000.0)
    last = slice(2000, 3000)
    assert 40 < pl.hysteresis_percent(u[last], y[last]) < 60
    y_quiet = sim.Plant(noise_um=0.0, resolution_um=0.0).run(u, 1000.0)
    assert np.std(y - y_quiet) == pytest.approx(0.010, rel=0.1)
    np.testing.assert_array_equal(sim.Plant(seed=3).run(u, 1000.0), sim.Plant(seed=3).run(u, 1000.0))
    # Lag: a 5 V step (small enough not to slew) settles as the 1 ms first-order lag does,
    # 1 − e^(−t/τ), the 5 kHz amplifier (32 µs) adding little (creep left out: its fastest
    # mode, 12.5 ms, would add to the first milliseconds).
    fs = 10_000.0
    step = sim.Plant(noise_um=0.0, resolution_um=0.0, creep=[]).run(np.full(200, 5.0), fs)
    assert step[4] / step[-1] == pytest.approx(1 - np.exp(-0.5), abs=0.01)  # 0.5 ms
    assert step[9] / step[-1] == pytest.approx(1 - np.exp(-1.0), abs=0.01)  # 1 ms
    # Creep: 40 V held 20 s; from 0.1 s on the output rises by dp·U·Σ gain·(e^(−0.1/τ) − e^(−20/τ))
    # over the default modes, which follow the logarithmic law (1.5 % of dp·U per decade of
    # time: about 3.5 % from 0.1 s to 20 s); without creep it holds.
    modes = NativePlant.default_params()["creep"]
    hold = np.full(2000, 40.0)
    y_hold = sim.Plant(noise_um=0.0, resolution_um=0.0).run(hold, 100.0)
    lsb_v = 100.0 / 32767
    dp_u = 1.6 * np.round(40.0 / lsb_v) * lsb_v
    rise = dp_u * sum(g * (np.exp(-0.1 / tau) - np.exp(-20.0 / tau)) for g, tau in modes)
    assert y_hold[-1] - y_hold[10] == pytest.approx(rise, rel=0.02)
    assert rise == pytest.approx(dp_u * 0.015 * np.log10(20.0 / 0.1), rel=0.1)  # the log law
    flat = sim.Plant(noise_um=0.0, resolution_um=0.0, creep=[]).run(hold, 100.0)
    assert flat[-1] == flat[10]


def test_step_per_sample_matches_run() -> None:
    u = sine(50, 1, 500, 1)
    a = sim.Plant(seed=2)
    b = sim.Plant(seed=2)
    b.native.enable(True)
    np.testing.assert_array_equal(a.run(u, 500.0), [b.step(x, 1 / 500) for x in u])


def test_plant_parameters_are_checked(tmp_path: Path) -> None:
    with pytest.raises(pl.ParameterError, match="lag_tau_s must be finite and >= 0, got -1"):
        sim.Plant(lag_tau_s=-1)
    with pytest.raises(pl.ParameterError, match="unknown plant parameter"):
        sim.Plant(lag=1)
    cfg = tmp_path / "plant.toml"
    cfg.write_text(
        "[plant]\nnoise_um = 0.0\nlag_tau_s = 0.002\n[plant.model]\ndp = 1.5\na = 0.8\nb = 0.01\ngamma = 0.006\n"
        "[[plant.creep]]\ngain = 0.01\ntau_s = 2.0\n"
    )
    p = sim.Plant.from_toml(cfg)
    assert p.true_model.dp == 1.5 and p.params["creep"] == [(0.01, 2.0)]
    cfg.write_text("[plant]\nnoise_um = -1.0\n")
    with pytest.raises(pl.ParameterError, match="plant.toml: noise_um"):
        sim.Plant.from_toml(cfg)
    cfg.write_text("[plant\n")
    with pytest.raises(pl.ParameterError, match="plant.toml: not valid TOML"):
        sim.Plant.from_toml(cfg)


@pytest.mark.parametrize("kw", [{"heartbeat_s": math.nan}, {"heartbeat_s": 0.0}, {"monitor_s": math.nan}])
def test_node_timing_parameters_are_checked(kw: dict[str, float]) -> None:
    (name, value), = kw.items()
    with pytest.raises(pl.ParameterError, match=f"{name} must be > 0, got {value}"):
        PlantNode(sim.Plant(), **kw)  # type: ignore[arg-type]


def node(**kw: object) -> PlantNode:
    return PlantNode(sim.Plant(**sim.IDEAL, watchdog_s=0.05), now=0.0, **kw)  # type: ignore[arg-type]


def decode(n: PlantNode, msgs: list[can.Message]) -> list[proto.Frame]:
    return [n.codec.decode(m) for m in msgs]


def test_node_starts_on_nmt_and_answers_setpoints() -> None:
    n = node()
    c = n.codec
    sp = c.encode(proto.Setpoint((c_ := n.plant.native.code(40.0),), 0))
    assert decode(n, n.handle(sp, 0.001)) == []  # pre-operational: ignored
    assert proto.Heartbeat(nmt.PRE_OPERATIONAL) in decode(n, n.poll(0.002))
    out = decode(n, n.handle(c.encode(proto.Nmt(nmt.START, 0x10)), 0.003))
    assert out == [proto.Heartbeat(nmt.OPERATIONAL)]
    d, mon = decode(n, n.handle(c.encode(proto.Setpoint((c_,), 1)), 0.004))
    assert isinstance(d, proto.Displacement) and d.seq == 1 and d.nm == (0,)
    assert isinstance(mon, proto.Monitor)
    # Each reading is taken when a setpoint arrives: the response to the previous one.
    (d,) = decode(n, n.handle(c.encode(proto.Setpoint((c_,), 2)), 0.005))
    assert isinstance(d, proto.Displacement) and d.seq == 2
    assert d.um[0] == pytest.approx(pl.BoucWen(**PAPER).step(40.0), abs=0.01)
    # Monitor frames come every monitor_s (10 ms) whatever the setpoint rate: 100 ms at 10 kHz.
    frames = [f for i in range(1000) for f in decode(n, n.handle(c.encode(proto.Setpoint((c_,), i % 256)), 0.006 + 1e-4 * i))]
    assert sum(isinstance(f, proto.Monitor) for f in frames) in (10, 11)
    assert sum(isinstance(f, proto.Displacement) for f in frames) == 1000


def test_node_watchdog_emcy_and_injected_faults() -> None:
    n = node(faults=Faults(emcy_at_s=0.5, heartbeat_stop_s=0.3))
    c = n.codec
    n.handle(c.encode(proto.Nmt(nmt.START, 0x10)), 0.0)
    n.handle(c.encode(proto.Setpoint((n.plant.native.code(20.0),), 0)), 0.01)
    frames = []
    t = 0.01
    while t < 0.6:
        t += 0.01
        frames += decode(n, n.poll(t))
    emcy = [f for f in frames if isinstance(f, proto.Emcy)]
    assert [e.error_code for e in emcy] == [proto.EMCY_WATCHDOG, proto.EMCY_INJECTED]
    assert n.plant.voltage_v == 0.0  # ramped down
    hb_times = [f for f in frames if isinstance(f, proto.Heartbeat)]
    assert 2 <= len(hb_times) <= 4  # heartbeats at 0.1 s until 0.3 s


def test_node_reports_a_watchdog_trip_that_the_next_setpoint_ends() -> None:
    # Nothing polls the node between two setpoints 0.2 s apart (as when the daemon stalls and
    # an in-process bus has nobody waiting on it): the trip is still reported, once.
    n = node()  # watchdog 50 ms
    c = n.codec
    n.handle(c.encode(proto.Nmt(nmt.START, 0x10)), 0.0)
    n.handle(c.encode(proto.Setpoint((n.plant.native.code(20.0),), 0)), 0.01)
    late = decode(n, n.handle(c.encode(proto.Setpoint((n.plant.native.code(20.0),), 1)), 0.21))
    assert [f.error_code for f in late if isinstance(f, proto.Emcy)] == [proto.EMCY_WATCHDOG]
    after = decode(n, n.handle(c.encode(proto.Setpoint((0,), 2)), 0.211)) + decode(n, n.poll(0.212))
    assert not any(isinstance(f, proto.Emcy) for f in after)


def test_setpoints_that_queued_in_a_stall_of_the_plant_take_their_ticks() -> None:
    """``piezolin plant --rate-hz`` (``tick_s``) does not run for 5.5 ms and then reads five
    setpoints at once: each takes effect at its tick, the first one too, so every reading is
    that of a plant that got each setpoint on time (the daemon sent them on time; the stall
    was the simulator's own). Applied when read, the first would hold the voltage before it
    for the whole stall and the rest would follow half a tick late."""
    codes = [2000 * (k + 1) for k in range(16)]  # a ramp: 6 V a tick at the actuator

    def readings(stalled: bool) -> dict[int, float]:
        n = PlantNode(sim.Plant(noise_um=0.0, resolution_um=0.0), now=0.0, tick_s=0.001)
        c = n.codec
        n.handle(c.encode(proto.Nmt(nmt.START, 0x10)), 0.0)
        got: dict[int, float] = {}
        for k, code in enumerate(codes):
            read_at = 0.001 * (k + 1)  # setpoint k's tick
            if stalled and 10 <= k <= 14:
                read_at = 0.0155 + 1e-6 * (k - 10)  # all five read after the stall, in order
            for f in decode(n, n.handle(c.encode(proto.Setpoint((code,), k)), read_at)):
                if isinstance(f, proto.Displacement):
                    got[f.seq] = f.um[0]
        return got

    on_time, stalled = readings(False), readings(True)
    assert sorted(stalled) == list(range(16)) and on_time[15] > 50.0
    assert all(abs(stalled[k] - on_time[k]) <= 0.0011 for k in range(16)), {
        k: (on_time[k], stalled[k]) for k in range(16) if abs(stalled[k] - on_time[k]) > 0.0011}


def test_node_sensor_dropout_sends_no_displacement() -> None:
    n = node(faults=Faults(dropout=[(0.1, 0.2)]))
    c = n.codec
    n.handle(c.encode(proto.Nmt(nmt.START, 0x10)), 0.0)
    got = {}
    for i in range(30):
        t = 0.01 * (i + 1)
        got[round(t, 2)] = [f for f in decode(n, n.handle(c.encode(proto.Setpoint((0,), i)), t))
                            if isinstance(f, proto.Displacement)]
    assert all(got[t] == [] for t in got if 0.1 <= t < 0.2)
    assert all(len(got[t]) == 1 for t in got if t < 0.1 or t >= 0.2)
    with pytest.raises(pl.ParameterError, match="end > start"):
        Faults(dropout=[(0.2, 0.1)])


def test_node_drop_and_corrupt() -> None:
    n = node(faults=Faults(drop_fraction=0.5, corrupt_fraction=0.5, seed=1))
    c = n.codec
    n.handle(c.encode(proto.Nmt(nmt.START, 0x10)), 0.0)
    got = []
    for i in range(200):
        got += n.handle(c.encode(proto.Setpoint((0,), i % 256)), 0.001 * (i + 1))
    rx = proto.Receiver(c)
    ok = [f for f in (rx.accept(m) for m in got) if isinstance(f, proto.Displacement)]
    assert 20 < len(ok) < 80
    assert rx.errors.get("malformed", 0) > 20


def test_plant_bus_is_a_python_can_interface() -> None:
    bus = can.Bus(interface="piezolin-sim", channel="test-plant-bus", ignore_config=True)
    try:
        assert isinstance(bus, sim.PlantBus) and isinstance(bus, can.BusABC)
        c = bus.node.codec
        bus.send(c.encode(proto.Nmt(nmt.START, 0x10)))
        rx = proto.Receiver(c)
        seen: list[proto.Frame] = []
        for i in range(50):
            bus.send(c.encode(proto.Setpoint((bus.node.plant.native.code(10.0 * i / 50),), i)))
        while (m := bus.recv(timeout=0.0)) is not None:
            assert m.channel == "test-plant-bus"
            f = rx.accept(m)
            if f is not None:
                seen.append(f)
        disp = [f for f in seen if isinstance(f, proto.Displacement)]
        assert len(disp) == 50
        assert any(isinstance(f, proto.Heartbeat) and f.state == nmt.OPERATIONAL for f in seen)
    finally:
        bus.shutdown()


def test_plant_bus_answers_in_the_senders_send_and_keeps_its_heartbeat() -> None:
    # A fake monotonic clock in steps of 1/1024 s (exact in binary): the heartbeats, every
    # 1/16 s, follow it, not the wall clock.
    ticks = [0]

    def clock() -> float:
        return 100.0 + ticks[0] / 1024

    bus = sim.PlantBus("test-plant-sync", node=PlantNode(sim.Plant(), heartbeat_s=1 / 16, now=clock()),
                       clock=clock)
    try:
        c = bus.node.codec
        rx = proto.Receiver(c)
        bus.send(c.encode(proto.Nmt(nmt.START, 0x10)))
        while bus.recv(timeout=0.0) is not None:
            pass
        for i in range(20):
            ticks[0] += 1
            bus.send(c.encode(proto.Setpoint((0,), i)))
            # The answer is queued by the time send returns: no waiting.
            m = bus.recv(timeout=0.0)
            assert m is not None, f"setpoint {i}: no answer by the time send returned"
            answer = rx.accept(m)
            assert isinstance(answer, proto.Displacement) and answer.seq == i, answer
            while bus.recv(timeout=0.0) is not None:  # monitor frames
                pass
        # With nothing sent, a receiver polling the bus every 8/1024 s (longer than its poll_s)
        # still gets the heartbeats: each at the first poll from its due time k/16 s, which is
        # 4/1024 s later here (the polls fall at 20 + 8j).
        beats = []
        while ticks[0] < 400:
            ticks[0] += 8
            while (m := bus.recv(timeout=0.0)) is not None:
                if isinstance(rx.accept(m), proto.Heartbeat):
                    beats.append(ticks[0])
        assert beats == [64 * k + 4 for k in range(1, 7)], beats
    finally:
        bus.shutdown()
    with pytest.raises(can.CanOperationError, match="shut down"):
        bus.send(c.encode(proto.Setpoint((0,), 0)))


def test_plant_bus_receiver_waiting_in_real_time_wakes_for_the_heartbeat() -> None:
    with sim.PlantBus("test-plant-wait", node=PlantNode(sim.Plant(), heartbeat_s=0.05)) as bus:
        rx = proto.Receiver(bus.node.codec)
        while bus.recv(timeout=0.0) is not None:  # the heartbeat due at start
            pass
        # Nothing is sent: the next heartbeat comes from the receiver's own wait (a generous
        # timeout, returned from as soon as the frame is there).
        m = bus.recv(timeout=30.0)
        assert m is not None and isinstance(rx.accept(m), proto.Heartbeat)


def test_plant_bus_from_configuration_keywords() -> None:
    with can.Bus(interface="piezolin-sim", channel="test-plant-ideal", ideal=True, node_id=0x22,
                 ignore_config=True) as bus:
        assert isinstance(bus, sim.PlantBus)
        assert bus.node.plant.params == sim.IDEAL and bus.node.codec.node_id == 0x22


@pytest.fixture
def plant_process(tmp_path: Path):  # type: ignore[no-untyped-def]
    # The default plant, with a watchdog that a stall of this (paced, loaded) test does not trip.
    (tmp_path / "plant.toml").write_text("[plant]\nwatchdog_s = 3.0\n")
    p = sim.PlantProcess("--config", str(tmp_path / "plant.toml"), max_seconds=60)
    yield p
    p.stop()


def test_separate_process_socketcand_client(plant_process) -> None:  # type: ignore[no-untyped-def]
    bus = can.Bus(interface="socketcand", channel="can0", host="127.0.0.1", port=plant_process.port, tcp_tune=True,
                  ignore_config=True)
    try:
        c = proto.Codec(0x10)
        rx = proto.Receiver(c)
        bus.send(c.encode(proto.Nmt(nmt.START, 0x10)))
        frames: list[proto.Frame] = []
        for i in range(100):
            bus.send(c.encode(proto.Setpoint((round(20.0 / 100 * 32767),), i)))
            while (m := bus.recv(timeout=0.0)) is not None:
                if (f := rx.accept(m)) is not None:
                    frames.append(f)
            time.sleep(0.002)

        def complete() -> bool:  # every answer in, and an operational heartbeat seen
            return (sum(isinstance(f, proto.Displacement) for f in frames) >= 100
                    and any(isinstance(f, proto.Heartbeat) and f.state == nmt.OPERATIONAL for f in frames))

        end = time.monotonic() + 30.0  # bounded: 30 s for the answers, then 0.2 s more for a duplicate
        while time.monotonic() < end:
            m = bus.recv(timeout=0.05)
            if m is not None and (f := rx.accept(m)) is not None:
                frames.append(f)
            if complete():
                end = min(end, time.monotonic() + 0.2)
        disp = [f for f in frames if isinstance(f, proto.Displacement)]
        assert len(disp) == 100, len(disp)
        expected = pl.BoucWen(**PAPER).step(20.0)
        assert disp[-1].um[0] == pytest.approx(expected, rel=0.1)  # creep and lag make it approximate
        assert any(isinstance(f, proto.Heartbeat) and f.state == nmt.OPERATIONAL for f in frames)
        assert rx.error_count == 0
    finally:
        bus.shutdown()
    assert plant_process.stop() == 0
    assert plant_process.proc.stdout is not None and "stopped" in plant_process.proc.stdout.read()


def test_plant_cli_rejects_bad_config(tmp_path: Path) -> None:
    cfg = tmp_path / "p.toml"
    cfg.write_text("[plant]\nwatchdog_s = 0\n")
    r = subprocess.run([sys.executable, "-m", "piezolin", "plant", "--port", "0", "--config", str(cfg)],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "watchdog_s must be > 0" in r.stderr
    assert "listening" not in r.stdout  # refused before it listened


def test_plant_process_that_cannot_start_says_why(tmp_path: Path) -> None:
    cfg = tmp_path / "p.toml"
    cfg.write_text("[plant]\nwatchdog_s = 0\n")
    with pytest.raises(RuntimeError, match="the plant did not start: .*watchdog_s must be > 0"):
        sim.PlantProcess("--config", str(cfg))


def test_socketcand_frames_in_one_read_each_reach_the_plant() -> None:
    """Two setpoints in one TCP segment: the reading answering the second holds the first's
    voltage (it was applied, not overwritten at the same instant)."""
    server = sim.SocketcandServer(lambda: PlantNode(sim.Plant(**sim.IDEAL)), port=0)
    t = threading.Thread(target=server.serve, kwargs={"max_seconds": 20.0}, daemon=True)
    t.start()
    c = proto.Codec(0x10)
    try:
        with socket.create_connection(("127.0.0.1", server.port), timeout=5.0) as s:
            assert s.recv(64) == b"< hi >"
            s.sendall(b"< open can0 >")
            assert s.recv(64) == b"< ok >"
            s.sendall(b"< rawmode >")
            assert s.recv(64) == b"< ok >"

            def send(*msgs: can.Message) -> None:
                s.sendall(b"".join(f"< send {m.arbitration_id:03X} {m.dlc} {' '.join(f'{b:02X}' for b in m.data)} >"
                                   .encode() for m in msgs))

            send(c.encode(proto.Nmt(nmt.START, 0x10)))
            # The node's answer to NMT start, an operational heartbeat (bounded: 5 s), before
            # the two setpoints go out together.
            answer, end = "", time.monotonic() + 5.0
            while f"< frame {c.heartbeat_id:03X} " not in answer:
                assert time.monotonic() < end, f"no heartbeat after NMT start within 5 s: {answer!r}"
                answer += s.recv(65536).decode()
            code_40v = sim.Plant(**sim.IDEAL).native.code(40.0)
            send(c.encode(proto.Setpoint((code_40v,), 1)), c.encode(proto.Setpoint((0,), 2)))
            text, end = "", time.monotonic() + 5.0
            disp: dict[int, float] = {}
            while len(disp) < 2 and time.monotonic() < end:
                text += s.recv(65536).decode()
                for item in text.split(">")[:-1]:
                    parts = item.strip("< ").split()
                    if parts[:1] == ["frame"] and int(parts[1], 16) == c.displacement_id:
                        frame = c.decode(can.Message(arbitration_id=c.displacement_id, data=bytes.fromhex(parts[3]),
                                                     is_extended_id=False))
                        assert isinstance(frame, proto.Displacement)
                        disp[frame.seq] = frame.um[0]
    finally:
        server.stop()
        t.join(5.0)
    assert disp[1] == pytest.approx(0.0, abs=1e-3)  # the voltage before setpoint 1: 0 V
    assert disp[2] == pytest.approx(pl.BoucWen(**PAPER).step(40.0), abs=0.01)
