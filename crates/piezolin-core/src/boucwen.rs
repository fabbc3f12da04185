//! The static Bouc-Wen hysteresis model of a piezoelectric actuator.
//!
//! ```text
//! y  = dp·U − h
//! dh = A·dU − B·|dU|·h·|h|^(n−1) − Γ·dU·|h|^n
//! ```
//!
//! The model is rate independent: `h` is a function of the voltage path only, so it is
//! integrated in the voltage domain. For `n = 1` each step uses the exact closed form
//! (piecewise exponential in `|ΔU|`, split where `h` crosses zero), so the output depends only on
//! the voltage sequence and never on the sample rate. For other `n` an error-controlled
//! Dormand–Prince 5(4) integration in the voltage domain is used.

use crate::error::ParameterError;
use crate::math;

/// Parameters of the Bouc-Wen model. Units: voltage in V, displacement in µm.
/// # Example
/// ```
/// use piezolin_core::BoucWenParams;
///
/// let p = BoucWenParams::PAPER;
/// assert!(p.validate().is_ok());
/// // From rest, sup dh/dU = A + max(0, B − Γ)·A/(B + Γ): with B = Γ it is A itself.
/// assert_eq!(p.max_slope(p.saturation_pow_n()), 0.9);
/// assert!(BoucWenParams { dp: -1.0, ..p }.validate().is_err());
/// ```
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoucWenParams {
    /// Piezoelectric coefficient `dp` [µm/V], `> 0`.
    pub dp: f64,
    /// Hysteresis amplitude `A` [µm/V], `≥ 0`.
    pub a: f64,
    /// Loop shape `B` [1/V for n = 1; µm^(1−n)/V in general], `≥ 0`.
    pub b: f64,
    /// Loop shape `Γ` [same unit as `B`], with `B + Γ > 0`.
    pub gamma: f64,
    /// Exponent `n` (dimensionless), `≥ 1`; `1` uses the exact solution.
    pub n: f64,
}

impl BoucWenParams {
    /// The seed paper's identified PZT/Nickel unimorph cantilever:
    /// `dp = 1.6 µm/V, A = 0.9 µm/V, B = Γ = 0.008 1/V, n = 1`.
    pub const PAPER: Self = Self { dp: 1.6, a: 0.9, b: 0.008, gamma: 0.008, n: 1.0 };

    /// The voltage range over which a valid model stays finite [V]: `|U| ≤ 10 kV`, beyond
    /// any actuator limit the daemon accepts.
    pub const RANGE_V: f64 = 10_000.0;

    /// Checks every parameter: all finite, `dp > 0`, `A ≥ 0`, `B ≥ 0`, `B + Γ > 0` (the
    /// state stays bounded) and `n ≥ 1`; and that no term of the model can overflow for
    /// voltages within ±[`BoucWenParams::RANGE_V`]: `dp·U`, `A·ΔU`, `(B + |Γ|)·ΔU`, the
    /// saturation `A/(B + Γ)` and `sup dh/dU·ΔU` finite, for `|ΔU|` up to twice the range.
    pub fn validate(&self) -> Result<(), ParameterError> {
        for (name, value) in [("dp", self.dp), ("a", self.a), ("b", self.b), ("gamma", self.gamma), ("n", self.n)] {
            if !value.is_finite() {
                return Err(ParameterError::NotFinite { name, value });
            }
        }
        let range = |ok: bool, name, value, expected| {
            if ok {
                Ok(())
            } else {
                Err(ParameterError::OutOfRange { name, value, expected })
            }
        };
        range(self.dp > 0.0, "dp", self.dp, "> 0 µm/V")?;
        range(self.a >= 0.0, "a", self.a, ">= 0 µm/V")?;
        range(self.b >= 0.0, "b", self.b, ">= 0")?;
        range(
            self.b + self.gamma > 0.0,
            "gamma",
            self.gamma,
            "> -b (b + gamma > 0 keeps the hysteresis state bounded)",
        )?;
        range(self.n >= 1.0, "n", self.n, ">= 1")?;
        self.validate_overflow()
    }

    fn validate_overflow(&self) -> Result<(), ParameterError> {
        let du = 2.0 * Self::RANGE_V;
        let finite = |x: f64, name, value, expected| {
            if x.is_finite() {
                Ok(())
            } else {
                Err(ParameterError::OutOfRange { name, value, expected })
            }
        };
        finite(self.dp * Self::RANGE_V, "dp", self.dp, "small enough that dp·10 kV is finite")?;
        finite(self.a * du, "a", self.a, "small enough that a·20 kV is finite")?;
        let (name, value) = if self.b >= self.gamma.abs() { ("b", self.b) } else { ("gamma", self.gamma) };
        finite((self.b + self.gamma.abs()) * du, name, value, "small enough that (b + |gamma|)·20 kV is finite")?;
        let saturation = self.saturation_pow_n();
        finite(saturation, "gamma", self.gamma, "far enough from -b that a/(b + gamma) is finite")?;
        finite(
            self.max_slope(saturation) * du,
            "b",
            self.b,
            "such that sup dh/dU·20 kV is finite (b − gamma times a/(b + gamma) overflows)",
        )
    }

    /// `|h|ⁿ` at saturation, `A / (B + Γ)`: from rest, `|h|ⁿ` never exceeds it.
    pub fn saturation_pow_n(&self) -> f64 {
        self.a / (self.b + self.gamma)
    }

    /// `sup dh/dU` over the states with `|h|ⁿ ≤ hn_max`: `A + max(0, B − Γ)·hn_max`.
    /// From rest (`hn_max = A/(B+Γ)`) this is `max(A, 2·A·B/(B + Γ))`.
    pub fn max_slope(&self, hn_max: f64) -> f64 {
        self.a + (self.b - self.gamma).max(0.0) * hn_max
    }

    /// `dh/dU` at state `h` for a voltage moving in direction `s = ±1`:
    /// `A − s·B·h·|h|^(n−1) − Γ·|h|^n`.
    #[inline]
    pub fn slope(&self, h: f64, s: f64) -> f64 {
        let (hn1, hn) = self.pows(h);
        self.a - s * self.b * h * hn1 - self.gamma * hn
    }

    /// `∂(dh/dU)/∂h` at state `h` for direction `s = ±1`: `−n·|h|^(n−1)·(s·B + Γ·sign h)`.
    /// With [`BoucWenParams::slope`] it gives `d²h/dU² = slope_dh · slope`.
    #[inline]
    pub fn slope_dh(&self, h: f64, s: f64) -> f64 {
        let (hn1, _) = self.pows(h);
        let sigma = if h > 0.0 {
            1.0
        } else if h < 0.0 {
            -1.0
        } else {
            s
        };
        -self.n * hn1 * (s * self.b + self.gamma * sigma)
    }

    /// `(|h|^(n−1), |h|^n)`.
    #[inline]
    pub(crate) fn pows(&self, h: f64) -> (f64, f64) {
        let ah = h.abs();
        if self.n == 1.0 {
            (1.0, ah)
        } else if ah == 0.0 {
            (0.0, 0.0)
        } else {
            let hn1 = math::powf(ah, self.n - 1.0);
            (hn1, hn1 * ah)
        }
    }
}

/// The Bouc-Wen model with its state: the last voltage `u` [V] and the hysteresis `h` [µm].
///
/// Starts at rest, `u = 0, h = 0`. [`BoucWen::step`] advances it by one voltage sample.
/// # Example
/// ```
/// use piezolin_core::{BoucWen, BoucWenParams};
///
/// let mut coarse = BoucWen::new(BoucWenParams::PAPER)?;
/// let mut fine = coarse.clone();
/// // 0 → 80 V in one sample, or in 1000: the exact n = 1 update gives the same state.
/// let y1 = coarse.step(80.0);
/// let mut y2 = 0.0;
/// for k in 1..=1000 {
///     y2 = fine.step(80.0 * f64::from(k) / 1000.0);
/// }
/// assert!((y1 - y2).abs() < 1e-9);
/// // Hysteresis: back down to 40 V the displacement differs from the way up.
/// let mut up = BoucWen::new(BoucWenParams::PAPER)?;
/// let rising = up.step(40.0);
/// up.step(80.0);
/// let falling = up.step(40.0);
/// assert!((falling - rising).abs() > 10.0);
/// # Ok::<(), piezolin_core::ParameterError>(())
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct BoucWen {
    p: BoucWenParams,
    u: f64,
    h: f64,
}

impl BoucWen {
    /// A model at rest with validated parameters.
    pub fn new(p: BoucWenParams) -> Result<Self, ParameterError> {
        p.validate()?;
        Ok(Self { p, u: 0.0, h: 0.0 })
    }

    /// The parameters.
    pub fn params(&self) -> BoucWenParams {
        self.p
    }

    /// The last applied voltage [V].
    pub fn u(&self) -> f64 {
        self.u
    }

    /// The hysteresis state `h` [µm].
    pub fn h(&self) -> f64 {
        self.h
    }

    /// The current displacement `dp·u − h` [µm].
    pub fn y(&self) -> f64 {
        self.p.dp * self.u - self.h
    }

    /// Back to rest, `u = 0, h = 0`.
    pub fn reset(&mut self) {
        self.u = 0.0;
        self.h = 0.0;
    }

    /// Sets the state, e.g. a record that does not start at rest. Both must be finite.
    pub fn set_state(&mut self, u: f64, h: f64) -> Result<(), ParameterError> {
        if !u.is_finite() {
            return Err(ParameterError::NotFinite { name: "u", value: u });
        }
        if !h.is_finite() {
            return Err(ParameterError::NotFinite { name: "h", value: h });
        }
        self.u = u;
        self.h = h;
        Ok(())
    }

    /// Advances to voltage `u` [V] and returns the displacement [µm].
    ///
    /// A non-finite `u` leaves the state unchanged and returns NaN.
    #[inline]
    pub fn step(&mut self, u: f64) -> f64 {
        if !u.is_finite() {
            return f64::NAN;
        }
        self.h = self.h_at(u);
        self.u = u;
        self.y()
    }

    /// Runs the model over `u` [V], writing displacements [µm] into `y` (same length).
    pub fn simulate_into(&mut self, u: &[f64], y: &mut [f64]) {
        for (yk, &uk) in y.iter_mut().zip(u) {
            *yk = self.step(uk);
        }
    }

    /// Forward-Euler step `h += A·ΔU − B·|ΔU|·h·|h|^(n−1) − Γ·ΔU·|h|^n`: the naive
    /// discretization, kept only as the benchmark and accuracy baseline. Its error grows with
    /// the voltage step; do not use it to compensate.
    #[inline]
    pub fn step_euler(&mut self, u: f64) -> f64 {
        let du = u - self.u;
        let (hn1, hn) = self.p.pows(self.h);
        self.h += self.p.a * du - self.p.b * du.abs() * self.h * hn1 - self.p.gamma * du * hn;
        self.u = u;
        self.y()
    }

    /// The hysteresis state the model would have after moving from its current state to
    /// voltage `u`, without changing the model.
    #[inline]
    pub fn h_at(&self, u: f64) -> f64 {
        let du = u - self.u;
        if du == 0.0 {
            self.h
        } else if self.p.n == 1.0 {
            exact_n1(&self.p, self.h, du)
        } else {
            integrate(&self.p, self.h, du)
        }
    }

    /// Commits a state computed by [`BoucWen::h_at`] for voltage `u`.
    #[inline]
    pub(crate) fn commit(&mut self, u: f64, h: f64) {
        self.u = u;
        self.h = h;
    }
}

/// `h` after one fixed-sign piece: `h0 + (s·A − k·h0)·(1 − e^(−k·v))/k`.
///
/// `(1 − e^(−z))/z` is a degree-7 Taylor polynomial for `|z| < 0.05` (truncation below
/// 2e-16 relative): the usual case at kHz rates, with no transcendental call and no division.
#[inline]
pub(crate) fn piece(h0: f64, sa: f64, k: f64, v: f64) -> f64 {
    let z = k * v;
    let drive = sa - k * h0;
    if z.abs() < 0.05 {
        // Estrin's scheme: short dependency chains, for the compensator's in-sample loop.
        let z2 = z * z;
        let z4 = z2 * z2;
        let p01 = 1.0 - z * (1.0 / 2.0);
        let p23 = 1.0 / 6.0 - z * (1.0 / 24.0);
        let p45 = 1.0 / 120.0 - z * (1.0 / 720.0);
        let p67 = 1.0 / 5040.0 - z * (1.0 / 40320.0);
        h0 + (drive * v) * ((p01 + z2 * p23) + z4 * (p45 + z2 * p67))
    } else {
        h0 - drive * math::expm1(-z) / k
    }
}

/// Exact `n = 1` update for a voltage step `du ≠ 0` from state `h0`.
///
/// With `s = sign(dU)` and `σ = sign(h)` fixed, `dh/dv = s·A − k·h` with `v = |ΔU|` and
/// `k = B + s·Γ·σ`. If the piece's solution changes sign, `h` crossed zero: the step is split at
/// the crossing `v* = ln(1 − h0·k·s/A)/k` and finished with `σ = s`.
#[inline]
fn exact_n1(p: &BoucWenParams, h0: f64, du: f64) -> f64 {
    let s = if du > 0.0 { 1.0 } else { -1.0 };
    let v = du.abs();
    let sa = s * p.a;
    let sigma = if h0 > 0.0 {
        1.0
    } else if h0 < 0.0 {
        -1.0
    } else if p.a > 0.0 {
        s
    } else {
        return 0.0;
    };
    let k = p.b + s * p.gamma * sigma;
    let h1 = piece(h0, sa, k, v);
    if h1 * sigma >= 0.0 || h0 == 0.0 {
        return h1;
    }
    // Crossed zero (only possible when driving toward zero, so A > 0): split the step.
    let v_cross = if k == 0.0 { -h0 * s / p.a } else { math::ln1p(-h0 * k * s / p.a) / k };
    let rest = (v - v_cross).max(0.0);
    piece(0.0, sa, p.b + p.gamma, rest)
}

/// General-`n` update: Dormand–Prince 5(4) in `v = |ΔU|` on
/// `dh/dv = s·A − B·h·|h|^(n−1) − s·Γ·|h|^n`, with relative tolerance 1e-12.
#[inline(never)]
fn integrate(p: &BoucWenParams, h0: f64, du: f64) -> f64 {
    const RTOL: f64 = 1e-12;
    const MAX_STEPS: usize = 100_000;
    let s = if du > 0.0 { 1.0 } else { -1.0 };
    let total = du.abs();
    let f = |h: f64| s * p.slope(h, s);
    let scale = math::powf(p.saturation_pow_n(), 1.0 / p.n).max(f64::MIN_POSITIVE);
    let atol = RTOL * scale;
    let (mut v, mut h, mut dv) = (0.0, h0, total);
    let mut k1 = f(h);
    for _ in 0..MAX_STEPS {
        if v >= total {
            break;
        }
        dv = dv.min(total - v);
        let k2 = f(h + dv * (1.0 / 5.0) * k1);
        let k3 = f(h + dv * (3.0 / 40.0 * k1 + 9.0 / 40.0 * k2));
        let k4 = f(h + dv * (44.0 / 45.0 * k1 - 56.0 / 15.0 * k2 + 32.0 / 9.0 * k3));
        let k5 =
            f(h + dv * (19372.0 / 6561.0 * k1 - 25360.0 / 2187.0 * k2 + 64448.0 / 6561.0 * k3 - 212.0 / 729.0 * k4));
        let k6 = f(h + dv
            * (9017.0 / 3168.0 * k1 - 355.0 / 33.0 * k2 + 46732.0 / 5247.0 * k3 + 49.0 / 176.0 * k4
                - 5103.0 / 18656.0 * k5));
        let h5 = h + dv
            * (35.0 / 384.0 * k1 + 500.0 / 1113.0 * k3 + 125.0 / 192.0 * k4 - 2187.0 / 6784.0 * k5 + 11.0 / 84.0 * k6);
        let k7 = f(h5);
        let err = dv
            * (71.0 / 57600.0 * k1 - 71.0 / 16695.0 * k3 + 71.0 / 1920.0 * k4 - 17253.0 / 339_200.0 * k5
                + 22.0 / 525.0 * k6
                - 1.0 / 40.0 * k7);
        if h5 * h < 0.0 && h.abs() > atol {
            // The right-hand side is not smooth at h = 0: no step may straddle it from afar.
            // Aim just short of the (linearly estimated) crossing; each such step shrinks |h|
            // about a thousandfold, so within a few steps h is within atol of zero.
            dv *= h.abs() / (h.abs() + h5.abs()) * 0.999;
            continue;
        }
        let tol = atol + RTOL * h.abs().max(h5.abs());
        let ratio = err.abs() / tol;
        if ratio <= 1.0 {
            v += dv;
            h = h5;
            k1 = k7;
        }
        let grow = if ratio == 0.0 { 5.0 } else { (0.9 * math::powf(ratio, -0.2)).clamp(0.2, 5.0) };
        dv *= grow;
    }
    debug_assert!(v >= total, "integration did not finish: {v} of {total} V");
    h
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::sine;
    use alloc::vec::Vec;
    use proptest::prelude::*;

    fn model(p: BoucWenParams) -> BoucWen {
        BoucWen::new(p).unwrap()
    }

    /// Reference solution: a very fine forward-Euler / RK4 sub-stepping of each sample step.
    fn substepped(p: &BoucWenParams, u: &[f64], sub: usize) -> Vec<f64> {
        let (mut uprev, mut h) = (0.0, 0.0);
        let mut out = Vec::with_capacity(u.len());
        for &uk in u {
            let du = (uk - uprev) / sub as f64;
            if du != 0.0 {
                let s = du.signum();
                let dv = du.abs();
                let f = |h: f64| s * p.slope(h, s);
                let rk4 = |h: f64, dv: f64| {
                    let k1 = f(h);
                    let k2 = f(h + 0.5 * dv * k1);
                    let k3 = f(h + 0.5 * dv * k2);
                    let k4 = f(h + dv * k3);
                    h + dv / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
                };
                for _ in 0..sub {
                    let next = rk4(h, dv);
                    if next * h < 0.0 {
                        // The right-hand side has a kink at h = 0: resolve it finely.
                        for _ in 0..10_000 {
                            h = rk4(h, dv / 10_000.0);
                        }
                    } else {
                        h = next;
                    }
                }
            }
            uprev = uk;
            out.push(p.dp * uk - h);
        }
        out
    }

    #[test]
    fn parameters_that_overflow_in_range_are_refused_by_name() {
        let p = BoucWenParams::PAPER;
        let name = |q: BoucWenParams| match q.validate() {
            Err(ParameterError::OutOfRange { name, .. }) => name,
            other => panic!("{q:?} gave {other:?}"),
        };
        assert_eq!(name(BoucWenParams { b: 1e308, ..p }), "b");
        assert_eq!(name(BoucWenParams { gamma: 1e308, ..p }), "gamma");
        assert_eq!(name(BoucWenParams { gamma: -1e307, b: 1e307 * (1.0 + 1e-15), ..p }), "b");
        assert_eq!(name(BoucWenParams { a: 1e306, ..p }), "a");
        assert_eq!(name(BoucWenParams { dp: 1e305, ..p }), "dp");
        assert_eq!(name(BoucWenParams { b: 0.0, gamma: 1e-320, ..p }), "gamma");
        // Large but representable: builds, and stays finite over the range.
        let mut m = model(BoucWenParams { b: 1e9, gamma: 1e9, ..p });
        for k in 0..400 {
            let u = BoucWenParams::RANGE_V * (f64::from(k) * 0.05).sin();
            assert!(m.step(u).is_finite());
        }
    }

    #[test]
    fn rejects_bad_parameters_naming_them() {
        let bad = [
            (BoucWenParams { dp: 0.0, ..BoucWenParams::PAPER }, "dp"),
            (BoucWenParams { a: f64::NAN, ..BoucWenParams::PAPER }, "a"),
            (BoucWenParams { b: -0.1, ..BoucWenParams::PAPER }, "b"),
            (BoucWenParams { b: 0.0, gamma: 0.0, ..BoucWenParams::PAPER }, "gamma"),
            (BoucWenParams { n: 0.5, ..BoucWenParams::PAPER }, "n"),
        ];
        for (p, name) in bad {
            let e = BoucWen::new(p).unwrap_err();
            let msg = alloc::format!("{e}");
            assert!(msg.starts_with(name), "{msg}");
        }
    }

    #[test]
    fn paper_loop_has_about_fifty_percent_hysteresis() {
        let mut m = model(BoucWenParams::PAPER);
        let u = sine(80.0, 2.0, 20_000.0, 20_000);
        let mut y = alloc::vec![0.0; u.len()];
        m.simulate_into(&u, &mut y);
        let half = u.len() / 2;
        let hp =
            crate::metrics::hysteresis_percent(&u[half..], &y[half..], crate::metrics::Normalization::Peak).unwrap();
        assert!((45.0..55.0).contains(&hp), "{hp}");
    }

    #[test]
    fn exact_matches_fine_integration_on_paper_loop() {
        let p = BoucWenParams::PAPER;
        let u = sine(80.0, 1.5, 400.0, 400);
        let mut m = model(p);
        let y: Vec<f64> = u.iter().map(|&x| m.step(x)).collect();
        let r = substepped(&p, &u, 2000);
        for (a, b) in y.iter().zip(&r) {
            assert!((a - b).abs() < 1e-9, "{a} vs {b}");
        }
    }

    #[test]
    fn euler_error_grows_with_step_size() {
        // On the paper's 0.1 Hz loop Euler's error shrinks only with the step (figures:
        // bench/README.md, "Accuracy of the model and the compensator").
        let p = BoucWenParams::PAPER;
        let err = |fs: usize| {
            let u = sine(80.0, 1.0, (fs * 10) as f64, fs * 10);
            let (mut e, mut x) = (model(p), model(p));
            u.iter().map(|&uk| (e.step_euler(uk) - x.step(uk)).abs()).fold(0.0, f64::max)
        };
        let (e1000, e20) = (err(1000), err(20));
        assert!(e1000 > 1e-3 && e1000 < 3e-2, "{e1000}");
        assert!(e20 > 0.1 && e20 < 1.0, "{e20}");
    }

    #[test]
    fn piece_polynomial_matches_expm1_at_the_switch() {
        for z in [1e-12_f64, 1e-6, 1e-3, 0.01, 0.049_999, -0.049_999, -0.01] {
            let k = 0.02;
            let v = z / k;
            let exact = -(-z).exp_m1() / k;
            let poly = piece(0.0, 1.0, k, v);
            assert!((poly - exact).abs() <= 4.0 * f64::EPSILON * exact.abs(), "{z}: {poly} vs {exact}");
        }
    }

    #[test]
    fn non_finite_step_keeps_state() {
        let mut m = model(BoucWenParams::PAPER);
        m.step(10.0);
        let before = m.clone();
        assert!(m.step(f64::NAN).is_nan());
        assert!(m.step(f64::INFINITY).is_nan());
        assert_eq!(m, before);
    }

    #[test]
    fn general_n_matches_fine_integration() {
        let p = BoucWenParams { n: 1.7, b: 0.004, gamma: 0.012, a: 0.5, dp: 1.6 };
        let u = sine(80.0, 1.25, 300.0, 300);
        let mut m = model(p);
        let y: Vec<f64> = u.iter().map(|&x| m.step(x)).collect();
        let r = substepped(&p, &u, 20_000);
        for (a, b) in y.iter().zip(&r) {
            assert!((a - b).abs() <= 1e-10 * b.abs().max(1.0), "{a} vs {b}");
        }
    }

    #[test]
    fn general_n_one_agrees_with_exact() {
        let p = BoucWenParams::PAPER;
        let u = sine(60.0, 1.3, 200.0, 200);
        let mut m = model(p);
        for &uk in &u {
            let h_int = integrate(&p, m.h(), uk - m.u());
            m.step(uk);
            assert!((h_int - m.h()).abs() < 1e-10, "{h_int} vs {}", m.h());
        }
    }

    /// Random invertible parameters (n = 1).
    fn params_n1() -> impl Strategy<Value = BoucWenParams> {
        (0.1f64..3.0, 0.0f64..0.9, 0.0005f64..0.05, 0.0f64..2.0).prop_map(|(dp, af, b, gr)| {
            let gamma = b * gr;
            // a below the invertibility bound dp > max(a, 2ab/(b+gamma)); per unit a:
            let per_a = BoucWenParams { dp, a: 1.0, b, gamma, n: 1.0 }.max_slope(1.0 / (b + gamma));
            BoucWenParams { dp, a: af * dp / per_a, b, gamma, n: 1.0 }
        })
    }

    /// A voltage walk with reversals and minor loops: random-sign increments of random size.
    fn walk() -> impl Strategy<Value = Vec<f64>> {
        proptest::collection::vec((-1.0f64..1.0, 0.0f64..30.0), 2..40).prop_map(|segs| {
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
        fn exact_agrees_with_substepped(p in params_n1(), u in walk()) {
            let mut m = model(p);
            let y: Vec<f64> = u.iter().map(|&x| m.step(x)).collect();
            let r = substepped(&p, &u, 3000);
            for (a, b) in y.iter().zip(&r) {
                prop_assert!((a - b).abs() <= 1e-8 * b.abs().max(1.0), "{} vs {}", a, b);
            }
        }

        #[test]
        fn rate_independent(p in params_n1(), corners in walk()) {
            // The same polyline sampled coarsely (corners only) and finely (1000 points per
            // segment) gives the same y at the corners.
            let mut coarse = model(p);
            let mut fine = model(p);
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
        fn odd_symmetry(p in params_n1(), u in walk()) {
            let (mut pos, mut neg) = (model(p), model(p));
            for &x in &u {
                let (a, b) = (pos.step(x), neg.step(-x));
                prop_assert!((a + b).abs() <= 1e-12 * a.abs().max(1.0), "{} vs {}", a, b);
            }
        }

        #[test]
        fn state_stays_bounded(p in params_n1(), u in walk()) {
            let mut m = model(p);
            let hmax = p.saturation_pow_n();
            for &x in &u {
                m.step(x);
                prop_assert!(m.h().abs() <= hmax * (1.0 + 1e-12));
            }
        }
    }
}
