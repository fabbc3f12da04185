"""The paper's experiment, offline through the library.

An 80 µm sine reference at 0.1 Hz drives the paper's identified actuator model
(dp = 1.6 µm/V, A = 0.9 µm/V, B = Γ = 0.008 1/V) twice: uncompensated (U = yr/dp) and through
the inverse multiplicative compensator. The metrics are taken over the last whole period.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from piezolin import BoucWen, Compensator, gain, hysteresis_percent, phase_lag_deg, tracking_error

#: The seed paper's identified PZT/Nickel unimorph cantilever.
PAPER_PARAMS = {"dp": 1.6, "a": 0.9, "b": 0.008, "gamma": 0.008}
#: Actuator voltage limits [V].
U_LIMIT_V = 80.0
#: Reference amplitude [µm].
AMPLITUDE_UM = 80.0

FloatArray = npt.NDArray[np.float64]


@dataclass
class RunMetrics:
    hysteresis_percent: float
    phase_lag_deg: float
    gain: float
    rmse_um: float
    max_error_um: float


@dataclass
class DemoReport:
    frequency_hz: float
    rate_hz: float
    periods: int
    #: Hysteresis of the actuator's own (U, y) loop under an 80 V sine (the paper: ~56 %).
    actuator_hysteresis_percent: float
    uncompensated: RunMetrics
    compensated: RunMetrics
    figure: str


def metrics(yr: FloatArray, y: FloatArray, rate_hz: float, frequency_hz: float) -> RunMetrics:
    """Metrics of one steady stretch of whole periods."""
    rms, mx, _ = tracking_error(yr, y)
    return RunMetrics(
        hysteresis_percent=hysteresis_percent(yr, y),
        phase_lag_deg=phase_lag_deg(yr, y, rate_hz, frequency_hz),
        gain=gain(yr, y, rate_hz, frequency_hz),
        rmse_um=rms,
        max_error_um=mx,
    )


def run_offline(
    out_dir: Path, frequency_hz: float = 0.1, rate_hz: float = 1000.0, periods: int = 3
) -> DemoReport:
    """Runs both experiments, writes ``loops.png`` and ``report.json`` into ``out_dir``."""
    if not (frequency_hz > 0 and rate_hz > 2 * frequency_hz):
        raise ValueError(f"need 0 < frequency < rate/2, got frequency={frequency_hz} Hz, rate={rate_hz} Hz")
    if periods < 2:
        raise ValueError(f"periods must be >= 2 (the first settles the loop), got {periods}")
    per_period = round(rate_hz / frequency_hz)
    n = per_period * periods
    t = np.arange(n) / rate_hz
    yr = AMPLITUDE_UM * np.sin(2 * np.pi * frequency_hz * t)

    u_drive = U_LIMIT_V * np.sin(2 * np.pi * frequency_hz * t)
    y_drive = BoucWen(**PAPER_PARAMS).simulate(u_drive)

    u_open = np.clip(yr / PAPER_PARAMS["dp"], -U_LIMIT_V, U_LIMIT_V)
    y_open = BoucWen(**PAPER_PARAMS).simulate(u_open)

    comp = Compensator(BoucWen(**PAPER_PARAMS), u_min=-U_LIMIT_V, u_max=U_LIMIT_V)
    u_comp = comp.compensate(yr)
    y_comp = BoucWen(**PAPER_PARAMS).simulate(u_comp)

    last = slice(n - per_period, n)
    out_dir.mkdir(parents=True, exist_ok=True)
    figure = out_dir / "loops.png"
    _plot(figure, yr[last], (u_open[last], y_open[last]), (u_comp[last], y_comp[last]))
    report = DemoReport(
        frequency_hz=frequency_hz,
        rate_hz=rate_hz,
        periods=periods,
        actuator_hysteresis_percent=hysteresis_percent(u_drive[last], y_drive[last]),
        uncompensated=metrics(yr[last], y_open[last], rate_hz, frequency_hz),
        compensated=metrics(yr[last], y_comp[last], rate_hz, frequency_hz),
        figure=str(figure),
    )
    (out_dir / "report.json").write_text(json.dumps(asdict(report), indent=2) + "\n")
    return report


def _plot(
    path: Path, yr: FloatArray, open_loop: tuple[FloatArray, FloatArray], comp: tuple[FloatArray, FloatArray]
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_v, ax_r) = plt.subplots(1, 2, figsize=(11, 4.5), constrained_layout=True)
    ax_v.plot(open_loop[0], open_loop[1], label="uncompensated, U = yr/dp")
    ax_v.plot(comp[0], comp[1], label="compensated")
    ax_v.set(xlabel="voltage U [V]", ylabel="displacement y [µm]", title="Actuator: voltage to displacement")
    ax_r.plot(yr, open_loop[1], label="uncompensated")
    ax_r.plot(yr, comp[1], label="compensated")
    ax_r.plot(yr, yr, "k:", lw=1, label="ideal y = yr")
    ax_r.set(xlabel="reference yr [µm]", ylabel="displacement y [µm]", title="Tracking: reference to displacement")
    for ax in (ax_v, ax_r):
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper left")
    fig.savefig(path, dpi=120)
    plt.close(fig)


def format_report(r: DemoReport) -> str:
    rows = [
        f"piezolin demo: {AMPLITUDE_UM:g} µm sine at {r.frequency_hz:g} Hz, {r.rate_hz:g} samples/s, "
        f"paper's actuator (dp=1.6 µm/V, A=0.9 µm/V, B=Γ=0.008 1/V), limits ±{U_LIMIT_V:g} V",
        f"actuator's own loop under an {U_LIMIT_V:g} V sine: {r.actuator_hysteresis_percent:.1f} % hysteresis "
        "(the paper measured ~56 %)",
        f"tracking {AMPLITUDE_UM:g} µm:",
        f"{'':16}{'hysteresis %':>14}{'phase lag °':>13}{'gain':>9}{'RMSE µm':>11}{'max err µm':>12}",
    ]
    for name, m in (("uncompensated", r.uncompensated), ("compensated", r.compensated)):
        rows.append(
            f"{name:16}{m.hysteresis_percent:14.4f}{m.phase_lag_deg:13.4f}{m.gain:9.4f}"
            f"{m.rmse_um:11.3g}{m.max_error_um:12.3g}"
        )
    rows.append(f"loops: {r.figure}")
    return "\n".join(rows)
