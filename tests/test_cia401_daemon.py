"""`piezolin run` with `[device] profile = "cia401"` end to end against the simulated CiA 401
module, over both transports: in the daemon's process (the ``piezolin-sim`` interface) and as a
separate ``piezolin plant --profile cia401`` process over socketcand."""

from __future__ import annotations

import itertools
import json
import re
import signal
import struct
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import canopen
import numpy as np
import pytest

from piezolin import config, daemon, record, sim
from piezolin.cia301 import od
from piezolin.profiles.cia401 import cycle, device, settings, startup

N = 0x20
_channels = itertools.count()

REFERENCE = 'kind = "sine"\namp = 60.0\nfreq_hz = 2.0'


def write_cfg(path: Path, bus: str, device_extra: str = "", mode: str = "voltage", reference: str = REFERENCE,
              extra: str = "") -> Path:
    path.write_text(
        f"[bus]\n{bus}\n\n"
        f'[device]\nprofile = "cia401"\nnode_id = 0x20\ninput = {{ um_per_count = 0.005 }}\nsync_window_us = 900\n'
        f"{device_extra}\n\n"
        "[daemon]\nrate_hz = 1000\nstartup_timeout_s = 2.0\nheartbeat_timeout_s = 0.5\n\n"
        "[amplifier]\nu_min_v = -80.0\nu_max_v = 80.0\n\n"
        f'[model]\nmode = "{mode}"\ndp = 1.6\na = 0.9\nb = 0.008\ngamma = 0.008\n\n[reference]\n{reference}\n{extra}'
    )
    return path


def in_process_bus(**keys: Any) -> str:
    lines = [f'interface = "piezolin-sim"', f'channel = "cia401-run-{next(_channels)}"', 'profile = "cia401"',
             "ideal = true"] + [f"{k} = {v}" for k, v in keys.items()]
    return "\n".join(lines)


def socketcand_bus(port: int) -> str:
    return f'interface = "socketcand"\nchannel = "can0"\nhost = "127.0.0.1"\nport = {port}\ntcp_tune = true'


def load(path: Path) -> dict[str, Any]:
    with np.load(path, allow_pickle=False) as z:
        d = {k: z[k] for k in z.files}
    d["stats"] = json.loads(str(d["stats_json"]))
    return d


def run_cli(cfg: Path, *args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "piezolin", "run", str(cfg), "--quiet", *args],
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture
def plant() -> Iterator[Any]:
    procs: list[sim.PlantProcess] = []

    def start(*args: str) -> sim.PlantProcess:
        p = sim.PlantProcess("--profile", "cia401", *args, max_seconds=120)
        procs.append(p)
        return p

    yield start
    for p in procs:
        p.stop()


class Transport:
    """Where the simulated module is: ``bus`` is the ``[bus]`` table, ``module_bus()`` a bus
    to reach the same module after the run (SDO read-back)."""

    def __init__(self, kind: str, plant: Any) -> None:
        self.kind = kind
        self.proc: sim.PlantProcess | None = None
        self.node: device.Cia401Device | None = None
        if kind == "socketcand":
            self.proc = plant("--ideal")
            self.bus = socketcand_bus(self.proc.port)
        else:
            self.bus = in_process_bus()

    def run(self, cfg: Path, duration_s: float, record_path: Path) -> daemon.Outcome:
        """The daemon in this process; the in-process module is kept for ``module_bus``."""
        c = config.load(cfg)
        if self.kind == "in-process":
            real_open = daemon.open_bus

            def keep(cfg_: config.Config) -> can.BusABC:
                bus = real_open(cfg_)
                assert isinstance(bus, sim.PlantBus) and isinstance(bus.node, device.Cia401Device)
                self.node = bus.node
                return bus

            daemon.open_bus = keep  # type: ignore[assignment]
            try:
                return daemon.run(c, duration_s=duration_s, record_path=str(record_path))
            finally:
                daemon.open_bus = real_open  # type: ignore[assignment]
        return daemon.run(c, duration_s=duration_s, record_path=str(record_path))

    def module_bus(self) -> can.BusABC:
        if self.proc is not None:
            return can.Bus(interface="socketcand", channel="can0", host="127.0.0.1", port=self.proc.port,
                           tcp_tune=True, ignore_config=True)
        assert self.node is not None
        return sim.PlantBus("cia401-readback", node=self.node)


@pytest.fixture(params=["in-process", "socketcand"])
def transport(request: pytest.FixtureRequest, plant: Any) -> Transport:
    return Transport(request.param, plant)


def sdo_writes_in(log_path: Path) -> list[tuple[int, int, int]]:
    """The expedited SDO downloads to node 0x20 in a CAN log, as ``(index, sub, value)``."""
    writes = []
    for m in can.LogReader(str(log_path)):
        d = bytes(m.data)
        if m.arbitration_id == 0x600 + N and len(d) == 8 and d[0] & 0xE3 == 0x23:
            n = 4 - (d[0] >> 2 & 3)
            writes.append((int.from_bytes(d[1:3], "little"), d[3], int.from_bytes(d[4 : 4 + n], "little")))
    return writes


def test_startup_writes_exactly_the_listed_objects(tmp_path: Path, transport: Transport) -> None:
    log_path = tmp_path / "run.blf"
    cfg = write_cfg(tmp_path / "c.toml", transport.bus, extra=f'\n[record]\ncan_log = "{log_path}"\n')
    out = transport.run(cfg, 0.5, tmp_path / "r.npz")
    assert out.exit_code == 0, out.reason
    link = config.load(cfg).link_settings
    listed = startup.configuration(link)
    assert sdo_writes_in(log_path) == listed  # on the wire, in order, nothing else written
    assert out.stats["startup_writes"] == len(listed)
    # Read back over SDO from the module, after the run.
    final = {(i, s): v for i, s, v in listed}
    bus = transport.module_bus()
    network = canopen.Network(bus)
    network.connect()
    try:
        node = network.add_node(N, str(settings.EDS_PATH))
        node.nmt.state = "PRE-OPERATIONAL"  # the daemon left it stopped: no SDO in STOPPED
        got = {(i, s): int(od.variable(node.object_dictionary, i, s).decode_raw(node.sdo.upload(i, s))) for i, s in final}
    finally:
        network.disconnect()
    assert got == final
    assert final[(0x1401, 2)] == 1 and final[(0x1801, 2)] == 1 and final[(0x6423, 0)] == 1
    assert (final[(0x1006, 0)], final[(0x1019, 0)], final[(0x1016, 1)]) == (1000, 240, 0x0001012C)
    assert (final[(0x6443, 1)], final[(0x6444, 1)]) == (1, 0)


def test_setpoints_one_sync_late_and_readings_aligned_by_the_counter(tmp_path: Path, transport: Transport) -> None:
    log_path = tmp_path / "run.blf"
    cfg = write_cfg(tmp_path / "c.toml", transport.bus, extra=f'\n[record]\ncan_log = "{log_path}"\n')
    out = transport.run(cfg, 1.0, tmp_path / "r.npz")
    assert out.exit_code == 0, out.reason
    rec = load(tmp_path / "r.npz")
    index, y_tick = rec["index"], rec["y_tick"]
    sent = (rec["flags"] & record.SKIPPED) == 0
    # The cycle on the wire: per tick the setpoint RPDO, then SYNC with counter 1, 2, ….
    frames = [(m.arbitration_id, bytes(m.data)) for m in can.LogReader(str(log_path))]
    cycle = [f for f in frames if f[0] in (0x320, 0x080)]
    assert [f[0] for f in cycle] == [0x320, 0x080] * int(sent.sum())
    assert [f[1][0] for f in cycle[1::2]] == [k % 240 + 1 for k in range(int(sent.sum()))]
    # The record places each reading by its SYNC: it answers the voltage of a tick that was
    # sent before it arrived; the ideal plant's response to exactly that tick's voltage.
    assert_placed_exactly(rec)
    assert out.stats["syncs_sent"] == sent.sum()
    if transport.kind == "in-process":
        # The module answers within the SYNC's send: after tick k the reading answers the
        # tick sent before k (the rare late one, its tick unknown, is not used).
        previous = np.concatenate(([-1], index[sent][:-1]))
        assert np.mean(y_tick[sent] == previous) > 0.9


def assert_placed_exactly(rec: dict[str, Any], before_v: tuple[float, ...] = (), same_tick: bool = False) -> None:
    """Each recorded reading is the ideal plant's response to the voltages sent up to the
    tick it answers (``before_v``: what the actuator got before the first tick)."""
    index, y, y_tick, u = rec["index"], rec["y_um"], rec["y_tick"], rec["u_v"]
    sent = (rec["flags"] & record.SKIPPED) == 0
    have = y_tick >= 0
    assert have.sum() > 0.5 * index.size
    assert np.all(y_tick[have] <= index[have]) if same_tick else np.all(y_tick[have] < index[have])
    sent_ticks = index[sent]
    assert np.isin(y_tick[have], sent_ticks).all()
    # Rate-independent: one sample per setpoint.
    offline = sim.Plant(**sim.IDEAL).run(np.concatenate((before_v, u[sent])), 1000.0)[len(before_v):]
    at = np.searchsorted(sent_ticks, y_tick[have])
    np.testing.assert_allclose(y[have], offline[at], atol=0.006)  # the sensor's 5 nm step
    assert np.ptp(y[have]) > 50.0
    # Off by one SYNC it would not match: the 2 Hz, 60 V sine moves ~1 µm per tick.
    assert np.max(np.abs(y[have] - offline[np.clip(at + 1, 0, offline.size - 1)])) > 0.5


def test_sampling_order_measured_at_start(tmp_path: Path, plant: Any) -> None:
    p = plant("--ideal", "--sample-after-output")
    cfg = write_cfg(tmp_path / "c.toml", socketcand_bus(p.port), device_extra="measure_sampling = true")
    out = daemon.run(config.load(cfg), duration_s=1.0, record_path=str(tmp_path / "r.npz"))
    assert out.exit_code == 0, out.reason
    rec = load(tmp_path / "r.npz")
    assert rec["stats"]["sample_after_output"] is True and rec["stats"]["sampling_measured"] is True
    step_v = 10.0 * settings.Settings.measure_step_v  # at the module's output, through the amplifier's gain
    # A reading now answers the tick whose SYNC sampled it; the step test came first.
    assert_placed_exactly(rec, tuple(step_v * f for f in cycle.STEP_TEST), same_tick=True)


def test_factory_defaults_need_configure(tmp_path: Path, transport: Transport) -> None:
    # The module starts at its factory defaults (event-driven TPDO, 0x6423 FALSE, two outputs
    # mapped); over socketcand the same module serves both runs.
    cfg = write_cfg(tmp_path / "c.toml", transport.bus, device_extra="configure = false")
    r = run_cli(cfg, "--duration", "1", "--record", str(tmp_path / "r.npz"))
    assert r.returncode == 3, r.stdout + r.stderr
    assert "node 0x20 is not set up for the synchronous cycle" in r.stderr
    assert "TPDO2 transmission type 0x1801:02 is 255 (event-driven), expected 1" in r.stderr
    assert "set configure = true" in r.stderr and "no setpoint was sent" in r.stderr
    assert not (tmp_path / "r.npz").exists() and not (tmp_path / "r.npz.rows").exists()
    # With configure = true.
    cfg.write_text(cfg.read_text().replace("configure = false", "configure = true"))
    r = run_cli(cfg, "--duration", "0.5", "--record", str(tmp_path / "r.npz"))
    assert r.returncode == 0, r.stdout + r.stderr
    assert load(tmp_path / "r.npz")["stats"]["startup_writes"] == 22


def five_output_eds(tmp_path: Path) -> Path:
    """An EDS claiming a fifth analog output the simulated module (four) does not have."""
    extra = "".join(
        f"\n[{i:04X}sub5]\nParameterName=channel 5\nObjectType=0x7\nDataType=0x{t:04X}\nAccessType=rw\nDefaultValue=0\n"
        "PDOMapping=1\n"
        for i, t in ((0x6411, 3), (0x6443, 5), (0x6444, 4))
    )
    path = tmp_path / "five-outputs.eds"
    path.write_text(settings.EDS_PATH.read_text() + extra)
    return path


def eds_without_6411(tmp_path: Path) -> Path:
    path = tmp_path / "no-6411.eds"
    path.write_text(re.sub(r"\[6411(sub\d)?\][^\[]*", "", settings.EDS_PATH.read_text()).replace("\n0x6411\n", "\n"))
    return path


@pytest.mark.parametrize("kind", ["in-process", "socketcand"])
@pytest.mark.parametrize(
    ("case", "message"),
    [
        ("sdo-abort", r"SDO write of 0x1601:01 \(.*\) of node 0x20 = 0x64110510 aborted: 0x06040041 \(object "
                      r"cannot be mapped to the PDO\)"),
        ("missing-eds", r"\[device\] eds: EDS .*absent.eds: no such file; nothing was sent"),
        ("no-6411", r"\[device\] eds: the object dictionary has no object 0x6411"),
        ("never-boots", "0x1401:01 .* no valid answer .*is the node on the bus"),
    ],
)
def test_startup_failures_exit_3(tmp_path: Path, plant: Any, kind: str, case: str, message: str) -> None:
    device_extra = {
        "sdo-abort": f'eds = "{five_output_eds(tmp_path)}"\noutput = {{ channel = 5 }}',
        "missing-eds": f'eds = "{tmp_path / "absent.eds"}"',
        "no-6411": f'eds = "{eds_without_6411(tmp_path)}"',
        "never-boots": "",
    }[case]
    never = case == "never-boots"
    if kind == "socketcand":
        p = plant("--ideal", *(["--node-id", "0x21"] if never else []))
        bus = socketcand_bus(p.port)
    else:
        bus = in_process_bus(**({"node_id": "0x21"} if never else {}))
    cfg = write_cfg(tmp_path / "c.toml", bus, device_extra=device_extra)
    cfg.write_text(cfg.read_text().replace("startup_timeout_s = 2.0", "startup_timeout_s = 0.3"))
    r = run_cli(cfg, "--duration", "1", "--record", str(tmp_path / "r.npz"))
    assert r.returncode == 3, r.stdout + r.stderr
    assert re.search(message, r.stderr), r.stderr
    assert not (tmp_path / "r.npz").exists() and not (tmp_path / "r.npz.rows").exists()


def test_killed_daemon_the_module_drives_0_v_by_itself(tmp_path: Path, plant: Any) -> None:
    p = plant()  # the default plant: its amplifier slews and lags, its own watchdog is fed by the module
    reference = 'kind = "sine"\namp = 60.0\nfreq_hz = 0.01\nphase_rad = 1.5707963'  # ~60 V for seconds
    cfg = write_cfg(tmp_path / "c.toml", socketcand_bus(p.port), reference=reference)
    rows_path = tmp_path / "r.npz.rows"
    proc = subprocess.Popen([sys.executable, "-m", "piezolin", "run", str(cfg), "--quiet", "--record",
                             str(tmp_path / "r.npz")], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # Rows reach the disk while the run goes on: 0.5 s of ticks (bounded wait).
        for _ in range(1000):
            if rows_path.exists() and rows_path.stat().st_size > 4096 + 500 * 64:
                break
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.02)
        proc.kill()  # SIGKILL: no ramp, no NMT stop, no heartbeat any more
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    rows = record.read_rows(rows_path)[0]
    assert np.all(rows["u_v"][-50:] > 55.0)  # it was driving ~60 V when it died
    # The module alone: once its consumer time (300 ms) passes without the daemon's
    # heartbeat it drives its fail-safe value, 0 V, and leaves operational (0x1029 = 0).
    bus = can.Bus(interface="socketcand", channel="can0", host="127.0.0.1", port=p.port, tcp_tune=True,
                  ignore_config=True)
    network = canopen.Network(bus)
    network.connect()
    try:
        node = network.add_node(N, str(settings.EDS_PATH))
        node.nmt.wait_for_heartbeat(2.0)
        end = time.monotonic() + 5.0
        while node.nmt.state != "PRE-OPERATIONAL":
            assert time.monotonic() < end, f"still {node.nmt.state}"
            node.nmt.wait_for_heartbeat(2.0)
        assert node.sdo.upload(0x1001, 0)[0] & 0x10  # error register: communication error
        assert node.sdo.upload(0x6443, 1) == b"\x01"
        volts = []
        end = time.monotonic() + 5.0
        while not volts or abs(volts[-1]) > 0.1:
            assert time.monotonic() < end, volts[-5:]
            raw = node.sdo.upload(0x6401, 2)  # the amplifier's voltage monitor
            volts.append(device.monitor_volts(int.from_bytes(raw, "little", signed=True)))
    finally:
        network.disconnect()
    assert abs(volts[-1]) <= 0.1


# -- several axes ---------------------------------------------------------------------------------


def write_xy_cfg(path: Path, bus: str, extra: str = "", y_output: int = 2) -> Path:
    """Two axes on the module in voltage mode: X a 40 V sine at 3 Hz on output/input 1, Y a
    20 V sine about 30 V at 2 Hz on output/input ``y_output``/2, its limits ±60 V."""
    path.write_text(
        f"[bus]\n{bus}\n\n"
        '[device]\nprofile = "cia401"\nnode_id = 0x20\ninput = { um_per_count = 0.005 }\nsync_window_us = 900\n\n'
        "[daemon]\nrate_hz = 1000\nstartup_timeout_s = 2.0\nheartbeat_timeout_s = 0.5\n\n"
        "[amplifier]\nu_min_v = -80.0\nu_max_v = 80.0\n\n"
        '[[axis]]\nname = "x"\noutput = 1\ninput = 1\n[axis.model]\nmode = "voltage"\n'
        '[axis.reference]\nkind = "sine"\namp = 40.0\nfreq_hz = 3.0\n\n'
        f'[[axis]]\nname = "y"\noutput = {y_output}\ninput = 2\n[axis.amplifier]\nu_min_v = -60.0\nu_max_v = 60.0\n'
        '[axis.model]\nmode = "voltage"\n[axis.reference]\nkind = "sine"\namp = 20.0\nfreq_hz = 2.0\noffset = 30.0\n'
        f"{extra}"
    )
    return path


def test_two_axes_every_sync_carries_both_setpoints(tmp_path: Path, plant: Any) -> None:
    p = plant("--ideal", "--channels", "2")
    log_path = tmp_path / "run.blf"
    cfg = write_xy_cfg(tmp_path / "xy.toml", socketcand_bus(p.port), extra=f'\n[record]\ncan_log = "{log_path}"\n')
    r = run_cli(cfg, "--duration", "1.5", "--record", str(tmp_path / "xy.npz"))
    assert r.returncode == 0, r.stdout + r.stderr
    rec = load(tmp_path / "xy.npz")
    assert rec["axes"].tolist() == ["x", "y"] and rec["code"].shape[1] == 2
    sent = (rec["flags"][:, 0] & record.SKIPPED) == 0
    # On the wire: per tick one RPDO of both axes' int16 counts (X then Y, little-endian),
    # then SYNC; the counts are the record's codes of that tick (the module's ±10 V is the
    # amplifier's input, gain 10: the same scale as the DAC code).
    frames = [(m.arbitration_id, bytes(m.data)) for m in can.LogReader(str(log_path))]
    cycle = [f for f in frames if f[0] in (0x320, 0x080)]
    assert [f[0] for f in cycle] == [0x320, 0x080] * int(sent.sum())
    on_wire = [struct.unpack("<hh", d) for _, d in cycle[0::2]]
    assert on_wire == [tuple(c) for c in rec["code"][sent].tolist()]
    # Both axes moved as told, each within its own limits, and both ended at 0 V.
    u = rec["u_v"]
    running = sent & ((rec["flags"][:, 0] & record.RAMP) == 0)
    assert np.ptp(u[running, 0]) == pytest.approx(80.0, abs=2.0) and u[running, 1].min() > 9.0
    assert u[-1].tolist() == [0.0, 0.0] and on_wire[-1] == (0, 0)
    # Each TPDO carries both sensors: every reading is placed at the same tick on both axes,
    # and each is its own ideal plant's response to the voltages of its axis up to that tick.
    y, y_tick = rec["y_um"], rec["y_tick"]
    assert np.array_equal(y_tick[:, 0], y_tick[:, 1])
    have = y_tick[:, 0] >= 0
    assert have.sum() > 0.5 * sent.sum()
    at = np.searchsorted(rec["index"][sent], y_tick[have, 0])
    for k in (0, 1):
        offline = sim.Plant(**sim.IDEAL).run(u[sent, k], 1000.0)
        np.testing.assert_allclose(y[have, k], offline[at], atol=0.006)  # the sensor's 5 nm step
        assert np.max(np.abs(y[have, k] - offline[np.clip(at + 1, 0, offline.size - 1)])) > 0.2  # not a tick off
    # The module was left with both outputs at 0 V (the plant's line when the session ended).
    p.stop()
    assert re.search(r"output count 0, 0,", p.proc.stdout.read() if p.proc.stdout else "")


def test_two_axes_a_channel_the_module_lacks_exits_3_naming_it(tmp_path: Path, plant: Any) -> None:
    p = plant("--ideal", "--channels", "2")
    cfg = write_xy_cfg(tmp_path / "xy.toml", socketcand_bus(p.port), y_output=5,
                       extra=f'\n[record]\npath = "{tmp_path / "xy.npz"}"\n')
    cfg.write_text(cfg.read_text().replace('sync_window_us = 900\n', f'sync_window_us = 900\neds = "{five_output_eds(tmp_path)}"\n'))
    r = run_cli(cfg, "--duration", "1")
    assert r.returncode == 3, r.stdout + r.stderr
    assert re.search(r"SDO write of 0x1601:02 \(.*\) of node 0x20 = 0x64110510 aborted: 0x06040041", r.stderr), r.stderr
    assert not (tmp_path / "xy.npz").exists()
