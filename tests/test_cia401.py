"""The CiA 301/401 profile: wire bytes pinned, the simulated module's SDO/NMT/SYNC/PDO/EMCY
behaviour, and the master's start-up and cycle against it with ``canopen`` over python-can's
in-process ``virtual`` bus. Time is a fake clock the tests move; the module answers each frame
as it is delivered, in the sender's thread, so nothing waits on another thread's timing."""

from __future__ import annotations

import itertools
import queue
import re
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import canopen
import numpy as np
import pytest

from piezolin.profiles.cia401.device import Cia401Device
from piezolin.profiles.cia401.link import _LoggedNetwork
from piezolin.sim import IDEAL, Plant
from piezolin import profiles
from piezolin.cia301 import bits, emcy, nmt, od, pdo, sdo, sync
from piezolin.profiles.cia401 import analog, cycle, settings, startup
from piezolin.link import StartupError
from piezolin._native import ParameterError

N = 0x20
DAEMON = 0x01
_channels = itertools.count()


def frame(cob: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=cob, data=data, is_extended_id=False)


def sdo_request(data: bytes) -> can.Message:
    return frame(0x600 + N, data)


class Clock:
    def __init__(self) -> None:
        self.now = 0.0


class _Delivery(queue.Queue[can.Message]):
    def __init__(self, handle: Any) -> None:
        super().__init__()
        self._handle = handle

    def put(self, msg: can.Message, block: bool = True, timeout: float | None = None) -> None:
        self._handle(msg)


class OnBus:
    """``device`` on a virtual channel: each frame sent to it is handled on delivery at the
    clock's time; ``run_until`` polls it in bounded fixed steps of fake time."""

    def __init__(self, device: Cia401Device, channel: str, clock: Clock) -> None:
        self.device, self.clock = device, clock
        self.bus = can.Bus(interface="virtual", channel=channel, ignore_config=True, receive_own_messages=False)
        members = self.bus.channel
        delivery = _Delivery(self._deliver)
        members[next(i for i, q in enumerate(members) if q is self.bus.queue)] = delivery
        self.bus.queue = delivery

    def _deliver(self, msg: can.Message) -> None:
        for m in self.device.handle(msg, self.clock.now) + self.device.poll(self.clock.now):
            self.bus.send(m)

    def poll(self) -> None:
        for m in self.device.poll(self.clock.now):
            self.bus.send(m)

    def run_until(self, t: float, step_s: float = 0.001, each: Any = None) -> None:
        for _ in range(round((t - self.clock.now) / step_s)):
            self.clock.now += step_s
            self.poll()
            if each is not None:
                each()


def drain(bus: can.BusABC) -> list[can.Message]:
    out = []
    while (m := bus.recv(0)) is not None:
        out.append(m)
    return out


@pytest.fixture
def clock() -> Clock:
    return Clock()


@pytest.fixture
def channel() -> str:
    return f"cia401-{next(_channels)}"


@pytest.fixture
def device(clock: Clock) -> Cia401Device:
    return Cia401Device(Plant(**IDEAL), node_id=N, now=clock.now)


@pytest.fixture
def module(device: Cia401Device, channel: str, clock: Clock) -> Iterator[OnBus]:
    m = OnBus(device, channel, clock)
    m.poll()  # boot-up
    yield m
    m.bus.shutdown()


@pytest.fixture
def raw(channel: str, module: OnBus) -> Iterator[can.BusABC]:
    """The daemon's side as a plain bus (the cycle's hot path)."""
    bus = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    yield bus
    bus.shutdown()


@pytest.fixture
def network(channel: str, module: OnBus) -> Iterator[canopen.Network]:
    net = canopen.Network(can.Bus(interface="virtual", channel=channel, ignore_config=True))
    net.connect()
    yield net
    net.disconnect()


def link(**kw: Any) -> settings.Settings:
    return settings.Settings(**{"node_id": N, "daemon_node_id": DAEMON, "startup_timeout_s": 1.0, **kw})


def started(network: canopen.Network, module: OnBus, **kw: Any) -> settings.Settings:
    lk = link(**kw)
    startup.start(network, lk, startup.load_od(lk))
    assert module.device.state == nmt.OPERATIONAL
    return lk


# -- wire bytes ---------------------------------------------------------------------------------


def test_wire_bytes_are_the_cia301_layouts() -> None:
    assert sync.payload(None) == b""
    producer = sync.Producer(240)
    assert [producer.next() for _ in range(2)] == [(0, b"\x01"), (1, b"\x02")]
    producer.sent = 239
    assert producer.next() == (239, b"\xf0") and producer.next() == (240, b"\x01")
    assert nmt.command(nmt.START, N) == b"\x01\x20"
    assert nmt.command(nmt.ENTER_PRE_OPERATIONAL, N) == b"\x80\x20"
    assert nmt.heartbeat(nmt.OPERATIONAL) == b"\x05" and nmt.heartbeat(nmt.BOOT_UP) == b"\x00"
    assert nmt.consumer_entry(DAEMON, 300) == 0x0001012C
    assert emcy.payload(emcy.HEARTBEAT, 0x11, b"\x01") == b"\x30\x81\x11\x01\x00\x00\x00\x00"
    assert emcy.payload(emcy.PDO_TOO_SHORT, 0x00, b"\x01") == b"\x10\x82\x00\x01\x00\x00\x00\x00"
    assert emcy.payload(emcy.PDO_TOO_LONG, 0x00, b"\x06") == b"\x20\x82\x00\x06\x00\x00\x00\x00"
    assert pdo.Entry(0x6411, 1, 16).encode() == 0x64110110
    lk = link()
    codec = cycle.CycleCodec(lk)
    sp = codec.setpoint([5.0])  # 5 V of ±10 V: 16383.5 rounds to 16384
    assert (sp.arbitration_id, bytes(sp.data)) == (0x320, b"\x00\x40")
    s = codec.sync_frame(0.0)
    assert (s.arbitration_id, bytes(s.data)) == (0x080, b"\x01")
    r = codec.reading(frame(0x2A0, b"\x10\x27"), 0.0001)
    assert r is not None and (r.count, r.y_um, r.sync_counter, r.answers) == (10000, 50.0, 1, -1)
    no_counter = cycle.CycleCodec(link(sync_counter=0)).sync_frame(0.0)
    assert bytes(no_counter.data) == b""
    assert cycle.heartbeat_frame(lk).arbitration_id == 0x701


def test_boot_up_and_nmt_heartbeats(device: Cia401Device) -> None:
    boot = device.poll(0.0)
    assert [(m.arbitration_id, bytes(m.data)) for m in boot] == [(0x720, b"\x00")]
    assert device.poll(0.5) == []  # factory 0x1017 = 0: no heartbeat
    device.handle(sdo_request(b"\x2b\x17\x10\x00\x64\x00\x00\x00"), 0.5)  # 0x1017 = 100 ms
    out = device.handle(frame(0x000, b"\x01\x20"), 0.6)
    assert [(m.arbitration_id, bytes(m.data)) for m in out] == [(0x720, b"\x05")]
    assert [bytes(m.data) for m in device.poll(0.71)] == [b"\x05"]
    device.handle(frame(0x000, b"\x81\x00"), 0.8)  # reset node (broadcast)
    assert [(m.arbitration_id, bytes(m.data)) for m in device.poll(0.8)] == [(0x720, b"\x00")]
    assert device.state == nmt.PRE_OPERATIONAL and device.values.number(od.PRODUCER_HEARTBEAT) == 0


# -- SDO server -------------------------------------------------------------------------------


def test_sdo_expedited_download_and_upload_bytes(device: Cia401Device) -> None:
    out = device.handle(sdo_request(b"\x2b\x17\x10\x00\x64\x00\x00\x00"), 0.0)
    assert [(m.arbitration_id, bytes(m.data)) for m in out] == [(0x5A0, b"\x60\x17\x10\x00\x00\x00\x00\x00")]
    out = device.handle(sdo_request(b"\x40\x17\x10\x00\x00\x00\x00\x00"), 0.0)
    assert bytes(out[0].data) == b"\x4b\x17\x10\x00\x64\x00\x00\x00"
    out = device.handle(sdo_request(b"\x40\x00\x10\x00\x00\x00\x00\x00"), 0.0)
    assert bytes(out[0].data) == b"\x43\x00\x10\x00\x91\x01\x0c\x00"  # device type 0x000C0191


@pytest.mark.parametrize(
    ("request_bytes", "code"),
    [
        (b"\x40\x00\x20\x00\x00\x00\x00\x00", sdo.ABORT_NO_OBJECT),  # upload 0x2000
        (b"\x40\x18\x10\x07\x00\x00\x00\x00", sdo.ABORT_NO_SUBINDEX),  # upload 0x1018:07
        (b"\x2b\x00\x10\x00\x01\x00\x00\x00", sdo.ABORT_READ_ONLY),  # download 0x1000
        (b"\x23\x17\x10\x00\x64\x00\x00\x00", sdo.ABORT_LENGTH_HIGH),  # 4 bytes to U16 0x1017
        (b"\x2f\x06\x10\x00\x01\x00\x00\x00", sdo.ABORT_LENGTH_LOW),  # 1 byte to U32 0x1006
        (b"\x23\x01\x16\x01\x10\x01\x11\x64", sdo.ABORT_UNSUPPORTED),  # mapping while RPDO2 enabled
        (b"\x2f\x01\x14\x02\xf5\x00\x00\x00", sdo.ABORT_VALUE),  # transmission type 245
        (b"\x2f\x19\x10\x00\x01\x00\x00\x00", sdo.ABORT_VALUE),  # 0x1019 = 1
        (b"\xc0\x08\x10\x00\x00\x00\x00\x00", sdo.ABORT_COMMAND),  # block download
    ],
)
def test_sdo_aborts(device: Cia401Device, request_bytes: bytes, code: int) -> None:
    out = device.handle(sdo_request(request_bytes), 0.0)
    assert len(out) == 1 and out[0].arbitration_id == 0x5A0
    assert bytes(out[0].data) == b"\x80" + request_bytes[1:4] + code.to_bytes(4, "little")


def test_pdo_configuration_rules(device: Cia401Device) -> None:
    def write(index: int, sub: int, value: int, size: int) -> bytes:
        cmd = 0x23 | (4 - size) << 2
        req = bytes([cmd]) + index.to_bytes(2, "little") + bytes([sub]) + value.to_bytes(4, "little")
        return bytes(device.handle(sdo_request(req), 0.0)[0].data)

    ok = b"\x60"
    disabled = 0x80000320
    assert write(0x1401, 1, disabled, 4)[:1] == ok
    assert write(0x1601, 1, 0x64110110, 4)[4:] == sdo.ABORT_UNSUPPORTED.to_bytes(4, "little")  # sub0 = 2
    assert write(0x1601, 0, 0, 1)[:1] == ok
    assert write(0x1601, 1, 0x64010110, 4)[4:] == sdo.ABORT_NOT_MAPPABLE.to_bytes(4, "little")  # input in an RPDO
    assert write(0x1601, 1, 0x64110120, 4)[4:] == sdo.ABORT_NOT_MAPPABLE.to_bytes(4, "little")  # wrong length
    assert write(0x1601, 1, 0x64110110, 4)[:1] == ok
    assert write(0x1601, 0, 1, 1)[:1] == ok
    assert write(0x1401, 1, 0x321, 4)[:1] == ok  # the id may change while disabled
    assert write(0x1401, 1, 0x322, 4)[4:] == sdo.ABORT_VALUE.to_bytes(4, "little")  # not while enabled
    device.handle(frame(0x000, b"\x01\x20"), 0.0)
    assert write(0x1401, 2, 1, 1)[4:] == sdo.ABORT_DEVICE_STATE.to_bytes(4, "little")  # only in pre-op
    assert write(0x1006, 0, 1000, 4)[:1] == ok
    assert write(0x1019, 0, 240, 1)[4:] == sdo.ABORT_DEVICE_STATE.to_bytes(4, "little")  # 0x1006 ≠ 0


def test_segmented_upload_and_download(network: canopen.Network, module: OnBus) -> None:
    node = network.add_node(N, str(settings.EDS_PATH))
    assert node.sdo.upload(od.DEVICE_NAME, 0).decode() == "piezolin simulated CiA 401 analog I/O module"
    node.sdo.download(od.CYCLE_PERIOD, 0, (2500).to_bytes(4, "little"), force_segment=True)
    assert module.device.values.number(od.CYCLE_PERIOD) == 2500
    with pytest.raises(canopen.SdoAbortedError) as e:
        node.sdo.download(od.DEVICE_NAME, 0, b"a longer name", force_segment=True)
    assert e.value.code == sdo.ABORT_READ_ONLY


# -- start-up ----------------------------------------------------------------------------------


def test_startup_writes_exactly_the_listed_objects(network: canopen.Network, module: OnBus) -> None:
    lk = link(rate_hz=1000.0)
    writes = startup.start(network, lk, startup.load_od(lk))
    assert writes == startup.configuration(lk)
    final = {(i, s): v for i, s, v in writes}
    assert set(module.device.downloads) == set(final)
    expected = {
        (0x1401, 1): 0x320, (0x1401, 2): 1, (0x1601, 0): 1, (0x1601, 1): 0x64110110,
        (0x1801, 1): 0x2A0, (0x1801, 2): 1, (0x1A01, 0): 1, (0x1A01, 1): 0x64010110,
        (0x6423, 0): 1, (0x1006, 0): 1000, (0x1007, 0): 500, (0x1019, 0): 240, (0x1017, 0): 100,
        (0x1016, 1): 0x0001012C, (0x1029, 1): 0, (0x6443, 1): 1, (0x6444, 1): 0,
    }  # fmt: skip
    assert final == expected
    node = network.add_node(N, str(settings.EDS_PATH))
    for (index, sub), value in expected.items():
        assert int(od.variable(node.object_dictionary, index, sub).decode_raw(node.sdo.upload(index, sub))) == value
    assert module.device.state == nmt.OPERATIONAL


def test_factory_defaults_need_configure(network: canopen.Network, module: OnBus) -> None:
    lk = link(configure=False)
    with pytest.raises(StartupError) as e:
        startup.start(network, lk, startup.load_od(lk))
    msg = str(e.value)
    assert "TPDO2 transmission type 0x1801:02 is 255 (event-driven), expected 1" in msg
    assert "RPDO2 mapping 0x1601:00 is 0x6411:01 (16 bits), 0x6411:02 (16 bits), expected 0x6411:01 (16 bits)" in msg
    assert "set configure = true" in msg
    assert module.device.state == nmt.PRE_OPERATIONAL and module.device.downloads == []
    started(network, module)  # the same module works once configured


def test_sdo_abort_is_a_startup_error_naming_the_object(network: canopen.Network, module: OnBus, tmp_path: Path) -> None:
    text = settings.EDS_PATH.read_text()
    lk = link(output_channels=(5,))  # the module has four outputs
    eds = tmp_path / "five-outputs.eds"
    extra = "".join(
        f"\n[{i:04X}sub5]\nParameterName=channel 5\nObjectType=0x7\nDataType=0x{t:04X}\nAccessType=rw\nDefaultValue=0\nPDOMapping=1\n"
        for i, t in ((0x6411, 3), (0x6443, 5), (0x6444, 4))
    )
    eds.write_text(text + extra)
    with pytest.raises(StartupError) as e:
        startup.start(network, lk, startup.load_od(link(output_channels=(5,), eds=eds)))
    assert "0x1601:01" in str(e.value)
    assert "0x06040041 (object cannot be mapped to the PDO)" in str(e.value)
    assert "node 0x20" in str(e.value)


def test_missing_eds_or_objects_are_startup_errors(tmp_path: Path) -> None:
    with pytest.raises(StartupError, match="no such file"):
        startup.load_od(link(eds=tmp_path / "absent.eds"))
    text = settings.EDS_PATH.read_text()
    without = re.sub(r"\[6411(sub\d)?\][^\[]*", "", text).replace("\n0x6411\n", "\n")
    eds = tmp_path / "no-6411.eds"
    eds.write_text(without)
    with pytest.raises(StartupError, match="no object 0x6411"):
        startup.load_od(link(eds=eds))


def start_alone(bus: can.BusABC) -> None:
    """``startup.start`` over ``bus`` with no module on it."""
    net = canopen.Network(bus)
    net.connect()
    try:
        lk = link()
        startup.start(net, lk, startup.load_od(lk))
    finally:
        net.disconnect()


def test_node_that_never_boots(channel: str) -> None:
    with pytest.raises(StartupError, match=r"0x1401:01 .* no valid answer .*is the node on the bus"):
        start_alone(can.Bus(interface="virtual", channel=channel, ignore_config=True))


@pytest.mark.parametrize("error", [can.CanOperationError("adapter gone"), BrokenPipeError(32, "Broken pipe")])
def test_send_failure_at_start_up_is_a_startup_error(channel: str, error: Exception) -> None:
    # python-can's own error, or the socket's that the socketcand interface lets through.
    bus = can.Bus(interface="virtual", channel=channel, ignore_config=True)

    def send(msg: can.Message, timeout: float | None = None) -> None:
        raise error

    bus.send = send  # type: ignore[method-assign]
    with pytest.raises(StartupError, match=f"bus send failed during start-up: .*{error.args[-1]}"):
        start_alone(bus)


def test_receive_failure_at_start_up_is_a_startup_error_naming_it(channel: str) -> None:
    # The adapter stops answering reads: whichever step of the start-up notices first (an SDO
    # or the heartbeat unanswered), the error says the receive failed, and why.
    bus = can.Bus(interface="virtual", channel=channel, ignore_config=True)

    def recv(timeout: float | None = None) -> can.Message | None:
        raise can.CanOperationError("adapter unplugged")

    bus.recv = recv  # type: ignore[method-assign]
    net = _LoggedNetwork(bus, lambda msg: None)
    net.connect()
    try:
        for _ in range(3000):  # the notifier's first read has failed (bounded: 30 s)
            if startup.receive_failure(net) is not None:
                break
            time.sleep(0.01)
        lk = link()
        with pytest.raises(StartupError, match="bus receive failed during start-up: CanOperationError: adapter unplugged"):
            startup.start(net, lk, startup.load_od(lk))
    finally:
        assert net.notifier is not None
        net.notifier.stop()  # as Cia401Link.start does (disconnect would raise the failure again)
        bus.shutdown()


def test_receive_failure_while_awaiting_the_heartbeat_ends_the_wait(channel: str, module: OnBus) -> None:
    # The module is configured over SDO, then the adapter's reads fail from NMT start on (the
    # operational heartbeat is never read): the start-up says so at once, not after 60 s.
    bus = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    unplugged = threading.Event()
    send, recv = bus.send, bus.recv

    def sending(msg: can.Message, timeout: float | None = None) -> None:
        if msg.arbitration_id == nmt.COB_ID and msg.data[0] == nmt.START:
            unplugged.set()
        send(msg, timeout)

    def receiving(timeout: float | None = None) -> can.Message | None:
        msg = recv(timeout)
        if unplugged.is_set():
            raise can.CanOperationError("adapter unplugged")
        return msg

    bus.send, bus.recv = sending, receiving  # type: ignore[method-assign]
    net = _LoggedNetwork(bus, lambda msg: None)
    net.connect()
    lk = link(startup_timeout_s=60.0)
    t0 = time.monotonic()
    try:
        with pytest.raises(StartupError, match="bus receive failed during start-up: CanOperationError: adapter unplugged"):
            startup.start(net, lk, startup.load_od(lk))
    finally:
        assert net.notifier is not None
        net.notifier.stop()
        bus.shutdown()
    assert unplugged.is_set() and time.monotonic() - t0 < 30.0  # the wait ended on the failure, not the timeout


# -- the cycle ---------------------------------------------------------------------------------


def test_setpoint_applied_one_sync_late_and_readings_align(network: canopen.Network, module: OnBus, raw: can.BusABC, clock: Clock) -> None:
    lk = started(network, module)
    codec = cycle.CycleCodec(lk)
    dev = module.device
    drain(raw)
    # An RPDO waits for the next SYNC.
    raw.send(codec.setpoint([2.0]))
    assert dev.output_count() == 0
    period = 1.0 / lk.rate_hz
    u = 6.0 * np.sin(np.linspace(0.0, 4 * np.pi, 200))  # module volts; the amplifier's gain is 10
    readings = []
    for k, uk in enumerate(u):
        clock.now = k * period
        raw.send(codec.setpoint([float(uk)]))
        raw.send(codec.sync_frame(clock.now))
        assert dev.output_count() == lk.output.count(float(uk))  # applied at this tick's SYNC
        for m in drain(raw):
            if codec.is_reading(m):
                r = codec.reading(m, clock.now)
                assert r is not None
                readings.append(r)
    assert [r.sync_index for r in readings] == list(range(len(u)))
    assert [r.sync_counter for r in readings] == [k % 240 + 1 for k in range(len(u))]
    assert not any(r.late for r in readings) and codec.late == 0
    # The reading at SYNC k answers the setpoint applied at SYNC k-1 (sampled before applying).
    codes = [lk.output.count(float(v)) for v in u]
    offline = Plant(**IDEAL).run(np.array(codes) / 32767 * 100.0, lk.rate_hz)
    y = np.array([r.y_um for r in readings[1:]])
    assert [r.answers for r in readings[1:]] == list(range(len(u) - 1))
    np.testing.assert_allclose(y, offline[:-1], atol=lk.um_per_count)
    assert np.ptp(y) > 50.0


def test_a_second_reading_for_one_sync_is_late() -> None:
    codec = cycle.CycleCodec(link())
    codec.sync_frame(0.0)
    first = codec.reading(frame(0x2A0, b"\x01\x00"), 0.0001)
    second = codec.reading(frame(0x2A0, b"\x02\x00"), 0.0002)
    assert first is not None and not first.late
    assert second is not None and second.late and codec.late == 1
    outside = codec.reading(frame(0x2A0, b"\x02\x00"), -1.0)
    assert outside is None and codec.unmatched == 1


def test_readings_are_counted_against_the_syncs() -> None:
    """The n-th reading answers the n-th SYNC, however late; a reading outside the window is
    late; after a lost TPDO (every reading then late) the count is dropped and taken up again
    from a reading inside the window."""
    codec = cycle.CycleCodec(link(sync_window_us=900))
    ms = 0.001
    tpdo = frame(0x2A0, b"\x00\x00")

    def at(t_ms: float) -> tuple[int, bool, bool]:
        r = codec.reading(tpdo, t_ms * ms)
        assert r is not None
        return r.sync_index, r.late, r.placed

    for t in (0.0, 1.0, 2.0):
        codec.sync_frame(t * ms)
    assert at(0.2) == (0, False, True)
    # The module fell behind: SYNC 1 answered 1.5 ms late, SYNC 2 in time, both placed.
    assert [at(2.5), at(2.6)] == [(1, True, True), (2, False, True)]
    codec.sync_frame(3.0 * ms)
    codec.sync_frame(3.6 * ms)  # the next tick's SYNC before the module answered SYNC 3
    assert [at(3.7), at(3.9)] == [(3, False, True), (4, False, True)]
    assert at(3.95) == (4, True, False)  # an extra TPDO before the next SYNC: not placed
    codec.sync_frame(5.0 * ms)  # its TPDO is lost: the count is one behind, all late
    late = []
    for k in range(6, 6 + cycle._LOST_AFTER):
        codec.sync_frame(k * ms)
        late.append(at(k + 0.1))
    assert late == [(k - 1, True, True) for k in range(6, 6 + cycle._LOST_AFTER)]
    # The count is dropped; a module catching up (two readings after one SYNC) does not take
    # it up again, readings that keep time do.
    k = 6 + cycle._LOST_AFTER
    codec.sync_frame(k * ms)
    assert [at(k + 0.1), at(k + 0.2)] == [(k, True, False)] * 2
    regained = []
    for j in range(k + 1, k + 1 + cycle._REGAIN_AFTER):
        codec.sync_frame(j * ms)
        regained.append(at(j + 0.1))
    in_time = [(j, True, False) for j in range(k + 1, k + cycle._REGAIN_AFTER)]
    assert regained == [*in_time, (k + cycle._REGAIN_AFTER, False, True)]
    codec.sync_frame((k + 4) * ms)
    assert at(k + 4.1) == (k + 4, False, True)
    unplaced = 1 + 2 + cycle._REGAIN_AFTER - 1
    assert codec.late == 1 + cycle._LOST_AFTER + unplaced and codec.unplaced == unplaced and codec.unmatched == 0


def test_sample_after_output_answers_the_same_tick(clock: Clock, channel: str) -> None:
    dev = Cia401Device(Plant(**IDEAL), node_id=N, sample_after_output=True)
    for index, sub, value in startup.configuration(link()):
        size = len(od.variable(dev.od, index, sub)) // 8
        dev.handle(sdo_request(bytes([0x23 | (4 - size) << 2]) + index.to_bytes(2, "little") + bytes([sub]) + value.to_bytes(4, "little")), 0.0)
    dev.handle(frame(0x000, b"\x01\x20"), 0.0)
    dev.handle(frame(0x320, (16384).to_bytes(2, "little")), 0.0)
    out = dev.handle(frame(0x080, b"\x01"), 0.0)
    (tpdo,) = [m for m in out if m.arbitration_id == 0x2A0]
    assert int.from_bytes(tpdo.data, "little", signed=True) > 0  # the new output, settled


def test_rpdo_and_sync_length_errors_raise_emcy(device: Cia401Device) -> None:
    device.handle(frame(0x000, b"\x01\x20"), 0.0)  # factory mapping: two 16-bit outputs
    out = device.handle(frame(0x320, b"\x00\x40"), 0.0)
    assert [(m.arbitration_id, bytes(m.data)) for m in out] == [(0x0A0, b"\x10\x82\x00\x02\x00\x00\x00\x00")]
    out = device.handle(frame(0x320, b"\x00\x40\x00\x40\x00\x40"), 0.0)
    assert [bytes(m.data) for m in out] == [b"\x20\x82\x00\x06\x00\x00\x00\x00"]
    assert device.values.number(analog.AO16, 1) == 0  # both ignored
    out = device.handle(frame(0x080, b"\x01"), 0.0)  # 0x1019 = 0 expects no counter
    assert [bytes(m.data) for m in out] == [b"\x40\x82\x00\x01\x00\x00\x00\x00"]
    assert list(device.emcies) == [emcy.PDO_TOO_SHORT, emcy.PDO_TOO_LONG, emcy.SYNC_LENGTH]


def test_event_driven_tpdo_is_off_until_0x6423(device: Cia401Device) -> None:
    device.handle(frame(0x000, b"\x01\x20"), 0.0)
    device.poll(0.0)
    assert not [m for m in device.poll(0.01) if m.arbitration_id == 0x2A0]
    device.handle(sdo_request(b"\x2f\x23\x64\x00\x01\x00\x00\x00"), 0.01)  # 0x6423 = TRUE
    assert [m.arbitration_id for m in device.poll(0.02)] == [0x2A0]
    assert device.poll(0.03) == []  # unchanged input: no event


def test_consumer_heartbeat_expiry_ramps_the_output_to_zero(network: canopen.Network, channel: str, clock: Clock) -> None:
    plant = Plant(watchdog_s=1e9)  # the plant's own watchdog out of the picture
    dev = Cia401Device(plant, node_id=N, now=clock.now)
    module = OnBus(dev, channel, clock)
    module.poll()
    lk = started(network, module)
    raw = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    try:
        codec = cycle.CycleCodec(lk)
        period = 1.0 / lk.rate_hz

        def tick() -> None:
            raw.send(codec.setpoint([6.0]))
            raw.send(codec.sync_frame(clock.now))
            if round(clock.now / period) % 100 == 0:
                raw.send(cycle.heartbeat_frame(lk))

        module.run_until(0.5, period, tick)
        assert plant.voltage_v == pytest.approx(60.0, abs=0.1)
        drain(raw)
        # The daemon dies: no more frames. The module notices after 0x1016's 300 ms.
        volts: list[float] = []
        zero_at: list[tuple[int, float]] = []

        def watch() -> None:
            volts.append(plant.voltage_v)
            if dev.output_count() == 0 and not zero_at:
                zero_at.append((len(volts) - 1, clock.now))

        module.run_until(1.5, period, watch)
        frames = [(m.arbitration_id, bytes(m.data)) for m in drain(raw)]
        assert (0x0A0, b"\x30\x81\x11\x01\x00\x00\x00\x00") in frames
        assert (0x720, b"\x7f") in frames  # 0x1029 = 0: to pre-operational
        assert dev.state == nmt.PRE_OPERATIONAL and dev.output_count() == 0
        i0, t0 = zero_at[0]
        assert 0.8 < t0 <= 0.802  # last heartbeat at 0.5 s, consumer time 300 ms
        ramp = volts[i0:]
        assert all(b <= a + 1e-9 for a, b in itertools.pairwise(ramp))
        assert abs(volts[-1]) < 0.01
    finally:
        raw.shutdown()
        module.bus.shutdown()


# -- bus budget -------------------------------------------------------------------------------


def test_two_axes_wire_bytes_and_mapping() -> None:
    lk = link(output_channels=(1, 3), input_channels=(2, 1))
    codec = cycle.CycleCodec(lk)
    sp = codec.setpoint([5.0, -2.5])  # 16384 and -8192 (0xE000), X's count first
    assert (sp.arbitration_id, bytes(sp.data)) == (0x320, b"\x00\x40\x00\xe0")
    codec.sync_frame(0.0)
    r = codec.reading(frame(0x2A0, b"\x10\x27\xf0\xd8"), 0.0001)  # 10000 and -10000
    assert r is not None and (r.counts, r.y_ums, r.answers) == ((10000, -10000), (50.0, -50.0), -1)
    assert codec.reading(frame(0x2A0, b"\x10\x27"), 0.0002) is None and codec.unmatched == 1  # one axis short
    writes = startup.configuration(lk)
    assert writes[:7] == [(0x1401, 1, 0x80000320), (0x1401, 2, 1), (0x1601, 0, 0), (0x1601, 1, 0x64110110),
                          (0x1601, 2, 0x64110310), (0x1601, 0, 2), (0x1401, 1, 0x320)]
    assert writes[7:14] == [(0x1801, 1, 0x800002A0), (0x1801, 2, 1), (0x1A01, 0, 0), (0x1A01, 1, 0x64010210),
                            (0x1A01, 2, 0x64010110), (0x1A01, 0, 2), (0x1801, 1, 0x2A0)]
    assert writes[-4:] == [(0x6443, 1, 1), (0x6444, 1, 0), (0x6443, 3, 1), (0x6444, 3, 0)]  # both outputs fail safe
    assert cycle.cycle_bits(lk) == 65 + 95 + 95
    with pytest.raises(ValueError, match=r"input_bits = 32: 3 inputs of 32 bits do not fit TPDO2's 8 bytes"):
        link(output_channels=(1, 2, 3), input_channels=(1, 2, 3), input_bits=32)
    with pytest.raises(ValueError, match=r"output_channels \(1, 1\): a channel serves one axis only"):
        link(output_channels=(1, 1), input_channels=(1, 2))
    with pytest.raises(ValueError, match="2 output channels for 1 input channels"):
        link(output_channels=(1, 2))


def test_two_axes_through_the_module_and_both_fail_safe(channel: str, clock: Clock) -> None:
    x, y = Plant(**IDEAL, watchdog_s=1e9), Plant(**IDEAL, watchdog_s=1e9)
    dev = Cia401Device([x, y], node_id=N, now=clock.now)
    module = OnBus(dev, channel, clock)
    module.poll()
    net = canopen.Network(can.Bus(interface="virtual", channel=channel, ignore_config=True))
    net.connect()
    raw = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    try:
        lk = started(net, module, output_channels=(1, 2), input_channels=(1, 2))
        codec = cycle.CycleCodec(lk)
        drain(raw)
        period = 1.0 / lk.rate_hz
        readings = []
        for k in range(100):
            clock.now = k * period
            raw.send(codec.setpoint([4.0, -6.0]))
            raw.send(codec.sync_frame(clock.now))
            if k % 100 == 0:
                raw.send(cycle.heartbeat_frame(lk))
            # One SYNC applies both outputs; each plant gets its own.
            assert (dev.output_count(1), dev.output_count(2)) == (lk.output.count(4.0), lk.output.count(-6.0))
            readings += [r for m in drain(raw) if codec.is_reading(m) and (r := codec.reading(m, clock.now))]
        assert x.voltage_v == pytest.approx(40.0, abs=0.1) and y.voltage_v == pytest.approx(-60.0, abs=0.1)
        last = readings[-1]
        assert last.y_ums[0] > 20.0 and last.y_ums[1] < -20.0  # each sensor reads its own plant
        # The daemon goes silent: after 0x1016's 300 ms both outputs go to their 0 V fail-safe.
        module.run_until(0.5, period)
        assert (dev.output_count(1), dev.output_count(2)) == (0, 0)
        assert abs(x.voltage_v) < 0.01 and abs(y.voltage_v) < 0.01
    finally:
        raw.shutdown()
        net.disconnect()
        module.bus.shutdown()


def test_an_output_without_its_fail_safe_is_refused_at_start(channel: str, clock: Clock) -> None:
    dev = Cia401Device([Plant(**IDEAL), Plant(**IDEAL)], node_id=N, now=clock.now)
    module = OnBus(dev, channel, clock)
    module.poll()
    net = canopen.Network(can.Bus(interface="virtual", channel=channel, ignore_config=True))
    net.connect()
    try:
        axes = {"output_channels": (1, 2), "input_channels": (1, 2)}
        started(net, module, **axes)
        net.send_message(0x000, nmt.command(nmt.ENTER_PRE_OPERATIONAL, N))
        dev.values[(analog.AO_ERROR_MODE, 2)] = 0  # output 2 would keep its voltage if the daemon died
        with pytest.raises(StartupError, match=r"output 2's error mode 0x6443:02 is 0, expected 1"):
            started(net, module, configure=False, **axes)
    finally:
        net.disconnect()
        module.bus.shutdown()


def test_coupled_sensors_read_each_others_axes(clock: Clock) -> None:
    # Y's sensor reads 5 % of X (and X's 2 % of Y): a coupled XY stage behind one module.
    x, y = Plant(**IDEAL), Plant(**IDEAL)
    dev = Cia401Device([x, y], node_id=N, now=clock.now, coupling=[[1.0, 0.02], [0.05, 1.0]])
    dev.values[(analog.AO16, 1)] = 16000  # X driven, Y at 0 V
    dev.poll(0.01)
    dev.poll(0.02)
    dev.upload(analog.AI16, 1)  # an SDO read samples the inputs
    z_x = x.native.advance(0.0)
    assert z_x > 30.0 and y.native.advance(0.0) == 0.0
    counts = [dev.values.number(analog.AI16, ch) for ch in (1, 2)]
    assert counts == [round(z_x / 0.005), round(0.05 * z_x / 0.005)]
    with pytest.raises(ParameterError, match="singular"):
        Cia401Device([x, y], node_id=N, coupling=[[1.0, 1.0], [1.0, 1.0]])
    with pytest.raises(ValueError, match="a coupling matrix of 2 axes for 1 plants"):
        Cia401Device(x, node_id=N, coupling=[[1.0, 0.0], [0.0, 1.0]])


def test_bus_budget_from_frame_sizes() -> None:
    assert [bits.frame_bits(n) for n in (0, 1, 2, 4)] == [55, 65, 75, 95]
    lk = link(rate_hz=1000.0)
    assert cycle.cycle_bits(lk) == 65 + 75 + 75
    profile = profiles.get("cia401")

    def context(rate_hz: float) -> profiles.Context:
        return profiles.Context(daemon={"rate_hz": rate_hz}, amplifier={}, bus={"bitrate": 1_000_000})

    assert profile.check_budget(lk, context(1000.0)) == pytest.approx(0.215)
    with pytest.raises(bits.BudgetError, match=r"5000 Hz needs 108 % of the 1000000 bit/s bus \(SYNC \+ setpoint RPDO "
                                               r"\+ reading TPDO: 215 bits .* at most 1860 Hz"):
        profile.check_budget(link(rate_hz=5000.0), context(5000.0))


def test_scaling_left_and_right_justified() -> None:
    s = analog.Scaling()
    assert (s.count(10.0), s.count(-20.0), s.count(float("nan"))) == (32767, -32767, 0)
    twelve = analog.Scaling(bits=12)
    assert twelve.volts(0x0010 + 0x000F) == twelve.volts(0x0010)
    right = analog.Scaling(full_scale_count=2047, bits=12, left_justified=False)
    assert right.count(5.0) == 1024
    with pytest.raises(analog.ScalingError, match="full_scale_count must be 1..2047"):
        analog.Scaling(bits=12, left_justified=False)


def test_link_validation_names_the_bad_value() -> None:
    with pytest.raises(ValueError, match="sync_counter|0x1019.*got 1"):
        link(sync_counter=1)
    with pytest.raises(ValueError, match="input_bits must be 16 .* got 24"):
        link(input_bits=24)


def test_tpdo_transmission_types_0_and_n(device: Cia401Device) -> None:
    def write(index: int, sub: int, value: int, size: int) -> None:
        req = bytes([0x23 | (4 - size) << 2]) + index.to_bytes(2, "little") + bytes([sub]) + value.to_bytes(4, "little")
        assert device.handle(sdo_request(req), 0.0)[0].data[0] == 0x60

    def tpdos_at_syncs(n: int) -> list[int]:
        sent = []
        for k in range(n):
            out = device.handle(frame(0x080, b""), k * 0.001)
            sent += [k for m in out if m.arbitration_id == 0x2A0]
        return sent

    write(0x1801, 2, 2, 1)  # every second SYNC
    device.handle(frame(0x000, b"\x01\x20"), 0.0)
    assert tpdos_at_syncs(6) == [1, 3, 5]
    device.handle(frame(0x000, b"\x80\x20"), 0.0)
    write(0x1801, 2, 0, 1)  # acyclic synchronous: at a SYNC, when the value changed
    device.handle(frame(0x000, b"\x01\x20"), 0.0)
    assert tpdos_at_syncs(4) == [0]  # the ideal plant at rest: the input never changes


def test_link_from_the_device_table() -> None:
    table = {
        "profile": "cia401", "node_id": 0x20, "eds": "module.eds", "configure": True,
        "output": {"channel": 1, "full_scale_v": 10.0, "full_scale_count": 32767},
        "input": {"channel": 1, "um_per_count": 0.0025, "offset_um": 0.0},
        "sync_counter": 240, "heartbeat_ms": 100, "consumer_heartbeat_ms": 300,
    }  # fmt: skip
    lk = settings.Settings.from_table(table, rate_hz=1000.0, daemon_node_id=DAEMON)
    assert (lk.rpdo_id, lk.tpdo_id, lk.output_entries[0].encode(), lk.input_entries[0].encode()) == (0x320, 0x2A0, 0x64110110, 0x64010110)
    right = settings.Settings.from_table({"output": {"full_scale_count": 2047, "bits": 12, "left_justified": False}, "input": {"bits": 32}}, 500.0, DAEMON)
    assert right.output.count(10.0) == 2047 and right.input_entries[0].encode() == 0x64020120
    with pytest.raises(ValueError, match=r"\[device\] output: unknown key\(s\) volts"):
        settings.Settings.from_table({"output": {"volts": 10}}, 1000.0, DAEMON)
