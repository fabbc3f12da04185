//! The actuator's linear blocks, each discretized exactly for a zero-order-held input.
//!
//! Every block advances by one sample period `ts_s` with [`step`](Lag::step): the input is held
//! over the period and the returned output is the block's value at the period's end (the
//! simulated plant's convention: a reading taken at the end of each hold). Parameters are
//! checked once, in `new`; `step` cannot fail. `set_period` re-discretizes for another period
//! and keeps the state (the simulated plant advances by varying steps).
//!
//! - [`Creep`]: a Prony series of first-order modes `Cr(s) = Σ k_i / (τ_i s + 1)` [µm/V];
//! - [`Lag`]: a first-order lag `1 / (τ s + 1)` with unit DC gain;
//! - [`Bending`]: a second-order mode `ωn² / (s² + 2ζωn s + ωn²)` with unit DC gain.

use alloc::vec::Vec;

use crate::error::ParameterError;
use crate::math;

/// `Err(OutOfRange)` naming `name` unless `ok`.
pub(crate) fn require(ok: bool, name: &'static str, value: f64, expected: &'static str) -> Result<(), ParameterError> {
    if ok {
        Ok(())
    } else if value.is_nan() {
        Err(ParameterError::NotFinite { name, value })
    } else {
        Err(ParameterError::OutOfRange { name, value, expected })
    }
}

fn check_period(ts_s: f64) -> Result<(), ParameterError> {
    require(ts_s.is_finite() && ts_s > 0.0, "ts_s", ts_s, "finite and > 0 s")
}

/// `exp(−ts/τ)`, the per-sample decay of a first-order mode; `0` for `τ = 0`.
fn decay(ts_s: f64, tau_s: f64) -> f64 {
    if tau_s > 0.0 {
        math::exp(-ts_s / tau_s)
    } else {
        0.0
    }
}

/// One creep mode `k / (τ s + 1)`: a step of `U` volts adds `k·U·(1 − e^(−t/τ))` µm.
///
/// ```
/// use piezolin_core::{Creep, CreepMode};
/// // 2 % of dp = 1.6 µm/V, settling over about 5 s: a mode of a few-percent creep law.
/// let mode = CreepMode { k_um_per_v: 0.02 * 1.6, tau_s: 5.0 };
/// assert!(Creep::new(&[mode], 1e-3).is_ok());
/// assert!(Creep::new(&[CreepMode { tau_s: -1.0, ..mode }], 1e-3).is_err());
/// ```
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CreepMode {
    /// Steady-state gain `k` [µm/V], finite. A compensator needs `k ≥ 0` (see
    /// [`ModelCompensator`](crate::ModelCompensator)); a model may hold any finite gain.
    pub k_um_per_v: f64,
    /// Time constant `τ` [s], finite and `> 0`.
    pub tau_s: f64,
}

/// Creep as a Prony series of first-order modes, `Cr(s) = Σ k_i / (τ_i s + 1)`.
///
/// Each mode's state `x_i` [µm] is updated exactly for the held voltage `U`:
/// `x_i ← a_i·x_i + (1 − a_i)·k_i·U`, `a_i = exp(−ts/τ_i)`; the output is `Σ x_i`.
///
/// ```
/// use piezolin_core::{Creep, CreepMode};
/// let mut c = Creep::new(&[CreepMode { k_um_per_v: 0.05, tau_s: 1.0 }], 0.01).unwrap();
/// let mut y = 0.0;
/// for _ in 0..100 {
///     y = c.step(10.0); // hold 10 V for 1 s
/// }
/// assert!((y - 0.5 * (1.0 - (-1.0f64).exp())).abs() < 1e-12);
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct Creep {
    modes: Vec<CreepMode>,
    decay: Vec<f64>,
    /// `(1 − a_i)·k_i` [µm/V] per mode.
    drive: Vec<f64>,
    state_um: Vec<f64>,
    /// `Σ (1 − a_i)·k_i` [µm/V]: how much this sample's voltage moves the output.
    input_gain: f64,
    /// `Σ a_i·x_i` [µm], kept up to date by `step`.
    free_um: f64,
    ts_s: f64,
}

impl Creep {
    /// Creep modes at rest for sample period `ts_s` [s] (finite, `> 0`). Each gain must be
    /// finite and each `τ` finite and `> 0`; errors name `creep.k_um_per_v` or `creep.tau_s`.
    pub fn new(modes: &[CreepMode], ts_s: f64) -> Result<Self, ParameterError> {
        for m in modes {
            require(m.k_um_per_v.is_finite(), "creep.k_um_per_v", m.k_um_per_v, "finite")?;
            require(m.tau_s.is_finite() && m.tau_s > 0.0, "creep.tau_s", m.tau_s, "finite and > 0 s")?;
        }
        let mut c = Self {
            modes: modes.to_vec(),
            decay: alloc::vec![0.0; modes.len()],
            drive: alloc::vec![0.0; modes.len()],
            state_um: alloc::vec![0.0; modes.len()],
            input_gain: 0.0,
            free_um: 0.0,
            ts_s: f64::NAN,
        };
        c.set_period(ts_s)?;
        Ok(c)
    }

    /// Re-discretizes for sample period `ts_s` [s] (finite, `> 0`), keeping the state.
    pub fn set_period(&mut self, ts_s: f64) -> Result<(), ParameterError> {
        check_period(ts_s)?;
        if ts_s != self.ts_s {
            for ((a, b), m) in self.decay.iter_mut().zip(&mut self.drive).zip(&self.modes) {
                *a = decay(ts_s, m.tau_s);
                *b = (1.0 - *a) * m.k_um_per_v;
            }
            self.input_gain = self.drive.iter().sum();
            self.free_um = self.state_um.iter().zip(&self.decay).map(|(x, a)| a * x).sum();
            self.ts_s = ts_s;
        }
        Ok(())
    }

    /// Holds `u_v` [V] for one period; returns the creep displacement `Σ x_i` [µm] at its end.
    #[inline]
    pub fn step(&mut self, u_v: f64) -> f64 {
        let (mut sum, mut free) = (0.0, 0.0);
        for ((x, &a), &b) in self.state_um.iter_mut().zip(&self.decay).zip(&self.drive) {
            *x = a * *x + b * u_v;
            sum += *x;
            free += a * *x;
        }
        self.free_um = free;
        sum
    }

    /// The creep displacement `Σ x_i` [µm] now.
    pub fn output_um(&self) -> f64 {
        self.state_um.iter().sum()
    }

    /// `Σ a_i·x_i` [µm]: the output after one more period at 0 V. After a period at `U`
    /// the output is this plus `U·`[`Creep::input_gain_um_per_v`].
    #[inline]
    pub fn free_response_um(&self) -> f64 {
        self.free_um
    }

    /// `Σ (1 − a_i)·k_i` [µm/V]: the output's change per volt held for one period.
    #[inline]
    pub fn input_gain_um_per_v(&self) -> f64 {
        self.input_gain
    }

    /// `Σ k_i` [µm/V]: the steady-state creep per volt.
    pub fn dc_gain_um_per_v(&self) -> f64 {
        self.modes.iter().map(|m| m.k_um_per_v).sum()
    }

    /// The modes.
    pub fn modes(&self) -> &[CreepMode] {
        &self.modes
    }

    /// The mode states `x_i` [µm].
    pub fn states_um(&self) -> &[f64] {
        &self.state_um
    }

    /// The sample period [s].
    pub fn period_s(&self) -> f64 {
        self.ts_s
    }

    /// Back to rest (every `x_i = 0`).
    pub fn reset(&mut self) {
        self.state_um.fill(0.0);
        self.free_um = 0.0;
    }
}

/// A first-order lag `1 / (τ s + 1)` with unit DC gain, exact for a held input:
/// `y ← a·y + (1 − a)·x`, `a = exp(−ts/τ)`.
///
/// `τ = 0` is a pass-through (`y = x`), so a lag that may be absent needs no special case.
///
/// ```
/// use piezolin_core::Lag;
/// let mut lag = Lag::new(1e-3, 1e-4).unwrap();
/// let y: Vec<f64> = (0..10).map(|_| lag.step(1.0)).collect();
/// assert!((y[9] - (1.0 - (-1.0f64).exp())).abs() < 1e-12); // one τ after the step
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct Lag {
    tau_s: f64,
    a: f64,
    y: f64,
    ts_s: f64,
}

impl Lag {
    /// A lag at rest with time constant `tau_s` [s] (finite, `≥ 0`) for sample period `ts_s`
    /// [s] (finite, `> 0`).
    pub fn new(tau_s: f64, ts_s: f64) -> Result<Self, ParameterError> {
        require(tau_s.is_finite() && tau_s >= 0.0, "lag_tau_s", tau_s, "finite and >= 0 s")?;
        let mut lag = Self { tau_s, a: 0.0, y: 0.0, ts_s: f64::NAN };
        lag.set_period(ts_s)?;
        Ok(lag)
    }

    /// Re-discretizes for sample period `ts_s` [s] (finite, `> 0`), keeping the state.
    pub fn set_period(&mut self, ts_s: f64) -> Result<(), ParameterError> {
        check_period(ts_s)?;
        if ts_s != self.ts_s {
            self.a = decay(ts_s, self.tau_s);
            self.ts_s = ts_s;
        }
        Ok(())
    }

    /// Holds `x` for one period; returns the output at its end.
    #[inline]
    pub fn step(&mut self, x: f64) -> f64 {
        self.y = self.a * self.y + (1.0 - self.a) * x;
        self.y
    }

    /// The output now.
    pub fn output(&self) -> f64 {
        self.y
    }

    /// The output one period after output `y0`, the input `x` held: what [`Lag::step`] would
    /// return from there, without changing the lag.
    #[inline]
    pub(crate) fn response(&self, y0: f64, x: f64) -> f64 {
        self.a * y0 + (1.0 - self.a) * x
    }

    /// Overrides the output (e.g. after a slew-rate limit acted on it). Must be finite.
    pub fn set_output(&mut self, y: f64) {
        self.y = y;
    }

    /// The per-sample decay `a = exp(−ts/τ)` (0 for `τ = 0`).
    pub fn decay(&self) -> f64 {
        self.a
    }

    /// The time constant [s].
    pub fn tau_s(&self) -> f64 {
        self.tau_s
    }

    /// Back to rest (`y = 0`).
    pub fn reset(&mut self) {
        self.y = 0.0;
    }
}

/// A lightly damped second-order bending mode `ωn² / (s² + 2ζωn s + ωn²)`, `ωn = 2π·freq_hz`.
///
/// ```
/// use piezolin_core::BendingMode;
/// let mode = BendingMode { freq_hz: 800.0, damping: 0.02 };
/// assert!(mode.validate().is_ok());
/// assert!((mode.omega_d() / mode.omega_n() - (1.0f64 - 0.0004).sqrt()).abs() < 1e-15);
/// assert!(BendingMode { damping: 1.0, ..mode }.validate().is_err());
/// ```
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BendingMode {
    /// Natural frequency [Hz], finite and `> 0`.
    pub freq_hz: f64,
    /// Damping ratio ζ, `0 < ζ < 1`.
    pub damping: f64,
}

impl BendingMode {
    /// Checks `freq_hz` (finite, `> 0`) and `damping` (`0 < ζ < 1`); errors name
    /// `bending.freq_hz` or `bending.damping`.
    pub fn validate(&self) -> Result<(), ParameterError> {
        require(self.freq_hz.is_finite() && self.freq_hz > 0.0, "bending.freq_hz", self.freq_hz, "finite and > 0 Hz")?;
        require(
            self.damping > 0.0 && self.damping < 1.0,
            "bending.damping",
            self.damping,
            "between 0 and 1 (exclusive)",
        )
    }

    /// `ωn` [rad/s].
    pub fn omega_n(&self) -> f64 {
        core::f64::consts::TAU * self.freq_hz
    }

    /// The damped frequency `ωd = ωn·√(1 − ζ²)` [rad/s].
    pub fn omega_d(&self) -> f64 {
        self.omega_n() * math::sqrt(1.0 - self.damping * self.damping)
    }
}

/// A [`BendingMode`] with its state (position and velocity), exact for a held input:
/// `x ← Φ·x + Γ·in`, output `x[0]`.
///
/// ```
/// use piezolin_core::{Bending, BendingMode};
/// let mode = BendingMode { freq_hz: 1000.0, damping: 0.05 };
/// let mut b = Bending::new(mode, 1e-5).unwrap();
/// let y: Vec<f64> = (0..20_000).map(|_| b.step(1.0)).collect();
/// let peak = y.iter().cloned().fold(0.0, f64::max);
/// assert!((peak - 1.0 - (-0.05 * std::f64::consts::PI / (1.0f64 - 0.0025).sqrt()).exp()).abs() < 1e-3);
/// assert!((y[19_999] - 1.0).abs() < 1e-6); // unit DC gain
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct Bending {
    mode: BendingMode,
    phi: [[f64; 2]; 2],
    gam: [f64; 2],
    x: [f64; 2],
    ts_s: f64,
}

impl Bending {
    /// A mode at rest for sample period `ts_s` [s] (finite, `> 0`).
    pub fn new(mode: BendingMode, ts_s: f64) -> Result<Self, ParameterError> {
        mode.validate()?;
        let mut b = Self { mode, phi: [[0.0; 2]; 2], gam: [0.0; 2], x: [0.0; 2], ts_s: f64::NAN };
        b.set_period(ts_s)?;
        Ok(b)
    }

    /// Re-discretizes for sample period `ts_s` [s] (finite, `> 0`), keeping the state.
    pub fn set_period(&mut self, ts_s: f64) -> Result<(), ParameterError> {
        check_period(ts_s)?;
        if ts_s != self.ts_s {
            let (phi, gam) = bending_zoh(&self.mode, ts_s);
            self.phi = phi;
            self.gam = gam;
            self.ts_s = ts_s;
        }
        Ok(())
    }

    /// Holds `x` for one period; returns the position at its end.
    #[inline]
    pub fn step(&mut self, x: f64) -> f64 {
        let [[p11, p12], [p21, p22]] = self.phi;
        let [g1, g2] = self.gam;
        let [b1, b2] = self.x;
        self.x = [p11 * b1 + p12 * b2 + g1 * x, p21 * b1 + p22 * b2 + g2 * x];
        self.x[0]
    }

    /// The position (the output) now.
    pub fn output(&self) -> f64 {
        self.x[0]
    }

    /// The position one period after state `x0`, the input `x` held: what [`Bending::step`]
    /// would return from there, without changing the mode.
    #[inline]
    pub(crate) fn response(&self, x0: [f64; 2], x: f64) -> f64 {
        let [[p11, p12], _] = self.phi;
        p11 * x0[0] + p12 * x0[1] + self.gam[0] * x
    }

    /// The discretization `(Φ, Γ)` for the current period: `x ← Φ·x + Γ·in`.
    pub(crate) fn coefficients(&self) -> ([[f64; 2]; 2], [f64; 2]) {
        (self.phi, self.gam)
    }

    /// The state `[position, velocity per second]`.
    pub fn state(&self) -> [f64; 2] {
        self.x
    }

    /// The mode.
    pub fn mode(&self) -> BendingMode {
        self.mode
    }

    /// Back to rest.
    pub fn reset(&mut self) {
        self.x = [0.0; 2];
    }

    /// At rest at position `x` (a constant input `x` held for long).
    pub fn settle_at(&mut self, x: f64) {
        self.x = [x, 0.0];
    }

    /// Low-frequency group delay of the discrete block [samples], from its transfer function
    /// `(n0 + n1 z⁻¹) / (1 + d1 z⁻¹ + d2 z⁻²)`.
    pub(crate) fn dc_delay_samples(&self) -> f64 {
        let [[p11, p12], [p21, p22]] = self.phi;
        let [g1, g2] = self.gam;
        let (n0, n1) = (g1, p12 * g2 - p22 * g1);
        let (d1, d2) = (-(p11 + p22), p11 * p22 - p12 * p21);
        n1 / (n0 + n1) - (d1 + 2.0 * d2) / (1.0 + d1 + d2)
    }
}

/// Exact ZOH discretization `(Φ, Γ)` of the bending mode with state `[position, velocity]`.
fn bending_zoh(mode: &BendingMode, ts_s: f64) -> ([[f64; 2]; 2], [f64; 2]) {
    let w = mode.omega_n();
    let z = mode.damping;
    let wd = mode.omega_d();
    let e = math::exp(-z * w * ts_s);
    let (s, c) = math::sin_cos(wd * ts_s);
    let p11 = e * (c + z * w / wd * s);
    let p12 = e * s / wd;
    let p21 = -w * w * e * s / wd;
    let p22 = e * (c - z * w / wd * s);
    // Γ = A⁻¹(Φ − I)B with B = [0, ω²]ᵀ.
    ([[p11, p12], [p21, p22]], [1.0 - p22 - 2.0 * z * w * p12, w * w * p12])
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Classic RK4 of `ẋ = f(x)` over `t` in `n` sub-steps.
    fn rk4<const N: usize>(mut x: [f64; N], t: f64, n: usize, f: impl Fn(&[f64; N]) -> [f64; N]) -> [f64; N] {
        let h = t / n as f64;
        let add = |a: &[f64; N], b: &[f64; N], s: f64| core::array::from_fn(|i| a[i] + s * b[i]);
        for _ in 0..n {
            let k1 = f(&x);
            let k2 = f(&add(&x, &k1, h / 2.0));
            let k3 = f(&add(&x, &k2, h / 2.0));
            let k4 = f(&add(&x, &k3, h));
            x = core::array::from_fn(|i| x[i] + h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]));
        }
        x
    }

    #[test]
    fn errors_name_the_parameter() {
        let name = |e: ParameterError| alloc::format!("{e}");
        assert!(name(Creep::new(&[CreepMode { k_um_per_v: 0.1, tau_s: 0.0 }], 1e-3).unwrap_err())
            .starts_with("creep.tau_s"));
        assert!(name(Creep::new(&[CreepMode { k_um_per_v: f64::NAN, tau_s: 1.0 }], 1e-3).unwrap_err())
            .starts_with("creep.k_um_per_v"));
        assert!(name(Lag::new(-1.0, 1e-3).unwrap_err()).starts_with("lag_tau_s"));
        assert!(name(Lag::new(1.0, 0.0).unwrap_err()).starts_with("ts_s"));
        let bad = BendingMode { freq_hz: 800.0, damping: 1.0 };
        assert!(name(Bending::new(bad, 1e-4).unwrap_err()).starts_with("bending.damping"));
        let bad = BendingMode { freq_hz: f64::INFINITY, damping: 0.1 };
        assert!(name(Bending::new(bad, 1e-4).unwrap_err()).starts_with("bending.freq_hz"));
    }

    #[test]
    fn creep_output_is_free_response_plus_input_gain() {
        let modes = [CreepMode { k_um_per_v: 0.03, tau_s: 0.5 }, CreepMode { k_um_per_v: 0.01, tau_s: 20.0 }];
        let mut c = Creep::new(&modes, 1e-2).unwrap();
        for k in 0..500 {
            let u = 40.0 * math::sin(f64::from(k) * 0.05);
            let predicted = c.free_response_um() + c.input_gain_um_per_v() * u;
            let y = c.step(u);
            assert!((y - predicted).abs() <= 1e-14 * y.abs().max(1.0));
            assert!((c.output_um() - y).abs() <= 1e-15);
        }
        assert!((c.dc_gain_um_per_v() - 0.04).abs() < 1e-15);
    }

    #[test]
    fn bending_delay_matches_a_slow_ramp() {
        // Fed a slow ramp, the output settles to the ramp delayed by the block's DC delay.
        let ts = 1e-4;
        let mut b = Bending::new(BendingMode { freq_hz: 800.0, damping: 0.3 }, ts).unwrap();
        let mut y = 0.0;
        let n = 20_000;
        for k in 0..n {
            y = b.step(f64::from(k));
        }
        let lag = f64::from(n - 1) - y;
        assert!((lag - b.dc_delay_samples()).abs() < 1e-6, "{lag} vs {}", b.dc_delay_samples());
    }

    proptest! {
        #[test]
        fn creep_agrees_with_fine_substepping(k in 0.0f64..0.1, tau in 1e-3f64..100.0, ts in 1e-5f64..1.0, u in proptest::collection::vec(-80.0f64..80.0, 1..20)) {
            let mut c = Creep::new(&[CreepMode { k_um_per_v: k, tau_s: tau }], ts).unwrap();
            let mut x = [0.0];
            for &uk in &u {
                let y = c.step(uk);
                x = rk4(x, ts, 2000, |x| [(k * uk - x[0]) / tau]);
                prop_assert!((y - x[0]).abs() <= 1e-9 * (k * 80.0).max(1e-12), "{} vs {}", y, x[0]);
            }
        }

        #[test]
        fn lag_agrees_with_fine_substepping(tau in 1e-4f64..1.0, ts in 1e-6f64..1e-2, u in proptest::collection::vec(-80.0f64..80.0, 1..20)) {
            let mut lag = Lag::new(tau, ts).unwrap();
            let mut x = [0.0];
            for &uk in &u {
                let y = lag.step(uk);
                // Fine enough for RK4 when ts ≫ τ too: at least 200 sub-steps per τ.
                let n = ((ts / tau * 200.0).ceil() as usize).max(2000);
                x = rk4(x, ts, n, |x| [(uk - x[0]) / tau]);
                prop_assert!((y - x[0]).abs() <= 1e-8, "{} vs {}", y, x[0]);
            }
        }

        #[test]
        fn bending_agrees_with_fine_substepping(f in 10.0f64..5000.0, zeta in 0.005f64..0.9, fs_per_f in 4.0f64..200.0, u in proptest::collection::vec(-10.0f64..10.0, 1..20)) {
            let mode = BendingMode { freq_hz: f, damping: zeta };
            let ts = 1.0 / (f * fs_per_f);
            let mut b = Bending::new(mode, ts).unwrap();
            let w = mode.omega_n();
            let mut x = [0.0, 0.0];
            for &uk in &u {
                let y = b.step(uk);
                x = rk4(x, ts, 400, |x| [x[1], w * w * (uk - x[0]) - 2.0 * zeta * w * x[1]]);
                prop_assert!((y - x[0]).abs() <= 1e-8 * 20.0 / zeta, "{} vs {}", y, x[0]);
                prop_assert!((b.state()[1] - x[1]).abs() <= 1e-8 * w * 20.0 / zeta);
            }
        }

        #[test]
        fn set_period_keeps_state_and_matches_substeps(tau in 1e-3f64..10.0, ts in 1e-4f64..1e-1, u in -80.0f64..80.0) {
            // One period of ts equals ten of ts/10 (exact discretizations compose).
            let modes = [CreepMode { k_um_per_v: 0.05, tau_s: tau }];
            let (mut coarse, mut fine) = (Creep::new(&modes, ts).unwrap(), Creep::new(&modes, ts).unwrap());
            coarse.step(u);
            fine.step(u);
            fine.set_period(ts / 10.0).unwrap();
            let yc = coarse.step(-u);
            let mut yf = 0.0;
            for _ in 0..10 {
                yf = fine.step(-u);
            }
            prop_assert!((yc - yf).abs() <= 1e-12 * 4.0);
        }
    }
}
