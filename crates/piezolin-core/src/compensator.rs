//! The inverse multiplicative compensator: the identified direct model used as its own inverse.
//!
//! For a reference displacement `yr` [µm] it applies the voltage `U = (yr + h(U)) / dp`, i.e.
//! it solves `dp·U − h(U) = yr` **within the sample** (Newton on the exact state update, kept
//! inside a bracket), so feeding `U` through the same model reproduces `yr` to machine
//! precision. No model inversion is ever computed. The solution exists and is unique because
//! construction checks `dp > sup dh/dU`.

use crate::boucwen::BoucWen;
use crate::error::ParameterError;

/// What one compensator step did, beyond the voltage it returned.
/// # Example
/// ```
/// use piezolin_core::{BoucWen, BoucWenParams, Compensator};
///
/// let mut c = Compensator::new(BoucWen::new(BoucWenParams::PAPER)?, -80.0, 80.0, false)?;
/// let (u, flags) = c.step_flags(500.0); // 500 µm needs far more than 80 V
/// assert_eq!(u, 80.0);
/// assert!(flags.clipped && !flags.fault);
/// let (held, flags) = c.step_flags(f64::NAN);
/// assert_eq!(held, 80.0);
/// assert!(flags.fault);
/// # Ok::<(), piezolin_core::ParameterError>(())
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct StepFlags {
    /// The solved voltage was outside `[u_min, u_max]` and was clipped to the limit.
    pub clipped: bool,
    /// The reference was not finite: the last voltage was held and the state left unchanged.
    pub fault: bool,
}

/// `u_v` [V] moved from `last_v` [V] by at most `max_step_v` [V] (≥ 0; infinite: `u_v`
/// itself): an amplifier's slew rate over one sample, for a compensator's `step_limited`.
/// Never panics: a NaN `last_v` or `max_step_v` leaves `u_v` as it is.
///
/// ```
/// use piezolin_core::slew_limited;
/// assert_eq!(slew_limited(10.0, 30.0, 2.0), 12.0);
/// assert_eq!(slew_limited(10.0, 0.1, f64::INFINITY), 0.1);
/// assert_eq!(slew_limited(f64::NAN, 0.1, 2.0), 0.1);
/// ```
#[inline]
pub fn slew_limited(last_v: f64, u_v: f64, max_step_v: f64) -> f64 {
    // Not `clamp`, which panics on a NaN bound.
    u_v.max(last_v - max_step_v).min(last_v + max_step_v)
}

/// Inverse multiplicative compensator around its own copy of a [`BoucWen`] model.
/// # Example
/// ```
/// use piezolin_core::{BoucWen, BoucWenParams, Compensator, ParameterError};
///
/// let model = BoucWen::new(BoucWenParams::PAPER)?;
/// let mut comp = Compensator::new(model.clone(), -80.0, 80.0, false)?;
/// let mut actuator = model; // the identified model itself stands in for the actuator
/// for k in 0..1000 {
///     let yr = 60.0 * (core::f64::consts::TAU * f64::from(k) / 1000.0).sin();
///     let u = comp.step(yr);
///     assert!((actuator.step(u) - yr).abs() < 1e-9); // solved within the sample
/// }
/// // dp = 0.8 µm/V does not exceed sup dh/dU = 0.9 µm/V: refused.
/// let weak = BoucWen::new(BoucWenParams { dp: 0.8, ..BoucWenParams::PAPER })?;
/// assert_eq!(
///     Compensator::new(weak, -80.0, 80.0, false).unwrap_err(),
///     ParameterError::NotInvertible { dp: 0.8, bound: 0.9 }
/// );
/// # Ok::<(), ParameterError>(())
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct Compensator {
    model: BoucWen,
    u_min: f64,
    u_max: f64,
    delayed: bool,
    /// `1 / (dp − sup dh/dU)` [V/µm]: the inverse of the least slope of `U ↦ y(U)`, used to
    /// bracket the root.
    inv_min_gain: f64,
    faults: u64,
    clipped: u64,
    /// `(dh/dU, 1/(dp − dh/dU))` at the current state for a voltage moving in direction
    /// `next_dir` (0: not known), left by the last solve. For `n = 1`, `dh/dU` is affine in
    /// `h` on a piece, so the solve computes them from its step while the model evaluation
    /// runs, which takes a division and the slope off the next sample's critical path.
    next_dir: f64,
    next_slope: f64,
    next_inv_gain: f64,
}

impl Compensator {
    /// A compensator for `model` (copied, state included) and the actuator's voltage limits
    /// `[u_min_v, u_max_v]` [V] (infinite limits allowed). Refuses a model for which
    /// `dp ≤ sup dh/dU` over the states it can reach, naming the bound.
    ///
    /// `delayed = true` selects the naive discrete form `U_k = (yr_k + h_{k−1}) / dp`, which
    /// breaks the algebraic loop with a one-sample delay instead of solving it. It is offered
    /// only so users can see what the delay costs (`bench/README.md`).
    pub fn new(model: BoucWen, u_min_v: f64, u_max_v: f64, delayed: bool) -> Result<Self, ParameterError> {
        // `!(a < b)` is also true when either is NaN.
        if u_min_v.is_nan() || u_max_v.is_nan() || u_min_v >= u_max_v {
            return Err(ParameterError::Limits { u_min: u_min_v, u_max: u_max_v });
        }
        let p = model.params();
        let hn = p.saturation_pow_n().max(p.pows(model.h()).1);
        let bound = p.max_slope(hn);
        if p.dp <= bound {
            return Err(ParameterError::NotInvertible { dp: p.dp, bound });
        }
        Ok(Self {
            inv_min_gain: 1.0 / (p.dp - bound),
            model,
            u_min: u_min_v,
            u_max: u_max_v,
            delayed,
            faults: 0,
            clipped: 0,
            next_dir: 0.0,
            next_slope: 0.0,
            next_inv_gain: 0.0,
        })
    }

    /// The compensator's model, with the state it has reached.
    pub fn model(&self) -> &BoucWen {
        &self.model
    }

    /// Lower voltage limit [V].
    pub fn u_min(&self) -> f64 {
        self.u_min
    }

    /// Upper voltage limit [V].
    pub fn u_max(&self) -> f64 {
        self.u_max
    }

    /// Whether this is the one-sample-delay variant.
    pub fn delayed(&self) -> bool {
        self.delayed
    }

    /// Non-finite references met so far (each held the last voltage).
    pub fn faults(&self) -> u64 {
        self.faults
    }

    /// Samples whose voltage was clipped to a limit so far.
    pub fn clipped(&self) -> u64 {
        self.clipped
    }

    /// Back to rest (`u = 0, h = 0`), counters cleared.
    pub fn reset(&mut self) {
        self.model.reset();
        self.faults = 0;
        self.clipped = 0;
        self.next_dir = 0.0;
    }

    /// The voltage [V] that makes the model's displacement equal `yr_um` [µm].
    #[inline]
    pub fn step(&mut self, yr_um: f64) -> f64 {
        self.step_flags(yr_um).0
    }

    /// [`Compensator::step`], also saying whether the voltage was clipped or the reference was
    /// a fault. Never returns a non-finite voltage and never fails.
    #[inline]
    pub fn step_flags(&mut self, yr_um: f64) -> (f64, StepFlags) {
        self.step_limited(yr_um, |u| u)
    }

    /// [`Compensator::step_flags`] with a last say for the caller: `limit` gets the solved,
    /// clipped voltage and returns the one actually applied (e.g. after a slew-rate limit).
    /// The model advances with the returned voltage, so its state matches what was sent.
    /// `limit` must return a finite voltage within `[u_min, u_max]`.
    #[inline]
    pub fn step_limited(&mut self, yr_um: f64, limit: impl FnOnce(f64) -> f64) -> (f64, StepFlags) {
        let mut flags = StepFlags::default();
        if !yr_um.is_finite() {
            self.faults += 1;
            flags.fault = true;
            return (self.model.u(), flags);
        }
        let (mut u, mut h) = if self.delayed {
            let u = (yr_um + self.model.h()) / self.model.params().dp;
            (u, f64::NAN)
        } else {
            self.solve(yr_um)
        };
        if u < self.u_min || u > self.u_max {
            flags.clipped = true;
            self.clipped += 1;
            u = u.clamp(self.u_min, self.u_max);
            h = f64::NAN;
        }
        let applied = limit(u);
        if applied != u || h.is_nan() {
            u = applied;
            h = self.model.h_at(u);
            self.next_dir = 0.0;
        }
        self.model.commit(u, h);
        (u, flags)
    }

    /// Applies voltage `u_v` [V] directly (a safe-stop ramp, a hold): the model advances with
    /// it. A non-finite voltage is ignored.
    pub fn apply(&mut self, u_v: f64) {
        if u_v.is_finite() {
            let h = self.model.h_at(u_v);
            self.model.commit(u_v, h);
            self.next_dir = 0.0;
        }
    }

    /// Compensates a whole reference [µm], writing voltages [V] into `u` (same length).
    pub fn compensate_into(&mut self, yr_um: &[f64], u: &mut [f64]) {
        for (uk, &r) in u.iter_mut().zip(yr_um) {
            *uk = self.step(r);
        }
    }

    /// Solves `dp·u − h(u) = yr` from the model's current state; returns `(u, h(u))`.
    ///
    /// `f(u) = dp·u − h(u) − yr` rises with slope `≥ dp − sup dh/dU`, so the root lies between
    /// the last voltage `u0` and `u0 + (yr − y0)/(dp − sup dh/dU)`. A second-order predictor from the
    /// current state starts Newton steps on the exact state update, kept in that bracket
    /// (bisection when a step leaves it). The last Newton step is taken on the local Taylor
    /// expansion of `h` when its quadratic term is already below `f`'s rounding, which leaves
    /// `h` exact to third order and saves one evaluation per sample.
    #[inline]
    fn solve(&mut self, yr: f64) -> (f64, f64) {
        const MAX_ITER: usize = 100;
        let cached = (self.next_dir, self.next_slope, self.next_inv_gain);
        self.next_dir = 0.0;
        let m = &self.model;
        let p = m.params();
        let (u0, h0) = (m.u(), m.h());
        let e0 = yr - m.y();
        if e0 == 0.0 {
            return (u0, h0);
        }
        let s = if e0 > 0.0 { 1.0 } else { -1.0 };
        let far = u0 + e0 * self.inv_min_gain;
        let (mut lo, mut hi) = if s > 0.0 { (u0, far) } else { (far, u0) };
        // Predictor from the current state (see `predictor_n1`): with a = dh/dU, g = dp − a
        // and κ = ∂(dh/dU)/∂h there, δ = d1·P(α, w), d1 = e0/g, α = a/g, w = κ·d1.
        let (a, inv_g) = if cached.0 == s {
            (cached.1, cached.2)
        } else {
            let a = p.slope(h0, s);
            (a, 1.0 / (p.dp - a))
        };
        let d1 = e0 * inv_g;
        let alpha = a * inv_g;
        let kappa0 = p.slope_dh(h0, s);
        let w = kappa0 * d1;
        let corr = if p.n == 1.0 { predictor_n1(alpha, w) } else { 1.0 + 0.5 * alpha * w };
        let mut u = u0 + d1 * corr;
        // The bracket is closed: on a piece where dh/dU = sup dh/dU (e.g. B = Γ moving toward
        // h = 0) the root is the far end itself.
        if !(u >= lo && u <= hi) {
            u = 0.5 * (lo + hi);
        }
        // dh/dU after this step if it lands on the root: h − h0 = dp·δ − e0 there.
        let a_next = a + kappa0 * (p.dp * (u - u0) - e0);
        let inv_next = 1.0 / (p.dp - a_next);
        let mut h = m.h_at(u);
        let f = p.dp * u - h - yr;
        if p.n == 1.0 && h * h0 > 0.0 && f.abs() <= 4.0 * f64::EPSILON * (yr.abs() + h.abs() + p.dp * u.abs()) {
            // Same piece (sign of h unchanged), root confirmed: keep the next gain.
            self.next_dir = s;
            self.next_slope = a_next;
            self.next_inv_gain = inv_next;
            return (u, h);
        }
        for _ in 0..MAX_ITER {
            let f = p.dp * u - h - yr;
            // f's own rounding is a few ulps of the terms summed.
            let tol = 4.0 * f64::EPSILON * (yr.abs() + h.abs() + p.dp * u.abs());
            if f.abs() <= tol {
                break;
            }
            if f > 0.0 {
                hi = u;
            } else {
                lo = u;
            }
            let slope = p.slope(h, s);
            let delta = -f / (p.dp - slope);
            let next = u + delta;
            if !(next >= lo && next <= hi) {
                u = 0.5 * (lo + hi);
                h = m.h_at(u);
                continue;
            }
            // Taylor step: d²h/dU² = κ·slope and d³h/dU³ ≈ κ²·slope with κ = ∂(dh/dU)/∂h, so
            // with |κ·δ| ≤ 1e-3 the cubic remainder is below 1e-3·|quad|/3.
            let kappa = p.slope_dh(h, s);
            let quad = 0.5 * kappa * slope * delta * delta;
            let h_taylor = h + slope * delta + quad;
            if quad.abs() <= tol && (kappa * delta).abs() <= 1e-3 && h_taylor * h > 0.0 {
                // The residual after this step is |quad| ≤ tol.
                return (next, h_taylor);
            }
            if (next - u).abs() <= 2.0 * f64::EPSILON * u.abs() {
                break;
            }
            u = next;
            h = m.h_at(u);
        }
        (u, h)
    }
}

/// Series reversion of the `n = 1` compensator equation on one fixed-sign piece.
///
/// There `dh/dU = a·e^(κ·δ)` exactly, so `dp·δ − (h(δ) − h0) = e0` reads, with `x = κ·δ`,
/// `x − α·(eˣ − 1 − x) = w` where `α = a/(dp − a)` and `w = κ·e0/(dp − a)`. Its inverse is
/// `x = w·(1 + c1·w + … + c6·w⁶ + O(w⁷))` with the `c_j` below (polynomials in `α`), so
/// `δ = d1·P`. At kHz rates `|w| ~ 1e-3`, the truncation is far below rounding and one model
/// evaluation confirms the root; otherwise Newton steps finish the job.
#[inline]
fn predictor_n1(alpha: f64, w: f64) -> f64 {
    // Powers first, then independent products summed pairwise: short dependency chains
    // (this sits on the in-sample critical path).
    let a1 = alpha;
    let a2 = a1 * a1;
    let a3 = a2 * a1;
    let a4 = a2 * a2;
    let a5 = a4 * a1;
    let a6 = a4 * a2;
    let c1 = 0.5 * a1;
    let c2 = (1.0 / 6.0) * a1 + 0.5 * a2;
    let c3 = ((1.0 / 24.0) * a1 + (5.0 / 12.0) * a2) + (5.0 / 8.0) * a3;
    let c4 = ((1.0 / 120.0) * a1 + (5.0 / 24.0) * a2) + ((7.0 / 8.0) * a3 + (7.0 / 8.0) * a4);
    let c5 = ((1.0 / 720.0) * a1 + (7.0 / 90.0) * a2) + (((49.0 / 72.0) * a3 + (7.0 / 4.0) * a4) + (21.0 / 16.0) * a5);
    let c6 = (((1.0 / 5040.0) * a1 + (17.0 / 720.0) * a2) + ((137.0 / 360.0) * a3 + (15.0 / 8.0) * a4))
        + ((55.0 / 16.0) * a5 + (33.0 / 16.0) * a6);
    let w2 = w * w;
    let w3 = w2 * w;
    let w4 = w2 * w2;
    ((1.0 + c1 * w) + (c2 * w2 + c3 * w3)) + ((c4 * w4 + (c5 * w4) * w) + (c6 * w4) * w2)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::boucwen::BoucWenParams;
    use crate::testutil::sine;
    use alloc::vec::Vec;
    use proptest::prelude::*;

    fn paper() -> BoucWen {
        BoucWen::new(BoucWenParams::PAPER).unwrap()
    }

    #[test]
    fn refuses_non_invertible_model_naming_bound() {
        let p = BoucWenParams { dp: 0.8, ..BoucWenParams::PAPER };
        let e = Compensator::new(BoucWen::new(p).unwrap(), -80.0, 80.0, false).unwrap_err();
        assert_eq!(e, ParameterError::NotInvertible { dp: 0.8, bound: 0.9 });
        let msg = alloc::format!("{e}");
        assert!(msg.contains("0.8") && msg.contains("0.9"), "{msg}");
        // b > gamma: the bound is 2ab/(b+gamma).
        let p = BoucWenParams { dp: 1.0, a: 0.9, b: 0.012, gamma: 0.004, n: 1.0 };
        let e = Compensator::new(BoucWen::new(p).unwrap(), -80.0, 80.0, false).unwrap_err();
        let ParameterError::NotInvertible { bound, .. } = e else { panic!("{e:?}") };
        assert!((bound - 2.0 * 0.9 * 0.012 / 0.016).abs() < 1e-12);
    }

    #[test]
    fn refuses_bad_limits() {
        for (lo, hi) in [(1.0, 1.0), (5.0, -5.0), (f64::NAN, 1.0)] {
            assert!(matches!(Compensator::new(paper(), lo, hi, false), Err(ParameterError::Limits { .. })));
        }
    }

    #[test]
    fn paper_tracking_is_exact_and_delay_costs() {
        // 80 µm sine at 0.1 Hz sampled at 1 kHz: zero-delay tracking is exact; the one-sample
        // delay leaves ~0.06 µm.
        let yr = sine(80.0, 1.0, 10_000.0, 10_000);
        let run = |delayed| {
            let mut c = Compensator::new(paper(), -1e3, 1e3, delayed).unwrap();
            let mut plant = paper();
            yr.iter().map(|&r| (plant.step(c.step(r)) - r).abs()).fold(0.0, f64::max)
        };
        let exact = run(false);
        let delayed = run(true);
        assert!(exact < 1e-9, "{exact}");
        assert!(delayed > 0.02 && delayed < 0.2, "{delayed}");
    }

    #[test]
    fn apply_advances_the_model_with_the_voltage_given_and_tracking_resumes_from_there() {
        let mut c = Compensator::new(paper(), -80.0, 80.0, false).unwrap();
        let mut plant = paper();
        for k in 0..200 {
            let r = 50.0 * crate::math::sin(0.05 * f64::from(k));
            plant.step(c.step(r));
        }
        // A safe-stop ramp from wherever the voltage is: the model follows it exactly.
        let start = c.model().u();
        for k in 1..=40 {
            let u = start * (1.0 - f64::from(k) / 40.0);
            c.apply(u);
            plant.step(u);
            assert_eq!(c.model().u(), u);
            assert!((c.model().h() - plant.h()).abs() < 1e-12, "tick {k}: h {} vs {}", c.model().h(), plant.h());
        }
        // A non-finite voltage is ignored.
        let (u, h) = (c.model().u(), c.model().h());
        c.apply(f64::NAN);
        c.apply(f64::INFINITY);
        assert_eq!((c.model().u(), c.model().h()), (u, h));
        // Tracking picks up from the applied state (not from the last solved one).
        for r in [10.0, 25.0, -5.0] {
            let got = plant.step(c.step(r));
            assert!((got - r).abs() < 1e-9, "{got} µm for {r} µm");
        }
    }

    #[test]
    fn compensate_into_is_step_by_step_and_keeps_its_state_across_calls() {
        let yr = sine(70.0, 1.0, 1000.0, 1500);
        let mut by_step = Compensator::new(paper(), -80.0, 80.0, false).unwrap();
        let want: Vec<f64> = yr.iter().map(|&r| by_step.step(r)).collect();
        // In two calls split mid-period: the second continues from the first's state.
        let mut batch = Compensator::new(paper(), -80.0, 80.0, false).unwrap();
        let mut u = alloc::vec![f64::NAN; yr.len()];
        let (a, b) = u.split_at_mut(700);
        batch.compensate_into(&yr[..700], a);
        batch.compensate_into(&yr[700..], b);
        assert!(u.iter().zip(&want).all(|(x, y)| x.to_bits() == y.to_bits()), "bit for bit");
        assert_eq!((batch.model().u(), batch.model().h()), (by_step.model().u(), by_step.model().h()));
        // Clipping and faults are counted as by `step`.
        let mut c = Compensator::new(paper(), -30.0, 30.0, false).unwrap();
        let mut out = [0.0; 4];
        c.compensate_into(&[10.0, 200.0, f64::NAN, -200.0], &mut out);
        assert_eq!((out[1], out[2], out[3]), (30.0, 30.0, -30.0));
        assert_eq!((c.clipped(), c.faults()), (2, 1));
    }

    #[test]
    fn predictor_inverts_the_piece_equation() {
        // x − α(eˣ − 1 − x) = w, solved by the series, to ~w⁷.
        for (alpha, w) in [(1.3, 1e-3), (0.5, -2e-2), (4.0, 5e-3), (0.0, 0.1)] {
            let x: f64 = w * predictor_n1(alpha, w);
            let back = x - alpha * (x.exp_m1() - x);
            let bound = 1e-15_f64.max(10.0 * (alpha + 1.0_f64).powi(7) * w.powi(7).abs());
            assert!((back - w).abs() <= bound, "{alpha} {w}: {back}");
        }
    }

    #[test]
    fn non_finite_reference_holds_and_counts() {
        let mut c = Compensator::new(paper(), -80.0, 80.0, false).unwrap();
        let u = c.step(20.0);
        let before = c.model().clone();
        for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            let (v, flags) = c.step_flags(bad);
            assert_eq!(v, u);
            assert!(flags.fault);
        }
        assert_eq!(c.faults(), 3);
        assert_eq!(c.model(), &before);
    }

    #[test]
    fn general_n_round_trip() {
        let p = BoucWenParams { dp: 1.6, a: 0.6, b: 0.003, gamma: 0.006, n: 1.5 };
        let mut c = Compensator::new(BoucWen::new(p).unwrap(), -1e3, 1e3, false).unwrap();
        let mut plant = BoucWen::new(p).unwrap();
        for r in sine(70.0, 2.0, 500.0, 500) {
            let y = plant.step(c.step(r));
            assert!((y - r).abs() < 1e-9, "{y} vs {r}");
        }
    }

    fn invertible() -> impl Strategy<Value = BoucWenParams> {
        (0.1f64..3.0, 0.0f64..0.95, 0.0005f64..0.05, 0.0f64..2.0).prop_map(|(dp, af, b, gr)| {
            let gamma = b * gr;
            let per_a = BoucWenParams { dp, a: 1.0, b, gamma, n: 1.0 }.max_slope(1.0 / (b + gamma));
            BoucWenParams { dp, a: af * dp / per_a, b, gamma, n: 1.0 }
        })
    }

    fn reference() -> impl Strategy<Value = Vec<f64>> {
        proptest::collection::vec(-150.0f64..150.0, 1..60)
    }

    proptest! {
        #[test]
        fn round_trip_within_1e_9_um(p in invertible(), yr in reference()) {
            let mut c = Compensator::new(BoucWen::new(p).unwrap(), f64::NEG_INFINITY, f64::INFINITY, false).unwrap();
            let mut plant = BoucWen::new(p).unwrap();
            for &r in &yr {
                let y = plant.step(c.step(r));
                prop_assert!((y - r).abs() <= 1e-9, "y {} vs yr {}", y, r);
            }
        }

        #[test]
        fn clipping_keeps_limits_and_state(p in invertible(), yr in reference(), lim in 5.0f64..60.0) {
            let mut c = Compensator::new(BoucWen::new(p).unwrap(), -lim, lim, false).unwrap();
            let mut plant = BoucWen::new(p).unwrap();
            for &r in &yr {
                let (u, flags) = c.step_flags(r);
                prop_assert!((-lim..=lim).contains(&u));
                let y = plant.step(u);
                // The internal model advanced with the applied (clipped) voltage.
                prop_assert_eq!(c.model().u(), u);
                prop_assert!((c.model().h() - plant.h()).abs() <= 1e-12 * plant.h().abs().max(1.0));
                if !flags.clipped {
                    prop_assert!((y - r).abs() <= 1e-9);
                }
            }
        }
    }
}
