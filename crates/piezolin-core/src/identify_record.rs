//! A record prepared for the output-error fits of the hysteresis families: the samples to
//! simulate, and the runs where the model's output is constant, summarized.
//!
//! While the voltage is held the hysteresis does not move (it is rate independent), and once
//! the dynamics have settled (their free responses decayed below rounding, the dead time
//! passed) the model's output is one value for the rest of the hold. The sum of squared
//! errors over such a run is then `n·(m − ȳ)² + Σ (y − ȳ)²` for the model's value `m` and the
//! run's `n` readings with mean `ȳ`: a calibration record at 10 kHz is mostly creep holds
//! (6 of its 6.7 minutes), and each simulation of it then steps through the tenth that moves.
//! The held runs' statistics are computed once.

use alloc::vec::Vec;

/// The least length of a held run worth summarizing [samples].
const MIN_RUN: usize = 32;

/// A stretch of the record.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Piece {
    /// Samples `[start, end)` to simulate one by one.
    Samples {
        /// First sample.
        start: usize,
        /// One past the last.
        end: usize,
    },
    /// Samples over which the model's output is the one it had at the sample before.
    Held(Held),
}

/// A run of constant model output: its readings' count, mean [µm] and sum of squared
/// deviations from the mean [µm²].
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Held {
    pub readings: usize,
    pub mean: f64,
    pub ss: f64,
}

impl Held {
    /// The squared errors summed over the run for a model output `m` [µm].
    #[inline]
    pub(crate) fn cost(&self, m: f64) -> f64 {
        if self.readings == 0 {
            return 0.0;
        }
        let d = m - self.mean;
        self.readings as f64 * d * d + self.ss
    }
}

/// The record `(u, y)` (NaN in `y`: no reading) in pieces, with its readings' statistics.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Record<'a> {
    pub u: &'a [f64],
    pub y: &'a [f64],
    pub pieces: Vec<Piece>,
    /// How many readings there are, their mean [µm] and sum of squares about it [µm²].
    pub readings: usize,
    pub mean: f64,
    pub sst: f64,
}

impl<'a> Record<'a> {
    /// The record with every hold summarized from `settle` samples after its first on
    /// (`settle ≥ 1`: the dynamics' [`constant_after`](crate::identify_dynamics::Dynamics::constant_after),
    /// 1 without dynamics).
    pub(crate) fn new(u: &'a [f64], y: &'a [f64], settle: usize) -> Self {
        let settle = settle.max(1);
        let mut pieces = Vec::new();
        let mut next = 0; // first sample not yet in a piece
        let mut start = 0;
        for k in 1..=u.len() {
            if k < u.len() && u[k] == u[start] {
                continue;
            }
            let from = start + settle;
            if k >= from + MIN_RUN {
                if from > next {
                    pieces.push(Piece::Samples { start: next, end: from });
                }
                pieces.push(Piece::Held(held(&y[from..k])));
                next = k;
            }
            start = k;
        }
        if next < u.len() {
            pieces.push(Piece::Samples { start: next, end: u.len() });
        }
        let seen = || y.iter().filter(|v| !v.is_nan());
        let readings = seen().count();
        let mean = seen().sum::<f64>() / readings.max(1) as f64;
        let sst = seen().map(|v| (v - mean) * (v - mean)).sum();
        Self { u, y, pieces, readings, mean, sst }
    }

    /// How many samples are simulated one by one.
    #[cfg(test)]
    pub(crate) fn simulated(&self) -> usize {
        self.pieces.iter().map(|p| if let Piece::Samples { start, end } = p { end - start } else { 0 }).sum()
    }
}

/// The statistics of the readings in `y`.
fn held(y: &[f64]) -> Held {
    let seen = || y.iter().filter(|v| !v.is_nan());
    let readings = seen().count();
    let mean = seen().sum::<f64>() / readings.max(1) as f64;
    let ss = seen().map(|v| (v - mean) * (v - mean)).sum();
    Held { readings, mean, ss }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn holds_are_summarized_after_settling_and_the_cost_is_kept() {
        // A ramp, a hold of 200 samples with a missing reading, a short hold, a ramp.
        let mut u: Vec<f64> = (0..50).map(f64::from).collect();
        u.extend([49.0; 200]);
        u.extend([10.0; 20]);
        u.extend((0..30).map(f64::from));
        let mut y: Vec<f64> = u.iter().enumerate().map(|(k, v)| v + 0.01 * (k % 7) as f64).collect();
        y[120] = f64::NAN;
        let r = Record::new(&u, &y, 5);
        // The hold joins the ramp's last sample (49 V): a run of 201 from sample 49.
        assert_eq!(r.pieces.len(), 3, "{:?}", r.pieces);
        assert_eq!(r.pieces[0], Piece::Samples { start: 0, end: 54 });
        let Piece::Held(h) = r.pieces[1] else { panic!("{:?}", r.pieces) };
        assert_eq!(h.readings, 195);
        assert_eq!(r.simulated(), 54 + 50);
        // A constant model output m over the run: the summary's cost is the sum's.
        let m = 49.02;
        let direct: f64 = y[54..250].iter().filter(|v| !v.is_nan()).map(|v| (m - v) * (m - v)).sum();
        assert!((h.cost(m) - direct).abs() < 1e-10 * direct, "{} vs {direct}", h.cost(m));
        assert_eq!(r.readings, y.len() - 1);
    }
}
