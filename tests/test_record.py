"""The rows file the daemon streams during a run, and the .npz it becomes."""

import json
from pathlib import Path

import numpy as np
import pytest

from piezolin import record
from piezolin._native import Finished, LoopConfig, Mode, RtLoop


def voltage_loop(rate_hz: float = 2000.0) -> LoopConfig:
    return LoopConfig(rate_hz=rate_hz, mode=Mode.VOLTAGE, reference={"kind": "sine", "amp": 10.0, "freq_hz": 50.0},
                      model=None, u_min_v=-80.0, u_max_v=80.0, slew_v_per_s=float("inf"), dac_full_scale_v=10.0,
                      amp_gain=10.0, ramp_v_per_s=400.0, spin_us=0.0)


def short_run(rows_path: Path, ticks: int) -> Finished:
    rt = RtLoop(config=voltage_loop(), rows_path=rows_path,
                rows_metadata=record.rows_metadata({"daemon": {}}, "voltage"))
    for i in range(ticks):
        rt.tick(float(i), i - 1)
    return rt.finish(True)


def test_rows_file_round_trip(tmp_path: Path) -> None:
    rows_path = tmp_path / "r.npz.rows"
    done = short_run(rows_path, 300)
    cols, meta = record.read_rows(rows_path)
    assert done.rows == cols["index"].size >= 300 and done.lost == 0 and done.error is None
    assert np.all(np.diff(cols["index"]) == 1) and meta == {"config": {"daemon": {}}, "mode": "voltage"}
    served = (cols["flags"] & record.SKIPPED) == 0
    t = cols["index"][served] / 2000.0
    assert np.allclose(cols["u_v"][served], 10.0 * np.sin(2 * np.pi * 50.0 * t), atol=0.01)
    assert np.all(cols["send_ns"][served] >= cols["deadline_ns"][served])
    out = record.write_npz(tmp_path / "r.npz", cols, {"rows": done.rows}, {"daemon": {}}, "voltage")
    with np.load(out) as z:
        assert set(record.column_names("voltage")) <= set(z.files) and "ur_v" in z.files and "yr_um" not in z.files
        assert np.array_equal(z["u_v"], cols["u_v"]) and json.loads(str(z["stats_json"]))["rows"] == done.rows
        assert np.array_equal(z["ur_v"], cols["ur_v"])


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
    assert m.hysteresis_percent < 1e-6 and m.max_error_um < 1e-9  # measured points only: exact
    assert abs(m.gain - 1.0) < 1e-3 and abs(m.phase_lag_deg) < 0.1
