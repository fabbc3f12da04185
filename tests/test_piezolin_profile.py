"""The piezolin profile's CAN frames: pinned to the literal bytes of docs/design.md §4 (not a
round trip through the codec the daemon and the plant share), checked against the DBC file with
cantools, malformed frames, and the bus budget."""

from pathlib import Path

import can
import cantools
import numpy as np
import pytest

from piezolin import config, daemon, profiles, record
from piezolin.cia301 import bits, nmt
from piezolin.profiles.piezolin import frames as p
from piezolin.profiles.piezolin.link import SentTicks

ROOT = Path(__file__).resolve().parent.parent
DESIGN = (ROOT / "docs" / "design.md").read_text()
DBC = cantools.database.load_file(str(Path(p.__file__).with_name("piezolin.dbc")))

#: Every example of docs/design.md §4's table, node 0x10: the frame, its id, its bytes, and
#: what the DBC file decodes from those bytes.
WIRE = [
    (p.Nmt(nmt.START, 0x10), 0x000, "01 10", {"Command": 1, "Node": 0x10}),
    (p.Nmt(nmt.STOP, 0x10), 0x000, "02 10", {"Command": 2, "Node": 0x10}),
    (p.Setpoint((26214,), 5), 0x210, "66 66 05 00", {"Code": 26214, "Seq": 5}),
    (p.Setpoint((-8192,), 0x1234), 0x210, "00 E0 34 12", {"Code": -8192, "Seq": 0x1234}),
    (p.Displacement((12345,), 5), 0x190, "39 30 00 00 05 00", {"Displacement": 12.345, "Seq": 5}),
    (p.Displacement((-80_000,), 0xFFFF), 0x190, "80 C7 FE FF FF FF", {"Displacement": -80.0, "Seq": 0xFFFF}),
    (p.Displacement((-(2**31),), 0x0100), 0x190, "00 00 00 80 00 01", {"Displacement": -2147483.648, "Seq": 256}),
    (p.Monitor(26214, p.STATUS_ENABLED), 0x290, "66 66 01",
     {"VoltageCode": 26214, "Enabled": 1, "AtRail": 0, "OverVoltage": 0, "Watchdog": 0}),
    (p.Monitor(29490, p.STATUS_ENABLED | p.STATUS_OVERVOLTAGE), 0x290, "32 73 05",
     {"VoltageCode": 29490, "Enabled": 1, "AtRail": 0, "OverVoltage": 1, "Watchdog": 0}),
    (p.Monitor(32767, p.STATUS_ENABLED | p.STATUS_SATURATED), 0x290, "FF 7F 03",
     {"VoltageCode": 32767, "Enabled": 1, "AtRail": 1, "OverVoltage": 0, "Watchdog": 0}),
    (p.Monitor(13107, p.STATUS_ENABLED | p.STATUS_WATCHDOG), 0x290, "33 33 09",
     {"VoltageCode": 13107, "Enabled": 1, "AtRail": 0, "OverVoltage": 0, "Watchdog": 1}),
    (p.Emcy(p.EMCY_OVERVOLTAGE, 0x05), 0x090, "10 32 05 00 00 00 00 00",
     {"ErrorCode": 0x3210, "ErrorRegister": 5, "Data": 0}),
    (p.Emcy(p.EMCY_WATCHDOG, 0x05), 0x090, "50 82 05 00 00 00 00 00",
     {"ErrorCode": 0x8250, "ErrorRegister": 5, "Data": 0}),
    (p.Emcy(p.EMCY_SATURATION, 0x05), 0x090, "01 FF 05 00 00 00 00 00",
     {"ErrorCode": 0xFF01, "ErrorRegister": 5, "Data": 0}),
    (p.Emcy(p.EMCY_INJECTED, 0x81), 0x090, "00 FF 81 00 00 00 00 00",
     {"ErrorCode": 0xFF00, "ErrorRegister": 0x81, "Data": 0}),
    (p.Heartbeat(nmt.OPERATIONAL), 0x710, "05", {"State": 5}),
]


@pytest.mark.parametrize(("frame", "can_id", "wire", "_signals"), WIRE, ids=[w[2] for w in WIRE])
def test_frames_are_the_design_documents_bytes(frame: p.Frame, can_id: int, wire: str, _signals: dict) -> None:
    data = bytes.fromhex(wire)
    msg = p.Codec(0x10).encode(frame)
    assert (msg.arbitration_id, bytes(msg.data), msg.is_extended_id) == (can_id, data, False)
    got = p.Codec(0x10).decode(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
    assert got == frame
    assert f"`{wire}`" in DESIGN, f"{wire} is not in docs/design.md"


@pytest.mark.parametrize(("_frame", "can_id", "wire", "signals"), WIRE, ids=[w[2] for w in WIRE])
def test_the_dbc_file_decodes_the_same_bytes(_frame: p.Frame, can_id: int, wire: str, signals: dict) -> None:
    got = DBC.decode_message(can_id, bytes.fromhex(wire), decode_choices=False)
    assert got == pytest.approx(signals)


def test_the_dbc_file_has_every_frame_of_the_profile() -> None:
    c = p.Codec(0x10)
    sizes = {DBC.get_message_by_frame_id(i).name: DBC.get_message_by_frame_id(i).length
             for i in (nmt.COB_ID, c.setpoint_id, c.displacement_id, c.monitor_id, c.emcy_id, c.heartbeat_id)}
    assert sizes == {"Nmt": 2, "Setpoint": p.SETPOINT_BYTES, "Displacement": p.DISPLACEMENT_BYTES, "Monitor": 3,
                     "Emcy": 8, "Heartbeat": 1}


def test_a_frame_carries_the_codecs_axes() -> None:
    with pytest.raises(p.ProtocolError, match=r"^1 axes per frame, got Setpoint\(codes=\(1, 2\)"):
        p.Codec().encode(p.Setpoint((1, 2), 0))
    with pytest.raises(p.ProtocolError, match="2 axes: one axis per classic frame, 2..4 need CAN FD"):
        p.Codec(0x10, 2)


def test_a_recorded_can_log_decoded_with_the_dbc_matches_the_record(tmp_path: Path) -> None:
    """A short in-process run logs every frame to BLF; cantools reads it back through the DBC
    file, and the setpoints and readings in the log are those of the record."""
    log_path = tmp_path / "run.blf"
    cfg = tmp_path / "c.toml"
    cfg.write_text(
        '[bus]\ninterface = "piezolin-sim"\nchannel = "dbc-log"\nideal = true\n\n'
        "[daemon]\nrate_hz = 1000\nstartup_timeout_s = 3.0\nheartbeat_timeout_s = 0.5\n\n"
        '[amplifier]\nu_min_v = -80.0\nu_max_v = 80.0\n\n[model]\nmode = "voltage"\n\n'
        f'[reference]\nkind = "sine"\namp = 40.0\nfreq_hz = 5.0\n\n[record]\ncan_log = "{log_path}"\n'
    )
    out = daemon.run(config.load(cfg), duration_s=0.4, record_path=str(tmp_path / "r.npz"))
    assert out.exit_code == 0, out.reason
    with np.load(tmp_path / "r.npz") as z:
        rec = {k: z[k] for k in ("index", "code", "y_um", "y_tick", "flags")}
    setpoints: list[tuple[int, int]] = []
    readings: set[tuple[int, float]] = set()
    sent = SentTicks()
    for m in can.LogReader(str(log_path)):
        name = DBC.get_message_by_frame_id(m.arbitration_id).name
        sig = DBC.decode_message(m.arbitration_id, m.data, decode_choices=False)
        if name == "Setpoint":
            setpoints.append((int(sig["Seq"]), int(sig["Code"])))
            sent.sent(int(sig["Seq"]))  # the run is shorter than a sequence cycle: seq = index
        elif name == "Displacement":
            tick = sent.answered(int(sig["Seq"]))
            assert tick is not None
            readings.add((tick, round(float(sig["Displacement"]), 3)))
    was_sent = (rec["flags"] & record.SKIPPED) == 0
    assert setpoints == [(int(i), int(c)) for i, c in zip(rec["index"][was_sent], rec["code"][was_sent])]
    recorded = {(int(t), round(float(y), 3)) for t, y in zip(rec["y_tick"], rec["y_um"]) if t >= 0}
    # Nearly every setpoint sent gets its reading recorded (a loaded machine skips ticks: counted
    # from those sent, not from the 400 of the run).
    assert len(recorded) > 0.75 * np.count_nonzero(was_sent) and recorded <= readings, (len(recorded), was_sent.sum())
    assert not np.any(rec["flags"] & record.READING_FLAGS)


def test_ids_follow_the_node() -> None:
    c = p.Codec(0x22)
    assert c.encode(p.Setpoint((0,), 0)).arbitration_id == 0x222
    assert c.encode(p.Displacement((0,), 0)).arbitration_id == 0x1A2
    assert c.encode(p.Monitor(0, 0)).arbitration_id == 0x2A2
    assert c.encode(p.Emcy(0, 0)).arbitration_id == 0x0A2
    assert c.encode(p.Heartbeat(5)).arbitration_id == 0x722
    assert c.encode(p.Displacement((1000,), 3)).data == bytes([0xE8, 0x03, 0, 0, 3, 0])


def test_malformed_frames_raise_naming_the_problem() -> None:
    c = p.Codec(0x10)
    with pytest.raises(p.ProtocolError, match=r"setpoint frame 0x210: 3 bytes, expected 4"):
        c.decode(can.Message(arbitration_id=0x210, data=b"\0\0\0", is_extended_id=False))
    with pytest.raises(p.ProtocolError, match=r"unknown id 0x211"):
        c.decode(can.Message(arbitration_id=0x211, data=b"\0\0\0", is_extended_id=False))
    with pytest.raises(p.ProtocolError, match="not an 11-bit data frame"):
        c.decode(can.Message(arbitration_id=0x210, data=b"\0\0\0", is_extended_id=True))
    with pytest.raises(p.ProtocolError, match="node id must be 1..127"):
        p.Codec(0)


def test_receiver_counts_and_never_raises() -> None:
    c = p.Codec(0x10)
    rx = p.Receiver(c)
    good = [c.encode(p.Displacement((i,), i)) for i in range(3)]
    assert rx.accept(good[0]) == p.Displacement((0,), 0)
    assert rx.accept(good[0]) is None  # duplicate sequence
    assert rx.accept(can.Message(arbitration_id=0x190, data=b"\0", is_extended_id=False)) is None
    assert rx.accept(can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False)) is None
    assert rx.accept(good[2]) is not None  # seq 1 lost
    assert rx.errors == {"sequence": 1, "malformed": 2}
    assert rx.lost == 1
    # wrap-around and large gaps (the sender skipped ticks) are fine; only repeats are rejected
    for seq in (100, 250, 65535, 0, 200):
        assert rx.accept(c.encode(p.Displacement((0,), seq))) is not None
    assert rx.accept(c.encode(p.Displacement((0,), 200))) is None


def test_bus_budget_counts_the_setpoint_and_its_answer_with_stuff_bits() -> None:
    # docs/design.md §4: 95 + 115 = 210 bits per tick with worst-case bit stuffing: 21 % of
    # 1 Mbit/s at 1 kHz; at most 80 %, so 3 809 Hz at 1 Mbit/s, and 10 kHz needs 2.625 Mbit/s.
    assert (bits.frame_bits(p.SETPOINT_BYTES), bits.frame_bits(p.DISPLACEMENT_BYTES), p.TICK_BITS) == (95, 115, 210)
    profile = profiles.get("piezolin")
    ctx = profiles.Context(daemon={"rate_hz": 1000.0}, amplifier={}, bus={"bitrate": 1_000_000})
    assert profile.check_budget(None, ctx) == pytest.approx(0.21)
    fast = profiles.Context(daemon={"rate_hz": 10_000.0}, amplifier={}, bus={"bitrate": 1_000_000})
    with pytest.raises(bits.BudgetError, match=(
            r"^10000 Hz needs 210 % of the 1000000 bit/s bus \(the setpoint and the displacement answering it: 210 "
            r"bits per tick with worst-case bit stuffing\), over the 80 % allowed: this bitrate carries at most 3810 "
            r"Hz; \[bus\] bitrate = 2625000 or more would carry 10000 Hz")):
        profile.check_budget(None, fast)


def test_sent_ticks_name_the_tick_only_when_it_can_be_known() -> None:
    sent = SentTicks()
    for i in [0, 1, 2, 6, 7]:  # 3..5 skipped
        sent.sent(i)
    assert (sent.answered(0), sent.answered(2), sent.answered(6)) == (-1, 1, 2)
    assert sent.answered(4) is None  # a sequence never sent (a skipped tick's)
    assert sent.answered(9) is None  # not sent yet
    # 16 bits: a reading delayed by 300 ticks is still matched (8 bits wrapped after 256).
    for i in range(8, 40_000):
        sent.sent(i)
    assert sent.answered(39_700) == 39_699
    # A setpoint older than the history (half the sequence space) answers no tick it can name.
    assert sent.answered(39_999 - sent.HISTORY) is None
    assert sent.answered(40_000 - sent.HISTORY) == 39_999 - sent.HISTORY
    sent.sent(70_000)  # a long stall: 70 000 % 65 536 = 4 464, the sequence of tick 4 464 earlier
    assert sent.answered(70_000 % p.SEQ_MODULUS) == 39_999


def test_the_ticks_fast_displacement_path_agrees_with_accept() -> None:
    """The daemon reads each tick's displacement without making a frame object: for any frame on
    the displacement id it gives what ``accept`` gives, and counts what ``accept`` counts."""
    c = p.Codec(0x10)
    rng = np.random.default_rng(3)
    frames = []
    seq = 0
    for _ in range(400):
        seq = (seq + int(rng.choice([0, 1, 1, 1, 2, 7]))) % p.SEQ_MODULUS  # repeats and gaps
        m = c.encode(p.Displacement((int(rng.integers(-(2**31), 2**31)),), seq))
        kind = rng.random()
        if kind < 0.05:
            m.data = m.data[:-1]
            m.dlc = len(m.data)
        elif kind < 0.08:
            m.is_extended_id = True
        frames.append(m)
    slow, fast = p.Receiver(c), p.Receiver(c)
    for m in frames:
        f = slow.accept(m)
        got = fast.displacement(m)
        assert got == (None if f is None else (f.nm[0], f.seq))  # type: ignore[union-attr]
    assert (fast.errors, fast.lost) == (slow.errors, slow.lost) and slow.errors["malformed"] > 0
