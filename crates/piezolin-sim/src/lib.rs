//! # piezolin-sim
//!
//! The simulated high-voltage amplifier and cantilever that stand in for the hardware in
//! piezolin's tests and demo ([`Plant`]). It is a test double with protocol knowledge (NMT
//! start is [`Plant::enable`], the monitor frame's status byte is [`Status::bits`]), so it
//! lives apart from `piezolin-core`, which holds only the model, the compensator,
//! identification, metrics and DAC scaling.
//!
//! Units throughout: voltage in V, displacement in µm, time in s.

pub mod plant;

pub use plant::{BendingMode, CreepMode, Plant, PlantParams, Status};

#[cfg(test)]
mod testutil {
    /// `n` samples of `amp·sin(2π·f·k/fs)`.
    pub fn sine(amp: f64, f: f64, fs: f64, n: usize) -> Vec<f64> {
        (0..n).map(|k| amp * (std::f64::consts::TAU * f * k as f64 / fs).sin()).collect()
    }
}
