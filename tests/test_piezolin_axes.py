"""Several axes on the piezolin profile: the CAN FD tick frames pinned to literal bytes (docs/design.md
§4) and decoded with piezolin-fd.dbc, the bus budget per axis count, the refusals, and a two-axis run
against a separate amplifier process over socketcand whose CAN log shows both axes in every frame."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import can
import cantools
import numpy as np
import pytest

from piezolin import config, record, sim
from piezolin.cia301 import bits
from piezolin.profiles.piezolin import frames as p
from piezolin.sim.socketcand import parse_send

ROOT = Path(__file__).resolve().parent.parent
DESIGN = (ROOT / "docs" / "design.md").read_text()
FD_DBC = cantools.database.load_file(str(Path(p.__file__).with_name("piezolin-fd.dbc")))

#: docs/design.md §4's several-axes examples, node 0x10: axes, frame, id, bytes, the DBC's signals.
WIRE = [
    (2, p.Setpoint((26214, -8192), 5), 0x210, "66 66 05 00 00 E0", {"Code": 26214, "Seq": 5, "Code2": -8192}),
    (4, p.Setpoint((1, -1, 2, 32767), 0x1234), 0x210, "01 00 34 12 FF FF 02 00 FF 7F 00 00",
     {"Code": 1, "Seq": 0x1234, "Code2": -1, "Code3": 2, "Code4": 32767}),
    (2, p.Displacement((12345, -80_000), 5), 0x190, "39 30 00 00 05 00 80 C7 FE FF 00 00",
     {"Displacement": 12.345, "Seq": 5, "Displacement2": -80.0}),
    (3, p.Displacement((1000, 2000, -(2**31)), 0xFFFF), 0x190, "E8 03 00 00 FF FF D0 07 00 00 00 00 00 80 00 00",
     {"Displacement": 1.0, "Seq": 0xFFFF, "Displacement2": 2.0, "Displacement3": -2147483.648}),
]


@pytest.mark.parametrize(("axes", "frame", "can_id", "wire", "signals"), WIRE, ids=[w[3] for w in WIRE])
def test_several_axes_tick_frames_are_the_design_documents_bytes(axes: int, frame: p.Frame, can_id: int, wire: str,
                                                                 signals: dict[str, float]) -> None:
    data = bytes.fromhex(wire)
    c = p.Codec(0x10, axes, fd=True)
    msg = c.encode(frame)
    assert (msg.arbitration_id, bytes(msg.data), msg.is_fd, msg.bitrate_switch) == (can_id, data, True, True)
    assert c.decode(can.Message(arbitration_id=can_id, data=data, is_extended_id=False, is_fd=True)) == frame
    assert f"`{wire}`" in DESIGN, f"{wire} is not in docs/design.md"
    # The DBC describes four axes; a frame of fewer is its prefix, zero-padded: decoded truncated.
    assert FD_DBC.decode_message(can_id, data, allow_truncated=True, decode_choices=False) == pytest.approx(signals)


def test_one_axis_over_can_fd_keeps_the_classic_bytes_and_other_frames_stay_classic() -> None:
    c = p.Codec(0x10, 1, fd=True)
    sp = c.encode(p.Setpoint((26214,), 5))
    assert (bytes(sp.data), sp.is_fd) == (bytes.fromhex("66 66 05 00"), True)
    hb = c.encode(p.Heartbeat(5))
    assert (bytes(hb.data), hb.is_fd) == (b"\x05", False)
    # A frame of the wrong axis count is malformed, not misread.
    with pytest.raises(p.ProtocolError, match=r"displacement frame 0x190: 6 bytes, expected 12"):
        p.Codec(0x10, 2, fd=True).decode(can.Message(arbitration_id=0x190, data=bytes(6), is_extended_id=False))


def test_the_tick_frames_grow_with_the_axes_and_the_budget_with_them() -> None:
    # Payloads: setpoint 2N + 2, displacement 4N + 2 bytes, padded to CAN FD lengths.
    assert [(p.setpoint_bytes(n, True), p.displacement_bytes(n, True)) for n in (1, 2, 3, 4)] == \
        [(4, 6), (6, 12), (8, 16), (12, 20)]
    # Worst-case bits (nominal, data): 34 nominal per frame; data 5 + 8n stuffed 1 in 4, stuff
    # count 4, CRC 17 (21 above 16 bytes) with its fixed stuff bits.
    assert [bits.fd_frame_bits(n) for n in (4, 12, 20)] == [(34, 73), (34, 153), (34, 238)]
    # Two axes at 5 kHz on 1 / 5 Mbit/s: 68 µs + (93 + 153) / 5 µs = 117.2 µs of the 200 µs tick.
    assert bits.check_fd_load(p.fd_tick_bits(2), 5000, 1e6, 5e6, 0.8, "x") == pytest.approx(0.586)
    with pytest.raises(bits.BudgetError, match=(
            r"^10000 Hz needs 146 % of the CAN FD bus at 1000000 / 5000000 bit/s \(x: 68 \+ 391 bits per tick with "
            r"worst-case bit stuffing\), over the 80 % allowed: it carries at most 5472 Hz; \[bus\] data_bitrate = "
            r"32583334 or more would carry 10000 Hz$")):
        bits.check_fd_load(p.fd_tick_bits(4), 10_000, 1e6, 5e6, 0.8, "x")
    with pytest.raises(bits.BudgetError, match=(
            r"no data bitrate carries 10000 Hz: the arbitration phases alone \(68 bits\) take 136 % at \[bus\] "
            r"bitrate = 500000$")):
        bits.check_fd_load(p.fd_tick_bits(1), 10_000, 5e5, 8e6, 0.8, "x")
    # 4 kHz at 80 %: 200 µs per tick, 132 µs of it left for 391 data bits: 2.962 Mbit/s.
    with pytest.raises(bits.BudgetError, match=r"\[bus\] data_bitrate = 2962122 or more would carry 4000 Hz$"):
        bits.check_fd_load(p.fd_tick_bits(4), 4000, 1e6, 2e6, 0.8, "x")


def xy(bus: dict[str, Any], **axis_keys: Any) -> dict[str, Any]:
    """Two axes in voltage mode on the piezolin profile."""
    return {
        "bus": bus,
        "daemon": {"rate_hz": 1000.0},
        "axis": [{"name": n, "model": {"mode": "voltage"},
                  "reference": {"kind": "sine", "amp": 30.0, "freq_hz": 2.0}, **axis_keys.get(n, {})}
                 for n in ("x", "y")],
    }


FD_BUS = {"interface": "virtual", "channel": "x", "fd": True, "data_bitrate": 5_000_000}


def test_two_axes_on_can_fd_are_configured_and_budgeted() -> None:
    c = config.parse(xy(FD_BUS))
    s = c.link_settings
    assert (s.axes, s.fd, s.data_bitrate) == (2, True, 5_000_000)
    assert c.bus_load == pytest.approx(1000 * (68e-6 + (93 + 153) / 5e6))


@pytest.mark.parametrize(("bus", "keys", "message"), [
    ({"interface": "virtual"}, {}, r"2 axes: the piezolin profile's displacement frame of 2 axes is 10 bytes, more "
                                   r"than a classic frame's 8: set \[bus\] fd = true \(CAN FD\) and \[bus\] data_bitrate"),
    ({"interface": "virtual", "data_bitrate": 5_000_000}, {},
     r"\[bus\] data_bitrate = 5000000: a CAN FD data phase, needs \[bus\] fd = true"),
    ({"interface": "virtual", "fd": "yes"}, {}, r"\[bus\] fd = 'yes': must be true \(CAN FD\) or false"),
    ({**FD_BUS, "data_bitrate": 500_000}, {},
     r"\[bus\] data_bitrate = 500000: must be at least \[bus\] bitrate \(1000000\)"),
    (FD_BUS, {"y": {"output": 3}}, r"\[\[axis\]\] 'y': output = 3: the piezolin profile's frames carry the axes in "
                                   r"the \[\[axis\]\] order, this one in slot 2"),
])
def test_axes_the_frames_cannot_carry_are_refused(bus: dict[str, Any], keys: dict[str, Any], message: str) -> None:
    with pytest.raises(config.ConfigError, match=message):
        config.parse(xy(bus, **keys))


def test_the_simulated_server_takes_can_fd_lengths_as_python_cans_client_writes_them() -> None:
    # python-can's socketcand client writes an FD frame as a send line of its length (hex).
    m = parse_send("< send 210 C 66 66 5 0 0 e0 0 0 0 0 0 0 >")
    assert m is not None and (m.arbitration_id, bytes(m.data), m.is_fd) == \
        (0x210, bytes.fromhex("66 66 05 00 00 E0 00 00 00 00 00 00"), True)
    assert parse_send("< send 210 A " + "0 " * 10 + ">") is None  # 10 bytes: no CAN FD length


def test_two_axes_over_socketcand_every_frame_carries_both(tmp_path: Path) -> None:
    """The daemon and a two-channel amplifier as separate processes: every setpoint frame on the
    wire holds both axes' codes (the record's, tick by tick), every displacement frame both
    sensors, each its own plant's response to its own axis."""
    log_path = tmp_path / "run.blf"
    with sim.PlantProcess("--ideal", "--channels", "2", "--rate-hz", "1000", max_seconds=120) as plant:
        cfg = tmp_path / "xy.toml"
        cfg.write_text(
            f'[bus]\ninterface = "socketcand"\nchannel = "can0"\nhost = "127.0.0.1"\nport = {plant.port}\n'
            "tcp_tune = true\nfd = true\ndata_bitrate = 5000000\n\n"
            "[daemon]\nrate_hz = 1000\nstartup_timeout_s = 2.0\n\n"
            f'[record]\ncan_log = "{log_path}"\n\n'
            '[[axis]]\nname = "x"\n[axis.model]\nmode = "voltage"\n'
            '[axis.reference]\nkind = "sine"\namp = 40.0\nfreq_hz = 3.0\n\n'
            '[[axis]]\nname = "y"\n[axis.model]\nmode = "voltage"\n'
            '[axis.reference]\nkind = "sine"\namp = 20.0\nfreq_hz = 2.0\noffset = 30.0\n')
        r = subprocess.run([sys.executable, "-m", "piezolin", "run", str(cfg), "--quiet", "--duration", "1.5",
                            "--record", str(tmp_path / "xy.npz")], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stdout + r.stderr
    with record.open_record(tmp_path / "xy.npz") as rec:
        code, u, y, y_tick, flags, index = (rec[k] for k in ("code", "u_v", "y_um", "y_tick", "flags", "index"))
    sent = (flags[:, 0] & record.SKIPPED) == 0
    frames = [(m.arbitration_id, bytes(m.data)) for m in can.LogReader(str(log_path))]
    setpoints = [d for i, d in frames if i == 0x210]
    assert {len(d) for d in setpoints} == {6}
    on_wire = [(d[0:2], d[4:6]) for d in setpoints]
    assert [tuple(int.from_bytes(b, "little", signed=True) for b in pair) for pair in on_wire] == \
        [tuple(c) for c in code[sent].tolist()]
    assert u[-1].tolist() == [0.0, 0.0]
    assert {len(d) for i, d in frames if i == 0x190} == {12}
    assert np.array_equal(y_tick[:, 0], y_tick[:, 1])
    have = y_tick[:, 0] >= 0
    assert have.sum() > 0.5 * sent.sum()
    at = np.searchsorted(index[sent], y_tick[have, 0])
    for k in (0, 1):
        offline = sim.Plant(**sim.IDEAL).run(u[sent, k], 1000.0)
        np.testing.assert_allclose(y[have, k], offline[at], atol=0.002)
