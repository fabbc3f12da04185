//! A centred moving average of the reference: the prefilter's bound on the voltage a step asks.
//!
//! Inverting the model's lag exactly asks, for a reference step `Δ`, a first sample of
//! `Δ/(1 − a)` (about `τ/ts·Δ`: 29 `Δ` for a 2.9 ms lag at 10 kHz), which no amplifier slews
//! to. A moving average of `N` samples turns the step into a ramp over `N` samples, so the
//! lag's inverse asks at most about `(1 + τ/(N·ts))·Δ`. Its taps are equal and symmetric about
//! `(N − 1)/2`, a whole number of samples for odd `N`: its phase is exactly that delay at every
//! frequency, which preview removes, and its only error on a sine is the gain `sin(Nω/2) /
//! (N·sin(ω/2))`, `1 − (N² − 1)·ω²/24` for slow ones (0.9 % low at 50 Hz for `N` = 15 at
//! 10 kHz: test `a_sine_comes_out_delayed_by_whole_samples_with_the_gain_of_its_taps`).
//! A first-order pole in its place (`1/(τf·s + 1)`) leaves a phase that is not a delay, which
//! draws a loop (bench/README.md, "Random actuators").

use alloc::vec::Vec;

use crate::error::ParameterError;

/// The mean of the last `N` inputs (`N` odd, ≥ 1); `N = 1` passes the input through.
///
/// ```
/// use piezolin_core::Smoother;
/// let mut s = Smoother::new(5);
/// let out: Vec<f64> = (0..7).map(|_| s.step(10.0)).collect();
/// assert_eq!(out, [2.0, 4.0, 6.0, 8.0, 10.0, 10.0, 10.0]); // a step becomes a ramp
/// assert_eq!(s.delay_samples(), 2); // centred: preview two samples removes the delay
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct Smoother {
    /// The last `N` inputs, oldest overwritten first.
    past: Vec<f64>,
    next: usize,
    /// `Σ past`, summed afresh once per `N` samples so that rounding cannot build up over hours.
    sum: f64,
}

impl Smoother {
    /// A moving average of `taps` samples, at rest (past inputs 0). An even `taps` is made odd
    /// (one more), `0` is `1`, so that the delay is a whole number of samples.
    pub fn new(taps: usize) -> Self {
        let n = taps.max(1) | 1;
        Self { past: alloc::vec![0.0; n], next: 0, sum: 0.0 }
    }

    /// The moving average for a window of `window_s` [s] at sample period `ts_s` [s]: the odd
    /// number of samples nearest to `window_s/ts_s` (`N = 2·⌊window_s/(2·ts_s)⌋ + 1`); a
    /// window under two samples gives `N = 1`. Refuses a window that is negative, not finite,
    /// or longer than a second.
    pub fn for_window(window_s: f64, ts_s: f64) -> Result<Self, ParameterError> {
        crate::linear::require(
            window_s.is_finite() && (0.0..=1.0).contains(&window_s),
            "smoothing_s",
            window_s,
            "finite, between 0 and 1 s",
        )?;
        crate::linear::require(ts_s.is_finite() && ts_s > 0.0, "ts_s", ts_s, "finite and > 0 s")?;
        // The nudge keeps a window of exactly an even number of samples from rounding down
        // on the last bit of the division (6e-4 s at 1e-4 s is 5.999…).
        let half = crate::math::floor(window_s / (2.0 * ts_s) + 1e-9);
        Ok(Self::new(2 * half as usize + 1))
    }

    /// Feeds one sample; returns the mean of the last `N`.
    #[inline]
    pub fn step(&mut self, x: f64) -> f64 {
        if self.past.len() == 1 {
            return x; // no lag to average over: the identity, no work per sample
        }
        self.sum += x - self.past[self.next];
        self.past[self.next] = x;
        self.next += 1;
        if self.next == self.past.len() {
            self.next = 0;
            self.sum = self.past.iter().sum();
        }
        self.sum / self.past.len() as f64
    }

    /// The number of samples averaged, `N` (odd).
    pub fn taps(&self) -> usize {
        self.past.len()
    }

    /// How late a slow reference comes out, `(N − 1)/2` [samples], at every frequency.
    pub fn delay_samples(&self) -> usize {
        (self.past.len() - 1) / 2
    }

    /// Fills the past inputs with `x` (a reference that has been at `x` for long).
    pub fn settle_at(&mut self, x: f64) {
        self.past.fill(x);
        self.sum = x * self.past.len() as f64;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn window_is_rounded_to_an_odd_number_of_samples() {
        let n = |w: f64| Smoother::for_window(w, 1e-4).unwrap().taps();
        assert_eq!([n(0.0), n(1e-4), n(3e-4), n(5e-4), n(6e-4), n(1.45e-3), n(1.61e-3)], [1, 1, 3, 5, 7, 15, 17]);
        let err = alloc::format!("{}", Smoother::for_window(-1e-3, 1e-4).unwrap_err());
        assert!(err.starts_with("smoothing_s") && err.contains("-0.001"), "{err}");
        assert!(Smoother::for_window(f64::NAN, 1e-4).is_err());
        assert_eq!(Smoother::new(4).taps(), 5);
    }

    #[test]
    fn a_sine_comes_out_delayed_by_whole_samples_with_the_gain_of_its_taps() {
        let (n, w) = (15usize, core::f64::consts::TAU * 50.0 / 10_000.0);
        let mut s = Smoother::new(n);
        let x = |k: usize| crate::math::sin(w * k as f64);
        let gain = crate::math::sin(n as f64 * w / 2.0) / (n as f64 * crate::math::sin(w / 2.0));
        for k in 0..400 {
            let y = s.step(x(k));
            if k >= n {
                assert!((y - gain * x(k - 7)).abs() < 1e-12, "sample {k}");
            }
        }
        assert!((1.0 - gain - 0.0092).abs() < 1e-4, "{gain}");
    }
}
