//! Shared inputs for the benchmarks in `benches/`.

/// `n` samples of an `amp` sine at `f_hz`, sampled at `fs_hz`: the paper's excitation.
pub fn sine(amp: f64, f_hz: f64, fs_hz: f64, n: usize) -> Vec<f64> {
    (0..n).map(|k| amp * (core::f64::consts::TAU * f_hz * k as f64 / fs_hz).sin()).collect()
}

/// `n` deterministic standard-normal samples, for sensor noise.
pub fn gaussian(seed: u64, n: usize) -> Vec<f64> {
    let mut rng = piezolin_core::rng::Rng::new(seed);
    (0..n).map(|_| rng.gaussian()).collect()
}
