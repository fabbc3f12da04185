//! Input shaping for a lightly damped bending mode, designed in discrete time.
//!
//! A zero-vibration (ZV) shaper is a short train of positive impulses whose sum has a zero at
//! the mode's pole, so the vibrations they start cancel (Singer & Seering 1990; docs/design.md §7).
//! In continuous time the second impulse sits half a damped period after the first, which at
//! a sample rate of a few times the mode is between two samples. Rounding it to a sample
//! detunes the shaper; splitting it linearly leaves a residual. Here the taps are placed at
//! samples `0, n, n+1` (`n = ⌊π/(ωd·ts)⌋`) and their weights solved so that the shaper's
//! z-transform vanishes *exactly* at the discrete pole `p = exp((−ζωn + iωd)·ts)` and sums to
//! one: the held staircase it produces leaves no vibration at all once its last tap has
//! passed, at any rate. ZVD is ZV convolved with itself: a double zero at `p`, so the residual
//! grows only quadratically with a mis-identified frequency.

use alloc::vec::Vec;

use crate::error::ParameterError;
use crate::linear::BendingMode;
use crate::math;

/// Which shaper.
///
/// ```
/// use piezolin_core::{BendingMode, Shaper, ShaperKind};
/// let mode = BendingMode { freq_hz: 800.0, damping: 0.02 };
/// let zv = Shaper::new(mode, 1e-4, ShaperKind::Zv).unwrap();
/// let zvd = Shaper::new(mode, 1e-4, ShaperKind::Zvd).unwrap();
/// assert_eq!((zv.taps().len(), zvd.taps().len()), (3, 6));
/// assert!(zvd.delay_samples() > 1.9 * zv.delay_samples()); // robustness costs delay
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ShaperKind {
    /// Zero vibration: 3 taps, delay about half a damped period; sensitive to frequency error.
    Zv,
    /// Zero vibration and derivative: 6 taps, delay about one damped period; robust.
    Zvd,
}

/// A discrete-time ZV or ZVD shaper: an FIR filter with non-negative taps summing to one.
///
/// ```
/// use piezolin_core::{BendingMode, Shaper, ShaperKind};
/// let mode = BendingMode { freq_hz: 800.0, damping: 0.02 };
/// let mut s = Shaper::new(mode, 1e-4, ShaperKind::Zvd).unwrap();
/// let out: Vec<f64> = (0..20).map(|_| s.step(1.0)).collect();
/// assert!((out[19] - 1.0).abs() < 1e-12); // a step comes through whole once the taps passed
/// assert!(out[0] > 0.0 && out[0] < 0.5);
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct Shaper {
    /// `(delay in samples, weight)`.
    taps: Vec<(usize, f64)>,
    /// Past inputs, newest at `head`; length a power of two.
    buf: Vec<f64>,
    head: usize,
    centroid: f64,
}

impl Shaper {
    /// A shaper for `mode` at sample period `ts_s` [s], at rest (past inputs 0). Refuses a
    /// mode whose half damped period `π/ωd` is shorter than one sample: it cannot be shaped
    /// at this rate.
    pub fn new(mode: BendingMode, ts_s: f64, kind: ShaperKind) -> Result<Self, ParameterError> {
        mode.validate()?;
        crate::linear::require(ts_s.is_finite() && ts_s > 0.0, "ts_s", ts_s, "finite and > 0 s")?;
        let half_period = core::f64::consts::PI / mode.omega_d() / ts_s;
        crate::linear::require(
            half_period >= 1.0,
            "bending.freq_hz",
            mode.freq_hz,
            "low enough that half its damped period spans a sample (f < fs/2)",
        )?;
        let zv = zv_taps(mode, ts_s, math::floor(half_period) as usize);
        let taps = match kind {
            ShaperKind::Zv => zv.to_vec(),
            ShaperKind::Zvd => {
                let mut t: Vec<(usize, f64)> = Vec::new();
                for &(da, wa) in &zv {
                    for &(db, wb) in &zv {
                        match t.iter_mut().find(|(d, _)| *d == da + db) {
                            Some((_, w)) => *w += wa * wb,
                            None => t.push((da + db, wa * wb)),
                        }
                    }
                }
                t
            }
        };
        let longest = taps.iter().map(|t| t.0).max().unwrap_or(0);
        let len = (longest + 1).next_power_of_two();
        let centroid = taps.iter().map(|&(d, w)| d as f64 * w).sum();
        Ok(Self { taps, buf: alloc::vec![0.0; len], head: 0, centroid })
    }

    /// Feeds one sample; returns the shaped sample.
    #[inline]
    pub fn step(&mut self, x: f64) -> f64 {
        let mask = self.buf.len() - 1;
        self.head = (self.head + 1) & mask;
        self.buf[self.head] = x;
        self.taps.iter().map(|&(d, w)| w * self.buf[(self.head.wrapping_sub(d)) & mask]).sum()
    }

    /// The taps: `(delay [samples], weight)`, weights non-negative and summing to one.
    pub fn taps(&self) -> &[(usize, f64)] {
        &self.taps
    }

    /// Samples from the first tap to the last: after a step this long the output is whole.
    pub fn length_samples(&self) -> usize {
        self.taps.iter().map(|t| t.0).max().unwrap_or(0)
    }

    /// The low-frequency delay `Σ w_j·d_j` [samples]: a slow reference comes out this late.
    pub fn delay_samples(&self) -> f64 {
        self.centroid
    }

    /// Fills the past inputs with `x` (a reference that has been at `x` for long).
    pub fn settle_at(&mut self, x: f64) {
        self.buf.fill(x);
    }
}

/// Weights at delays `0, n, n+1` with `Σ w = 1` and `Σ w_j·p^(−d_j) = 0`.
fn zv_taps(mode: BendingMode, ts_s: f64, n: usize) -> [(usize, f64); 3] {
    // p^(−m) = exp(m·ζωn·ts)·(cos(m·ωd·ts) − i·sin(m·ωd·ts)).
    let sigma = mode.damping * mode.omega_n() * ts_s;
    let theta = mode.omega_d() * ts_s;
    let pow = |m: f64| {
        let r = math::exp(m * sigma);
        let (s, c) = math::sin_cos(m * theta);
        (r * c, -r * s)
    };
    let (r1, i1) = pow(n as f64);
    let (r2, i2) = pow(n as f64 + 1.0);
    // w0 + w1 + w2 = 1; w0 + w1·r1 + w2·r2 = 0; w1·i1 + w2·i2 = 0.
    // From the last, w1 = −w2·i2/i1 (i1 = 0 only if n·θ = π exactly: then w2 = 0).
    let (w1, w2, w0);
    if i1.abs() <= 1e-15 * r1.abs() {
        w2 = 0.0;
        w1 = 1.0 / (1.0 - r1);
        w0 = 1.0 - w1;
    } else {
        let q = -i2 / i1; // w1 = q·w2
                          // w0 = 1 − (q + 1)·w2; 1 − (q+1)w2 + q·w2·r1 + w2·r2 = 0.
        w2 = 1.0 / ((q + 1.0) - q * r1 - r2);
        w1 = q * w2;
        w0 = 1.0 - w1 - w2;
    }
    [(0, w0), (n, w1), (n + 1, w2)]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::linear::Bending;

    /// Peak-to-peak of the bending output after the shaper's taps passed, for a unit step
    /// shaped for `design` and applied to `truth`.
    fn residual(design: BendingMode, truth: BendingMode, fs: f64, kind: ShaperKind) -> f64 {
        let mut s = Shaper::new(design, 1.0 / fs, kind).unwrap();
        let mut b = Bending::new(truth, 1.0 / fs).unwrap();
        let start = s.length_samples() + 1;
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for k in 0..(fs * 0.05) as usize {
            let y = b.step(s.step(1.0));
            if k >= start {
                lo = lo.min(y);
                hi = hi.max(y);
            }
        }
        hi - lo
    }

    #[test]
    fn taps_are_positive_and_sum_to_one() {
        for fs in [4000.0, 10_000.0, 12_345.0, 100_000.0] {
            for kind in [ShaperKind::Zv, ShaperKind::Zvd] {
                let s = Shaper::new(BendingMode { freq_hz: 800.0, damping: 0.02 }, 1.0 / fs, kind).unwrap();
                assert!(s.taps().iter().all(|t| t.1 > 0.0), "{fs} {kind:?}: {:?}", s.taps());
                assert!((s.taps().iter().map(|t| t.1).sum::<f64>() - 1.0).abs() < 1e-14);
            }
        }
    }

    #[test]
    fn exact_mode_leaves_no_vibration() {
        let mode = BendingMode { freq_hz: 800.0, damping: 0.02 };
        for kind in [ShaperKind::Zv, ShaperKind::Zvd] {
            let r = residual(mode, mode, 10_000.0, kind);
            assert!(r < 1e-12, "{kind:?}: {r}");
        }
    }

    #[test]
    fn zvd_is_robust_to_ten_percent_frequency_error() {
        // Residual vibration relative to the unshaped step's (Singer & Seering's measure), with
        // the mode's frequency 10 % off: ZVD within the goal of 5 %, ZV not.
        let truth = BendingMode { freq_hz: 800.0, damping: 0.02 };
        let unshaped = {
            let mut b = Bending::new(truth, 1e-4).unwrap();
            let y: Vec<f64> = (0..500).map(|_| b.step(1.0)).collect();
            y.iter().copied().fold(f64::NEG_INFINITY, f64::max) - y[1..].iter().copied().fold(f64::INFINITY, f64::min)
        };
        for off in [0.9, 1.1] {
            let design = BendingMode { freq_hz: 800.0 * off, ..truth };
            let zv = residual(design, truth, 10_000.0, ShaperKind::Zv) / unshaped;
            let zvd = residual(design, truth, 10_000.0, ShaperKind::Zvd) / unshaped;
            assert!(zvd < 0.035 && zv > 0.1 && zv < 0.2, "{off}: zv {zv}, zvd {zvd}");
        }
    }

    #[test]
    fn refuses_a_mode_too_fast_for_the_rate() {
        let e = Shaper::new(BendingMode { freq_hz: 6000.0, damping: 0.02 }, 1e-4, ShaperKind::Zvd).unwrap_err();
        assert!(alloc::format!("{e}").starts_with("bending.freq_hz"), "{e}");
    }
}
