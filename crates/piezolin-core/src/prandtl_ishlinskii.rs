//! Prandtl–Ishlinskii hysteresis with asymmetric play operators.
//!
//! ```text
//! F_j[v]_k = max(v_k − r⁺_j, min(v_k + r⁻_j, F_j[v]_(k−1)))      y = p0·v + Σ p_j·F_j[v]
//! ```
//!
//! A play follows `v − r⁺` while its input rises past it, `v + r⁻` while it falls past it, and
//! holds in between. With `r⁺ = r⁻ = r` it is the classic play of half-width `r`; with
//! `r⁺ ≠ r⁻` it is the classic play of half-width `(r⁺ + r⁻)/2` on the input shifted by
//! `(r⁺ − r⁻)/2`, so a sum of plays with different shifts makes a loop that is shifted and
//! asymmetric about its centre line. This extension was chosen over the modified PI of Gu &
//! Zhu (plays plus a memoryless polynomial) because it keeps `y` piecewise linear in `v` from
//! any state, so the compensator's in-sample solve stays the exact analytic inverse (a walk
//! over breakpoints, no iteration), and because the memoryless polynomial is available for
//! every family as the [`InputMap`](crate::InputMap) in front of the hysteresis.
//!
//! **Thresholds sorted both ways.** The plays must be ordered with `r⁺` and `r⁻` both
//! non-decreasing. Then, from rest, the plays moving at any time are always the first `j` in
//! that order (if play `j` follows its input, every play before it does: the invariant
//! `−(r⁻_j − r⁻_i) ≤ F_i − F_j ≤ r⁺_j − r⁺_i` for `i < j` holds at rest and every step keeps
//! it), so the slopes `y` can have are exactly the cumulative sums `p0 + p_1 + … + p_j`, and
//! the model is invertible when they are all positive (weights may be negative).
//!
//! **Exact and rate independent.** A step from `v0` to `v1` is one monotone piece, on which
//! the play's update above is its exact output: no sub-steps, any rate.
//!
//! **The in-sample solve.** For `S(v) + K·v = T` ([`PrandtlIshlinskii::solve`]), `S` is
//! piecewise linear from the current state with breakpoints where each resting play starts to
//! move (`F_j + r⁺_j` rising, `F_j − r⁻_j` falling, in play order): walk them from the current
//! voltage, adding each play's weight to the slope, until the piece containing `T`, and solve
//! that linear piece. For the classic symmetric model with `K = 0` this is the Krejci–Kuhnen
//! inverse model (a test shows the voltages agree).

use alloc::vec::Vec;

use crate::boucwen::BoucWenParams;
use crate::error::ParameterError;
use crate::linear::require;

/// The play's update `max(lo, min(hi, f))` for finite values (`lo ≤ hi`), as plain comparisons.
#[inline]
fn clamp(f: f64, lo: f64, hi: f64) -> f64 {
    let m = if f < hi { f } else { hi };
    if m > lo {
        m
    } else {
        lo
    }
}

/// One play operator with its weight.
///
/// ```
/// use piezolin_core::Play;
/// // Half-width 10 V, shifted by +2 V: starts to follow a rising input 12 V above its output.
/// let p = Play::shifted(10.0, 2.0, 0.05);
/// assert_eq!((p.r_up_v, p.r_down_v), (12.0, 8.0));
/// ```
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Play {
    /// Rising threshold `r⁺` [V], finite and `≥ 0`: a rising input drags the output along at
    /// `v − r⁺`.
    pub r_up_v: f64,
    /// Falling threshold `r⁻` [V], finite and `≥ 0`: a falling input drags it along at `v + r⁻`.
    pub r_down_v: f64,
    /// Weight `p` [µm/V], finite (may be negative if the slopes stay positive).
    pub weight_um_per_v: f64,
}

impl Play {
    /// The classic play of half-width `r_v` on the input shifted by `shift_v` [V]
    /// (`r⁺ = r + shift`, `r⁻ = r − shift`; `|shift| ≤ r`).
    pub fn shifted(r_v: f64, shift_v: f64, weight_um_per_v: f64) -> Self {
        Self { r_up_v: r_v + shift_v, r_down_v: r_v - shift_v, weight_um_per_v }
    }
}

/// A Prandtl–Ishlinskii model's parameters: `y = p0·v + Σ p_j·F_j[v]` [µm].
///
/// ```
/// use piezolin_core::{Play, PrandtlIshlinskiiParams};
/// let p = PrandtlIshlinskiiParams {
///     p0_um_per_v: 1.0,
///     plays: vec![Play::shifted(5.0, 1.0, 0.3), Play::shifted(20.0, 3.0, -0.2)],
/// };
/// assert!(p.validate().is_ok());
/// assert_eq!(p.min_slope(), (1.0, 0)); // slopes 1, 1.3, 1.1: least with no play moving
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct PrandtlIshlinskiiParams {
    /// Weight of the input itself `p0` [µm/V], finite and `≥ 0`: the slope at rest.
    pub p0_um_per_v: f64,
    /// The plays, `r⁺` and `r⁻` both non-decreasing along the list.
    pub plays: Vec<Play>,
}

impl PrandtlIshlinskiiParams {
    /// The classic symmetric model from `(threshold [V], weight [µm/V])` pairs.
    pub fn symmetric(p0_um_per_v: f64, plays: &[(f64, f64)]) -> Self {
        Self { p0_um_per_v, plays: plays.iter().map(|&(r, w)| Play::shifted(r, 0.0, w)).collect() }
    }

    /// Checks every value (finite, `p0 ≥ 0`, thresholds `≥ 0` and sorted both ways) and that
    /// nothing overflows for inputs within ±[`BoucWenParams::RANGE_V`]; errors name
    /// `p0_um_per_v` or the play's field (`plays.r_up_v`, …).
    pub fn validate(&self) -> Result<(), ParameterError> {
        let p0 = self.p0_um_per_v;
        require(p0.is_finite() && p0 >= 0.0, "p0_um_per_v", p0, "finite and >= 0 µm/V")?;
        require((p0 * BoucWenParams::RANGE_V).is_finite(), "p0_um_per_v", p0, "small enough that p0·10 kV is finite")?;
        let (mut up, mut down, mut total) = (0.0, 0.0, 0.0);
        for play in &self.plays {
            let Play { r_up_v, r_down_v, weight_um_per_v: w } = *play;
            require(r_up_v.is_finite() && r_up_v >= 0.0, "plays.r_up_v", r_up_v, "finite and >= 0 V")?;
            require(r_down_v.is_finite() && r_down_v >= 0.0, "plays.r_down_v", r_down_v, "finite and >= 0 V")?;
            require(r_up_v >= up, "plays.r_up_v", r_up_v, ">= the previous play's (sorted rising thresholds)")?;
            require(
                r_down_v >= down,
                "plays.r_down_v",
                r_down_v,
                ">= the previous play's (sorted falling thresholds)",
            )?;
            require(w.is_finite(), "plays.weight_um_per_v", w, "finite")?;
            total += w.abs();
            require(
                (total * 2.0 * BoucWenParams::RANGE_V).is_finite(),
                "plays.weight_um_per_v",
                w,
                "small enough that sum |p|·20 kV is finite",
            )?;
            (up, down) = (r_up_v, r_down_v);
        }
        Ok(())
    }

    /// The least slope `dy/dv` [µm/V] the model can have and how many plays move then: the
    /// least cumulative sum `p0 + p_1 + … + p_j` (plays of zero width always move, so the sums
    /// that stop inside them cannot be reached). The invertibility margin: it must be `> 0`.
    pub fn min_slope(&self) -> (f64, usize) {
        let always = self.plays.iter().take_while(|p| p.r_up_v + p.r_down_v == 0.0).count();
        let mut slope = self.p0_um_per_v + self.plays[..always].iter().map(|p| p.weight_um_per_v).sum::<f64>();
        let mut least = (slope, always);
        for (j, play) in self.plays.iter().enumerate().skip(always) {
            slope += play.weight_um_per_v;
            if slope < least.0 {
                least = (slope, j + 1);
            }
        }
        least
    }
}

/// A Prandtl–Ishlinskii model with its state: the last input `v` [V] and each play's output.
/// Starts at rest (every play at 0).
///
/// ```
/// use piezolin_core::{PrandtlIshlinskii, PrandtlIshlinskiiParams};
/// let p = PrandtlIshlinskiiParams::symmetric(1.0, &[(10.0, 0.5)]);
/// let mut m = PrandtlIshlinskii::new(p)?;
/// assert_eq!(m.step(30.0), 30.0 + 0.5 * 20.0);
/// assert_eq!(m.step(15.0), 15.0 + 0.5 * 20.0); // within the play's width: it holds
/// // The exact inverse from the current state: S(v) + K·v = T.
/// let v = m.solve(0.2, 50.0);
/// assert!((m.step(v) + 0.2 * v - 50.0).abs() < 1e-12);
/// # Ok::<(), piezolin_core::ParameterError>(())
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct PrandtlIshlinskii {
    p: PrandtlIshlinskiiParams,
    /// Each play's output [V].
    f: Vec<f64>,
    v: f64,
    y: f64,
    /// The slope `dy/dv` [µm/V] for further motion `[down, up]` from the current state, kept
    /// by `step`.
    slopes: [f64; 2],
    /// `Σ |p_j|` [µm/V] and the largest threshold [V]: `|F_j| ≤ |v| + r_max` bounds the terms'
    /// magnitudes for rounding tolerances.
    weights: f64,
    r_max: f64,
}

impl PrandtlIshlinskii {
    /// A model at rest with validated parameters.
    pub fn new(p: PrandtlIshlinskiiParams) -> Result<Self, ParameterError> {
        p.validate()?;
        let weights = p.plays.iter().map(|q| q.weight_um_per_v.abs()).sum();
        let r_max = p.plays.iter().fold(0.0, |m: f64, q| m.max(q.r_up_v).max(q.r_down_v));
        let mut m = Self { f: alloc::vec![0.0; p.plays.len()], p, v: 0.0, y: 0.0, slopes: [0.0; 2], weights, r_max };
        m.step(0.0);
        Ok(m)
    }

    /// The parameters.
    pub fn params(&self) -> &PrandtlIshlinskiiParams {
        &self.p
    }

    /// The last input [V].
    pub fn u(&self) -> f64 {
        self.v
    }

    /// The output `p0·v + Σ p_j·F_j` [µm].
    pub fn y(&self) -> f64 {
        self.y
    }

    /// The plays' outputs `F_j` [V].
    pub fn plays(&self) -> &[f64] {
        &self.f
    }

    /// Back to rest.
    pub fn reset(&mut self) {
        self.f.fill(0.0);
        self.step(0.0);
    }

    /// Advances to input `v` [V] and returns the output [µm]. A non-finite `v` leaves the state
    /// unchanged and returns NaN.
    #[inline]
    pub fn step(&mut self, v: f64) -> f64 {
        if !v.is_finite() {
            return f64::NAN;
        }
        let p0 = self.p.p0_um_per_v;
        let (mut y, mut down, mut up) = (p0 * v, p0, p0);
        for (play, f) in self.p.plays.iter().zip(&mut self.f) {
            let (lo, hi) = (v - play.r_up_v, v + play.r_down_v);
            *f = clamp(*f, lo, hi);
            let w = play.weight_um_per_v;
            y += w * *f;
            // At an edge, further motion that way drags the play along.
            up += if *f == lo { w } else { 0.0 };
            down += if *f == hi { w } else { 0.0 };
        }
        (self.v, self.y, self.slopes) = (v, y, [down, up]);
        y
    }

    /// A bound on the sum of the magnitudes of `y`'s terms at input `v` [µm].
    #[inline]
    fn scale(&self, v: f64) -> f64 {
        (self.p.p0_um_per_v * v).abs() + self.weights * (v.abs() + self.r_max)
    }

    /// `(dy/dv, scale)` for further motion in direction `s` from the current state: what
    /// [`PrandtlIshlinskii::eval`] gives at the current input, without the walk over the plays.
    #[inline]
    pub(crate) fn here(&self, s: f64) -> (f64, f64) {
        (self.slopes[usize::from(s > 0.0)], self.scale(self.v))
    }

    /// `(S, dS/dv, scale)` after moving from the current state to `v` [V]: the output [µm], its
    /// slope [µm/V] for further motion in direction `s = ±1`, and a bound on the sum of the
    /// magnitudes of the terms summed [µm] (for rounding tolerances). The model is not changed.
    #[inline]
    pub fn eval(&self, v: f64, s: f64) -> (f64, f64, f64) {
        let (y, slope, scale, _) = self.eval_piece(v, s);
        (y, slope, scale)
    }

    /// [`PrandtlIshlinskii::eval`] and how much further [V] the input can move in direction `s`
    /// before the next resting play starts to move (the piece's extent; `+∞` if none).
    #[inline]
    pub(crate) fn eval_piece(&self, v: f64, s: f64) -> (f64, f64, f64, f64) {
        let p0 = self.p.p0_um_per_v;
        let (mut y, mut slope, mut room) = (p0 * v, p0, f64::INFINITY);
        let up = s > 0.0;
        for (play, &f) in self.p.plays.iter().zip(&self.f) {
            let (lo, hi) = (v - play.r_up_v, v + play.r_down_v);
            let w = play.weight_um_per_v;
            y += w * clamp(f, lo, hi);
            // How far the input is from dragging this play along (≤ 0: it does).
            let gap = if up { f - lo } else { hi - f };
            slope += if gap <= 0.0 { w } else { 0.0 };
            room = if gap > 0.0 && gap < room { gap } else { room };
        }
        (y, slope, self.scale(v), room)
    }

    /// The input `v` [V] with `S(v) + k·v = t` from the current state (`S` this model's output
    /// after moving to `v`, `k ≥ 0` [µm/V], `t` [µm]), by the exact breakpoint walk of the
    /// module documentation. Needs every reachable slope plus `k` positive
    /// ([`PrandtlIshlinskiiParams::min_slope`]); the model is not changed.
    #[inline]
    pub fn solve(&self, k: f64, t: f64) -> f64 {
        let mut v = self.v;
        let mut at = self.y + k * v;
        if t == at {
            return v;
        }
        let up = t > at;
        let mut slope = self.p.p0_um_per_v + k;
        for (play, &f) in self.p.plays.iter().zip(&self.f) {
            // Where this play starts to move; those before it already do (thresholds sorted).
            let b = if up { f + play.r_up_v } else { f - play.r_down_v };
            if (up && b > v) || (!up && b < v) {
                let next = at + slope * (b - v);
                if (up && next >= t) || (!up && next <= t) {
                    break;
                }
                (v, at) = (b, next);
            }
            slope += play.weight_um_per_v;
        }
        v + (t - at) / slope
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use alloc::vec::Vec;
    use proptest::prelude::*;

    /// The Krejci–Kuhnen inverse of a symmetric model (DESIGN.md §7): thresholds
    /// `r'_j = Σ_{i≤j} p_i·(r_j − r_i)` (`r_0 = 0`), weights `p'_0 = 1/p0`,
    /// `p'_j = −p_j/(S_j·S_(j−1))`, `S_j = p0 + … + p_j`.
    fn krejci_kuhnen(p0: f64, plays: &[(f64, f64)]) -> PrandtlIshlinskiiParams {
        let mut inverse = Vec::new();
        let mut s_prev = p0;
        for (j, &(r, p)) in plays.iter().enumerate() {
            let r_inv = p0 * r + plays[..=j].iter().map(|&(ri, pi)| pi * (r - ri)).sum::<f64>();
            let s = s_prev + p;
            inverse.push((r_inv, -p / (s * s_prev)));
            s_prev = s;
        }
        PrandtlIshlinskiiParams::symmetric(1.0 / p0, &inverse)
    }

    #[test]
    fn refusals_name_the_parameter() {
        let ok = |plays: Vec<Play>| PrandtlIshlinskiiParams { p0_um_per_v: 1.0, plays };
        for (p, name) in [
            (PrandtlIshlinskiiParams { p0_um_per_v: -1.0, plays: Vec::new() }, "p0_um_per_v"),
            (ok(alloc::vec![Play::shifted(1.0, 2.0, 0.1)]), "plays.r_down_v"),
            (ok(alloc::vec![Play::shifted(5.0, 0.0, 0.1), Play::shifted(4.0, 0.0, 0.1)]), "plays.r_up_v"),
            (ok(alloc::vec![Play::shifted(5.0, -1.0, 0.1), Play::shifted(5.0, 1.0, 0.1)]), "plays.r_down_v"),
            (ok(alloc::vec![Play::shifted(5.0, 0.0, f64::INFINITY)]), "plays.weight_um_per_v"),
        ] {
            let e = PrandtlIshlinskii::new(p).unwrap_err();
            assert!(alloc::format!("{e}").starts_with(name), "{e}");
        }
    }

    #[test]
    fn min_slope_skips_sums_that_zero_width_plays_make_unreachable() {
        let p = PrandtlIshlinskiiParams::symmetric(0.0, &[(0.0, 1.0), (5.0, -0.5), (10.0, 0.2)]);
        assert_eq!(p.min_slope(), (0.5, 2));
        let mut m = PrandtlIshlinskii::new(p).unwrap();
        assert_eq!(m.eval(1.0, 1.0).1, 1.0); // the zero-width play moves from the start
        m.step(20.0);
        assert_eq!(m.eval(20.0, 1.0).1, 0.7);
        assert_eq!(m.eval(20.0, -1.0).1, 1.0);
    }

    #[test]
    fn solve_is_the_krejci_kuhnen_inverse_for_the_symmetric_model() {
        let plays = [(2.0, 0.4), (6.0, 0.25), (11.0, -0.1), (17.0, 0.15), (30.0, 0.05)];
        let direct = PrandtlIshlinskiiParams::symmetric(0.8, &plays);
        let mut model = PrandtlIshlinskii::new(direct).unwrap();
        let mut inverse = PrandtlIshlinskii::new(krejci_kuhnen(0.8, &plays)).unwrap();
        let targets = [5.0, 20.0, 12.0, 14.0, 9.0, 40.0, -30.0, -10.0, -25.0, -24.0, 60.0, 0.0];
        for k in 0..2000 {
            // A walk with reversals and minor loops through the targets, in small steps.
            let (a, b) = (targets[k / 200 % targets.len()], targets[(k / 200 + 1) % targets.len()]);
            let t = a + (b - a) * (k % 200) as f64 / 200.0;
            let v = model.solve(0.0, t);
            let v_kk = inverse.step(t);
            assert!((v - v_kk).abs() < 1e-9, "{k}: {v} vs {v_kk}");
            assert!((model.step(v) - t).abs() < 1e-9);
        }
    }

    /// Random thresholds sorted both ways, weights of either sign with positive slopes.
    fn params() -> impl Strategy<Value = PrandtlIshlinskiiParams> {
        (0.3f64..2.0, proptest::collection::vec((0.0f64..10.0, 0.0f64..10.0, -0.3f64..0.6), 0..12)).prop_map(
            |(p0, raw)| {
                let (mut up, mut down, mut slope) = (0.0, 0.0, p0);
                let plays = raw
                    .into_iter()
                    .map(|(du, dd, w)| {
                        up += du;
                        down += dd;
                        // Keep every cumulative slope at least a tenth of p0.
                        let w = w.max(0.1 * p0 - slope);
                        slope += w;
                        Play { r_up_v: up, r_down_v: down, weight_um_per_v: w }
                    })
                    .collect();
                PrandtlIshlinskiiParams { p0_um_per_v: p0, plays }
            },
        )
    }

    fn walk() -> impl Strategy<Value = Vec<f64>> {
        proptest::collection::vec((-1.0f64..1.0, 0.0f64..40.0), 2..40).prop_map(|segs| {
            let mut u = 0.0f64;
            segs.into_iter()
                .map(|(dir, len)| {
                    u = (u + dir.signum() * len).clamp(-100.0, 100.0);
                    u
                })
                .collect()
        })
    }

    proptest! {
        #[test]
        fn rate_independent(p in params(), corners in walk()) {
            let mut coarse = PrandtlIshlinskii::new(p).unwrap();
            let mut fine = coarse.clone();
            let mut prev = 0.0;
            for &c in &corners {
                let yc = coarse.step(c);
                let mut yf = 0.0;
                for i in 1..=1000 {
                    yf = fine.step(prev + (c - prev) * f64::from(i) / 1000.0);
                }
                prev = c;
                prop_assert!((yc - yf).abs() <= 1e-9 * yc.abs().max(1.0), "{} vs {}", yc, yf);
            }
        }

        #[test]
        fn moving_plays_are_a_prefix_and_the_slope_a_cumulative_sum(p in params(), u in walk()) {
            let mut m = PrandtlIshlinskii::new(p.clone()).unwrap();
            let (least, _) = p.min_slope();
            for &x in &u {
                m.step(x);
                for s in [-1.0, 1.0] {
                    let (_, slope, _) = m.eval(x, s);
                    prop_assert!(slope >= least - 1e-12);
                    // Finite differences agree with the one-sided slope.
                    let d = 1e-6 * s;
                    let numeric = (m.eval(x + d, s).0 - m.y()) / d;
                    prop_assert!((numeric - slope).abs() < 1e-6, "{} vs {}", numeric, slope);
                }
            }
        }

        #[test]
        fn solve_round_trip(p in params(), u in walk(), k in 0.0f64..0.5, targets in proptest::collection::vec(-150.0f64..150.0, 1..40)) {
            let mut m = PrandtlIshlinskii::new(p).unwrap();
            for &x in &u {
                m.step(x);
            }
            for &t in &targets {
                let v = m.solve(k, t);
                let y = m.step(v);
                prop_assert!((y + k * v - t).abs() <= 1e-9, "{} + {}·{} vs {}", y, k, v, t);
            }
        }
    }
}
