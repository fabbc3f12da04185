//! The linear dynamics `G` (lag, bending mode, dead time) of [`identify_model`](crate::identify_model):
//! the candidate dynamics as the model computes them, and their fit to the record's steps.
//!
//! During the hold after a voltage step the hysteresis does not move (it is rate
//! independent), so the output is `α + β·g(t)` plus a drift, `g` the unit step response of `G`.
//! The dynamics minimize that form's misfit summed over the steps, each step's `α, β` and
//! drift solved linearly inside (variable projection): a golden-section search on `ln τ` for
//! the lag alone, Nelder–Mead from a frequency grid with a mode. Each window begins
//! [`PRE_STEP_SAMPLES`] before its step, where `g = 0`: those readings fix `α`, so the share of
//! the step the first readings after it show is fitted, not absorbed into `β` (after a lag's
//! first sample, a delay of less than a sample only scales the exponential, and without the
//! level before the step any delay below one sample fitted equally well).
//!
//! **Dead time.** A pure delay `Td` makes `g(t − Td)`. A first-order lag fitted in its place
//! comes out too long (about `Td` too long) and leaves a phase error growing with frequency. A
//! fraction of a sample does not shift the sampled response by a fraction: the delayed output
//! is read inside the step that holds it, the exact response of the last block over that part
//! of the step, which is what the model with `dead_time_s` computes (`dead_time.rs`); the
//! misfit uses that same exact discrete response. The lag and the delay trade against each
//! other, so they are searched together: the lag's golden section at each delay of a grid
//! (half samples, up to [`MAX_DEAD_TIME_SAMPLES`]), then Nelder–Mead over delay, lag (and
//! mode) from the best.

use alloc::vec::Vec;

use nalgebra::{Matrix3, Vector3};

use crate::linear::{BendingMode, Lag};
use crate::math;
use crate::minimize;
use crate::model;

/// The largest dead time searched [samples]: DAC update, amplifier, sensor filter and bus
/// together take a few samples at kHz rates.
pub const MAX_DEAD_TIME_SAMPLES: f64 = 8.0;

/// Readings before each step in its window [samples]: the level the step starts from, read
/// at the end of the hold before it.
pub(crate) const PRE_STEP_SAMPLES: usize = 8;

/// The linear dynamics `G` (lag, then bending, then the dead time), as the model computes them:
/// a template cloned for each simulation.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Dynamics {
    inner: model::Dynamics,
    ts_s: f64,
}

impl Dynamics {
    /// None: no dynamics at all.
    pub(crate) fn none(ts_s: f64) -> Self {
        Self { inner: model::Dynamics { lag: None, bending: None, dead_time: None }, ts_s }
    }

    /// The dynamics at rest, or `None` for parameters the model refuses.
    pub(crate) fn new(
        lag_tau_s: Option<f64>,
        bending: Option<BendingMode>,
        dead_time_s: f64,
        ts_s: f64,
    ) -> Option<Self> {
        let inner = model::Dynamics::from_parts(lag_tau_s, bending, dead_time_s, ts_s).ok()?;
        // A lag of zero is none to the model; the fit's lag is never 0 (it is exp(·)).
        Some(Self { inner, ts_s })
    }

    /// The lag, if any.
    pub(crate) fn lag(&self) -> Option<&Lag> {
        self.inner.lag.as_ref()
    }

    /// The bending mode, if any.
    pub(crate) fn mode(&self) -> Option<BendingMode> {
        self.inner.bending.as_ref().map(crate::linear::Bending::mode)
    }

    /// The dead time [samples] (0: none).
    pub(crate) fn dead_time_samples(&self) -> f64 {
        self.inner.dead_time.as_ref().map_or(0.0, |d| d.delay_s() / self.ts_s)
    }

    /// A copy at rest at output `x` (input `x` held for long).
    pub(crate) fn settled_at(&self, x: f64) -> Self {
        let mut d = self.clone();
        d.inner.settle_at(x);
        d
    }

    /// `x`, the static part's output, held for one period: the output at its end.
    #[inline]
    pub(crate) fn step(&mut self, x: f64) -> f64 {
        self.inner.step(x)
    }

    /// `x` through `G` from rest at 0.
    pub(crate) fn filter(&self, x: &[f64]) -> Vec<f64> {
        let mut d = self.settled_at(0.0);
        x.iter().map(|&v| d.step(v)).collect()
    }

    /// `y` with the dead time's whole samples taken back and the lag's exact discrete inverse
    /// applied (the bending mode left in): a start for the static fit.
    pub(crate) fn undo_lag(&self, y: &[f64]) -> Vec<f64> {
        let shift = (math::round(self.dead_time_samples()) as usize).min(y.len().saturating_sub(1));
        let early: Vec<f64> = if shift == 0 {
            y.to_vec()
        } else {
            let last = y[y.len() - 1];
            y[shift..].iter().copied().chain(core::iter::repeat_n(last, shift)).collect()
        };
        match self.lag() {
            Some(l) => {
                let a = l.decay();
                let mut prev = early[0];
                early
                    .iter()
                    .map(|&v| {
                        let x = (v - a * prev) / (1.0 - a);
                        prev = v;
                        x
                    })
                    .collect()
            }
            None => early,
        }
    }

    /// Samples after which a held input's output is constant to rounding: the lag and the
    /// mode decayed by `e⁻³⁴` (below 2e-15), the dead time passed; at least one.
    pub(crate) fn constant_after(&self) -> usize {
        const DECAYS: f64 = 34.0;
        let mut t: f64 = 0.0;
        if let Some(l) = self.lag() {
            t = t.max(DECAYS * l.tau_s());
        }
        if let Some(m) = self.mode() {
            t = t.max(DECAYS / (m.damping * m.omega_n()));
        }
        (math::ceil(t / self.ts_s) + math::ceil(self.dead_time_samples())) as usize + 1
    }
}

/// How the delayed output is read from a past step: its end, or the last block's exact
/// response part of the way into it (coefficients for that part).
#[derive(Debug, Clone, Copy, PartialEq)]
enum Read {
    End,
    Lag(f64),
    Bending([[f64; 2]; 2], [f64; 2]),
}

/// The dynamics applied to many signals at once for a fixed period, each signal with its own
/// state settled at its first value: what [`Dynamics::step`] computes for each, bit for bit
/// (the same operations in the same order), with the coefficients shared and the states side
/// by side. The play fit filters its two dozen regressors so.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Batch {
    lag: Option<f64>,
    bending: Option<([[f64; 2]; 2], [f64; 2])>,
    /// The dead time: how many steps back it reads, and how.
    delay: Option<(usize, Read)>,
    lag_y: Vec<f64>,
    bend: Vec<[f64; 2]>,
    /// Per signal, `slots` past steps: the last block's state at the start, its input, the
    /// output at the end.
    ring: Vec<[f64; 4]>,
    slots: usize,
    head: usize,
}

impl Batch {
    /// `d` for signals starting (settled) at `first`.
    pub(crate) fn new(d: &Dynamics, first: &[f64]) -> Self {
        let inner = &d.inner;
        let lag = inner.lag.as_ref().map(Lag::decay);
        let bending = inner.bending.as_ref().map(crate::linear::Bending::coefficients);
        let delay = inner.dead_time.as_ref().map(|dt| {
            let (back, offset) = dt.read_point();
            let read = match (offset, dt.last().clone()) {
                (None, _) | (Some(_), crate::dead_time::Last::Held) => Read::End,
                (Some(o), crate::dead_time::Last::Lag(mut l)) => {
                    let _ = l.set_period(o);
                    Read::Lag(l.decay())
                }
                (Some(o), crate::dead_time::Last::Bending(mut b)) => {
                    let _ = b.set_period(o);
                    let (phi, gam) = b.coefficients();
                    Read::Bending(phi, gam)
                }
            };
            (back, read)
        });
        let slots = delay.map_or(1, |(back, _)| back + 1);
        let ring = first.iter().flat_map(|&x| core::iter::repeat_n([x, 0.0, x, x], slots)).collect();
        Self {
            lag,
            bending,
            delay,
            lag_y: first.to_vec(),
            bend: first.iter().map(|&x| [x, 0.0]).collect(),
            ring,
            slots,
            head: 0,
        }
    }

    /// Holds each `x[i]` for one period; writes the outputs at its end into `x`.
    #[inline]
    pub(crate) fn apply(&mut self, x: &mut [f64]) {
        self.head = if self.head + 1 == self.slots { 0 } else { self.head + 1 };
        for (i, v) in x.iter_mut().enumerate() {
            let (mut y, mut start, mut held) = (*v, [0.0; 2], *v);
            if let Some(a) = self.lag {
                (start, held) = ([self.lag_y[i], 0.0], y);
                y = a * self.lag_y[i] + (1.0 - a) * y;
                self.lag_y[i] = y;
            }
            if let Some(([[p11, p12], [p21, p22]], [g1, g2])) = self.bending {
                let [b1, b2] = self.bend[i];
                (start, held) = ([b1, b2], y);
                self.bend[i] = [p11 * b1 + p12 * b2 + g1 * y, p21 * b1 + p22 * b2 + g2 * y];
                y = self.bend[i][0];
            }
            if let Some((back, read)) = self.delay {
                let ring = &mut self.ring[i * self.slots..(i + 1) * self.slots];
                ring[self.head] = [start[0], start[1], held, y];
                let [s0, s1, input, end] = ring[(self.head + self.slots - back) % self.slots];
                y = match read {
                    Read::End => end,
                    Read::Lag(a) => a * s0 + (1.0 - a) * input,
                    Read::Bending([[p11, p12], _], [g1, _]) => p11 * s0 + p12 * s1 + g1 * input,
                };
            }
            *v = y;
        }
    }
}

/// Samples skipped at the start of a hold before its creep is fitted: three lag time
/// constants, where the misfit of the identified lag to the actual edge (amplifier slew and
/// bandwidth) has mostly died out, and the dead time; at least one.
pub(crate) fn skip_samples(d: &Dynamics, ts: f64) -> usize {
    let t = d.lag().map_or(0.0, |l| 3.0 * l.tau_s());
    (math::ceil(t / ts) as usize).max(1) + math::ceil(d.dead_time_samples()) as usize
}

/// Samples for `G` to settle after a step: ten lag time constants, fifteen bending decay times
/// (and the dead time).
pub(crate) fn settle_samples(d: &Dynamics, ts: f64) -> usize {
    let mut t: f64 = 0.0;
    if let Some(l) = d.lag() {
        t = t.max(10.0 * l.tau_s());
    }
    if let Some(m) = d.mode() {
        t = t.max(15.0 / (m.damping * m.omega_n()));
    }
    math::ceil(t / ts) as usize + 1 + math::ceil(d.dead_time_samples()) as usize
}

/// Misfit of `yw ≈ α + β·g + γ·j` for the unit step response `g` of the candidate dynamics,
/// summed over the windows (all one length, each with its own `α, β, γ`, the step at
/// [`PRE_STEP_SAMPLES`] into each), over the readings each window has (NaN: missing).
fn step_misfit(
    windows: &[Vec<f64>],
    ts: f64,
    lag_tau_s: Option<f64>,
    mode: Option<BendingMode>,
    dead_time_samples: f64,
) -> f64 {
    let Some(d) = Dynamics::new(lag_tau_s, mode, dead_time_samples * ts, ts) else {
        return f64::INFINITY;
    };
    let mut d = d.settled_at(0.0);
    let scale = 1.0 / windows[0].len() as f64;
    let rows: Vec<Vector3<f64>> = (0..windows[0].len())
        .map(|j| Vector3::new(1.0, d.step(if j < PRE_STEP_SAMPLES { 0.0 } else { 1.0 }), j as f64 * scale))
        .collect();
    let mut misfit = 0.0;
    for yw in windows {
        let Some(&y0) = yw.iter().find(|v| !v.is_nan()) else {
            continue;
        };
        let (mut ata, mut atb, mut yy) = (Matrix3::<f64>::zeros(), Vector3::<f64>::zeros(), 0.0);
        for (row, &v) in rows.iter().zip(yw).filter(|(_, v)| !v.is_nan()) {
            ata += row * row.transpose();
            atb += row * (v - y0);
            yy += (v - y0) * (v - y0);
        }
        let Some(inv) = ata.try_inverse() else {
            return f64::INFINITY;
        };
        misfit += (yy - (atb.transpose() * inv * atb)[0]).max(0.0);
    }
    misfit
}

/// The windows (indices) whose own lag agrees with the others': each window's lag alone is
/// fitted, and those within `max(3 robust deviations, 10 %)` of the median are kept. A step the
/// actuator did not see as commanded (its voltage held late by a stall of the amplifier's node,
/// readings taken late) reads as a lag of its own; the median of a few steps is not moved by
/// it, where one joint fit would be.
pub(crate) fn consistent_steps(windows: &[Vec<f64>], ts: f64) -> Vec<usize> {
    if windows.len() < 3 {
        return (0..windows.len()).collect();
    }
    let span = windows[0].len() as f64 * ts;
    let ln_taus: Vec<f64> = (windows.iter())
        .map(|w| {
            let one = core::slice::from_ref(w);
            let misfit = |ln_tau: f64| ((), step_misfit(one, ts, Some(math::exp(ln_tau)), None, 0.0));
            minimize::golden_section(misfit, math::ln(ts / 20.0), math::ln(span / 3.0), 60).0
        })
        .collect();
    let median = |xs: &[f64]| {
        let mut v = xs.to_vec();
        v.sort_by(f64::total_cmp);
        let n = v.len();
        if n % 2 == 1 {
            v[n / 2]
        } else {
            0.5 * (v[n / 2 - 1] + v[n / 2])
        }
    };
    let m = median(&ln_taus);
    let deviations: Vec<f64> = ln_taus.iter().map(|t| (t - m).abs()).collect();
    let spread = (3.0 * 1.4826 * median(&deviations)).max(math::ln(1.1));
    (0..windows.len()).filter(|&i| deviations[i] <= spread).collect()
}

/// What [`fit_dynamics`] fits.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct DynamicsParts {
    pub lag: bool,
    pub bending: bool,
    pub dead_time: bool,
}

/// The fitted dynamics: lag [s], mode, dead time [s] (0 when not fitted).
pub(crate) type FittedDynamics = (Option<f64>, Option<BendingMode>, f64);

/// Lag time constant, bending mode and dead time from the windows after the steps (all one
/// length).
pub(crate) fn fit_dynamics(windows: &[Vec<f64>], ts: f64, parts: DynamicsParts) -> FittedDynamics {
    if parts.dead_time {
        return fit_with_dead_time(windows, ts, parts);
    }
    let span = windows[0].len() as f64 * ts;
    let lag_only = |ln_tau: f64| step_misfit(windows, ts, Some(math::exp(ln_tau)), None, 0.0);
    let mut ln_tau = minimize::golden_section(|x| ((), lag_only(x)), math::ln(ts / 20.0), math::ln(span / 3.0), 100).0;
    if !parts.bending {
        return (Some(math::exp(ln_tau)), None, 0.0);
    }
    let lag = parts.lag;
    let cost = |x: &[f64; 3]| {
        let (f, z) = (math::exp(x[1]), math::exp(x[2]));
        if !(f < 0.45 / ts && z < 0.99) {
            return f64::INFINITY;
        }
        step_misfit(windows, ts, lag.then(|| math::exp(x[0])), Some(mode(f, z)), 0.0)
    };
    let f0 = frequency_start(span, ts, |f| cost(&[ln_tau, math::ln(f), math::ln(0.05)]));
    let x = minimize::nelder_mead(cost, [ln_tau, math::ln(f0), math::ln(0.05)], [0.3, 0.1, 0.5], 2000);
    ln_tau = x[0];
    (lag.then(|| math::exp(ln_tau)), Some(mode(math::exp(x[1]), math::exp(x[2]))), 0.0)
}

fn mode(freq_hz: f64, damping: f64) -> BendingMode {
    BendingMode { freq_hz, damping }
}

/// The best of a frequency grid (80 log-spaced from 3 periods per window to 0.4 of the rate).
fn frequency_start(span: f64, ts: f64, cost: impl Fn(f64) -> f64) -> f64 {
    let (f_lo, f_hi) = (3.0 / span, 0.4 / ts);
    let mut best = (f64::INFINITY, f_lo);
    for i in 0..80 {
        let f = f_lo * math::exp(math::ln(f_hi / f_lo) * f64::from(i) / 79.0);
        let c = cost(f);
        if c < best.0 {
            best = (c, f);
        }
    }
    best.1
}

/// [`fit_dynamics`] with the dead time. The lag alone: its golden section at each delay of a
/// half-sample grid, then Nelder–Mead over both from the best. With a mode the lag alone would
/// take a delay for the mode's slow start, so the mode is fitted first without a delay (as
/// without the dead time), then Nelder–Mead over lag, mode and delay from a few delays, the lag
/// shortened by each (a lag fitted in a delay's place is about that much too long); the best
/// wins. A trial delay below 0 is read as none, above the grid's end as its end, a lag below a
/// hundredth of a sample as that.
fn fit_with_dead_time(windows: &[Vec<f64>], ts: f64, parts: DynamicsParts) -> FittedDynamics {
    let span = windows[0].len() as f64 * ts;
    let max_delay = MAX_DEAD_TIME_SAMPLES.min(0.25 * span / ts);
    let clamp = |d: f64| d.clamp(0.0, max_delay);
    let tau = |ln_tau: f64| math::exp(ln_tau).max(0.01 * ts);
    if !parts.bending {
        let lag_at = |delay: f64| {
            let misfit = |ln_tau: f64| ((), step_misfit(windows, ts, Some(math::exp(ln_tau)), None, delay));
            let (ln_tau, ()) = minimize::golden_section(misfit, math::ln(ts / 20.0), math::ln(span / 3.0), 100);
            (ln_tau, step_misfit(windows, ts, Some(math::exp(ln_tau)), None, delay))
        };
        let grid = (0..).map(|i| 0.5 * f64::from(i)).take_while(|&d| d <= max_delay);
        let (mut ln_tau, mut delay, mut best) = (0.0, 0.0, f64::INFINITY);
        for d in grid {
            let (t, c) = lag_at(d);
            if c < best {
                (ln_tau, delay, best) = (t, d, c);
            }
        }
        let cost = |x: &[f64; 2]| step_misfit(windows, ts, Some(tau(x[0])), None, clamp(x[1]));
        let x = minimize::nelder_mead(cost, [ln_tau, delay], [0.1, 0.3], 1000);
        return (Some(tau(x[0])), None, clamp(x[1]) * ts);
    }
    let lag = parts.lag;
    let cost = |x: &[f64; 4]| {
        let (f, z) = (math::exp(x[1]), math::exp(x[2]));
        if !(f < 0.45 / ts && z < 0.99) {
            return f64::INFINITY;
        }
        step_misfit(windows, ts, lag.then(|| tau(x[0])), Some(mode(f, z)), clamp(x[3]))
    };
    let (lag0, mode0, _) = fit_dynamics(windows, ts, DynamicsParts { dead_time: false, ..parts });
    let (f0, z0) = mode0.map_or((0.1 / ts, 0.05), |m| (m.freq_hz, m.damping));
    let tau0 = lag0.unwrap_or(ts);
    let mut best = ([0.0; 4], f64::INFINITY);
    for d0 in [0.0, 1.0, 2.0, 4.0].into_iter().filter(|&d| d <= max_delay) {
        let start = [math::ln((tau0 - d0 * ts).max(0.25 * tau0)), math::ln(f0), math::ln(z0), d0];
        let x = minimize::nelder_mead(cost, start, [0.3, 0.05, 0.3, 0.5], 3000);
        let c = cost(&x);
        if c < best.1 {
            best = (x, c);
        }
    }
    let x = best.0;
    (lag.then(|| tau(x[0])), Some(mode(math::exp(x[1]), math::exp(x[2]))), clamp(x[3]) * ts)
}

/// The free responses of `G` (its output with the input held at 0, from any state), one per
/// state: `aᵏ` for the lag (`a` its per-sample decay) and `rᵏ·cos(kθ)`, `rᵏ·sin(kθ)` for the
/// bending mode (`r = exp(−ζωn·ts)`, `θ = ωd·ts`). Generated sample by sample from `k = 0`.
/// (Behind a dead time they are the same once it has passed: a hold's fit starts later.)
#[derive(Debug, Clone)]
pub(crate) struct FreeResponse {
    lag: Option<f64>,
    ring: Option<(f64, f64, f64)>,
    state: [f64; 3],
}

impl FreeResponse {
    pub(crate) fn new(d: &Dynamics, ts: f64) -> Self {
        let ring = d.mode().map(|m| {
            let (s, c) = math::sin_cos(m.omega_d() * ts);
            (math::exp(-m.damping * m.omega_n() * ts), c, s)
        });
        Self { lag: d.lag().map(Lag::decay), ring, state: [1.0, 1.0, 0.0] }
    }

    /// The number of free responses (0 to 3).
    pub(crate) fn len(&self) -> usize {
        usize::from(self.lag.is_some()) + 2 * usize::from(self.ring.is_some())
    }

    /// Back to `k = 0`.
    pub(crate) fn restart(&mut self) {
        self.state = [1.0, 1.0, 0.0];
    }

    /// Writes the responses at the current `k` into `out` (`len()` values), then advances `k`.
    /// A response that has decayed below `1e-200` is held at 0 (no subnormal arithmetic).
    pub(crate) fn next_into(&mut self, out: &mut [f64]) {
        for v in &mut self.state {
            if v.abs() < 1e-200 {
                *v = 0.0;
            }
        }
        let mut i = 0;
        if let Some(a) = self.lag {
            out[i] = self.state[0];
            self.state[0] *= a;
            i += 1;
        }
        if let Some((r, c, s)) = self.ring {
            let [_, x, y] = self.state;
            out[i] = x;
            out[i + 1] = y;
            self.state[1] = r * (c * x - s * y);
            self.state[2] = r * (s * x + c * y);
        }
    }
}
