//! Shared inputs for the benchmarks in `benches/`.

/// `n` samples of an `amp` sine at `f_hz`, sampled at `fs_hz`: the paper's excitation.
pub fn sine(amp: f64, f_hz: f64, fs_hz: f64, n: usize) -> Vec<f64> {
    (0..n)
        .map(|k| amp * (core::f64::consts::TAU * f_hz * k as f64 / fs_hz).sin())
        .collect()
}
