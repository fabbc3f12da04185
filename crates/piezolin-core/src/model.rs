//! The complete actuator model: static hysteresis and creep, then the linear dynamics and the
//! dead time.
//!
//! ```text
//! y = D(s)·G(s)·[ S(φ(U)) + Cr(s)·U ],   G = lag · bending (unit DC gain),   Cr = Σ k_i/(τ_i s + 1)
//! ```
//!
//! `S` is one of the hysteresis families ([`HysteresisParams`]; for the paper's Bouc-Wen
//! `S = dp·U − h(U)`), `φ` an optional polynomial input map for the field-dependent gain
//! ([`InputMap`]), and `D(s) = e^(−s·Td)` a pure delay (`dead_time_s`).
//!
//! This is docs/design.md §7's Hammerstein form, chosen over `y = G·[dp·U − h] + Cr·U` because the
//! creep then sits beside the hysteresis inside the static part, so the compensator inverts
//! `G` with a linear prefilter and solves hysteresis and creep together in-sample
//! (`(dp + Σ(1 − a_i)k_i)·U − h(U) = v − Σ a_i x_i`) with nothing left over. It is also the
//! physics: creep is a slow drift of the piezo's strain, and that strain is what drives the
//! cantilever's mechanics. The simulated plant (`piezolin-sim`) uses this same structure.
//!
//! The two forms differ only by `(1 − G)·Cr·U`, which is below a nanometre for creep modes
//! slower than the dynamics by a few decades.
//!
//! The dead time sits at the output: a pure delay commutes with every block here, and so
//! placed it never delays the compensator's static state (see `dead_time.rs`).

use alloc::vec::Vec;

use crate::boucwen::BoucWenParams;
use crate::dead_time::{DeadTime, Last, MAX_STEPS};
use crate::error::{InputError, ParameterError};
use crate::hysteresis::{Hysteresis, HysteresisParams};
use crate::input_map::InputMap;
use crate::linear::{require, Bending, BendingMode, Creep, CreepMode, Lag};

/// Everything that defines a [`Model`]. Parts other than the hysteresis are optional; a
/// hysteresis with `A = 0` is a plain linear gain `dp`.
///
/// ```
/// use piezolin_core::{BendingMode, BoucWenParams, ModelParams};
/// let full = ModelParams {
///     lag_tau_s: Some(1e-3),
///     bending: Some(BendingMode { freq_hz: 800.0, damping: 0.02 }),
///     dead_time_s: 150e-6,
///     ..ModelParams::hysteresis_only(BoucWenParams::PAPER)
/// };
/// assert!(full.creep.is_empty());
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct ModelParams {
    /// The static hysteresis (with the piezo coefficient): one of the families.
    pub hysteresis: HysteresisParams,
    /// Creep modes (empty: none).
    pub creep: Vec<CreepMode>,
    /// First-order lag time constant [s], finite and `≥ 0` (`None` or `0`: none).
    pub lag_tau_s: Option<f64>,
    /// The first bending mode (`None`: none).
    pub bending: Option<BendingMode>,
    /// The field-dependent gain: a polynomial map of the voltage in front of the hysteresis
    /// (`None`: the identity). It must rise over `voltage_range_v`.
    pub input_map: Option<InputMap>,
    /// Pure delay of the output [s], finite and `≥ 0` (0: none), at most 65 536 samples.
    pub dead_time_s: f64,
    /// The voltages the model is valid for [V], `(lo, hi)` with `lo < hi` (ends may be
    /// infinite; default ±[`BoucWenParams::RANGE_V`]): the generalized Bouc-Wen's state must
    /// stay bounded and the input map rise over it (the signs of `U` it reaches decide which
    /// branches of an asymmetric loop exist).
    pub voltage_range_v: (f64, f64),
}

impl ModelParams {
    /// Hysteresis only: the model is then exactly the hysteresis ([`BoucWen`](crate::BoucWen) for the
    /// paper's model).
    pub fn hysteresis_only(hysteresis: impl Into<HysteresisParams>) -> Self {
        Self {
            hysteresis: hysteresis.into(),
            creep: Vec::new(),
            lag_tau_s: None,
            bending: None,
            input_map: None,
            dead_time_s: 0.0,
            voltage_range_v: (-BoucWenParams::RANGE_V, BoucWenParams::RANGE_V),
        }
    }
}

/// The linear part after the static one: lag, bending mode and dead time, exact for a held
/// input; the model's and the complete compensator's copy of the actuator's dynamics.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Dynamics {
    pub(crate) lag: Option<Lag>,
    pub(crate) bending: Option<Bending>,
    pub(crate) dead_time: Option<DeadTime>,
}

impl Dynamics {
    fn new(params: &ModelParams, ts_s: f64) -> Result<Self, ParameterError> {
        Self::from_parts(params.lag_tau_s, params.bending, params.dead_time_s, ts_s)
    }

    /// The lag (`None` or 0: none), the bending mode and the dead time [s] at rest, for sample
    /// period `ts_s` [s]; errors name `lag_tau_s`, `bending.*` or `dead_time_s`.
    pub(crate) fn from_parts(
        lag_tau_s: Option<f64>,
        bending: Option<BendingMode>,
        dead_time_s: f64,
        ts_s: f64,
    ) -> Result<Self, ParameterError> {
        let lag = match lag_tau_s {
            Some(tau) => {
                let lag = Lag::new(tau, ts_s)?;
                (tau > 0.0).then_some(lag)
            }
            None => None,
        };
        let bending = bending.map(|b| Bending::new(b, ts_s)).transpose()?;
        let td = dead_time_s;
        require(td.is_finite() && td >= 0.0, "dead_time_s", td, "finite and >= 0 s")?;
        require(td / ts_s <= (MAX_STEPS - 2) as f64, "dead_time_s", td, "at most 65 534 sample periods")?;
        let dead_time = (td > 0.0).then(|| {
            let last = match (&bending, &lag) {
                (Some(b), _) => Last::Bending(b.clone()),
                (None, Some(l)) => Last::Lag(l.clone()),
                (None, None) => Last::Held,
            };
            DeadTime::new(td, ts_s, last)
        });
        Ok(Self { lag, bending, dead_time })
    }

    fn set_period(&mut self, ts_s: f64) -> Result<(), ParameterError> {
        if let Some(l) = &mut self.lag {
            l.set_period(ts_s)?;
        }
        if let Some(b) = &mut self.bending {
            b.set_period(ts_s)?;
        }
        if let Some(d) = &mut self.dead_time {
            d.set_period(ts_s);
        }
        Ok(())
    }

    pub(crate) fn reset(&mut self) {
        if let Some(l) = &mut self.lag {
            l.reset();
        }
        if let Some(b) = &mut self.bending {
            b.reset();
        }
        if let Some(d) = &mut self.dead_time {
            d.reset();
        }
    }

    /// At rest at output `x` [µm]: the input `x` held for long (the lag at `x`, the mode
    /// settled there, the delay line full of it).
    pub(crate) fn settle_at(&mut self, x: f64) {
        let mut start = [x, 0.0];
        if let Some(l) = &mut self.lag {
            l.set_output(x);
        }
        if let Some(b) = &mut self.bending {
            b.settle_at(x);
            start = b.state();
        }
        if let Some(d) = &mut self.dead_time {
            d.settle_at(start, x);
        }
    }

    /// The dead time's low-frequency delay [samples] (0 without one).
    pub(crate) fn dead_time_samples(&self) -> f64 {
        self.dead_time.as_ref().map_or(0.0, DeadTime::delay_samples)
    }

    /// `x` [µm], the static part's output, held for one period: the output at its end.
    #[inline]
    pub(crate) fn step(&mut self, x: f64) -> f64 {
        let Some(d) = &mut self.dead_time else {
            let mut y = x;
            if let Some(l) = &mut self.lag {
                y = l.step(y);
            }
            if let Some(b) = &mut self.bending {
                y = b.step(y);
            }
            return y;
        };
        // The last block's state before the step and the input it holds, for the delay.
        let (mut y, mut start, mut held) = (x, [0.0; 2], x);
        if let Some(l) = &mut self.lag {
            (start, held) = ([l.output(), 0.0], y);
            y = l.step(y);
        }
        if let Some(b) = &mut self.bending {
            (start, held) = (b.state(), y);
            y = b.step(y);
        }
        d.push(start, held, y)
    }
}

/// The actuator model with its state, discretized for a sample rate.
///
/// Each [`Model::step`] holds the voltage for one sample period and returns the displacement
/// at its end. With hysteresis only, `step` returns exactly what [`BoucWen::step`](crate::BoucWen::step)
/// returns.
///
/// ```
/// use piezolin_core::{BoucWenParams, CreepMode, Model, ModelParams};
/// let params = ModelParams {
///     creep: vec![CreepMode { k_um_per_v: 0.032, tau_s: 5.0 }],
///     lag_tau_s: Some(1e-3),
///     ..ModelParams::hysteresis_only(BoucWenParams::PAPER)
/// };
/// let mut m = Model::new(params, 1000.0).unwrap();
/// let u = vec![50.0; 60_000]; // 50 V held for a minute
/// let mut y = vec![0.0; u.len()];
/// m.simulate_into(&u, 1000.0, &mut y).unwrap();
/// // creep k·U = 1.6 µm in all, 0.29 µm of it after the first second
/// assert!((y[59_999] - y[999] - 1.6 * (-0.2f64).exp()).abs() < 1e-3);
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct Model {
    params: ModelParams,
    hysteresis: Hysteresis,
    creep: Option<Creep>,
    dynamics: Dynamics,
    ts_s: f64,
    y_um: f64,
}

impl Model {
    /// A model at rest for sample rate `fs_hz` (finite, `> 0`). Errors name the bad parameter
    /// or, for a hysteresis not bounded over `voltage_range_v` or an input map not rising
    /// there, the condition.
    pub fn new(params: ModelParams, fs_hz: f64) -> Result<Self, ParameterError> {
        require(fs_hz.is_finite() && fs_hz > 0.0, "fs_hz", fs_hz, "finite and > 0 Hz")?;
        let ts_s = 1.0 / fs_hz;
        let hysteresis = Hysteresis::new(&params.hysteresis, params.input_map, params.voltage_range_v)?;
        let creep = if params.creep.is_empty() { None } else { Some(Creep::new(&params.creep, ts_s)?) };
        let dynamics = Dynamics::new(&params, ts_s)?;
        Ok(Self { params, hysteresis, creep, dynamics, ts_s, y_um: 0.0 })
    }

    /// The parameters.
    pub fn params(&self) -> &ModelParams {
        &self.params
    }

    /// The sample period [s].
    pub fn period_s(&self) -> f64 {
        self.ts_s
    }

    /// The sample rate [Hz].
    pub fn fs_hz(&self) -> f64 {
        1.0 / self.ts_s
    }

    /// The hysteresis part with its state.
    pub fn hysteresis(&self) -> &Hysteresis {
        &self.hysteresis
    }

    /// The creep part with its state, if any.
    pub fn creep(&self) -> Option<&Creep> {
        self.creep.as_ref()
    }

    /// The lag with its state, if any.
    pub fn lag(&self) -> Option<&Lag> {
        self.dynamics.lag.as_ref()
    }

    /// The bending mode with its state, if any.
    pub fn bending(&self) -> Option<&Bending> {
        self.dynamics.bending.as_ref()
    }

    /// The dead time [s] (0: none).
    pub fn dead_time_s(&self) -> f64 {
        self.dynamics.dead_time.as_ref().map_or(0.0, DeadTime::delay_s)
    }

    /// The last applied voltage [V].
    pub fn u(&self) -> f64 {
        self.hysteresis.u()
    }

    /// The displacement [µm] at the end of the last step.
    pub fn y(&self) -> f64 {
        self.y_um
    }

    /// Re-discretizes for sample period `ts_s` [s] (finite, `> 0`), keeping the state (the
    /// dead time stays exact across the change).
    pub fn set_period(&mut self, ts_s: f64) -> Result<(), ParameterError> {
        require(ts_s.is_finite() && ts_s > 0.0, "ts_s", ts_s, "finite and > 0 s")?;
        if let Some(c) = &mut self.creep {
            c.set_period(ts_s)?;
        }
        self.dynamics.set_period(ts_s)?;
        self.ts_s = ts_s;
        Ok(())
    }

    /// Back to rest.
    pub fn reset(&mut self) {
        self.hysteresis.reset();
        if let Some(c) = &mut self.creep {
            c.reset();
        }
        self.dynamics.reset();
        self.y_um = 0.0;
    }

    /// Holds `u_v` [V] for one sample period; returns the displacement [µm] at its end.
    /// A non-finite `u_v` leaves the state unchanged and returns NaN.
    #[inline]
    pub fn step(&mut self, u_v: f64) -> f64 {
        if !u_v.is_finite() {
            return f64::NAN;
        }
        let mut x = self.hysteresis.step(u_v);
        if let Some(c) = &mut self.creep {
            x += c.step(u_v);
        }
        self.y_um = self.dynamics.step(x);
        self.y_um
    }

    /// A model from its parts (the compensator's copies), with output `y_um`.
    pub(crate) fn from_parts(
        params: ModelParams,
        hysteresis: Hysteresis,
        creep: Option<Creep>,
        dynamics: Dynamics,
        ts_s: f64,
        y_um: f64,
    ) -> Self {
        Self { params, hysteresis, creep, dynamics, ts_s, y_um }
    }

    /// The dynamics with their state (for the compensator's copy).
    pub(crate) fn dynamics(&self) -> &Dynamics {
        &self.dynamics
    }

    /// Runs the model over `u` [V] sampled at `fs_hz` (re-discretizing if the rate changed),
    /// writing displacements [µm] into `y`. Refuses mismatched lengths and a bad rate.
    pub fn simulate_into(&mut self, u: &[f64], fs_hz: f64, y: &mut [f64]) -> Result<(), InputError> {
        crate::error::check_same_len("u", u, "y", y)?;
        if !(fs_hz.is_finite() && fs_hz > 0.0) {
            return Err(InputError::OutOfRange { name: "fs_hz", value: fs_hz, expected: "finite and > 0 Hz" });
        }
        if 1.0 / fs_hz != self.ts_s {
            // Cannot fail: the period is finite and positive.
            let _ = self.set_period(1.0 / fs_hz);
        }
        for (yk, &uk) in y.iter_mut().zip(u) {
            *yk = self.step(uk);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::boucwen::BoucWen;
    use crate::testutil::sine;

    #[test]
    fn hysteresis_only_is_exactly_boucwen() {
        let mut m = Model::new(ModelParams::hysteresis_only(BoucWenParams::PAPER), 1000.0).unwrap();
        let mut bw = BoucWen::new(BoucWenParams::PAPER).unwrap();
        for u in sine(80.0, 3.0, 1000.0, 2000) {
            assert_eq!(m.step(u).to_bits(), bw.step(u).to_bits());
        }
    }

    #[test]
    fn lag_zero_is_none_and_bad_values_are_named() {
        let p = ModelParams { lag_tau_s: Some(0.0), ..ModelParams::hysteresis_only(BoucWenParams::PAPER) };
        assert!(Model::new(p, 1e3).unwrap().lag().is_none());
        let p = ModelParams { lag_tau_s: Some(-1.0), ..ModelParams::hysteresis_only(BoucWenParams::PAPER) };
        assert!(alloc::format!("{}", Model::new(p, 1e3).unwrap_err()).starts_with("lag_tau_s"));
        let p = ModelParams::hysteresis_only(BoucWenParams::PAPER);
        assert!(alloc::format!("{}", Model::new(p, 0.0).unwrap_err()).starts_with("fs_hz"));
        let mut m = Model::new(ModelParams::hysteresis_only(BoucWenParams::PAPER), 1e3).unwrap();
        assert!(matches!(
            m.simulate_into(&[1.0], f64::NAN, &mut [0.0]),
            Err(InputError::OutOfRange { name: "fs_hz", .. })
        ));
        assert!(matches!(m.simulate_into(&[1.0], 1e3, &mut []), Err(InputError::LengthMismatch { .. })));
    }

    #[test]
    fn parts_add_as_the_structure_says() {
        // Creep and lag by hand against the model.
        let params = ModelParams {
            creep: alloc::vec![CreepMode { k_um_per_v: 0.05, tau_s: 0.2 }],
            lag_tau_s: Some(2e-3),
            ..ModelParams::hysteresis_only(BoucWenParams::PAPER)
        };
        let mut m = Model::new(params, 2000.0).unwrap();
        let mut bw = BoucWen::new(BoucWenParams::PAPER).unwrap();
        let mut creep = Creep::new(&[CreepMode { k_um_per_v: 0.05, tau_s: 0.2 }], 5e-4).unwrap();
        let mut lag = Lag::new(2e-3, 5e-4).unwrap();
        for u in sine(70.0, 2.0, 2000.0, 3000) {
            let want = lag.step(bw.step(u) + creep.step(u));
            assert!((m.step(u) - want).abs() < 1e-12);
        }
    }
}
