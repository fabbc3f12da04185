"""The rows file the daemon streams during a run, and the .npz it becomes."""

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from piezolin import record
from piezolin._native import Finished, LoopConfig, Mode, Reading, RtLoop
from piezolin import readings
from piezolin.profiles.piezolin.node import Faults, PlantNode


def voltage_loop(rate_hz: float = 2000.0) -> LoopConfig:
    return LoopConfig(rate_hz=rate_hz, mode=Mode.VOLTAGE, reference={"kind": "sine", "amp": 10.0, "freq_hz": 50.0},
                      model=None, u_min_v=-80.0, u_max_v=80.0, slew_v_per_s=float("inf"), dac_full_scale_v=10.0,
                      amp_gain=10.0, ramp_v_per_s=400.0, spin_us=0.0)


def short_run(rows_path: Path, ticks: int) -> Finished:
    rt = RtLoop(config=voltage_loop(), rows_path=rows_path,
                rows_metadata=record.rows_metadata({"daemon": {}}, "voltage"))
    for i in range(ticks):
        rt.tick(Reading(float(i), i - 1))
    return rt.finish(True)


def test_rows_file_round_trip(tmp_path: Path) -> None:
    rows_path = tmp_path / "r.npz.rows"
    done = short_run(rows_path, 300)
    cols, meta = record.read_rows(rows_path)
    assert done.rows == cols["index"].size >= 300 and done.lost == 0 and done.error is None
    assert np.all(np.diff(cols["index"]) == 1) and meta == {"config": {"daemon": {}}, "mode": "voltage", "sensor_offset_um": 0.0}
    served = (cols["flags"] & record.SKIPPED) == 0
    t = cols["index"][served] / 2000.0
    assert np.allclose(cols["u_v"][served], 10.0 * np.sin(2 * np.pi * 50.0 * t), atol=0.01)
    assert np.all(cols["send_ns"][served] >= cols["deadline_ns"][served])
    # Call k handed in the reading k + 1 answering call k − 1: it closes the row of the tick
    # served before it (skipped rows, if a loaded machine made any, repeat the latest reading).
    got = cols["y_tick"][served][:-1]
    assert np.array_equal(got, np.arange(got.size)), got
    assert np.array_equal(cols["y_um"][served][:-1], got + 1.0)
    # The DAC code sent: round(u / 100 V · 32767) for the ±10 V DAC and 10 V/V amplifier.
    assert np.array_equal(cols["code"], np.round(cols["u_v"] / 100.0 * 32767).astype(np.int16))
    out = record.write_npz(tmp_path / "r.npz", cols, {"rows": done.rows}, {"daemon": {}}, "voltage")
    with np.load(out) as z:
        assert set(record.column_names("voltage")) <= set(z.files) and "ur_v" in z.files and "yr_um" not in z.files
        assert np.array_equal(z["u_v"], cols["u_v"]) and json.loads(str(z["stats_json"]))["rows"] == done.rows
        assert np.array_equal(z["ur_v"], cols["ur_v"])
        for name in ("y_um", "y_tick", "code", "flags", "index", "deadline_ns", "send_ns"):
            assert np.array_equal(z[name], cols[name]), name


def test_partial_last_row_is_left_out_and_recover_names_it(tmp_path: Path) -> None:
    rows_path = tmp_path / "r.npz.rows"
    short_run(rows_path, 100)
    n = record.read_rows(rows_path)[0]["index"].size
    with open(rows_path, "ab") as f:
        f.write(b"\x01" * 30)  # a write cut short by a kill
    assert record.read_rows(rows_path)[0]["index"].size == n
    out = record.recover(rows_path)
    assert out == str(tmp_path / "r.npz")
    with np.load(out) as z:
        assert z["index"].size == n and "recovered from r.npz.rows" in json.loads(str(z["stats_json"]))["reason"]


def test_not_a_rows_file_is_refused_naming_it(tmp_path: Path) -> None:
    bad = tmp_path / "other.bin"
    bad.write_bytes(b"PK\x03\x04 not rows at all, a zip perhaps")
    with pytest.raises(record.RecordError, match="other.bin: not a piezolin rows file"):
        record.read_rows(bad)


def test_unwritable_rows_path_is_refused_at_construction(tmp_path: Path) -> None:
    from piezolin._native import ParameterError

    with pytest.raises(ParameterError, match="cannot create the rows file .*missing"):
        short_run(tmp_path / "missing" / "r.rows", 1)


def test_report_loop_width_ignores_ticks_no_reading_answers(tmp_path: Path) -> None:
    """Skipped ticks leave holes in the measured loop; filling them in for the loop width
    would draw a false hysteresis. Here the actuator tracks perfectly, bursts skipped."""
    from piezolin import report

    rate, n = 1000.0, 4000
    idx = np.arange(n, dtype=np.uint64)
    yr = 60.0 * np.sin(2 * np.pi * 1.0 * idx / rate)
    flags = np.zeros(n, np.uint8)
    for start in range(1500, 3900, 97):
        flags[start:start + 3] = record.SKIPPED
    sent = np.flatnonzero(flags == 0)
    # The reading sent with setpoint k answers the setpoint sent before k; the actuator then
    # holds that voltage, so it sits exactly on the reference at that tick.
    y_tick = np.full(n, -1, np.int64)
    y_um = np.full(n, np.nan)
    y_tick[sent[1:]] = sent[:-1]
    y_um[sent[1:]] = yr[sent[:-1]]
    cols = {"index": idx, "deadline_ns": idx * 1_000_000, "send_ns": idx * 1_000_000 + 5, "yr_um": yr,
            "u_v": yr / 1.6, "code": np.zeros(n, np.int16), "y_um": y_um, "y_tick": y_tick, "flags": flags}
    path = record.write_npz(tmp_path / "r.npz", cols, {"rate_hz": rate}, {"reference": {"freq_hz": 1.0}}, "compensated")
    run = report.load_run(path)
    m = report.metrics(run, 1.0)
    # Measured points only: exact up to rounding (measured 7.4e-16 %, 4.4e-16, 2.5e-15°).
    assert m.hysteresis_percent < 8e-15 and m.max_error_um < 1e-9
    assert abs(m.gain - 1.0) < 5e-15 and abs(m.phase_lag_deg) < 3e-14


def test_largest_error_is_given_in_percent_of_the_references_peak_to_peak(tmp_path: Path) -> None:
    """An offset sine (40 ± 30 µm) tracked exactly but for one reading 0.9 µm off: the largest
    error is 0.9 µm, 1.5 % of the 60 µm peak-to-peak (not of the 70 µm peak), from the whole
    load and from the chunked summary alike."""
    from piezolin import report

    rate, n = 1000.0, 4000
    idx = np.arange(n, dtype=np.uint64)
    yr = 40.0 + 30.0 * np.sin(2 * np.pi * 1.0 * idx / rate)
    y_tick = np.arange(n, dtype=np.int64) - 1
    y_um = np.concatenate([[np.nan], yr[:-1]])
    y_um[2600] += 0.9
    cols = {"index": idx, "deadline_ns": idx * 1_000_000, "send_ns": idx * 1_000_000 + 5, "yr_um": yr,
            "u_v": yr / 1.6, "code": np.zeros(n, np.int16), "y_um": y_um, "y_tick": y_tick,
            "flags": np.zeros(n, np.uint8)}
    path = record.write_npz(tmp_path / "r.npz", cols, {"rate_hz": rate}, {"reference": {"freq_hz": 1.0}}, "compensated")
    whole = report.metrics(report.load_run(path), 1.0)
    chunked = report.summarize(path, chunk_rows=512).metrics
    for m in (whole, chunked):
        assert m.max_error_um == pytest.approx(0.9, abs=1e-9)
        assert m.max_error_percent_pp == pytest.approx(1.5, rel=1e-3)
        assert m.max_error_tick == 2599  # the reading in row 2600 answers tick 2599

def synthetic_rows(path: Path, n: int, rate_hz: float) -> None:
    """A rows file as the daemon writes one (no timing involved): a 50 Hz, 10 V sine in voltage
    mode, each row carrying the reading answering the tick before it."""
    meta = record.rows_metadata({"daemon": {"rate_hz": rate_hz}}, "voltage").encode()
    header_len = (24 + len(meta) + 63) // 64 * 64
    rows = np.zeros(n, record.ROW_DTYPE)
    rows["index"] = np.arange(n)
    rows["deadline_ns"] = rows["index"] * round(1e9 / rate_hz)
    rows["send_ns"] = rows["deadline_ns"] + 7000
    rows["reference"] = 10.0 * np.sin(2 * np.pi * 50.0 * rows["index"] / rate_hz)
    rows["u_v"] = rows["reference"]
    rows["y_tick"] = rows["index"].astype(np.int64) - 1
    rows["y_um"] = 1.6 * np.r_[0.0, rows["u_v"][:-1]]
    with open(path, "wb") as f:
        f.write(record.ROWS_MAGIC + header_len.to_bytes(8, "little") + meta.ljust(header_len - 24, b"\0"))
        f.write(rows.tobytes())


def good_record(tmp_path: Path) -> Path:
    """A record made the way `piezolin recover` makes one, from a rows file."""
    rows_path = tmp_path / "good.npz.rows"
    synthetic_rows(rows_path, 400, 2000.0)
    return Path(record.recover(rows_path))


def cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    from piezolin import cli as piezolin_cli

    code = piezolin_cli.main(argv)
    return code, capsys.readouterr().err


def test_recover_then_report_works(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = good_record(tmp_path)
    with np.load(rec) as z:
        stats = json.loads(str(z["stats_json"]))
    assert (stats["rate_hz"], stats["ticks"], stats["missed_ticks"], stats["rows"]) == (2000.0, 400, 0, 400)
    code, err = cli(["report", str(rec), "--out", str(tmp_path / "rep"), "--frequency", "50"], capsys)
    assert code == 0, err
    result = json.loads((tmp_path / "rep" / "report.json").read_text())
    assert result["good"]["daemon"]["rate_hz"] == 2000.0
    assert result["good"]["gain"] == pytest.approx(1.6, rel=1e-14) and result["good"]["hysteresis_percent"] < 0.01


def damage(kind: str, good: Path, tmp_path: Path) -> Path:
    bad = tmp_path / f"{kind}.npz"
    data = good.read_bytes()
    if kind == "truncated":
        bad.write_bytes(data[: len(data) // 2])
    elif kind == "empty":
        bad.write_bytes(b"")
    elif kind == "bit-flipped":
        with np.load(good) as z:
            names = list(z.files)
        # a bit in the middle of the y_um array's data: the zip's CRC no longer matches
        at = data.index(b"y_um.npy") + 200 + 8 * 100 if "y_um" in names else len(data) // 2
        bad.write_bytes(data[:at] + bytes([data[at] ^ 0x10]) + data[at + 1:])
    elif kind == "zero-row":
        empty = {c: np.zeros(0, record.ROW_DTYPE[f]) for c, f in
                 zip(record.column_names("voltage"), ("index", "deadline_ns", "send_ns", "reference", "u_v", "code",
                                                      "y_um", "y_tick", "flags"))}
        record.write_npz(bad, empty, {"rate_hz": 2000.0}, {}, "voltage")
    return bad


@pytest.mark.parametrize("kind", ["truncated", "empty", "bit-flipped", "zero-row"])
def test_a_damaged_record_is_one_line_naming_the_file(kind: str, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    bad = damage(kind, good_record(tmp_path), tmp_path)
    # report exits 2 on bad input; identify exits 3, "no model written", so a service can tell them apart
    for argv, exit_code in ((["report", str(bad), "--out", str(tmp_path / "rep"), "--frequency", "50"], 2),
                            (["identify", str(bad), "--out", str(tmp_path / "p.toml")], 3)):
        code, err = cli(argv, capsys)
        assert code == exit_code, (argv, err)
        assert not (tmp_path / "p.toml").exists()
        assert err.count("\n") == 1 and str(bad) in err and "Traceback" not in err, err


@pytest.mark.parametrize("freq", ["inf", "nan", "0", "-1"])
def test_report_refuses_a_frequency_that_is_not_one(freq: str, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    code, err = cli(["report", str(good_record(tmp_path)), "--out", str(tmp_path / "rep"), "--frequency", freq],
                    capsys)
    assert code == 2 and err.count("\n") == 1 and f"--frequency must be a finite number of Hz > 0, got {float(freq)}" in err


def test_recovering_a_long_rows_file_keeps_memory_flat(tmp_path: Path) -> None:
    """1 M rows (64 MB, 100 s at 10 kHz) become the .npz in chunks: the process's peak
    resident memory grows by a few MB, not by the file's size."""
    import subprocess
    import sys

    rows_path = tmp_path / "long.npz.rows"
    meta = record.rows_metadata({"daemon": {"rate_hz": 10000}}, "compensated").encode()
    header_len = (24 + len(meta) + 63) // 64 * 64
    n = 1 << 20
    with open(rows_path, "wb") as f:
        f.write(record.ROWS_MAGIC + header_len.to_bytes(8, "little") + meta.ljust(header_len - 24, b"\0"))
        rows = np.zeros(n, record.ROW_DTYPE)
        rows["index"] = np.arange(n)
        rows["deadline_ns"] = rows["index"] * 100_000
        rows["y_tick"] = rows["index"].astype(np.int64) - 2
        f.write(rows.tobytes())
    del rows
    script = (
        "import resource, sys\n"
        "from piezolin import record\n"
        "before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
        "record.recover(sys.argv[1])\n"
        "print((resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024)\n"
    )
    r = subprocess.run([sys.executable, "-c", script, str(rows_path)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert float(r.stdout) < 24, f"peak RSS grew by {r.stdout.strip()} MB for a {n * 64 >> 20} MB rows file"
    with np.load(tmp_path / "long.npz") as z:
        assert z["index"].size == n and int(z["index"][-1]) == n - 1 and np.array_equal(z["y_tick"][:3], [-2, -1, 0])
        assert json.loads(str(z["stats_json"]))["rate_hz"] == pytest.approx(10_000.0)


def voltage_sine_run(tmp_path: Path, channel: str) -> Any:
    """0.6 s of a 40 V sine at 5 Hz in voltage mode against the in-process ideal plant (the
    node the test put in ``piezolin.profiles.piezolin``), recorded to ``tmp_path / "r.npz"``; the
    outcome, checked to have ended well."""
    from piezolin import config, daemon

    cfg = tmp_path / "c.toml"
    cfg.write_text(
        f'[bus]\ninterface = "piezolin-sim"\nchannel = "{channel}"\nideal = true\n\n'
        "[daemon]\nrate_hz = 1000\nstartup_timeout_s = 3.0\nheartbeat_timeout_s = 0.5\n\n"
        '[amplifier]\nu_min_v = -80.0\nu_max_v = 80.0\n\n[model]\nmode = "voltage"\n\n'
        '[reference]\nkind = "sine"\namp = 40.0\nfreq_hz = 5.0\n'
    )
    out = daemon.run(config.load(cfg), duration_s=0.6, record_path=str(tmp_path / "r.npz"))
    assert out.exit_code == 0, out.reason
    return out


def test_readings_whose_tick_or_value_cannot_be_trusted_are_flagged_counted_and_left_out(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """End to end: an amplifier that answers some setpoints with the sensor's out-of-range
    value (−2³¹ nm) and some with a sequence number never sent. The daemon records both
    flagged and counts them; the report leaves them out and says how many."""
    from piezolin import daemon, report, sim
    from piezolin.profiles.piezolin import frames as proto

    class Garbling(PlantNode):
        def handle(self, msg, now):  # type: ignore[no-untyped-def]
            out = super().handle(msg, now)
            for m in out:
                if m.arbitration_id == self.codec.displacement_id:
                    nm, seq = int.from_bytes(m.data[:4], "little", signed=True), int.from_bytes(m.data[4:], "little")
                    if seq % 40 == 10:
                        nm = -(2**31)
                    elif seq % 40 == 30:
                        seq = (seq + 30_000) % proto.SEQ_MODULUS  # a setpoint not sent yet
                    m.data = bytearray(nm.to_bytes(4, "little", signed=True) + seq.to_bytes(2, "little"))
            return out

    monkeypatch.setattr("piezolin.profiles.piezolin.PlantNode", Garbling)
    out = voltage_sine_run(tmp_path, "garbling")
    st = out.stats
    with np.load(tmp_path / "r.npz") as z:
        y_um, y_tick, flags = z["y_um"], z["y_tick"], z["flags"]
    # One answer in 40 of each kind garbled: 15 of each in 600 ticks if every tick was sent
    # (a loaded machine skips some; counted from the setpoints that went out).
    n_sent = int(np.count_nonzero((flags & record.SKIPPED) == 0))
    assert st["readings_out_of_range"] >= n_sent // 60 and st["readings_unknown_tick"] >= n_sent // 60, (n_sent, st)
    assert st["readings"] >= 2 * n_sent // 3 and n_sent >= 300, (n_sent, st)
    out_of_range = (flags & record.Y_OUT_OF_RANGE) != 0
    unknown = (flags & record.Y_UNKNOWN_TICK) != 0
    assert np.all(y_um[out_of_range] == -2147483.648) and not np.any(y_um[~out_of_range] < -100)
    assert np.all(y_tick[unknown] == -1)
    run = report.load_run(tmp_path / "r.npz")
    assert run.left_out["out_of_range"] == st["readings_out_of_range"]
    assert run.left_out["unknown_tick"] == st["readings_unknown_tick"]
    assert np.all(np.abs(run.y_um) < 100)  # none of them reached the metrics
    assert (f"readings: {st['readings']} usable for {st['ticks']} ticks served; left out of reports: "
            f"{st['readings_unknown_tick']} whose tick cannot be known, {st['readings_out_of_range']} out of range"
            ) in daemon.summary(out)


def test_readings_arriving_in_bursts_are_all_recorded(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """An amplifier (or a USB adapter) that hands over its readings five at a time: each tick
    then finds several waiting. The record keeps every one of them, each beside the tick it
    answers, instead of only the newest of each burst."""
    from piezolin import sim

    class Batching(PlantNode):
        def __init__(self, *args, **kwargs) -> None:  # type: ignore[no-untyped-def]
            super().__init__(*args, **kwargs)
            self.faults = Faults(batch=5)

    monkeypatch.setattr("piezolin.profiles.piezolin.PlantNode", Batching)
    out = voltage_sine_run(tmp_path, "batching")
    st = out.stats
    assert st["readings_unrecorded"] <= 5  # at most the last burst, still queued when the loop ended (counted)
    with np.load(tmp_path / "r.npz") as z:
        index, y_um, y_tick, flags = z["index"], z["y_um"], z["y_tick"], z["flags"]
    placed = readings.aligned_displacement(index, y_um, y_tick, interpolate=False, flags=flags)
    # Every reading taken is in the record; the ticks none answers are the skipped ones, and
    # the last few, whose readings were still held in the amplifier's batch.
    assert int(np.isfinite(placed).sum()) == st["readings"] - 1  # the first answers the voltage before the run
    assert st["readings"] >= st["ticks"] - 5 - 1
    sent = np.flatnonzero((flags & record.SKIPPED) == 0)
    assert np.isfinite(placed[sent[1:-6]]).all()


def test_a_backlog_of_readings_is_recorded_whole_before_the_run_ends(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """An amplifier process that stalled and then sent 150 readings at once: the daemon takes
    one per row, so the backlog lasts to the end of the run. The run rests at 0 V after its
    ramp until every reading has a row: each tick that followed the reference keeps its
    reading, and none is counted unrecorded."""
    class Stalling(PlantNode):
        def __init__(self, *args, **kwargs) -> None:  # type: ignore[no-untyped-def]
            super().__init__(*args, **kwargs)
            self.faults = Faults(stall_setpoints=(100, 250))

    monkeypatch.setattr("piezolin.profiles.piezolin.PlantNode", Stalling)
    st = voltage_sine_run(tmp_path, "stalling").stats
    assert st["readings_unrecorded"] == 0, st
    with np.load(tmp_path / "r.npz") as z:
        index, y_um, y_tick, flags = z["index"], z["y_um"], z["y_tick"], z["flags"]
    placed = readings.aligned_displacement(index, y_um, y_tick, interpolate=False, flags=flags)
    followed = np.flatnonzero(((flags & record.SKIPPED) == 0) & ((flags & record.RAMP) == 0))
    assert followed.size >= 300, followed.size
    assert np.isfinite(placed[followed[1:]]).all(), np.flatnonzero(~np.isfinite(placed[followed]))
