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
    /// A generator from `seed` (0 is mapped to a fixed non-zero state).
    pub fn new(seed: u64) -> Self {
        Self { state: seed ^ 0x9E37_79B9_7F4A_7C15 | 1, spare: None }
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
