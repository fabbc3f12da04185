//! A small seeded generator (xorshift64*) with Gaussian samples (Box–Muller): deterministic
//! across platforms, no dependencies, enough for sensor noise and fault injection.

use crate::math;

/// Seeded pseudo-random numbers: the same seed gives the same sequence everywhere.
/// # Example
/// ```
/// use piezolin_core::rng::Rng;
///
/// let (mut a, mut b) = (Rng::new(7), Rng::new(7));
/// let draws: Vec<f64> = (0..5).map(|_| a.uniform()).collect();
/// assert!(draws.iter().all(|&x| (0.0..1.0).contains(&x)));
/// assert_eq!(draws, (0..5).map(|_| b.uniform()).collect::<Vec<_>>());
/// assert_ne!(Rng::new(8).uniform(), draws[0]);
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct Rng {
    state: u64,
    spare: Option<f64>,
}

impl Rng {
    /// A generator from `seed`: every seed its own sequence, but for possibly one pair (the
    /// seed is spread by splitmix64, a bijection, into the state; the one seed it takes to
    /// the forbidden state 0 gets a fixed non-zero one, which another seed may also reach).
    pub fn new(seed: u64) -> Self {
        let mut z = seed.wrapping_add(0x9E37_79B9_7F4A_7C15);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        Self { state: if z == 0 { 0x9E37_79B9_7F4A_7C15 } else { z }, spare: None }
    }

    /// Uniform in `[0, 1)`.
    pub fn uniform(&mut self) -> f64 {
        let mut s = self.state;
        s ^= s >> 12;
        s ^= s << 25;
        s ^= s >> 27;
        self.state = s;
        (s.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Standard normal.
    pub fn gaussian(&mut self) -> f64 {
        if let Some(z) = self.spare.take() {
            return z;
        }
        let a = 1.0 - self.uniform(); // (0, 1]
        let b = self.uniform();
        let r = math::sqrt(-2.0 * math::ln(a));
        let (s, c) = math::sin_cos(core::f64::consts::TAU * b);
        self.spare = Some(r * s);
        r * c
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn neighbouring_seeds_give_different_sequences() {
        // The state was once `seed ^ C | 1`: seeds 2k and 2k + 1 gave the same noise.
        let first: alloc::vec::Vec<u64> = (0..1000).map(|s| Rng::new(s).state).collect();
        let mut sorted = first.clone();
        sorted.sort_unstable();
        sorted.dedup();
        assert_eq!(sorted.len(), first.len());
        assert!(first.iter().all(|&s| s != 0));
        assert_ne!(Rng::new(2).uniform(), Rng::new(3).uniform());
    }

    #[test]
    fn gaussian_has_unit_variance() {
        let mut rng = Rng::new(5);
        let n = 200_000;
        let (mut sum, mut sq) = (0.0, 0.0);
        for _ in 0..n {
            let z = rng.gaussian();
            sum += z;
            sq += z * z;
        }
        let mean = sum / f64::from(n);
        assert!(mean.abs() < 0.01, "{mean}");
        assert!((sq / f64::from(n) - 1.0).abs() < 0.01, "{}", sq / f64::from(n));
    }
}
