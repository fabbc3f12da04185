//! Calibration and compensation on the simulated plant, offline (no daemon): what
//! `piezolin calibrate` and a compensated run do, for tests and benchmarks of identification.
//!
//! - [`calibration_record`]: the calibration signal through a plant, as a daemon's record
//!   would hold it (every tick's voltage and reading);
//! - [`calibration_options`]: `identify`'s defaults in Python (`piezolin.identification`):
//!   creep on three time constants per decade from 10 ms to the creep tail (10⁴ s), the modes
//!   from a tenth of the longest hold up sharing one gain, a lag and a bending mode;
//! - [`track_sine`]: a sine compensated with preview by a model and run through a fresh copy
//!   of the plant, and the largest tracking error.

use piezolin_core::identify_model::log_spaced_taus;
use piezolin_core::{identify_model, HysteresisFamily, IdentifyError, ModelFit, PrefilterOptions};
use piezolin_core::{FamilyOptions, Model, ModelCompensator, ModelIdentifyOptions, ModelParams, ParameterError};

use crate::calibration::{calibration_signal, VALIDATION_S};
use crate::plant::{Plant, PlantParams};

/// How far the creep law is extrapolated [s] (Python's `CREEP_TAIL_S`).
pub const CREEP_TAIL_S: f64 = 1e4;

/// The calibration record of `plant`: `(u, y)` [V, µm] at `fs_hz` for amplitude `amplitude_v`
/// [V] and creep holds of `hold_s` [s], the dynamics steps `min(5 V, a tenth of the amplitude,
/// one sample's slew)` as `piezolin calibrate` sizes them, with the held-out end
/// ([`VALIDATION_S`]) cut off.
pub fn calibration_record(
    plant: &PlantParams,
    fs_hz: f64,
    amplitude_v: f64,
    hold_s: f64,
) -> Result<(Vec<f64>, Vec<f64>), ParameterError> {
    let step_v = 5.0f64.min(0.1 * amplitude_v).min(plant.amp_slew_v_per_s / fs_hz);
    let mut u = calibration_signal(fs_hz, amplitude_v, step_v, hold_s);
    let mut y = vec![0.0; u.len()];
    Plant::new(plant.clone())?.run_into(&u, fs_hz, &mut y);
    let n = u.len() - (VALIDATION_S * fs_hz).round() as usize;
    u.truncate(n);
    y.truncate(n);
    Ok((u, y))
}

/// The options Python's `identify(u, y, fs=fs_hz, creep=True, dynamics=True)` passes for a
/// calibration with holds of `hold_s` [s], the hysteresis stage fitting `family`.
pub fn calibration_options(fs_hz: f64, hold_s: f64, family: FamilyOptions, dead_time: bool) -> ModelIdentifyOptions {
    ModelIdentifyOptions {
        creep_taus_s: log_spaced_taus(0.01, CREEP_TAIL_S, 3),
        creep_shared_from_s: Some(hold_s / 10.0),
        bending: true,
        dead_time,
        family,
        ..ModelIdentifyOptions::new(fs_hz)
    }
}

/// A fitted mode damped this much or more is refitted as a lag alone (Python's
/// `NO_RESONANCE_DAMPING`).
pub const NO_RESONANCE_DAMPING: f64 = 0.3;

/// [`identify_model`] as Python's `identify` runs it: a fitted mode damped
/// [`NO_RESONANCE_DAMPING`] or more is no vibration, and the dynamics are refitted as a lag.
pub fn identify_calibration(u: &[f64], y: &[f64], opts: &ModelIdentifyOptions) -> Result<ModelFit, IdentifyError> {
    let fit = identify_model(u, y, opts)?;
    if fit.model.bending.is_some_and(|b| b.damping >= NO_RESONANCE_DAMPING) {
        return identify_model(u, y, &ModelIdentifyOptions { bending: false, ..opts.clone() });
    }
    Ok(fit)
}

/// [`FamilyOptions`] for `family`, with the input map or not.
pub fn family(family: HysteresisFamily, input_map: bool) -> FamilyOptions {
    FamilyOptions { family, input_map, ..FamilyOptions::default() }
}

/// How a compensated sine went.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tracking {
    /// The largest `|reading − reference|` over the whole periods after the first and before
    /// the last, in % of the reference's peak-to-peak.
    pub max_error_percent: f64,
    /// The RMS error over the same periods [µm].
    pub rms_error_um: f64,
    /// Samples whose voltage the compensator clipped to its limits.
    pub clipped: u64,
}

/// A sine of `amplitude_um` [µm] at `freq_hz` [Hz], `periods` long, compensated with preview by
/// `model` (the output offset `offset_um` [µm] taken off the reference: readings are in the
/// sensor's coordinates) within `[u_min_v, u_max_v]`, run through a fresh copy of `plant` at
/// `fs_hz`.
#[allow(clippy::too_many_arguments)]
pub fn track_sine(
    plant: &PlantParams,
    model: &ModelParams,
    offset_um: f64,
    fs_hz: f64,
    amplitude_um: f64,
    freq_hz: f64,
    periods: usize,
    limits_v: (f64, f64),
) -> Result<Tracking, ParameterError> {
    let per = (fs_hz / freq_hz).round() as usize;
    let n = per * periods;
    let yr: Vec<f64> =
        (0..n).map(|k| amplitude_um * (std::f64::consts::TAU * freq_hz * k as f64 / fs_hz).sin()).collect();
    let target: Vec<f64> = yr.iter().map(|r| r - offset_um).collect();
    let m = Model::new(model.clone(), fs_hz)?;
    let mut comp = ModelCompensator::new(&m, limits_v.0, limits_v.1, PrefilterOptions::default())?;
    let mut u = vec![0.0; n];
    comp.compensate_preview_into(&target, &mut u);
    let mut y = vec![0.0; n];
    Plant::new(plant.clone())?.run_into(&u, fs_hz, &mut y);
    let part = per..n - per;
    let errors: Vec<f64> = part.map(|k| y[k] - yr[k]).collect();
    let max = errors.iter().fold(0.0f64, |m, e| m.max(e.abs()));
    let rms = (errors.iter().map(|e| e * e).sum::<f64>() / errors.len() as f64).sqrt();
    Ok(Tracking { max_error_percent: 100.0 * max / (2.0 * amplitude_um), rms_error_um: rms, clipped: comp.clipped() })
}
