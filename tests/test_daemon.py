"""`piezolin run`: configuration checks, the end-to-end run against the plant as separate
processes, and every safety path."""

from __future__ import annotations

import json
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
from piezolin import alignment, config, daemon, record, sim
from piezolin import protocol as proto

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def write_cfg(path: Path, *, port: int = 0, bus: str | None = None, rate: float = 1000, mode: str = "compensated",
              reference: str = 'kind = "sine"\namp = 60.0\nfreq_hz = 1.0', extra: str = "") -> Path:
    bus = bus or f'interface = "socketcand"\nchannel = "can0"\nhost = "127.0.0.1"\nport = {port}\ntcp_tune = true'
    path.write_text(
        f"[bus]\n{bus}\n\n[daemon]\nrate_hz = {rate}\nstartup_timeout_s = 3.0\nheartbeat_timeout_s = 0.5\n\n"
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


def load(path: Path) -> dict:
    with np.load(path, allow_pickle=False) as z:
        d = {k: z[k] for k in z.files}
    d["stats"] = json.loads(str(d["stats_json"]))
    return d


def tracking_hysteresis(rec: dict) -> float:
    y = alignment.aligned_displacement(rec["index"], rec["y_um"], rec["y_tick"], interpolate=False)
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
    sent = alignment.SentTicks()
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
        assert rec["u_v"][-1] == 0.0 and (rec["flags"][-5:] & 16).all()  # ended on the safe ramp
        results[mode] = tracking_hysteresis(rec)
    assert results["uncompensated"] > 20
    assert results["compensated"] < results["uncompensated"] / 10


def test_sigterm_ramps_down_and_keeps_the_record(tmp_path: Path, plant) -> None:  # type: ignore[no-untyped-def]
    p = plant()
    cfg = write_cfg(tmp_path / "c.toml", port=p.port)
    rec_path = tmp_path / "r.npz"
    proc = start_run(cfg, rec_path)
    time.sleep(2.0)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert "signal SIGTERM" in out
    rec = load(rec_path)
    assert_complete(rec)
    assert rec["u_v"][-1] == 0.0


def test_killed_daemon_leaves_its_rows_and_recover_makes_the_record(tmp_path: Path, plant) -> None:  # type: ignore[no-untyped-def]
    p = plant()
    cfg = write_cfg(tmp_path / "c.toml", port=p.port)
    rec_path = tmp_path / "r.npz"
    rows_path = tmp_path / "r.npz.rows"
    proc = start_run(cfg, rec_path)
    try:
        # Rows reach the disk while the run goes on (bounded wait for ~1.5 s of ticks).
        for _ in range(300):
            if rows_path.exists() and rows_path.stat().st_size > 4096 + 1500 * 64:
                break
            time.sleep(0.02)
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


def test_record_that_cannot_grow_stops_the_run_safely_and_keeps_every_row_written(tmp_path: Path, plant) -> None:  # type: ignore[no-untyped-def]
    import resource

    limit = 256 * 1024  # a full disk, as a file size limit on the daemon's process
    p = plant()
    cfg = write_cfg(tmp_path / "c.toml", port=p.port)
    rec_path, rows_path = tmp_path / "r.npz", tmp_path / "r.npz.rows"
    r = subprocess.run(
        [sys.executable, "-m", "piezolin", "run", str(cfg), "--quiet", "--duration", "30", "--record", str(rec_path)],
        capture_output=True, text=True, timeout=60,
        preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit)),
    )
    assert r.returncode == 1, r.stdout + r.stderr
    assert "the record stopped" in r.stderr and "record write failed: File too large" in r.stderr
    rec = load(rec_path)  # the .npz (no bigger than the rows) still fits
    n = rec["index"].size
    assert n > 2000 and np.array_equal(rec["index"], np.arange(n))
    assert rec["stats"]["rows"] == n and rec["stats"]["rows_lost"] > 0 and rec["stats"]["exit_code"] == 1
    assert n < 30_000  # stopped long before the duration
    assert not rows_path.exists()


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
    proc = start_run(cfg, rec_path)
    time.sleep(1.5)
    p.proc.kill()
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 4, out + err
    assert "bus" in err and "failed" in err
    rec = load(rec_path)
    assert rec["index"][0] == 0 and np.all(np.diff(rec["index"]) == 1)


def test_rt_request_reports_what_the_system_granted(tmp_path: Path, plant) -> None:  # type: ignore[no-untyped-def]
    p = plant()
    cfg = write_cfg(tmp_path / "c.toml", port=p.port)
    r = run_cli(cfg, "--duration", "0.5", "--rt", "--cpu", "0")
    assert r.returncode == 0, r.stderr
    for what in ("SCHED_FIFO priority 80:", "mlockall:", "CPU affinity 0:"):
        assert what in r.stderr
    assert "granted" in r.stderr or "refused" in r.stderr


def test_no_heartbeat_at_start_sends_nothing(tmp_path: Path) -> None:
    cfg = write_cfg(tmp_path / "c.toml", bus='interface = "virtual"\nchannel = "nobody-home"',
                    extra="")
    text = cfg.read_text().replace("startup_timeout_s = 3.0", "startup_timeout_s = 0.3")
    cfg.write_text(text)
    r = run_cli(cfg, "--duration", "1", "--record", str(tmp_path / "r.npz"))
    assert r.returncode == 3
    assert "no operational heartbeat from node 0x10 within 0.3 s" in r.stderr
    assert not (tmp_path / "r.npz").exists()


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (("rate_hz = 1000", "rate_hz = 0"), "[daemon] rate_hz = 0: must be a number in (0, 100000]"),
        (("rate_hz = 1000", "rate_hz = 5000"), "take 87 % of the 1000000 bit/s bus ([bus] bitrate); at most 80 %"),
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
    assert rec["index"].size >= 20_000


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
    ref[100:105] = np.nan
    np.save(tmp_path / "ref.npy", ref)
    out, rec = in_process(tmp_path, "vbad", 1000, 'kind = "file"\npath = "ref.npy"', 5.0)
    assert out.exit_code == 0 and out.reason == "reference ended"
    assert out.stats["faults"] == 5
    faults = np.flatnonzero(rec["flags"] & 4)
    assert len(faults) == 5 and all(np.isfinite(rec["u_v"]))
    assert np.all(rec["u_v"][faults] == rec["u_v"][faults[0] - 1])


def test_live_socket_moves_and_stalls(tmp_path: Path) -> None:
    sock_path = str(tmp_path / "live.sock")
    replies: list[dict] = []

    def client() -> None:
        for _ in range(200):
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
                time.sleep(0.3)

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
