//! # piezolin-sim
//!
//! The simulated high-voltage amplifier and cantilever that stand in for the hardware in
//! piezolin's tests and demo ([`Plant`]). It is a test double with protocol knowledge (NMT
//! start is [`Plant::enable`], the monitor frame's status byte is [`Status::bits`]), so it
//! lives apart from `piezolin-core`, which holds only the model, the compensator,
//! identification, metrics and DAC scaling.
//!
//! Units throughout: voltage in V, displacement in µm, time in s.
//!
//! # Example
//!
//! ```
//! use piezolin_sim::{Plant, PlantParams};
//!
//! // The default plant (hysteresis, creep, 1 ms lag, 10 nm noise), 1 s of 40 V at 1 kHz.
//! let mut plant = Plant::new(PlantParams::default())?;
//! let mut y = vec![0.0; 1000];
//! plant.run_into(&[40.0; 1000], 1000.0, &mut y);
//! assert!((plant.voltage_v() - 40.0).abs() < 0.01); // the DAC's quantization
//! assert!(y[999] > 30.0 && y[999] < 1.6 * 40.0); // below dp·U by the hysteresis state
//! assert!((plant.time_s() - 1.0).abs() < 1e-9);
//! # Ok::<(), piezolin_core::ParameterError>(())
//! ```
#![deny(missing_docs)]

pub mod plant;
pub mod random_actuator;

pub use plant::{BendingMode, Plant, PlantParams, RelativeCreep, Status};
pub use random_actuator::{RandomActuator, RandomHysteresis};

#[cfg(test)]
mod testutil {
    /// `n` samples of `amp·sin(2π·f·k/fs)`.
    pub fn sine(amp: f64, f: f64, fs: f64, n: usize) -> Vec<f64> {
        (0..n).map(|k| amp * (std::f64::consts::TAU * f * k as f64 / fs).sin()).collect()
    }
}
