"""The configuration maps the loop's refusals (named by the Rust error) to its own keys."""

import copy
import tomllib
from pathlib import Path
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


@pytest.mark.parametrize(
    ("line", "message"),
    [
        ("b = 1e12", "[model] file = 'm.toml': b = 1000000000000.0 in "),
        ("b = true", "[model] file = 'm.toml': b = True in "),
        ("b = nan", "[model] file = 'm.toml': b = nan in "),
        ("b = inf", "[model] file = 'm.toml': b = inf in "),
        ('b = "0.008"', "[model] file = 'm.toml': b = '0.008' in "),
    ],
)
def test_model_file_values_get_the_inline_range_checks(tmp_path: Path, line: str, message: str) -> None:
    inline = copy.deepcopy(BASE)
    inline["model"]["b"] = tomllib.loads(line)["b"]
    with pytest.raises(config.ConfigError) as e:
        config.parse(inline)
    assert "[model] b = " in str(e.value) and "must be a number in [-1e+09, 1e+09]" in str(e.value)

    (tmp_path / "m.toml").write_text(f"[model]\ndp = 1.6\na = 0.9\n{line}\ngamma = 0.008\n")
    data = copy.deepcopy(BASE)
    data["model"] = {"mode": "compensated", "file": "m.toml"}
    with pytest.raises(config.ConfigError) as e:
        config.parse(data, base=tmp_path)
    assert message in str(e.value) and "must be a number in [-1e+09, 1e+09]" in str(e.value)


def test_model_file_problems_name_the_key_and_file(tmp_path: Path) -> None:
    data = copy.deepcopy(BASE)
    data["model"] = {"mode": "compensated", "file": "missing.toml"}
    with pytest.raises(config.ConfigError, match=r"\[model\] file = 'missing.toml': cannot read the model file"):
        config.parse(data, base=tmp_path)
    (tmp_path / "m.toml").write_text("[model]\ndp = 0.5\na = 0.9\nb = 0.008\ngamma = 0.008\n")
    data["model"]["file"] = "m.toml"
    with pytest.raises(config.ConfigError, match=r"\[model\] model is not invertible"):
        config.parse(data, base=tmp_path)
    (tmp_path / "m.toml").write_text("[model]\ndp = 1.6\na = 0.9\nb = 0.008\ngamma = 0.008\n")
    assert config.parse(data, base=tmp_path).model is not None


def test_the_sensor_offset_comes_from_the_config_or_the_model_file_never_both(tmp_path: Path) -> None:
    """References are relative to rest: the daemon takes the sensor's reading at rest off every
    reading, from ``[sensor] offset_um`` or from the model file ``piezolin calibrate`` wrote."""
    assert parse("model", {}).sensor_offset_um == 0.0 and parse("model", {}).loop.sensor_offset_um == 0.0
    data = copy.deepcopy(BASE)
    data["sensor"] = {"offset_um": -5.9}
    cfg = config.parse(data)
    assert cfg.sensor_offset_um == -5.9 and cfg.loop.sensor_offset_um == -5.9

    (tmp_path / "m.toml").write_text("[model]\ndp = 1.6\na = 0.9\nb = 0.008\ngamma = 0.008\n\n"
                                     "[sensor]\noffset_um = 4.25\n")
    data["model"] = {"mode": "compensated", "file": "m.toml"}
    with pytest.raises(config.ConfigError, match=r"\[sensor\] offset_um = -5.9 and the model file 'm.toml' "
                                                 r"\(\[sensor\] offset_um = 4.25\) both give"):
        config.parse(data, base=tmp_path)
    del data["sensor"]
    assert config.parse(data, base=tmp_path).loop.sensor_offset_um == 4.25

    for bad, message in (('"5"', "offset_um = '5': must be a number of µm"),
                         ("nan", "offset_um = nan: must be a number of µm"),
                         ("1", None)):
        (tmp_path / "m.toml").write_text(f"[model]\ndp = 1.6\na = 0.9\nb = 0.008\ngamma = 0.008\n\n"
                                         f"[sensor]\noffset_um = {bad}\n")
        if message is None:
            assert config.parse(data, base=tmp_path).sensor_offset_um == 1.0
            continue
        with pytest.raises(config.ConfigError, match=rf"m.toml: \[sensor\] {message}"):
            config.parse(data, base=tmp_path)
    data["sensor"] = {"offset_um": float("inf")}
    with pytest.raises(config.ConfigError, match=r"\[sensor\] offset_um = inf: must be"):
        config.parse(data, base=tmp_path)
