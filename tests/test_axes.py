"""Several axes in one daemon: the ``[[axis]]`` configuration and its refusals, the real-time
loop ticking every axis at once, the record's per-axis columns (ticks × axes), each axis read
back as a record of one, and a two-axis run against the simulated CiA 401 module in-process."""

from __future__ import annotations

import copy
import itertools
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from piezolin import _toml as tomllib
from piezolin import cli, config, coupling, daemon, record, report
from piezolin._native import InputError, LoopConfig, Mode, ParameterError, Reading, RtLoop
from piezolin.link import StartupError

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "xy-cia401.toml"
FD_EXAMPLE = EXAMPLE.with_name("xy-fd.toml")
_channels = itertools.count()


def example() -> dict[str, Any]:
    return tomllib.loads(EXAMPLE.read_text())


def parse(data: dict[str, Any]) -> config.Config:
    return config.parse(data, base=EXAMPLE.parent)


# -- configuration ---------------------------------------------------------------------------


def test_the_xy_example_configures_two_axes_on_one_module() -> None:
    c = parse(example())
    assert [(a.name, a.output, a.input) for a in c.axes] == [("x", 1, 1), ("y", 2, 2)]
    assert (c.link_settings.output_channels, c.link_settings.input_channels) == ((1, 2), (1, 2))
    # Y's [axis.amplifier] over [amplifier]: its own limits, the shared slew rate.
    assert [(a.amplifier["u_min_v"], a.amplifier["u_max_v"], a.amplifier["slew_v_per_s"]) for a in c.axes] == \
        [(-80.0, 80.0, 100000.0), (-60.0, 60.0, 100000.0)]
    assert [a.reference["kind"] for a in c.axes] == ["triangle", "sine"]
    assert c.model_mode == "compensated" and c.named_axes
    # The bus budget counts both axes' bytes: SYNC (1 byte: 65 bits), RPDO and TPDO of 4 bytes
    # (95 bits each), 1000 times a second on 1 Mbit/s.
    assert c.bus_load == pytest.approx(1000 * (65 + 2 * 95) / 1e6)


def test_the_can_fd_example_configures_two_axes_on_one_amplifier() -> None:
    c = config.parse(tomllib.loads(FD_EXAMPLE.read_text()), base=FD_EXAMPLE.parent)
    assert [a.name for a in c.axes] == ["x", "y"] and c.scan is not None
    s = c.link_settings
    assert (s.axes, s.fd, s.bitrate, s.data_bitrate) == (2, True, 1_000_000, 5_000_000)
    # Two CAN FD frames, 34 bits each at 1 Mbit/s and 93 + 153 bits at 5 Mbit/s, 5000 times a second.
    assert c.bus_load == pytest.approx(5000 * (68e-6 + (93 + 153) / 5e6))


@pytest.mark.parametrize("path", [EXAMPLE, FD_EXAMPLE], ids=lambda p: p.name)
def test_every_key_of_the_xy_examples_is_commented(path: Path) -> None:
    bare = [line for line in path.read_text().splitlines() if "=" in line and not line.startswith("#")
            and "#" not in line]
    assert bare == []


def test_a_configuration_without_axes_is_one_unnamed_axis() -> None:
    data = example()
    first = data.pop("axis")[0]
    data["model"], data["reference"] = first["model"], first["reference"]
    c = parse(data)
    assert [(a.name, a.output, a.input) for a in c.axes] == [("", None, None)]
    assert not c.named_axes and c.link_settings.output_channels == (1,)


def _edit(change: Any) -> dict[str, Any]:
    data = copy.deepcopy(example())
    change(data)
    return data


def _third_axis(d: dict[str, Any], **keys: Any) -> None:
    d["axis"].append({**copy.deepcopy(d["axis"][1]), **keys})


REFUSED = [
    (lambda d: d["axis"][1].update(name="x"), "[[axis]] number 2: name = 'x', the same as [[axis]] number 1's"),
    (lambda d: d["axis"][1].update(output=1), "[[axis]] number 2: output = 1, the same as [[axis]] number 1's"),
    (lambda d: d["axis"][1].update(input=1), "[[axis]] number 2: input = 1, the same as [[axis]] number 1's"),
    (lambda d: d["axis"][1].pop("name"), "[[axis]] number 2: name is required"),
    (lambda d: d["axis"][1].update(name="y axis"), "[[axis]] 'y axis': [axis] name = 'y axis': must be a name"),
    (lambda d: d["axis"][1].update(speed=3), "[[axis]] 'y': [axis] unknown key 'speed'"),
    (lambda d: d["axis"][1]["model"].clear(), "[[axis]] 'y': [axis.model] mode = 'compensated' needs a model"),
    (lambda d: d["axis"][1]["reference"].pop("kind"), "[[axis]] 'y': [axis.reference] kind is required"),
    (lambda d: d["axis"][1]["reference"].update(amp="big"), "[[axis]] 'y': [axis.reference] amp = 'big': must be"),
    (lambda d: d["axis"][1]["reference"].update(kind="socket", socket="/tmp/s"),
     "[[axis]] 'y': [axis.reference] kind = \"socket\": a live reference drives a configuration of one axis"),
    (lambda d: d["axis"][1]["model"].update(mode="voltage"),
     "[[axis]] 'y': [axis.model] mode = 'voltage', but [[axis]] 'x' runs 'compensated'"),
    (lambda d: d["axis"][1].setdefault("amplifier", {}).update(gain=20.0),
     "[[axis]] 'y': [axis.amplifier] gain = 20.0, but [[axis]] 'x' has 10.0"),
    (lambda d: d["axis"][1]["amplifier"].update(u_max_v=95.0) or d["device"]["output"].update(full_scale_v=9.0),
     "[[axis]] 'y': [axis.amplifier] u_min_v/u_max_v: ±95 V needs ±9.5 V at the amplifier's input"),
    (lambda d: d.update(model={"mode": "compensated"}), "[model] with [[axis]] tables: give each axis its own"),
    (lambda d: d.update(axis=[]), "[[axis]]: 1 to 4 tables"),
    (lambda d: [_third_axis(d, name=f"a{k}", output=3 + k, input=3 + k) for k in range(3)],
     "[[axis]]: 1 to 4 tables (one per axis), got 5"),
    (lambda d: d.update(device={"profile": "piezolin"}),
     "2 axes: the piezolin profile's displacement frame of 2 axes is 10 bytes, more than a classic frame's 8: set "
     "[bus] fd = true (CAN FD) and [bus] data_bitrate"),
    (lambda d: d["device"].update(output={"channel": 1}),
     "[device] output channel = 1: with [[axis]] tables each axis gives its own"),
    (lambda d: d["device"].update(input={"bits": 32}) or _third_axis(d, name="z", output=3, input=3),
     "[device] input_bits = 32: 3 inputs of 32 bits do not fit TPDO2's 8 bytes"),
]


@pytest.mark.parametrize(("change", "message"), REFUSED)
def test_bad_axes_are_refused_naming_the_axis_and_key(change: Any, message: str) -> None:
    with pytest.raises(config.ConfigError) as e:
        parse(_edit(change))
    assert message in str(e.value)


def test_a_module_lacking_an_axis_channel_is_refused_before_the_bus(tmp_path: Path) -> None:
    # Channel 5 is beyond the shipped EDS's four outputs: refused naming it, nothing sent.
    cfg = parse(_edit(lambda d: d["axis"][1].update(output=5)))
    with pytest.raises(StartupError) as e:
        cfg.profile.prepare(cfg.link_settings)
    assert "0x6411" in str(e.value) and "05" in str(e.value)


# -- the loop --------------------------------------------------------------------------------


def loop_config(rate_hz: float, offset_v: float, u_max_v: float = 80.0, **reference: Any) -> LoopConfig:
    ref = {"kind": "sine", "amp": 0.0, "freq_hz": 0.0, "offset": offset_v, **reference}
    return LoopConfig(rate_hz=rate_hz, mode=Mode.VOLTAGE, reference=ref, model=None, u_min_v=-u_max_v,
                      u_max_v=u_max_v, slew_v_per_s=math.inf, dac_full_scale_v=10.0, amp_gain=10.0,
                      ramp_v_per_s=400.0, spin_us=0.0)


def test_one_tick_serves_every_axis_and_the_record_keeps_them_side_by_side(tmp_path: Path) -> None:
    rows = tmp_path / "run.npz.rows"
    meta = record.rows_metadata({"daemon": {"rate_hz": 1000}}, "voltage", [0.0, 0.0], ["x", "y"])
    rt = RtLoop(config=[loop_config(1000, 8.0), loop_config(1000, -4.0, u_max_v=60.0)], rows_path=rows,
                rows_metadata=meta)
    ticks = []
    reading: Any = (Reading(math.nan), Reading(math.nan))
    for k in range(20):
        t = rt.tick(reading)
        assert t is not None
        ticks.append(t)
        reading = (Reading(1.0 + k, k), Reading(-1.0 - k, k))
    rt.begin_ramp()
    while (t := rt.tick(reading)) is not None:
        ticks.append(t)
    done = rt.finish(True)
    assert all(t.u_vs[:1] == [t.u_v] and t.codes[:1] == [t.code] and len(t.u_vs) == 2 for t in ticks)
    assert ticks[0].u_vs == [8.0, -4.0] and ticks[0].codes == [2621, -1311]
    assert ticks[-1].u_vs == [0.0, 0.0]
    served = len(ticks) + sum(t.skipped for t in ticks)
    assert done.rows == served  # ticks, not rows of the file (two per tick)
    out = record.rows_to_npz(rows, tmp_path / "run.npz", {"rate_hz": 1000.0})
    with record.open_record(out) as rec:
        assert rec.axes == ["x", "y"] and rec.rows == served
        assert rec["index"].shape == (served,) and rec["u_v"].shape == (served, 2)
        assert rec["flags"].shape == (served, 2) and rec["deadline_ns"].shape == (served,)
        np.testing.assert_array_equal(rec["index"], np.arange(served))
        assert rec["ur_v"][5].tolist() == [8.0, -4.0]
        assert rec["y_um"][5].tolist() == [6.0, -6.0]  # each axis's own reading (the one handed in after tick 5)
        y = rec.axis("y")
        assert y.read("u_v", 0, 3).tolist() == [-4.0, -4.0, -4.0] and y["index"].shape == (served,)
        _, chunk = next(y.chunks(["u_v", "index"], chunk_rows=4))
        assert chunk["u_v"].shape == (4,) and chunk["index"].tolist() == [0, 1, 2, 3]
        with pytest.raises(KeyError, match="no axis 'z'"):
            rec.axis("z")


def test_a_killed_run_of_two_axes_is_recovered_per_axis(tmp_path: Path) -> None:
    rows = tmp_path / "run.npz.rows"
    meta = record.rows_metadata({"daemon": {"rate_hz": 1000}}, "voltage", [0.0, 0.0], ["x", "y"])
    rt = RtLoop(config=[loop_config(1000, 2.0), loop_config(1000, 3.0)], rows_path=rows, rows_metadata=meta)
    for _ in range(10):
        rt.tick((Reading(math.nan), Reading(math.nan)))
    rt.finish(True)
    with rows.open("ab") as f:  # a write cut short: half of the next tick's rows
        f.write(bytes(record.ROW_DTYPE.itemsize))
    out = record.recover(rows)
    with record.open_record(out) as rec:
        assert rec.rows == 10 and rec.stats["rows"] == 10 and rec["u_v"][3].tolist() == [2.0, 3.0]


def test_the_loop_refuses_axes_it_cannot_tick_together() -> None:
    with pytest.raises(ParameterError, match="every axis runs at one rate"):
        RtLoop(config=[loop_config(1000, 1.0), loop_config(500, 1.0)], rows_path=None, rows_metadata="")
    with pytest.raises(ParameterError, match="1 to 4 axes, got 5"):
        RtLoop(config=[loop_config(1000, 1.0)] * 5, rows_path=None, rows_metadata="")
    rt = RtLoop(config=[loop_config(1000, 1.0)] * 2, rows_path=None, rows_metadata="")
    for wrong in ((Reading(1.0),), Reading(1.0)):  # one axis's reading would leave the other's stale
        with pytest.raises(InputError, match="reading must be a tuple of 2 Readings"):
            rt.tick(wrong)
    rt.finish(False)


# -- a run -------------------------------------------------------------------------------------


def test_a_two_axis_run_drives_both_outputs_and_records_both_sensors(tmp_path: Path) -> None:
    data = example()
    data["bus"] = {"interface": "piezolin-sim", "channel": f"axes-{next(_channels)}", "profile": "cia401",
                   "ideal": True, "channels": 2}
    for a in data["axis"]:
        a["model"] = {"mode": "voltage"}
    data["axis"][0]["reference"] = {"kind": "sine", "amp": 30.0, "freq_hz": 5.0}
    data["axis"][1]["reference"] = {"kind": "sine", "amp": 10.0, "freq_hz": 5.0, "offset": 20.0}
    out = daemon.run(parse(data), duration_s=1.0, record_path=str(tmp_path / "xy.npz"))
    assert out.exit_code == 0, out.reason
    with record.open_record(tmp_path / "xy.npz") as rec:
        u, y, flags = rec["u_v"], rec["y_um"], rec["flags"]
        ok = (flags[:, 0] & (record.SKIPPED | record.RAMP)) == 0
        assert ok.sum() > 500
        # Each sensor follows its own axis: the ideal plants' y ≈ dp·u, X about 0, Y about 20 V.
        assert np.ptp(u[ok, 0]) == pytest.approx(60.0, abs=1.0) and np.ptp(u[ok, 1]) == pytest.approx(20.0, abs=1.0)
        fin = ok & np.isfinite(y[:, 0]) & np.isfinite(y[:, 1])
        assert abs(np.mean(y[fin, 0])) < 5.0 and np.mean(y[fin, 1]) > 20.0
        # Every stop ends both axes at 0 V.
        assert u[-1].tolist() == [0.0, 0.0]
    summaries = report.report(tmp_path / "xy.npz", tmp_path / "rep")
    assert set(summaries) >= {"xy.x", "xy.y"}
    with pytest.raises(InputError, match="a record of the axes x, y"):
        report.load_run(tmp_path / "xy.npz")
    run = report.load_run(tmp_path / "xy.npz", "y")
    assert run.config["reference"]["offset"] == 20.0 and run.u_v.ndim == 1


# -- cross-coupling ----------------------------------------------------------------------------

#: Y's sensor reads 5 % of X, X's 2 % of Y (the simulated module's sensors, and [coupling]).
K = [[1.0, 0.02], [0.05, 1.0]]


def coupled_run(tmp_path: Path, name: str, references: list[dict[str, Any]], mode: str = "compensated",
                coupling: dict[str, Any] | None = None, seconds: float = 1.2, profile: str = "cia401") -> record.Record:
    """Two ideal axes behind a module (or, ``profile = "piezolin"``, a two-channel amplifier over
    CAN FD) whose sensors are coupled by ``K``, the paper's model on both (the ideal plant's
    own: the compensator is exact but for the coupling)."""
    data = example()
    data["bus"] = {"interface": "piezolin-sim", "channel": f"axes-{next(_channels)}", "profile": profile,
                   "ideal": True, "channels": 2, "coupling": K}
    if profile == "piezolin":
        del data["device"]
        data["bus"].update(fd=True, data_bitrate=5_000_000)
        for a in data["axis"]:
            a.pop("output", None)
            a.pop("input", None)
    for a, ref in zip(data["axis"], references):
        a["model"] = {"mode": mode, "dp": 1.6, "a": 0.9, "b": 0.008, "gamma": 0.008} if mode != "voltage" else \
            {"mode": "voltage"}
        a["reference"] = ref
        a.pop("amplifier", None)
    if coupling is not None:
        data["coupling"] = coupling
    path = tmp_path / f"{name}.npz"
    out = daemon.run(parse(data), duration_s=seconds, record_path=str(path))
    assert out.exit_code == 0, out.reason
    return record.open_record(path)


def _y_over_x_percent(rec: record.Record) -> float:
    """Y's sensor peak-to-peak over X's, % (readings of the run, ramp and skipped left out)."""
    y, flags = rec["y_um"], rec["flags"]
    ok = ((flags[:, 0] & (record.RAMP | record.SKIPPED)) == 0) & np.isfinite(y).all(axis=1)
    ok[: int(0.2 * ok.size)] = False  # the start
    return float(100 * np.ptp(y[ok, 1]) / np.ptp(y[ok, 0]))


@pytest.mark.parametrize("profile", ["cia401", "piezolin"])
def test_the_coupling_is_removed_before_the_compensators(tmp_path: Path, profile: str) -> None:
    # X sweeps, Y should stay at rest: its sensor reads 5 % of X's sweep unless decoupled.
    refs = [{"kind": "sine", "amp": 30.0, "freq_hz": 4.0}, {"kind": "sine", "amp": 0.0, "freq_hz": 0.0}]
    with coupled_run(tmp_path, "plain", refs, profile=profile) as rec:
        plain = _y_over_x_percent(rec)
    with coupled_run(tmp_path, "decoupled", refs, coupling={"matrix": K}, profile=profile) as rec:
        decoupled = _y_over_x_percent(rec)
        # The record keeps the references, not what the decoupling made of them: Y's is 0.
        assert np.all(rec["yr_um"][:, 1][np.isfinite(rec["yr_um"][:, 1])] == 0.0) and np.ptp(rec["u_v"][:, 1]) > 1.0
    assert plain == pytest.approx(5.0, abs=0.3)
    assert decoupled < 0.3, (plain, decoupled)


def test_the_coupling_is_identified_from_one_calibration_record_per_axis(tmp_path: Path) -> None:
    rest = {"kind": "sine", "amp": 0.0, "freq_hz": 0.0}
    drive = {"kind": "triangle", "amp": 60.0, "freq_hz": 2.0}
    paths = []
    for name, refs in (("y", [rest, drive]), ("x", [drive, rest])):  # in any order
        with coupled_run(tmp_path, name, refs, mode="voltage") as rec:
            paths.append(rec.path)
    axes, k = coupling.from_records(paths)
    assert axes == ["x", "y"]
    np.testing.assert_allclose(k.matrix, K, atol=0.001)
    # `piezolin coupling` writes the file [coupling] file = ... reads.
    out = tmp_path / "coupling.toml"
    assert cli.main(["coupling", *map(str, paths), "--out", str(out)]) == 0
    assert coupling.read_file(out)[0] == ["x", "y"]
    np.testing.assert_array_equal(coupling.read_file(out)[1].matrix, k.matrix)
    data = example()
    data["coupling"] = {"file": str(out)}
    np.testing.assert_array_equal(parse(data).coupling.matrix, k.matrix)  # type: ignore[union-attr]
    with pytest.raises(InputError, match="no record drives the axes \\['x'\\]"):
        coupling.from_records(paths[:1])
    assert cli.main(["coupling", str(paths[0]), str(paths[0]), "--out", str(out)]) == 2  # y twice, named


COUPLING_REFUSED = [
    ({"matrix": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]}, "[coupling] matrix: 3 × 3 for the 2 axes"),
    ({"matrix": [[1.0, 1.0], [1.0, 1.0]]}, "the coupling matrix is singular or nearly so"),
    ({"matrix": [[2.0, 0.0], [0.0, 1.0]]}, "coupling[0][0] = 2.0 must be 1"),
    ({"matrix": K, "file": "c.toml"}, "[coupling]: give either matrix or file"),
    ({"matrix": "K"}, "[coupling] matrix = 'K': must be rows of numbers"),
    ({"file": "absent.toml"}, "[coupling] file = 'absent.toml': "),
]


@pytest.mark.parametrize(("table", "message"), COUPLING_REFUSED)
def test_a_coupling_that_cannot_be_used_is_refused(table: dict[str, Any], message: str) -> None:
    data = example()
    data["coupling"] = table
    with pytest.raises(config.ConfigError) as e:
        parse(data)
    assert message in str(e.value)


def test_a_coupling_needs_axes_that_move_in_displacements() -> None:
    data = example()
    for a in data["axis"]:
        a["model"] = {"mode": "voltage"}
    data["coupling"] = {"matrix": K}
    with pytest.raises(config.ConfigError, match="voltage mode, whose references are voltages"):
        parse(data)
    single = _edit(lambda d: d.update(axis=d["axis"][:1], coupling={"matrix": [[1.0]]}))
    with pytest.raises(config.ConfigError, match="only with two or more"):
        parse(single)


# -- scan references -------------------------------------------------------------------------


RASTER = {"kind": "raster", "range_um": 40.0, "lines": 6, "line_rate_hz": 5.0, "approach_s": 0.2}


def test_a_raster_scan_drives_the_first_two_axes_and_the_report_draws_its_grid(tmp_path: Path) -> None:
    data = example()
    data["bus"] = {"interface": "piezolin-sim", "channel": f"axes-{next(_channels)}", "profile": "cia401",
                   "ideal": True, "channels": 2}
    for a in data["axis"]:
        a.pop("reference")
        a.pop("amplifier", None)
    data["scan"] = RASTER
    cfg = parse(data)
    assert cfg.scan is not None and cfg.axes[0].reference["kind"] == "file"
    np.testing.assert_array_equal(cfg.axes[1].reference["values"], cfg.scan.y_um)
    out = daemon.run(cfg, duration_s=cfg.scan.samples / 1000 + 1.0, record_path=str(tmp_path / "raster.npz"))
    assert out.exit_code == 0 and "reference ended" in out.reason, out.reason
    result = report.report(tmp_path / "raster.npz", tmp_path / "rep")  # no frequency: the scan's axes by their grid
    assert "raster.x" not in result and "raster.y" not in result
    grid = result["raster.grid"]
    # The ideal plants and the paper's model: every pixel lands within a small share of the range.
    assert 0 < grid["rms_percent"] <= grid["max_percent"] < 1.0
    assert (tmp_path / "rep" / "grid.png").stat().st_size > 10_000


SCAN_REFUSED = [
    (lambda d: d.update(scan=RASTER), "[axis.reference] with [scan]: the scan gives the first two axes' references"),
    (lambda d: [a.pop("reference") for a in d["axis"]] and d.update(scan={**RASTER, "lines": 1}),
     "[scan] lines must be"),
    (lambda d: [a.pop("reference") for a in d["axis"]] and d.update(scan={**RASTER, "turns": 3}),
     "[scan] unknown key(s) turns for kind = 'raster'"),
    (lambda d: [a.pop("reference") for a in d["axis"]] and d.update(scan={"kind": "zigzag", "range_um": 1.0}),
     "[scan] kind = 'zigzag': must be one of raster, spiral, lissajous"),
    (lambda d: d.update(axis=d["axis"][:1], scan=RASTER), "[scan]: only with two or more [[axis]] tables"),
]


@pytest.mark.parametrize(("change", "message"), SCAN_REFUSED)
def test_a_scan_that_cannot_be_run_is_refused(change: Any, message: str) -> None:
    with pytest.raises(config.ConfigError) as e:
        parse(_edit(change))
    assert message in str(e.value)
