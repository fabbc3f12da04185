"""The configuration maps the loop's refusals (named by the Rust error) to its own keys."""

import copy
from typing import Any

import pytest

from piezolin import config
from piezolin._native import Mode

BASE: dict[str, Any] = {
    "bus": {"interface": "virtual", "channel": "cfg-test"},
    "daemon": {"rate_hz": 1000},
    "amplifier": {"u_min_v": -80.0, "u_max_v": 80.0},
    "model": {"mode": "compensated", "dp": 1.6, "a": 0.9, "b": 0.008, "gamma": 0.008},
    "reference": {"kind": "sine", "amp": 60.0, "freq_hz": 1.0},
}


def parse(section: str, changes: dict[str, Any], drop: tuple[str, ...] = ()) -> config.Config:
    data = copy.deepcopy(BASE)
    data[section].update(changes)
    for key in drop:
        del data[section][key]
    return config.parse(data)


@pytest.mark.parametrize(
    ("section", "changes", "drop", "message"),
    [
        ("daemon", {"rate_hz": 0}, (), "[daemon] rate_hz = 0: must be a number in (0, 100000]"),
        ("daemon", {"rate_hz": 200_000.0}, (), "[daemon] rate_hz = 200000.0: must be a number in (0, 100000]"),
        ("amplifier", {"u_min_v": -150.0}, (), "[amplifier] u_min_v = -150.0: must be within the DAC span"),
        ("amplifier", {"gain": 2.0}, (), "[amplifier] u_min_v = -80.0: must be within the DAC span"),
        ("model", {"dp": 0.5}, (), "[model] model is not invertible"),
        ("model", {"mode": "uncompensated", "dp": 0.5}, (), None),  # only the compensator needs an inverse
        ("model", {"mode": "voltage"}, ("dp", "a", "b", "gamma"), None),
        ("model", {}, ("dp", "a", "b", "gamma"), "[model] mode = 'compensated' needs a model"),
        ("reference", {}, ("freq_hz",), "[reference] kind = 'sine' needs freq_hz"),
        ("reference", {"kind": "chirp"}, (), "[reference] kind = 'chirp' needs f0_hz"),
        ("reference", {"kind": "socket"}, (), "[reference] kind = 'socket' needs socket"),
        ("reference", {"kind": "file"}, (), "[reference] kind = 'file' needs path"),
    ],
)
def test_loop_rules_are_reported_as_config_keys(section: str, changes: dict[str, Any], drop: tuple[str, ...],
                                                message: str | None) -> None:
    if message is None:
        parse(section, changes, drop)
        return
    with pytest.raises(config.ConfigError) as e:
        parse(section, changes, drop)
    assert message in str(e.value)


def test_parsed_config_holds_the_checked_loop() -> None:
    cfg = parse("reference", {"kind": "multisine", "tones": [[10.0, 1.0, 0.0], [5.0, 3.0, 0.5]]}, ("amp", "freq_hz"))
    assert cfg.loop.rate_hz == 1000.0 and cfg.loop.mode == Mode.COMPENSATED
