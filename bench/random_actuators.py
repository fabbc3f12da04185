"""Issue 20's goals on random actuators, offline (no daemon, no bus), along ``piezolin
calibrate``'s path: ``python bench/random_actuators.py [--draws 20] [--rate-hz 10000]
[--hold-s 20] [--hold-test-s 60] [--first-seed 0] [--symmetric] [--hysteresis {plays,generalized-bouc-wen}]
[--no-dead-time] [--flat-gain]`` (``--no-dead-time``: as ``calibrate --no-dead-time``;
``--flat-gain``: ``Compensator(..., flat_gain=True)``).

For each seed, ``Plant.random_params(seed, rate_hz=fs)`` is the actuator (``Plant(**p)`` is
the same actuator every time, its noise included: the noise seed is ``p["seed"]``). It is
driven with ``calibration_signal(fs, 75 V, step_v=5 V, hold_s)`` and identified as
``calibrate`` does (``identify(..., creep=True, dynamics=True, model="auto",
voltage_range_v=(-75, 75))``, validated on the last ``VALIDATION_S``; the time is
``process_time``, goal ≤ 2 min on one core; ``NoUsableModel`` or another ``InputError`` is a
refusal). Then, with ``Compensator(fit.model, u_min=-75, u_max=75, fs=fs)`` at rest and a fresh
plant per test, readings taken relative to rest (minus ``fit.offset``, as the daemon takes the
calibrated ``sensor_offset_um`` off):

- sines at 0.1, 1 and 10 Hz about 0 and at 1 Hz about ±40 µm: the largest |y − yr| in % of
  the reference's peak-to-peak (goal ≤ 1 %) and the loop width ``hysteresis_percent`` over
  whole periods after the first and before the last (preview repeats the last sample). The
  amplitudes come from the reach [lo, hi] the plant showed over the calibration's first 1 Hz,
  ±75 V sine: about 0, 0.8·min(hi, −lo); about ±40 µm, min(0.9·hi − 40, −40 − 0.9·lo, 40);
- beside each loop width (``w``) the same of the readings averaged over the measured periods
  (``a``): the loop width is the readings' spread at each level, so the sensor's noise (1–20 nm)
  widens it, by up to 0.25 % at 40 µm; averaged over the periods, the compensator's own loop;
- holds at ±50 µm for ``--hold-test-s`` (60 s) after a 0.5 s raised-cosine ramp: the largest
  |y − yr| over the hold [µm] (goal ≤ 0.25 µm; over 600 s on symmetric actuators ≤ 0.1 µm), of
  the readings (``h``) and of their 10 ms moving average (``m``, ``HOLD_AVERAGE_S``); "reach"
  when 50 µm is beyond 0.9 of the reach;
- ``--symmetric``: loop widths at 20 and 50 Hz about 0 (goals ≤ 0.15 % and ≤ 0.4 %), at an
  amplitude of at most 40 µm (``FAST_AMP_UM``): at 0.8 of the reach the inverse of a 3 ms lag
  asks more at 50 Hz than the ±75 V limits, and a clipped sine measures the limits; ``50r``
  the 50 Hz sine started within a three-period raised-cosine envelope, measured after it.

``random_params`` draws only asymmetric hysteresis, so ``--symmetric`` replaces its model by the
paper's Bouc-Wen (dp 1.6, a 0.9, b 0.008, γ 0.008, n 1) scaled to the same static span over
±75 V (dp, a ×k, γ /k) and drops its input map; the rest of the draw stays.
"""

from __future__ import annotations

import argparse
from collections import Counter
import math
import time
from typing import Any

import numpy as np
import numpy.typing as npt

import piezolin as pl
from accuracy import PAPER, sine
from piezolin._native import Plant
from piezolin.calibration import REST_S

FloatArray = npt.NDArray[np.float64]
U_MAX = 75.0
STEP_V = 5.0
#: The holds' readings are also averaged over this long [s] (noise of 20 nm falls to 2 nm).
HOLD_AVERAGE_S = 0.01
#: The largest amplitude of the 20 and 50 Hz sines [µm].
FAST_AMP_UM = 40.0
SINES = [("0.1", 0.1, 0.0), ("1", 1.0, 0.0), ("10", 10.0, 0.0), ("+40", 1.0, 40.0), ("-40", 1.0, -40.0)]
#: ``--symmetric``'s fast sines about 0: (name, frequency [Hz], periods of raised-cosine envelope).
FAST_SINES = [("20", 20.0, 0), ("50", 50.0, 0), ("50r", 50.0, 3)]
GOALS = {"err": (1.0, "%pp"), "hold": (0.25, "µm"), "hold600": (0.1, "µm"), "w20": (0.15, "%"), "w50": (0.4, "%"), "w50r": (0.4, "%"), "id_s": (120.0, "s")}


def symmetric(p: dict[str, Any], fs: float) -> dict[str, Any]:
    """``p`` with the paper's Bouc-Wen scaled to its static span over ±75 V, and no input map."""
    u = sine(U_MAX, 1.0, fs, 2)
    span = np.ptp(pl.Model(p["model"], input_map=p["input_map"]).simulate(u, fs))
    k = float(span / np.ptp(pl.BoucWen(**PAPER).simulate(u)))
    model = pl.BoucWen(dp=PAPER["dp"] * k, a=PAPER["a"] * k, b=PAPER["b"], gamma=PAPER["gamma"] / k)
    return {**p, "model": model, "input_map": None}


def ramp_in(level: float, fs: float) -> FloatArray:
    return level * 0.5 * (1 - np.cos(np.linspace(0, np.pi, int(0.5 * fs))))


def track(p: dict[str, Any], comp: pl.Compensator, fit: pl.Fit, yr: FloatArray, fs: float,
          counts: Counter[str]) -> FloatArray:
    """The plant's readings relative to rest for reference ``yr`` [µm], from rest. As the
    daemon does (``RtLoop.lead_ticks``), ``yr`` begins the preview's samples (rounded up) into
    the run, its first sample held until then, so that the compensator sees its start coming.
    The run's clipped samples and faults are added to ``counts`` (``reset`` clears the
    compensator's own)."""
    comp.reset()
    lead = comp.lead_samples
    led = np.concatenate((np.full(lead, yr[0]), yr))
    u = comp.compensate(led)
    counts.update(clip=comp.clipped, faults=comp.faults)
    return (Plant(**p).run(u, fs) - fit.offset)[lead:]


def sine_test(p: dict[str, Any], comp: pl.Compensator, fit: pl.Fit, fs: float, f: float, amp: float,
              centre: float, counts: Counter[str], envelope_periods: int = 0) -> tuple[float, float, float]:
    """(largest |error| in % of p-p, loop width %, loop width % of the readings averaged over
    the periods) of a sine of ``amp`` about ``centre``, started at full amplitude
    (``envelope_periods``: within a raised-cosine envelope over that many periods, measured
    after it). The loop width takes the spread of the readings at each level, so the sensor's
    noise widens it (by about 0.1–0.25 % at 40 µm with 10–20 nm of noise); averaged over the
    periods, what is left is the compensator's."""
    periods = 4 if f <= 1 else int(2 * f)
    n_period = int(round(fs / f))
    head = ramp_in(centre, fs) if centre else np.zeros(0)
    wave = sine(amp, f, fs, periods)
    n_env = envelope_periods * n_period
    wave[:n_env] *= 0.5 - 0.5 * np.cos(np.linspace(0, np.pi, n_env))
    yr = np.concatenate((head, centre + wave))
    y = track(p, comp, fit, yr, fs, counts)
    s = slice(head.size + max(n_period, n_env), yr.size - n_period)
    s = slice(s.start, s.stop - (s.stop - s.start) % n_period)  # whole periods, to average them
    _, largest, _ = pl.tracking_error(yr[s], y[s])
    averaged = y[s].reshape(-1, n_period).mean(axis=0)
    return (100 * largest / float(np.ptp(yr[s])), pl.hysteresis_percent(yr[s], y[s]),
            pl.hysteresis_percent(yr[s][:n_period], averaged))


def hold_test(p: dict[str, Any], comp: pl.Compensator, fit: pl.Fit, fs: float, level: float,
              duration_s: float, counts: Counter[str]) -> tuple[float, float]:
    """The largest |error| [µm] over a hold at ``level`` for ``duration_s``, of the readings
    and of their ``HOLD_AVERAGE_S`` moving average (the sensor's noise taken out)."""
    head = ramp_in(level, fs)
    yr = np.concatenate((head, np.full(int(duration_s * fs), level)))
    err = track(p, comp, fit, yr, fs, counts)[head.size:] - level
    n = int(round(HOLD_AVERAGE_S * fs))
    averaged = np.convolve(err, np.full(n, 1.0 / n), mode="valid")
    return float(np.max(np.abs(err))), float(np.max(np.abs(averaged)))


def draw(seed: int, args: argparse.Namespace) -> dict[str, Any]:
    fs = args.rate_hz
    p = Plant.random_params(seed, rate_hz=fs, hysteresis=args.hysteresis)
    kind = {"PrandtlIshlinskii": "PI", "GeneralizedBoucWen": "GBW"}[type(p["model"]).__name__]
    if args.symmetric:
        p, kind = symmetric(p, fs), "BW"
    row: dict[str, Any] = {"seed": seed, "kind": kind, "td": p["dead_time_s"] * fs, "lag": p["lag_tau_s"] * 1e3}
    u = pl.calibration_signal(fs, U_MAX, step_v=STEP_V, hold_s=args.hold_s)
    y = Plant(**p).run(u, fs)
    t0 = time.process_time()
    try:
        fit = pl.identify(u, y, fs=fs, creep=True, dynamics=True, model="auto", voltage_range_v=(-U_MAX, U_MAX),
                          dead_time=args.dead_time)
    except (pl.InputError, pl.IdentificationError) as e:
        return {**row, "id_s": time.process_time() - t0, "refused": str(e)}
    row["id_s"] = time.process_time() - t0
    model = fit.model
    assert isinstance(model, pl.Model) and fit.selection is not None
    row.update(family=fit.selection.chosen.family, td_fit=model.dead_time_s * fs, lag_fit=(model.lag_tau_s or 0) * 1e3)
    rest = int(REST_S * fs)
    first = y[rest:rest + int(3 * fs)] - np.mean(y[:rest])
    lo, hi = float(np.min(first)), float(np.max(first))
    a0, a40 = 0.8 * min(hi, -lo), min(0.9 * hi - 40, -40 - 0.9 * lo, 40.0)
    row.update(a0=a0, a40=a40)
    comp = pl.Compensator(model, u_min=-U_MAX, u_max=U_MAX, fs=fs, flat_gain=args.flat_gain)
    tests = [(name, f, centre, a40 if centre else a0, 0) for name, f, centre in SINES]
    if args.symmetric:
        tests += [(name, f, 0.0, min(a0, FAST_AMP_UM), envelope) for name, f, envelope in FAST_SINES]
    counts: Counter[str] = Counter()
    for name, f, centre, amp, envelope in tests:
        not_run = (math.nan, math.nan, math.nan)
        row[f"e{name}"], row[f"w{name}"], row[f"a{name}"] = (
            sine_test(p, comp, fit, fs, f, amp, centre, counts, envelope) if amp > 0 else not_run)
    for level in (50.0, -50.0):
        reachable = 0.9 * lo < level < 0.9 * hi
        row[f"h{level:+.0f}"], row[f"m{level:+.0f}"] = (hold_test(p, comp, fit, fs, level, args.hold_test_s, counts)
                                                        if reachable
                                                        else (math.nan, math.nan))
    row["clip"], row["faults"] = counts["clip"], counts["faults"]
    return row


def columns(symmetric: bool) -> list[tuple[str, str]]:
    sines = [n for n, _, _ in SINES] + ([n for n, _, _ in FAST_SINES] if symmetric else [])
    return ([("e" + n, "6.3f") for n in sines] + [("w" + n, "6.3f") for n in sines]
            + [("a" + n, "6.3f") for n in sines] + [("h+50", "6.3f"), ("h-50", "6.3f"), ("m+50", "6.3f"),
                                                    ("m-50", "6.3f")])


def goal(column: str, args: argparse.Namespace) -> tuple[float, str] | None:
    """The goal a column is judged by: the loop width's for its averaged loop (``a``), the
    hold's for both hold columns (``h``, ``m``: over 600 s on symmetric actuators, its own)."""
    kind, name = column[0], column[1:]
    hold = "hold600" if args.symmetric and args.hold_test_s >= 600 else "hold"
    return GOALS.get({"e": "err", "h": hold, "m": hold, "a": "w" + name}.get(kind, column))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--draws", type=int, default=20)
    ap.add_argument("--rate-hz", type=float, default=10_000.0)
    ap.add_argument("--hold-s", type=float, default=20.0, help="the calibration's creep holds [s]")
    ap.add_argument("--hold-test-s", type=float, default=60.0, help="the ±50 µm holds tested [s]")
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--symmetric", action="store_true", help="the paper's symmetric Bouc-Wen, scaled")
    ap.add_argument("--hysteresis", choices=["plays", "generalized-bouc-wen"], default=None)
    ap.add_argument("--flat-gain", action="store_true", help="Compensator(..., flat_gain=True)")
    ap.add_argument("--dead-time", action=argparse.BooleanOptionalAction, default=True,
                    help="fit the dead time with the lag (default; --no-dead-time as calibrate --no-dead-time)")
    args = ap.parse_args()
    cols = columns(args.symmetric)
    print(f"{args.draws} draws from seed {args.first_seed}, {args.rate_hz:g} Hz, holds {args.hold_s:g} s; "
          "e: largest |error| % of p-p, w: loop width %, a: loop width % of the readings averaged over the "
          f"periods, h / m: largest |error| over a {args.hold_test_s:g} s hold µm, of the readings / of their 10 ms average; "
          "a0/a40: sine amplitudes about 0 / ±40 µm")
    print(f"{'seed':>4} {'kind':4} {'td':>5} {'lag':>5} {'family':20} {'td_fit':>6} {'lagfit':>6} {'id_s':>6} "
          f"{'a0':>6} {'a40':>6} " + " ".join(f"{c:>6}" for c, _ in cols))
    rows = []
    for seed in range(args.first_seed, args.first_seed + args.draws):
        r = draw(seed, args)
        rows.append(r)
        head = f"{r['seed']:4} {r['kind']:4} {r['td']:5.2f} {r['lag']:5.2f} "
        if "refused" in r:
            print(head + f"REFUSED after {r['id_s']:.0f} s: {r['refused']}", flush=True)
            continue
        cells = " ".join("reach".rjust(6) if c[0] in "hm" and math.isnan(r[c]) else f"{r[c]:{fmt}}"
                         for c, fmt in cols)
        extra = f"  clipped {r['clip']} faults {r['faults']}" if r["clip"] or r["faults"] else ""
        print(head + f"{r['family']:20} {r['td_fit']:6.2f} {r['lag_fit']:6.3f} {r['id_s']:6.1f} "
              f"{r['a0']:6.1f} {r['a40']:6.1f} " + cells + extra, flush=True)
    ok = [r for r in rows if "refused" not in r]
    print(f"\nrefusals: {len(rows) - len(ok)} of {len(rows)} (goal 0)")
    families = [r["family"] for r in ok]
    print("families chosen: " + ", ".join(f"{f} {families.count(f)}" for f in sorted(set(families))))
    for c, _ in [("id_s", "")] + cols:
        v = np.array([r[c] for r in ok], dtype=float)
        g = goal(c, args)
        if v.size == 0 or np.all(np.isnan(v)):
            continue
        worst = int(np.nanargmax(v))
        beside = f"goal ≤ {g[0]:g} {g[1]}" if g else ""
        print(f"  {c:6} median {np.nanmedian(v):8.3f}  worst {v[worst]:8.3f} (seed {ok[worst]['seed']})  "
              f"{beside}  [{int(np.sum(np.isnan(v)))} not run]")


if __name__ == "__main__":
    main()
