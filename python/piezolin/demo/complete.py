"""``piezolin demo``: complete open-loop compensation (hysteresis, creep and the linear
dynamics) on a simulated actuator as real stacks are, beside hysteresis compensation alone and
none. The actuator is the random one of seed ``DEMO_ACTUATOR_SEED`` (``piezolin plant --random``):
a field-dependent gain and loops asymmetric about their centre line, irregular creep, a lag and
a dead time, so the paper's symmetric Bouc-Wen no longer fits it and ``piezolin calibrate``
chooses the family by validation.

Every run is the real daemon (``piezolin run``, a process of its own) against a plant process
of its own (``piezolin plant``, socketcand on 127.0.0.1), so no run inherits another's creep:

1. the paper's identification run (an 80 V sine at 1 Hz, ``identification.npz``) gives the
   hysteresis-only model piezolin used before (``hysteresis.toml``), then ``piezolin
   calibrate`` the complete model (``complete.toml``, ``calibration.png``), each run alone;
2. in each mode, ``uncompensated`` (U = yr/dp), ``hysteresis`` and ``complete``: an 80 µm sine
   at 1 Hz (the paper's demo), a 60 µm step held ``step_s`` and a sweep of 60 µm sines from
   0.1 to 20 Hz (one file reference, a segment of whole periods per frequency);
3. ``report.md``, ``report.json`` (``sine``, ``step_hold``, ``sweep``, each per mode) and the
   figures ``loops.png``, ``step_hold.png``, ``sweep.png``, ``lateness.png``.

Every run goes alone, one after another: at 1 kHz a daemon and its plant take about half a
core between them, and three pairs at once on a 2-core machine with another job running skipped
a third of their ticks. The plant processes are always stopped, on success, error or Ctrl-C.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from piezolin import profiles, record, report
from piezolin.demo.runs import config_text, plant_args
from piezolin.identification import identify, load_model, model_dict, plot_fit
from piezolin.sim.process import PlantProcess

#: The runs' tick rate, the calibration's too. Measured offline on the default plant (its
#: 1 ms lag behind a 5 kHz amplifier), calibrations at 500 Hz / 1 kHz / 2 kHz identified a
#: lag of 1.16 / 0.98 / 0.99 ms, and compensating a 20 Hz sine at 1 kHz with those models
#: left 3.7 / 0.40 / 0.18 % hysteresis: calibrate at the rate you run, or faster.
RATE_HZ = 1000.0
#: The modes compared, each with its ``[model]`` lines (``hysteresis.toml`` also gives the
#: uncompensated run its dp).
MODES = {
    "uncompensated": 'mode = "uncompensated"\nfile = "hysteresis.toml"',
    "hysteresis": 'mode = "compensated"\nfile = "hysteresis.toml"',
    "complete": 'mode = "compensated"\nfile = "complete.toml"',
}
#: The demo's actuator: ``Plant.random_params(DEMO_ACTUATOR_SEED, rate_hz=RATE_HZ)``, a
#: generalized Bouc-Wen one behind a field-dependent gain, reaching about −100 to +94 µm at
#: ±80 V (its loops are asymmetric: the paper's model leaves a loop of a few % on it).
DEMO_ACTUATOR_SEED = 7
SINE_UM, SINE_HZ = 80.0, 1.0
STEP_UM = 60.0
SWEEP_UM = 60.0
#: Around the step-hold figures: the error is averaged over ±this [s] (the sensor's noise).
AVERAGE_S = 0.05


@dataclass(frozen=True)
class Schedule:
    """How long each part lasts."""

    #: ``piezolin calibrate --hold-s``: its creep holds [s].
    calibration_hold_s: float
    #: How long the step is held [s].
    step_s: float
    #: The sweep: (frequency [Hz], whole periods), in order.
    sweep: tuple[tuple[float, int], ...]
    sine_periods: float = 3.0

    def minutes(self) -> float:
        """About how long the demo takes: the identification run and the calibration, then each
        mode's runs (each run about 5 s more for its start and stop)."""
        from piezolin.calibration import duration_s

        per_mode = self.sine_periods / SINE_HZ + self.step_s + sum(n / f for f, n in self.sweep)
        return (10.0 + duration_s(self.calibration_hold_s) + len(MODES) * (per_mode + 3 * 5.0)) / 60.0


FULL = Schedule(30.0, 60.0, ((0.1, 2), (0.5, 3), (1.0, 3), (2.0, 3), (5.0, 4), (10.0, 4), (20.0, 4)))
QUICK = Schedule(10.0, 10.0, ((0.5, 3), (2.0, 3), (10.0, 4), (20.0, 4)))


class _Say:
    """One line per finished part."""

    def __init__(self, t0: float) -> None:
        self.t0 = t0

    def __call__(self, text: str) -> None:
        print(f"  [{time.monotonic() - self.t0:5.0f} s] {text}", file=sys.stderr, flush=True)


def _piezolin(args: list[str], timeout_s: float, what: str) -> str:
    """Runs ``python -m piezolin ARGS``; its stdout, or RuntimeError with the end of what it said."""
    try:
        r = subprocess.run([sys.executable, "-m", "piezolin", *args], capture_output=True, text=True,
                           timeout=timeout_s)
    except subprocess.TimeoutExpired as e:
        raise RuntimeError(f"{what}: `piezolin {args[0]}` did not finish within {timeout_s:g} s") from e
    if r.returncode != 0:
        tail = "\n".join((r.stderr + r.stdout).strip().splitlines()[-6:])
        raise RuntimeError(f"{what}: `piezolin {args[0]}` exited {r.returncode}:\n{tail}")
    return r.stdout


class _Runner:
    def __init__(self, out: Path, profile: str, say: _Say) -> None:
        self.out, self.profile, self.say = out, profile, say
        self.plants = plant_args(profile, RATE_HZ, random_seed=DEMO_ACTUATOR_SEED)

    def run(self, name: str, mode_lines: str, reference: str, duration_s: float | None, expected_s: float) -> Path:
        """One ``piezolin run`` against a fresh plant; the record's path."""
        cfg, rec = self.out / f"{name}.toml", self.out / f"{name}.npz"
        with PlantProcess(*self.plants, max_seconds=expected_s * 3 + 300) as plant:
            cfg.write_text(config_text(plant.port, self.profile, RATE_HZ, mode_lines, reference))
            extra = ["--duration", f"{duration_s:g}"] if duration_s is not None else []
            _piezolin(["run", str(cfg), "--quiet", "--record", str(rec), *extra], expected_s * 3 + 120, name)
        self.say(f"{name}: {expected_s:g} s recorded")
        return rec

    def calibrate(self, hold_s: float) -> str:
        from piezolin.calibration import duration_s

        cfg = self.out / "calibration.toml"
        expected = duration_s(hold_s)
        with PlantProcess(*self.plants, max_seconds=expected * 3 + 300) as plant:
            cfg.write_text(config_text(plant.port, self.profile, RATE_HZ, 'mode = "voltage"',
                                       'kind = "sine"\namp = 0.0\nfreq_hz = 0.0'))
            text = _piezolin(["calibrate", str(cfg), "--out", str(self.out / "complete.toml"), "--hold-s",
                              f"{hold_s:g}", "--plot", str(self.out / "calibration.png")],
                             expected * 3 + 180, "calibration")
        self.say(f"calibration: {expected:.0f} s recorded, complete model identified")
        return text

    def mode_runs(self, mode: str, schedule: Schedule, sweep_path: Path) -> dict[str, Path]:
        lines = MODES[mode]
        sweep_s = SWEEP_LEAD_S + sum(n / f for f, n in schedule.sweep)
        return {
            "sine": self.run(f"{mode}_sine", lines, f'kind = "sine"\namp = {SINE_UM}\nfreq_hz = {SINE_HZ}',
                             schedule.sine_periods / SINE_HZ, schedule.sine_periods / SINE_HZ),
            "step": self.run(f"{mode}_step", lines, f'kind = "sine"\namp = 0.0\nfreq_hz = 0.0\noffset = {STEP_UM}',
                             schedule.step_s + 1.0, schedule.step_s + 1.0),
            # The file reference ends the run ("reference ended").
            "sweep": self.run(f"{mode}_sweep", lines, f'kind = "file"\npath = "{sweep_path.name}"', None, sweep_s),
        }


#: Rest at 0 µm before the sweep [s]: the record's first reading comes a tick or two after the
#: start, and the first segment must keep all its periods.
SWEEP_LEAD_S = 0.2


def sweep_reference(schedule: Schedule, rate_hz: float = RATE_HZ) -> tuple[np.ndarray, list[tuple[float, int, int]]]:
    """The sweep's reference [µm] and its segments ``(frequency, first tick, end tick)``:
    ``SWEEP_LEAD_S`` at 0, then ``SWEEP_UM`` sines of whole periods, each from 0 and back to 0."""
    lead = int(round(SWEEP_LEAD_S * rate_hz))
    parts, segments, start = [np.zeros(lead)], [], lead
    for f, periods in schedule.sweep:
        n = int(round(periods * rate_hz / f))
        parts.append(SWEEP_UM * np.sin(2 * np.pi * f * np.arange(n) / rate_hz))
        segments.append((f, start, start + n))
        start += n
    return np.concatenate(parts), segments


def sweep_metrics(run: report.Run, segments: list[tuple[float, int, int]],
                  skipped: np.ndarray | None = None) -> dict[str, dict[str, float]]:
    """Per frequency: hysteresis %, phase lag ° and gain over the whole periods after the
    first, and how many of the segment's ticks were skipped (``skipped``: the record's skipped
    tick indices). A skipped tick holds the voltage a tick longer and the actuator's response
    to the jump after it shows in the loop: at 20 Hz one such tick made a 0.8 µm spike."""
    out = {}
    lead = int(run.stats.get("reference_lead_ticks", 0))  # the file's sample k is tick k + lead
    for f, a, b in segments:
        a, b = a + lead, b + lead
        sel = (run.index >= a) & (run.index < b)
        m = report.metrics(run.part(sel), f)
        n_skipped = 0 if skipped is None else int(np.count_nonzero((skipped >= a) & (skipped < b)))
        out[f"{f:g}"] = {"hysteresis_percent": m.hysteresis_percent, "phase_lag_deg": m.phase_lag_deg,
                         "gain": m.gain, "max_error_percent_pp": m.max_error_percent_pp,
                         "skipped_ticks": n_skipped}
    return out


def skipped_ticks(path: Path) -> np.ndarray:
    """The indices of the ticks a record's loop skipped."""
    with np.load(path) as z:
        return np.asarray(z["index"][(z["flags"] & record.SKIPPED) != 0], dtype=np.int64)


def step_metrics(run: report.Run) -> dict[str, float]:
    """The held step's error y − yr [µm], averaged over ±``AVERAGE_S``, 1 s and 10 s after the
    step (the run's first tick) and at the end, and the largest |error| from 1 s on (single
    readings: noise included)."""
    t, e, m = run.t_s, run.y_um - run.yr, run.measured

    def at(t0: float) -> float:
        w = m & (np.abs(t - t0) <= AVERAGE_S)
        return float(np.mean(e[w])) if w.any() else math.nan

    end = float(t[m][-1]) - AVERAGE_S
    late = m & (t >= 1.0)
    return {"hold_s": float(t[-1]), "err_at_1s_um": at(1.0), "err_at_10s_um": at(10.0) if end > 10.0 else math.nan,
            "err_at_end_um": at(end), "max_abs_err_from_1s_um": float(np.max(np.abs(e[late])))}


def run_complete(out_dir: Path, schedule: Schedule = FULL, profile: str = profiles.DEFAULT) -> dict[str, Any]:
    profiles.get(profile)  # ProfileError naming an unknown one
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    say = _Say(t0)
    print(f"piezolin demo: complete open-loop compensation, {profile} profile, {RATE_HZ:g} samples/s, plants on "
          f"127.0.0.1 (socketcand); about {schedule.minutes():.1f} minutes",
          file=sys.stderr, flush=True)
    runner = _Runner(out_dir, profile, say)
    ref, segments = sweep_reference(schedule)
    sweep_path = out_dir / "sweep.npy"
    np.save(sweep_path, ref)

    ident = runner.run("identification", 'mode = "voltage"', 'kind = "sine"\namp = 80.0\nfreq_hz = 1.0', 3.25, 3.25)
    u, y = report.voltage_and_readings(report.load_run(ident))
    fit = identify(u, y)  # the hysteresis-only model, identified as the paper's demo does
    fit.save(out_dir / "hysteresis.toml")
    plot_fit(out_dir / "identification.png", u, y, fit)
    if not fit.usable:
        raise RuntimeError("the hysteresis model cannot serve as a compensator: " + "; ".join(fit.problems))
    calibration_text = runner.calibrate(schedule.calibration_hold_s)
    records = {mode: runner.mode_runs(mode, schedule, sweep_path) for mode in MODES}
    runs = {mode: {part: report.load_run(p) for part, p in parts.items()} for mode, parts in records.items()}
    sweep = {mode: sweep_metrics(r["sweep"], segments, skipped_ticks(records[mode]["sweep"])) for mode, r in runs.items()}
    result: dict[str, Any] = {
        "rate_hz": RATE_HZ,
        "profile": profile,
        "schedule": asdict(schedule),
        "models": {"hysteresis": {**model_dict(fit.hysteresis), "nrmse": fit.nrmse},
                   "complete": _complete_model(out_dir / "complete.toml")},
        "true": true_model(),
        "selection": _selection(out_dir / "complete.toml"),
        "sine": {mode: asdict(report.metrics(r["sine"], SINE_HZ)) for mode, r in runs.items()},
        "step_hold": {mode: step_metrics(r["step"]) for mode, r in runs.items()},
        "sweep": sweep,
        "daemon": {mode: report.daemon_summary(r["sweep"]) for mode, r in runs.items()},
        "calibration_report": calibration_text.strip().splitlines(),
        "elapsed_s": time.monotonic() - t0,
    }
    report.plot_loops(out_dir / "loops.png", {m: r["sine"] for m, r in runs.items()}, SINE_HZ)
    plot_step_hold(out_dir / "step_hold.png", {m: r["step"] for m, r in runs.items()})
    plot_sweep(out_dir / "sweep.png", sweep)
    report.plot_lateness(out_dir / "lateness.png", {m: r["sweep"] for m, r in runs.items()})
    (out_dir / "report.json").write_text(json.dumps(result, indent=2, allow_nan=True) + "\n")
    (out_dir / "report.md").write_text(markdown(result))
    return result


def true_model() -> dict[str, Any]:
    """The demo actuator's true hysteresis and input map, as a model file's ``[model]``."""
    from piezolin.sim import Plant

    p = Plant.random_params(DEMO_ACTUATOR_SEED, rate_hz=RATE_HZ)
    return {**model_dict(p["model"]), "input_map": list(p["input_map"]), "lag_tau_s": p["lag_tau_s"],
            "dead_time_s": p["dead_time_s"]}


def _selection(path: Path) -> dict[str, Any]:
    """The model file's ``[selection]``: the family chosen and every family's figures."""
    from piezolin import _toml as tomllib

    return dict(tomllib.loads(path.read_text()).get("selection", {}))


def _complete_model(path: Path) -> dict[str, Any]:
    """The calibrated model as written, with its held-out validation."""
    from piezolin import _toml as tomllib

    d = model_dict(load_model(path))
    validation = tomllib.loads(path.read_text()).get("validation", {})
    return {**d, "validation": validation}


def plot_step_hold(path: Path, runs: dict[str, report.Run]) -> Path:
    """The held step's error against time since the step, per mode (log time)."""
    plt = report.pyplot()
    fig, ax = plt.subplots(figsize=(8, 4.5), constrained_layout=True)
    for mode, run in runs.items():
        m = run.measured & (run.t_s >= 0.01)
        e = run.y_um[m] - run.yr[m]
        # A running mean over ±AVERAGE_S (whole windows only), so that the drift shows
        # through the sensor noise.
        k = max(1, int(2 * AVERAGE_S * run.rate_hz))
        if e.size < k:
            continue
        smooth = np.convolve(e, np.ones(k) / k, mode="valid")
        ax.semilogx(run.t_s[m][k // 2:k // 2 + smooth.size], smooth, lw=1.0, label=mode)
    ax.axhline(0.0, color="0.5", lw=0.6)
    ax.set(xlabel="time since the step [s]", ylabel="y − yr [µm]",
           title=f"{STEP_UM:g} µm step held (mean over ±{AVERAGE_S * 1e3:g} ms)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_sweep(path: Path, sweep: dict[str, dict[str, dict[str, float]]]) -> Path:
    """Hysteresis % and phase lag ° against frequency, per mode."""
    plt = report.pyplot()
    fig, (ax_h, ax_p) = plt.subplots(2, 1, figsize=(8, 6), sharex=True, constrained_layout=True)
    for mode, per_f in sweep.items():
        f = np.array([float(k) for k in per_f])
        h = np.array([max(v["hysteresis_percent"], 1e-3) for v in per_f.values()])
        p = np.array([v["phase_lag_deg"] for v in per_f.values()])
        skipped = np.array([v.get("skipped_ticks", 0) > 0 for v in per_f.values()])
        (line,) = ax_h.loglog(f, h, "-", label=mode)
        ax_p.semilogx(f, p, "-", color=line.get_color())
        for ax, v in ((ax_h, h), (ax_p, p)):  # open markers: a segment with skipped ticks
            ax.plot(f[~skipped], v[~skipped], "o", color=line.get_color())
            ax.plot(f[skipped], v[skipped], "o", mfc="none", color=line.get_color())
    ax_h.set(ylabel="hysteresis [%]", title=f"{SWEEP_UM:g} µm sines (open marker: ticks skipped in that segment)")
    ax_p.set(xlabel="frequency [Hz]", ylabel="phase lag [°]")
    for ax in (ax_h, ax_p):
        ax.grid(True, which="both", alpha=0.3)
    ax_h.legend()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def markdown(r: dict[str, Any]) -> str:
    modes = list(r["sine"])
    head = "| | " + " | ".join(modes) + " |\n| --- |" + " --- |" * len(modes)

    def rows(table: dict[str, dict[str, float]], spec: list[tuple[str, str, str]]) -> list[str]:
        """One markdown row per ``(label, key, format)``, a column per mode."""
        return [f"| {label} | " + " | ".join("–" if not math.isfinite(v := table[m][key]) else format(v, fmt)
                                             for m in modes) + " |" for label, key, fmt in spec]

    s, st, sw = r["sine"], r["step_hold"], r["sweep"]
    freqs = list(sw[modes[0]])
    cm = r["models"]["complete"]
    v = cm.get("validation", {})
    sel = r.get("selection", {})
    lines = [
        "# piezolin demo: complete open-loop compensation",
        "",
        f"Simulated amplifier and actuator (`piezolin plant --random {DEMO_ACTUATOR_SEED}`: a random actuator "
        "as real stacks are, with a field-dependent gain, loops asymmetric about their centre line, irregular "
        "creep, a lag, a dead time and sensor noise), each run the real daemon over socketcand against a fresh "
        f"plant at {r['rate_hz']:g} samples/s ({r['profile']} profile).",
        "",
        "## Models",
        "",
        f"- **hysteresis**: the paper's Bouc-Wen identified from an 80 V sine at 1 Hz (the paper's way; "
        f"`identification.png`), NRMSE {r['models']['hysteresis']['nrmse']:.3g}.",
        f"- **complete**: `piezolin calibrate` chose the {sel.get('chosen', '?')} family by validation "
        f"(table below), creep holds of {r['schedule']['calibration_hold_s']:g} s; "
        f"`calibration.png`): lag {1e3 * cm.get('lag_tau_s', 0.0):.3g} ms, "
        f"{len(cm.get('creep', {}).get('tau_s', []))} creep modes; held-out validation RMSE "
        f"{v.get('rmse_um', math.nan):.3g} µm of a {v.get('span_um', math.nan):.3g} µm span.",
        "",
        "| family | validation RMSE µm | largest error µm | margin µm/V | ns/sample |",
        "| --- | --- | --- | --- | --- |",
        *[f"| {fam}{' (chosen)' if fam == sel.get('chosen') else ''} | {f.get('validation_rmse_um', math.nan):.3g} | "
          f"{f.get('validation_max_error_um', math.nan):.3g} | {f.get('margin_um_per_v', math.nan):.3g} | "
          f"{f.get('cost_ns_per_sample', math.nan):.0f} |" for fam, f in sel.items() if isinstance(f, dict)],
        "",
        f"## {SINE_UM:g} µm sine at {SINE_HZ:g} Hz — `loops.png`",
        "",
        head,
        *rows(s, [("hysteresis %", "hysteresis_percent", ".3g"), ("phase lag °", "phase_lag_deg", ".3g"),
                  ("gain", "gain", ".4f"), ("RMSE µm", "rmse_um", ".3g"),
                  ("largest error % of p-p", "max_error_percent_pp", ".3g")]),
        "",
        f"## {STEP_UM:g} µm step held {r['schedule']['step_s']:g} s — `step_hold.png`",
        "",
        head,
        *rows(st, [("error at 1 s µm", "err_at_1s_um", ".3g"), ("error at 10 s µm", "err_at_10s_um", ".3g"),
                   ("error at the end µm", "err_at_end_um", ".3g"),
                   ("largest |error| from 1 s µm", "max_abs_err_from_1s_um", ".3g")]),
        "",
        f"## Sweep of {SWEEP_UM:g} µm sines — `sweep.png`",
        "",
        "| Hz | " + " | ".join(f"{m} hysteresis % / largest error % p-p / lag °" for m in modes) + " |",
        "| --- |" + " --- |" * len(modes),
        *[f"| {f} | " + " | ".join(f"{sw[m][f]['hysteresis_percent']:.3g} / {sw[m][f]['max_error_percent_pp']:.3g}"
                                   f" / {sw[m][f]['phase_lag_deg']:.3g}"
                                   + (f" ({sw[m][f]['skipped_ticks']} skipped)" if sw[m][f]["skipped_ticks"] else "")
                                   for m in modes) + " |" for f in freqs],
        "",
        "A segment marked skipped had ticks the loop skipped (a loaded machine); the actuator's "
        "response to the voltage jump after each shows in its loop.",
        "",
        "## Daemon (sweep runs) — `lateness.png`",
        "",
        *[f"- {m}: {d['ticks']} ticks, {d['missed_ticks']} missed, tick lateness p99 {d['lateness_p99_us']:.0f} µs"
          for m, d in r["daemon"].items()],
        "",
    ]
    return "\n".join(lines)


def format_summary(r: dict[str, Any]) -> str:
    modes = list(r["sine"])
    s, st, sw = r["sine"], r["step_hold"], r["sweep"]
    freqs = list(sw[modes[0]])
    worst = {m: max(sw[m][f]["hysteresis_percent"] for f in freqs) for m in modes}
    lines = [f"piezolin demo, complete open-loop compensation ({r['elapsed_s']:.0f} s):",
             f"  {'':30}" + "".join(f"{m:>15}" for m in modes),
             f"  {'1 Hz sine: hysteresis %':30}" + "".join(f"{s[m]['hysteresis_percent']:15.3g}" for m in modes),
             f"  {'1 Hz sine: phase lag °':30}" + "".join(f"{s[m]['phase_lag_deg']:15.3g}" for m in modes),
             f"  {'1 Hz sine: largest error % p-p':30}"
             + "".join(f"{s[m]['max_error_percent_pp']:15.3g}" for m in modes),
             f"  {'step held: error at end µm':30}" + "".join(f"{st[m]['err_at_end_um']:15.3g}" for m in modes),
             f"  {'step held: max |error| µm':30}" + "".join(f"{st[m]['max_abs_err_from_1s_um']:15.3g}" for m in modes),
             f"  {f'sweep {freqs[0]}-{freqs[-1]} Hz: worst hyst. %':30}" + "".join(f"{worst[m]:15.3g}" for m in modes)]
    return "\n".join(lines)
