"""Batch throughput from Python, beside a plain-Python loop of the same model, in one run.

Run: `make bench` or `python bench/python_throughput.py [--samples N]`.
Prints samples/s for BoucWen.simulate and Compensator.compensate on an 80 V / 80 µm, 1 Hz sine
sampled at 10 kHz, the best of several repeats, and the same exact n = 1 model written as a
plain Python loop (the way one would without the library).
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable

import numpy as np

import piezolin as pl

PAPER = {"dp": 1.6, "a": 0.9, "b": 0.008, "gamma": 0.008}


def best_of(fn: Callable[[], object], repeats: int) -> float:
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def python_exact(u: np.ndarray, dp: float, a: float, b: float, gamma: float) -> list[float]:
    """The exact n = 1 update in plain Python (same math as the Rust core)."""
    up, h, out = 0.0, 0.0, []
    for x in u.tolist():
        du = x - up
        if du != 0.0:
            s = 1.0 if du > 0 else -1.0
            v = abs(du)
            sigma = 1.0 if h > 0 else -1.0 if h < 0 else s
            k = b + s * gamma * sigma
            g = v if k * v == 0 else -math.expm1(-k * v) / k
            h1 = h + (s * a - k * h) * g
            if h1 * sigma < 0 and h != 0:
                vc = -h * s / a if k == 0 else math.log1p(-h * k * s / a) / k
                rest = max(v - vc, 0.0)
                k2 = b + gamma
                h1 = (s * a) * (-math.expm1(-k2 * rest) / k2)
            h = h1
        up = x
        out.append(dp * x - h)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=10_000_000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    n = args.samples
    fs = 10_000.0
    t = np.arange(n) / fs
    u = 80.0 * np.sin(2 * np.pi * t)
    yr = 80.0 * np.sin(2 * np.pi * t)

    sim = best_of(lambda: pl.BoucWen(**PAPER).simulate(u), args.repeats)
    comp = best_of(lambda: pl.Compensator(pl.BoucWen(**PAPER), u_min=-80, u_max=80).compensate(yr), args.repeats)
    n_py = min(n, 200_000)
    py = best_of(lambda: python_exact(u[:n_py], **PAPER), 1)
    check = np.max(np.abs(np.array(python_exact(u[:10_000], **PAPER)) - pl.BoucWen(**PAPER).simulate(u[:10_000])))

    print(f"samples: {n:,} (plain Python: {n_py:,}); best of {args.repeats}")
    print(f"{'':34}{'samples/s':>14}{'ns/sample':>11}")
    for name, secs, count in (
        ("BoucWen.simulate (Rust)", sim, n),
        ("Compensator.compensate (Rust)", comp, n),
        ("plain-Python exact model loop", py, n_py),
    ):
        print(f"{name:34}{count / secs:14.3e}{1e9 * secs / count:11.1f}")
    print(f"speed-up of simulate over plain Python: {(n / sim) / (n_py / py):.0f}x")
    print(f"plain-Python and Rust agree to {check:.1e} µm")


if __name__ == "__main__":
    main()
