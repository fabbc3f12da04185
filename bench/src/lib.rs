//! Shared inputs for the benchmarks in `benches/`.

/// `n` samples of an `amp` sine at `f_hz`, sampled at `fs_hz`: the paper's excitation.
pub fn sine(amp: f64, f_hz: f64, fs_hz: f64, n: usize) -> Vec<f64> {
    (0..n)
        .map(|k| amp * (core::f64::consts::TAU * f_hz * k as f64 / fs_hz).sin())
        .collect()
}

/// `n` deterministic standard-normal samples (xorshift64* + Box–Muller), for sensor noise.
pub fn gaussian(seed: u64, n: usize) -> Vec<f64> {
    let mut s = seed.max(1);
    let mut uniform = move || {
        s ^= s >> 12;
        s ^= s << 25;
        s ^= s >> 27;
        (s.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
    };
    (0..n)
        .map(|_| {
            let (a, b) = (uniform().max(1e-300), uniform());
            (-2.0 * a.ln()).sqrt() * (core::f64::consts::TAU * b).cos()
        })
        .collect()
}
