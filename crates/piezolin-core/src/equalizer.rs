//! The prefilter's gain made flat at low frequencies, for sines and scans at tens of Hz.
//!
//! The moving average and the shaper have non-negative taps, so their gain falls as
//! `1 − c·ω²` (`ω` in rad/sample, `c` half their taps' variance [samples²]), and no filter
//! with non-negative taps escapes it; the bending mode the shaper leaves in place lifts the
//! actuator's gain by `(1 − 2ζ²)/(ωn·ts)²·ω²`. What is left, `c`, is a tracking error that
//! grows with the square of the frequency: a ZVD shaper for a 420 Hz mode at 10 kHz leaves a
//! 50 Hz sine 2 % short. [`Equalizer`] multiplies by `1 − c·s²`, a centred second difference
//! over `h` samples: `x − (c/h²)·(x[k+h] − 2x[k] + x[k−h])`. It has negative taps, so a step
//! through it dips before and overshoots after by `c/h²` of the step; `h` is
//! [`Equalizer::SPAN`]`·√|c|`, so that is about 2.8 %, and the centred difference is within 7 % of `ω²` up to
//! where `ω·h` reaches 0.9 (50 Hz behind a 420 Hz mode at 10 kHz). Symmetric taps: its phase
//! is a delay of `h` samples, which preview removes.

use alloc::vec::Vec;

/// `x − (c/h²)·Δ²ₕx`, delayed `h` samples (`c` = 0: the input passed through, undelayed).
///
/// ```
/// use piezolin_core::Equalizer;
/// let mut e = Equalizer::for_droop(16.0); // h = 6·√16 = 24 samples, c/h² = 1/36
/// assert_eq!(e.delay_samples(), 24);
/// let out: Vec<f64> = (0..60).map(|_| e.step(1.0)).collect();
/// let k = 16.0 / 576.0;
/// assert!(out[..24].iter().all(|&y| (y + k).abs() < 1e-12)); // a dip before the delayed step,
/// assert!(out[24..48].iter().all(|&y| (y - 1.0 - k).abs() < 1e-12)); // as much over after it,
/// assert!(out[48..].iter().all(|&y| y == 1.0)); // then the step, whole
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct Equalizer {
    /// The last `2h + 1` inputs, oldest overwritten first.
    past: Vec<f64>,
    next: usize,
    h: usize,
    /// `c/h²`.
    k: f64,
}

impl Equalizer {
    /// `h` in units of `√|c|`: the step's overshoot is about `1/SPAN²`.
    pub const SPAN: f64 = 6.0;

    /// The equalizer for a prefilter and actuator whose gain together is `1 − c·ω²` at low
    /// `ω` [rad/sample], `c` in samples², at rest (past inputs 0). A `c` that is 0 or not
    /// finite gives the identity.
    pub fn for_droop(c_samples2: f64) -> Self {
        if !c_samples2.is_finite() || c_samples2 == 0.0 {
            return Self { past: alloc::vec![0.0], next: 0, h: 0, k: 0.0 };
        }
        // At least one sample. c grows with the square of the prefilter's length: tens of
        // samples² for a ZVD shaper and a lag of a few samples, about 4·10⁶ for a moving
        // average of a second at 10 kHz (h about 12 000 samples, a 1.2 s longer preview).
        let h = crate::math::ceil(Self::SPAN * crate::math::sqrt(c_samples2.abs())).max(1.0) as usize;
        Self { past: alloc::vec![0.0; 2 * h + 1], next: 0, h, k: c_samples2 / (h * h) as f64 }
    }

    /// Feeds one sample; returns the equalized sample `h` earlier.
    #[inline]
    pub fn step(&mut self, x: f64) -> f64 {
        let n = self.past.len();
        self.past[self.next] = x;
        // `back` ≤ 2h = n − 1, so one wrap is enough (no division per sample).
        let at = |back: usize| {
            let i = self.next + n - back;
            self.past[if i >= n { i - n } else { i }]
        };
        let (newest, middle, oldest) = (x, at(self.h), at(2 * self.h));
        self.next = if self.next + 1 == n { 0 } else { self.next + 1 };
        middle - self.k * (newest - 2.0 * middle + oldest)
    }

    /// How late the output comes, `h` [samples], at every frequency.
    pub fn delay_samples(&self) -> usize {
        self.h
    }

    /// Fills the past inputs with `x` (a reference that has been at `x` for long).
    pub fn settle_at(&mut self, x: f64) {
        self.past.fill(x);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::sin;

    /// The gain at `w` [rad/sample] of `Equalizer::for_droop(c)` on a sine of amplitude
    /// `droop(w)`, against the sine `h` samples earlier.
    fn gain_after(c: f64, w: f64, droop: impl Fn(f64) -> f64) -> f64 {
        let mut e = Equalizer::for_droop(c);
        let h = e.delay_samples();
        let (mut num, mut den) = (0.0, 0.0);
        for k in 0..20_000usize {
            let y = e.step(droop(w) * sin(w * k as f64));
            if k > 2 * h {
                let r = sin(w * (k - h) as f64);
                num += y * r;
                den += r * r;
            }
        }
        num / den
    }

    #[test]
    fn a_drooping_gain_comes_out_flat_and_on_a_whole_sample_delay() {
        // A ZVD-like droop of 22 samples² (a 420 Hz mode at 10 kHz): 50 Hz is w = 0.0314.
        let c = 22.0;
        let droop = |w: f64| 1.0 - c * w * w;
        for f_hz in [1.0, 10.0, 20.0, 50.0] {
            let w = core::f64::consts::TAU * f_hz / 10_000.0;
            let flat = gain_after(c, w, droop);
            let left = (flat - 1.0).abs();
            assert!(left < 0.1 * c * w * w && left < 2e-3, "{f_hz} Hz: gain {flat} (uncorrected {})", droop(w));
        }
        let mut e = Equalizer::for_droop(c);
        assert_eq!(e.delay_samples(), 29); // ⌈6·√22⌉
                                           // Symmetric taps: a ramp comes out exactly delayed, unbent.
        let out: Vec<f64> = (0..200).map(|k| e.step(f64::from(k))).collect();
        assert!(out[58..].iter().enumerate().all(|(i, &y)| (y - (i + 58 - 29) as f64).abs() < 1e-9));
    }

    #[test]
    fn a_step_dips_before_and_overshoots_after_by_c_over_h_squared() {
        let mut e = Equalizer::for_droop(22.0);
        let out: Vec<f64> = (0..200).map(|_| e.step(1.0)).collect();
        let k = 22.0 / (29.0 * 29.0); // 2.6 %
        assert!(out[..29].iter().all(|&y| (y + k).abs() < 1e-12));
        assert!(out[29..58].iter().all(|&y| (y - 1.0 - k).abs() < 1e-12));
        assert!(out[58..].iter().all(|&y| y == 1.0));
        // A negative droop (a gain that rises) is taken down the same way.
        let mut up = Equalizer::for_droop(-22.0);
        assert!((up.step(1.0) - k).abs() < 1e-12);
    }

    #[test]
    fn no_droop_passes_the_input_through() {
        for c in [0.0, f64::NAN] {
            let mut e = Equalizer::for_droop(c);
            assert_eq!((e.delay_samples(), e.step(3.5), e.step(-1.0)), (0, 3.5, -1.0));
        }
    }
}
