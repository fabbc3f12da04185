"""Configuration keys, each through the daemon to the effect it promises (in the record and at
the plant), and each configuration error the checks give, naming the key."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_daemon import load, run_cli, write_cfg

from piezolin import config, daemon, record, sim
from piezolin.profiles.piezolin import frames as proto
from piezolin.cia301 import nmt
from piezolin.profiles.piezolin.node import PlantNode

VOLTS = record.reference_column("voltage")


def cfg_text(*, bus: str = 'interface = "piezolin-sim"\nchannel = "cfg-keys"', daemon_keys: str = "",
             amplifier: str = "", mode: str = "voltage", reference: str, record_keys: str = "") -> str:
    model = "" if mode == "voltage" else "dp = 1.6\na = 0.9\nb = 0.008\ngamma = 0.008\n"
    return (f"[bus]\n{bus}\n\n[daemon]\nrate_hz = 1000\nstartup_timeout_s = 3.0\nheartbeat_timeout_s = 1.0\n"
            f"{daemon_keys}\n\n[amplifier]\nu_min_v = -80.0\nu_max_v = 80.0\n{amplifier}\n\n"
            f'[model]\nmode = "{mode}"\n{model}\n[reference]\n{reference}\n'
            + (f"\n[record]\n{record_keys}\n" if record_keys else ""))


def run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, *, node: PlantNode | None = None,
        duration: float | None = 0.5, progress: Any = None, **cfg: str) -> tuple[daemon.Outcome, dict, PlantNode]:
    """The daemon with ``cfg`` against the in-process plant ``node`` (default: the ideal one);
    its outcome, record and the node."""
    path = tmp_path / "c.toml"
    path.write_text(cfg_text(**cfg))
    node = node or PlantNode(ideal_plant())
    monkeypatch.setattr(daemon, "open_bus", lambda _cfg: sim.PlantBus("cfg-keys", node=node))
    out = daemon.run(config.load(path), duration_s=duration, record_path=str(tmp_path / "r.npz"), progress=progress)
    return out, load(tmp_path / "r.npz"), node


def ideal_plant(**params: Any) -> sim.Plant:
    """The ideal plant with a 5 s watchdog: in this process a stall of a loaded machine is a
    real setpoint gap (the amplifier's watchdog would ramp it down), and these tests are not
    about that."""
    return sim.Plant(**{**sim.IDEAL, "watchdog_s": 5.0, **params})


def running(rec: dict) -> np.ndarray:
    """Rows of the reference proper: neither skipped nor on the safe ramp."""
    return (rec["flags"] & (record.SKIPPED | record.RAMP)) == 0


# --- the reference kinds and their keys (voltage mode: the reference is the voltage sent) ---

def triangle(t: np.ndarray, amp: float, f: float, offset: float) -> np.ndarray:
    x = np.mod(f * t + 0.25, 1.0)
    return offset + amp * (1.0 - 4.0 * np.abs(x - 0.5))


@pytest.mark.parametrize(
    ("reference", "expected"),
    [
        ('kind = "sine"\namp = 30.0\nfreq_hz = 2.0\noffset = 5.0\nphase_rad = 1.0',
         lambda t: 5.0 + 30.0 * np.sin(2 * np.pi * 2.0 * t + 1.0)),
        ('kind = "triangle"\namp = 40.0\nfreq_hz = 3.0\noffset = -10.0', lambda t: triangle(t, 40.0, 3.0, -10.0)),
        ('kind = "multisine"\ntones = [[20.0, 1.0, 0.0], [10.0, 7.0, 0.5]]\noffset = 2.0',
         lambda t: 2.0 + 20.0 * np.sin(2 * np.pi * t) + 10.0 * np.sin(2 * np.pi * 7.0 * t + 0.5)),
        ('kind = "chirp"\namp = 25.0\nf0_hz = 1.0\nf1_hz = 9.0\nduration_s = 0.4\noffset = 1.0',
         lambda t: 1.0 + 25.0 * np.sin(2 * np.pi * (1.0 * t + 0.5 * (9.0 - 1.0) / 0.4 * t * t))),
    ],
    ids=["sine-offset-phase", "triangle", "multisine", "chirp"],
)
def test_reference_kinds_are_sent_as_configured(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, reference: str,
                                                expected: Any) -> None:
    out, rec, node = run(tmp_path, monkeypatch, reference=reference, duration=0.6)
    assert out.exit_code == 0, out.reason
    ok = running(rec)
    t = rec["index"][ok] / 1000.0
    want = expected(t)
    np.testing.assert_allclose(rec[VOLTS][ok], want, atol=1e-9)
    np.testing.assert_allclose(rec["u_v"][ok], want, atol=1e-9)  # voltage mode: sent as is
    if "chirp" in reference:  # a chirp ends after its duration
        assert out.reason == "reference ended" and t.max() <= 0.4 + 1e-9
    assert node.state == nmt.STOPPED and node.plant.voltage_v == 0.0


def test_csv_reference_file_is_sent_sample_by_sample_and_ends(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    values = 20.0 * np.sin(np.linspace(0, 4 * np.pi, 300))
    np.savetxt(tmp_path / "ref.csv", values, delimiter=",")
    out, rec, _ = run(tmp_path, monkeypatch, reference='kind = "file"\npath = "ref.csv"', duration=10.0)
    assert (out.exit_code, out.reason) == (0, "reference ended")
    # Every sample has its tick, the last one too (sent, or skipped by a loaded machine: then
    # its row records the sample that was due), and the ramp follows (a tick skipped past the
    # end records no sample: NaN).
    sample = ((rec["flags"] & record.RAMP) == 0) & np.isfinite(rec[VOLTS])
    assert rec["index"][sample].tolist() == list(range(300))
    np.testing.assert_allclose(rec[VOLTS][sample], values, rtol=0, atol=1e-12)
    ok = running(rec)
    np.testing.assert_allclose(rec["u_v"][ok], values[rec["index"][ok]], rtol=0, atol=1e-12)


def test_repeat_starts_the_file_over(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    values = np.array([0.0, 10.0, 20.0, 30.0, 40.0, 30.0, 20.0, 10.0])
    np.save(tmp_path / "ref.npy", values)
    out, rec, _ = run(tmp_path, monkeypatch, reference='kind = "file"\npath = "ref.npy"\nrepeat = true', duration=0.5)
    assert (out.exit_code, out.reason) == (0, "duration reached")
    ok = running(rec)
    assert rec["index"][ok].max() > 10 * values.size
    np.testing.assert_array_equal(rec[VOLTS][ok], values[rec["index"][ok] % values.size])


# --- [daemon] keys ---

def test_safe_ramp_s_sets_the_ramp_rate(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # 0.5 s from the 80 V limit to 0 V: 160 V/s, 0.16 V per 1 ms tick, from the held 40 V.
    out, rec, node = run(tmp_path, monkeypatch, daemon_keys="safe_ramp_s = 0.5",
                         reference='kind = "sine"\namp = 40.0\nfreq_hz = 0.0\nphase_rad = 1.5707963267948966')
    assert out.exit_code == 0, out.reason
    stop = rec["u_v"][(rec["flags"] & record.RAMP) != 0]
    # The ramp down to 0 V, then the rest at 0 V that records the last readings.
    ramp, rest = np.split(stop, [int(np.argmax(stop == 0.0)) + 1])
    steps = -np.diff(np.concatenate([[40.0], ramp]))
    assert np.allclose(steps[:-1], 0.16, atol=1e-9) and 0 < steps[-1] <= 0.16 + 1e-9
    assert ramp.size in (250, 251) and ramp[-1] == 0.0  # 40 V / 0.16 V per tick (plus rounding's last)
    assert rest.size >= daemon.IN_FLIGHT_TICKS and np.all(rest == 0.0)
    assert node.plant.voltage_v == 0.0


def test_node_id_addresses_that_node(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    node = PlantNode(ideal_plant(), node_id=0x22)
    ref = 'kind = "sine"\namp = 10.0\nfreq_hz = 1.0'
    with pytest.warns(FutureWarning, match=r"\[daemon\] node_id is deprecated: write it as \[device\] node_id"):
        out, rec, _ = run(tmp_path, monkeypatch, node=node, daemon_keys="node_id = 0x22", reference=ref)
    assert out.exit_code == 0, out.reason
    assert node.setpoints > 0 and node.state == nmt.STOPPED
    other = PlantNode(ideal_plant(), node_id=0x22)
    path = tmp_path / "c.toml"
    path.write_text(cfg_text(daemon_keys="node_id = 0x23\nstartup_timeout_s = 0.3", reference=ref).replace(
        "startup_timeout_s = 3.0\n", ""))
    monkeypatch.setattr(daemon, "open_bus", lambda _cfg: sim.PlantBus("cfg-keys", node=other))
    with pytest.warns(FutureWarning, match=r"\[daemon\] node_id is deprecated"):
        cfg = config.load(path)
    out = daemon.run(cfg, duration_s=0.5)
    assert out.exit_code == daemon.EXIT_STARTUP and "no operational heartbeat from node 0x23" in out.reason
    assert other.state == nmt.PRE_OPERATIONAL and other.setpoints == 0  # addressed to another node


def test_status_period_s_spaces_the_progress_calls(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    seen: list[float] = []
    out, _, _ = run(tmp_path, monkeypatch, daemon_keys="status_period_s = 0.1", progress=seen.append, duration=2.0,
                    reference='kind = "sine"\namp = 10.0\nfreq_hz = 1.0')
    assert out.exit_code == 0, out.reason
    # About 20 calls in 2 s; the default 0.5 s would make at most 5 (a loaded machine delays
    # a call, it does not add one). Wall-clock times: no bound on when the first one comes.
    assert len(seen) >= 8, seen
    assert np.all(np.diff(seen) >= 0.1), seen  # never more often than the period


def test_spin_us_reaches_the_loop(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text(cfg_text(daemon_keys="spin_us = 123.5", reference='kind = "sine"\namp = 10.0\nfreq_hz = 1.0'))
    assert config.load(path).loop.spin_us == 123.5
    path.write_text(cfg_text(reference='kind = "sine"\namp = 10.0\nfreq_hz = 1.0'))
    assert config.load(path).loop.spin_us == 50.0  # the default


def test_rt_and_cpu_keys_ask_for_real_time(tmp_path: Path) -> None:
    # In a process of its own: SCHED_FIFO must not reach the test process.
    path = tmp_path / "c.toml"
    path.write_text(cfg_text(daemon_keys="rt = true\ncpu = 0", reference='kind = "sine"\namp = 10.0\nfreq_hz = 1.0',
                             bus='interface = "piezolin-sim"\nchannel = "cfg-rt"\nideal = true'))
    r = run_cli(path, "--duration", "0.3")
    assert r.returncode == 0, r.stderr
    for what in ("SCHED_FIFO priority 80: ", "mlockall: ", "CPU affinity 0: "):
        assert f"piezolin run: {what}" in r.stderr, r.stderr
    path.write_text(path.read_text().replace("rt = true", "rt = false"))
    r = run_cli(path, "--duration", "0.3")
    # cpu alone pins the loop and asks for nothing else
    assert r.returncode == 0 and "SCHED_FIFO" not in r.stderr and "mlockall" not in r.stderr, r.stderr
    assert "piezolin run: CPU affinity 0: " in r.stderr, r.stderr


# --- [amplifier] keys ---

def test_slew_v_per_s_limits_every_voltage_step(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    np.save(tmp_path / "ref.npy", np.array([0.0] + [50.0] * 99))
    out, rec, node = run(tmp_path, monkeypatch, amplifier="slew_v_per_s = 1000.0",
                         reference='kind = "file"\npath = "ref.npy"', duration=5.0)
    assert out.exit_code == 0, out.reason
    # 1000 V/s at 1 kHz: 1 V per served tick (a skipped tick sends nothing: the voltage holds).
    # Before tick 1 the voltage is 0 V (tick 0 sent 0 V, or was skipped and sent nothing).
    served = running(rec) & (rec["index"] >= 1)
    u = np.concatenate([[0.0], rec["u_v"][served]])
    climb = np.flatnonzero(u < 50.0)
    np.testing.assert_allclose(u[: climb[-1] + 2], np.arange(climb[-1] + 2), atol=1e-9)
    assert climb.size == 50 and u[50] == 50.0 and np.all(u[50:] == 50.0)
    assert np.all(rec["flags"][served][:49] & record.SLEWED)
    assert out.stats["slewed"] == 49
    assert np.all(np.abs(np.diff(rec["u_v"])) <= 1.0 + 1e-9)  # the ramp down too
    assert node.plant.voltage_v == 0.0


def test_dac_scaling_sets_the_codes_and_the_plants_voltage(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # ±5 V DAC into a 16 V/V amplifier: ±80 V at full-scale code.
    plant = ideal_plant(dac_full_scale_v=5.0, amp_gain=16.0)
    node = PlantNode(plant)
    out, rec, _ = run(tmp_path, monkeypatch, node=node, amplifier="dac_full_scale_v = 5.0\ngain = 16.0",
                      reference='kind = "sine"\namp = 60.0\nfreq_hz = 2.0', duration=0.6)
    assert out.exit_code == 0, out.reason
    sent = (rec["flags"] & record.SKIPPED) == 0
    np.testing.assert_array_equal(rec["code"][sent], np.round(rec["u_v"][sent] / 80.0 * 32767).astype(np.int16))
    assert rec["code"][sent].max() > 24000  # 60 V is 3/4 of full scale here (not 60 % as with ±100 V)
    # The plant, scaling the same way, applied the voltage meant (to one code step).
    seen: list[float] = []
    node2 = PlantNode(ideal_plant(dac_full_scale_v=5.0, amp_gain=16.0))
    for code in (int(c) for c in rec["code"][sent][:50]):
        node2.plant.native.enable(True)
        node2.plant.native.set_code(code)
        node2.plant.native.advance(1e-3)
        seen.append(node2.plant.voltage_v)
    np.testing.assert_allclose(seen, rec["u_v"][sent][:50], atol=80.0 / 32767)
    # Limits beyond the span are refused, naming the key.
    with pytest.raises(config.ConfigError, match=r"\[amplifier\] u_max_v = 80.0: must be within the DAC span"):
        config.parse({**base_data(), "amplifier": {"u_min_v": -70.0, "u_max_v": 80.0, "dac_full_scale_v": 5.0,
                                                   "gain": 15.0}})


# --- every configuration error, naming the key ---

def base_data() -> dict[str, Any]:
    return {
        "bus": {"interface": "virtual", "channel": "cfg-errors"},
        "daemon": {"rate_hz": 1000},
        "amplifier": {"u_min_v": -80.0, "u_max_v": 80.0},
        "model": {"mode": "compensated", "dp": 1.6, "a": 0.9, "b": 0.008, "gamma": 0.008},
        "reference": {"kind": "sine", "amp": 60.0, "freq_hz": 1.0},
    }


def edited(section: str, changes: Any, drop: tuple[str, ...] = ()) -> dict[str, Any]:
    """``base_data()`` with ``section`` updated by ``changes`` (or replaced by a non-table) and
    the keys ``drop`` removed."""
    data = base_data()
    if not isinstance(changes, dict):
        data[section] = changes
        return data
    data.setdefault(section, {}).update(changes)
    for k in drop:
        del data[section][k]
    return data


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({k: v for k, v in base_data().items() if k != "bus"}, "[bus] is required"),
        (edited("daemon", 3), "[daemon] must be a table"),
        (edited("daemon", {"node_id": 0}), "[daemon] node_id = 0: must be an integer in [1, 127]"),
        (edited("daemon", {"node_id": 128}), "[daemon] node_id = 128: must be an integer in [1, 127]"),
        (edited("daemon", {"node_id": True}), "[daemon] node_id = True: must be an integer in [1, 127]"),
        ({**edited("daemon", {"node_id": 0x10}), "device": {"node_id": 0x10}},
         "[daemon] node_id and [device] node_id are both given: keep [device] node_id only"),
        (edited("daemon", {"safe_ramp_s": 0}), "[daemon] safe_ramp_s = 0: must be a number in (0, 60]"),
        (edited("daemon", {"heartbeat_timeout_s": -1}),
         "[daemon] heartbeat_timeout_s = -1: must be a number in (0, 60]"),
        (edited("daemon", {"startup_timeout_s": math.inf}),
         "[daemon] startup_timeout_s = inf: must be a number in (0, 60]"),
        (edited("daemon", {"spin_us": 2000}), "[daemon] spin_us = 2000: must be a number in [0, 1000]"),
        (edited("daemon", {"rt": "yes"}), "[daemon] rt = 'yes': must be true or false"),
        (edited("daemon", {"cpu": -1}), "[daemon] cpu = -1: must be a CPU number >= 0"),
        (edited("daemon", {"status_period_s": 0}), "[daemon] status_period_s = 0: must be a number in (0, 60]"),
        (edited("daemon", {"socket": ""}), "[daemon] socket = '': must be a non-empty string"),
        (edited("daemon", {"socket": 5}), "[daemon] socket = 5: must be a non-empty string"),
        (edited("daemon", {"rate_hz": "fast"}), "[daemon] rate_hz = 'fast': must be a number"),
        (edited("amplifier", {"dac_full_scale_v": 0}),
         "[amplifier] dac_full_scale_v = 0: must be a number in (0, 1000]"),
        (edited("amplifier", {"gain": -10}), "[amplifier] gain = -10: must be a number in (0, 1000]"),
        (edited("amplifier", {"u_min_v": 5.0}), "[amplifier] u_min_v = 5.0: must be a number in [-10000, 0)"),
        (edited("amplifier", {"slew_v_per_s": 0}), "[amplifier] slew_v_per_s = 0: must be a number in (0, inf]"),
        (edited("model", {"mode": "open"}), "[model] mode = 'open': must be compensated, uncompensated or voltage"),
        (edited("model", {"file": "params.toml"}), "[model] give either file or inline parameters, not both"),
        (edited("model", {"dp": float("nan")}), "[model] dp = nan: must be a number in [-1e+09, 1e+09]"),
        (edited("reference", {}, ("kind",)), "[reference] kind is required"),
        (edited("reference", {"kind": "square"}), "[reference] kind = 'square': must be sine, triangle"),
        (edited("reference", {"kind": "multisine", "tones": [[1.0, 2.0]]}),
         "[reference] tones = [[1.0, 2.0]]: must be a non-empty list of [amp, freq_hz, phase_rad]"),
        (edited("reference", {"kind": "multisine"}), "[reference] kind = 'multisine' needs tones"),
        (edited("reference", {"kind": "triangle"}, ("freq_hz",)), "[reference] kind = 'triangle' needs freq_hz"),
        (edited("reference", {"repeat": "yes"}), "[reference] repeat = 'yes': must be true or false"),
        (edited("reference", {"stall_timeout_s": 0}), "[reference] stall_timeout_s = 0: must be a number in (0, 3600]"),
        (edited("record", {"path": ""}), "[record] path = '': must be a non-empty string"),
        (edited("record", {"format": "csv"}), "[record] unknown key 'format'"),
        (edited("extras", {}), "unknown section(s) [extras]"),
        ({**base_data(), "bus": {"interface": "virtual", "bitrate": 62_500}},
         "[daemon] rate_hz = 1000: 1000 Hz needs 336 % of the 62500 bit/s bus (the setpoint and the displacement "
         "answering it: 210 bits per tick with worst-case bit stuffing), over the 80 % allowed"),
    ],
)
def test_each_config_error_names_the_key(data: dict[str, Any], message: str) -> None:
    with pytest.raises(config.ConfigError) as e:
        config.parse(data)
    assert message in str(e.value)


def test_file_errors_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(config.ConfigError, match="cannot read configuration .*missing.toml"):
        config.load(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[daemon\nrate_hz = 1\n")
    with pytest.raises(config.ConfigError, match="bad.toml: not valid TOML"):
        config.load(bad)
    for name, content, message in [
        ("two.csv", "1,2\n3,4\n", "need a non-empty 1-D series, got shape (2, 2)"),
        ("text.csv", "one\ntwo\n", "could not convert"),
    ]:
        (tmp_path / name).write_text(content)
        with pytest.raises(config.ConfigError) as e:
            config.parse(edited("reference", {"kind": "file", "path": name}), base=tmp_path)
        assert f"[reference] path = '{tmp_path / name}'" in str(e.value) and message in str(e.value)
    with pytest.raises(config.ConfigError, match=r"\[reference\] path = '.*nowhere.npy'"):
        config.parse(edited("reference", {"kind": "file", "path": "nowhere.npy"}), base=tmp_path)
    with pytest.raises(config.ConfigError, match=r"\[model\] .*nowhere.toml"):
        config.parse(edited("model", {"file": "nowhere.toml"}, ("dp", "a", "b", "gamma")), base=tmp_path)


def test_config_errors_exit_2_from_the_command_line(tmp_path: Path) -> None:
    cfg = write_cfg(tmp_path / "c.toml", port=1)
    cfg.write_text(cfg.read_text().replace("[daemon]\n", "[daemon]\nnode_id = 200\n", 1))
    r = subprocess.run([sys.executable, "-m", "piezolin", "run", str(cfg)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "[daemon] node_id = 200: must be an integer in [1, 127]" in r.stderr
