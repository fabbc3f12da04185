"""The CAN codec shared by daemon and plant: round trips and malformed frames."""

import can
import pytest

from piezolin import protocol as p


@pytest.mark.parametrize(
    "frame",
    [
        p.Nmt(p.NMT_START, 0x10),
        p.Setpoint((-32767,), 0),
        p.Setpoint((12345,), 255),
        p.Displacement((-80_000_123,), 7),
        p.Monitor(-5, 0b1011),
        p.Emcy(p.EMCY_OVERVOLTAGE, 0x05, b"\1\2\3\4\5"),
        p.Heartbeat(p.STATE_OPERATIONAL),
    ],
)
def test_round_trip(frame: p.Frame) -> None:
    c = p.Codec(0x10)
    msg = c.encode(frame)
    assert not msg.is_extended_id and len(msg.data) <= 8
    assert c.decode(msg) == frame


def test_ids_follow_the_node() -> None:
    c = p.Codec(0x22)
    assert c.encode(p.Setpoint((0,), 0)).arbitration_id == 0x222
    assert c.encode(p.Displacement((0,), 0)).arbitration_id == 0x1A2
    assert c.encode(p.Monitor(0, 0)).arbitration_id == 0x2A2
    assert c.encode(p.Emcy(0, 0)).arbitration_id == 0x0A2
    assert c.encode(p.Heartbeat(5)).arbitration_id == 0x722
    assert c.encode(p.Displacement((1000,), 3)).data == bytes([0xE8, 0x03, 0, 0, 3])


def test_malformed_frames_raise_naming_the_problem() -> None:
    c = p.Codec(0x10)
    with pytest.raises(p.ProtocolError, match=r"setpoint frame 0x210: 2 bytes, expected 3"):
        c.decode(can.Message(arbitration_id=0x210, data=b"\0\0", is_extended_id=False))
    with pytest.raises(p.ProtocolError, match=r"unknown id 0x211"):
        c.decode(can.Message(arbitration_id=0x211, data=b"\0\0\0", is_extended_id=False))
    with pytest.raises(p.ProtocolError, match="not a classic 11-bit"):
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
    for seq in (100, 250, 255, 0, 200):
        assert rx.accept(c.encode(p.Displacement((0,), seq))) is not None
    assert rx.accept(c.encode(p.Displacement((0,), 200))) is None


def test_bus_load_matches_design() -> None:
    # DESIGN.md §4: one 16-bit channel plus sequence is ~71 bits; 10 kHz is ~71 % of 1 Mbit/s.
    assert p.frame_bits(3) == 71
    assert p.bus_load(10_000, 1, 1_000_000) == pytest.approx(0.71)
