//! Tracking and hysteresis metrics (docs/design.md §2), one definition used everywhere.

use alloc::vec;

use crate::error::{check_finite, check_same_len, InputError};
use crate::math;

/// What the loop width is divided by in [`hysteresis_percent`].
/// # Example
/// ```
/// use piezolin_core::{hysteresis_percent, Normalization};
///
/// // An output that lags its input by 90° draws a circle: width 2 at x = 0, peak 1, span 2.
/// let n = 1000;
/// let x: Vec<f64> = (0..n).map(|k| (core::f64::consts::TAU * k as f64 / n as f64).sin()).collect();
/// let y: Vec<f64> = (0..n).map(|k| -(core::f64::consts::TAU * k as f64 / n as f64).cos()).collect();
/// let peak = hysteresis_percent(&x, &y, Normalization::Peak)?;
/// let span = hysteresis_percent(&x, &y, Normalization::Span)?;
/// assert!((peak - 200.0).abs() < 0.5 && (span - 100.0).abs() < 0.5);
/// # Ok::<(), piezolin_core::InputError>(())
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Normalization {
    /// The output's peak absolute value (the paper's definition, the default).
    #[default]
    Peak,
    /// The output's span, `max − min`.
    Span,
}

/// Number of input levels at which the loop's vertical width is measured.
const LEVELS: usize = 2001;

/// Hysteresis in percent: the largest vertical width of the `(x, y)` loop, divided by the
/// output's peak absolute value (or its span), × 100.
///
/// Pass whole steady periods. The width is measured at [`LEVELS`] evenly spaced input levels
/// across the input's range: at each level, the spread of `y` over every crossing of the
/// polyline through the samples. [`LoopWidth`] gives the same number from samples in parts.
pub fn hysteresis_percent(x: &[f64], y: &[f64], norm: Normalization) -> Result<f64, InputError> {
    check_same_len("x", x, "y", y)?;
    check_finite("x", x)?;
    check_finite("y", y)?;
    if x.len() < 3 {
        return Err(too_short(x.len()));
    }
    let (xmin, xmax) = min_max(x);
    let mut width = LoopWidth::new(xmin, xmax)?;
    width.add(x, y)?;
    width.percent(norm)
}

fn too_short(len: usize) -> InputError {
    InputError::TooShort { name: "x", len, needed: 3, why: "a loop needs a rising and a falling branch" }
}

/// [`hysteresis_percent`] accumulated over a series given in consecutive parts, in memory
/// that does not grow with it: the input's range must be known first (a pass for `min` and
/// `max` of `x`), then every part goes through [`LoopWidth::add`] in order. The levels, the
/// crossings and the spread at each level are those of [`hysteresis_percent`], computed with
/// the same operations, so the result is the same number.
/// # Example
/// ```
/// use piezolin_core::{hysteresis_percent, LoopWidth, Normalization};
///
/// let n = 1000;
/// let x: Vec<f64> = (0..n).map(|k| (core::f64::consts::TAU * k as f64 / n as f64).sin()).collect();
/// let y: Vec<f64> = (0..n).map(|k| -(core::f64::consts::TAU * k as f64 / n as f64).cos()).collect();
/// let mut width = LoopWidth::new(-1.0, 1.0)?;
/// for (xs, ys) in x.chunks(300).zip(y.chunks(300)) {
///     width.add(xs, ys)?;
/// }
/// let (lo, hi) = x.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &v| (l.min(v), h.max(v)));
/// let mut exact = LoopWidth::new(lo, hi)?;
/// exact.add(&x, &y)?;
/// assert_eq!(exact.percent(Normalization::Peak)?, hysteresis_percent(&x, &y, Normalization::Peak)?);
/// # Ok::<(), piezolin_core::InputError>(())
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct LoopWidth {
    x_min: f64,
    x_max: f64,
    /// Input between levels.
    step: f64,
    /// Lowest and highest `y` at each level's crossings so far.
    lo: vec::Vec<f64>,
    hi: vec::Vec<f64>,
    /// The last sample added: the next part's first segment starts there.
    last: Option<(f64, f64)>,
    y_min: f64,
    y_max: f64,
    samples: usize,
}

impl LoopWidth {
    /// An empty loop over inputs in `[x_min, x_max]` (the range of every `x` to come).
    pub fn new(x_min: f64, x_max: f64) -> Result<Self, InputError> {
        for (name, v) in [("x_min", x_min), ("x_max", x_max)] {
            if !v.is_finite() {
                return Err(InputError::OutOfRange { name, value: v, expected: "finite" });
            }
        }
        if x_max < x_min {
            return Err(InputError::OutOfRange { name: "x_max", value: x_max, expected: "at least x_min" });
        }
        Ok(Self {
            x_min,
            x_max,
            step: (x_max - x_min) / (LEVELS - 1) as f64,
            lo: vec![f64::INFINITY; LEVELS],
            hi: vec![f64::NEG_INFINITY; LEVELS],
            last: None,
            y_min: f64::INFINITY,
            y_max: f64::NEG_INFINITY,
            samples: 0,
        })
    }

    /// Samples added so far.
    pub fn samples(&self) -> usize {
        self.samples
    }

    /// The next part of the series (any length, empty too). Errors name the sample by its
    /// index in the whole series; a part with a bad sample is not added.
    pub fn add(&mut self, x: &[f64], y: &[f64]) -> Result<(), InputError> {
        let at = |e: InputError| match e {
            InputError::NonFinite { name, index, value } => {
                InputError::NonFinite { name, index: index + self.samples, value }
            }
            e => e,
        };
        check_same_len("x", x, "y", y)?;
        check_finite("x", x).map_err(at)?;
        check_finite("y", y).map_err(at)?;
        if let Some(&v) = x.iter().find(|&&v| v < self.x_min || v > self.x_max) {
            return Err(InputError::OutOfRange { name: "x", value: v, expected: "within [x_min, x_max] given to new" });
        }
        let (ymin, ymax) = min_max(y);
        self.y_min = self.y_min.min(ymin);
        self.y_max = self.y_max.max(ymax);
        let mut prev = self.last;
        for (&x1, &y1) in x.iter().zip(y) {
            if let Some((x0, y0)) = prev {
                self.segment(x0, y0, x1, y1);
            }
            prev = Some((x1, y1));
        }
        self.last = prev;
        self.samples += x.len();
        Ok(())
    }

    /// The crossings of the levels by the segment from `(x0, y0)` to `(x1, y1)`.
    fn segment(&mut self, x0: f64, y0: f64, x1: f64, y1: f64) {
        if x0 == x1 || self.x_max <= self.x_min {
            return;
        }
        let (xmin, step) = (self.x_min, self.step);
        let (a, b) = if x0 < x1 { (x0, x1) } else { (x1, x0) };
        let first = math::ceil((a - xmin) / step) as usize;
        let last = (math::floor((b - xmin) / step) as usize).min(LEVELS - 1);
        for j in first..=last {
            let level = xmin + j as f64 * step;
            let t = (level - x0) / (x1 - x0);
            let yy = y0 + t * (y1 - y0);
            self.lo[j] = self.lo[j].min(yy);
            self.hi[j] = self.hi[j].max(yy);
        }
    }

    /// Hysteresis in percent of the samples added ([`hysteresis_percent`]); at least 3 are needed.
    pub fn percent(&self, norm: Normalization) -> Result<f64, InputError> {
        if self.samples < 3 {
            return Err(too_short(self.samples));
        }
        let denom = match norm {
            Normalization::Peak => self.y_max.abs().max(self.y_min.abs()),
            Normalization::Span => self.y_max - self.y_min,
        };
        if self.x_max <= self.x_min || denom == 0.0 {
            return Ok(0.0);
        }
        let width = self.lo.iter().zip(&self.hi).filter(|(l, h)| h >= l).map(|(l, h)| h - l).fold(0.0, f64::max);
        Ok(100.0 * width / denom)
    }
}

/// The complex amplitude of `x`'s component at `f_hz`, by DFT over the largest whole number
/// of periods at the end of `x`: `(re, im)`, scaled so `|·|` is the sine's amplitude.
fn fundamental(name: &'static str, x: &[f64], fs_hz: f64, f_hz: f64) -> Result<(f64, f64), InputError> {
    check_finite(name, x)?;
    if !(fs_hz.is_finite() && fs_hz > 0.0) {
        return Err(InputError::OutOfRange { name: "fs", value: fs_hz, expected: "finite and > 0 Hz" });
    }
    if !(f_hz.is_finite() && f_hz > 0.0 && f_hz < fs_hz / 2.0) {
        return Err(InputError::OutOfRange { name: "f", value: f_hz, expected: "finite, > 0 Hz and below fs/2" });
    }
    let per_period = fs_hz / f_hz;
    let periods = math::floor(x.len() as f64 / per_period);
    if periods < 1.0 {
        return Err(InputError::TooShort {
            name,
            len: x.len(),
            needed: math::ceil(per_period) as usize,
            why: "the DFT needs at least one whole period of the fundamental",
        });
    }
    let m = (math::round(periods * per_period) as usize).min(x.len());
    let start = x.len() - m;
    let w = core::f64::consts::TAU * f_hz / fs_hz;
    let (mut re, mut im) = (0.0, 0.0);
    for (k, &v) in x[start..].iter().enumerate() {
        let (s, c) = math::sin_cos(w * k as f64);
        re += v * c;
        im -= v * s;
    }
    let scale = 2.0 / m as f64;
    Ok((re * scale, im * scale))
}

/// Phase lag [degrees] of `output` behind `reference` at `f_hz`: the phase of the reference's
/// fundamental minus the output's, by DFT over whole steady periods, wrapped to (−180, 180].
pub fn phase_lag_deg(reference: &[f64], output: &[f64], fs_hz: f64, f_hz: f64) -> Result<f64, InputError> {
    check_same_len("reference", reference, "output", output)?;
    let (rr, ri) = fundamental("reference", reference, fs_hz, f_hz)?;
    let (or, oi) = fundamental("output", output, fs_hz, f_hz)?;
    // arg(R) − arg(O) = arg(R · conj(O)).
    let re = rr * or + ri * oi;
    let im = ri * or - rr * oi;
    Ok(math::atan2(im, re).to_degrees())
}

/// Gain at `f_hz`: the output fundamental's amplitude over the reference's.
pub fn gain(reference: &[f64], output: &[f64], fs_hz: f64, f_hz: f64) -> Result<f64, InputError> {
    check_same_len("reference", reference, "output", output)?;
    let (rr, ri) = fundamental("reference", reference, fs_hz, f_hz)?;
    let (or, oi) = fundamental("output", output, fs_hz, f_hz)?;
    let r = math::sqrt(rr * rr + ri * ri);
    if r == 0.0 {
        return Err(InputError::OutOfRange {
            name: "reference",
            value: 0.0,
            expected: "a non-zero component at f (its fundamental amplitude is 0)",
        });
    }
    Ok(math::sqrt(or * or + oi * oi) / r)
}

/// Tracking error of `output` against `reference` (same unit, e.g. µm).
/// # Example
/// ```
/// use piezolin_core::tracking_error;
///
/// let reference = [1.0, -1.0, 1.0, -1.0]; // std 1
/// let output = [1.5, -1.0, 1.0, -1.5];
/// let e = tracking_error(&reference, &output)?;
/// assert_eq!(e.max, 0.5);
/// assert!((e.rms - (0.5f64 / 4.0).sqrt()).abs() < 1e-15 && (e.nrmse - e.rms).abs() < 1e-15);
/// # Ok::<(), piezolin_core::InputError>(())
/// ```
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackingError {
    /// RMS of `output − reference`.
    pub rms: f64,
    /// Largest `|output − reference|`.
    pub max: f64,
    /// `rms / std(reference)`; infinite when the reference is constant and the error is not 0.
    pub nrmse: f64,
}

/// RMS, max and normalized RMS of `output − reference`.
pub fn tracking_error(reference: &[f64], output: &[f64]) -> Result<TrackingError, InputError> {
    check_same_len("reference", reference, "output", output)?;
    check_finite("reference", reference)?;
    check_finite("output", output)?;
    if reference.is_empty() {
        return Err(InputError::TooShort { name: "reference", len: 0, needed: 1, why: "an error needs samples" });
    }
    let n = reference.len() as f64;
    let (mut sq, mut max) = (0.0, 0.0f64);
    for (r, o) in reference.iter().zip(output) {
        let e = o - r;
        sq += e * e;
        max = max.max(e.abs());
    }
    let rms = math::sqrt(sq / n);
    let mean = reference.iter().sum::<f64>() / n;
    let var = reference.iter().map(|r| (r - mean) * (r - mean)).sum::<f64>() / n;
    let std = math::sqrt(var);
    let nrmse = if rms == 0.0 { 0.0 } else { rms / std };
    Ok(TrackingError { rms, max, nrmse })
}

fn min_max(x: &[f64]) -> (f64, f64) {
    x.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| (lo.min(v), hi.max(v)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use alloc::vec::Vec;
    use core::f64::consts::TAU;

    fn wave(n: usize, fs: f64, f: f64, amp: f64, phase: f64) -> Vec<f64> {
        (0..n).map(|k| amp * math::sin(TAU * f * k as f64 / fs + phase)).collect()
    }

    #[test]
    fn phase_and_gain_of_known_sines() {
        let r = wave(1000, 1000.0, 2.0, 3.0, 0.0);
        let o = wave(1000, 1000.0, 2.0, 1.5, -0.3);
        assert!((phase_lag_deg(&r, &o, 1000.0, 2.0).unwrap() - 0.3f64.to_degrees()).abs() < 1e-9);
        assert!((gain(&r, &o, 1000.0, 2.0).unwrap() - 0.5).abs() < 1e-12);
    }

    #[test]
    fn ellipse_hysteresis_is_its_width() {
        // y = sin(t − φ) against x = sin t: vertical width at x = 0 is 2·sin φ, peak 1.
        let phi = 0.4f64;
        let x = wave(4000, 4000.0, 1.0, 1.0, 0.0);
        let y = wave(4000, 4000.0, 1.0, 1.0, -phi);
        let hp = hysteresis_percent(&x, &y, Normalization::Peak).unwrap();
        assert!((hp - 200.0 * math::sin(phi)).abs() < 0.1, "{hp}");
        let hs = hysteresis_percent(&x, &y, Normalization::Span).unwrap();
        assert!((hs - 100.0 * math::sin(phi)).abs() < 0.1, "{hs}");
        // A single-valued curve has none.
        assert!(hysteresis_percent(&x, &x, Normalization::Peak).unwrap() < 1e-9);
    }

    #[test]
    fn loop_width_in_parts_is_the_whole_series_number() {
        // A noisy, lagging loop with repeated x values and flat stretches, cut every way.
        let mut rng = crate::rng::Rng::new(7);
        let n = 5000;
        let x: Vec<f64> =
            (0..n).map(|k| math::round(40.0 * math::sin(TAU * 3.0 * k as f64 / n as f64)) / 4.0).collect();
        let y: Vec<f64> = (0..n)
            .map(|k| 10.0 * math::sin(TAU * 3.0 * k as f64 / n as f64 - 0.3) + 0.1 * (rng.uniform() - 0.5))
            .collect();
        let (lo, hi) = min_max(&x);
        for norm in [Normalization::Peak, Normalization::Span] {
            let whole = hysteresis_percent(&x, &y, norm).unwrap();
            assert!(whole > 1.0);
            for part in [1, 2, 3, 7, 1000, 4999, 5000, 6000] {
                let mut w = LoopWidth::new(lo, hi).unwrap();
                w.add(&[], &[]).unwrap();
                for (xs, ys) in x.chunks(part).zip(y.chunks(part)) {
                    w.add(xs, ys).unwrap();
                }
                assert_eq!(w.samples(), n);
                assert_eq!(w.percent(norm).unwrap().to_bits(), whole.to_bits(), "parts of {part}");
            }
        }
        // A constant input has no loop, in parts or not.
        let mut w = LoopWidth::new(1.0, 1.0).unwrap();
        w.add(&[1.0; 4], &[0.0, 1.0, 2.0, 3.0]).unwrap();
        assert_eq!(w.percent(Normalization::Peak).unwrap(), 0.0);
    }

    #[test]
    fn loop_width_refuses_what_it_cannot_measure() {
        assert!(matches!(LoopWidth::new(1.0, 0.0), Err(InputError::OutOfRange { name: "x_max", .. })));
        assert!(matches!(LoopWidth::new(f64::NAN, 0.0), Err(InputError::OutOfRange { name: "x_min", .. })));
        let mut w = LoopWidth::new(-1.0, 1.0).unwrap();
        w.add(&[0.0, 0.5], &[0.0, 0.0]).unwrap();
        assert!(matches!(w.percent(Normalization::Peak), Err(InputError::TooShort { len: 2, .. })));
        let e = w.add(&[0.0, f64::NAN], &[0.0; 2]).unwrap_err();
        assert!(matches!(e, InputError::NonFinite { name: "x", index: 3, .. }), "{e:?}");
        assert!(matches!(w.add(&[2.0], &[0.0]), Err(InputError::OutOfRange { name: "x", value, .. }) if value == 2.0));
        assert_eq!(w.samples(), 2);
    }

    #[test]
    fn errors_name_the_problem() {
        let e = hysteresis_percent(&[0.0, 1.0, f64::NAN], &[0.0; 3], Normalization::Peak).unwrap_err();
        assert!(matches!(e, InputError::NonFinite { name: "x", index: 2, .. }), "{e:?}");
        assert!(matches!(gain(&[0.0; 10], &[0.0; 10], 10.0, 0.5), Err(InputError::TooShort { .. })));
        assert!(matches!(phase_lag_deg(&[0.0; 10], &[0.0; 9], 10.0, 1.0), Err(InputError::LengthMismatch { .. })));
        assert!(matches!(gain(&[0.0; 10], &[0.0; 10], 10.0, 6.0), Err(InputError::OutOfRange { name: "f", .. })));
    }

    #[test]
    fn tracking_error_values() {
        let r = [1.0, -1.0, 1.0, -1.0];
        let o = [1.5, -1.0, 1.0, -1.5];
        let t = tracking_error(&r, &o).unwrap();
        assert!((t.rms - math::sqrt(0.5 / 4.0)).abs() < 1e-15);
        assert_eq!(t.max, 0.5);
        assert!((t.nrmse - t.rms).abs() < 1e-15);
    }
}
