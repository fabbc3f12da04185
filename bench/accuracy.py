"""Accuracy of the model and the compensator, computed (no timing): ``python bench/accuracy.py``.

1. The exact model against forward Euler (``h += A·ΔU − B·|ΔU|·h − Γ·ΔU·|h|``, the naive
   baseline) on the paper's 80 V, 0.1 Hz loop: the largest difference at 20, 100 and 1000
   samples/s.
2. The compensator solved within the sample against the one-sample-delay variant
   (``Compensator(delayed=True)``): the largest tracking error of an 80 µm, 0.1 Hz sine through
   the paper's model at 100, 1000 and 10 000 samples/s.
3. The paper's model driven by an 80 V sine: its loop width (peak- and span-normalised), and
   tracking an 80 µm sine uncompensated (``U = yr / dp``).
4. The complete compensator's delay for the default plant's 1 ms lag with an 800 Hz, ζ = 0.02
   mode at 10 kHz: the moving average alone, with a ZV and with a ZVD shaper, and its phase at 20 Hz.
"""

from __future__ import annotations

import numpy as np

import piezolin as pl

PAPER = {"dp": 1.6, "a": 0.9, "b": 0.008, "gamma": 0.008}


def sine(amp: float, f: float, fs: float, periods: float) -> np.ndarray:
    return amp * np.sin(2 * np.pi * f * np.arange(int(round(periods * fs / f))) / fs)


def euler(u: np.ndarray, dp: float, a: float, b: float, gamma: float) -> np.ndarray:
    h, prev, y = 0.0, 0.0, np.empty_like(u)
    for k, v in enumerate(u):
        du = v - prev
        h += a * du - b * abs(du) * h - gamma * du * abs(h)
        prev = v
        y[k] = dp * v - h
    return y


def main() -> None:
    model = pl.BoucWen(**PAPER)
    print("1. exact model vs forward Euler, 80 V at 0.1 Hz, 2 periods: largest |difference| [µm]")
    for fs in (20.0, 100.0, 1000.0):
        u = sine(80.0, 0.1, fs, 2)
        print(f"   {fs:6g} samples/s  {np.max(np.abs(model.simulate(u) - euler(u, **PAPER))):.3g}")
    print("2. tracking an 80 µm, 0.1 Hz sine through the paper's model: largest |error| [µm]")
    for fs in (100.0, 1000.0, 10_000.0):
        yr = sine(80.0, 0.1, fs, 2)
        err = {}
        for delayed in (False, True):
            u = pl.Compensator(model, u_min=-100.0, u_max=100.0, delayed=delayed).compensate(yr)
            err[delayed] = float(np.max(np.abs(model.simulate(u) - yr)))
        print(f"   {fs:6g} samples/s  in-sample {err[False]:.2g}   one-sample delay {err[True]:.3g}")
    u = sine(80.0, 0.1, 1000.0, 2)
    y = model.simulate(u)
    half = u.size // 2
    print("3. the paper's model, 80 V at 0.1 Hz: loop width "
          f"{pl.hysteresis_percent(u[half:], y[half:]):.1f} % (span-normalised "
          f"{pl.hysteresis_percent(u[half:], y[half:], span=True):.1f} %); an 80 µm sine uncompensated: "
          f"{pl.hysteresis_percent(u[half:], model.simulate(u / 1.6)[half:]):.1f} %")
    print("4. delay of the complete compensator, 1 ms lag + 800 Hz ζ 0.02 mode at 10 kHz:")
    lag_only = pl.Model(model, lag_tau_s=1e-3)
    full = pl.Model(model, lag_tau_s=1e-3, bending=(800.0, 0.02))
    variants = (("smoothing alone", lag_only, "zvd"), ("smoothing + ZV", full, "zv"), ("smoothing + ZVD", full, "zvd"))
    for name, m, shaper in variants:
        d = pl.Compensator(m, u_min=-80.0, u_max=80.0, fs=10_000.0, shaper=shaper).delay_s  # type: ignore[arg-type]
        print(f"   {name:16} {d * 1e3:.3g} ms, {360 * 20 * d:.2g}° at 20 Hz (without preview)")


if __name__ == "__main__":
    main()
