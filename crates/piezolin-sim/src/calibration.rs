//! The calibration excitation of `python/piezolin/calibration.py` (`calibration_signal`), for
//! offline tests and benchmarks in Rust: the same parts in the same order, equal to rounding.
//!
//! 1. 0.5 s at 0 V (the record starts at rest);
//! 2. the hysteresis, about 18 s: three periods of a 1 Hz sine of the amplitude, one of
//!    0.2 Hz, five of 5 Hz, a 1 Hz sine decaying from the full amplitude to a fifth over six
//!    periods (nested minor loops), two periods of a half-amplitude sine about a third of the
//!    amplitude (offset minor loops);
//! 3. six dynamics steps: 0.5 s at 0 V and 0.5 s at `step_v`, then 0.5 s at 0 V;
//! 4. creep holds: `0.75·a` for `hold_s`, 0 V for `hold_s`, `−0.5·a` and 0 V for `hold_s / 2`;
//! 5. [`VALIDATION_S`] held out: two periods of a 0.5 Hz sine of `0.8·a`, `0.5·a` for 8 s, 0 V
//!    for 2 s.

use std::f64::consts::TAU;

/// Length of the held-out part at the signal's end [s].
pub const VALIDATION_S: f64 = 14.0;

/// `round(seconds·fs)` samples.
fn samples(seconds: f64, fs_hz: f64) -> usize {
    (seconds * fs_hz).round() as usize
}

/// A constant `v` [V] for `seconds`.
fn constant(v: f64, seconds: f64, fs_hz: f64) -> Vec<f64> {
    vec![v; samples(seconds, fs_hz)]
}

/// `periods` of a sine of `amp` [V] at `f` [Hz] about `offset` [V], its envelope falling
/// linearly from 1 to `decay_to`.
fn sine(amp: f64, f: f64, periods: f64, offset: f64, decay_to: f64, fs_hz: f64) -> Vec<f64> {
    let n = samples(periods / f, fs_hz);
    (0..n)
        .map(|k| {
            let env = if n > 1 { 1.0 + (decay_to - 1.0) * k as f64 / (n - 1) as f64 } else { 1.0 };
            offset + amp * env * (TAU * f * k as f64 / fs_hz).sin()
        })
        .collect()
}

/// From 0 V up to `centre` along a half cosine (0.5 s), a sine about it, and back down.
fn offset_sine(amp: f64, f: f64, periods: f64, centre: f64, fs_hz: f64) -> Vec<f64> {
    let n = samples(0.5, fs_hz);
    let up: Vec<f64> = (0..n)
        .map(|k| centre * 0.5 * (1.0 - (std::f64::consts::PI * k as f64 / (n - 1).max(1) as f64).cos()))
        .collect();
    let mut out = up.clone();
    out.extend(sine(amp, f, periods, centre, 1.0, fs_hz));
    out.extend(up.iter().rev());
    out
}

/// The held-out end, [`VALIDATION_S`] long.
pub fn validation_part(fs_hz: f64, amplitude_v: f64) -> Vec<f64> {
    let mut out = sine(0.8 * amplitude_v, 0.5, 2.0, 0.0, 1.0, fs_hz);
    out.extend(constant(0.5 * amplitude_v, 8.0, fs_hz));
    out.extend(constant(0.0, 2.0, fs_hz));
    out
}

/// The calibration voltages [V] at `fs_hz` with amplitude `amplitude_v` [V], dynamics steps
/// of `step_v` [V] and creep holds of `hold_s` [s] (see the module documentation).
///
/// ```
/// let u = piezolin_sim::calibration::calibration_signal(1000.0, 80.0, 5.0, 20.0);
/// assert_eq!(u[0], 0.0);
/// assert!((u.iter().fold(0.0f64, |m, v| m.max(v.abs())) - 80.0).abs() < 0.1);
/// ```
pub fn calibration_signal(fs_hz: f64, amplitude_v: f64, step_v: f64, hold_s: f64) -> Vec<f64> {
    let a = amplitude_v;
    let mut u = constant(0.0, 0.5, fs_hz);
    u.extend(sine(a, 1.0, 3.0, 0.0, 1.0, fs_hz));
    u.extend(sine(a, 0.2, 1.0, 0.0, 1.0, fs_hz));
    u.extend(sine(a, 5.0, 5.0, 0.0, 1.0, fs_hz));
    u.extend(sine(a, 1.0, 6.0, 0.0, 0.2, fs_hz));
    u.extend(offset_sine(a / 2.0, 1.0, 2.0, a / 3.0, fs_hz));
    for _ in 0..6 {
        u.extend(constant(0.0, 0.5, fs_hz));
        u.extend(constant(step_v, 0.5, fs_hz));
    }
    u.extend(constant(0.0, 0.5, fs_hz));
    for (v, s) in [(0.75 * a, hold_s), (0.0, hold_s), (-0.5 * a, hold_s / 2.0), (0.0, hold_s / 2.0)] {
        u.extend(constant(v, s, fs_hz));
    }
    u.extend(validation_part(fs_hz, a));
    u
}
