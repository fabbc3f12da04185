"""Issue 10's goals for the complete open-loop compensator, measured offline on the simulated
plant (no daemon, so no timing effects): ``python bench/openloop_goals.py [--quick]``.

1. The default plant with an 800 Hz, ζ = 0.02 bending mode is driven at 10 kHz with
   ``calibration_signal`` and the complete model identified from its sensor readings
   (``identify(..., creep=True, dynamics=True, creep_tail_s=CREEP_TAIL_S)``), as
   ``piezolin calibrate`` does (``--no-tail``: the creep only as far as the holds show it).
2. With that model (and, for comparison, its hysteresis part alone):
   - a 60 µm step, commanded over 2 ms (a raised cosine: within the amplifier's slew, which
     the daemon's slew limit would otherwise enforce), held 600 s: the largest |error| from
     1 s after the step to its end;
   - sines at 60 µm from 0.01 to 50 Hz: hysteresis % and phase lag ° over whole periods after
     the first;
   - a 10 µm step in one sample: residual vibration (peak-to-peak) from 5 ms to 200 ms after
     it, in % of the step, with the bending frequency right and mis-identified by ±10 %, on
     the plant without sensor noise (whose 10 nm RMS alone spans about 0.6 % of the step).

``--quick`` holds the step 60 s and skips the 0.01 Hz sine.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

import piezolin as pl
from piezolin.identification import CREEP_TAIL_S
from piezolin.sim import Plant

FS = 10_000.0
MODE = (800.0, 0.02)


def plant(noise: bool = True) -> Plant:
    return Plant(bending=MODE, seed=7, **({} if noise else {"noise_um": 0.0}))


def run(model: pl.BoucWen | pl.Model, yr: np.ndarray, noise: bool = True) -> np.ndarray:
    """The plant's readings for reference ``yr`` compensated with ``model`` (preview)."""
    comp = pl.Compensator(model, u_min=-80.0, u_max=80.0, fs=FS) if isinstance(model, pl.Model) else \
        pl.Compensator(model, u_min=-80.0, u_max=80.0)
    return plant(noise).run(comp.compensate(yr), FS)


def step_hold(models: dict[str, pl.BoucWen | pl.Model], hold_s: float) -> dict[str, dict[str, float]]:
    pre = int(0.5 * FS)
    edge = 0.5 * (1 - np.cos(np.linspace(0, np.pi, int(0.002 * FS))))
    yr = np.concatenate((np.zeros(pre), 60.0 * edge, np.full(int(hold_s * FS), 60.0)))
    out = {}
    for name, m in models.items():
        y = run(m, yr)
        e = y - yr
        after = pre + int(1.0 * FS)
        out[name] = {"max_abs_err_from_1s_um": float(np.max(np.abs(e[after:]))),
                     "err_at_1s_um": float(np.mean(e[after - 50:after + 50])),
                     "err_at_end_um": float(np.mean(e[-1000:]))}
    return out


def sweep(models: dict[str, pl.BoucWen | pl.Model], freqs: list[float]) -> dict[str, dict[str, dict[str, float]]]:
    out: dict[str, dict[str, dict[str, float]]] = {name: {} for name in models}
    for f in freqs:
        periods = 3 if f < 0.1 else 4
        n = int(round(periods * FS / f))
        yr = 60.0 * np.sin(2 * np.pi * f * np.arange(n) / FS)
        # Whole periods after the first and before the last (preview repeats the last sample).
        last = slice(int(round(FS / f)), n - int(round(FS / f)))
        for name, m in models.items():
            y = run(m, yr)
            out[name][f"{f:g}"] = {"hysteresis_percent": pl.hysteresis_percent(yr[last], y[last]),
                                   "phase_lag_deg": pl.phase_lag_deg(yr[last], y[last], FS, f)}
    return out


def vibration(model: pl.Model) -> dict[str, float]:
    out = {}
    yr = np.r_[np.zeros(1000), np.full(2000, 10.0)]
    for label, scale in (("exact", 1.0), ("-10%", 0.9), ("+10%", 1.1)):
        assert model.bending is not None
        f, z = model.bending
        m = pl.Model(model.hysteresis, creep=model.creep, lag_tau_s=model.lag_tau_s, bending=(f * scale, z))
        y = run(m, yr, noise=False)
        tail = y[1000 + int(0.005 * FS):]
        out[label] = float(100 * np.ptp(tail - np.mean(tail[-500:])) / 10.0)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--no-tail", action="store_true", help="no extrapolation of the creep law")
    args = ap.parse_args()
    t0 = time.monotonic()
    u = pl.calibration_signal(FS, 80.0, step_v=5.0)
    y = plant().run(u, FS)
    fit = pl.identify(u, y, fs=FS, creep=True, dynamics=True, step_max_v=5.0,
                      creep_tail_s=None if args.no_tail else CREEP_TAIL_S)
    print(fit.report())
    model = fit.model
    assert isinstance(model, pl.Model)
    # The hysteresis part alone, as a Model (any family compensates through one).
    models: dict[str, pl.BoucWen | pl.Model] = {"hysteresis_only": pl.Model(model.hysteresis,
                                                                            input_map=model.input_map),
                                                "complete": model}
    hold = 60.0 if args.quick else 600.0
    freqs = [0.1, 1.0, 5.0, 10.0, 20.0, 50.0] if args.quick else [0.01, 0.1, 1.0, 5.0, 10.0, 20.0, 50.0]
    result = {"identified": fit.to_dict(), "step_hold": {"hold_s": hold, **step_hold(models, hold)},
              "sweep": sweep(models, freqs), "residual_vibration_percent": vibration(model),
              "elapsed_s": time.monotonic() - t0}
    print(json.dumps({k: v for k, v in result.items() if k != "identified"}, indent=1))


if __name__ == "__main__":
    main()
