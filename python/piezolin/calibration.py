"""Calibration: one excitation that identifies the complete model, and ``piezolin calibrate``.

``calibration_signal`` is the voltage sequence; ``calibrate`` drives it through the daemon in
voltage mode (the same safety paths as every run), identifies the model of every hysteresis
family on all but the signal's last ``VALIDATION_S`` seconds, keeps the one that predicts those
best (``piezolin.selection``) and writes the model file.
"""

from __future__ import annotations

import math
import sys
from piezolin import _toml as tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from piezolin._native import MAX_RATE_HZ, Model, ParameterError
from piezolin.identification import CREEP_TAIL_S, Fit
from piezolin.selection import AUTO, Selection, select

FloatArray = npt.NDArray[np.float64]

#: Length of the held-out validation part at the signal's end [s].
VALIDATION_S = 14.0
#: Constant voltage around the dynamics steps [s] (identification needs 0.1 s each side).
STEP_HOLD_S = 0.5
#: Dynamics steps in the signal: the lag and mode are fitted on all their edges, up and down,
#: together (those with readings for half their window, the missing ones left out), so the
#: sensor noise and the sampling jitter average out (at 1 kHz the plant's 1 ms lag fitted on one step scattered
#: 0.93-1.02 ms over the six steps of one record; fitted on all six, by √6 or more less).
DYNAMICS_STEPS = 6
#: Rest at 0 V before anything moves [s].
REST_S = 0.5
#: Length of the hysteresis sines [s] (3 + 5 + 1 + 6 periods and the 3 s offset loops).
SINES_S = 18.0


def calibration_signal(fs_hz: float, amplitude_v: float = 80.0, *, step_v: float = 5.0,
                       hold_s: float = 120.0) -> FloatArray:
    """The voltage excitation [V] at ``fs_hz`` samples/s that identifies hysteresis, creep and
    the linear dynamics in one run (``identify(u, y, fs=fs_hz, creep=True, dynamics=True)``),
    starting and ending at 0 V:

    1. ``REST_S`` at 0 V (the record starts at rest);
    2. the hysteresis, about 18 s: three periods of a 1 Hz sine of ``amplitude_v``, one of
       0.2 Hz, five of 5 Hz (the dynamics in the loop), then a 1 Hz sine decaying from the
       full amplitude to a fifth (nested minor loops) and two periods of a half-amplitude sine
       about ``amplitude_v / 3`` (offset minor loops);
    3. the dynamics, ``DYNAMICS_STEPS`` times: ``STEP_HOLD_S`` at 0 V and a step of
       ``step_v`` held as long; then ``STEP_HOLD_S`` at 0 V (choose ``step_v`` within what the
       amplifier slews in one sample, or the step looks like lag; the steps come after the
       sines so that a run's start-up does not touch them);
    4. creep: a step to ``0.75·amplitude_v`` held ``hold_s``, down to 0 V held ``hold_s``, to
       ``−0.5·amplitude_v`` held ``hold_s / 2`` and back to 0 V for ``hold_s / 2`` (creep
       needs holds of at least 10 s; longer holds pin the slow modes);
    5. ``VALIDATION_S`` of held-out data: two periods of a 0.5 Hz sine of ``0.8·amplitude_v``,
       a step to ``0.5·amplitude_v`` held 8 s, and 2 s at 0 V.

    With the default ``hold_s`` it lasts about 6.7 minutes (at most 10 minutes are allowed:
    ``hold_s ≤ 180``).
    """
    if isinstance(fs_hz, bool) or not isinstance(fs_hz, (int, float)) or not (100.0 <= fs_hz <= MAX_RATE_HZ):
        raise ParameterError(f"fs_hz must be a rate in [100, {MAX_RATE_HZ:g}] Hz, got {fs_hz!r}")
    for name, v in (("amplitude_v", amplitude_v), ("step_v", step_v)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (0 < v < math.inf):
            raise ParameterError(f"{name} must be a voltage > 0, got {v!r}")
    if step_v > amplitude_v:
        raise ParameterError(f"step_v = {step_v!r} must not exceed amplitude_v = {amplitude_v!r}")
    if isinstance(hold_s, bool) or not isinstance(hold_s, (int, float)) or not (10.0 <= hold_s <= 180.0):
        raise ParameterError(f"hold_s must be in [10, 180] s (creep needs 10 s, the signal at most 10 min), got {hold_s!r}")
    a = float(amplitude_v)

    def const(v: float, seconds: float) -> FloatArray:
        return np.full(int(round(seconds * fs_hz)), v)

    def sine(amp: float, f: float, periods: float, offset: float = 0.0, decay_to: float = 1.0) -> FloatArray:
        t = np.arange(int(round(periods / f * fs_hz))) / fs_hz
        env = np.linspace(1.0, decay_to, t.size)
        return offset + amp * env * np.sin(2 * np.pi * f * t)

    def offset_sine(amp: float, f: float, periods: float, centre: float) -> FloatArray:
        # From 0 up to the centre along a half cosine, then around it, then back down.
        n_ramp = int(round(0.5 * fs_hz))
        up = centre * 0.5 * (1 - np.cos(np.linspace(0, np.pi, n_ramp)))
        return np.concatenate((up, sine(amp, f, periods, centre), up[::-1]))

    parts = [
        const(0.0, REST_S),
        sine(a, 1.0, 3), sine(a, 0.2, 1), sine(a, 5.0, 5),
        sine(a, 1.0, 6, decay_to=0.2), offset_sine(a / 2, 1.0, 2, a / 3),
        *[const(v, STEP_HOLD_S) for _ in range(DYNAMICS_STEPS) for v in (0.0, step_v)], const(0.0, STEP_HOLD_S),
        const(0.75 * a, hold_s), const(0.0, hold_s), const(-0.5 * a, hold_s / 2), const(0.0, hold_s / 2),
        validation_part(fs_hz, a),
    ]
    return np.concatenate(parts)


def duration_s(hold_s: float = 120.0) -> float:
    """How long ``calibration_signal`` lasts with creep holds of ``hold_s`` [s]."""
    rate = 100.0
    return calibration_signal(rate, 10.0, step_v=1.0, hold_s=hold_s).size / rate


def validation_part(fs_hz: float, amplitude_v: float) -> FloatArray:
    """The signal's last ``VALIDATION_S`` seconds (held out of the identification)."""
    t = np.arange(int(round(4.0 * fs_hz))) / fs_hz
    wave = 0.8 * amplitude_v * np.sin(2 * np.pi * 0.5 * t)
    out = np.concatenate((wave, np.full(int(round(8.0 * fs_hz)), 0.5 * amplitude_v), np.zeros(int(round(2.0 * fs_hz)))))
    assert out.size == int(round(VALIDATION_S * fs_hz))
    return out


@dataclass
class Calibration:
    """What ``calibrate`` found."""

    fit: Fit
    #: RMS output error of the model on the held-out part [µm], and its peak-to-peak [µm].
    validation_rmse_um: float
    validation_span_um: float
    rate_hz: float
    record_path: Path
    #: Readings missing from the record (skipped ticks, lost frames, readings sampled late),
    #: as a share of its ticks: the fit used the others.
    missing_share: float
    #: The sensor's reading at rest [µm], written to the model file's ``[sensor] offset_um``:
    #: the configuration's ``[sensor] offset_um`` the run used plus the offset identified.
    sensor_offset_um: float
    #: Every family's fit and validation, and the one chosen (``fit`` is its).
    selection: Selection

    def report(self) -> str:
        share = 100 * self.validation_rmse_um / max(self.validation_span_um, 1e-12)
        edges = len(self.fit.dynamics_steps)
        unread = (" (the others were left out: too few readings, or a lag of their own that the others do not "
                  "share)") if edges < 2 * DYNAMICS_STEPS else ""
        return (f"{self.selection.table()}\n{self.fit.report()}\n  dynamics fitted on {edges} of the {2 * DYNAMICS_STEPS} edges of the "
                f"{DYNAMICS_STEPS} steps{unread}; "
                f"{100 * self.missing_share:.2g} % of the readings missing, left out\n"
                f"  held-out validation ({VALIDATION_S:g} s): RMSE {self.validation_rmse_um:.4g} µm "
                f"({share:.3g} % of its {self.validation_span_um:.4g} µm span)\n"
                f"  sensor offset {self.sensor_offset_um:.4g} µm (its reading at rest; references are relative "
                f"to rest, the daemon takes it off every reading)")


def calibrate(config_path: str | Path, out: str | Path, *, hold_s: float = 120.0, amplitude_v: float | None = None,
              plot: str | Path | None = None, progress: Any = None,
              creep_tail_s: float | None = CREEP_TAIL_S, model: str = AUTO, dead_time: bool = True,
              axis: str | None = None) -> Calibration:
    """Drives ``calibration_signal`` through the daemon configured by ``config_path`` in
    voltage mode, identifies the complete model of each hysteresis family (the creep law
    extrapolated to ``creep_tail_s``, None: only as far as the holds show it), validates each on
    the held-out end, keeps the best usable one (``model``: that family only), writes the model
    file ``out`` and returns the result. The configuration's ``[model]`` and ``[reference]`` are
    replaced; its amplifier limits, slew limit and bus are kept. The amplitude defaults to the
    smaller voltage limit. ``selection.NoUsableModel`` (an ``InputError``) when no family can
    compensate; nothing is written then. ``dead_time``: fit a pure delay with the lag
    (``identify``'s ``dead_time``; False: the lag alone). A configuration of ``[[axis]]`` tables
    calibrates axis ``axis`` (required then; its ``[axis.amplifier]`` limits), the other axes
    held at 0 V in the same run; the model file is that axis's ``[axis.model] file``."""
    from piezolin import config, daemon, report

    config_path, out = Path(config_path), Path(out)
    try:
        data = tomllib.loads(config_path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise config.ConfigError(f"{config_path}: {e}") from e
    base_cfg = _parsed(config, data, _AT_REST, config_path.parent, axis)
    rate = float(base_cfg.daemon["rate_hz"])
    a = next(x.amplifier for x in base_cfg.axes if x.name == (axis or ""))
    amp = amplitude_v if amplitude_v is not None else min(-a["u_min_v"], a["u_max_v"])
    # The dynamics step: within what the slew limit lets through in one tick.
    step_v = min(5.0, 0.1 * amp, a["slew_v_per_s"] / rate)
    u = calibration_signal(rate, amp, step_v=step_v, hold_s=hold_s)
    signal_path = out.with_name(out.stem + ".calibration.npy")
    np.save(signal_path, u)
    cfg = _parsed(config, data, {"kind": "file", "path": str(signal_path.resolve())}, config_path.parent, axis)
    record_path = out.with_name(out.stem + ".calibration.npz")
    outcome = daemon.run(cfg, duration_s=u.size / rate + 1.0, record_path=str(record_path), progress=progress)
    if outcome.exit_code != 0 or not outcome.stats.get("reference_ended", True):
        raise RuntimeError(f"calibration run failed: {outcome.reason}")
    rec = report.load_run(record_path, axis)
    u, y = report.voltage_and_readings(rec)
    n_val = int(round(VALIDATION_S * rate))
    if u.size <= n_val + int(rate * 30):
        raise RuntimeError(f"{record_path}: only {u.size} usable samples; the calibration run was cut short")
    n_id = u.size - n_val
    # identify's defaults are the calibration's: pl.identify(model=...) on this record gives
    # this selection and this model.
    selection = select(u, y, n_id, fs=rate, u_min_v=a["u_min_v"], u_max_v=a["u_max_v"], model=model,
                       creep=True, dynamics=True, creep_tail_s=creep_tail_s, dead_time=dead_time)
    chosen = selection.chosen
    fit = chosen.fit
    if not isinstance(fit.model, Model):
        raise TypeError("identify with creep and dynamics returns a Model")
    simulated = fit.model.simulate(u, rate) + fit.offset
    read = np.isfinite(y[n_id:])
    recorded_offset_um = next(x.sensor_offset_um for x in cfg.axes if x.name == (axis or ""))
    result = Calibration(fit=fit, validation_rmse_um=chosen.validation_rmse_um,
                         validation_span_um=float(np.ptp(y[n_id:][read])), rate_hz=rate, record_path=record_path,
                         missing_share=float(np.mean(~np.isfinite(y))),
                         sensor_offset_um=recorded_offset_um + fit.offset, selection=selection)
    fit.save(out, validation={"seconds": VALIDATION_S, "rmse_um": result.validation_rmse_um,
                              "max_error_um": chosen.validation_max_error_um,
                              "span_um": result.validation_span_um},
             recorded_offset_um=recorded_offset_um, selection=selection)
    if plot is not None:
        plot_calibration(plot, rec.t_s, u, y, simulated, n_id)
    return result


#: What the axes not being calibrated follow: 0 V.
_AT_REST = {"kind": "sine", "amp": 0.0, "freq_hz": 0.0}


def _parsed(config: Any, data: dict[str, Any], reference: dict[str, Any], base: Path, axis: str | None) -> Any:
    """``data`` in voltage mode following ``reference`` (of ``[[axis]]`` tables: axis ``axis``
    follows it, the others rest at 0 V); ``ConfigError`` naming a missing or unknown axis."""
    d = {k: v for k, v in data.items() if k not in ("model", "reference", "coupling", "scan")}
    tables = data.get("axis")
    if tables is None:
        if axis is not None:
            raise config.ConfigError(f"--axis {axis}: the configuration has no [[axis]] tables (it drives one axis)")
        d["model"], d["reference"] = {"mode": "voltage"}, reference
        return config.parse(d, base=base)
    names = [t.get("name") for t in tables if isinstance(t, dict)]
    if axis not in names:
        raise config.ConfigError(f"--axis {axis}: name the axis to calibrate, one of {', '.join(map(str, names))}"
                                 if axis is not None else
                                 f"a configuration of [[axis]] tables: give the axis to calibrate (--axis "
                                 f"{' or '.join(map(str, names))})")
    d["axis"] = [{**{k: v for k, v in t.items() if k not in ("model", "reference")}, "model": {"mode": "voltage"},
                  "reference": reference if t.get("name") == axis else _AT_REST} for t in tables]
    return config.parse(d, base=base)


def plot_calibration(path: str | Path, t: FloatArray, u: FloatArray, y: FloatArray, y_model: FloatArray,
                     n_id: int) -> Path:
    """The calibration record: voltage, measured and model displacement, and the model's
    error, with the held-out part marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_u, ax_y, ax_e) = plt.subplots(3, 1, figsize=(9, 7), sharex=True, constrained_layout=True)
    ax_u.plot(t, u, lw=0.6, color="C0")
    ax_u.set(ylabel="U [V]", title="Calibration run")
    ax_y.plot(t, y, lw=0.6, color="0.5", label="measured")
    ax_y.plot(t, y_model, lw=0.6, color="C3", label="model")
    ax_y.set(ylabel="y [µm]")
    ax_y.legend(loc="upper right")
    ax_e.plot(t, y_model - y, lw=0.5, color="C3")
    ax_e.set(xlabel="t [s]", ylabel="model − measured [µm]")
    for ax in (ax_u, ax_y, ax_e):
        ax.axvspan(t[n_id], t[-1], color="C2", alpha=0.12, lw=0)
        ax.grid(True, alpha=0.3)
    ax_e.text(t[n_id], ax_e.get_ylim()[1], " held out", va="top", fontsize=8)
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    print(f"piezolin calibrate: figure written to {path}", file=sys.stderr)
    return path
