"""The simulated CiA 401 module on both transports (``piezolin plant --profile cia401`` over
socketcand, the ``piezolin-sim`` interface in-process) driven by the master's start-up and the
cycle codec, and the ``[device]`` table of the configuration."""

from __future__ import annotations

import subprocess
import sys
import time
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import canopen
import pytest

from piezolin import config, sim
from piezolin.profiles.cia401.link import Cia401Link
from piezolin.cia301 import nmt
from piezolin.profiles.cia401 import cycle, device, settings, startup
from piezolin.link import StartupError

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
N = 0x20


@pytest.fixture(params=["in-process", "socketcand"])
def bus(request: pytest.FixtureRequest) -> Iterator[can.BusABC]:
    """A bus with the simulated module (node 0x20) on it, at its factory defaults."""
    if request.param == "in-process":
        b = can.Bus(interface="piezolin-sim", channel="cia401-plant", profile="cia401", ideal=True, ignore_config=True)
        yield b
        b.shutdown()
        return
    with sim.PlantProcess("--profile", "cia401", "--ideal", max_seconds=60) as plant:
        b = can.Bus(interface="socketcand", channel="can0", host="127.0.0.1", port=plant.port, tcp_tune=True,
                    ignore_config=True)
        yield b
        b.shutdown()


def started(b: can.BusABC, **kw: Any) -> settings.Settings:
    """The module brought up by the master's start-up; only the notifier stops afterwards."""
    link = settings.Settings(node_id=N, **kw)
    network = canopen.Network(b)
    network.connect()
    try:
        startup.start(network, link, startup.load_od(link))
    finally:
        assert network.notifier is not None
        network.notifier.stop()
    return link


#: The most frames a wait for one answer reads (the module's heartbeats, 10 a second, keep
#: coming: a wait that only stopped on silence could last for ever).
MAX_FRAMES = 1000


def frames_for(b: can.BusABC, timeout_s: float) -> Iterator[can.Message]:
    """The frames ``b`` receives within ``timeout_s``, at most ``MAX_FRAMES``."""
    end = time.monotonic() + timeout_s
    for _ in range(MAX_FRAMES):
        left = end - time.monotonic()
        if left <= 0:
            return
        m = b.recv(timeout=left)
        if m is None:
            return
        yield m


def readings(b: can.BusABC, codec: cycle.CycleCodec, volts: list[float]) -> list[cycle.TpdoReading]:
    """One cycle per value (setpoint RPDO, then SYNC), each TPDO awaited before the next cycle."""
    out = []
    for v in volts:
        b.send(codec.setpoint([v]))
        b.send(codec.sync_frame(time.time()))  # on the clock python-can stamps frames with
        tpdo = next((m for m in frames_for(b, 5.0) if codec.is_reading(m)), None)
        assert tpdo is not None, "no TPDO within 5 s"
        r = codec.reading(tpdo, tpdo.timestamp)
        assert r is not None
        out.append(r)
    return out


def test_plant_serves_the_module_on_both_transports(bus: can.BusABC) -> None:
    link = started(bus)
    codec = cycle.CycleCodec(link)
    volts = [0.0, 5.0, 5.0, 5.0, 0.0]
    got = readings(bus, codec, volts)
    assert [r.sync_counter for r in got] == [1, 2, 3, 4, 5]
    assert [r.answers for r in got] == [-1, 0, 1, 2, 3]
    # The ideal plant: 5 V at the module is 50 V at the actuator; the reading at SYNC k answers
    # the output applied at SYNC k - 1.
    assert got[0].y_um == 0.0 and got[1].y_um == 0.0
    assert got[2].y_um > 40.0 and got[3].y_um == pytest.approx(got[2].y_um, abs=0.01)


def test_in_process_module_watches_the_daemons_heartbeat() -> None:
    with can.Bus(interface="piezolin-sim", channel="cia401-hb", profile="cia401", ideal=True,
                 ignore_config=True) as b:
        assert isinstance(b, sim.PlantBus) and isinstance(b.node, device.Cia401Device)
        assert b.node.node_id == N and "node 0x20" in b.channel_info
        link = started(b)
        b.send(cycle.heartbeat_frame(link))
        assert b.node.state == nmt.OPERATIONAL
        # The daemon falls silent: within the consumer time (300 ms) the module leaves
        # operational and says so (EMCY 0x8130, heartbeat 0x7F).
        seen = set()
        for m in frames_for(b, 2.0):
            if (m.arbitration_id, bytes(m.data)) in ((0x0A0, b"\x30\x81\x11\x01\x00\x00\x00\x00"), (0x720, b"\x7f")):
                seen.add(m.arbitration_id)
            if {0x0A0, 0x720} <= seen:
                break
        assert seen == {0x0A0, 0x720}, f"within 2 s only {sorted(map(hex, seen))} of the EMCY 0x0A0 and heartbeat 0x720"
        assert b.node.state == nmt.PRE_OPERATIONAL and b.node.output_count() == 0


def test_plant_cli_refuses_the_other_profiles_options() -> None:
    r = subprocess.run([sys.executable, "-m", "piezolin", "plant", "--profile", "cia401", "--drop", "0.1",
                        "--max-seconds", "1"], capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "--drop: not an option of the cia401 profile's node" in r.stderr
    r = subprocess.run([sys.executable, "-m", "piezolin", "plant", "--eds", "x.eds", "--max-seconds", "1"],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "--eds: not an option of the piezolin profile's node" in r.stderr


def test_plant_cli_says_which_profile_and_node() -> None:
    with sim.PlantProcess("--profile", "cia401", "--node-id", "0x21", max_seconds=30) as plant:
        assert plant.port > 0
    assert plant.proc.stdout is not None
    # PlantProcess read the listening line; the rest is the stop line.
    assert "stopped" in plant.proc.stdout.read()


# -- the [device] table ---------------------------------------------------------------------

BASE: dict[str, Any] = {
    "bus": {"interface": "virtual"},
    "model": {"mode": "voltage"},
    "reference": {"kind": "sine", "amp": 1.0, "freq_hz": 1.0},
}


def parse(**sections: Any) -> config.Config:
    return config.parse({**BASE, **sections}, base=Path("/cfg"))


def test_device_table_selects_the_profile() -> None:
    fast = parse()
    assert (fast.profile.name, fast.device["node_id"], fast.link_settings.node_id) == ("piezolin", 0x10, 0x10)
    assert parse(device={"node_id": 0x12}).device["node_id"] == 0x12
    c = parse(device={"profile": "cia401", "eds": "module.eds", "configure": False, "sync_counter": 0,
                      "output": {"full_scale_count": 2047, "bits": 12, "left_justified": False},
                      "input": {"bits": 32, "um_per_count": 0.0001}, "sample_after_output": True},
              daemon={"rate_hz": 500.0, "startup_timeout_s": 1.5})
    lk = c.link_settings
    assert c.profile.name == "cia401" and lk.eds == Path("/cfg/module.eds") and c.device["node_id"] == 0x20
    assert (lk.node_id, lk.daemon_node_id, lk.rate_hz, lk.configure, lk.sync_counter) == (0x20, 0x01, 500.0, False, 0)
    assert (lk.output.count(10.0), lk.input_entries[0].index, lk.sample_after_output, lk.startup_timeout_s) == (2047, 0x6402, True, 1.5)
    example = config.load(EXAMPLES / "cia401.toml")
    assert example.link_settings.tpdo_id == 0x2A0 and example.link_settings.eds == settings.EDS_PATH


def test_deprecated_daemon_node_id_is_still_read_as_the_device_node_id() -> None:
    with pytest.warns(FutureWarning, match=r"\[daemon\] node_id is deprecated: write it as \[device\] node_id"):
        c = parse(daemon={"node_id": 0x11})
    assert c.device["node_id"] == 0x11 and "node_id" not in c.daemon
    with pytest.warns(FutureWarning, match=r"\[daemon\] node_id is deprecated"):
        c = parse(device={"profile": "cia401"}, daemon={"node_id": 0x21})
    assert c.device["node_id"] == c.link_settings.node_id == 0x21
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for name in ("sim.toml", "can0.toml", "cia401.toml"):
            config.load(EXAMPLES / name)


@pytest.mark.parametrize(
    ("sections", "message"),
    [
        ({"device": {"profile": "canopen"}}, "[device] profile = 'canopen': must be piezolin or cia401"),
        ({"device": {"eds": "m.eds"}}, '[device] eds: only for profile = "cia401"'),
        ({"device": {"node_id": 0x12}, "daemon": {"node_id": 0x12}}, "keep [device] node_id only"),
        ({"device": {"profile": "cia401", "output": {"volts": 10}}}, "[device] output: unknown key(s) volts"),
        ({"device": {"profile": "cia401", "sync_counter": 1}}, "[device] SYNC counter overflow (0x1019) must be 0 or 2..240, got 1"),
        ({"device": {"profile": "cia401", "input": {"bits": 24}}}, "[device] input_bits must be 16 (0x6401) or 32 (0x6402), got 24"),
        ({"device": {"profile": "cia401", "node_id": 1}}, "[device] node_id and daemon_node_id must differ"),
        ({"device": {"profile": "cia401"}, "daemon": {"rate_hz": 3000.0}},
         "[daemon] rate_hz = 3000: 3000 Hz needs 64 % of the 1000000 bit/s bus (SYNC + setpoint RPDO + reading TPDO: "
         "215 bits per tick with worst-case bit stuffing), over the 40 % allowed: this bitrate carries at most 1860 Hz; "
         "[bus] bitrate = 1612500 or more would carry 3000 Hz"),
        ({"device": {"profile": "cia401", "heartbeat_ms": 500}}, "must be longer than the module's heartbeat period"),
        ({"device": {"profile": "cia401", "output": {"full_scale_v": 5.0}}}, "beyond the module's [device] output full_scale_v = 5"),
    ],
)
def test_bad_device_table_is_refused_naming_the_key(sections: dict[str, Any], message: str) -> None:
    with pytest.raises(config.ConfigError) as e:
        parse(**sections)
    assert message in str(e.value)


def test_budget_names_the_load_from_the_real_frames() -> None:
    c = parse(device={"profile": "cia401"})
    assert c.bus_load == pytest.approx(0.215)


@pytest.mark.parametrize("after", [False, True])
@pytest.mark.parametrize("ideal", [True, False])
def test_sampling_order_measured_at_start(after: bool, ideal: bool) -> None:
    node = device.Cia401Device(sim.Plant(**(sim.IDEAL if ideal else {})), now=time.monotonic(),
                               sample_after_output=after)
    wanted = settings.Settings(measure_sampling=True)
    link = Cia401Link(sim.PlantBus("cia401-sampling", node=node), wanted, startup.load_od(wanted), 10.0)
    try:
        assert link.start(lambda: False)
        assert link.codec.sample_after_output is after
        assert link.stats().sample_after_output is after and link.stats().sampling_measured
        assert node.output_count() == 0  # back to 0 V after the step
    finally:
        link.close()


def test_sampling_order_test_needs_a_sensor_that_moves() -> None:
    rest = [0, 2, -1, 1, 0, 2, 1, 0]  # noise up to 3 counts per SYNC
    assert cycle.sampling_order([*rest, 5, 900, 0, 0], 20) is False
    assert cycle.sampling_order([*rest, 40, 900, 0, 0], 20) is True
    with pytest.raises(StartupError, match="the output step moved the input by 30 counts only .*40 needed"):
        cycle.sampling_order([*rest, 0, 30, 0, 0], 20)
