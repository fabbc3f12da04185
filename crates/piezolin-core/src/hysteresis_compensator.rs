//! The inverse multiplicative compensator for any [`Hysteresis`] family.
//!
//! For a reference `t` [µm] it applies the voltage `U` that solves `S(φ(U)) + K·U = t` within
//! the sample ([`Hysteresis::solve`]), `K ≥ 0` being the input gain of a creep solved together
//! with the hysteresis (0 for the hysteresis alone). Feeding `U` through the same model
//! reproduces `t` to machine precision. Construction checks that `S(φ(U))` rises on every state
//! reachable within the voltage limits ([`Hysteresis::min_slope`] `> 0`) and refuses otherwise,
//! naming the condition; nothing on the per-sample path can fail. It is [`Compensator`]'s
//! counterpart for every family, with the same limits without wind-up: the voltage is clipped to
//! `[u_min, u_max]`, the caller has the last word ([`HysteresisCompensator::step_limited`]), and
//! the state advances with the voltage actually applied.
//!
//! [`Compensator`]: crate::Compensator

use crate::compensator::StepFlags;
use crate::error::ParameterError;
use crate::hysteresis::Hysteresis;
use crate::linear::require;

/// The in-sample compensator around its own copy of a [`Hysteresis`].
///
/// ```
/// use piezolin_core::{Hysteresis, HysteresisCompensator, Play, PrandtlIshlinskiiParams};
/// let plays = PrandtlIshlinskiiParams {
///     p0_um_per_v: 0.9,
///     plays: vec![Play::shifted(4.0, 1.0, 0.3), Play::shifted(15.0, 4.0, 0.2), Play::shifted(40.0, 6.0, 0.1)],
/// };
/// let model = Hysteresis::new(&plays.into(), None, (-100.0, 100.0))?;
/// let mut comp = HysteresisCompensator::new(model.clone(), 0.0, -100.0, 100.0)?;
/// assert_eq!(comp.margin_um_per_v(), 0.9);
/// let mut actuator = model;
/// for k in 0..1000 {
///     let yr = 60.0 * (core::f64::consts::TAU * f64::from(k) / 250.0).sin();
///     assert!((actuator.step(comp.step(yr)) - yr).abs() < 1e-9);
/// }
/// # Ok::<(), piezolin_core::ParameterError>(())
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct HysteresisCompensator {
    hysteresis: Hysteresis,
    k: f64,
    u_min: f64,
    u_max: f64,
    /// [`Hysteresis::min_slope`] over the limits [µm/V], and `1/(margin + K)` [V/µm], the
    /// bracket's.
    margin: f64,
    inv_min_gain: f64,
    faults: u64,
    clipped: u64,
}

impl HysteresisCompensator {
    /// A compensator for `hysteresis` (copied, state included), with the creep's input gain
    /// `input_gain_um_per_v` (`K` [µm/V], finite and `≥ 0`; 0 for the hysteresis alone) and the
    /// voltage limits `[u_min_v, u_max_v]` [V] (infinite limits allowed). Refuses limits that
    /// are not an interval and a hysteresis that does not rise on every state reachable within
    /// them.
    pub fn new(
        hysteresis: Hysteresis,
        input_gain_um_per_v: f64,
        u_min_v: f64,
        u_max_v: f64,
    ) -> Result<Self, ParameterError> {
        if u_min_v.is_nan() || u_max_v.is_nan() || u_min_v >= u_max_v {
            return Err(ParameterError::Limits { u_min: u_min_v, u_max: u_max_v });
        }
        let k = input_gain_um_per_v;
        require(k.is_finite() && k >= 0.0, "input_gain_um_per_v", k, "finite and >= 0 µm/V")?;
        let margin = hysteresis.min_slope(u_min_v, u_max_v)?;
        Ok(Self {
            hysteresis,
            k,
            u_min: u_min_v,
            u_max: u_max_v,
            margin,
            inv_min_gain: 1.0 / (margin + k),
            faults: 0,
            clipped: 0,
        })
    }

    /// The compensator's hysteresis, with the state it has reached.
    pub fn hysteresis(&self) -> &Hysteresis {
        &self.hysteresis
    }

    /// The invertibility margin: the least slope of `S(φ(U))` [µm/V] over the states reachable
    /// within the limits (without `K`).
    pub fn margin_um_per_v(&self) -> f64 {
        self.margin
    }

    /// The creep's input gain `K` [µm/V].
    pub fn input_gain_um_per_v(&self) -> f64 {
        self.k
    }

    /// Lower voltage limit [V].
    pub fn u_min(&self) -> f64 {
        self.u_min
    }

    /// Upper voltage limit [V].
    pub fn u_max(&self) -> f64 {
        self.u_max
    }

    /// Non-finite references met so far (each held the last voltage).
    pub fn faults(&self) -> u64 {
        self.faults
    }

    /// Samples whose voltage was clipped to a limit so far.
    pub fn clipped(&self) -> u64 {
        self.clipped
    }

    /// Back to rest, counters cleared.
    pub fn reset(&mut self) {
        self.hysteresis.reset();
        self.faults = 0;
        self.clipped = 0;
    }

    /// The voltage [V] that makes `S(φ(U)) + K·U` equal `t_um` [µm].
    #[inline]
    pub fn step(&mut self, t_um: f64) -> f64 {
        self.step_limited(t_um, |u| u).0
    }

    /// [`HysteresisCompensator::step`], also saying whether the voltage was clipped or the
    /// reference was a fault.
    #[inline]
    pub fn step_flags(&mut self, t_um: f64) -> (f64, StepFlags) {
        self.step_limited(t_um, |u| u)
    }

    /// [`HysteresisCompensator::step_flags`] with a last say for the caller: `limit` gets the
    /// solved, clipped voltage and returns the one applied (finite, within the limits); the
    /// state advances with it. A non-finite reference holds the last voltage, leaves the state
    /// alone and counts a fault.
    #[inline]
    pub fn step_limited(&mut self, t_um: f64, limit: impl FnOnce(f64) -> f64) -> (f64, StepFlags) {
        let mut flags = StepFlags::default();
        if !t_um.is_finite() {
            self.faults += 1;
            flags.fault = true;
            return (self.hysteresis.u(), flags);
        }
        let (u, beyond, h) = self.hysteresis.solve_state(self.k, t_um, self.u_min, self.u_max, self.inv_min_gain);
        if beyond {
            flags.clipped = true;
            self.clipped += 1;
        }
        let applied = limit(u);
        if applied == u && !h.is_nan() {
            self.hysteresis.commit(u, h);
        } else {
            self.hysteresis.step(applied);
        }
        (applied, flags)
    }

    /// Applies voltage `u_v` [V] directly (a safe-stop ramp, a hold; keep it within the
    /// limits): the state advances with it. A non-finite voltage is ignored.
    pub fn apply(&mut self, u_v: f64) {
        self.hysteresis.step(u_v);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::boucwen::BoucWenParams;
    use crate::generalized_boucwen::GeneralizedBoucWenParams;
    use crate::hysteresis::tests::hysteresis;
    use crate::input_map::InputMap;
    use proptest::prelude::*;

    #[test]
    fn refuses_bad_limits_gain_and_a_non_invertible_hysteresis() {
        let h = Hysteresis::new(&GeneralizedBoucWenParams::FLORES.into(), None, (0.0, 150.0)).unwrap();
        for (lo, hi) in [(1.0, 1.0), (5.0, -5.0), (f64::NAN, 1.0)] {
            assert!(matches!(HysteresisCompensator::new(h.clone(), 0.0, lo, hi), Err(ParameterError::Limits { .. })));
        }
        let e = HysteresisCompensator::new(h.clone(), -0.1, 0.0, 150.0).unwrap_err();
        assert!(alloc::format!("{e}").starts_with("input_gain_um_per_v"), "{e}");
        // Bipolar limits reach a branch where h is not bounded.
        let e = HysteresisCompensator::new(h.clone(), 0.0, -10.0, 150.0).unwrap_err();
        assert!(alloc::format!("{e}").contains("loading branch"), "{e}");
        assert!(HysteresisCompensator::new(h, 0.0, 0.0, 150.0).is_ok());
    }

    #[test]
    fn non_finite_reference_holds_and_counts() {
        let map = InputMap { c2_per_v: 5e-4, c3_per_v2: 1e-5 };
        let h = Hysteresis::new(&BoucWenParams::PAPER.into(), Some(map), (-100.0, 100.0)).unwrap();
        let mut c = HysteresisCompensator::new(h, 0.02, -80.0, 80.0).unwrap();
        let u = c.step(20.0);
        let before = c.hysteresis().clone();
        for bad in [f64::NAN, f64::INFINITY] {
            let (v, flags) = c.step_flags(bad);
            assert!(flags.fault && v == u);
        }
        assert_eq!((c.faults(), c.hysteresis()), (2, &before));
    }

    proptest! {
        #[test]
        fn clipping_and_slewing_keep_the_state_with_the_applied_voltage((p, map) in hysteresis(), yr in proptest::collection::vec(-150.0f64..150.0, 1..60), lim in 5.0f64..60.0, k in 0.0f64..0.3) {
            let model = Hysteresis::new(&p, map, (-100.0, 100.0)).unwrap();
            let mut c = HysteresisCompensator::new(model.clone(), k, -lim, lim).unwrap();
            let mut actuator = model;
            for (i, &r) in yr.iter().enumerate() {
                // Every fifth sample the caller slews: at most 2 V from the last voltage.
                let last = actuator.u();
                let (u, flags) = c.step_limited(r, |u| if i % 5 == 4 { last + (u - last).clamp(-2.0, 2.0) } else { u });
                prop_assert!((-lim..=lim).contains(&u));
                let y = actuator.step(u);
                // The state is the actuator's (a solve may finish h on its Taylor expansion).
                prop_assert_eq!(c.hysteresis().u(), actuator.u());
                prop_assert!((c.hysteresis().h() - actuator.h()).abs() <= 1e-12 * actuator.h().abs().max(1.0));
                if !flags.clipped && i % 5 != 4 {
                    prop_assert!((y + k * u - r).abs() <= 1e-9, "{} + {}·{} vs {}", y, k, u, r);
                }
            }
        }
    }
}
