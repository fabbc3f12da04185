"""``piezolin demo --paper``: the paper's experiment end to end on the simulated actuator.

1. for each run ``piezolin plant`` starts as its own process on a free 127.0.0.1 port, its node
   the chosen link profile's (``piezolin.profiles``);
2. identification run: the daemon in ``voltage`` mode drives an 80 V sine for 3 periods;
3. identification on that record → ``params.toml`` and the fit plot (the paper's Fig. 4);
4. tracking runs with an 80 µm sine: ``uncompensated`` (U = yr/dp) and ``compensated`` with
   the identified model;
5. ``report.md``, ``report.json`` and figures (Figs. 5a and 5b, the tick-lateness histogram).

The plant processes are always stopped, on success, error or Ctrl-C.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from piezolin import config, daemon, profiles, report
from piezolin.demo.runs import Progress, config_text, plant_args
from piezolin._native import BoucWen
from piezolin.identification import identify, plot_fit
from piezolin.model_file import model_dict
from piezolin.sim.process import PlantProcess

AMPLITUDE_V = 80.0
AMPLITUDE_UM = 80.0
PAPER = {"uncompensated": {"hysteresis_percent": 56.0, "phase_lag_deg": 16.0},
         "compensated": {"hysteresis_percent": 0.0, "phase_lag_deg": 3.0}}


def _daemon_run(out: Path, name: str, plants: list[str], rate: float, mode: str, model: str, amp: float,
                freq: float, periods: float, profile: str) -> Path:
    """One daemon run against a plant of its own: the runs do not inherit each other's creep
    (a plant process's node may outlive its clients, as a powered module does, and so would
    its plant)."""
    cfg_path = out / f"{name}.toml"
    duration = periods / freq
    prog = Progress(name, duration)
    with PlantProcess(*plants) as plant:
        cfg_path.write_text(config_text(plant.port, profile, rate, f'mode = "{mode}"\n{model}',
                                        f'kind = "sine"\namp = {amp}\nfreq_hz = {freq}'))
        outcome = daemon.run(config.load(cfg_path), duration_s=duration, record_path=str(out / f"{name}.npz"),
                             progress=prog)
    prog.done(outcome)
    if outcome.exit_code != 0:
        raise RuntimeError(f"{name} run failed: {outcome.reason}")
    return out / f"{name}.npz"


def run_paper(out_dir: Path, frequency_hz: float = 1.0, ideal_plant: bool = False, rate_hz: float = 1000.0,
              periods: float = 3.0, profile: str = profiles.DEFAULT) -> dict[str, Any]:
    profiles.get(profile)  # ProfileError naming an unknown one
    if not (0 < frequency_hz <= 5.0):
        raise ValueError(f"frequency must be in (0, 5] Hz (the static model's band), got {frequency_hz}")
    if periods < 2:
        raise ValueError(f"periods must be >= 2 (the first one settles), got {periods}")
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    plants = plant_args(profile, rate_hz, ideal_plant)
    print(f"piezolin demo: plant on 127.0.0.1 (socketcand){' (ideal)' if ideal_plant else ''}, {profile} profile, "
          f"{frequency_hz:g} Hz, {rate_hz:g} samples/s", file=sys.stderr)
    ident = _daemon_run(out_dir, "identification", plants, rate_hz, "voltage", "", AMPLITUDE_V, frequency_hz,
                        periods + 0.25, profile)
    # The voltage the actuator had (a skipped tick's reference was never sent), and each
    # reading at the tick whose end it was sampled at (none is interpolated).
    u, y = report.voltage_and_readings(report.load_run(ident))
    fit = identify(u, y)
    fit.save(out_dir / "params.toml")
    plot_fit(out_dir / "fig4_identification.png", u, y, fit)
    if not fit.usable:  # the verdict `piezolin identify` gives: invertible and a close fit
        raise RuntimeError("the identified model cannot serve as a compensator: " + "; ".join(fit.problems))
    m = fit.hysteresis
    assert isinstance(m, BoucWen)  # the paper's experiment: its static Bouc-Wen model
    model_toml = 'file = "params.toml"'
    runs = {}
    for mode in ("uncompensated", "compensated"):
        path = _daemon_run(out_dir, mode, plants, rate_hz, mode, model_toml, AMPLITUDE_UM, frequency_hz, periods,
                           profile)
        runs[mode] = report.load_run(path)
    true_model_ = true_model()
    result: dict[str, Any] = {
        "frequency_hz": frequency_hz,
        "profile": profile,
        "identified": {"dp": m.dp, "a": m.a, "b": m.b, "gamma": m.gamma, "nrmse": fit.nrmse},
        "true": true_model_,
        **{mode: asdict(report.metrics(run, frequency_hz)) for mode, run in runs.items()},
        "daemon": report.daemon_summary(runs["compensated"]),
        "elapsed_s": time.monotonic() - t0,
    }
    report.plot_loops(out_dir / "fig5a_loops.png", runs, frequency_hz)
    report.plot_tracking(out_dir / "fig5b_tracking.png", runs, frequency_hz)
    report.plot_lateness(out_dir / "lateness.png", runs)
    (out_dir / "report.json").write_text(json.dumps(result, indent=2) + "\n")
    (out_dir / "report.md").write_text(markdown(result))
    return result


def true_model() -> dict[str, Any]:
    """The plant's true hysteresis parameters (the same with or without --ideal-plant), with its
    family (the model file's name) unless the paper's."""
    from piezolin.sim import Plant

    return model_dict(Plant().true_model)


def markdown(r: dict[str, Any]) -> str:
    u, c, i, t, d = r["uncompensated"], r["compensated"], r["identified"], r["true"], r["daemon"]
    lines = [
        f"# piezolin demo: the paper's experiment at {r['frequency_hz']:g} Hz",
        "",
        "Simulated amplifier and cantilever (`piezolin plant`), driven by the real daemon over socketcand, "
        f"{r.get('profile', profiles.DEFAULT)} profile: {profiles.get(r.get('profile', profiles.DEFAULT)).description}.",
        "",
        "## Identification (80 V sine, 3 periods) — Fig. 4: `fig4_identification.png`",
        "",
        "| parameter | identified | plant's true value |",
        "| --- | --- | --- |",
        *[f"| {k} | {i[k]:.5g} | {t[k]:.5g} |" for k in ("dp", "a", "b", "gamma")],
        f"| NRMSE | {i['nrmse']:.3g} | |",
        "",
        "## Tracking an 80 µm sine — Fig. 5a `fig5a_loops.png`, Fig. 5b `fig5b_tracking.png`",
        "",
        "| metric | uncompensated | compensated | paper (uncompensated → compensated) |",
        "| --- | --- | --- | --- |",
        f"| hysteresis % | {u['hysteresis_percent']:.2f} | {c['hysteresis_percent']:.3f} | 56 % → completely removed |",
        f"| phase lag ° | {u['phase_lag_deg']:.2f} | {c['phase_lag_deg']:.3f} | 16° → 3° |",
        f"| gain | {u['gain']:.4f} | {c['gain']:.4f} | 1 |",
        f"| RMSE µm | {u['rmse_um']:.3f} | {c['rmse_um']:.3f} | |",
        f"| max error µm | {u['max_error_um']:.3f} | {c['max_error_um']:.3f} | |",
        f"| max error % of p-p | {u['max_error_percent_pp']:.2f} | {c['max_error_percent_pp']:.3f} | |",
        "",
        "## Daemon (compensated run) — `lateness.png`",
        "",
        f"{d['rate_hz']:g} Hz, {d['ticks']} ticks, {d['missed_ticks']} missed (skipped and recorded), "
        f"tick lateness p99 {d['lateness_p99_us']:.0f} µs.",
        "",
    ]
    return "\n".join(lines)


def format_summary(r: dict[str, Any]) -> str:
    u, c = r["uncompensated"], r["compensated"]
    return (
        f"piezolin demo at {r['frequency_hz']:g} Hz, {r.get('profile', profiles.DEFAULT)} profile ({r['elapsed_s']:.0f} s):\n"
        f"  identified dp={r['identified']['dp']:.4g} a={r['identified']['a']:.4g} b={r['identified']['b']:.4g} "
        f"gamma={r['identified']['gamma']:.4g} (NRMSE {r['identified']['nrmse']:.2g})\n"
        f"  {'':14}{'hysteresis %':>14}{'phase lag °':>13}{'gain':>9}{'RMSE µm':>10}\n"
        f"  {'uncompensated':14}{u['hysteresis_percent']:14.2f}{u['phase_lag_deg']:13.2f}{u['gain']:9.4f}{u['rmse_um']:10.3f}\n"
        f"  {'compensated':14}{c['hysteresis_percent']:14.3f}{c['phase_lag_deg']:13.3f}{c['gain']:9.4f}{c['rmse_um']:10.3f}\n"
        f"  (paper: 56 % → removed, 16° → 3°)"
    )
