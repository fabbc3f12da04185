"""How well the identification's creep structure, fitted noise-free on one hold, holds a step
for 600 s on random actuators: what the extrapolation rule allows, computed, no timing.

Run: `python bench/creep_extrapolation.py [--hold-s 120] [--draws 20] [--shared-from 3 10]`.

For each seed, the creep of ``Plant.random_params(seed)`` (irregular: modes 0.15–0.5 decades
apart, each gain ±30 % about the actuator's law) is fitted without noise, by least squares on
its step response over one hold of ``--hold-s``, with the modes ``identify`` uses (three per
decade from 10 ms to ``CREEP_TAIL_S``), those from the hold divided by each ``--shared-from``
up sharing one gain. The table gives the largest difference between the fitted and the true
creep of a 50 µm step from 1 s to 600 s: what a compensator built on that fit leaves in a
600 s hold, before any noise, hysteresis or dynamics (``identify`` fits non-negative gains on
several holds, up, down and half-height, which can do better or worse than this one hold).
"""

from __future__ import annotations

import argparse

import numpy as np
import numpy.typing as npt

from piezolin.identification import CREEP_TAIL_S, _creep_taus
from piezolin.sim import Plant

FloatArray = npt.NDArray[np.float64]
STEP_UM = 50.0
HOLD_TEST_S = 600.0


def rise(t_s: FloatArray, taus_s: FloatArray) -> FloatArray:
    """Each mode's normalised step response at ``t_s``: one column per time constant."""
    return 1.0 - np.exp(-t_s[:, None] / taus_s[None, :])


def best_hold_error_um(creep: list[tuple[float, float]], hold_s: float, shared_from_s: float) -> float:
    gains = np.array([g for g, _ in creep])
    taus = np.array([t for _, t in creep])
    grid = np.array(_creep_taus(CREEP_TAIL_S))
    free = grid < shared_from_s

    def regressors(t_s: FloatArray) -> FloatArray:
        r = rise(t_s, grid)
        return np.column_stack([r[:, free], r[:, ~free].sum(axis=1)])

    t_fit = np.concatenate([np.linspace(0.0, 1.0, 2000), np.geomspace(1.0, hold_s, 4000)])
    fitted, *_ = np.linalg.lstsq(regressors(t_fit), rise(t_fit, taus) @ gains, rcond=None)
    t_test = np.geomspace(1.0, HOLD_TEST_S, 4000)
    return float(STEP_UM * np.max(np.abs(rise(t_test, taus) @ gains - regressors(t_test) @ fitted)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hold-s", type=float, default=120.0)
    ap.add_argument("--draws", type=int, default=20)
    ap.add_argument("--shared-from", type=float, nargs="+", default=[3.0, 10.0],
                    help="the shared gain begins at the hold divided by each of these")
    args = ap.parse_args()
    errors: dict[float, list[float]] = {d: [] for d in args.shared_from}
    print(f"{'seed':>4}{'%/decade':>10}" + "".join(f"{'hold/' + f'{d:g}':>10}" for d in args.shared_from))
    for seed in range(args.draws):
        creep = Plant.random_params(seed)["creep"]
        decades = np.log10(creep[-1][1] / creep[0][1])
        row = f"{seed:4d}{100 * sum(g for g, _ in creep) / decades:10.2f}"
        for d in args.shared_from:
            e = best_hold_error_um(creep, args.hold_s, args.hold_s / d)
            errors[d].append(e)
            row += f"{e:10.3f}"
        print(row)
    for d, found in errors.items():
        a = np.array(found)
        print(f"shared from hold/{d:g}: median {np.median(a):.3f} µm, worst {a.max():.3f} µm "
              f"(seed {int(a.argmax())}), {int((a > 0.1).sum())} of {a.size} above 0.1 µm")


if __name__ == "__main__":
    main()
