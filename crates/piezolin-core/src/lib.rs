//! # piezolin-core
//!
//! Open-loop hysteresis compensation for piezoelectric actuators: the rate-independent
//! Bouc-Wen model ([`BoucWen`]), the inverse multiplicative compensator ([`Compensator`]) that
//! uses the identified direct model as its own inverse, and the metrics that judge it. Beyond
//! the paper's symmetric model, [`Hysteresis`] holds an asymmetric family (the generalized
//! Bouc-Wen, [`GeneralizedBoucWen`]; asymmetric play operators, [`PrandtlIshlinskii`]) behind an
//! optional field-dependent gain ([`InputMap`]), solved in-sample by [`HysteresisCompensator`];
//! [`Model`] and [`ModelCompensator`] add creep, the linear dynamics and a dead time.
//!
//! Units throughout: voltage in V, displacement in µm, `dp` and `A` in µm/V.
//!
//! Builds without `std` (`--no-default-features`, using `libm`); needs `alloc`.
//!
//! # Example
//!
//! The paper's experiment in a few lines: an 80 µm, 0.1 Hz sine tracked through the paper's
//! actuator model, uncompensated (`U = yr / dp`) and compensated.
//!
//! ```
//! use piezolin_core::{hysteresis_percent, BoucWen, BoucWenParams, Compensator, Normalization};
//!
//! let yr: Vec<f64> = (0..2000) // two periods at 100 samples/s
//!     .map(|k| 80.0 * (core::f64::consts::TAU * f64::from(k) / 1000.0).sin())
//!     .collect();
//! let actuator = BoucWen::new(BoucWenParams::PAPER)?;
//! let run = |u: &[f64]| {
//!     let mut m = actuator.clone();
//!     u.iter().map(|&v| m.step(v)).collect::<Vec<f64>>()
//! };
//! let open: Vec<f64> = yr.iter().map(|r| r / 1.6).collect();
//! let mut comp = Compensator::new(actuator.clone(), -100.0, 100.0, false)?;
//! let mut compensated = vec![0.0; yr.len()];
//! comp.compensate_into(&yr, &mut compensated);
//! let second = 1000..2000; // the steady period
//! let h_open = hysteresis_percent(&yr[second.clone()], &run(&open)[second.clone()], Normalization::Peak)?;
//! let h_comp = hysteresis_percent(&yr[second.clone()], &run(&compensated)[second], Normalization::Peak)?;
//! assert!(h_open > 30.0 && h_comp < 1e-6);
//! # Ok::<(), Box<dyn core::error::Error>>(())
//! ```
#![cfg_attr(not(feature = "std"), no_std)]
#![deny(missing_docs)]

extern crate alloc;

pub mod boucwen;
pub mod compensator;
pub mod dac;
mod dead_time;
pub mod equalizer;
pub mod error;
pub mod generalized_boucwen;
pub mod hysteresis;
pub mod hysteresis_compensator;
pub mod identify;
pub mod identify_dynamics;
mod identify_families;
mod identify_generalized;
pub mod identify_model;
mod identify_output_error;
mod identify_play_shifts;
mod identify_plays;
mod identify_plays_pass;
mod identify_record;
pub mod input_map;
pub mod linear;
mod math;
pub mod metrics;
mod minimize;
pub mod model;
pub mod model_compensator;
pub mod prandtl_ishlinskii;
pub mod rng;
pub mod shaper;
pub mod smoother;

pub use boucwen::{BoucWen, BoucWenParams};
pub use compensator::{slew_limited, Compensator, StepFlags};
pub use dac::Dac;
pub use equalizer::Equalizer;
pub use error::{InputError, ParameterError};
pub use generalized_boucwen::{GeneralizedBoucWen, GeneralizedBoucWenParams};
pub use hysteresis::{Hysteresis, HysteresisParams};
pub use hysteresis_compensator::HysteresisCompensator;
pub use identify::{identify, Exponent, Fit, IdentifyError, IdentifyOptions, StdErrors};
pub use identify_families::{identify_family, FamilyOptions, HysteresisFamily, HysteresisFit, DEFAULT_PLAYS};
pub use identify_model::{identify_model, ModelFit, ModelIdentifyOptions};
pub use input_map::InputMap;
pub use linear::{Bending, BendingMode, Creep, CreepMode, Lag};
pub use metrics::{gain, hysteresis_percent, phase_lag_deg, tracking_error, LoopWidth, Normalization, TrackingError};
pub use model::{Model, ModelParams};
pub use model_compensator::{lead_samples, ModelCompensator, PrefilterOptions, MIN_SMOOTHING_S};
pub use prandtl_ishlinskii::{Play, PrandtlIshlinskii, PrandtlIshlinskiiParams};
pub use shaper::{Shaper, ShaperKind};
pub use smoother::Smoother;

#[cfg(test)]
mod testutil {
    /// `n` samples of `amp·sin(2π·f·k/fs)`.
    pub fn sine(amp: f64, f: f64, fs: f64, n: usize) -> alloc::vec::Vec<f64> {
        (0..n).map(|k| amp * crate::math::sin(core::f64::consts::TAU * f * k as f64 / fs)).collect()
    }
}
