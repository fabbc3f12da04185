"""`piezolin run`: configuration checks, the end-to-end run against the plant as separate
processes, and every safety path."""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest

import piezolin as pl
from piezolin import _toml as tomllib
from piezolin import config, daemon, record, sim
from piezolin.profiles.piezolin import frames as proto
from piezolin.cia301 import nmt
from piezolin import readings
from piezolin.profiles.piezolin.link import SentTicks

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def write_cfg(path: Path, *, port: int = 0, bus: str | None = None, rate: float = 1000, mode: str = "compensated",
              reference: str = 'kind = "sine"\namp = 60.0\nfreq_hz = 1.0', extra: str = "") -> Path:
    bus = bus or f'interface = "socketcand"\nchannel = "can0"\nhost = "127.0.0.1"\nport = {port}\ntcp_tune = true'
    path.write_text(
        f"[bus]\n{bus}\n\n[daemon]\nrate_hz = {rate}\nstartup_timeout_s = 3.0\nheartbeat_timeout_s = 1.0\n\n"
        f"[amplifier]\nu_min_v = -80.0\nu_max_v = 80.0\n\n"
        f'[model]\nmode = "{mode}"\ndp = 1.6\na = 0.9\nb = 0.008\ngamma = 0.008\n\n[reference]\n{reference}\n{extra}'
    )
    return path


@pytest.fixture
def plant():  # type: ignore[no-untyped-def]
    procs: list[sim.PlantProcess] = []

    def start(*args: str) -> sim.PlantProcess:
        p = sim.PlantProcess(*args, max_seconds=120)
        procs.append(p)
        return p

    yield start
    for p in procs:
        p.stop()


def run_cli(cfg: Path, *args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "piezolin", "run", str(cfg), "--quiet", *args],
                          capture_output=True, text=True, timeout=timeout)


def start_run(cfg: Path, rec_path: Path) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "piezolin", "run", str(cfg), "--quiet", "--record", str(rec_path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_ready(proc: subprocess.Popen[str]) -> list[str]:
    """Reads the daemon's stderr up to its ready line (operational, stop signals handled); the
    lines before it. Fails with what it printed if it exits first."""
    assert proc.stderr is not None
    before: list[str] = []
    while True:
        line = proc.stderr.readline()
        if not line:
            out, err = proc.communicate(timeout=30)
            raise AssertionError(f"the daemon exited ({proc.returncode}) before it was ready:\n"
                                 f"{''.join(before)}{err}{out}")
        if line.rstrip("\n") == daemon.READY_LINE:
            return before
        before.append(line)


def wait_rows(proc: subprocess.Popen[str], rows_path: Path, n: int) -> None:
    """Waits until the running daemon has streamed ``n`` rows to its rows file (its own
    progress, not a guess at how long that takes); a bound no loaded machine reaches."""
    end = time.monotonic() + 60.0
    while not (rows_path.exists() and rows_path.stat().st_size >= 4096 + n * 64):
        assert proc.poll() is None, f"the daemon exited ({proc.returncode}) before {n} rows"
        assert time.monotonic() < end, f"fewer than {n} rows after 60 s"
        time.sleep(0.01)


def start_run_ready(cfg: Path, rec_path: Path, rows: int = 500) -> subprocess.Popen[str]:
    """``piezolin run`` once operational and ``rows`` ticks into the run."""
    proc = start_run(cfg, rec_path)
    try:
        wait_ready(proc)
        wait_rows(proc, record.rows_path_for(str(rec_path)), rows)
    except BaseException:
        proc.kill()
        proc.communicate(timeout=30)
        raise
    return proc


def load(path: Path) -> dict:
    with np.load(path, allow_pickle=False) as z:
        d = {k: z[k] for k in z.files}
    d["stats"] = json.loads(str(d["stats_json"]))
    return d


def assert_ended_on_the_ramp(rec: dict) -> None:
    """The record ends on the safe ramp at 0 V: every row from the ramp's first on is a ramp
    row (or a skipped tick). The ramp may be a single tick when the voltage was near 0 V."""
    ramp = np.flatnonzero(rec["flags"] & record.RAMP)
    assert ramp.size and ramp[-1] == rec["index"].size - 1 and rec["u_v"][-1] == 0.0, rec["flags"][-10:]
    assert np.all(rec["flags"][ramp[0]:] & (record.RAMP | record.SKIPPED)), rec["flags"][ramp[0]:]


def tracking_hysteresis(rec: dict) -> float:
    y = readings.aligned_displacement(rec["index"], rec["y_um"], rec["y_tick"], interpolate=False)
    ok = (rec["flags"] == 0) & np.isfinite(y)
    idx = np.flatnonzero(ok)
    idx = idx[(idx > len(ok) // 3) & (idx < len(ok) - 2)]
    return pl.hysteresis_percent(rec["yr_um"][idx], y[idx])


def assert_complete(rec: dict) -> None:
    idx = rec["index"]
    assert idx[0] == 0 and np.all(np.diff(idx) == 1), "every tick has a row"
    assert rec["stats"]["rows"] == idx.size
    assert rec["stats"]["ring_overflow"] == 0
    skipped = (rec["flags"] & 8) != 0
    assert skipped.sum() == rec["stats"]["missed_ticks"] + (1 if skipped[-1] and rec["stats"]["exit_code"] == 4 else 0)


def test_readings_answer_the_setpoint_sent_before_even_across_skipped_ticks() -> None:
    sent = SentTicks()
    for i in [0, 1, 2, 6, 7, 300, 301]:  # 3..5 and 8..299 skipped
        sent.sent(i)
    assert sent.answered(0) == -1  # the first reading: the voltage before any setpoint
    assert sent.answered(2) == 1
    assert sent.answered(6) == 2  # not 5: nothing was sent for 3..5
    assert sent.answered(7) == 6
    assert sent.answered(300) == 7
    assert sent.answered(301) == 300


def test_end_to_end_compensated_beats_uncompensated(tmp_path: Path, plant) -> None:  # type: ignore[no-untyped-def]
    p = plant("--ideal")
    results = {}
    for mode in ("compensated", "uncompensated"):
        cfg = write_cfg(tmp_path / f"{mode}.toml", port=p.port, mode=mode)
        rec_path = tmp_path / f"{mode}.npz"
        r = run_cli(cfg, "--duration", "3", "--record", str(rec_path))
        assert r.returncode == 0, r.stderr + r.stdout
        assert "duration reached" in r.stdout
        rec = load(rec_path)
        assert_complete(rec)
        assert np.all(np.abs(rec["u_v"]) <= 80.0)
        assert_ended_on_the_ramp(rec)  # as short as one tick: the sine is back near 0 V after 3 s
        results[mode] = tracking_hysteresis(rec)
    # On the ideal plant with its true model, what is left is the DAC's and the sensor's
    # quantization: measured 0.0067-0.0075 % (three runs, 2026-12-14), 0.0067 % in three runs
    # with one core kept busy (2026-12-18); uncompensated 33.5 %. The bound is 3x that.
    assert results["uncompensated"] > 20, results
    assert results["compensated"] < 0.02, results


def test_sigterm_ramps_down_and_keeps_the_record(tmp_path: Path, plant) -> None:  # type: ignore[no-untyped-def]
    p = plant()
    cfg = write_cfg(tmp_path / "c.toml", port=p.port)
    rec_path = tmp_path / "r.npz"
    proc = start_run_ready(cfg, rec_path)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert "signal SIGTERM" in out
    rec = load(rec_path)
    assert_complete(rec)
    ramp = (rec["flags"] & record.RAMP) != 0
    assert rec["index"].size >= 500 and ramp[-1] and np.abs(rec["u_v"][~ramp]).max() > 10.0  # moving, then ramped
    assert rec["u_v"][-1] == 0.0


def test_killed_daemon_leaves_its_rows_and_recover_makes_the_record(tmp_path: Path, plant) -> None:  # type: ignore[no-untyped-def]
    p = plant()
    cfg = write_cfg(tmp_path / "c.toml", port=p.port)
    rec_path = tmp_path / "r.npz"
    rows_path = tmp_path / "r.npz.rows"
    # Rows reach the disk while the run goes on: 1500 of them before the kill.
    proc = start_run_ready(cfg, rec_path, rows=1500)
    try:
        proc.kill()  # SIGKILL: no handler, no ramp, no record written by the daemon
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not rec_path.exists()
    n_on_disk = record.read_rows(rows_path)[0]["index"].size
    assert n_on_disk > 1000
    r = subprocess.run([sys.executable, "-m", "piezolin", "recover", str(rows_path)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    rec = load(rec_path)
    idx = rec["index"]
    assert idx.size == n_on_disk and idx[0] == 0 and np.all(np.diff(idx) == 1)
    assert "recovered" in rec["stats"]["reason"] and str(rec["mode"]) == "compensated"
    assert json.loads(str(rec["config_json"]))["daemon"]["rate_hz"] == 1000
    assert np.all(np.abs(rec["u_v"]) <= 80.0) and np.isfinite(rec["y_um"][-100:]).all()


def run_with_file_size_limit(cfg: Path, rec_path: Path, limit: int, *, room_check: bool = True
                             ) -> subprocess.CompletedProcess[str]:
    """``piezolin run`` for up to 30 s under a file size limit (``RLIMIT_FSIZE``, a full disk as
    the daemon's process sees it); ``room_check = False``: without the daemon's look at the room
    left, so that a write fails."""
    import resource

    prelude = "" if room_check else "from piezolin import record; record.room_bytes = lambda _p: float('inf'); "
    return subprocess.run(
        [sys.executable, "-c", f"import sys; {prelude}from piezolin import cli; sys.exit(cli.main(sys.argv[1:]))",
         "run", str(cfg), "--quiet", "--duration", "30", "--record", str(rec_path)],
        capture_output=True, text=True, timeout=60,
        preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit)),
    )


def test_record_running_out_of_room_stops_while_the_ramp_still_fits(tmp_path: Path, plant) -> None:  # type: ignore[no-untyped-def]
    limit = 512 * 1024
    p = plant()
    cfg = write_cfg(tmp_path / "c.toml", port=p.port)
    rec_path, rows_path = tmp_path / "r.npz", tmp_path / "r.npz.rows"
    r = run_with_file_size_limit(cfg, rec_path, limit)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "the record is running out of room: " in r.stderr and "File too large" not in r.stderr
    if not rec_path.exists():  # under load the statistics make the .npz larger than the rows
        assert f"piezolin recover {rows_path}" in r.stderr
        rec_path = Path(record.recover(rows_path))
    rec = load(rec_path)
    assert_complete(rec)
    assert_ended_on_the_ramp(rec)  # every row, the ramp's too: stopped while they fitted
    assert rec["stats"]["rows_lost"] == 0 and 2000 < rec["index"].size < 30_000
    p.stop()
    assert "session ended: NMT state 0x04, last setpoint code 0," in p.proc.stdout.read()


def test_record_that_cannot_grow_stops_the_run_safely_and_keeps_every_row_written(tmp_path: Path, plant) -> None:  # type: ignore[no-untyped-def]
    # The write itself fails (the room left not looked at, as on a file system that does not
    # say): the rows from then on are lost, the ramp's too; the plant is brought down all the same.
    limit = 256 * 1024
    p = plant()
    cfg = write_cfg(tmp_path / "c.toml", port=p.port)
    rec_path, rows_path = tmp_path / "r.npz", tmp_path / "r.npz.rows"
    r = run_with_file_size_limit(cfg, rec_path, limit, room_check=False)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "the record stopped" in r.stderr and "record write failed: File too large" in r.stderr
    if rec_path.exists():  # the .npz fitted under the limit: the rows file is gone
        rec = load(rec_path)
        assert rec["stats"]["rows_lost"] > 0 and rec["stats"]["exit_code"] == 1
        assert not rows_path.exists()
    else:
        # It did not: under load the statistics (the lateness histogram) make the .npz larger
        # than the rows. Every row is still in the rows file, and recover makes the record.
        assert f"piezolin recover {rows_path}" in r.stderr
        rec = load(Path(record.recover(rows_path)))
    n = rec["index"].size
    assert n > 2000 and np.array_equal(rec["index"], np.arange(n))
    assert rec["stats"]["rows"] == n
    assert n < 30_000  # stopped long before the duration
    p.stop()
    assert "session ended: NMT state 0x04, last setpoint code 0," in p.proc.stdout.read()


def test_npz_that_cannot_be_written_keeps_the_rows_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def full_disk(*_args: object, **_kw: object) -> str:
        raise OSError(28, "No space left on device")

    real = record.rows_to_npz
    monkeypatch.setattr(record, "rows_to_npz", full_disk)
    out = run_in_process(tmp_path, "vfull")
    assert out.exit_code == 1 and "No space left on device" in out.reason
    rows_path = tmp_path / "r.npz.rows"
    assert f"piezolin recover {rows_path}" in out.reason and not (tmp_path / "r.npz").exists()
    monkeypatch.setattr(record, "rows_to_npz", real)
    rec = load(Path(record.recover(rows_path)))
    assert rec["index"].size == out.stats["rows"] and np.all(np.diff(rec["index"]) == 1)


def test_unwritable_record_is_refused_before_anything_is_sent(tmp_path: Path, plant) -> None:  # type: ignore[no-untyped-def]
    p = plant()
    cfg = write_cfg(tmp_path / "c.toml", port=p.port)
    r = run_cli(cfg, "--duration", "1", "--record", str(tmp_path / "no-such-dir" / "r.npz"), timeout=30)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "cannot write the record" in r.stdout + r.stderr and "no-such-dir" in r.stdout + r.stderr


@pytest.mark.parametrize(
    ("fault", "reason"),
    [(("--heartbeat-stop-s", "1.0"), "heartbeat lost"), (("--emcy-at-s", "1.0"), "EMCY 0xFF00")],
)
def test_amplifier_faults_stop_safely(tmp_path: Path, plant, fault: tuple[str, str], reason: str) -> None:  # type: ignore[no-untyped-def]
    p = plant(*fault)
    cfg = write_cfg(tmp_path / "c.toml", port=p.port)
    rec_path = tmp_path / "r.npz"
    r = run_cli(cfg, "--duration", "10", "--record", str(rec_path))
    assert r.returncode == 1, r.stdout + r.stderr
    assert reason in r.stderr
    rec = load(rec_path)
    assert_complete(rec)
    assert rec["u_v"][-1] == 0.0
    assert rec["stats"]["reason"].startswith(reason.split()[0])
    assert rec["index"].size < 5000  # stopped long before the duration


def test_bus_loss_stops_sending_and_reports(tmp_path: Path, plant) -> None:  # type: ignore[no-untyped-def]
    p = plant()
    cfg = write_cfg(tmp_path / "c.toml", port=p.port)
    rec_path = tmp_path / "r.npz"
    proc = start_run_ready(cfg, rec_path)
    p.proc.kill()
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 4, out + err
    assert "bus" in err and "failed" in err
    rec = load(rec_path)
    assert rec["index"][0] == 0 and np.all(np.diff(rec["index"]) == 1)
    # Sending stopped at the first failed send: that tick, the record's last, is recorded as
    # not sent; every tick before it was sent.
    assert rec["flags"][-1] & record.SKIPPED and rec["send_ns"][-1] == 0
    assert np.all(rec["send_ns"][:-1][(rec["flags"][:-1] & record.SKIPPED) == 0] > 0)
    assert rec["stats"]["exit_code"] == 4 and "failed" in rec["stats"]["reason"]


def test_rt_request_reports_what_the_system_granted(tmp_path: Path, plant) -> None:  # type: ignore[no-untyped-def]
    p = plant()
    cfg = write_cfg(tmp_path / "c.toml", port=p.port)
    r = run_cli(cfg, "--duration", "0.5", "--rt", "--cpu", "0")
    assert r.returncode == 0, r.stderr
    # The same three requests from a fresh process of the same user say what the system grants.
    probe = subprocess.run([sys.executable, "-c", RT_PROBE], capture_output=True, text=True, timeout=30)
    assert probe.returncode == 0, probe.stderr
    granted = dict(line.split("=") for line in probe.stdout.split())
    for what, key in (("SCHED_FIFO priority 80:", "fifo"), ("mlockall:", "mlockall"), ("CPU affinity 0:", "cpu")):
        (line,) = [ln for ln in r.stderr.splitlines() if what in ln]
        verdict = line.split(what, 1)[1].split()[0]
        assert verdict == ("granted" if granted[key] == "1" else "refused"), (line, granted)


def test_cpu_pins_the_loop_and_the_plant_without_real_time(tmp_path: Path, plant) -> None:  # type: ignore[no-untyped-def]
    # The 10 kHz recipe on a 2-core machine: the plant process on one CPU, the daemon's loop on
    # another, neither asking for SCHED_FIFO.
    cpus = sorted(os.sched_getaffinity(0))
    daemon_cpu, plant_cpu = cpus[0], cpus[-1]
    p = plant("--cpu", str(plant_cpu))
    assert os.sched_getaffinity(p.proc.pid) == {plant_cpu}
    cfg = write_cfg(tmp_path / "c.toml", port=p.port)
    cfg.write_text(cfg.read_text().replace("rate_hz = 1000\n", f"rate_hz = 1000\ncpu = {daemon_cpu}\n"))
    proc = start_run(cfg, tmp_path / "r.npz")
    try:
        before = wait_ready(proc)
        # The loop runs on the main thread, whose id is the process's (numpy's idle BLAS worker,
        # started at import, keeps its CPUs).
        assert os.sched_getaffinity(proc.pid) == {daemon_cpu}
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert f"piezolin run: CPU affinity {daemon_cpu}: granted\n" in before, before
    assert "SCHED_FIFO" not in "".join(before) + err


def test_cpu_pins_an_in_process_run_for_the_run_only(tmp_path: Path) -> None:
    # `piezolin calibrate` and the demos run the daemon in their own process: the identification
    # after it, and a library caller's code, get every CPU back.
    before = os.sched_getaffinity(0)
    cpu = max(before)
    cfg = write_cfg(tmp_path / "c.toml", bus='interface = "piezolin-sim"\nchannel = "pin-once"\nideal = true')
    cfg.write_text(cfg.read_text().replace("rate_hz = 1000\n", f"rate_hz = 1000\ncpu = {cpu}\n"))
    during: list[set[int]] = []
    out = daemon.run(config.load(cfg), duration_s=1.0, progress=lambda _: during.append(os.sched_getaffinity(0)))
    assert out.exit_code == 0, out.reason
    assert during and all(d == {cpu} for d in during), during
    assert os.sched_getaffinity(0) == before


def test_plant_cpu_it_may_not_run_on_is_refused() -> None:
    r = subprocess.run([sys.executable, "-m", "piezolin", "plant", "--port", "0", "--cpu", "99999",
                        "--max-seconds", "5"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "piezolin plant: error: --cpu 99999: not a CPU this process may run on (allowed: " \
        in r.stderr, r.stderr
    assert "listening" not in r.stdout


#: Asks for what ``--rt --cpu 0`` asks for and prints whether each was granted.
RT_PROBE = """
import ctypes, os
def ok(f):
    try:
        return int(f() in (None, 0))
    except OSError:
        return 0
libc = ctypes.CDLL(None, use_errno=True)
print("fifo=%d" % ok(lambda: os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(80))))
print("mlockall=%d" % ok(lambda: libc.mlockall(3)))
print("cpu=%d" % ok(lambda: os.sched_setaffinity(0, {0})))
"""


def test_no_heartbeat_at_start_sends_no_setpoint(tmp_path: Path) -> None:
    log_path = tmp_path / "run.blf"
    cfg = write_cfg(tmp_path / "c.toml", bus='interface = "virtual"\nchannel = "nobody-home"',
                    extra=f'\n[record]\ncan_log = "{log_path}"\n')
    text = cfg.read_text().replace("startup_timeout_s = 3.0", "startup_timeout_s = 0.3")
    cfg.write_text(text)
    r = run_cli(cfg, "--duration", "1", "--record", str(tmp_path / "r.npz"))
    assert r.returncode == 3
    assert "no operational heartbeat from node 0x10 within 0.3 s" in r.stderr
    assert not (tmp_path / "r.npz").exists() and not (tmp_path / "r.npz.rows").exists()
    # On the bus: NMT start (the question), NMT stop (the answer to silence), nothing else.
    codec = proto.Codec()
    frames = [codec.decode(m) for m in can.LogReader(log_path)]
    assert frames == [proto.Nmt(nmt.START, 0x10), proto.Nmt(nmt.STOP, 0x10)]


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (("rate_hz = 1000", "rate_hz = 0"), "[daemon] rate_hz = 0: must be a number in (0, 100000]"),
        (("rate_hz = 1000", "rate_hz = 5000"), "5000 Hz needs 105 % of the 1000000 bit/s bus"),
        (("u_max_v = 80.0", "u_max_v = 150.0"), "[amplifier] u_max_v = 150.0: must be within the DAC span"),
        (("[amplifier]", "[amplifier]\nvolts = 3"), "[amplifier] unknown key 'volts'"),
        (("[reference]", "[extras]\n[reference]"), "unknown section(s) [extras]"),
        (('mode = "compensated"', 'mode = "open"'), "[model] mode = 'open': must be compensated"),
        (("dp = 1.6", "dp = 0.5"), "[model] model is not invertible"),
        (('kind = "sine"', 'kind = "square"'), "[reference] kind = 'square'"),
        (("amp = 60.0\n", ""), "[reference] kind = 'sine' needs amp"),
    ],
)
def test_bad_config_is_refused_naming_the_key(tmp_path: Path, edit: tuple[str, str], message: str) -> None:
    cfg = write_cfg(tmp_path / "c.toml", port=1)
    cfg.write_text(cfg.read_text().replace(*edit, 1))
    r = run_cli(cfg, timeout=30)
    assert r.returncode == 2, r.stderr
    assert message in r.stderr


def test_examples_parse() -> None:
    for name in ("sim.toml", "can0.toml"):
        cfg = config.load(EXAMPLES / name)
        assert cfg.daemon["rate_hz"] == 1000 and cfg.model_mode == "compensated"
    assert config.load(EXAMPLES / "can0.toml").bus == {"interface": "socketcan", "channel": "can0", "bitrate": 1000000}
    # The 10 kHz example fits its declared bus; at classic CAN's 1 Mbit/s it would not.
    fast = config.load(EXAMPLES / "sim10k.toml")
    assert fast.daemon["rate_hz"] == 10_000 and fast.bus_load == pytest.approx(0.42)
    text = (EXAMPLES / "sim10k.toml").read_text().replace("bitrate = 5000000", "bitrate = 1000000")
    with pytest.raises(config.ConfigError, match=r"\[bus\] bitrate = 2625000 or more would carry 10000 Hz"):
        config.parse(tomllib.loads(text), base=EXAMPLES)


def run_in_process(tmp_path: Path, channel: str, rate: float = 1000,
                   reference: str = 'kind = "sine"\namp = 60.0\nfreq_hz = 1.0', duration: float = 0.5,
                   extra: str = "") -> daemon.Outcome:
    """The daemon against the ideal plant in its process (the ``piezolin-sim`` interface),
    recording to ``tmp_path/r.npz``."""
    # The simulated bus has no bit timing; 5 Mbit/s lets 10 kHz pass the bus-load check.
    cfg_path = write_cfg(tmp_path / "c.toml", bus=f'interface = "piezolin-sim"\nchannel = "{channel}"\nideal = true\n'
                         'bitrate = 5000000',
                         rate=rate, reference=reference, extra=extra)
    return daemon.run(config.load(cfg_path), duration_s=duration, record_path=str(tmp_path / "r.npz"))


def in_process(tmp_path: Path, channel: str, rate: float, reference: str, duration: float,
               extra: str = "") -> tuple[daemon.Outcome, dict]:
    out = run_in_process(tmp_path, channel, rate, reference, duration, extra)
    return out, load(tmp_path / "r.npz")


def test_in_process_plant_10khz_keeps_every_row(tmp_path: Path) -> None:
    out, rec = in_process(tmp_path, "v10k", 10_000, 'kind = "sine"\namp = 40.0\nfreq_hz = 5.0', 2.0)
    assert out.exit_code == 0, out.reason
    assert_complete(rec)
    # Every deadline from tick 0 (10 ms after the loop is made) to the 2 s stop has its row,
    # served or skipped; the safe ramp adds rows after it.
    assert rec["index"].size >= (2.0 - 0.01) * 10_000


def test_can_log_holds_every_frame_of_the_run(tmp_path: Path) -> None:
    log_path = tmp_path / "run.blf"
    out, rec = in_process(tmp_path, "vlog", 1000, 'kind = "sine"\namp = 40.0\nfreq_hz = 5.0', 1.0,
                          extra=f'\n[record]\ncan_log = "{log_path}"\n')
    assert out.exit_code == 0, out.reason
    codec = proto.Codec()
    kinds: dict[str, int] = {}
    setpoint_seqs = []
    for m in can.LogReader(log_path):
        f = codec.decode(m)
        kinds[type(f).__name__] = kinds.get(type(f).__name__, 0) + 1
        if isinstance(f, proto.Setpoint):
            setpoint_seqs.append(f.seq)
    sent = int(np.count_nonzero((rec["flags"] & record.SKIPPED) == 0))
    assert kinds["Nmt"] == 2  # start and stop
    assert kinds["Setpoint"] == sent
    assert setpoint_seqs == [int(i) % proto.SEQ_MODULUS for i in rec["index"][(rec["flags"] & record.SKIPPED) == 0]]
    assert kinds["Displacement"] >= sent - 5 and kinds["Heartbeat"] >= 5


def test_bad_can_log_is_refused_naming_it(tmp_path: Path) -> None:
    out = run_in_process(tmp_path, "vlogbad", extra='\n[record]\ncan_log = "run.weird"\n')
    assert out.exit_code == 2 and "can_log = 'run.weird'" in out.reason and ".weird" in out.reason
    assert not (tmp_path / "r.npz.rows").exists()


def test_bad_reference_samples_are_held_and_counted(tmp_path: Path) -> None:
    ref = np.linspace(0, 40, 400)
    groups = [(100, 105), (200, 205), (300, 305)]  # three, so a stall cannot skip them all
    for a, b in groups:
        ref[a:b] = np.nan
    np.save(tmp_path / "ref.npy", ref)
    out, rec = in_process(tmp_path, "vbad", 1000, 'kind = "file"\npath = "ref.npy"', 5.0)
    assert out.exit_code == 0 and out.reason == "reference ended"
    # A tick skipped under load never reads its sample: the faults are the NaN ticks served.
    served = (rec["flags"] & record.SKIPPED) == 0
    idx = rec["index"]
    nan_served = served & ~np.isfinite(ref[np.minimum(idx, ref.size - 1)]) & (idx < ref.size)
    faults = np.flatnonzero(rec["flags"] & record.FAULT)
    assert out.stats["faults"] == nan_served.sum() and nan_served.any()
    np.testing.assert_array_equal(faults, np.flatnonzero(nan_served))
    assert all(np.isfinite(rec["u_v"]))
    for a, b in groups:  # each held the last voltage before it
        in_group = nan_served & (idx >= a) & (idx < b)
        before = rec["u_v"][np.flatnonzero(served & (idx < a))[-1]]
        assert np.all(rec["u_v"][in_group] == before), (a, b)


def test_live_socket_moves_and_stalls(tmp_path: Path) -> None:
    sock_path = str(tmp_path / "live.sock")
    replies: list[dict] = []

    def client() -> None:
        for _ in range(6000):  # until the daemon has bound its socket (at most a minute)
            if os.path.exists(sock_path):
                break
            time.sleep(0.01)
        assert stat.S_IMODE(os.stat(sock_path).st_mode) == 0o600
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.connect(sock_path)
            f = s.makefile("rw")
            for line in ['{"cmd": "move", "y_um": 20.0, "ramp_s": 0.2}', "not json", '{"cmd": "jump"}',
                         '{"cmd": "move", "y_um": "far"}', '{"cmd": "status"}']:
                f.write(line + "\n")
                f.flush()
                replies.append(json.loads(f.readline()))
                time.sleep(0.3)  # commands spread over the run, as a user's; the stall comes 2 s after the last

    t = threading.Thread(target=client)
    t.start()
    out, rec = in_process(tmp_path, "vlive", 1000,
                          f'kind = "socket"\nsocket = "{sock_path}"\nstall_timeout_s = 2.0', 20.0)
    t.join(5)
    assert [r["ok"] for r in replies] == [True, False, False, False, True]
    assert "unknown cmd 'jump'" in replies[2]["error"]
    assert out.exit_code == 1 and out.reason.startswith("live source stalled")
    running = rec["flags"] == 0
    assert np.max(rec["yr_um"][running]) == pytest.approx(20.0)
    assert rec["u_v"][-1] == 0.0
    assert not os.path.exists(sock_path)


def sent(rec: dict) -> np.ndarray:
    """Whether each row's setpoint was sent (not a tick the loop skipped)."""
    return (rec["flags"] & record.SKIPPED) == 0


def assert_sent_then_rest(rec: dict, sent_v: list[float]) -> None:
    """The setpoints sent were ``sent_v`` (the last at 0 V), then only 0 V: the rest after the
    ramp, at least ``IN_FLIGHT_TICKS`` long, that records the last readings."""
    u = list(rec["u_v"][sent(rec)])
    assert u[:len(sent_v)] == sent_v and sent_v[-1] == 0.0, u
    assert len(u) - len(sent_v) >= daemon.IN_FLIGHT_TICKS and set(u[len(sent_v):]) == {0.0}, u


def assert_prompt_paced_ramp(rec: dict, period_s: float) -> None:
    """A slow loop's stop: after the running ticks, the ramp began a small part of the period
    after the last one and stepped down 10 ms apart at the safe ramp's 400 V/s, to 0 V (and
    rested there on the same grid)."""
    assert_complete(rec)
    ramp = np.flatnonzero(rec["flags"] & record.RAMP)
    assert ramp.size >= 1 and ramp[-1] == rec["index"].size - 1 and rec["u_v"][-1] == 0.0
    d = rec["deadline_ns"].astype(np.int64)
    assert d[ramp[0]] - d[ramp[0] - 1] < 0.2 * period_s * 1e9
    assert np.all(np.diff(d[ramp]) == 10_000_000)
    assert np.all(np.abs(np.diff(rec["u_v"][ramp[0] - 1:])) <= 4.0 + 1e-9)


def test_slow_rate_honours_a_signal_long_before_the_next_tick(tmp_path: Path) -> None:
    # 0.1 Hz: ticks 10 s apart. SIGTERM arrives right after the first tick (from the first
    # progress call); the ramp tick must follow within the check period, not at 10 s.
    cfg_path = write_cfg(tmp_path / "c.toml", bus='interface = "piezolin-sim"\nchannel = "vslow"\nideal = true',
                         rate=0.1, mode="voltage", reference='kind = "sine"\namp = 0.0\nfreq_hz = 0.0\noffset = 5.0')
    signalled: list[float] = []

    def progress(elapsed_s: float) -> None:
        if not signalled:
            signalled.append(elapsed_s)
            os.kill(os.getpid(), signal.SIGTERM)

    out = daemon.run(config.load(cfg_path), duration_s=None, record_path=str(tmp_path / "r.npz"), progress=progress)
    assert out.exit_code == 0 and out.reason == "signal SIGTERM", out.reason
    rec = load(tmp_path / "r.npz")
    # One running tick at 5 V, then the ramp: 1 V, 0 V (a ramp tick a loaded machine skipped
    # repeats the held voltage, flagged).
    assert_sent_then_rest(rec, [5.0, 1.0, 0.0])
    assert_prompt_paced_ramp(rec, 10.0)


def test_slow_rate_honours_a_live_stop_long_before_the_next_tick(tmp_path: Path) -> None:
    sock_path = str(tmp_path / "live.sock")
    replies: list[dict] = []

    def client() -> None:
        for _ in range(6000):  # the socket is bound once the loop is made (bounded: 60 s)
            if os.path.exists(sock_path):
                break
            time.sleep(0.01)
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.connect(sock_path)
            f = s.makefile("rw")
            f.write('{"cmd": "stop"}\n')
            f.flush()
            replies.append(json.loads(f.readline()))

    t = threading.Thread(target=client)
    t.start()
    out, rec = in_process(tmp_path, "vslowlive", 0.1, f'kind = "socket"\nsocket = "{sock_path}"\ninitial = 4.0', 60.0)
    t.join(5)
    assert replies and replies[0]["ok"] is True
    assert out.exit_code == 0 and out.reason == "stop command", out.reason
    assert rec["flags"][0] == 0
    assert_prompt_paced_ramp(rec, 10.0)


def test_slow_rate_notices_a_lost_heartbeat_between_ticks(tmp_path: Path, plant) -> None:  # type: ignore[no-untyped-def]
    # The amplifier's setpoint watchdog (0.5 s by default) would fire between 10 s ticks.
    (tmp_path / "plant.toml").write_text("[plant]\nwatchdog_s = 60.0\n")
    p = plant("--config", str(tmp_path / "plant.toml"), "--heartbeat-stop-s", "0.5")
    cfg = write_cfg(tmp_path / "c.toml", port=p.port, rate=0.1, mode="voltage",
                    reference='kind = "sine"\namp = 0.0\nfreq_hz = 0.0\noffset = 5.0')
    rec_path = tmp_path / "r.npz"
    r = run_cli(cfg, "--duration", "60", "--record", str(rec_path))
    assert r.returncode == 1 and "heartbeat lost" in r.stderr, r.stdout + r.stderr
    rec = load(rec_path)
    assert_sent_then_rest(rec, [5.0, 1.0, 0.0])
    assert_prompt_paced_ramp(rec, 10.0)


def test_slow_rate_honours_the_duration_between_ticks(tmp_path: Path) -> None:
    out, rec = in_process(tmp_path, "vslowdur", 0.05, 'kind = "sine"\namp = 0.0\nfreq_hz = 0.0\noffset = 3.0', 0.3)
    assert out.exit_code == 0 and out.reason == "duration reached", out.reason
    assert rec["flags"][0] == 0 and rec["u_v"][0] > 4.0  # about 4.1 V for 3 µm: two ramp steps
    assert_prompt_paced_ramp(rec, 20.0)


def test_rate_the_model_cannot_hold_is_refused_before_the_bus_opens(tmp_path: Path,
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    # The complaint: n = 100 costs 6.5 ms per tick, at 1 kHz. The cost is injected (no timing).
    measured: list[float] = []
    monkeypatch.setattr(daemon, "measure_tick_cost_s", lambda cfg: measured.append(cfg.loop.rate_hz) or 6.5e-3)
    monkeypatch.setattr(daemon, "open_bus", lambda cfg: pytest.fail("the bus must not open"))
    out = run_in_process(tmp_path, "vslowmodel", rate=1000)
    assert measured == [1000]
    assert out.exit_code == daemon.EXIT_CONFIG
    assert "rate_hz = 1000" in out.reason and "6.5 ms" in out.reason and "1 ms period" in out.reason
    assert "76.9 Hz" in out.reason  # the highest rate it could hold: half the period for the tick
    assert not (tmp_path / "r.npz").exists() and not (tmp_path / "r.npz.rows").exists()


@pytest.mark.parametrize(("rate_hz", "cost_s", "ok"), [
    (1000, 6.5e-3, False), (1000, 0.5e-3, True), (1000, 0.51e-3, False), (10_000, 2e-6, True), (0.05, 6.5e-3, True),
])
def test_realtime_decision_is_half_the_period(rate_hz: float, cost_s: float, ok: bool) -> None:
    problem = daemon.realtime_problem(rate_hz, cost_s)
    assert (problem is None) == ok, problem
    if problem is not None:
        assert f"rate_hz = {rate_hz:g}" in problem


def test_tick_cost_is_measured_for_the_configured_loop(tmp_path: Path) -> None:
    for reference in ('kind = "sine"\namp = 60.0\nfreq_hz = 1.0', 'kind = "socket"\nsocket = "s.sock"'):
        cfg = config.load(write_cfg(tmp_path / "c.toml", reference=reference))
        cost = cfg.loop.measure_tick_cost_s()
        assert math.isfinite(cost) and cost > 0
