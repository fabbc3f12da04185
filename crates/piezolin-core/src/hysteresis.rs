//! The hysteresis families behind one type: the static part `S(φ(U))` of a [`Model`](crate::Model).
//!
//! - [`HysteresisParams::BoucWen`]: the paper's symmetric Bouc-Wen ([`BoucWen`]), unchanged;
//! - [`HysteresisParams::GeneralizedBoucWen`]: the asymmetric generalized Bouc-Wen
//!   ([`GeneralizedBoucWen`]);
//! - [`HysteresisParams::PrandtlIshlinskii`]: play operators with separate rising and falling
//!   thresholds ([`PrandtlIshlinskii`]);
//!
//! each optionally behind the polynomial [`InputMap`] `φ` for the field-dependent gain. Every
//! family integrates exactly (independent of the sample rate), and [`Hysteresis::solve`]
//! solves `S(φ(U)) + K·U = T` within the sample to machine precision without changing the
//! state: the caller clips or slews the voltage and then advances the state with the one
//! applied ([`Hysteresis::step`]). The solve is the exact breakpoint walk for the play model
//! without a map, and otherwise Newton's method on the exact update, kept inside a bracket
//! that the invertibility margin ([`Hysteresis::min_slope`]) guarantees, so it cannot fail.

use crate::boucwen::{BoucWen, BoucWenParams};
use crate::error::ParameterError;
use crate::generalized_boucwen::{GeneralizedBoucWen, GeneralizedBoucWenParams};
use crate::input_map::InputMap;
use crate::prandtl_ishlinskii::{PrandtlIshlinskii, PrandtlIshlinskiiParams};

/// Which hysteresis family, with its parameters.
///
/// ```
/// use piezolin_core::{BoucWenParams, HysteresisParams};
/// let h: HysteresisParams = BoucWenParams::PAPER.into();
/// assert_eq!(h.bouc_wen(), Some(BoucWenParams::PAPER));
/// assert_eq!(h.family(), "Bouc-Wen");
/// ```
#[derive(Debug, Clone, PartialEq)]
pub enum HysteresisParams {
    /// The paper's symmetric Bouc-Wen model.
    BoucWen(BoucWenParams),
    /// The generalized Bouc-Wen model for asymmetric loops.
    GeneralizedBoucWen(GeneralizedBoucWenParams),
    /// Prandtl–Ishlinskii with asymmetric play operators.
    PrandtlIshlinskii(PrandtlIshlinskiiParams),
}

impl From<BoucWenParams> for HysteresisParams {
    fn from(p: BoucWenParams) -> Self {
        Self::BoucWen(p)
    }
}

impl From<GeneralizedBoucWenParams> for HysteresisParams {
    fn from(p: GeneralizedBoucWenParams) -> Self {
        Self::GeneralizedBoucWen(p)
    }
}

impl From<PrandtlIshlinskiiParams> for HysteresisParams {
    fn from(p: PrandtlIshlinskiiParams) -> Self {
        Self::PrandtlIshlinskii(p)
    }
}

impl HysteresisParams {
    /// The paper's Bouc-Wen parameters, if that is the family.
    pub fn bouc_wen(&self) -> Option<BoucWenParams> {
        match self {
            Self::BoucWen(p) => Some(*p),
            _ => None,
        }
    }

    /// The piezo coefficient [µm/V]: the slope a long monotone stroke tends to, once the
    /// hysteresis has saturated (`dp` for the Bouc-Wen families, `p0 + Σ p_j` for the play
    /// model, every play moving), before any input map.
    pub fn dp(&self) -> f64 {
        match self {
            Self::BoucWen(p) => p.dp,
            Self::GeneralizedBoucWen(p) => p.dp,
            Self::PrandtlIshlinskii(p) => p.p0_um_per_v + p.plays.iter().map(|q| q.weight_um_per_v).sum::<f64>(),
        }
    }

    /// The family's name (`"Bouc-Wen"`, `"generalized Bouc-Wen"`, `"Prandtl-Ishlinskii"`).
    pub fn family(&self) -> &'static str {
        match self {
            Self::BoucWen(_) => "Bouc-Wen",
            Self::GeneralizedBoucWen(_) => "generalized Bouc-Wen",
            Self::PrandtlIshlinskii(_) => "Prandtl-Ishlinskii",
        }
    }

    /// The family's own parameter checks (errors name the parameter). The generalized
    /// Bouc-Wen's boundedness depends on the voltage range and is checked by
    /// [`Hysteresis::new`].
    pub fn validate(&self) -> Result<(), ParameterError> {
        match self {
            Self::BoucWen(p) => p.validate(),
            Self::GeneralizedBoucWen(p) => p.validate(),
            Self::PrandtlIshlinskii(p) => p.validate(),
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
enum Family {
    BoucWen(BoucWen),
    Generalized(GeneralizedBoucWen),
    PrandtlIshlinskii(PrandtlIshlinskii),
}

/// A hysteresis family with its state, optionally behind an [`InputMap`]: `U ↦ S(φ(U))` [µm].
///
/// ```
/// use piezolin_core::{GeneralizedBoucWenParams, Hysteresis, InputMap};
/// let map = InputMap { c2_per_v: 2e-4, c3_per_v2: 1e-5 };
/// let mut h = Hysteresis::new(&GeneralizedBoucWenParams::FLORES.into(), Some(map), (0.0, 120.0))?;
/// // The invertibility margin over the voltages a compensator may apply, and the in-sample
/// // solve of S(φ(U)) + K·U = T from the current state.
/// let margin = h.min_slope(0.0, 120.0)?;
/// assert!(margin > 0.0);
/// for t in [10.0, 80.0, 40.0, 60.0] {
///     let (u, clipped) = h.solve(0.05, t, 0.0, 120.0, margin + 0.05);
///     assert!(!clipped);
///     assert!((h.step(u) + 0.05 * u - t).abs() < 1e-9);
/// }
/// # Ok::<(), piezolin_core::ParameterError>(())
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct Hysteresis {
    family: Family,
    map: Option<InputMap>,
    /// The last applied voltage `U` [V] (the family keeps `φ(U)`).
    u_v: f64,
}

impl From<BoucWen> for Hysteresis {
    /// The paper's model with its state, no input map.
    fn from(m: BoucWen) -> Self {
        Self { u_v: m.u(), family: Family::BoucWen(m), map: None }
    }
}

/// Sign of a motion toward the root of `F(u) = F0 + …` from `F0`.
#[inline]
fn direction(f0: f64) -> f64 {
    if f0 < 0.0 {
        1.0
    } else {
        -1.0
    }
}

impl Hysteresis {
    /// A hysteresis at rest: the family's parameters checked, the map's too, and both valid for
    /// voltages within `range_v = (lo, hi)` [V] (ends may be infinite): the generalized
    /// Bouc-Wen's state bounded there, the map rising there.
    pub fn new(
        params: &HysteresisParams,
        input_map: Option<InputMap>,
        range_v: (f64, f64),
    ) -> Result<Self, ParameterError> {
        let (lo, hi) = range_v;
        crate::linear::require(
            !lo.is_nan() && !hi.is_nan() && lo < hi,
            "voltage_range_v",
            hi,
            "an interval lo < hi [V]",
        )?;
        let (v_lo, v_hi) = match input_map {
            Some(m) => {
                m.validate()?;
                m.check_monotone(lo, hi)?;
                (map_end(&m, lo), map_end(&m, hi))
            }
            None => (lo, hi),
        };
        let family = match params {
            HysteresisParams::BoucWen(p) => Family::BoucWen(BoucWen::new(*p)?),
            HysteresisParams::GeneralizedBoucWen(p) => Family::Generalized(GeneralizedBoucWen::new(*p, v_lo, v_hi)?),
            HysteresisParams::PrandtlIshlinskii(p) => Family::PrandtlIshlinskii(PrandtlIshlinskii::new(p.clone())?),
        };
        Ok(Self { family, map: input_map, u_v: 0.0 })
    }

    /// The family's parameters.
    pub fn params(&self) -> HysteresisParams {
        match &self.family {
            Family::BoucWen(m) => m.params().into(),
            Family::Generalized(m) => m.params().into(),
            Family::PrandtlIshlinskii(m) => m.params().clone().into(),
        }
    }

    /// The input map, if any.
    pub fn input_map(&self) -> Option<InputMap> {
        self.map
    }

    /// The paper's model with its state, if that is the family.
    pub fn as_bouc_wen(&self) -> Option<&BoucWen> {
        match &self.family {
            Family::BoucWen(m) => Some(m),
            _ => None,
        }
    }

    /// The generalized Bouc-Wen model with its state, if that is the family.
    pub fn as_generalized_bouc_wen(&self) -> Option<&GeneralizedBoucWen> {
        match &self.family {
            Family::Generalized(m) => Some(m),
            _ => None,
        }
    }

    /// The Prandtl–Ishlinskii model with its state, if that is the family.
    pub fn as_prandtl_ishlinskii(&self) -> Option<&PrandtlIshlinskii> {
        match &self.family {
            Family::PrandtlIshlinskii(m) => Some(m),
            _ => None,
        }
    }

    /// The last applied voltage `U` [V].
    #[inline]
    pub fn u(&self) -> f64 {
        self.u_v
    }

    /// The static output `S(φ(U))` [µm] now.
    #[inline]
    pub fn y(&self) -> f64 {
        match &self.family {
            Family::BoucWen(m) => m.y(),
            Family::Generalized(m) => m.y(),
            Family::PrandtlIshlinskii(m) => m.y(),
        }
    }

    /// The hysteresis term `h` [µm]: the family's linear term minus its output (`dp·v − S` for
    /// the Bouc-Wen families, their state; `−Σ p_j·F_j` for the play model), `v = φ(U)`.
    pub fn h(&self) -> f64 {
        match &self.family {
            Family::BoucWen(m) => m.h(),
            Family::Generalized(m) => m.h(),
            Family::PrandtlIshlinskii(m) => m.params().p0_um_per_v * m.u() - m.y(),
        }
    }

    /// Back to rest.
    pub fn reset(&mut self) {
        match &mut self.family {
            Family::BoucWen(m) => m.reset(),
            Family::Generalized(m) => m.reset(),
            Family::PrandtlIshlinskii(m) => m.reset(),
        }
        self.u_v = 0.0;
    }

    /// Advances to voltage `u_v` [V]; returns `S(φ(U))` [µm]. A non-finite voltage leaves the
    /// state unchanged and returns NaN. For the paper's model without a map this is exactly
    /// [`BoucWen::step`].
    #[inline]
    pub fn step(&mut self, u_v: f64) -> f64 {
        if !u_v.is_finite() {
            return f64::NAN;
        }
        self.u_v = u_v;
        let v = self.map.map_or(u_v, |m| m.phi(u_v));
        match &mut self.family {
            Family::BoucWen(m) => m.step(v),
            Family::Generalized(m) => m.step(v),
            Family::PrandtlIshlinskii(m) => m.step(v),
        }
    }

    /// `S(φ(U))` [µm] after moving from the current state to `u_v` [V], without changing it.
    pub fn output_at(&self, u_v: f64) -> f64 {
        let x = self.map.map_or(u_v, |m| m.phi(u_v));
        self.point(x, 1.0).y
    }

    /// Sets the state the solve found for `u_v` [V]: `h` [µm] for the Bouc-Wen families (from
    /// [`Hysteresis::solve_state`]).
    #[inline]
    pub(crate) fn commit(&mut self, u_v: f64, h: f64) {
        let x = self.map.map_or(u_v, |m| m.phi(u_v));
        match &mut self.family {
            Family::BoucWen(m) => m.commit(x, h),
            Family::Generalized(m) => m.commit(x, h),
            Family::PrandtlIshlinskii(m) => {
                m.step(x);
            }
        }
        self.u_v = u_v;
    }

    /// The family after moving from the current state to its input `x` [V], for further motion
    /// in direction `s`.
    #[inline]
    fn point(&self, x: f64, s: f64) -> Point {
        match &self.family {
            Family::BoucWen(m) => {
                let p = m.params();
                let h = m.h_at(x);
                let dh = p.slope(h, s);
                let curv = -p.slope_dh(h, s) * dh;
                Point {
                    y: p.dp * x - h,
                    slope: p.dp - dh,
                    curv,
                    h,
                    dh,
                    scale: (p.dp * x).abs() + h.abs(),
                    room: f64::INFINITY,
                }
            }
            Family::Generalized(m) => {
                let dp = m.params().dp;
                let h = m.h_at(x);
                let (dh, dh_dh) = m.slopes(h, x, s);
                let curv = -dh_dh * dh;
                Point {
                    y: dp * x - h,
                    slope: dp - dh,
                    curv,
                    h,
                    dh,
                    scale: (dp * x).abs() + h.abs(),
                    room: f64::INFINITY,
                }
            }
            Family::PrandtlIshlinskii(m) => {
                let (y, slope, scale, room) = m.eval_piece(x, s);
                Point { y, slope, curv: 0.0, h: f64::NAN, dh: f64::NAN, scale, room }
            }
        }
    }

    /// `(φ(u), φ'(u), φ''(u))`.
    #[inline]
    fn map_at(&self, u: f64) -> (f64, f64, f64) {
        match &self.map {
            None => (u, 1.0, 0.0),
            Some(m) => (m.phi(u), m.slope(u), 2.0 * m.c2_per_v + 6.0 * m.c3_per_v2 * u),
        }
    }

    /// The invertibility margin: the least slope `dS(φ(U))/dU` [µm/V] over the states reachable
    /// from the current one with the voltage within `[lo_v, hi_v]` (ends may be infinite). It
    /// must be `> 0` for a compensator; otherwise (or if the state is not bounded there) the
    /// error names the condition that fails and the values: [`ParameterError::NotInvertible`]
    /// for the paper's model, [`ParameterError::Condition`] for the others.
    pub fn min_slope(&self, lo_v: f64, hi_v: f64) -> Result<f64, ParameterError> {
        let (phi_slope, v_lo, v_hi) = match &self.map {
            None => (1.0, lo_v, hi_v),
            Some(m) => {
                m.check_monotone(lo_v, hi_v)?;
                (m.min_slope(lo_v, hi_v).0, map_end(m, lo_v), map_end(m, hi_v))
            }
        };
        let family = match &self.family {
            Family::BoucWen(m) => {
                let p = m.params();
                let bound = p.max_slope(p.saturation_pow_n().max(p.pows(m.h()).1));
                if p.dp <= bound {
                    return Err(ParameterError::NotInvertible { dp: p.dp, bound });
                }
                p.dp - bound
            }
            Family::Generalized(m) => {
                let (slope, at, at_value) = m.params().min_slope(v_lo, v_hi, m.u(), m.h())?;
                if slope <= 0.0 {
                    return Err(ParameterError::Condition {
                        condition: "generalized Bouc-Wen: dp − α + |h|·Φ > 0 µm/V on every state reachable \
                                    within the voltage range (the output rising with the voltage)",
                        at,
                        at_value,
                        value: slope,
                    });
                }
                slope
            }
            Family::PrandtlIshlinskii(m) => {
                let (slope, j) = m.params().min_slope();
                if slope <= 0.0 {
                    return Err(ParameterError::Condition {
                        condition: "Prandtl-Ishlinskii: every reachable slope p0 + p_1 + … + p_j > 0 µm/V \
                                    (the first j plays moving)",
                        at: "j =",
                        at_value: j as f64,
                        value: slope,
                    });
                }
                slope
            }
        };
        // A slope of S in v times the least slope of φ bounds the composite's (S' > 0).
        Ok(family * phi_slope)
    }

    /// The voltage `U` [V] in `[lo_v, hi_v]` that solves `S(φ(U)) + k·U = t` from the current
    /// state (`k ≥ 0` [µm/V], `t` [µm]), and whether the solution lies beyond the limits (the
    /// limit is returned then). `min_gain` [µm/V] must be a positive lower bound of
    /// `dS(φ(U))/dU + k` over `[lo_v, hi_v]`: [`Hysteresis::min_slope`] `+ k`. The state is not
    /// changed; the caller advances it with the voltage it applies. Never fails: the play model
    /// without a map takes the exact breakpoint walk; otherwise a Halley step from the current
    /// state (the exact slope and curvature of its piece) predicts the root and Newton steps on
    /// the exact update finish, kept inside a closed bracket (bisection when a step leaves it).
    #[inline]
    pub fn solve(&self, k: f64, t: f64, lo_v: f64, hi_v: f64, min_gain: f64) -> (f64, bool) {
        let (u, beyond, _) = self.solve_state(k, t, lo_v, hi_v, 1.0 / min_gain);
        (u, beyond)
    }

    /// [`Hysteresis::solve`] with `1/min_gain` [V/µm], also returning the Bouc-Wen families'
    /// state `h` [µm] at the solution (NaN for the play model or a limit) for
    /// [`Hysteresis::commit`]. The last Newton
    /// step is taken on the Taylor expansion of `h` when its quadratic term is already below
    /// the residual's rounding, which saves an evaluation (as [`Compensator`](crate::Compensator)
    /// does).
    #[inline]
    pub(crate) fn solve_state(&self, k: f64, t: f64, lo_v: f64, hi_v: f64, inv_min_gain: f64) -> (f64, bool, f64) {
        const MAX_ITER: usize = 100;
        let clip = |u: f64, h: f64| {
            if u < lo_v {
                (lo_v, true, f64::NAN)
            } else if u > hi_v {
                (hi_v, true, f64::NAN)
            } else {
                (u, false, h)
            }
        };
        if let (Family::PrandtlIshlinskii(m), None) = (&self.family, &self.map) {
            return clip(m.solve(k, t), f64::NAN);
        }
        let u0 = self.u_v;
        let f0 = self.y() + k * u0 - t;
        let tol = |u: f64, scale: f64| 8.0 * f64::EPSILON * (t.abs() + (k * u).abs() + scale);
        let (x0, dphi0, ddphi0) = self.map_at(u0);
        let s = direction(f0);
        let p0 = match &self.family {
            Family::PrandtlIshlinskii(m) => {
                let (slope, scale) = m.here(s);
                Point { y: m.y(), slope, curv: 0.0, h: f64::NAN, dh: f64::NAN, scale, room: 0.0 }
            }
            _ => self.point(x0, s),
        };
        if f0.abs() <= tol(u0, p0.scale) {
            return clip(u0, p0.h);
        }
        let far = u0 - f0 * inv_min_gain;
        let (mut lo, mut hi) = if s > 0.0 { (u0, far.min(hi_v)) } else { (far.max(lo_v), u0) };
        // The root beyond a limit: the limit, flagged.
        let beyond = |limit: f64| self.point(self.map_at(limit).0, s).y + k * limit - t;
        if s > 0.0 && far > hi_v && beyond(hi_v) < 0.0 {
            return (hi_v, true, f64::NAN);
        }
        if s < 0.0 && far < lo_v && beyond(lo_v) > 0.0 {
            return (lo_v, true, f64::NAN);
        }
        // Halley from the current state (F' and F'' of its piece, composed with φ), with the
        // one division of the solve: later slopes refine this reciprocal.
        let d1 = p0.slope * dphi0 + k;
        let d2 = p0.curv * dphi0 * dphi0 + p0.slope * ddphi0;
        let mut inv = 1.0 / d1;
        let newton = -f0 * inv;
        let mut next = u0 + newton * (1.0 - 0.5 * newton * d2 * inv);
        let mut u = u0;
        for _ in 0..MAX_ITER {
            if !(next >= lo && next <= hi) || next == u {
                next = 0.5 * (lo + hi);
            }
            u = next;
            let (x, dphi, ddphi) = self.map_at(u);
            let pt = self.point(x, s);
            let f = pt.y + k * u - t;
            let tolerance = tol(u, pt.scale);
            if f.abs() <= tolerance {
                return clip(u, pt.h);
            }
            if f < 0.0 {
                lo = u;
            } else {
                hi = u;
            }
            if hi - lo <= 4.0 * f64::EPSILON * lo.abs().max(hi.abs()) {
                return clip(u, pt.h);
            }
            // Newton, 1/F' by one refinement of the last reciprocal (a division if it is far).
            let d1 = pt.slope * dphi + k;
            let miss = 1.0 - d1 * inv;
            inv = if miss.abs() < 0.5 { inv * (1.0 + miss) } else { 1.0 / d1 };
            let step = -f * inv;
            next = u + step;
            if next >= lo && next <= hi {
                // On the same piece the update is exact to second order in the step, and the
                // residual after it is F''·step²/2 (and f times the reciprocal's error): with that
                // below the residual's rounding the step lands on the root without evaluating.
                let dx = self.map_at(next).0 - x;
                let residual = 0.5 * (pt.curv * dphi * dphi + pt.slope * ddphi) * step * step + f * miss * miss;
                let quad = 0.5 * pt.curv * dx * dx;
                let h_taylor = pt.h + pt.dh * dx - quad;
                let same_piece = if pt.h.is_nan() {
                    dx.abs() < pt.room
                } else {
                    h_taylor * pt.h > 0.0 && (x + dx) * x > 0.0 && (pt.curv * dx).abs() <= 1e-3 * pt.dh.abs()
                };
                if same_piece && residual.abs() <= tolerance && quad.abs() <= tolerance {
                    return clip(next, h_taylor);
                }
            }
        }
        clip(u, f64::NAN)
    }
}

/// The family's state after a move, with what the solve needs of it.
#[derive(Debug, Clone, Copy)]
struct Point {
    /// The family's output `S` [µm].
    y: f64,
    /// `dS/dx` [µm/V] and `d²S/dx²` [µm/V²] for further motion in the solve's direction.
    slope: f64,
    curv: f64,
    /// The Bouc-Wen families' `h` [µm] and `dh/dx` (NaN for the play model).
    h: f64,
    dh: f64,
    /// The sum of the magnitudes of the terms of `y` [µm].
    scale: f64,
    /// How far `x` can move on in the solve's direction on the same linear piece [V] (the
    /// play model; `+∞` for the others, whose pieces end where `h` or `x` crosses 0).
    room: f64,
}

/// `φ` at a range's end (an infinite end stays infinite: φ rises over the range).
fn map_end(m: &InputMap, u: f64) -> f64 {
    if u.is_finite() {
        m.phi(u)
    } else {
        u
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::prandtl_ishlinskii::Play;
    use alloc::vec::Vec;
    use proptest::prelude::*;

    const RANGE: (f64, f64) = (-100.0, 100.0);

    fn bouc_wen() -> impl Strategy<Value = HysteresisParams> {
        (0.5f64..3.0, 0.0f64..0.9, 0.0005f64..0.05, 0.0f64..2.0).prop_map(|(dp, af, b, gr)| {
            let gamma = b * gr;
            let per_a = BoucWenParams { dp, a: 1.0, b, gamma, n: 1.0 }.max_slope(1.0 / (b + gamma));
            BoucWenParams { dp, a: af * dp / per_a, b, gamma, n: 1.0 }.into()
        })
    }

    fn generalized() -> impl Strategy<Value = HysteresisParams> {
        (0.5f64..2.5, 0.1f64..0.9, 0.004f64..0.03, 0.2f64..1.5, proptest::array::uniform5(-0.3f64..0.3))
            .prop_map(|(dp, af, b, gr, e)| {
                let beta = [b * gr, b, b * e[0], b * e[1], b * e[2], b * e[3], b * e[4]];
                GeneralizedBoucWenParams { dp, alpha: af * dp, beta }
            })
            .prop_filter("invertible over ±100 V", |p| {
                p.min_slope(RANGE.0, RANGE.1, 0.0, 0.0).is_ok_and(|(m, ..)| m > 0.0)
            })
            .prop_map(Into::into)
    }

    fn plays() -> impl Strategy<Value = HysteresisParams> {
        (0.3f64..2.0, proptest::collection::vec((0.0f64..10.0, 0.0f64..10.0, -0.3f64..0.6), 0..12)).prop_map(
            |(p0, raw)| {
                let (mut up, mut down, mut slope) = (0.0, 0.0, p0);
                let plays = raw
                    .into_iter()
                    .map(|(du, dd, w)| {
                        (up, down) = (up + du, down + dd);
                        let w = w.max(0.1 * p0 - slope);
                        slope += w;
                        Play { r_up_v: up, r_down_v: down, weight_um_per_v: w }
                    })
                    .collect();
                PrandtlIshlinskiiParams { p0_um_per_v: p0, plays }.into()
            },
        )
    }

    /// Any family, invertible over ±100 V.
    pub(crate) fn family() -> impl Strategy<Value = HysteresisParams> {
        prop_oneof![bouc_wen(), generalized(), plays()]
    }

    /// No map or one rising over ±100 V with a gain change of up to ±20 % there.
    pub(crate) fn input_map() -> impl Strategy<Value = Option<InputMap>> {
        proptest::option::of((-0.1f64..0.1, -0.05f64..0.15).prop_map(|(even, odd)| InputMap {
            c2_per_v: even / (2.0 * 100.0),
            c3_per_v2: odd / (3.0 * 100.0 * 100.0),
        }))
    }

    /// A family and a map, together invertible over ±100 V.
    pub(crate) fn hysteresis() -> impl Strategy<Value = (HysteresisParams, Option<InputMap>)> {
        (family(), input_map()).prop_filter("invertible over ±100 V with the map", |(p, map)| {
            Hysteresis::new(p, *map, RANGE).and_then(|h| h.min_slope(RANGE.0, RANGE.1)).is_ok()
        })
    }

    /// A voltage walk with reversals and minor loops within ±100 V.
    fn walk() -> impl Strategy<Value = Vec<f64>> {
        proptest::collection::vec((-1.0f64..1.0, 0.0f64..40.0), 2..30).prop_map(|segs| {
            let mut u = 0.0f64;
            segs.into_iter()
                .map(|(dir, len)| {
                    u = (u + dir.signum() * len).clamp(RANGE.0, RANGE.1);
                    u
                })
                .collect()
        })
    }

    #[test]
    fn the_paper_model_is_bouc_wen_bit_for_bit() {
        let mut h = Hysteresis::new(&BoucWenParams::PAPER.into(), None, (f64::NEG_INFINITY, f64::INFINITY)).unwrap();
        let mut b = BoucWen::new(BoucWenParams::PAPER).unwrap();
        for u in crate::testutil::sine(80.0, 3.0, 1000.0, 2000) {
            assert_eq!(h.step(u).to_bits(), b.step(u).to_bits());
            assert_eq!((h.u(), h.h()), (b.u(), b.h()));
        }
    }

    #[test]
    fn refusals_name_the_condition_and_the_values() {
        let inf = (f64::NEG_INFINITY, f64::INFINITY);
        // The paper's bound, as the hysteresis compensator states it.
        let weak = Hysteresis::new(&BoucWenParams { dp: 0.8, ..BoucWenParams::PAPER }.into(), None, inf).unwrap();
        assert_eq!(weak.min_slope(-80.0, 80.0), Err(ParameterError::NotInvertible { dp: 0.8, bound: 0.9 }));
        // Flores et al.'s actuator: bounded for unipolar drive, refused for bipolar.
        let flores: HysteresisParams = GeneralizedBoucWenParams::FLORES.into();
        let e = Hysteresis::new(&flores, None, (-100.0, 100.0)).unwrap_err();
        assert!(alloc::format!("{e}").starts_with("generalized Bouc-Wen: Φ > 0 on every loading branch"), "{e}");
        let h = Hysteresis::new(&flores, None, (0.0, 150.0)).unwrap();
        let margin = h.min_slope(0.0, 150.0).unwrap();
        assert!(margin > 0.0 && margin < 0.1, "{margin}");
        // Driven to 200 V the first stroke's |h| makes the way back fall.
        let e = h.min_slope(0.0, 200.0).unwrap_err();
        let ParameterError::Condition { at, at_value, value, .. } = e else { panic!("{e:?}") };
        assert_eq!(at, "falling, h > 0, u > 0, |h| [µm] =");
        assert!(at_value > 100.0 && value < 0.0, "{at_value} {value}");
        assert!(alloc::format!("{e}").contains("dp − α + |h|·Φ > 0"), "{e}");
        // Plays whose slopes go negative once the second moves.
        let pi = PrandtlIshlinskiiParams::symmetric(1.0, &[(5.0, 0.5), (10.0, -1.7)]);
        let h = Hysteresis::new(&pi.into(), None, inf).unwrap();
        let e = h.min_slope(-100.0, 100.0).unwrap_err();
        assert!(
            matches!(e, ParameterError::Condition { at_value, value, .. } if at_value == 2.0 && (value + 0.2).abs() < 1e-12),
            "{e}"
        );
        assert!(alloc::format!("{e}").contains("j = 2: got"), "{e}");
        // A map that turns back within the limits.
        let map = InputMap { c2_per_v: 0.01, c3_per_v2: 0.0 };
        let h = Hysteresis::new(&BoucWenParams::PAPER.into(), Some(map), (-40.0, 100.0)).unwrap();
        assert!(h.min_slope(-40.0, 80.0).is_ok());
        let e = h.min_slope(-80.0, 80.0).unwrap_err();
        assert!(matches!(e, ParameterError::Condition { at_value, .. } if at_value == -80.0), "{e}");
        assert!(Hysteresis::new(&BoucWenParams::PAPER.into(), Some(map), (-80.0, 80.0)).is_err());
        let e = Hysteresis::new(&BoucWenParams::PAPER.into(), None, (1.0, 1.0)).unwrap_err();
        assert!(alloc::format!("{e}").starts_with("voltage_range_v"), "{e}");
    }

    #[test]
    fn a_root_beyond_the_limits_returns_the_limit() {
        let map = InputMap { c2_per_v: 1e-3, c3_per_v2: 1e-5 };
        let h = Hysteresis::new(&GeneralizedBoucWenParams::FLORES.into(), Some(map), (0.0, 150.0)).unwrap();
        let g = h.min_slope(0.0, 120.0).unwrap();
        assert_eq!(h.solve(0.0, 1e4, 0.0, 120.0, g), (120.0, true));
        assert_eq!(h.solve(0.0, -10.0, 0.0, 120.0, g), (0.0, true));
        let (u, clipped) = h.solve(0.0, 50.0, 0.0, 120.0, g);
        assert!(!clipped && (h.output_at(u) - 50.0).abs() < 1e-9);
    }

    proptest! {
        #[test]
        fn solve_round_trip_within_1e_9_um((p, map) in hysteresis(), u in walk(), k in 0.0f64..0.5, targets in proptest::collection::vec(-120.0f64..120.0, 1..40)) {
            let mut h = Hysteresis::new(&p, map, RANGE).unwrap();
            for &x in &u {
                h.step(x);
            }
            let (lo, hi) = RANGE;
            let gain = h.min_slope(lo, hi).unwrap() + k;
            for &t in &targets {
                let (v, clipped) = h.solve(k, t, lo, hi, gain);
                let y = h.step(v);
                if !clipped {
                    prop_assert!((y + k * v - t).abs() <= 1e-9, "{:?}: S {} + {}·{} vs {}", p.family(), y, k, v, t);
                }
                prop_assert_eq!(h.u(), v);
            }
        }

        #[test]
        fn rate_independent_with_the_map((p, map) in hysteresis(), corners in walk()) {
            let mut coarse = Hysteresis::new(&p, map, RANGE).unwrap();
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
        fn the_slope_stays_above_the_margin((p, map) in hysteresis(), u in walk()) {
            let mut h = Hysteresis::new(&p, map, RANGE).unwrap();
            let margin = h.min_slope(RANGE.0, RANGE.1).unwrap();
            for &x in &u {
                h.step(x);
                for s in [-1.0, 1.0] {
                    let (v, dphi, _) = h.map_at(x);
                    let slope = h.point(v, s).slope * dphi;
                    prop_assert!(slope >= margin * (1.0 - 1e-12), "{} < {} at {} V", slope, margin, x);
                }
            }
        }
    }
}
