"""The command line's flags, each checked for the effect it promises: ``plant`` (faults, node
id, saturation, seed), ``identify`` (``--n``, ``--free-n``, exit 3), ``recover --out``,
``report --frequency``, ``demo --paper/--ideal-plant``."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import PAPER, sine
from test_daemon import load, plant, run_cli, run_in_process, write_cfg  # noqa: F401 (plant: a fixture)

import piezolin as pl
from piezolin import cli, daemon, demo, sim
from piezolin.profiles.piezolin import frames as proto
from piezolin.profiles.piezolin.node import PlantNode


def piezolin(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "piezolin", *args], capture_output=True, text=True, timeout=timeout)


class FakeServer:
    """Stands in for ``SocketcandServer``: keeps the node factory, serves nothing."""

    made: list[FakeServer] = []

    def __init__(self, make_node: Any, port: int = 0, **_options: Any) -> None:
        self.make_node, self.port = make_node, port
        FakeServer.made.append(self)

    def serve(self, max_seconds: float | None = None) -> None:
        pass

    def stop(self) -> None:
        pass


def plant_node(monkeypatch: pytest.MonkeyPatch, *args: str) -> PlantNode:
    """The node ``piezolin plant ARGS`` would serve."""
    FakeServer.made.clear()
    monkeypatch.setattr(sim, "SocketcandServer", FakeServer)
    monkeypatch.setattr(signal, "signal", lambda *_a: None)  # keep pytest's handlers
    assert cli.main(["plant", "--port", "0", *args]) == 0
    (server,) = FakeServer.made
    node = server.make_node()
    assert isinstance(node, PlantNode)
    return node


def test_plant_fault_flags_reach_the_node(monkeypatch: pytest.MonkeyPatch) -> None:
    node = plant_node(monkeypatch, "--drop", "0.25", "--corrupt", "0.5", "--dropout", "1:2", "--dropout", "3.5:4",
                      "--heartbeat-stop-s", "7", "--emcy-at-s", "8", "--seed", "42")
    f = node.faults
    assert (f.drop_fraction, f.corrupt_fraction, f.dropout) == (0.25, 0.5, [(1.0, 2.0), (3.5, 4.0)])
    assert (f.heartbeat_stop_s, f.emcy_at_s, f.seed) == (7.0, 8.0, 42)
    assert node.plant.params["seed"] == 42  # the sensor noise's seed too


def test_plant_node_id_saturation_and_seed_flags(monkeypatch: pytest.MonkeyPatch) -> None:
    node = plant_node(monkeypatch, "--node-id", "0x22", "--saturate-v", "30", "--seed", "9")
    assert node.codec.node_id == 0x22
    assert node.plant.params["amp_limit_v"] == 30.0
    # The same seed gives the same noisy readings; another seed others.
    u = sine(40, 1, 1000, 0.2)
    again = plant_node(monkeypatch, "--seed", "9")
    other = plant_node(monkeypatch, "--seed", "10")
    np.testing.assert_array_equal(again.plant.run(u, 1000.0), sim.Plant(seed=9).run(u, 1000.0))
    assert not np.array_equal(other.plant.run(u, 1000.0), sim.Plant(seed=9).run(u, 1000.0))


def test_plant_random_serves_the_random_actuator_of_that_seed_and_rate(monkeypatch: pytest.MonkeyPatch) -> None:
    u = sine(60, 1, 1000, 0.5)
    node = plant_node(monkeypatch, "--random", "7", "--rate-hz", "1000")
    np.testing.assert_array_equal(node.plant.run(u, 1000.0), sim.Plant.random(7, rate_hz=1000.0).run(u, 1000.0))
    plays = plant_node(monkeypatch, "--random", "7", "--random-hysteresis", "plays", "--bending", "300:0.05")
    assert plays.plant.params["bending"] == (300.0, 0.05)  # the options apply on top
    assert type(plays.plant.true_model).__name__ == "PrandtlIshlinskii"
    for args, message in ((["--random", "3", "--config", "p.toml"], "--random and --config both describe the plant"),
                          (["--random-hysteresis", "plays"], "--random-hysteresis needs --random SEED")):
        r = piezolin("plant", "--port", "0", *args, timeout=60)
        assert r.returncode == 2 and message in r.stderr, r.stderr


def test_plant_bad_fault_flags_are_refused() -> None:
    r = piezolin("plant", "--port", "0", "--drop", "1.5", timeout=60)
    assert r.returncode == 2 and "drop_fraction must be between 0 and 1, got 1.5" in r.stderr
    r = piezolin("plant", "--port", "0", "--dropout", "2-3", timeout=60)
    assert r.returncode == 2 and "expected START:END in seconds, got '2-3'" in r.stderr


def test_plant_node_id_and_saturation_on_the_wire(tmp_path: Path, plant) -> None:  # type: ignore[no-untyped-def]
    # A daemon addressing node 0x22 finds the plant started with --node-id 0x22, and the rails
    # of --saturate-v 30 stop it with the amplifier's saturation EMCY.
    p = plant("--ideal", "--node-id", "0x22", "--saturate-v", "30")
    cfg = write_cfg(tmp_path / "c.toml", port=p.port)
    cfg.write_text(cfg.read_text().replace("[daemon]\n", "[daemon]\nnode_id = 0x22\n", 1))
    r = run_cli(cfg, "--duration", "10", "--record", str(tmp_path / "r.npz"))
    assert r.returncode == 1, r.stdout + r.stderr
    assert f"EMCY 0x{proto.EMCY_SATURATION:04X} from the amplifier" in r.stderr


def identification_csv(path: Path, params: dict, noise_um: float = 0.0) -> Path:
    u = sine(80, 0.1, 200, 2)
    y = pl.BoucWen(**params).simulate(u) + np.random.default_rng(1).normal(0, noise_um, u.size)
    np.savetxt(path, np.column_stack([u, y]), delimiter=",", header="u_v,y_um", comments="")
    return path


def test_identify_n_holds_the_exponent_and_free_n_estimates_it(tmp_path: Path) -> None:
    true = {**PAPER, "n": 1.5, "a": 0.5, "b": 0.003, "gamma": 0.006}
    csv = identification_csv(tmp_path / "rec.csv", true)
    held, free = tmp_path / "held.toml", tmp_path / "free.toml"
    r = piezolin("identify", str(csv), "--out", str(held), "--n", "2")
    assert r.returncode in (0, 3), r.stderr
    assert "n      = 2 (fixed)" in r.stdout
    assert pl.load_model(held).n == 2.0
    r = piezolin("identify", str(csv), "--out", str(free), "--free-n")
    assert r.returncode == 0, r.stderr
    assert pl.load_model(free).n == pytest.approx(1.5, rel=1e-3)
    r = piezolin("identify", str(csv), "--out", str(free), "--n", "2", "--free-n")
    assert r.returncode == 2 and "not allowed with argument" in r.stderr


def test_identify_exits_3_when_the_fit_cannot_compensate(tmp_path: Path) -> None:
    # dp below the hysteresis slope bound (0.9 µm/V): the displacement does not rise with U.
    csv = identification_csv(tmp_path / "rec.csv", {**PAPER, "dp": 0.8})
    out = tmp_path / "p.toml"
    r = piezolin("identify", str(csv), "--out", str(out))
    assert r.returncode == 3, r.stdout + r.stderr
    assert "NOT usable as compensator: identified model is not invertible" in r.stdout, r.stdout
    assert pl.load_model(out).dp == pytest.approx(0.8, rel=1e-3)  # written, for inspection
    config_error = tmp_path / "c.toml"
    config_error.write_text(write_cfg(tmp_path / "w.toml", port=1).read_text()
                            .replace("dp = 1.6\na = 0.9\nb = 0.008\ngamma = 0.008", f'file = "{out.name}"'))
    r = run_cli(config_error, timeout=60)
    assert r.returncode == 2 and "not invertible" in r.stderr  # and `piezolin run` refuses it


def test_recover_out_writes_the_record_where_asked(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def no_room(*_a: object, **_k: object) -> str:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(daemon, "write_record", no_room)
    out = run_in_process(tmp_path, "vrecover")
    rows = tmp_path / "r.npz.rows"
    assert out.exit_code == 1 and rows.exists()
    target = tmp_path / "elsewhere" / "kept.npz"
    target.parent.mkdir()
    r = piezolin("recover", str(rows), "--out", str(target), timeout=60)
    assert r.returncode == 0, r.stderr
    assert f"record written to {target}" in r.stdout
    assert not (tmp_path / "r.npz").exists()
    rec = load(target)
    assert rec["index"].size == out.stats["rows"] and "recovered" in rec["stats"]["reason"]


def test_report_frequency_overrides_the_records(tmp_path: Path) -> None:
    ref = 40.0 * np.sin(2 * np.pi * 2.0 * np.arange(1500) / 1000.0)  # 2 Hz, but a file says no frequency
    np.save(tmp_path / "ref.npy", ref)
    out = run_in_process(tmp_path, "vreport", reference='kind = "file"\npath = "ref.npy"', duration=5.0)
    assert out.exit_code == 0, out.reason
    rec = str(tmp_path / "r.npz")
    r = piezolin("report", rec, "--out", str(tmp_path / "no-f"), timeout=120)
    assert r.returncode == 2 and "pass --frequency" in r.stderr
    r = piezolin("report", rec, "--out", str(tmp_path / "rep"), "--frequency", "2", timeout=120)
    assert r.returncode == 0, r.stderr
    result = json.loads((tmp_path / "rep" / "report.json").read_text())
    assert result["frequency_hz"] == 2.0 and result == json.loads(r.stdout)
    gain = result["r"]["gain"]
    assert gain == pytest.approx(1.0, abs=0.02), result  # compensated, on the ideal plant, at its own frequency


def test_demo_paper_and_ideal_plant_flags(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    calls: list[dict] = []

    def fake_paper(out: Path, frequency_hz: float, ideal_plant: bool, periods: float, **_options: Any) -> dict:
        calls.append({"frequency_hz": frequency_hz, "ideal_plant": ideal_plant, "periods": periods})
        raise RuntimeError("stop here")

    def fake_complete(out: Path, schedule: demo.Schedule, **_options: Any) -> dict:
        calls.append({"schedule": schedule})
        raise RuntimeError("stop here")

    monkeypatch.setattr(demo, "run_paper", fake_paper)
    monkeypatch.setattr(demo, "run_complete", fake_complete)
    assert cli.main(["demo", "--out", str(tmp_path), "--paper"]) == 2
    assert cli.main(["demo", "--out", str(tmp_path), "--paper", "--frequency", "3", "--ideal-plant",
                     "--periods", "2.5"]) == 2
    assert cli.main(["demo", "--out", str(tmp_path)]) == 2
    assert cli.main(["demo", "--out", str(tmp_path), "--quick"]) == 2
    assert calls == [{"frequency_hz": 0.1, "ideal_plant": False, "periods": 3.0},  # the paper's 0.1 Hz
                     {"frequency_hz": 3.0, "ideal_plant": True, "periods": 2.5},
                     {"schedule": demo.FULL}, {"schedule": demo.QUICK}]
    capsys.readouterr()
    assert cli.main(["demo", "--out", str(tmp_path), "--ideal-plant", "--periods", "2"]) == 2
    assert "--periods, --ideal-plant: only with --paper" in capsys.readouterr().err
    assert cli.main(["demo", "--out", str(tmp_path), "--frequency", "0"]) == 2  # a 0 is given too
    assert "--frequency: only with --paper" in capsys.readouterr().err
    assert len(calls) == 4


def test_demo_ideal_plant_starts_the_ideal_plant(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    started: list[tuple[str, ...]] = []

    class NoPlant:
        def __init__(self, *args: str) -> None:
            started.append(args)
            raise RuntimeError("no plant in this test")

    monkeypatch.setattr(demo.paper, "PlantProcess", NoPlant)
    for ideal in (True, False):
        with pytest.raises(RuntimeError, match="no plant"):
            demo.run_paper(tmp_path, ideal_plant=ideal)
    assert [a for a in started if "--ideal" in a] == [started[0]] and len(started) == 2
