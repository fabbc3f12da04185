"""Link profiles as plugins, readings as one value, models as values: what a newcomer adding a
third link, or a user calling the library, relies on."""

from __future__ import annotations

import ast
import importlib.metadata
import math
import sys
import textwrap
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np
import pytest

import piezolin as pl
from piezolin import cli, config, daemon, profiles, readings, record, sim
from piezolin._native import ParameterError, Reading
from piezolin.profiles.cia401 import settings as cia401_settings
from piezolin.profiles.cia401.link import Cia401Link
from piezolin.profiles.cia401.startup import load_od

PACKAGE = Path(pl.__file__).parent


def test_no_code_outside_the_profiles_compares_against_a_profile_name() -> None:
    names = set(profiles.names())
    found = []
    for path in PACKAGE.rglob("*.py"):
        if PACKAGE / "profiles" in path.parents:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Compare):
                for part in (node.left, *node.comparators):
                    if isinstance(part, ast.Constant) and part.value in names:
                        found.append(f"{path.relative_to(PACKAGE)}:{node.lineno}")
    assert found == []


# -- a third profile, added as a package registered by entry point --------------------------------

THIRD = '''
from piezolin.profiles import Context
from piezolin.profiles.piezolin import PiezolinProfile, Settings
from piezolin import checks


class Echo(PiezolinProfile):
    """The piezolin frames at another default node id, with a key of its own, for one axis."""

    name = "echo"
    description = "a test profile"
    default_node_id = 0x33
    max_axes = 1
    device_keys = {"greeting": checks.STR}

    def settings(self, device, context: Context) -> Settings:
        assert device["greeting"] == "hello"
        return super().settings(device, context)


PROFILE = Echo()
'''


@pytest.fixture
def third_profile(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[profiles.Profile]:
    (tmp_path / "third_profile.py").write_text(textwrap.dedent(THIRD))
    monkeypatch.syspath_prepend(str(tmp_path))
    ep = importlib.metadata.EntryPoint("echo", "third_profile:PROFILE", profiles.ENTRY_POINT_GROUP)
    real = importlib.metadata.entry_points

    def entry_points(**kw: str) -> object:
        return [ep] if kw.get("group") == profiles.ENTRY_POINT_GROUP else real(**kw)

    monkeypatch.setattr(importlib.metadata, "entry_points", entry_points)
    monkeypatch.setattr(profiles, "_registry", None)
    yield profiles.get("echo")
    sys.modules.pop("third_profile", None)


def test_a_profile_registered_by_entry_point_is_configured_run_and_offered(
        third_profile: profiles.Profile, tmp_path: Path) -> None:
    assert profiles.names() == ["piezolin", "cia401", "echo"]  # the default first, then by name
    cfg_path = tmp_path / "c.toml"
    cfg_path.write_text(
        '[bus]\ninterface = "piezolin-sim"\nchannel = "third"\nideal = true\nprofile = "echo"\n\n'
        '[device]\nprofile = "echo"\ngreeting = "hello"\n\n'
        "[daemon]\nrate_hz = 1000\nstartup_timeout_s = 3.0\nheartbeat_timeout_s = 1.0\n\n"
        '[model]\nmode = "voltage"\n\n[reference]\nkind = "sine"\namp = 10.0\nfreq_hz = 5.0\n')
    cfg = config.load(cfg_path)
    assert (cfg.profile is third_profile, cfg.device["node_id"], cfg.link_settings.node_id) == (True, 0x33, 0x33)
    out = daemon.run(cfg, duration_s=0.3, record_path=str(tmp_path / "r.npz"))
    assert out.exit_code == 0, out.reason
    assert out.stats["profile"] == "echo" and out.stats["readings"] > 100
    # The command line offers it, and a key of another profile is refused naming both.
    assert "echo (a test profile)" in " ".join(_subcommand_help("plant").split())
    bad = cfg_path.read_text().replace('greeting = "hello"', 'greeting = "hello"\nconfigure = true')
    cfg_path.write_text(bad)
    with pytest.raises(config.ConfigError, match=r'\[device\] configure: only for profile = "cia401" \(profile is "echo"\)'):
        config.load(cfg_path)
    # More axes than it drives are refused before its settings are asked for.
    axes = '[[axis]]\nname = "x"\n[axis.model]\nmode = "voltage"\n[axis.reference]\nkind = "sine"\namp = 1.0\nfreq_hz = 1.0\n'
    two = cfg_path.read_text().split("[model]")[0].replace("\nconfigure = true", "") + axes + axes.replace('"x"', '"y"')
    cfg_path.write_text(two)
    with pytest.raises(config.ConfigError, match=r"^\[\[axis\]\]: 2 axes, but the echo profile drives 1 at most$"):
        config.load(cfg_path)


def _subcommand_help(name: str) -> str:
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    return sub.choices[name].format_help()  # type: ignore[attr-defined, no-any-return]


def test_an_unknown_profile_is_refused_naming_the_known_ones() -> None:
    with pytest.raises(profiles.ProfileError, match=r"unknown profile 'canopen'; known: piezolin, cia401"):
        profiles.get("canopen")
    with pytest.raises(profiles.ProfileError, match=r"unknown profile"):
        sim.make_node("canopen", sim.Plant())


# -- readings -------------------------------------------------------------------------------------


def test_reading_flags_follow_the_rules_and_only_reading_flags_are_accepted() -> None:
    assert (readings.reading(1.5, 7).flags, readings.reading(1.5, 7).tick) == (0, 7)
    unknown = readings.reading(1.5, None)
    assert (unknown.tick, unknown.flags) == (-1, record.Y_UNKNOWN_TICK)
    assert readings.reading(0.0, 3, out_of_range=True).flags == record.Y_OUT_OF_RANGE
    assert readings.at_range_end(-(2**31), 32) and readings.at_range_end(2**31 - 1, 32)
    assert readings.at_range_end(32767, 16) and not readings.at_range_end(32766, 16)
    assert math.isnan(readings.NO_READING.y_um)
    with pytest.raises(ParameterError, match="flags must hold reading flags only") as e:
        Reading(1.0, 3, record.SKIPPED)
    assert e.value.name == "flags"


class QueueBus(can.BusABC):
    """A bus whose received frames are queued by the test."""

    def __init__(self) -> None:
        self.frames: list[can.Message] = []
        super().__init__("queue")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        pass

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return (self.frames.pop(0) if self.frames else None), False


def test_a_cia401_reading_after_its_window_is_recorded_as_a_tick_not_known() -> None:
    s = cia401_settings.Settings(sync_window_us=500)  # half of the 1 ms period
    bus = QueueBus()
    link = Cia401Link(bus, s, load_od(s), amp_gain=10.0)
    tpdo = s.tpdo_id

    def answer(delay_s: float, count: int) -> can.Message:
        return can.Message(arbitration_id=tpdo, data=count.to_bytes(2, "little", signed=True), is_extended_id=False,
                           timestamp=time.time() + delay_s)

    link.send_setpoint(FakeTick(0))  # type: ignore[arg-type]
    bus.frames.append(answer(0.0001, 2000))  # inside the window after SYNC 0: answers the output before it
    on_time, _ = link.drain(1.0)
    link.send_setpoint(FakeTick(1))  # type: ignore[arg-type]
    bus.frames.append(answer(0.002, 2000))  # after the window
    late, _ = link.drain(1.0)
    link.send_setpoint(FakeTick(2))  # type: ignore[arg-type]
    bus.frames.append(answer(0.0001, 32767))  # the input at its end: out of range
    railed, _ = link.drain(1.0)
    assert [(r.y_um, r.tick, r.flags) for r in on_time] == [(10.0, -1, 0)]
    assert [(r.tick, r.flags) for r in late] == [(-1, record.Y_UNKNOWN_TICK)]
    assert [r.flags & record.Y_OUT_OF_RANGE for r in railed] == [record.Y_OUT_OF_RANGE]
    assert link.stats().tpdo_late >= 1


@dataclass(frozen=True)
class FakeTick:
    """What a link reads of the loop's ``Tick``."""

    index: int
    code: int = 0
    u_v: float = 1.0

    @property
    def codes(self) -> list[int]:
        return [self.code]

    @property
    def u_vs(self) -> list[float]:
        return [self.u_v]


# -- models are values ----------------------------------------------------------------------------


def test_a_compensator_starts_from_rest_whatever_its_model_went_through(paper: pl.BoucWen) -> None:
    # The complaint: a model simulated once (a ramp to 80 V) gave a compensator that started
    # at that state, 45.8 V off for a zero reference.
    ramp = np.linspace(0.0, 80.0, 200)
    for u in ramp:
        paper.step(u)
    assert paper.u == 80.0
    fresh = pl.Compensator(paper, u_min=-80.0, u_max=80.0)
    assert fresh.step(0.0) == 0.0 and fresh.model.u == 0.0
    kept = pl.Compensator(paper, u_min=-80.0, u_max=80.0, keep_state=True)
    assert kept.model.u == 80.0 and abs(kept.step(0.0)) > 10.0
    full = pl.Model(paper, lag_tau_s=1e-3, creep=[(0.02, 1.0)])
    y = full.simulate(ramp, 1000.0)
    assert full.u == 0.0 and y[-1] > 80.0  # simulate left the model at rest
    assert pl.Compensator(full, u_min=-80.0, u_max=80.0, fs=1000.0).step(0.0) == 0.0
