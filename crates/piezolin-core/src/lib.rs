//! # piezolin-core
//!
//! Open-loop hysteresis compensation for piezoelectric actuators: the rate-independent
//! Bouc-Wen model ([`BoucWen`]), the inverse multiplicative compensator ([`Compensator`]) that
//! uses the identified direct model as its own inverse, and the metrics that judge it.
//!
//! Units throughout: voltage in V, displacement in µm, `dp` and `A` in µm/V.
//!
//! Builds without `std` (`--no-default-features`, using `libm`); needs `alloc`.
#![cfg_attr(not(feature = "std"), no_std)]

extern crate alloc;

pub mod boucwen;
pub mod compensator;
pub mod dac;
pub mod error;
pub mod identify;
pub mod identify_model;
pub mod linear;
mod math;
pub mod metrics;
pub mod model;
pub mod model_compensator;
pub mod rng;
pub mod shaper;


pub use boucwen::{BoucWen, BoucWenParams};
pub use compensator::{Compensator, StepFlags};
pub use dac::Dac;
pub use error::{InputError, ParameterError};
pub use identify::{identify, Exponent, Fit, IdentifyError, IdentifyOptions, StdErrors};
pub use identify_model::{identify_model, ModelFit, ModelIdentifyOptions};
pub use linear::{Bending, BendingMode, Creep, CreepMode, Lag};
pub use model::{Model, ModelParams};
pub use model_compensator::{ModelCompensator, PrefilterOptions};
pub use shaper::{Shaper, ShaperKind};
pub use metrics::{gain, hysteresis_percent, phase_lag_deg, tracking_error, Normalization, TrackingError};

#[cfg(test)]
mod testutil {
    /// `n` samples of `amp·sin(2π·f·k/fs)`.
    pub fn sine(amp: f64, f: f64, fs: f64, n: usize) -> alloc::vec::Vec<f64> {
        (0..n).map(|k| amp * crate::math::sin(core::f64::consts::TAU * f * k as f64 / fs)).collect()
    }
}
