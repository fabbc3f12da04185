//! The complete open-loop compensator for a [`Model`]: hysteresis, creep and dynamics.
//!
//! Per sample, for a reference `yr` [µm]:
//!
//! 1. **Prefilter** `v = P·yr`, `P ≈ G⁻¹` within the actuator's limits:
//!    - a centred moving average of the reference ([`Smoother`], `N` samples, about half the
//!      model's lag), then the exact discrete inverse of the model's lag, `v = (w − a·ŷ)/(1 −
//!      a)` with `ŷ` the model's lag state. The average bounds the voltage a step asks (a
//!      ramp over `N` samples instead of a jump: about `(1 + τ/(N·ts))·Δ` instead of
//!      `Δ/(1 − a)`), and being symmetric it delays every frequency by the same whole
//!      `(N − 1)/2` samples, which preview removes: it draws no loop. (A first-order pole in
//!      its place, the lead `(τs + 1)/(τf s + 1)`, leaves a phase that is not a delay, and
//!      wider 50 Hz loops: bench/README.md, "Random actuators".) `smoothing_s = 0` inverts
//!      the lag exactly. Since `ŷ` advances with
//!      the voltage actually applied, a clipped sample is caught up on the next ones instead
//!      of winding up.
//!    - for the bending mode, discrete-time **ZVD input shaping** ([`Shaper`]). Measured on
//!      a 10 µm step commanded in one sample (paper hysteresis, 1 ms lag, 800 Hz mode with
//!      ζ = 0.02, 10 kHz, the default 5-sample average; residual peak-to-peak from 5 ms on,
//!      in % of the step): unshaped 66 %; ZV 0.0 % with the exact frequency, 11.6 % / 9.3 %
//!      with it 10 % low / high; ZVD 0.0 % exact, 2.1 % / 1.4 % at ±10 %. ZVD is the default: it
//!      alone meets the ±10 % goal (≤ 5 %), for twice ZV's delay (one damped period instead
//!      of half, ~0.63 ms of low-frequency delay at 800 Hz, which preview removes). An
//!      inverse-dynamics biquad or a notch would avoid the delay by cancelling the poles,
//!      but a single cancelling zero pair has ZV's first-order sensitivity to the frequency,
//!      and cancelling a mode with ζ = 0.02 asks for large voltage excursions; neither was
//!      measured here. (Test
//!      `residual_vibration_of_a_10um_step` recomputes these figures.)
//! 2. **Inverse multiplicative structure for hysteresis and creep**, solved in-sample:
//!    `U = (v + h(U) − Σ x_i(U))/dp`, where each creep state's update with the new `U`,
//!    `x_i(U) = a_i·x_i + (1 − a_i)·k_i·U`, is part of the solve. It reads
//!    `(dp + K)·U − h(U) = v − Σ a_i x_i` with `K = Σ (1 − a_i)·k_i`, which is the hysteresis
//!    compensator's own equation with `dp + K` for `dp`: the same [`Compensator`] solves it.
//!    For the other hysteresis families, or behind an input map, the equation is
//!    `S(φ(U)) + K·U = v − Σ a_i x_i` and the family's own in-sample solve
//!    ([`HysteresisCompensator`]) takes it; the paper's model without a map keeps the path
//!    above, bit for bit.
//!
//! **Stability of the creep inverse.** The inverse of `dp + Cr(s)` is stable when its zeros
//! are in the left half-plane; with every `k_i ≥ 0`, `dp + Cr(s)` is positive-real and so is
//! its inverse. Construction refuses a negative gain ([`ParameterError::CreepNotInvertible`]).
//!
//! **Delay and preview.** Shaping, the moving average and the model's dead time delay the output:
//! the compensated actuator follows the reference [`ModelCompensator::delay_s`] late (a 0.8 ms
//! delay is 5.5° at 20 Hz). The dead time is reported, not inverted. For references known in advance, [`ModelCompensator::compensate_preview_into`]
//! evaluates the reference that many samples ahead, so the output is on time; a live
//! reference gets the causal [`ModelCompensator::step`] and this delay.
//!
//! **Clipping.** The voltage is clipped to `[u_min, u_max]` and the model's hysteresis, creep,
//! lag and bending states advance with the voltage applied.

use crate::boucwen::{BoucWen, BoucWenParams};
use crate::compensator::{Compensator, StepFlags};
use crate::equalizer::Equalizer;
use crate::error::ParameterError;
use crate::hysteresis::Hysteresis;
use crate::hysteresis_compensator::HysteresisCompensator;
use crate::linear::{BendingMode, Creep};
use crate::model::{Dynamics, Model, ModelParams};
use crate::shaper::{Shaper, ShaperKind};
use crate::smoother::Smoother;

/// The shortest moving average [s] behind a lag, by default: under it a short lag's inverse
/// hands a reference step to the amplifier within a sample or two, faster than it slews. On
/// three random actuators with 0.24–0.38 ms lags at 10 kHz, half the lag (a single sample: no
/// average) left 50 Hz sines started at once 1.1–2.4 % wide loops, and 20 µm steps still 1 %
/// off after 60 ms, through the simulated amplifier's 100 kV/s; 3 samples, 0.11–0.34 % and
/// settled within 1.2 ms.
pub const MIN_SMOOTHING_S: f64 = 0.3e-3;

/// How the prefilter inverts the model's dynamics.
///
/// ```
/// use piezolin_core::{BoucWenParams, Model, ModelCompensator, ModelParams, PrefilterOptions};
/// let params = ModelParams { lag_tau_s: Some(1e-3), ..ModelParams::hysteresis_only(BoucWenParams::PAPER) };
/// let model = Model::new(params, 10_000.0).unwrap();
/// // The default moving average (5 samples, half the 1 ms lag) delays the output by 2 samples ...
/// let soft = ModelCompensator::new(&model, -80.0, 80.0, PrefilterOptions::default()).unwrap();
/// assert_eq!(soft.delay_samples(), 2);
/// // ... smoothing_s = 0 inverts the lag exactly, asking ~10× the step for one sample.
/// let exact = PrefilterOptions { smoothing_s: Some(0.0), ..PrefilterOptions::default() };
/// assert_eq!(ModelCompensator::new(&model, -80.0, 80.0, exact).unwrap().delay_samples(), 0);
/// ```
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PrefilterOptions {
    /// The window [s] of the reference's moving average before the lag's inverse
    /// ([`Smoother::for_window`]: the odd number of samples nearest to it), finite, `0..=1`
    /// s; `None`: half the model's lag, at least [`MIN_SMOOTHING_S`] and at most 1 s (no lag:
    /// none). `0` inverts the lag exactly.
    pub smoothing_s: Option<f64>,
    /// The shaper for the bending mode (used only when the model has one).
    pub shaper: ShaperKind,
    /// Flatten the gain the moving average, the shaper and the bending mode leave on sines
    /// ([`Equalizer`]): a 50 Hz sine behind a 420 Hz mode at 10 kHz comes out 0.2 % short
    /// instead of 2 %, for a step that dips before and overshoots after by about 2.8 % and a
    /// longer delay (preview removes it). For sines and scans; off by default (steps).
    pub flat_gain: bool,
}

impl Default for PrefilterOptions {
    fn default() -> Self {
        Self { smoothing_s: None, shaper: ShaperKind::Zvd, flat_gain: false }
    }
}

/// The in-sample solve of `S(φ(U)) + K·U = v − Σ a_i·x_i`.
#[derive(Debug, Clone, PartialEq)]
enum Solver {
    /// The paper's Bouc-Wen without an input map: the hysteresis compensator around a copy of
    /// the model with `dp + K` for `dp`, as before the families (bit for bit); `dp` the
    /// model's own [µm/V].
    Paper { comp: Compensator, dp: f64 },
    /// Any other family, or an input map: the family's own solve, with `K` beside it.
    Family(HysteresisCompensator),
}

impl Solver {
    #[inline]
    fn step_limited(&mut self, t_um: f64, limit: impl FnOnce(f64) -> f64) -> (f64, StepFlags) {
        match self {
            Self::Paper { comp: c, .. } => c.step_limited(t_um, limit),
            Self::Family(c) => c.step_limited(t_um, limit),
        }
    }

    fn apply(&mut self, u_v: f64) {
        match self {
            Self::Paper { comp: c, .. } => c.apply(u_v),
            Self::Family(c) => c.apply(u_v),
        }
    }

    fn u(&self) -> f64 {
        match self {
            Self::Paper { comp: c, .. } => c.model().u(),
            Self::Family(c) => c.hysteresis().u(),
        }
    }

    /// The static output `S(φ(U))` [µm] for the state committed last at `u_v` [V] (the
    /// paper's solver carries `dp + K`: its output is not the model's).
    #[inline]
    fn static_um(&self, u_v: f64) -> f64 {
        match self {
            Self::Paper { comp, dp } => dp * u_v - comp.model().h(),
            Self::Family(c) => c.hysteresis().y(),
        }
    }
}

/// The complete compensator: prefilter, then hysteresis and creep solved in-sample.
///
/// ```
/// use piezolin_core::{BoucWenParams, CreepMode, Model, ModelCompensator, ModelParams, PrefilterOptions};
/// let params = ModelParams {
///     creep: vec![CreepMode { k_um_per_v: 0.03, tau_s: 5.0 }],
///     lag_tau_s: Some(1e-3),
///     ..ModelParams::hysteresis_only(BoucWenParams::PAPER)
/// };
/// let model = Model::new(params, 10_000.0).unwrap();
/// let opts = PrefilterOptions { smoothing_s: Some(0.0), ..PrefilterOptions::default() };
/// let mut comp = ModelCompensator::new(&model, -1e3, 1e3, opts).unwrap();
/// let mut plant = model.clone();
/// for k in 0..20_000 {
///     let yr = 30.0 * (k as f64 * 1e-3).sin();
///     let y = plant.step(comp.step(yr));
///     assert!((y - yr).abs() < 1e-9); // exact: the lag is inverted exactly, creep solved in-sample
/// }
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct ModelCompensator {
    params: ModelParams,
    inner: Solver,
    creep: Option<Creep>,
    /// The model's lag, bending mode and dead time, advanced with what was applied.
    dynamics: Dynamics,
    /// `1/(1 − a)` of the model's lag.
    lag_gain: f64,
    smoother: Smoother,
    shaper: Option<Shaper>,
    /// With [`PrefilterOptions::flat_gain`] only.
    equalizer: Option<Equalizer>,
    ts_s: f64,
    delay_s: f64,
    y_um: f64,
}

impl ModelCompensator {
    /// A compensator for `model` (copied, state included; its sample rate is the
    /// compensator's) and the voltage limits `[u_min_v, u_max_v]` [V]. Refuses a model whose
    /// hysteresis is not invertible within the limits (naming the condition), a negative creep
    /// gain (see the module documentation), a bending mode too fast for the rate, and a bad
    /// `smoothing_s`.
    pub fn new(model: &Model, u_min_v: f64, u_max_v: f64, opts: PrefilterOptions) -> Result<Self, ParameterError> {
        let ts_s = model.period_s();
        let hysteresis = model.hysteresis();
        let paper = hysteresis.as_bouc_wen().filter(|_| hysteresis.input_map().is_none());
        // The hysteresis alone must be invertible within the limits (and they an interval).
        match paper {
            Some(bw) => Compensator::new(bw.clone(), u_min_v, u_max_v, false).map(|_| ())?,
            None => HysteresisCompensator::new(hysteresis.clone(), 0.0, u_min_v, u_max_v).map(|_| ())?,
        }
        for (index, m) in model.params().creep.iter().enumerate() {
            if m.k_um_per_v < 0.0 {
                return Err(ParameterError::CreepNotInvertible { index, k_um_per_v: m.k_um_per_v });
            }
        }
        let creep = model.creep().cloned();
        let k = creep.as_ref().map_or(0.0, Creep::input_gain_um_per_v);
        let inner = match paper {
            Some(bw) => {
                let p = bw.params();
                let mut solver_model = BoucWen::new(BoucWenParams { dp: p.dp + k, ..p })?;
                solver_model.set_state(bw.u(), bw.h())?;
                Solver::Paper { comp: Compensator::new(solver_model, u_min_v, u_max_v, false)?, dp: p.dp }
            }
            None => Solver::Family(HysteresisCompensator::new(hysteresis.clone(), k, u_min_v, u_max_v)?),
        };
        let dynamics = model.dynamics().clone();
        let lag_gain = dynamics.lag.as_ref().map_or(1.0, |l| 1.0 / (1.0 - l.decay()));
        let window_s = opts
            .smoothing_s
            .unwrap_or_else(|| model.lag().map_or(0.0, |l| (0.5 * l.tau_s()).clamp(MIN_SMOOTHING_S, 1.0)));
        let mut smoother = Smoother::for_window(window_s, ts_s)?;
        let mut shaper = dynamics.bending.as_ref().map(|b| Shaper::new(b.mode(), ts_s, opts.shaper)).transpose()?;
        let mut equalizer = opts.flat_gain.then(|| {
            let mode = dynamics.bending.as_ref().map(crate::linear::Bending::mode);
            Equalizer::for_droop(droop_samples2(&smoother, shaper.as_ref(), mode, ts_s))
        });
        // A model handed over in a state: its reference is taken to have been where it is.
        smoother.settle_at(model.y());
        if let Some(s) = &mut shaper {
            s.settle_at(model.y());
        }
        if let Some(e) = &mut equalizer {
            e.settle_at(model.y());
        }
        let mut delay = smoother.delay_samples() as f64;
        if let Some(s) = &shaper {
            delay += s.delay_samples();
        }
        if let Some(e) = &equalizer {
            delay += e.delay_samples() as f64;
        }
        if let Some(b) = &dynamics.bending {
            delay += b.dc_delay_samples();
        }
        delay += dynamics.dead_time_samples();
        Ok(Self {
            params: model.params().clone(),
            inner,
            creep,
            dynamics,
            lag_gain,
            smoother,
            shaper,
            equalizer,
            ts_s,
            delay_s: delay.max(0.0) * ts_s,
            y_um: model.y(),
        })
    }

    /// The model's displacement [µm] for the voltages applied so far: what the actuator does
    /// if the model is right.
    pub fn y(&self) -> f64 {
        self.y_um
    }

    /// A copy of the compensator's model with the state it has reached.
    pub fn model(&self) -> Model {
        let hysteresis = match &self.inner {
            Solver::Paper { comp: c, .. } => {
                let p = self.params.hysteresis.bouc_wen().expect("the paper's solver runs the paper's model");
                let mut h = BoucWen::new(p).expect("validated when the model was built");
                let m = c.model();
                h.set_state(m.u(), m.h()).expect("the solver's state is finite");
                Hysteresis::from(h)
            }
            Solver::Family(c) => c.hysteresis().clone(),
        };
        Model::from_parts(
            self.params.clone(),
            hysteresis,
            self.creep.clone(),
            self.dynamics.clone(),
            self.ts_s,
            self.y_um,
        )
    }

    /// How late the compensated output follows a slow reference [s]: the low-frequency delay
    /// of the moving average, shaper, the bending mode and the model's dead time together (the dead
    /// time is reported, not inverted: preview covers it).
    pub fn delay_s(&self) -> f64 {
        self.delay_s
    }

    /// [`ModelCompensator::delay_s`] rounded to whole samples: the preview distance.
    pub fn delay_samples(&self) -> usize {
        math_round(self.delay_s / self.ts_s)
    }

    /// [`ModelCompensator::delay_s`] rounded up to whole samples: how long a previewed
    /// reference should hold its first value before it begins, so that the output starts
    /// where the reference does instead of jumping to where it is a preview later (the
    /// daemon's lead, `RtLoop::lead_ticks`).
    pub fn lead_samples(&self) -> usize {
        lead_samples(self.delay_s, self.ts_s)
    }

    /// The invertibility margin of the model's hysteresis within the limits [µm/V]: the least
    /// slope of `S(φ(U))` over the states it can reach there (`dp − sup dh/dU` for the paper's
    /// model).
    pub fn margin_um_per_v(&self) -> f64 {
        match &self.inner {
            Solver::Paper { comp, dp } => {
                // The solver carries dp + K; the margin is the hysteresis's own.
                let p = comp.model().params();
                dp - p.max_slope(p.saturation_pow_n().max(p.pows(comp.model().h()).1))
            }
            Solver::Family(c) => c.margin_um_per_v(),
        }
    }

    /// The sample period [s]: the model's.
    pub fn period_s(&self) -> f64 {
        self.ts_s
    }

    /// The voltage applied last [V] (0 at rest).
    pub fn u_v(&self) -> f64 {
        self.inner.u()
    }

    /// Lower voltage limit [V].
    pub fn u_min(&self) -> f64 {
        match &self.inner {
            Solver::Paper { comp: c, .. } => c.u_min(),
            Solver::Family(c) => c.u_min(),
        }
    }

    /// Upper voltage limit [V].
    pub fn u_max(&self) -> f64 {
        match &self.inner {
            Solver::Paper { comp: c, .. } => c.u_max(),
            Solver::Family(c) => c.u_max(),
        }
    }

    /// Non-finite references met so far (each held the last voltage).
    pub fn faults(&self) -> u64 {
        match &self.inner {
            Solver::Paper { comp: c, .. } => c.faults(),
            Solver::Family(c) => c.faults(),
        }
    }

    /// Samples whose voltage was clipped to a limit so far.
    pub fn clipped(&self) -> u64 {
        match &self.inner {
            Solver::Paper { comp: c, .. } => c.clipped(),
            Solver::Family(c) => c.clipped(),
        }
    }

    /// Back to rest (all states, the prefilter's included), counters cleared.
    pub fn reset(&mut self) {
        match &mut self.inner {
            Solver::Paper { comp: c, .. } => c.reset(),
            Solver::Family(c) => c.reset(),
        }
        if let Some(c) = &mut self.creep {
            c.reset();
        }
        self.dynamics.reset();
        self.smoother.settle_at(0.0);
        if let Some(s) = &mut self.shaper {
            s.settle_at(0.0);
        }
        if let Some(e) = &mut self.equalizer {
            e.settle_at(0.0);
        }
        self.y_um = 0.0;
    }

    /// The voltage [V] for reference `yr_um` [µm] (causal: the output follows
    /// [`ModelCompensator::delay_s`] late).
    #[inline]
    pub fn step(&mut self, yr_um: f64) -> f64 {
        self.step_limited(yr_um, |u| u).0
    }

    /// [`ModelCompensator::step`], also saying whether the voltage was clipped or the
    /// reference was a fault.
    #[inline]
    pub fn step_flags(&mut self, yr_um: f64) -> (f64, StepFlags) {
        self.step_limited(yr_um, |u| u)
    }

    /// [`ModelCompensator::step_flags`] with a last say for the caller: `limit` gets the
    /// solved, clipped voltage and returns the one applied (finite, within the limits); every
    /// state advances with it. A non-finite reference holds the last voltage: the model
    /// advances with it (the actuator's creep and lag go on), the prefilter does not.
    #[inline]
    pub fn step_limited(&mut self, yr_um: f64, limit: impl FnOnce(f64) -> f64) -> (f64, StepFlags) {
        if !yr_um.is_finite() {
            let held = self.inner.step_limited(yr_um, limit);
            self.hold(yr_um); // a tick without a new voltage, as a skipped one
            return held;
        }
        let w = self.prefilter(yr_um);
        let v = match &self.dynamics.lag {
            Some(l) => (w - l.decay() * l.output()) * self.lag_gain,
            None => w,
        };
        let free = self.creep.as_ref().map_or(0.0, Creep::free_response_um);
        let (u, flags) = self.inner.step_limited(v - free, limit);
        self.advance_model(u);
        (u, flags)
    }

    /// Applies voltage `u_v` [V] directly (a safe-stop ramp, a hold): the model advances with
    /// it; the prefilter does not. A non-finite voltage is ignored.
    pub fn apply(&mut self, u_v: f64) {
        if u_v.is_finite() {
            self.inner.apply(u_v);
            self.advance_model(u_v);
        }
    }

    /// A tick on which the actuator kept the last voltage (a tick the loop skipped): the
    /// model's creep, lag and bending advance with that voltage, as the actuator's do, and the
    /// prefilter takes `yr_um` [µm], the tick's reference, so that both stay in time with
    /// the ticks (a non-finite `yr_um` leaves the prefilter as it is). Without it every
    /// skipped tick would leave the creep states a tick behind the actuator's, an offset
    /// that lasts as long as the fast creep modes (tens of ms).
    pub fn hold(&mut self, yr_um: f64) {
        if yr_um.is_finite() {
            self.prefilter(yr_um);
        }
        self.advance_model(self.inner.u());
    }

    /// The reference [µm] through the moving average, the shaper and the equalizer, one tick.
    #[inline]
    fn prefilter(&mut self, yr_um: f64) -> f64 {
        let mut w = self.smoother.step(yr_um);
        if let Some(s) = &mut self.shaper {
            w = s.step(w);
        }
        if let Some(e) = &mut self.equalizer {
            w = e.step(w);
        }
        w
    }

    /// Advances creep and the dynamics with the applied `u_v`, whose hysteresis state the
    /// solver has committed.
    #[inline]
    fn advance_model(&mut self, u_v: f64) {
        let mut x = self.inner.static_um(u_v);
        if let Some(c) = &mut self.creep {
            x += c.step(u_v);
        }
        self.y_um = self.dynamics.step(x);
    }

    /// Compensates a reference [µm] causally, writing voltages [V] into `u` (same length).
    pub fn compensate_into(&mut self, yr_um: &[f64], u: &mut [f64]) {
        for (uk, &r) in u.iter_mut().zip(yr_um) {
            *uk = self.step(r);
        }
    }

    /// Compensates a reference known in advance with preview: sample `k` is computed from the
    /// reference at `k + D`, `D` = [`ModelCompensator::delay_s`] in samples (fractional: linear
    /// interpolation between its neighbours; the last sample repeated past the end), so the
    /// actuator's output is on time. Writes voltages [V] into `u`.
    pub fn compensate_preview_into(&mut self, yr_um: &[f64], u: &mut [f64]) {
        self.compensate_preview_limited_into(yr_um, u, |_, u_v| u_v);
    }

    /// [`ModelCompensator::compensate_preview_into`] with the caller's last say on each sample,
    /// as [`ModelCompensator::step_limited`]: `limit(last_v, u_v)` gets the voltage applied on
    /// the sample before and the solved, clipped one, and returns the one applied (an
    /// amplifier's slew rate, say); every state advances with it.
    pub fn compensate_preview_limited_into(
        &mut self,
        yr_um: &[f64],
        u: &mut [f64],
        mut limit: impl FnMut(f64, f64) -> f64,
    ) {
        let ahead = self.delay_s / self.ts_s;
        let whole = crate::math::floor(ahead);
        let (d, frac) = (whole as usize, ahead - whole);
        let end = yr_um.len().saturating_sub(1);
        for (k, uk) in u.iter_mut().enumerate().take(yr_um.len()) {
            let (a, b) = (yr_um[(k + d).min(end)], yr_um[(k + d + 1).min(end)]);
            let before = self.inner.u();
            *uk = self.step_limited(a + frac * (b - a), |u_v| limit(before, u_v)).0;
        }
    }
}

/// A preview of `delay_s` [s] rounded up to whole samples of `period_s` [s], a delay within
/// rounding of a whole number of samples (it is built as samples × period) counted as that
/// number: the lead of [`ModelCompensator::lead_samples`] and of the daemon's loop.
pub fn lead_samples(delay_s: f64, period_s: f64) -> usize {
    crate::math::ceil(delay_s / period_s * (1.0 - 1e-9)).max(0.0) as usize
}

fn math_round(x: f64) -> usize {
    crate::math::round(x).max(0.0) as usize
}

/// `c` [samples²] of the gain `1 − c·ω²` (`ω` [rad/sample], low) that the moving average and
/// the shaper (half their taps' variance) and the bending mode they leave in place (which
/// lifts it by `(1 − 2ζ²)/(ωn·ts)²`) leave between the reference and the actuator.
fn droop_samples2(smoother: &Smoother, shaper: Option<&Shaper>, mode: Option<BendingMode>, ts_s: f64) -> f64 {
    let n = smoother.taps() as f64;
    let mut c = (n * n - 1.0) / 24.0;
    if let Some(s) = shaper {
        let mean = s.delay_samples();
        let var: f64 = s.taps().iter().map(|&(d, w)| w * (d as f64 - mean) * (d as f64 - mean)).sum();
        c += var / 2.0;
    }
    if let Some(m) = mode {
        let wn = m.omega_n() * ts_s;
        c -= (1.0 - 2.0 * m.damping * m.damping) / (wn * wn);
    }
    c
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;
    use crate::linear::{BendingMode, CreepMode};
    use crate::testutil::sine;
    use alloc::vec::Vec;
    use proptest::prelude::*;

    fn full(bending: Option<BendingMode>) -> ModelParams {
        ModelParams {
            creep: alloc::vec![
                CreepMode { k_um_per_v: 0.048, tau_s: 5.0 },
                CreepMode { k_um_per_v: 0.032, tau_s: 50.0 },
            ],
            lag_tau_s: Some(1e-3),
            bending,
            ..ModelParams::hysteresis_only(BoucWenParams::PAPER)
        }
    }

    const MODE: BendingMode = BendingMode { freq_hz: 800.0, damping: 0.02 };

    #[test]
    fn refuses_negative_creep_gain_saying_why() {
        let mut p = full(None);
        p.creep[1].k_um_per_v = -0.01;
        let m = Model::new(p, 1e4).unwrap();
        let e = ModelCompensator::new(&m, -80.0, 80.0, PrefilterOptions::default()).unwrap_err();
        assert_eq!(e, ParameterError::CreepNotInvertible { index: 1, k_um_per_v: -0.01 });
        assert!(alloc::format!("{e}").contains("positive-real"));
    }

    #[test]
    fn refuses_other_bad_setups() {
        let p = ModelParams { hysteresis: BoucWenParams { dp: 0.8, ..BoucWenParams::PAPER }.into(), ..full(None) };
        let m = Model::new(p, 1e4).unwrap();
        assert!(matches!(
            ModelCompensator::new(&m, -80.0, 80.0, PrefilterOptions::default()),
            Err(ParameterError::NotInvertible { .. })
        ));
        let m = Model::new(full(Some(BendingMode { freq_hz: 6000.0, damping: 0.02 })), 1e4).unwrap();
        let e = ModelCompensator::new(&m, -80.0, 80.0, PrefilterOptions::default()).unwrap_err();
        assert!(alloc::format!("{e}").starts_with("bending.freq_hz"));
        let m = Model::new(full(None), 1e4).unwrap();
        let opts = PrefilterOptions { smoothing_s: Some(-1.0), ..PrefilterOptions::default() };
        let e = ModelCompensator::new(&m, -80.0, 80.0, opts).unwrap_err();
        assert!(alloc::format!("{e}").starts_with("smoothing_s"));
        assert!(matches!(
            ModelCompensator::new(&m, 1.0, -1.0, PrefilterOptions::default()),
            Err(ParameterError::Limits { .. })
        ));
    }

    /// Peak-to-peak of `y − 10 µm` from 5 ms after a 10 µm step commanded in one sample, in %
    /// of the step, with the compensator's mode at `design_hz`.
    fn step_residual_percent(design_hz: f64, kind: Option<ShaperKind>) -> f64 {
        let fs = 10_000.0;
        let plant_model = Model::new(full(Some(MODE)), fs).unwrap();
        let design = kind.map(|_| BendingMode { freq_hz: design_hz, ..MODE });
        let comp_model = Model::new(full(design), fs).unwrap();
        let opts = PrefilterOptions { shaper: kind.unwrap_or(ShaperKind::Zvd), ..PrefilterOptions::default() };
        let mut comp = ModelCompensator::new(&comp_model, -80.0, 80.0, opts).unwrap();
        let mut plant = plant_model;
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for k in 0..(0.05 * fs) as usize {
            let y = plant.step(comp.step(10.0));
            if k as f64 >= 0.005 * fs {
                lo = lo.min(y);
                hi = hi.max(y);
            }
        }
        assert_eq!(comp.clipped(), 0);
        (hi - lo) / 10.0 * 100.0
    }

    #[test]
    fn residual_vibration_of_a_10um_step() {
        let none = step_residual_percent(800.0, None);
        let zv: Vec<f64> =
            [800.0, 720.0, 880.0].iter().map(|&f| step_residual_percent(f, Some(ShaperKind::Zv))).collect();
        let zvd: Vec<f64> =
            [800.0, 720.0, 880.0].iter().map(|&f| step_residual_percent(f, Some(ShaperKind::Zvd))).collect();
        std::println!("residual after 5 ms [% of step]: unshaped {none:.2}; ZV {zv:.2?}; ZVD {zvd:.2?}");
        // The goals: ≤ 2 % with the exact mode, ≤ 5 % with it ±10 % off.
        assert!(zvd[0] <= 2.0 && zvd[1] <= 5.0 && zvd[2] <= 5.0, "{zvd:?}");
        assert!(none > zvd[1] && zv[1] > zvd[1] && zv[2] > zvd[2], "{none} {zv:?} {zvd:?}");
    }

    #[test]
    fn preview_puts_the_output_on_time() {
        let fs = 10_000.0;
        let model = Model::new(full(Some(MODE)), fs).unwrap();
        let yr = sine(60.0, 20.0, fs, 20_000);
        let run = |preview: bool| {
            let mut comp = ModelCompensator::new(&model, -1e3, 1e3, PrefilterOptions::default()).unwrap();
            let mut u = alloc::vec![0.0; yr.len()];
            if preview {
                comp.compensate_preview_into(&yr, &mut u);
            } else {
                comp.compensate_into(&yr, &mut u);
            }
            let mut plant = model.clone();
            let mut y = alloc::vec![0.0; yr.len()];
            plant.simulate_into(&u, fs, &mut y).unwrap();
            crate::metrics::phase_lag_deg(&yr[10_000..19_500], &y[10_000..19_500], fs, 20.0).unwrap()
        };
        let comp = ModelCompensator::new(&model, -1e3, 1e3, PrefilterOptions::default()).unwrap();
        let causal = run(false);
        let expected = 360.0 * 20.0 * comp.delay_s();
        assert!((causal - expected).abs() < 0.05, "{causal} vs {expected}");
        let previewed = run(true);
        assert!(previewed.abs() < 0.01, "{previewed}");
    }

    #[test]
    fn a_reference_led_in_by_lead_samples_starts_without_a_jump() {
        // A 20 Hz sine started at phase 0: previewed as it is, the first voltage is computed
        // from the sine a preview on, a jump from rest; begun after `lead_samples` of its
        // first value, the voltage leaves rest in steps a quarter of that (4.1 V against 1.05 V
        // here: the lag's inverse still steepens the sine's kink at its start).
        let fs = 10_000.0;
        let model = Model::new(full(Some(MODE)), fs).unwrap();
        let comp = ModelCompensator::new(&model, -1e3, 1e3, PrefilterOptions::default()).unwrap();
        let lead = comp.lead_samples();
        assert!(lead > 0);
        // A delay of whole samples (as the shaper's and the average's are built) is that many,
        // not one more for the rounding of samples × period.
        assert_eq!(lead_samples(13.0 * 1e-4, 1e-4), 13);
        assert_eq!(lead_samples(13.000_01 * 1e-4, 1e-4), 14);
        assert_eq!(lead_samples(0.0, 1e-4), 0);
        let yr = sine(40.0, 20.0, fs, 2_000);
        let largest_step = |led: bool| {
            let input: Vec<f64> =
                if led { core::iter::repeat_n(yr[0], lead).chain(yr.iter().copied()).collect() } else { yr.clone() };
            let mut u = alloc::vec![0.0; input.len()];
            comp.clone().compensate_preview_into(&input, &mut u);
            // From rest (0 V) over the first 5 ms.
            core::iter::once(0.0)
                .chain(u[..50].iter().copied())
                .collect::<Vec<f64>>()
                .windows(2)
                .map(|w| (w[1] - w[0]).abs())
                .fold(0.0, f64::max)
        };
        let (jumped, led) = (largest_step(false), largest_step(true));
        assert!(jumped > 3.0 * led, "largest voltage step led in {led} V, at once {jumped} V");
    }

    #[test]
    fn flat_gain_takes_the_prefilters_droop_off_a_50_hz_sine() {
        // The complaint: a 50 Hz sine through the complete compensator comes out short (the
        // shaper for a 420 Hz mode and the moving average), by more than at 20 Hz.
        let fs = 10_000.0;
        let model = Model::new(full(Some(BendingMode { freq_hz: 420.0, damping: 0.03 })), fs).unwrap();
        let through = |flat_gain: bool, f_hz: f64| {
            let opts = PrefilterOptions { flat_gain, ..PrefilterOptions::default() };
            let mut comp = ModelCompensator::new(&model, -1e3, 1e3, opts).unwrap();
            let yr = sine(40.0, f_hz, fs, 20_000);
            let mut u = alloc::vec![0.0; yr.len()];
            comp.compensate_preview_into(&yr, &mut u);
            let mut plant = model.clone();
            let mut y = alloc::vec![0.0; yr.len()];
            plant.simulate_into(&u, fs, &mut y).unwrap();
            let s = 10_000..20_000 - 2 * comp.delay_samples();
            let gain = crate::metrics::gain(&yr[s.clone()], &y[s.clone()], fs, f_hz).unwrap();
            let lag = crate::metrics::phase_lag_deg(&yr[s.clone()], &y[s], fs, f_hz).unwrap();
            (gain, lag)
        };
        let (short50, _) = through(false, 50.0);
        let (short20, _) = through(false, 20.0);
        assert!(1.0 - short50 > 0.015 && 1.0 - short20 > 0.002, "{short50} {short20}");
        for f_hz in [20.0, 50.0] {
            let (gain, lag) = through(true, f_hz);
            assert!((gain - 1.0).abs() < 0.003 && lag.abs() < 0.02, "{f_hz} Hz: gain {gain}, lag {lag}°");
        }
    }

    #[test]
    fn clipping_keeps_the_model_with_the_applied_voltage() {
        let fs = 10_000.0;
        let model = Model::new(full(None), fs).unwrap();
        let opts = PrefilterOptions { smoothing_s: Some(0.0), ..PrefilterOptions::default() };
        let mut comp = ModelCompensator::new(&model, -80.0, 80.0, opts).unwrap();
        let mut plant = model.clone();
        let mut clipped = 0;
        for k in 0..2000 {
            let yr = if k < 1000 { 60.0 } else { -60.0 };
            let (u, flags) = comp.step_flags(yr);
            clipped += usize::from(flags.clipped);
            assert!((-80.0..=80.0).contains(&u));
            let y = plant.step(u);
            assert!((comp.y() - y).abs() < 1e-9, "{k}");
            let (mine, true_h) = (comp.model().hysteresis().h(), plant.hysteresis().h());
            assert_eq!(comp.model().u(), plant.u());
            assert!((mine - true_h).abs() <= 1e-12 * true_h.abs().max(1.0));
        }
        assert!(clipped > 0);
        // Caught up after the clipped samples: the lag state follows what was applied.
        assert!((plant.y() + 60.0).abs() < 1e-6, "{}", plant.y());
    }

    #[test]
    fn a_model_handed_over_in_a_state_is_held_there() {
        // The prefilter starts as if the reference had been where the model is: asked to stay
        // there, the voltage stays (the model still creeps a little), instead of the average
        // and the shaper starting from 0 µm and the lag's inverse clipping to undo it.
        let mut model = Model::new(full(Some(MODE)), 1e4).unwrap();
        for _ in 0..2000 {
            model.step(20.0);
        }
        let mut comp = ModelCompensator::new(&model, -80.0, 80.0, PrefilterOptions::default()).unwrap();
        let held = model.y();
        for _ in 0..20 {
            let u = comp.step(held);
            assert!((u - 20.0).abs() < 0.5, "{u} V");
        }
        assert_eq!(comp.clipped(), 0);
    }

    #[test]
    fn a_short_lag_still_gets_its_steps_spread_over_the_shortest_average() {
        // Half a 0.2 ms lag is one sample at 10 kHz: no average, and the lag's inverse would
        // hand a 10 µm step to the amplifier in one sample, 2.5 times its static voltage.
        let fs = 10_000.0;
        let params = ModelParams { lag_tau_s: Some(0.2e-3), ..ModelParams::hysteresis_only(BoucWenParams::PAPER) };
        let model = Model::new(params, fs).unwrap();
        let peak_volts = |opts: PrefilterOptions| {
            let mut comp = ModelCompensator::new(&model, -1e3, 1e3, opts).unwrap();
            ((0..6).map(|_| comp.step(10.0)).fold(0.0, f64::max), comp.delay_samples())
        };
        let (exact, none) = peak_volts(PrefilterOptions { smoothing_s: Some(0.0), ..PrefilterOptions::default() });
        let (default, delay) = peak_volts(PrefilterOptions::default());
        assert_eq!((none, delay), (0, 1)); // 3 taps over MIN_SMOOTHING_S
        assert!(exact > 2.4 * 10.0 / 1.6 && default < 0.65 * exact, "{default} V against {exact} V");
    }

    #[test]
    fn hysteresis_only_matches_the_hysteresis_compensator() {
        let model = Model::new(ModelParams::hysteresis_only(BoucWenParams::PAPER), 1e3).unwrap();
        let mut full = ModelCompensator::new(&model, -80.0, 80.0, PrefilterOptions::default()).unwrap();
        let mut plain = Compensator::new(BoucWen::new(BoucWenParams::PAPER).unwrap(), -80.0, 80.0, false).unwrap();
        assert_eq!(full.delay_samples(), 0);
        for r in sine(100.0, 2.0, 1000.0, 2000) {
            assert_eq!(full.step_flags(r), plain.step_flags(r));
        }
    }

    #[test]
    fn hold_keeps_the_prefilter_and_the_model_in_time() {
        // Six ticks skipped in a 20 Hz sine, the default moving average and a ZVD shaper: through and after
        // them the prefilter is where one that saw every tick is, and the model is where the
        // actuator, holding the voltage, is.
        let model = Model::new(full(Some(MODE)), 1e4).unwrap();
        let mut held = ModelCompensator::new(&model, -80.0, 80.0, PrefilterOptions::default()).unwrap();
        assert!(held.smoother.taps() > 1 && held.shaper.is_some());
        let mut every = held.clone();
        let mut actuator = model.clone();
        let mut u = 0.0;
        for (k, r) in sine(40.0, 20.0, 1e4, 600).into_iter().enumerate() {
            if (300..306).contains(&k) {
                held.hold(r);
            } else {
                u = held.step(r);
            }
            every.step(r);
            let y = actuator.step(u);
            assert_eq!((&held.smoother, &held.shaper), (&every.smoother, &every.shaper), "tick {k}");
            assert!((held.y_um - y).abs() < 1e-9, "tick {k}: the model at {} µm, the actuator at {y} µm", held.y_um);
        }
    }

    #[test]
    fn fault_holds_and_counts() {
        let model = Model::new(full(Some(MODE)), 1e4).unwrap();
        let mut comp = ModelCompensator::new(&model, -80.0, 80.0, PrefilterOptions::default()).unwrap();
        let u = comp.step(5.0);
        let before = comp.clone();
        let (v, flags) = comp.step_flags(f64::NAN);
        assert!(flags.fault && v == u && comp.faults() == 1);
        // The voltage held for a tick: the model moves as the actuator does (creep, lag, mode).
        let mut held = before.model();
        held.step(u);
        assert_eq!(comp.model(), held);
        assert_ne!(comp.model(), before.model());
        // The prefilter saw nothing: the next step is the one `before` would make after holding.
        let mut b = before;
        b.hold(f64::NAN);
        assert_eq!(comp.step(6.0), b.step(6.0));
    }

    fn creep_lag() -> impl Strategy<Value = ModelParams> {
        (proptest::collection::vec((0.0f64..0.1, 1e-3f64..1e3), 0..5), proptest::option::of(1e-4f64..1e-2), 0.0f64..0.9)
            .prop_map(|(modes, lag, af)| {
                let per_a = BoucWenParams { a: 1.0, ..BoucWenParams::PAPER }.max_slope(1.0 / 0.016);
                ModelParams {
                    hysteresis: BoucWenParams { a: af * 1.6 / per_a, ..BoucWenParams::PAPER }.into(),
                    creep: modes.into_iter().map(|(k, tau_s)| CreepMode { k_um_per_v: k, tau_s }).collect(),
                    lag_tau_s: lag,
                    bending: None,
                    ..ModelParams::hysteresis_only(BoucWenParams::PAPER)
                }
            })
    }

    proptest! {
        #[test]
        fn round_trip_is_exact_for_creep_and_lag(p in creep_lag(), fs in 100.0f64..20_000.0, yr in proptest::collection::vec(-100.0f64..100.0, 1..80), window in proptest::option::of(1e-4f64..1e-2)) {
            let model = Model::new(p, fs).unwrap();
            let opts = PrefilterOptions { smoothing_s: Some(window.unwrap_or(0.0)), ..PrefilterOptions::default() };
            let mut comp = ModelCompensator::new(&model, f64::NEG_INFINITY, f64::INFINITY, opts).unwrap();
            let mut plant = model.clone();
            let mut smoother = Smoother::for_window(window.unwrap_or(0.0), 1.0 / fs).unwrap();
            for &r in &yr {
                let y = plant.step(comp.step(r));
                // The lag inverted exactly: the output is the moving average (none: y = yr).
                let want = smoother.step(r);
                prop_assert!((y - want).abs() <= 1e-9 * (1.0 + want.abs()), "y {} vs {}", y, want);
            }
        }

        #[test]
        fn steps_settle_exactly_after_the_shaper(p in creep_lag(), f in 200.0f64..2000.0, zeta in 0.005f64..0.3, levels in proptest::collection::vec(-80.0f64..80.0, 1..6)) {
            let fs = 20_000.0;
            let p = ModelParams { bending: Some(BendingMode { freq_hz: f, damping: zeta }), ..p };
            let model = Model::new(p, fs).unwrap();
            let opts = PrefilterOptions { smoothing_s: Some(0.0), ..PrefilterOptions::default() };
            let mut comp = ModelCompensator::new(&model, f64::NEG_INFINITY, f64::INFINITY, opts).unwrap();
            let settle = Shaper::new(BendingMode { freq_hz: f, damping: zeta }, 1.0 / fs, ShaperKind::Zvd).unwrap().length_samples();
            let mut plant = model.clone();
            for &level in &levels {
                for k in 0..settle + 20 {
                    let y = plant.step(comp.step(level));
                    if k >= settle {
                        prop_assert!((y - level).abs() <= 1e-8 * (1.0 + level.abs()), "{}: {} vs {}", k, y, level);
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod family_tests {
    use super::*;
    use crate::generalized_boucwen::GeneralizedBoucWenParams;
    use crate::hysteresis::tests::hysteresis;
    use crate::hysteresis::HysteresisParams;
    use crate::input_map::InputMap;
    use crate::linear::{BendingMode, CreepMode, Lag};
    use crate::prandtl_ishlinskii::{Play, PrandtlIshlinskiiParams};
    use crate::testutil::sine;
    use alloc::vec::Vec;
    use proptest::prelude::*;

    const RANGE: (f64, f64) = (-100.0, 100.0);

    /// One model of each family, asymmetric, behind an input map.
    fn families() -> [(HysteresisParams, Option<InputMap>); 3] {
        let map = Some(InputMap { c2_per_v: 3e-4, c3_per_v2: 8e-6 });
        let gbw = GeneralizedBoucWenParams {
            dp: 1.6,
            alpha: 0.6,
            beta: [0.006, 0.008, 0.0015, -0.001, 0.0008, -0.0005, 0.0012],
        };
        let plays = PrandtlIshlinskiiParams {
            p0_um_per_v: 1.0,
            plays: alloc::vec![
                Play::shifted(3.0, 0.5, 0.25),
                Play::shifted(9.0, 2.0, 0.2),
                Play::shifted(20.0, 3.0, 0.15),
                Play::shifted(35.0, 2.0, -0.1),
            ],
        };
        [(BoucWenParams::PAPER.into(), map), (gbw.into(), map), (plays.into(), None)]
    }

    fn full(
        (hysteresis, input_map): (HysteresisParams, Option<InputMap>),
        bending: Option<BendingMode>,
        dead_time_s: f64,
    ) -> ModelParams {
        ModelParams {
            hysteresis,
            input_map,
            creep: alloc::vec![
                CreepMode { k_um_per_v: 0.048, tau_s: 5.0 },
                CreepMode { k_um_per_v: 0.032, tau_s: 0.05 }
            ],
            lag_tau_s: Some(1e-3),
            bending,
            dead_time_s,
            voltage_range_v: RANGE,
        }
    }

    #[test]
    fn refuses_a_family_not_invertible_within_the_limits_naming_the_condition() {
        let flores = ModelParams {
            voltage_range_v: (0.0, 150.0),
            ..ModelParams::hysteresis_only(GeneralizedBoucWenParams::FLORES)
        };
        let m = Model::new(flores, 1e4).unwrap();
        assert!(ModelCompensator::new(&m, 0.0, 150.0, PrefilterOptions::default()).is_ok());
        let e = ModelCompensator::new(&m, -20.0, 150.0, PrefilterOptions::default()).unwrap_err();
        assert!(matches!(e, ParameterError::Condition { at: "rising, h > 0, u < 0", .. }), "{e}");
        let plays = PrandtlIshlinskiiParams::symmetric(0.5, &[(5.0, 0.5), (10.0, -1.2)]);
        let m = Model::new(ModelParams::hysteresis_only(plays), 1e4).unwrap();
        let e = ModelCompensator::new(&m, -80.0, 80.0, PrefilterOptions::default()).unwrap_err();
        assert!(alloc::format!("{e}").starts_with("Prandtl-Ishlinskii: every reachable slope"), "{e}");
        let mut p = full(families()[1].clone(), None, 0.0);
        p.creep[0].k_um_per_v = -0.01;
        let e =
            ModelCompensator::new(&Model::new(p, 1e4).unwrap(), -80.0, 80.0, PrefilterOptions::default()).unwrap_err();
        assert_eq!(e, ParameterError::CreepNotInvertible { index: 0, k_um_per_v: -0.01 });
    }

    #[test]
    fn preview_puts_a_20_hz_sine_on_time_with_dead_time() {
        let fs = 10_000.0;
        let mode = BendingMode { freq_hz: 800.0, damping: 0.02 };
        for family in families() {
            let model = Model::new(full(family, Some(mode), 2.4 / fs), fs).unwrap();
            let yr: Vec<f64> = sine(40.0, 20.0, fs, 12_000).into_iter().map(|y| y + 20.0).collect();
            let run = |preview: bool| {
                let mut comp = ModelCompensator::new(&model, RANGE.0, RANGE.1, PrefilterOptions::default()).unwrap();
                let mut u = alloc::vec![0.0; yr.len()];
                if preview {
                    comp.compensate_preview_into(&yr, &mut u);
                } else {
                    comp.compensate_into(&yr, &mut u);
                }
                assert_eq!(comp.clipped(), 0);
                let mut plant = model.clone();
                let mut y = alloc::vec![0.0; yr.len()];
                plant.simulate_into(&u, fs, &mut y).unwrap();
                (crate::metrics::phase_lag_deg(&yr[6000..11_500], &y[6000..11_500], fs, 20.0).unwrap(), comp.delay_s())
            };
            let (causal, delay_s) = run(false);
            let expected = 360.0 * 20.0 * delay_s;
            assert!(delay_s > 2.4 / fs && (causal - expected).abs() < 0.05, "{causal} vs {expected}");
            let (previewed, _) = run(true);
            assert!(previewed.abs() < 0.01, "{previewed}");
        }
    }

    #[test]
    fn preview_covers_what_a_fraction_of_a_sample_delays_behind_a_short_lag() {
        // The demo's actuator at 1 kHz: a 0.28 ms lag behind 0.14 ms of dead time. The lag all
        // but settles within a sample, so of the 0.14 samples of delay only 0.019 show at the
        // samples; previewing all of them led the output by 0.9° at 20 Hz.
        let fs = 1000.0;
        for family in families() {
            let p = ModelParams { lag_tau_s: Some(2.8e-4), ..full(family, None, 1.4e-4) };
            let model = Model::new(p, fs).unwrap();
            let yr: Vec<f64> = sine(40.0, 20.0, fs, 1200).into_iter().map(|y| y + 20.0).collect();
            let mut comp = ModelCompensator::new(&model, RANGE.0, RANGE.1, PrefilterOptions::default()).unwrap();
            let mut u = alloc::vec![0.0; yr.len()];
            comp.compensate_preview_into(&yr, &mut u);
            let mut y = alloc::vec![0.0; yr.len()];
            model.clone().simulate_into(&u, fs, &mut y).unwrap();
            let phase = crate::metrics::phase_lag_deg(&yr[600..1150], &y[600..1150], fs, 20.0).unwrap();
            assert!(phase.abs() < 0.02, "{phase}° with {} samples previewed", comp.delay_s() * fs);
        }
    }

    #[test]
    fn clipping_keeps_every_family_with_the_applied_voltage() {
        let fs = 10_000.0;
        for family in families() {
            let model = Model::new(full(family, None, 1.5 / fs), fs).unwrap();
            let opts = PrefilterOptions { smoothing_s: Some(0.0), ..PrefilterOptions::default() };
            let mut comp = ModelCompensator::new(&model, -60.0, 60.0, opts).unwrap();
            let mut plant = model.clone();
            for k in 0..2000 {
                let yr = if k < 1000 { 80.0 } else { -60.0 };
                let (u, _) = comp.step_limited(yr, |u| if k % 7 == 0 { 0.5 * u } else { u });
                let y = plant.step(u);
                let mine = comp.model();
                assert_eq!(mine.u(), plant.u(), "{k}");
                assert!(
                    (mine.hysteresis().h() - plant.hysteresis().h()).abs()
                        < 1e-12 * plant.hysteresis().h().abs().max(1.0)
                );
                assert!((comp.y() - y).abs() < 1e-9, "{k}: {} vs {y}", comp.y());
            }
            assert!(comp.clipped() > 0);
        }
    }

    /// Creep, lag and a dead time of 0–3 samples around any invertible family.
    fn model() -> impl Strategy<Value = (ModelParams, f64)> {
        (
            hysteresis(),
            proptest::collection::vec((0.0f64..0.1, 1e-3f64..1e3), 0..5),
            proptest::option::of(2e-4f64..3e-3),
            1000.0f64..20_000.0,
            0.0f64..3.0,
        )
            .prop_map(|((hysteresis, input_map), modes, lag_tau_s, fs, dead)| {
                let p = ModelParams {
                    hysteresis,
                    input_map,
                    creep: modes.into_iter().map(|(k, tau_s)| CreepMode { k_um_per_v: k, tau_s }).collect(),
                    lag_tau_s,
                    bending: None,
                    dead_time_s: dead / fs,
                    voltage_range_v: RANGE,
                };
                (p, fs)
            })
    }

    proptest! {
        #[test]
        fn every_family_with_dead_time_tracks_a_random_model_exactly((p, fs) in model(), parts in proptest::collection::vec((0.1f64..1.0, 0.5f64..20.0), 1..4)) {
            // Lag inverted exactly, no mode: the undelayed output is the reference itself, and the
            // delayed one that output Td earlier, read inside its sample from the lag's closed form.
            let model = Model::new(p.clone(), fs).unwrap();
            let opts = PrefilterOptions { smoothing_s: Some(0.0), ..PrefilterOptions::default() };
            let mut comp = ModelCompensator::new(&model, RANGE.0, RANGE.1, opts).unwrap();
            let reach = model.hysteresis().output_at(50.0).min(-model.hysteresis().output_at(-50.0));
            let total: f64 = parts.iter().map(|q| q.0).sum();
            let yr: Vec<f64> = (0..400)
                .map(|k| {
                    let t = f64::from(k) / fs;
                    parts.iter().map(|&(a, f)| a / total * 0.6 * reach * crate::math::sin(core::f64::consts::TAU * f * t)).sum()
                })
                .collect();
            let mut plant = model.clone();
            let ts = 1.0 / fs;
            let samples = p.dead_time_s / ts;
            let whole = crate::math::floor(samples + 1e-9);
            let (m, theta) = (whole as usize, 1.0 - (samples - whole));
            let a = model.lag().map_or(0.0, Lag::decay);
            let a_theta = p.lag_tau_s.map_or(0.0, |tau| crate::math::exp(-theta * ts / tau));
            let at = |j: usize| if j < yr.len() { yr[j] } else { 0.0 };
            for (k, &r) in yr.iter().enumerate() {
                let y = plant.step(comp.step(r));
                prop_assert_eq!(comp.clipped(), 0);
                let want = match (k.checked_sub(m), model.lag()) {
                    (None, _) => 0.0,
                    (Some(j), None) => yr[j],
                    (Some(j), Some(_)) => {
                        let before = j.checked_sub(1).map_or(0.0, at);
                        let held = (yr[j] - a * before) / (1.0 - a);
                        if theta >= 1.0 - 1e-9 { yr[j] } else { a_theta * before + (1.0 - a_theta) * held }
                    }
                };
                prop_assert!((y - want).abs() <= 1e-9 * (1.0 + want.abs()), "{}: y {} vs {}", k, y, want);
                prop_assert!((comp.y() - y).abs() <= 1e-12 * (1.0 + y.abs()));
            }
            // The state the compensator reached is the actuator's (the paper's solver may
            // take its last Newton step on h's Taylor expansion: to rounding).
            let mine = comp.model();
            prop_assert_eq!(mine.u(), plant.u());
            prop_assert!((mine.hysteresis().h() - plant.hysteresis().h()).abs() <= 1e-12 * plant.hysteresis().h().abs().max(1.0));
            prop_assert!((mine.y() - plant.y()).abs() <= 1e-12 * plant.y().abs().max(1.0));
        }
    }
}
