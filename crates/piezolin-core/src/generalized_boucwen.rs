//! The generalized Bouc-Wen model for asymmetric loops (Flores, Aldana & Rakotondrabe, IEEE
//! L-CSS 6, 2022), with a constant term `β0` added so that the paper's model is a special case.
//!
//! ```text
//! y = dp·u − h
//! ḣ = u̇·(α − |h|·Φ),   Φ = β0 + β1·sgn(u̇h) + β2·sgn(u̇u) + β3·sgn(uh) + β4·sgn(u̇) + β5·sgn(h) + β6·sgn(u)
//! ```
//!
//! The paper's model, `dh/du = A − B·sgn(u̇)·h − Γ·|h|`, is `Φ = B·sgn(u̇h) + Γ`: `α = A`,
//! `β0 = Γ`, `β1 = B`, the rest 0 ([`GeneralizedBoucWenParams::from_bouc_wen`]). What each
//! term does to the loop (write `s = sgn u̇`, `σ = sgn h`, `μ = sgn u`; `|h|` saturates at
//! `α/Φ` on a branch moving away from `h = 0`, and a larger `Φ` there makes a smaller, rounder
//! loop):
//!
//! - `β0` raises `Φ` everywhere: the loop's size (the paper's `Γ`);
//! - `β1·sgn(u̇h)` tells *loading* (`h` moving away from 0) from *returning*: the loop's
//!   fullness (the paper's `B`; with `β1 > β0` the returning branch is steeper than linear);
//! - `β2·sgn(u̇u)` tells strokes away from 0 V from strokes back toward it: the loop's tips
//!   differ from its middle (a charging/discharging asymmetry);
//! - `β3·sgn(uh)` acts where `h` and `u` disagree in sign (just after a branch crosses 0 V):
//!   it skews the loop about its centre line;
//! - `β4·sgn(u̇)` gives the rising and the falling branch different shapes: the loop shifts
//!   sideways;
//! - `β5·sgn(h)` gives positive and negative `h` different saturations: the loop shifts
//!   vertically;
//! - `β6·sgn(u)` gives each polarity its own shape: the unipolar/bipolar asymmetry.
//!
//! **Exact integration.** On a piece where `s`, `σ` and `μ` are fixed, `dh/dv = s·α − k·h` in
//! `v = |Δu|`, `k = s·σ·Φ(s, σ, μ)`: linear in `h`, with the paper's closed form. A step is
//! split where `u` crosses 0 and where `h` crosses 0 (at most once per sign of `u`, since `h`
//! leaves 0 in the direction of `s·α`), so the model is exact for piecewise-linear input at any
//! rate.
//!
//! **Boundedness** (checked over a voltage range: which signs of `u` it reaches decides which
//! branches exist): on every reachable *loading* branch (`σ = s`, `h` moving away from 0)
//! `Φ > 0`, so `|h|` saturates at `α/Φ`; and on every reachable *returning* branch (`σ = −s`)
//! `Φ` is at most the least loading `Φ` with `h` of the same sign. Otherwise minor loops
//! ratchet `|h|` up (a cycle of `±δ` nets `δ·|h|·(Φ_return − Φ_load)`) until it passes the
//! returning branch's runaway point `α/Φ`, where going back pushes `|h|` outward. With both,
//! going back undoes at least what going forth did, so every state stays under the loading
//! curve with the least `Φ` from `h = 0` at the range's far end: the largest reachable `|h|`
//! of each sign is that curve run over the whole range (its saturation `α/Φ` for an infinite
//! range). The paper's model has loading `Φ = B + Γ` and returning `Γ − B`: both hold.
//!
//! **Invertibility**: `dy/du = dp − α + |h|·Φ > 0` on every reachable state: since it is affine
//! in `|h|`, at `h = 0` (`dp > α`) and at the largest reachable `|h|` of each branch with
//! `Φ < 0`. The least value is [`GeneralizedBoucWenParams::min_slope`], the margin
//! identification can report.

use crate::boucwen::{piece, BoucWenParams};
use crate::error::ParameterError;
use crate::linear::require;
use crate::math;

/// Parameters of the generalized Bouc-Wen model. Units: voltage in V, displacement in µm.
///
/// ```
/// use piezolin_core::{BoucWenParams, GeneralizedBoucWenParams};
/// // The paper's model is the special case β0 = Γ, β1 = B.
/// let paper = GeneralizedBoucWenParams::from_bouc_wen(&BoucWenParams::PAPER).unwrap();
/// assert_eq!(paper.phi(1.0, 1.0, -1.0), 0.016); // loading: B + Γ
/// assert_eq!(paper.phi(-1.0, 1.0, 1.0), 0.0); // returning: Γ − B
/// // Flores et al.'s actuator is bounded and invertible for unipolar drive (0…150 V) …
/// let flores = GeneralizedBoucWenParams::FLORES;
/// let (margin, ..) = flores.min_slope(0.0, 150.0, 0.0, 0.0)?;
/// assert!(margin > 0.0 && margin < 0.1);
/// // … but not for bipolar drive: rising through negative voltages with h > 0 its Φ < 0.
/// assert!(flores.min_slope(-150.0, 150.0, 0.0, 0.0).is_err());
/// # Ok::<(), piezolin_core::ParameterError>(())
/// ```
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GeneralizedBoucWenParams {
    /// Piezoelectric coefficient `dp` [µm/V], finite and `> 0`.
    pub dp: f64,
    /// Hysteresis amplitude `α` [µm/V], finite and `≥ 0` (the paper's `A`).
    pub alpha: f64,
    /// Loop shape `[β0, β1, …, β6]` [1/V], finite; `Φ` as in the module documentation.
    pub beta: [f64; 7],
}

/// The sign combinations `(sgn u̇, sgn h, sgn u)` with their names in errors.
const BRANCHES: [(f64, f64, f64, &str, &str); 8] = {
    macro_rules! branch {
        ($s:expr, $sigma:expr, $mu:expr, $name:literal) => {
            ($s, $sigma, $mu, $name, concat!($name, ", |h| [µm] ="))
        };
    }
    [
        branch!(1.0, 1.0, 1.0, "rising, h > 0, u > 0"),
        branch!(1.0, 1.0, -1.0, "rising, h > 0, u < 0"),
        branch!(1.0, -1.0, 1.0, "rising, h < 0, u > 0"),
        branch!(1.0, -1.0, -1.0, "rising, h < 0, u < 0"),
        branch!(-1.0, 1.0, 1.0, "falling, h > 0, u > 0"),
        branch!(-1.0, 1.0, -1.0, "falling, h > 0, u < 0"),
        branch!(-1.0, -1.0, 1.0, "falling, h < 0, u > 0"),
        branch!(-1.0, -1.0, -1.0, "falling, h < 0, u < 0"),
    ]
};

const BETA_NAMES: [&str; 7] = ["beta0", "beta1", "beta2", "beta3", "beta4", "beta5", "beta6"];

/// `±1` by the sign of `x`, `tie` for 0.
#[inline]
fn sign(x: f64, tie: f64) -> f64 {
    if x > 0.0 {
        1.0
    } else if x < 0.0 {
        -1.0
    } else {
        tie
    }
}

impl GeneralizedBoucWenParams {
    /// Flores, Aldana & Rakotondrabe's identified actuator (`β0 = 0`): `dp = 1.6 µm/V`,
    /// `α = 0.9 µm/V`, `β1…β6 = 0.0032, 0.0035, −0.0010, −0.0003, −0.0002, 0.0004 1/V`.
    /// Bounded for unipolar drive only.
    pub const FLORES: Self =
        Self { dp: 1.6, alpha: 0.9, beta: [0.0, 0.0032, 0.0035, -0.0010, -0.0003, -0.0002, 0.0004] };

    /// The paper's model as a generalized one (`α = A`, `β0 = Γ`, `β1 = B`); `None` unless
    /// `n = 1`.
    pub fn from_bouc_wen(p: &BoucWenParams) -> Option<Self> {
        (p.n == 1.0).then_some(Self { dp: p.dp, alpha: p.a, beta: [p.gamma, p.b, 0.0, 0.0, 0.0, 0.0, 0.0] })
    }

    /// `Φ` [1/V] for `sgn u̇ = s`, `sgn h = sigma`, `sgn u = mu` (each ±1).
    #[inline]
    pub fn phi(&self, s: f64, sigma: f64, mu: f64) -> f64 {
        let b = &self.beta;
        (b[0] + b[1] * s * sigma) + (b[2] * s * mu + b[3] * mu * sigma) + (b[4] * s + b[5] * sigma + b[6] * mu)
    }

    /// Checks every parameter (finite, `dp > 0`, `α ≥ 0`) and that no term can overflow for
    /// voltages within ±[`BoucWenParams::RANGE_V`]; errors name the parameter (`dp`, `alpha`,
    /// `beta0` … `beta6`). Boundedness depends on the voltage range: see
    /// [`GeneralizedBoucWenParams::reachable_h`].
    pub fn validate(&self) -> Result<(), ParameterError> {
        let du = 2.0 * BoucWenParams::RANGE_V;
        require(self.dp.is_finite() && self.dp > 0.0, "dp", self.dp, "finite and > 0 µm/V")?;
        require((self.dp * BoucWenParams::RANGE_V).is_finite(), "dp", self.dp, "small enough that dp·10 kV is finite")?;
        require(self.alpha.is_finite() && self.alpha >= 0.0, "alpha", self.alpha, "finite and >= 0 µm/V")?;
        require((self.alpha * du).is_finite(), "alpha", self.alpha, "small enough that alpha·20 kV is finite")?;
        for (name, &b) in BETA_NAMES.iter().zip(&self.beta) {
            require(b.is_finite(), name, b, "finite")?;
        }
        let total: f64 = self.beta.iter().map(|b| b.abs()).sum();
        let (i, _) =
            self.beta.iter().enumerate().fold((0, 0.0), |m, (i, b)| if b.abs() > m.1 { (i, b.abs()) } else { m });
        require((total * du).is_finite(), BETA_NAMES[i], self.beta[i], "small enough that sum |beta|·20 kV is finite")
    }

    /// The largest `|h|` [µm] reachable `[for h < 0, for h > 0]` from the state `(u0, h0)`
    /// [V, µm] with the hysteresis's input within `[lo_v, hi_v]` (ends may be infinite), or the
    /// boundedness condition that fails there (see the module documentation).
    pub fn reachable_h(&self, lo_v: f64, hi_v: f64, u0: f64, h0: f64) -> Result<[f64; 2], ParameterError> {
        let reachable = |mu: f64| if mu > 0.0 { hi_v > 0.0 } else { lo_v < 0.0 };
        let mut out = [0.0; 2];
        for (slot, sigma) in out.iter_mut().zip([-1.0, 1.0]) {
            let mut phi_load = f64::INFINITY;
            for &(s, sg, mu, name, _) in &BRANCHES {
                if s == sigma && sg == sigma && reachable(mu) {
                    let phi = self.phi(s, sg, mu);
                    if phi <= 0.0 {
                        return Err(ParameterError::Condition {
                            condition: "generalized Bouc-Wen: Φ > 0 on every loading branch (h moving away \
                                        from 0), or h grows without bound",
                            at: name,
                            at_value: f64::NAN,
                            value: phi,
                        });
                    }
                    phi_load = phi_load.min(phi);
                }
            }
            let returning = BRANCHES.iter().filter(|b| b.0 == -sigma && b.1 == sigma && reachable(b.2));
            // No ratchet: a returning branch whose Φ exceeds the loading ones' would let minor
            // loops pump |h| past its runaway point α/Φ (to rounding: Φ's terms summed apart).
            let slack = 1e-12 * self.beta.iter().map(|b| b.abs()).sum::<f64>();
            for &(s, sg, mu, name, _) in returning.clone() {
                let excess = phi_load - self.phi(s, sg, mu);
                if excess < -slack {
                    return Err(ParameterError::Condition {
                        condition: "generalized Bouc-Wen: Φ on every returning branch (h moving back toward \
                                    0) at most the least Φ on the loading branches with h of its sign, or \
                                    minor loops pump h up without bound",
                        at: name,
                        at_value: f64::NAN,
                        value: excess,
                    });
                }
            }
            let saturation = self.alpha / phi_load;
            // |h| after loading from `start` over a travel of `v` [V], the least Φ throughout.
            let envelope = |start: f64, v: f64| {
                if start >= saturation {
                    start
                } else {
                    start + (saturation - start) * -math::expm1(-phi_load * v)
                }
            };
            // Loading travels up for h > 0, down for h < 0: the travel from the range's far end
            // to u0, and from u0 on to its end.
            let u0 = u0.clamp(lo_v, hi_v);
            let (behind, ahead) = if sigma > 0.0 { (u0 - lo_v, hi_v - u0) } else { (hi_v - u0, u0 - lo_v) };
            let start = if h0 * sigma > 0.0 { h0.abs() } else { 0.0 };
            // Every state stays under the loading curve it starts under: from h = 0 at the far
            // end, or through the current state if that is above it.
            let h_max =
                if start <= envelope(0.0, behind) { envelope(0.0, hi_v - lo_v) } else { envelope(start, ahead) };
            // A state beyond saturation (set, not reached) may already be past a runaway point.
            for &(s, sg, mu, _, name) in returning {
                let margin = self.alpha - h_max * self.phi(s, sg, mu);
                if margin < -1e-9 * self.alpha {
                    return Err(ParameterError::Condition {
                        condition: "generalized Bouc-Wen: α − |h|·Φ >= 0 on every returning branch (h moving \
                                    back toward 0) at every reachable |h|, or h runs away",
                        at: name,
                        at_value: h_max,
                        value: margin,
                    });
                }
            }
            *slot = h_max;
        }
        Ok(out)
    }

    /// The least slope `dy/du = dp − α + |h|·Φ` [µm/V] over the states reachable from the
    /// state `(u0, h0)` [V, µm] with the input within `[lo_v, hi_v]`, with where it is reached
    /// (a branch and the `|h|` [µm] there, or `"h = 0"`): the invertibility margin (it must be
    /// `> 0`). Errors when the state is not bounded there.
    pub fn min_slope(
        &self,
        lo_v: f64,
        hi_v: f64,
        u0: f64,
        h0: f64,
    ) -> Result<(f64, &'static str, f64), ParameterError> {
        let h_max = self.reachable_h(lo_v, hi_v, u0, h0)?;
        let mut worst = (self.dp - self.alpha, "h = 0", f64::NAN);
        for &(s, sigma, mu, _, name) in &BRANCHES {
            let reached = if mu > 0.0 { hi_v > 0.0 } else { lo_v < 0.0 };
            let h = h_max[usize::from(sigma > 0.0)];
            let slope = self.dp - self.alpha + h * self.phi(s, sigma, mu);
            if reached && slope < worst.0 {
                worst = (slope, name, h);
            }
        }
        Ok(worst)
    }

    /// `dh/du = α − |h|·Φ` [µm/V] at state `h` [µm] and input `u` [V], moving in direction
    /// `s = ±1` (at `h = 0` or `u = 0` the signs the motion gives them).
    #[inline]
    pub fn slope(&self, h: f64, u: f64, s: f64) -> f64 {
        self.alpha - h.abs() * self.phi(s, sign(h, s), sign(u, s))
    }

    /// `∂(dh/du)/∂h = −sgn(h)·Φ` [1/V] there: with [`GeneralizedBoucWenParams::slope`] it
    /// gives `d²h/du² = slope_dh · slope` on the piece.
    #[inline]
    pub fn slope_dh(&self, h: f64, u: f64, s: f64) -> f64 {
        let sigma = sign(h, s);
        -sigma * self.phi(s, sigma, sign(u, s))
    }
}

/// The generalized Bouc-Wen model with its state: the last input `u` [V] and `h` [µm].
/// Starts at rest, `u = 0, h = 0`.
///
/// ```
/// use piezolin_core::{GeneralizedBoucWen, GeneralizedBoucWenParams};
/// let mut m = GeneralizedBoucWen::new(GeneralizedBoucWenParams::FLORES, 0.0, 150.0)?;
/// let mut fine = m.clone();
/// // 0 → 120 V in one sample or in a thousand: the same state (exact integration).
/// let coarse = m.step(120.0);
/// let mut y = 0.0;
/// for k in 1..=1000 {
///     y = fine.step(0.12 * f64::from(k));
/// }
/// assert!((coarse - y).abs() < 1e-9);
/// // The loop is asymmetric: back at 60 V it is not where the way up passed.
/// assert!((m.step(60.0) - GeneralizedBoucWen::new(GeneralizedBoucWenParams::FLORES, 0.0, 150.0)?.step(60.0)).abs() > 10.0);
/// # Ok::<(), piezolin_core::ParameterError>(())
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct GeneralizedBoucWen {
    p: GeneralizedBoucWenParams,
    /// `Φ` on each branch, indexed by [`branch`].
    phi: [f64; 8],
    u: f64,
    h: f64,
}

/// The index of the branch `(sgn u̇, sgn h, sgn u) = (s, sigma, mu)` into a table of eight.
#[inline]
fn branch(s: f64, sigma: f64, mu: f64) -> usize {
    usize::from(s < 0.0) << 2 | usize::from(sigma < 0.0) << 1 | usize::from(mu < 0.0)
}

impl GeneralizedBoucWen {
    /// A model at rest, for inputs within `[lo_v, hi_v]` [V] (ends may be infinite): refuses
    /// bad parameters (naming them) and parameters whose state is not bounded there.
    pub fn new(p: GeneralizedBoucWenParams, lo_v: f64, hi_v: f64) -> Result<Self, ParameterError> {
        p.validate()?;
        p.reachable_h(lo_v, hi_v, 0.0, 0.0)?;
        let mut phi = [0.0; 8];
        for &(s, sigma, mu, ..) in &BRANCHES {
            phi[branch(s, sigma, mu)] = p.phi(s, sigma, mu);
        }
        Ok(Self { p, phi, u: 0.0, h: 0.0 })
    }

    /// The parameters.
    pub fn params(&self) -> GeneralizedBoucWenParams {
        self.p
    }

    /// The last input [V].
    pub fn u(&self) -> f64 {
        self.u
    }

    /// The hysteresis state `h` [µm].
    pub fn h(&self) -> f64 {
        self.h
    }

    /// The output `dp·u − h` [µm].
    pub fn y(&self) -> f64 {
        self.p.dp * self.u - self.h
    }

    /// Back to rest.
    pub fn reset(&mut self) {
        self.u = 0.0;
        self.h = 0.0;
    }

    /// Advances to input `u` [V] and returns the output [µm]. A non-finite `u` leaves the state
    /// unchanged and returns NaN.
    #[inline]
    pub fn step(&mut self, u: f64) -> f64 {
        if !u.is_finite() {
            return f64::NAN;
        }
        self.h = self.h_at(u);
        self.u = u;
        self.y()
    }

    /// The state `h` [µm] after moving from the current state to `u` [V], without changing the
    /// model: split where `u` crosses 0, each part exact.
    #[inline]
    pub fn h_at(&self, u: f64) -> f64 {
        let (u0, h0) = (self.u, self.h);
        let du = u - u0;
        if du == 0.0 {
            return h0;
        }
        let s = if du > 0.0 { 1.0 } else { -1.0 };
        if u0 * u < 0.0 {
            let h = self.part(h0, s, sign(u0, s), u0.abs());
            self.part(h, s, s, u.abs())
        } else {
            self.part(h0, s, sign(u0 + u, s), du.abs())
        }
    }

    /// `(dh/du, ∂(dh/du)/∂h)` at state `h` [µm] and input `u` [V] for motion in direction `s`:
    /// [`GeneralizedBoucWenParams::slope`] and [`GeneralizedBoucWenParams::slope_dh`].
    #[inline]
    pub(crate) fn slopes(&self, h: f64, u: f64, s: f64) -> (f64, f64) {
        let sigma = sign(h, s);
        let phi = self.phi[branch(s, sigma, sign(u, s))];
        (self.p.alpha - h.abs() * phi, -sigma * phi)
    }

    /// Commits a state computed from [`GeneralizedBoucWen::h_at`] for input `u` [V].
    #[inline]
    pub(crate) fn commit(&mut self, u: f64, h: f64) {
        self.u = u;
        self.h = h;
    }

    /// `h` after a travel `v` [V] in direction `s` with `sgn u = mu` throughout, from `h0`:
    /// the closed form, split where `h` crosses 0.
    #[inline]
    fn part(&self, h0: f64, s: f64, mu: f64, v: f64) -> f64 {
        let p = &self.p;
        let sa = s * p.alpha;
        let sigma = if h0 > 0.0 {
            1.0
        } else if h0 < 0.0 {
            -1.0
        } else if p.alpha > 0.0 {
            s
        } else {
            return 0.0;
        };
        let k = s * sigma * self.phi[branch(s, sigma, mu)];
        let h1 = piece(h0, sa, k, v);
        if h1 * sigma >= 0.0 || h0 == 0.0 {
            return h1;
        }
        // Crossed zero (only toward it, so α > 0): finish on the loading branch σ = s.
        let v_cross = if k == 0.0 { -h0 * s / p.alpha } else { math::ln1p(-h0 * k * s / p.alpha) / k };
        piece(0.0, sa, self.phi[branch(s, s, mu)], (v - v_cross).max(0.0))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::boucwen::BoucWen;
    use crate::testutil::sine;
    use alloc::vec::Vec;
    use proptest::prelude::*;

    /// RK4 of `dh/du = α − |h|·Φ(sgn Δu, sgn h, sgn u)`, each sample step in `sub` sub-steps,
    /// split at `u = 0` (where `Φ` jumps; each part with its own `sgn u`) and finer where `h`
    /// changes sign.
    fn substepped(p: &GeneralizedBoucWenParams, u: &[f64], sub: usize) -> Vec<f64> {
        let (mut uprev, mut h) = (0.0, 0.0);
        let mut out = Vec::with_capacity(u.len());
        for &uk in u {
            let du = (uk - uprev) / sub as f64;
            if du != 0.0 {
                let s = du.signum();
                let rk4 = |h: f64, mu: f64, d: f64| {
                    let f = |h: f64| p.alpha - h.abs() * p.phi(s, sign(h, s), mu);
                    let k1 = f(h);
                    let k2 = f(h + 0.5 * d * k1);
                    let k3 = f(h + 0.5 * d * k2);
                    let k4 = f(h + d * k3);
                    h + d / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
                };
                let mut x = uprev;
                for _ in 0..sub {
                    let mu = sign(x + 0.5 * du, s);
                    let next = rk4(h, mu, du);
                    if x * (x + du) < 0.0 {
                        // Φ jumps at u = 0: integrate up to it and on from it.
                        for (mu, len) in [(sign(x, s), -x), (s, x + du)] {
                            for _ in 0..100 {
                                h = rk4(h, mu, len / 100.0);
                            }
                        }
                    } else if next * h < 0.0 {
                        // |h| has a kink at h = 0: resolve it finely.
                        for _ in 0..10_000 {
                            h = rk4(h, mu, du / 1e4);
                        }
                    } else {
                        h = next;
                    }
                    x += du;
                }
            }
            uprev = uk;
            out.push(p.dp * uk - h);
        }
        out
    }

    #[test]
    fn paper_special_case_is_the_bouc_wen_model() {
        let q = BoucWenParams::PAPER;
        let p = GeneralizedBoucWenParams::from_bouc_wen(&q).unwrap();
        let mut g = GeneralizedBoucWen::new(p, f64::NEG_INFINITY, f64::INFINITY).unwrap();
        let mut b = BoucWen::new(q).unwrap();
        for u in sine(80.0, 3.0, 1000.0, 2000) {
            let (yg, yb) = (g.step(u), b.step(u));
            assert!((yg - yb).abs() <= 1e-12 * yb.abs().max(1.0), "{yg} vs {yb}");
        }
        assert!(GeneralizedBoucWenParams::from_bouc_wen(&BoucWenParams { n: 1.5, ..q }).is_none());
        // The bound is the paper's: dp − max(A, 2AB/(B+Γ)).
        let (m, ..) = p.min_slope(f64::NEG_INFINITY, f64::INFINITY, 0.0, 0.0).unwrap();
        assert!((m - (1.6 - 0.9)).abs() < 1e-12, "{m}");
        let q = BoucWenParams { b: 0.012, gamma: 0.004, ..q };
        let p = GeneralizedBoucWenParams::from_bouc_wen(&q).unwrap();
        let (m, ..) = p.min_slope(f64::NEG_INFINITY, f64::INFINITY, 0.0, 0.0).unwrap();
        assert!((m - (q.dp - q.max_slope(q.saturation_pow_n()))).abs() < 1e-12, "{m}");
    }

    #[test]
    fn refusals_name_the_parameter_or_the_condition() {
        let p = GeneralizedBoucWenParams::FLORES;
        for (q, name) in [
            (GeneralizedBoucWenParams { dp: 0.0, ..p }, "dp"),
            (GeneralizedBoucWenParams { alpha: -1.0, ..p }, "alpha"),
            (GeneralizedBoucWenParams { beta: [0.0, f64::NAN, 0.0, 0.0, 0.0, 0.0, 0.0], ..p }, "beta1"),
            (GeneralizedBoucWenParams { beta: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1e305], ..p }, "beta6"),
        ] {
            let e = GeneralizedBoucWen::new(q, 0.0, 150.0).unwrap_err();
            assert!(alloc::format!("{e}").starts_with(name), "{e}");
        }
        // Bipolar drive reaches the loading branch rising, h > 0, u < 0, where Φ = −0.0002.
        let e = GeneralizedBoucWen::new(p, -100.0, 100.0).unwrap_err();
        let ParameterError::Condition { at, value, .. } = e else { panic!("{e:?}") };
        assert_eq!(at, "rising, h > 0, u < 0");
        assert!((value + 0.0002).abs() < 1e-12, "{value}");
        assert!(alloc::format!("{e}").contains("loading branch"), "{e}");
        // A returning branch with Φ above the loading one of its sign ratchets: refused.
        let q = GeneralizedBoucWenParams { dp: 2.0, alpha: 0.9, beta: [0.004, 0.001, 0.0, 0.0, 0.0, 0.0, 0.0] };
        // loading Φ = 0.005, returning Φ = 0.003: fine.
        assert!(q.reachable_h(-100.0, 100.0, 0.0, 0.0).is_ok());
        let q = GeneralizedBoucWenParams { beta: [0.004, 0.001, 0.0, 0.0, 0.003, -0.003, 0.0], ..q };
        // Rising with h < 0 (returning): Φ = 0.004 − 0.001 + 0.003 + 0.003 = 0.009 > 0.005, the
        // falling loading one.
        let e = q.reachable_h(f64::NEG_INFINITY, f64::INFINITY, 0.0, 0.0).unwrap_err();
        let ParameterError::Condition { at, value, .. } = e else { panic!("{e:?}") };
        assert_eq!(at, "rising, h < 0, u > 0");
        assert!((value + 0.004).abs() < 1e-12, "{value}");
        assert!(alloc::format!("{e}").contains("returning branch"), "{e}");
        // Minor loops do pump it: ±10 V cycles about −50 V with h < 0 push h down and down.
        // (Built past the check that refuses it.)
        let mut phi = [0.0; 8];
        for &(s, sigma, mu, ..) in &BRANCHES {
            phi[branch(s, sigma, mu)] = q.phi(s, sigma, mu);
        }
        let mut m = GeneralizedBoucWen { p: q, phi, u: 0.0, h: 0.0 };
        m.step(100.0);
        m.step(-50.0);
        let h0 = m.h();
        assert!(h0 < 0.0);
        for _ in 0..200 {
            m.step(-40.0);
            m.step(-60.0);
        }
        assert!(m.h() < h0 - 20.0, "{} after {h0}", m.h());
    }

    #[test]
    fn flores_margin_is_reached_by_a_full_unipolar_stroke() {
        // The margin's |h| is the first stroke 0 → 150 V; the slope there going back is the least.
        let p = GeneralizedBoucWenParams::FLORES;
        let (m, at, h) = p.min_slope(0.0, 150.0, 0.0, 0.0).unwrap();
        assert_eq!(at, "falling, h > 0, u > 0, |h| [µm] =");
        let mut g = GeneralizedBoucWen::new(p, 0.0, 150.0).unwrap();
        g.step(150.0);
        assert!((g.h() - h).abs() < 1e-9, "{} vs {h}", g.h());
        assert!((p.dp - p.slope(g.h(), 150.0, -1.0) - m).abs() < 1e-12);
        // No later state is steeper: repeated minor loops do not ratchet |h| up.
        for u in sine(75.0, 7.0, 1000.0, 3000) {
            g.step(75.0 + u);
            assert!(g.h() <= h + 1e-9 && -g.h() <= p.reachable_h(0.0, 150.0, 0.0, 0.0).unwrap()[0]);
        }
    }

    /// Random bounded parameters for inputs within ±100 V: a symmetric shape perturbed by all
    /// six asymmetric terms, kept when bounded and invertible there.
    fn params() -> impl Strategy<Value = GeneralizedBoucWenParams> {
        (0.5f64..2.5, 0.1f64..0.9, 0.004f64..0.03, 0.2f64..1.5, proptest::array::uniform5(-0.3f64..0.3))
            .prop_map(|(dp, af, b, gr, e)| {
                let beta = [b * gr, b, b * e[0], b * e[1], b * e[2], b * e[3], b * e[4]];
                GeneralizedBoucWenParams { dp, alpha: af * dp, beta }
            })
            .prop_filter("bounded and invertible over ±100 V", |p| {
                p.min_slope(-100.0, 100.0, 0.0, 0.0).is_ok_and(|(m, ..)| m > 0.0)
            })
    }

    fn walk() -> impl Strategy<Value = Vec<f64>> {
        proptest::collection::vec((-1.0f64..1.0, 0.0f64..40.0), 2..30).prop_map(|segs| {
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
        fn exact_agrees_with_substepped(p in params(), u in walk()) {
            let mut m = GeneralizedBoucWen::new(p, -100.0, 100.0).unwrap();
            let y: Vec<f64> = u.iter().map(|&x| m.step(x)).collect();
            let r = substepped(&p, &u, 2000);
            for (a, b) in y.iter().zip(&r) {
                prop_assert!((a - b).abs() <= 1e-8 * b.abs().max(1.0), "{} vs {}", a, b);
            }
        }

        #[test]
        fn rate_independent(p in params(), corners in walk()) {
            let mut coarse = GeneralizedBoucWen::new(p, -100.0, 100.0).unwrap();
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
        fn state_stays_within_the_reachable_bound_and_the_slope_above_the_margin(p in params(), u in walk()) {
            let mut m = GeneralizedBoucWen::new(p, -100.0, 100.0).unwrap();
            let [neg, pos] = p.reachable_h(-100.0, 100.0, 0.0, 0.0).unwrap();
            let (margin, ..) = p.min_slope(-100.0, 100.0, 0.0, 0.0).unwrap();
            for &x in &u {
                m.step(x);
                prop_assert!(m.h() <= pos * (1.0 + 1e-12) && -m.h() <= neg * (1.0 + 1e-12));
                for s in [-1.0, 1.0] {
                    prop_assert!(p.dp - p.slope(m.h(), x, s) >= margin - 1e-12);
                }
            }
        }
    }
}
