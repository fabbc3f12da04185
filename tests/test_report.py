"""`piezolin report` on a record read in chunks (`report.summarize`, `record.open_record`): the
same metrics as the full load (`report.load_run`, `report.metrics`), the figures from a view, and
the refusals of a damaged record or a window outside it."""

import dataclasses
import json
import math
import zipfile
from pathlib import Path

import numpy as np
import pytest

import piezolin as pl
from piezolin import readings, record, report, sim

RATE_HZ, FREQ_HZ = 1000.0, 5.0


def daemon_like_columns(n: int = 20_000, seed: int = 3) -> dict[str, np.ndarray]:
    """A record's columns as a loaded daemon makes them: a 5 Hz, 60 µm sine followed with a
    lag and a loop, sensor noise; the first rows before any reading, bursts of skipped ticks
    (their rows repeat the latest reading), flagged readings of both kinds, a second reading
    for some ticks, a backlog recorded 5000 rows after its ticks (values that replace the first
    ones), a reading of a tick 4500 rows ahead, and the safe ramp at the end."""
    rng = np.random.default_rng(seed)
    idx = np.arange(n, dtype=np.uint64)
    w = 2 * np.pi * FREQ_HZ * np.arange(n) / RATE_HZ
    yr = 60.0 * np.sin(w)
    y_true = 58.0 * np.sin(w - 0.2) + 3.0 * np.cos(w) + 0.02 * rng.standard_normal(n)
    flags = np.zeros(n, np.uint8)
    for start in range(700, n - 400, 613):
        flags[start:start + 1 + start % 3] = record.SKIPPED
    flags[-300:] |= record.RAMP
    y_tick = np.arange(n, dtype=np.int64) - 1
    y_um = np.r_[np.nan, y_true[:-1]]
    y_tick[:3], y_um[:3] = -1, np.nan
    for i in np.flatnonzero(flags & record.SKIPPED):  # no reading answers a skipped tick
        y_tick[i + 1], y_um[i + 1] = y_tick[i], y_um[i]
    for i in range(1, n):  # a skipped row carries the latest reading
        if flags[i] & record.SKIPPED:
            y_tick[i], y_um[i] = y_tick[i - 1], y_um[i - 1]
    for i in range(50, n, 97):
        y_um[i], flags[i] = -2147483.648, flags[i] | record.Y_OUT_OF_RANGE
    for i in range(60, n, 89):
        y_tick[i], flags[i] = -1, flags[i] | record.Y_UNKNOWN_TICK
    for i in range(1234, n - 500, 1777):  # a second reading of the tick before: it wins
        y_tick[i + 1], y_um[i + 1] = y_tick[i], y_um[i] + 0.3
    back = np.arange(12_000, 12_010)
    y_tick[back], y_um[back] = back - 5001, y_true[back - 5001] + 0.5
    y_tick[15_000], y_um[15_000] = 19_500, 1.0
    return {"index": idx, "deadline_ns": idx * 1_000_000, "send_ns": idx * 1_000_000 + 7_000, "yr_um": yr,
            "u_v": yr / 1.6, "code": np.zeros(n, np.int16), "y_um": y_um, "y_tick": y_tick, "flags": flags}


def write_record(path: Path, cols: dict[str, np.ndarray], stats: dict | None = None) -> Path:
    stats = {"rate_hz": RATE_HZ, "ticks": len(cols["index"]), "lateness_histogram": [[1000, 5], [2000, 1]]} \
        if stats is None else stats
    return Path(record.write_npz(path, cols, stats, {"reference": {"kind": "sine", "freq_hz": FREQ_HZ}},
                                 "compensated"))


@pytest.fixture(scope="module")
def daemon_record(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_record(tmp_path_factory.mktemp("rec") / "run.npz", daemon_like_columns())


def assert_same_metrics(got: report.Metrics, want: report.Metrics) -> None:
    g, w = dataclasses.asdict(got), dataclasses.asdict(want)
    assert {k: g[k] for k in ("max_error_tick", "readings")} == {k: w[k] for k in ("max_error_tick", "readings")}
    for k in ("hysteresis_percent", "phase_lag_deg", "gain", "rmse_um", "max_error_um"):
        assert g[k] == pytest.approx(w[k], rel=1e-9, abs=0), k
    assert got.hysteresis_percent == want.hysteresis_percent  # the same operations: the same number


@pytest.mark.parametrize("chunk_rows", [97, 4096, report.CHUNK_ROWS])
@pytest.mark.parametrize("near_rows", [readings.RecordReadings.NEAR_ROWS, 3])
def test_chunked_metrics_equal_the_full_load(daemon_record: Path, chunk_rows: int, near_rows: int,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    """Several chunks (97 rows: 206 of them), and readings looked for 3 rows from their tick
    only (almost every one then kept aside), give today's numbers."""
    monkeypatch.setattr(readings.RecordReadings, "NEAR_ROWS", near_rows)
    run = report.load_run(daemon_record)
    want = report.metrics(run, FREQ_HZ)
    assert want.readings > 10_000 and want.hysteresis_percent > 5.0 and want.phase_lag_deg > 5.0
    assert run.left_out["off_schedule"] > 0 and run.left_out["unknown_tick"] > 0 and run.left_out["out_of_range"] > 0
    got = report.summarize(daemon_record, chunk_rows=chunk_rows)
    assert_same_metrics(got.metrics, want)
    assert got.left_out == run.left_out and got.rate_hz == run.rate_hz and got.frequency_hz == FREQ_HZ
    s = report.steady(run, FREQ_HZ)
    assert got.steady_s == (run.t_s[s][0], (run.index[s][-1] + 1) / RATE_HZ)


def test_chunked_readings_are_placed_as_the_full_load_places_them(daemon_record: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    """`RecordReadings.placed` over every tick equals `aligned_displacement` with `usable`'s
    flags, the readings kept aside and those replacing an earlier one included."""
    monkeypatch.setattr(readings.RecordReadings, "NEAR_ROWS", 50)
    with record.open_record(daemon_record) as rec:
        cols = {c: rec.read(c) for c in ("y_um", "y_tick", "flags")}
        cols["index"] = rec.read("index").astype(np.int64)
        schedule = readings.Schedule.of_flags(0, rec.rows, ((a, c["flags"]) for a, c in rec.chunks(["flags"])))
        rr = readings.RecordReadings(schedule)
        for first, c in rec.chunks(["y_um", "y_tick", "flags"], chunk_rows=333):
            rr.scan(first, c["y_um"], c["y_tick"], c["flags"])
        got = np.concatenate([rr.placed(a, min(a + 1000, rec.rows), *_rows(rec, rr, a, min(a + 1000, rec.rows)))
                              for a in range(0, rec.rows, 1000)])
    trust = readings.usable(cols["index"], cols["flags"], cols["y_tick"])
    want = readings.aligned_displacement(cols["index"], cols["y_um"], cols["y_tick"], interpolate=False, flags=trust)
    assert np.array_equal(got, want, equal_nan=True)
    assert got[12_000 - 5001] == want[12_000 - 5001] and np.isfinite(got[12_000 - 5001])
    assert len(rr._far_readings()[0]) < 1000  # repeats of a reading are never kept aside


def _rows(rec: record.Record, rr: readings.RecordReadings, a: int, b: int) -> tuple:
    r0, r1 = rr.rows_for(a, b)
    return r0, rec.read("y_um", r0, r1), rec.read("y_tick", r0, r1), rec.read("flags", r0, r1)


@pytest.mark.parametrize("seed", range(4))
def test_schedule_judges_readings_as_off_schedule_does(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 5000
    index = np.arange(100, 100 + n)
    flags = np.where(rng.random(n) < 0.05, record.SKIPPED, 0).astype(np.uint8)
    y_tick = rng.integers(-5, n + 110, n)
    y_tick[::7] = np.arange(100, 100 + n)[::7] - 1  # some rows: the tick before theirs
    schedule = readings.Schedule.of_flags(100, n, [(0, flags[:1234]), (1234, flags[1234:])])
    want = readings.off_schedule(index, flags, y_tick)
    assert np.array_equal(schedule.off_schedule(y_tick), want) and want.any() and not want.all()
    # In parts, the ticks far from a part's are judged one by one: the same answers.
    for part in (37, 100, 1000):
        got = np.concatenate([schedule.off_schedule(y_tick[a:a + part]) for a in range(0, n, part)])
        assert np.array_equal(got, want), part


def test_a_reading_after_skipped_ticks_is_placed_at_the_end_of_the_hold() -> None:
    """Ticks 12, 13 and 16 skipped: the reading answering 11 was sampled when 14's setpoint
    arrived (the end of tick 13, 11's voltage held through 12 and 13), the one answering 15 at
    the end of 16; others at their own tick, those of no tick of the record unmoved."""
    index = np.arange(10, 18)
    flags = np.array([0, 0, 1, 1, 0, 0, 1, 0], np.uint8) * record.SKIPPED
    y_tick = np.array([-1, 9, 10, 11, 14, 15, 17, 40])
    assert readings.sampled_tick(index, flags, y_tick).tolist() == [-1, 9, 10, 13, 14, 16, 17, 40]
    # For identification, each reading at that tick (1 ms ticks); with the send times, the one
    # tick 14's setpoint sampled is left out: it left 0.6 ms later than the others' 0.1 ms.
    y_um = np.array([np.nan, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0])
    deadline = (index * 1_000_000).astype(np.uint64)
    send = deadline + np.array([100, 100, 0, 0, 700, 100, 0, 100], np.uint64) * 1000
    nan = math.nan
    assert readings.sampled_readings(index, y_um, y_tick, flags, 1e6).tolist() == pytest.approx(
        [2.0, nan, nan, 3.0, 4.0, nan, 5.0, 6.0], nan_ok=True)
    assert readings.sampled_readings(index, y_um, y_tick, flags, 1e6, deadline, send).tolist() == pytest.approx(
        [2.0, nan, nan, nan, 4.0, nan, 5.0, 6.0], nan_ok=True)
    # A module sampling after its own output: each reading stays at the tick it answers, and
    # that tick's setpoint is the one judged (tick 14 late: its own reading, 4.0, left out).
    assert readings.sampled_readings(index, y_um, y_tick, flags, 1e6, deadline, send, after_output=True).tolist() \
        == pytest.approx([2.0, 3.0, nan, nan, nan, 5.0, nan, 6.0], nan_ok=True)


def test_identification_keeps_the_readings_of_a_machine_that_skips_ticks(tmp_path: Path) -> None:
    """A loaded machine skips one tick in five: the record's voltage holds through them, and
    every reading sampled (one per tick sent) is the actuator's response at the end of the
    tick it is placed at, its lag included. The setpoint sent after a skipped run left late
    (0.8 of a period past the usual), so the reading its arrival sampled saw the actuator later
    than a tick's end: those are left out. The metrics' off-schedule rule keeps a third fewer."""
    rng = np.random.default_rng(5)
    n = 3000
    t = np.arange(n) / RATE_HZ
    u_ref = 40.0 * np.sin(2 * np.pi * 7.0 * t) + np.where(t % 0.5 < 0.25, 10.0, -10.0)
    sent = rng.random(n) >= 0.2
    sent[:3] = True
    late = sent & np.r_[False, ~sent[:-1]]  # the first sent after skipped ticks
    last = np.maximum.accumulate(np.where(sent, np.arange(n), 0))
    u = u_ref[last]  # a skipped tick holds the voltage of the last one sent
    plant = sim.Plant(**{**sim.IDEAL, "lag_tau_s": 2e-3})
    y_end = plant.run(u, RATE_HZ)  # the sensor at the end of each tick
    # Row m sent records the reading its setpoint's arrival sampled (the end of m − 1, or near
    # the end of m when m left late), tagged with the tick sent before m; skipped rows repeat
    # the latest reading.
    y_um = np.r_[np.nan, np.where(late[1:], y_end[1:], y_end[:-1])]
    y_tick = np.r_[-1, last[:-1]]
    for m in range(1, n):
        if not sent[m]:
            y_um[m], y_tick[m] = y_um[m - 1], y_tick[m - 1]
    idx = np.arange(n, dtype=np.uint64)
    send = idx * 1_000_000 + np.where(late, 7_000 + 800_000, 7_000).astype(np.uint64)
    cols = {"index": idx, "deadline_ns": idx * 1_000_000, "send_ns": np.where(sent, send, 0),
            "ur_v": u_ref, "u_v": u, "code": np.zeros(n, np.int16), "y_um": y_um, "y_tick": y_tick,
            "flags": np.where(sent, 0, record.SKIPPED).astype(np.uint8)}
    path = Path(record.write_npz(tmp_path / "r.npz", cols, {"rate_hz": RATE_HZ, "ticks": n},
                                 {"reference": {"kind": "file"}}, "voltage"))
    run = report.load_run(path)
    got_u, got_y = report.voltage_and_readings(run)
    assert np.array_equal(got_u, u[run.index])
    placed = np.isfinite(got_y)
    np.testing.assert_allclose(got_y[placed], y_end[run.index[placed]], rtol=0, atol=1e-12)
    on_time = sent & ~late
    # Each setpoint sent on time sampled one, placed a tick before its own.
    assert placed.sum() == on_time[run.index[0] + 1:run.index[-1] + 2].sum()
    assert run.measured.sum() < 0.7 * placed.sum()


def test_a_window_gives_the_metrics_of_its_steady_periods(daemon_record: Path) -> None:
    """--window 4.1:9.3 s: its 26 whole periods, computed as `metrics` computes them on
    the run cut one period before the window (its settling period) and at its end."""
    run = report.load_run(daemon_record)
    per = round(RATE_HZ / FREQ_HZ)
    lo, hi = int(4.1 * RATE_HZ) - per, int(9.3 * RATE_HZ)
    sel = (run.index >= lo) & (run.index < hi)
    part = run.part(sel)
    got = report.summarize(daemon_record, window_s=(4.1, 9.3), chunk_rows=500)
    assert_same_metrics(got.metrics, report.metrics(part, FREQ_HZ))
    assert got.steady_s == (4.1, 9.3) and not got.tracking.envelope
    assert got.tracking.t_s.size == 5200 and got.loop[0].size == got.metrics.readings


def test_report_of_a_long_span_draws_envelopes_and_the_last_periods(daemon_record: Path, tmp_path: Path,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(report, "DETAIL_TICKS", 1000)
    got = report.summarize(daemon_record, chunk_rows=3000)
    tr = got.tracking
    assert tr.envelope and tr.y_um.shape == (2, report.ENVELOPE_BINS) == tr.error_um.shape == tr.yr.shape
    assert np.all(tr.y_um[0] <= tr.y_um[1]) and np.nanmax(tr.error_um[1]) <= got.metrics.max_error_um
    assert np.nanmax(np.abs(tr.error_um)) == got.metrics.max_error_um
    # The loop: the last whole periods fitting in 1000 ticks (5 periods of 200), every reading.
    yr, y = got.loop
    assert 900 < yr.size <= 1000 and np.all(np.isfinite(y))
    result = report.report(daemon_record, tmp_path, vs=daemon_record, chunk_rows=3000)
    assert result["run"]["readings"] == got.metrics.readings
    for name in ("loops.png", "tracking.png", "lateness.png"):
        assert (tmp_path / name).stat().st_size > 1000


def test_open_record_reads_columns_on_demand(daemon_record: Path, tmp_path: Path) -> None:
    cols = daemon_like_columns()
    with pl.open_record(daemon_record) as rec:
        assert rec.rows == 20_000 and rec.columns == record.column_names("compensated")
        assert rec.mode == "compensated" and rec.reference_column == "yr_um" and rec.stats["rate_hz"] == RATE_HZ
        assert rec.config["reference"]["freq_hz"] == FREQ_HZ
        view = rec["y_um"]
        assert isinstance(view, np.memmap) and not view.flags.writeable
        for name in record.column_names("compensated"):
            assert np.array_equal(rec[name], cols[name], equal_nan=True), name
        assert np.array_equal(rec.read("y_tick", 19_990, 30_000), cols["y_tick"][19_990:])
        parts = list(rec.chunks(["index", "flags"], start=5, stop=1000, chunk_rows=400))
        assert [first for first, _ in parts] == [5, 405, 805]
        assert np.array_equal(np.concatenate([c["index"] for _, c in parts]), cols["index"][5:1000])
        with pytest.raises(KeyError, match="no column 'nope'"):
            rec.read("nope")
    # A record saved compressed (not by piezolin) reads the same.
    with np.load(daemon_record) as z:
        np.savez_compressed(tmp_path / "c.npz", **{k: z[k] for k in z.files})
    with pl.open_record(tmp_path / "c.npz") as rec:
        assert np.array_equal(rec["y_um"], cols["y_um"], equal_nan=True)
        assert np.array_equal(rec.read("index", 7, 9), [7, 8])
    assert_same_metrics(report.summarize(tmp_path / "c.npz", chunk_rows=999).metrics,
                        report.summarize(daemon_record).metrics)


def cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    from piezolin import cli as piezolin_cli

    code = piezolin_cli.main(argv)
    return code, capsys.readouterr().err


def test_a_truncated_record_says_how_many_rows_are_readable(daemon_record: Path, tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    data = daemon_record.read_bytes()
    with zipfile.ZipFile(daemon_record) as zf:
        y_um = zf.getinfo("y_um.npy")
    cases = {
        # cut inside y_um: the columns before it whole, y_um in part, the rest missing
        "inside.npz": (y_um.header_offset + 200 + 8 * 1500, "0 of 20000 rows readable in every column",
                       "cut: y_um (15"),
        # only the zip's directory at the end is missing
        "directory.npz": (len(data) - 60, "20000 of 20000 rows readable in every column", "missing: none"),
    }
    for name, (size, rows, detail) in cases.items():
        bad = tmp_path / name
        bad.write_bytes(data[:size])
        code, err = cli(["report", str(bad), "--out", str(tmp_path / "rep")], capsys)
        assert code == 2 and err.count("\n") == 1, err
        assert f"{bad}: truncated record" in err and rows in err and detail in err, err


def test_damaged_records_are_one_line_naming_what_is_wrong(daemon_record: Path, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    cols = daemon_like_columns()
    index = cols["index"].copy()
    index[7000:] += 1
    gap = write_record(tmp_path / "gap.npz", {**cols, "index": index})
    data = bytearray(daemon_record.read_bytes())
    with zipfile.ZipFile(daemon_record) as zf:
        at = zf.getinfo("y_tick.npy").header_offset + 300
    data[at] ^= 0x04
    flipped = tmp_path / "flipped.npz"
    flipped.write_bytes(bytes(data))
    short = tmp_path / "short.npz"
    with np.load(daemon_record) as z:
        np.savez(short, **{k: z[k][:-5] if k == "y_um" else z[k] for k in z.files})
    for bad, says in ((gap, "damaged record (tick indices not consecutive at row 7000 of 20000); the 7000 rows "
                            "before it are readable"),
                      (flipped, "damaged record: column y_tick (20000 rows) fails its CRC-32 check"),
                      (short, "columns of different lengths"),
                      (tmp_path / "none.npz", "No such file")):
        code, err = cli(["report", str(bad), "--out", str(tmp_path / "rep")], capsys)
        assert code == 2 and err.count("\n") == 1 and str(bad) in err and says in err, err


@pytest.mark.parametrize("window, says", [
    ("25:30", "the window 25:30 s is outside the record, which spans 0:20 s"),
    ("-1:3", "the window -1:3 s is outside the record, which spans 0:20 s"),
    ("19.6:20", "the window 19.6:20 s holds no whole steady period of 5 Hz (the run's steady ticks span 0.202:19.7 s)"),
    ("3:2", "the window must be START:END in s with START < END, got 3:2"),
    ("3", "--window must be START:END in s, got '3'"),
])
def test_a_window_outside_the_record_is_refused_naming_the_range(daemon_record: Path, tmp_path: Path, window: str,
                                                                 says: str, capsys: pytest.CaptureFixture[str]) -> None:
    code, err = cli(["report", str(daemon_record), "--out", str(tmp_path / "rep"), f"--window={window}"], capsys)
    assert code == 2 and err.count("\n") == 1 and says in err, err


def test_report_command_with_a_window(daemon_record: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, err = cli(["report", str(daemon_record), "--out", str(tmp_path), "--window", "4.1:9.3"], capsys)
    assert code == 0, err
    result = json.loads((tmp_path / "report.json").read_text())
    assert result["window_s"] == [4.1, 9.3] and result["run"]["steady_s"] == [4.1, 9.3]
    assert math.isfinite(result["run"]["hysteresis_percent"]) and result["run"]["daemon"]["readings_left_out"]
