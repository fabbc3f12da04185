//! A static polynomial map of the voltage in front of the hysteresis: the field-dependent gain.
//!
//! ```text
//! y = S(φ(U)),   φ(U) = U + c2·U² + c3·U³
//! ```
//!
//! A stack's small-signal gain grows with the field (Rayleigh-type behaviour of d33; ±10 %
//! across ±75 V is typical) and differs between the polarities. `φ(0) = 0` and `φ'(0) = 1`,
//! so the hysteresis family's own gain (`dp`, or the play model's initial slope) stays the
//! gain at 0 V; `φ'(U) = 1 + 2·c2·U + 3·c3·U²` is the gain at `U` relative to it. The odd term
//! `c3 > 0` makes the gain grow with `|U|` alike in both polarities; the even term `c2` makes
//! it grow toward one polarity and shrink toward the other, bending the loop asymmetrically
//! about its centre line.
//!
//! The map is memoryless, so it keeps every family's exactness: the family integrates exactly
//! in `v = φ(U)`, and a monotone piece of `U` is a monotone piece of `v` while `φ' > 0`, which
//! is checked over the model's voltage range (by [`Model`](crate::Model)) and over a
//! compensator's limits (by [`HysteresisCompensator`](crate::HysteresisCompensator)).

use crate::boucwen::BoucWenParams;
use crate::error::ParameterError;
use crate::linear::require;

/// `φ(U) = U + c2·U² + c3·U³`, the voltage as the hysteresis sees it [V].
///
/// ```
/// use piezolin_core::InputMap;
/// // +8 % gain at ±75 V from the odd term, 2 % more at +75 V than at −75 V from the even one.
/// let m = InputMap { c2_per_v: 0.01 / (2.0 * 75.0), c3_per_v2: 0.08 / (3.0 * 75.0 * 75.0) };
/// assert!((m.slope(75.0) - 1.09).abs() < 1e-12 && (m.slope(-75.0) - 1.07).abs() < 1e-12);
/// assert!(m.check_monotone(-100.0, 100.0).is_ok());
/// // A pure even term turns back at U = −1/(2·c2): refused over a range that reaches it.
/// let bent = InputMap { c2_per_v: 0.01, c3_per_v2: 0.0 };
/// assert!(bent.check_monotone(-100.0, 100.0).unwrap_err().to_string().starts_with("input map"));
/// ```
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InputMap {
    /// Even coefficient `c2` [1/V], finite: `2·c2·U` is the gain's relative change at `U` that
    /// differs between the polarities.
    pub c2_per_v: f64,
    /// Odd coefficient `c3` [1/V²], finite: `3·c3·U²` is the gain's relative change at `U`
    /// common to both polarities (`> 0`: the gain grows with the field).
    pub c3_per_v2: f64,
}

impl InputMap {
    /// `φ(U) = U`.
    pub const IDENTITY: Self = Self { c2_per_v: 0.0, c3_per_v2: 0.0 };

    /// Checks that both coefficients are finite and that `φ` stays finite for voltages within
    /// ±[`BoucWenParams::RANGE_V`]; errors name `input_map.c2_per_v` or `input_map.c3_per_v2`.
    pub fn validate(&self) -> Result<(), ParameterError> {
        let r = BoucWenParams::RANGE_V;
        require(
            self.c2_per_v.is_finite() && (self.c2_per_v * r * r).is_finite(),
            "input_map.c2_per_v",
            self.c2_per_v,
            "finite, with c2·(10 kV)² finite",
        )?;
        require(
            self.c3_per_v2.is_finite() && (self.c3_per_v2 * r * r * r).is_finite(),
            "input_map.c3_per_v2",
            self.c3_per_v2,
            "finite, with c3·(10 kV)³ finite",
        )
    }

    /// `φ(U)` [V] for `u` [V].
    #[inline]
    pub fn phi(&self, u: f64) -> f64 {
        u + u * u * (self.c2_per_v + self.c3_per_v2 * u)
    }

    /// `φ'(U) = 1 + 2·c2·U + 3·c3·U²` (dimensionless): the gain at `u` [V] relative to 0 V.
    #[inline]
    pub fn slope(&self, u: f64) -> f64 {
        1.0 + u * (2.0 * self.c2_per_v + 3.0 * self.c3_per_v2 * u)
    }

    /// The least `φ'` over `[lo_v, hi_v]` (ends may be infinite) and the voltage [V] where it
    /// is reached (`−∞` or `+∞` for a slope that falls without bound).
    pub fn min_slope(&self, lo_v: f64, hi_v: f64) -> (f64, f64) {
        let (c2, c3) = (self.c2_per_v, self.c3_per_v2);
        // φ' at an end: its limit when the end is infinite.
        let at = |u: f64| {
            if u.is_finite() {
                self.slope(u)
            } else if c3 != 0.0 {
                c3.signum() * f64::INFINITY
            } else if c2 != 0.0 {
                (c2 * u).signum() * f64::INFINITY
            } else {
                1.0
            }
        };
        let mut best = (at(lo_v), lo_v);
        let high = (at(hi_v), hi_v);
        if high.0 < best.0 {
            best = high;
        }
        if c3 > 0.0 {
            // A convex parabola: its vertex, if inside.
            let vertex = -c2 / (3.0 * c3);
            if vertex > lo_v && vertex < hi_v && self.slope(vertex) < best.0 {
                best = (self.slope(vertex), vertex);
            }
        }
        best
    }

    /// `φ' > 0` over `[lo_v, hi_v]`, else [`ParameterError::Condition`] naming where it fails.
    pub fn check_monotone(&self, lo_v: f64, hi_v: f64) -> Result<(), ParameterError> {
        let (slope, u) = self.min_slope(lo_v, hi_v);
        if slope > 0.0 {
            Ok(())
        } else {
            Err(ParameterError::Condition {
                condition: "input map: φ'(U) = 1 + 2·c2·U + 3·c3·U² > 0 over the voltage range (φ rising)",
                at: "U [V] =",
                at_value: u,
                value: slope,
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn bad_coefficients_are_named() {
        let e = InputMap { c2_per_v: f64::NAN, c3_per_v2: 0.0 }.validate().unwrap_err();
        assert!(alloc::format!("{e}").starts_with("input_map.c2_per_v"), "{e}");
        let e = InputMap { c2_per_v: 0.0, c3_per_v2: 1e300 }.validate().unwrap_err();
        assert!(alloc::format!("{e}").starts_with("input_map.c3_per_v2"), "{e}");
    }

    #[test]
    fn monotone_over_all_voltages_only_with_a_positive_odd_term_that_dominates() {
        let inf = f64::INFINITY;
        let ok = InputMap { c2_per_v: 1e-3, c3_per_v2: 1e-5 }; // c2² < 3·c3
        assert!(ok.check_monotone(-inf, inf).is_ok());
        let (m, at) = ok.min_slope(-inf, inf);
        assert!((m - (1.0 - 1e-6 / 3e-5)).abs() < 1e-12 && (at + 1e-3 / 3e-5).abs() < 1e-9);
        for bad in [
            InputMap { c2_per_v: 1e-3, c3_per_v2: 0.0 },
            InputMap { c2_per_v: 0.0, c3_per_v2: -1e-9 },
            InputMap { c2_per_v: 1e-2, c3_per_v2: 1e-5 },
        ] {
            let e = bad.check_monotone(-inf, inf).unwrap_err();
            assert!(matches!(e, ParameterError::Condition { value, .. } if value <= 0.0), "{bad:?}: {e}");
        }
        assert!(InputMap::IDENTITY.check_monotone(-inf, inf).is_ok());
    }

    proptest! {
        #[test]
        fn min_slope_is_the_least_sampled_slope(c2 in -1e-2f64..1e-2, c3 in -1e-4f64..1e-4, lo in -200.0f64..0.0, span in 1.0f64..400.0) {
            let m = InputMap { c2_per_v: c2, c3_per_v2: c3 };
            let (least, at) = m.min_slope(lo, lo + span);
            prop_assert!((m.slope(at) - least).abs() <= 1e-12 * least.abs().max(1.0));
            for i in 0..=1000 {
                let u = lo + span * f64::from(i) / 1000.0;
                prop_assert!(m.slope(u) >= least - 1e-12 * least.abs().max(1.0));
            }
        }

        #[test]
        fn slope_is_the_derivative(c2 in -1e-2f64..1e-2, c3 in -1e-4f64..1e-4, u in -100.0f64..100.0) {
            let m = InputMap { c2_per_v: c2, c3_per_v2: c3 };
            let d = 1e-5;
            let numeric = (m.phi(u + d) - m.phi(u - d)) / (2.0 * d);
            prop_assert!((numeric - m.slope(u)).abs() < 1e-7);
        }
    }
}
