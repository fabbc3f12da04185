//! Identification of the complete [`Model`](crate::Model) — creep, lag, bending mode and
//! hysteresis — from one record `(u, y)` sampled at `fs`.
//!
//! The record must start at rest (creep relaxed, dynamics settled) and hold, besides the
//! voltage sweeps that identify the hysteresis, steps with holds: at least one step with
//! `step_window_s` of constant voltage before and after it (for the dynamics) and a hold of at
//! least `min_hold_s` (for the creep).
//!
//! 1. **Dynamics** from the steps of the record's smallest size class (every step within
//!    `1.5×` the smallest qualifying one: a calibration keeps its dynamics steps small, within
//!    the amplifier's one-sample slew, and repeats them; larger steps are the creep holds' and
//!    are slewed), or from the steps named, fitted together: during
//!    the hold `h` is constant (the hysteresis is rate independent), so the output is
//!    `α + β·g(t) + creep`, `g` the unit step response of `G`. The lag `τ` (and `ωn`, `ζ`)
//!    minimize the least-squares misfit of that form, summed over the steps, with each step's
//!    `α, β` (and a drift) solved linearly inside (variable projection;
//!    golden-section search for the lag alone, Nelder–Mead with a frequency grid start for
//!    lag and mode).
//! 2. **Creep** with the time constants fixed: on every hold (at least as long as `G` takes
//!    to settle) the output moves only by creep and by `G` still answering the step that
//!    began the hold, `y = c₀ + Σ k_i·r_i + Σ c_j·e_j` with `r_i = G·U/(τ_i s + 1)` known and
//!    `e_j` the free responses of `G` (its modes, with unknown weights `c`), so the gains
//!    follow by non-negative linear least squares once each hold's mean and free responses
//!    are projected out. The fit starts three lag time constants into each hold, not when `G`
//!    has settled: behind a lightly damped bending mode that takes 0.15 s (800 Hz, ζ = 0.02),
//!    longer than the fastest creep modes last. Steps 1 and 2 alternate three
//!    times, each dynamics fit on the record with the creep found so far removed.
//! 3. **Hysteresis** on what is left, `y − G·Cr·U`, by [`identify`](crate::identify)'s output-
//!    error fit with `G` in the loop.
//!
//! Not done: a final joint refinement of all parameters on the output error. On the default
//! simulated plant (with an 800 Hz mode) the model identified this way compensates 0.01–20 Hz
//! sines to 0.06–0.11 % of loop width, where the plant's own parameters give 0.09–0.18 % at
//! 1–20 Hz (bench/README.md): there is nothing left for a refinement to gain that the sensor noise
//! would let it measure. A refit of the creep gains on the whole record alternating with the
//! hysteresis fit was tried and moved a two-mode plant's gains 60 % off.

use alloc::vec;
use alloc::vec::Vec;

use nalgebra::{DMatrix, DVector};

use crate::error::{check_finite, check_readings, check_same_len, InputError};
use crate::identify::{IdentifyError, IdentifyOptions};
use crate::identify_dynamics::{
    consistent_steps, fit_dynamics, settle_samples, skip_samples, Dynamics, DynamicsParts, FreeResponse,
    PRE_STEP_SAMPLES,
};
use crate::identify_families::{identify_family_through, FamilyOptions, HysteresisFit};
use crate::linear::{CreepMode, Lag};
use crate::math;
use crate::minimize;
use crate::model::ModelParams;

/// What [`identify_model`] identifies and how.
///
/// ```
/// use piezolin_core::ModelIdentifyOptions;
/// let opts = ModelIdentifyOptions { bending: true, ..ModelIdentifyOptions::new(10_000.0) };
/// assert_eq!(opts.creep_taus_s.len(), 5); // 0.1 s … 1000 s, one per decade
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct ModelIdentifyOptions {
    /// Sample rate of the record [Hz], finite and `> 0`.
    pub fs_hz: f64,
    /// Creep time constants [s] (each finite, `> 0`) whose gains are fitted; empty: no creep.
    /// [`log_spaced_taus`] gives a usual grid.
    pub creep_taus_s: Vec<f64>,
    /// The modes of time constant at least this [s] (finite, `> 0`) share one gain; `None`
    /// (default): every gain is fitted on its own. On log-spaced time constants equal gains
    /// are the logarithmic creep law, so with this set at a fraction of the record's longest
    /// hold (a third from Python), the modes slower than the holds show (which the record
    /// cannot tell apart) take the gain of the slowest ones it does: the law extrapolated.
    pub creep_shared_from_s: Option<f64>,
    /// Identify a first-order lag.
    pub lag: bool,
    /// Identify a bending mode.
    pub bending: bool,
    /// Identify a dead time (a pure delay of whole and fractional samples, up to
    /// [`MAX_DEAD_TIME_SAMPLES`](crate::identify_dynamics::MAX_DEAD_TIME_SAMPLES)) with the lag
    /// and mode (default: no). A lag fitted in its place comes out too long.
    pub dead_time: bool,
    /// Least hold [s] the record must contain when creep is identified (default 9.5 s: a
    /// calibration's shortest creep hold is 10 s, less what the amplifier's slew takes off its
    /// start at high rates: a 60 V step at 100 kV/s is 6 samples at 10 kHz).
    pub min_hold_s: f64,
    /// Constant voltage needed before and after the step the dynamics are fitted on [s]
    /// (default 0.1 s: several lag time constants and bending decay times).
    pub step_window_s: f64,
    /// Largest voltage step the dynamics are fitted on [V], `> 0` (default `inf`). Keep it
    /// below what the amplifier slews in one sample: a slewed step looks like extra lag.
    pub step_max_v: f64,
    /// The steps the dynamics are fitted on, by their first samples (the first at the new
    /// voltage), each with `step_window_s` of constant voltage on both sides and at most
    /// `step_max_v`; empty (default): every such step of the record's smallest size (within
    /// 1.5× the smallest). Either way a step is fitted only where a fifth of its window or more
    /// was read (`y` NaN: missing); missing readings are left out, not interpolated (interpolated
    /// just after the edge they would read as extra lag). A step named twice counts once. Several
    /// steps are fitted together (one misfit summed over their windows, each with its own
    /// level, size and drift): at 1 kHz a 1 ms lag shows in three or four samples of each
    /// step, so the sensor noise and the sampling jitter on one step move the fitted lag by a
    /// few per cent, and `n` steps divide that by `√n` or more.
    pub steps_at: Vec<usize>,
    /// Options of the hysteresis stage.
    pub hysteresis: IdentifyOptions,
    /// The hysteresis family the last stage fits, with or without an input map (default: the
    /// paper's Bouc-Wen without a map, the model exactly as before).
    pub family: FamilyOptions,
}

impl ModelIdentifyOptions {
    /// Creep on one mode per decade from 0.1 s to 1000 s, a lag, no bending mode, for a
    /// record sampled at `fs_hz`.
    pub fn new(fs_hz: f64) -> Self {
        Self {
            fs_hz,
            creep_taus_s: log_spaced_taus(0.1, 1000.0, 1),
            creep_shared_from_s: None,
            lag: true,
            bending: false,
            dead_time: false,
            min_hold_s: 9.5,
            step_window_s: 0.1,
            step_max_v: f64::INFINITY,
            steps_at: Vec::new(),
            hysteresis: IdentifyOptions::default(),
            family: FamilyOptions::default(),
        }
    }
}

/// `per_decade` time constants per decade from `tau_min_s` to `tau_max_s` [s], both ends
/// included (`0 < tau_min_s ≤ tau_max_s`, `per_decade ≥ 1`; otherwise empty).
///
/// ```
/// let t = piezolin_core::identify_model::log_spaced_taus(0.1, 100.0, 1);
/// assert_eq!(t.len(), 4);
/// assert!((t[3] - 100.0).abs() < 1e-9);
/// ```
pub fn log_spaced_taus(tau_min_s: f64, tau_max_s: f64, per_decade: usize) -> Vec<f64> {
    if !(tau_min_s > 0.0 && tau_max_s >= tau_min_s && tau_max_s.is_finite()) || per_decade == 0 {
        return Vec::new();
    }
    let decades = math::ln(tau_max_s / tau_min_s) / core::f64::consts::LN_10;
    let n = math::round(decades * per_decade as f64) as usize;
    (0..=n).map(|i| tau_min_s * math::exp(core::f64::consts::LN_10 * i as f64 / per_decade as f64)).collect()
}

/// An identified [`ModelParams`] and how well it fits.
///
/// ```
/// use piezolin_core::{BoucWenParams, Model, ModelIdentifyOptions, ModelParams, identify_model};
/// // A lag-free, creep-free record: two sine periods identify the hysteresis alone.
/// let fs = 200.0;
/// let u: Vec<f64> = (0..400).map(|k| 80.0 * (k as f64 * std::f64::consts::TAU / 200.0).sin()).collect();
/// let mut m = Model::new(ModelParams::hysteresis_only(BoucWenParams::PAPER), fs).unwrap();
/// let mut y = vec![0.0; u.len()];
/// m.simulate_into(&u, fs, &mut y).unwrap();
/// let opts = ModelIdentifyOptions { creep_taus_s: vec![], lag: false, ..ModelIdentifyOptions::new(fs) };
/// let fit = identify_model(&u, &y, &opts).unwrap();
/// assert!((fit.model.hysteresis.bouc_wen().unwrap().dp - 1.6).abs() < 1e-6 && fit.fit.rmse < 1e-6);
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct ModelFit {
    /// The identified model.
    pub model: ModelParams,
    /// The hysteresis stage's fit: its `rmse`, `nrmse`, `r2` are those of the whole model's
    /// output error, its `offset` the output offset [µm], its standard errors by name, its
    /// margin the model's over its voltage range.
    pub fit: HysteresisFit,
    /// The first samples of the steps the dynamics were fitted on (empty without dynamics).
    pub steps: Vec<usize>,
}

/// Identifies the complete model from voltages `u` [V] and displacements `y` [µm].
///
/// ```
/// use piezolin_core::identify_model::{identify_model, ModelIdentifyOptions};
/// let e = identify_model(&[0.0; 100], &[0.0; 100], &ModelIdentifyOptions::new(1000.0)).unwrap_err();
/// assert!(e.to_string().contains("lag"), "{e}");
/// ```
pub fn identify_model(u: &[f64], y: &[f64], opts: &ModelIdentifyOptions) -> Result<ModelFit, IdentifyError> {
    check_record(u, y, opts)?;
    let ts = 1.0 / opts.fs_hz;
    let window = math::ceil(opts.step_window_s * opts.fs_hz) as usize;
    let dynamic = opts.lag || opts.bending;
    let step_starts = if dynamic { dynamics_steps(u, y, opts, window)? } else { Vec::new() };
    let creep_wanted = !opts.creep_taus_s.is_empty();
    if creep_wanted {
        let longest = holds(u, 1).iter().map(|&(a, b)| b - a).max().unwrap_or(0) as f64 * ts;
        if longest < opts.min_hold_s {
            return Err(IdentifyError::NoLongHold { needed_s: opts.min_hold_s, longest_s: longest });
        }
    }
    // The fitted gains' columns: each mode its own, or the shared one (the first shared mode's).
    let shared_from = opts.creep_shared_from_s.unwrap_or(f64::INFINITY);
    let first_shared = opts.creep_taus_s.iter().position(|&t| t >= shared_from);
    let column: Vec<usize> = (opts.creep_taus_s.iter().enumerate())
        .map(|(i, &t)| match first_shared {
            Some(j) if t >= shared_from => j,
            _ => i,
        })
        .collect();
    let mut creep_k = vec![0.0; opts.creep_taus_s.len()];
    let mut lag_tau = None;
    let mut mode = None;
    let mut dead_time_s = 0.0;
    let mut dynamics = Dynamics::none(ts);
    let parts = DynamicsParts { lag: opts.lag, bending: opts.bending, dead_time: opts.dead_time };
    let rounds = if dynamic && creep_wanted { 3 } else { 1 };
    let mut regressors: Vec<Vec<f64>> = Vec::new();
    let mut fitted_steps = step_starts.clone();
    for _ in 0..rounds {
        if !step_starts.is_empty() {
            // The record with the creep found so far removed, after each step.
            let all: Vec<Vec<f64>> = (step_starts.iter())
                .map(|&k| {
                    // From PRE_STEP_SAMPLES before the step; of a hold before it shorter than
                    // that (a window of fewer samples), the missing ones read as not read.
                    let pre = PRE_STEP_SAMPLES.min(window);
                    let k0 = k - pre;
                    let mut yw: Vec<f64> = core::iter::repeat_n(f64::NAN, PRE_STEP_SAMPLES - pre)
                        .chain(y[k0..k + window].iter().copied())
                        .collect();
                    for (r, c) in regressors.iter().zip(&creep_k) {
                        for (v, &x) in yw[PRE_STEP_SAMPLES - pre..].iter_mut().zip(&r[k0..]) {
                            *v -= c * x;
                        }
                    }
                    yw
                })
                .collect();
            let kept = consistent_steps(&all, ts);
            fitted_steps = kept.iter().map(|&i| step_starts[i]).collect();
            let windows: Vec<Vec<f64>> = kept.iter().map(|&i| all[i].clone()).collect();
            (lag_tau, mode, dead_time_s) = fit_dynamics(&windows, ts, parts);
            dynamics = Dynamics::new(lag_tau, mode, dead_time_s, ts)
                .ok_or(IdentifyError::NotConverged { iterations: 0, rmse: f64::NAN })?;
        }
        if creep_wanted {
            regressors = opts
                .creep_taus_s
                .iter()
                .map(|&tau| {
                    let mut lp = Lag::new(tau, ts).expect("tau checked positive");
                    let slow: Vec<f64> = u.iter().map(|&v| lp.step(v)).collect();
                    dynamics.filter(&slow)
                })
                .collect();
            let settle = settle_samples(&dynamics, ts);
            let skip = skip_samples(&dynamics, ts);
            let mut columns: Vec<Vec<f64>> = vec![Vec::new(); regressors.len()];
            for (r, &c) in regressors.iter().zip(&column) {
                if columns[c].is_empty() {
                    columns[c].clone_from(r);
                } else {
                    columns[c].iter_mut().zip(r).for_each(|(a, b)| *a += b);
                }
            }
            let used: Vec<usize> = (0..columns.len()).filter(|&c| !columns[c].is_empty()).collect();
            let fitted: Vec<Vec<f64>> = used.iter().map(|&c| core::mem::take(&mut columns[c])).collect();
            let gains = fit_creep(y, &fitted, &holds(u, settle + 2), skip, FreeResponse::new(&dynamics, ts));
            creep_k =
                column.iter().map(|c| gains[used.iter().position(|u| u == c).expect("every column used")]).collect();
        }
    }
    let mut z = y.to_vec();
    for (r, k) in regressors.iter().zip(&creep_k) {
        for (v, rk) in z.iter_mut().zip(r) {
            *v -= k * rk;
        }
    }
    let fit = identify_family_through(u, &z, &opts.hysteresis, &opts.family, dynamic.then_some(&dynamics))?;
    // The whole model's output error is the hysteresis stage's: the creep part is exact.
    let base = ModelParams::hysteresis_only(fit.hysteresis.clone());
    let model = ModelParams {
        creep: opts.creep_taus_s.iter().zip(&creep_k).map(|(&tau_s, &k)| CreepMode { k_um_per_v: k, tau_s }).collect(),
        lag_tau_s: lag_tau,
        bending: mode,
        input_map: fit.input_map,
        dead_time_s,
        // The paper's model is valid for any voltage, as before; the others over the fit's range.
        voltage_range_v: if opts.family.is_paper() { base.voltage_range_v } else { fit.voltage_range_v },
        ..base
    };
    Ok(ModelFit { model, fit, steps: fitted_steps })
}

/// The steps the dynamics are fitted on (see [`ModelIdentifyOptions::steps_at`]), each with
/// `window` samples after its first; errors name what is missing.
fn dynamics_steps(
    u: &[f64],
    y: &[f64],
    opts: &ModelIdentifyOptions,
    window: usize,
) -> Result<Vec<usize>, IdentifyError> {
    let no_step = |at| IdentifyError::NoStep { window_s: opts.step_window_s, max_v: opts.step_max_v, at };
    let candidates = if opts.steps_at.is_empty() {
        smallest_steps(u, window, opts.step_max_v)
    } else {
        let found: Vec<usize> = steps(u, window, opts.step_max_v).collect();
        if let Some(&k) = opts.steps_at.iter().find(|k| !found.contains(k)) {
            return Err(no_step(Some(k)));
        }
        let mut named = opts.steps_at.clone();
        named.sort_unstable();
        named.dedup();
        named
    };
    if candidates.is_empty() {
        return Err(no_step(None));
    }
    read_steps(y, &candidates, window).map_err(|best| IdentifyError::StepsWithoutReadings {
        steps: candidates.len(),
        window_s: opts.step_window_s,
        needed_percent: 100.0 * MIN_STEP_READINGS,
        best_percent: 100.0 * best,
    })
}

/// The record's and options' own checks, before anything is fitted.
fn check_record(u: &[f64], y: &[f64], opts: &ModelIdentifyOptions) -> Result<(), IdentifyError> {
    check_same_len("u", u, "y", y)?;
    check_finite("u", u)?;
    check_readings("y", y)?;
    let positive = |name, v: f64| {
        if v.is_finite() && v > 0.0 {
            Ok(())
        } else {
            Err(InputError::OutOfRange { name, value: v, expected: "finite and > 0" })
        }
    };
    positive("fs_hz", opts.fs_hz)?;
    positive("min_hold_s", opts.min_hold_s)?;
    positive("step_window_s", opts.step_window_s)?;
    if opts.step_max_v.is_nan() || opts.step_max_v <= 0.0 {
        return Err(InputError::OutOfRange {
            name: "step_max_v",
            value: opts.step_max_v,
            expected: "> 0 V (inf allowed)",
        }
        .into());
    }
    for &t in &opts.creep_taus_s {
        positive("creep_taus_s", t)?;
    }
    if let Some(t) = opts.creep_shared_from_s {
        positive("creep_shared_from_s", t)?;
    }
    Ok(())
}

/// Runs of constant `u` at least `min_len` samples long, as `[start, end)`.
fn holds(u: &[f64], min_len: usize) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut start = 0;
    for k in 1..=u.len() {
        if k == u.len() || u[k] != u[start] {
            if k - start >= min_len {
                out.push((start, k));
            }
            start = k;
        }
    }
    out
}

/// The first samples of the voltage steps of at most `max_v` [V] with `window` constant
/// samples before and after them (the step's sample included in the after-hold), in order.
fn steps(u: &[f64], window: usize, max_v: f64) -> impl Iterator<Item = usize> + '_ {
    let hs = holds(u, window);
    let starts: Vec<usize> = hs.windows(2).filter(|w| w[0].1 == w[1].0).map(|w| w[1].0).collect();
    starts.into_iter().filter(move |&k| (u[k] - u[k - 1]).abs() <= max_v)
}

/// How much larger than the smallest qualifying step a step may be and still be fitted by
/// default: the record's dynamics steps are its smallest ones, repeated.
const STEP_SIZE_CLASS: f64 = 1.5;

/// The [`steps`] of the record's smallest size: within [`STEP_SIZE_CLASS`] of the smallest.
fn smallest_steps(u: &[f64], window: usize, max_v: f64) -> Vec<usize> {
    let size = |k: usize| (u[k] - u[k - 1]).abs();
    let all: Vec<usize> = steps(u, window, max_v).collect();
    let smallest = all.iter().map(|&k| size(k)).fold(f64::INFINITY, f64::min);
    all.into_iter().filter(|&k| size(k) <= STEP_SIZE_CLASS * smallest).collect()
}

/// The least share of a step's window that must be read (not NaN) for it to be fitted. A
/// loaded machine skips a tick in ten, or in three at worst, each skipped tick leaves a tick
/// without a reading and a reading sampled late is left out: every step must still count;
/// the fit itself uses what was read.
const MIN_STEP_READINGS: f64 = 0.2;

/// The `steps` whose `window` samples from their first hold readings for at least
/// [`MIN_STEP_READINGS`] of the window; `Err` with the best share when none does.
fn read_steps(y: &[f64], steps: &[usize], window: usize) -> Result<Vec<usize>, f64> {
    let share = |k: usize| y[k..k + window].iter().filter(|v| !v.is_nan()).count() as f64 / window as f64;
    let read: Vec<usize> = steps.iter().copied().filter(|&k| share(k) >= MIN_STEP_READINGS).collect();
    if read.is_empty() {
        Err(steps.iter().map(|&k| share(k)).fold(0.0, f64::max))
    } else {
        Ok(read)
    }
}

/// Creep gains by non-negative least squares over every hold from `skip` samples after its
/// start. During a hold the hysteresis's output is constant, so the output moves by creep and
/// by `G` still answering the step that began the hold: the hold's mean and `G`'s free
/// responses are projected out of the output and the regressors, hold by hold. That keeps the
/// creep modes faster than `G` settles (tens of ms behind a lightly damped bending mode) in
/// the fit, where waiting for `G` to settle would leave them to the hysteresis stage.
fn fit_creep(
    y: &[f64],
    regressors: &[Vec<f64>],
    holds: &[(usize, usize)],
    skip: usize,
    mut free: FreeResponse,
) -> Vec<f64> {
    let n = regressors.len();
    let m = free.len();
    let mut ata = DMatrix::<f64>::zeros(n, n);
    let mut atb = DVector::<f64>::zeros(n);
    let (mut row, mut basis) = (vec![0.0; n], vec![0.0; m]);
    for &(a, b) in holds {
        let a = a + skip;
        // Only the readings there are count (NaN: missing); the free responses run on.
        let read = |k: &usize| !y[*k].is_nan();
        let count = (a..b).filter(read).count();
        if count == 0 {
            continue;
        }
        let len = count as f64;
        // Pass 1: the hold's means, so that the sums below are of centred values.
        let y_mean = (a..b).filter(read).map(|k| y[k]).sum::<f64>() / len;
        let r_mean: Vec<f64> =
            regressors.iter().map(|r| (a..b).filter(read).map(|k| r[k]).sum::<f64>() / len).collect();
        let mut e_mean = vec![0.0; m];
        free.restart();
        for k in a..b {
            free.next_into(&mut basis);
            if read(&k) {
                e_mean.iter_mut().zip(&basis).for_each(|(s, v)| *s += v / len);
            }
        }
        // Pass 2: the normal equations of the hold, with and against the free responses.
        let mut rr = DMatrix::<f64>::zeros(n, n);
        let mut ry = DVector::<f64>::zeros(n);
        let mut ee = DMatrix::<f64>::zeros(m, m);
        let mut er = DMatrix::<f64>::zeros(m, n);
        let mut ey = DVector::<f64>::zeros(m);
        free.restart();
        for k in a..b {
            free.next_into(&mut basis);
            if !read(&k) {
                continue;
            }
            for (v, (r, mean)) in row.iter_mut().zip(regressors.iter().zip(&r_mean)) {
                *v = r[k] - mean;
            }
            basis.iter_mut().zip(&e_mean).for_each(|(v, mean)| *v -= mean);
            let dy = y[k] - y_mean;
            for i in 0..n {
                ry[i] += row[i] * dy;
                for j in i..n {
                    rr[(i, j)] += row[i] * row[j];
                }
            }
            for p in 0..m {
                ey[p] += basis[p] * dy;
                for q in p..m {
                    ee[(p, q)] += basis[p] * basis[q];
                }
                for i in 0..n {
                    er[(p, i)] += basis[p] * row[i];
                }
            }
        }
        rr.fill_lower_triangle_with_upper_triangle();
        if m > 0 {
            ee.fill_lower_triangle_with_upper_triangle();
            // A hold too short to tell the free responses apart tells nothing about creep.
            let Some(chol) = ee.cholesky() else {
                continue;
            };
            rr -= er.transpose() * chol.solve(&er);
            ry -= er.transpose() * chol.solve(&ey);
        }
        ata += rr;
        atb += ry;
    }
    minimize::nnls(&ata, &atb)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::boucwen::BoucWenParams;
    use crate::linear::BendingMode;
    use crate::model::Model;

    /// A calibration-like record: a sine with reversals, a short rest, then steps with holds.
    fn record(fs: f64) -> Vec<f64> {
        let mut u = vec![0.0; (0.2 * fs) as usize];
        let n = (fs * 1.0) as usize;
        u.extend((0..n).map(|k| 70.0 * math::sin(core::f64::consts::TAU * 2.0 * k as f64 / fs)));
        u.extend(vec![0.0; (0.3 * fs) as usize]);
        for (level, hold_s) in [(50.0, 15.0), (-40.0, 15.0), (10.0, 5.0)] {
            u.extend(vec![level; (hold_s * fs) as usize]);
        }
        u
    }

    fn truth() -> ModelParams {
        ModelParams {
            creep: vec![
                CreepMode { k_um_per_v: 0.032, tau_s: 0.5 },
                CreepMode { k_um_per_v: 0.048, tau_s: 5.0 },
                CreepMode { k_um_per_v: 0.040, tau_s: 50.0 },
            ],
            lag_tau_s: Some(1e-3),
            bending: Some(BendingMode { freq_hz: 150.0, damping: 0.05 }),
            ..ModelParams::hysteresis_only(BoucWenParams::PAPER)
        }
    }

    fn gaussian(seed: u64, n: usize) -> Vec<f64> {
        let mut rng = crate::rng::Rng::new(seed);
        (0..n).map(|_| rng.gaussian()).collect()
    }

    fn rel(a: f64, b: f64) -> f64 {
        (a - b).abs() / b.abs()
    }

    #[test]
    fn recovers_creep_lag_bending_and_hysteresis() {
        let fs = 2000.0;
        let u = record(fs);
        let p = truth();
        let mut m = Model::new(p.clone(), fs).unwrap();
        let mut y = vec![0.0; u.len()];
        m.simulate_into(&u, fs, &mut y).unwrap();
        let opts =
            ModelIdentifyOptions { creep_taus_s: vec![0.5, 5.0, 50.0], bending: true, ..ModelIdentifyOptions::new(fs) };
        let got = identify_model(&u, &y, &opts).unwrap();
        let q = &got.model;
        for (a, b) in q.creep.iter().zip(&p.creep) {
            assert!(rel(a.k_um_per_v, b.k_um_per_v) < 0.01, "{:?}", q.creep);
        }
        assert!(rel(q.lag_tau_s.unwrap(), 1e-3) < 0.01, "{:?}", q.lag_tau_s);
        let (b, t) = (q.bending.unwrap(), p.bending.unwrap());
        assert!(rel(b.freq_hz, t.freq_hz) < 0.01 && rel(b.damping, t.damping) < 0.01, "{b:?}");
        let (h, th) = (q.hysteresis.bouc_wen().unwrap(), p.hysteresis.bouc_wen().unwrap());
        for (a, b) in [(h.dp, th.dp), (h.a, th.a), (h.b, th.b), (h.gamma, th.gamma)] {
            assert!(rel(a, b) < 0.01, "{h:?}");
        }
        assert!(got.fit.nrmse < 1e-3, "{}", got.fit.nrmse);
    }

    #[test]
    fn errors_name_what_the_record_lacks() {
        let fs = 1000.0;
        let u: Vec<f64> = (0..5000).map(|k| 50.0 * math::sin(f64::from(k) * 0.01)).collect();
        let y = u.clone();
        let e = identify_model(&u, &y, &ModelIdentifyOptions::new(fs)).unwrap_err();
        assert_eq!(e, IdentifyError::NoStep { window_s: 0.1, max_v: f64::INFINITY, at: None });
        assert!(alloc::format!("{e}").contains("lag and bending mode cannot be identified"));
        let mut u2 = vec![0.0; 500];
        u2.extend(vec![30.0; 3000]);
        u2.extend(u.iter().copied());
        let y2 = u2.clone();
        let opts = ModelIdentifyOptions { lag: false, ..ModelIdentifyOptions::new(fs) };
        let e = identify_model(&u2, &y2, &opts).unwrap_err();
        assert!(matches!(e, IdentifyError::NoLongHold { .. }), "{e:?}");
        assert!(alloc::format!("{e}").starts_with("no hold longer than 9.5 s"), "{e}");
        let opts = ModelIdentifyOptions { fs_hz: 0.0, ..ModelIdentifyOptions::new(fs) };
        assert!(matches!(
            identify_model(&u, &y, &opts),
            Err(IdentifyError::Input(InputError::OutOfRange { name: "fs_hz", .. }))
        ));
    }

    #[test]
    fn steps_default_to_the_smallest_and_missing_readings_are_left_out_not_interpolated() {
        // The record's steps: 0 → 50 V, 50 → −40 V (the largest) and −40 → 10 V. By default the
        // two 50 V steps are fitted (the smallest size class). The largest is then named, its
        // 4 ms after the edge lost: interpolated they read as a longer lag; left missing (NaN)
        // the fit uses the readings there are and gives the lag back.
        let fs = 2000.0;
        let u = record(fs);
        let p = ModelParams { bending: None, ..truth() };
        let mut m = Model::new(p, fs).unwrap();
        let mut y = vec![0.0; u.len()];
        m.simulate_into(&u, fs, &mut y).unwrap();
        let window = (0.1 * fs) as usize;
        let first = ((0.2 + 1.0 + 0.3) * fs) as usize;
        let largest = first + 15 * 2000;
        assert_eq!(steps(&u, window, f64::INFINITY).collect::<Vec<_>>(), [first, largest, largest + 15 * 2000]);
        assert_eq!(smallest_steps(&u, window, f64::INFINITY), [first, largest + 15 * 2000]);
        let (a, b) = (largest - 1, largest + 8);
        let mut interpolated = y.clone();
        let mut missing = y.clone();
        for k in a + 1..b {
            interpolated[k] = y[a] + (y[b] - y[a]) * (k - a) as f64 / (b - a) as f64;
            missing[k] = f64::NAN;
        }
        let taus = vec![0.5, 5.0, 50.0];
        let opts = ModelIdentifyOptions { creep_taus_s: taus, ..ModelIdentifyOptions::new(fs) };
        let by_default = identify_model(&u, &interpolated, &opts).unwrap().model.lag_tau_s.unwrap();
        assert!(rel(by_default, 1e-3) < 0.01, "{by_default}");
        let named = ModelIdentifyOptions { steps_at: vec![largest], ..opts.clone() };
        let biased = identify_model(&u, &interpolated, &named).unwrap().model.lag_tau_s.unwrap();
        assert!(rel(biased, 1e-3) > 0.2, "{biased}");
        let lag = identify_model(&u, &missing, &named).unwrap().model.lag_tau_s.unwrap();
        assert!(rel(lag, 1e-3) < 0.01, "{lag}");
        let wrong = ModelIdentifyOptions { steps_at: vec![first, first + 1], ..opts.clone() };
        let e = identify_model(&u, &y, &wrong).unwrap_err();
        assert_eq!(e, IdentifyError::NoStep { window_s: 0.1, max_v: f64::INFINITY, at: Some(first + 1) });
        assert!(alloc::format!("{e}").starts_with(&alloc::format!("steps_at: {} is not", first + 1)), "{e}");
        // A step whose window is mostly unread cannot be fitted, and says so.
        let mut unread = y.clone();
        for k in [first, largest + 15 * 2000] {
            unread[k..k + 7 * window / 8].fill(f64::NAN);
        }
        let e = identify_model(&u, &unread, &opts).unwrap_err();
        let needed_percent = 20.0;
        assert_eq!(
            e,
            IdentifyError::StepsWithoutReadings { steps: 2, window_s: 0.1, needed_percent, best_percent: 12.5 }
        );
        assert!(alloc::format!("{e}").contains("none of the 2 voltage step(s)"), "{e}");
    }

    #[test]
    fn several_steps_named_average_the_noise_out_of_the_lag() {
        // A 1 kHz calibration: a 1 ms lag shows in three or four samples after each 5 V step,
        // so 15 nm of sensor noise moves the lag fitted on one step by about a per cent. Six
        // steps fitted together must scatter at least twice less (√6 from the noise alone;
        // measured 0.73 % RMS from the first step, 0.21 % from all six).
        let fs = 1000.0;
        let mut u: Vec<f64> = (0..2000).map(|k| 70.0 * math::sin(core::f64::consts::TAU * f64::from(k) / fs)).collect();
        let mut starts = Vec::new();
        for _ in 0..6 {
            u.extend(vec![0.0; 500]);
            starts.push(u.len());
            u.extend(vec![5.0; 500]);
        }
        u.extend(vec![0.0; 500]);
        let p = ModelParams { creep: vec![], bending: None, ..truth() };
        let mut clean = vec![0.0; u.len()];
        Model::new(p, fs).unwrap().simulate_into(&u, fs, &mut clean).unwrap();
        let opts = ModelIdentifyOptions { creep_taus_s: vec![], ..ModelIdentifyOptions::new(fs) };
        let (mut one, mut six) = (Vec::new(), Vec::new());
        for seed in 1..=8 {
            let y: Vec<f64> = clean.iter().zip(gaussian(seed, u.len())).map(|(v, e)| v + 0.015 * e).collect();
            let lag = |steps_at: Vec<usize>| {
                let o = ModelIdentifyOptions { steps_at, ..opts.clone() };
                rel(identify_model(&u, &y, &o).unwrap().model.lag_tau_s.unwrap(), 1e-3)
            };
            one.push(lag(vec![starts[0]]));
            six.push(lag(starts.clone()));
        }
        let rms = |e: &[f64]| math::sqrt(e.iter().map(|v| v * v).sum::<f64>() / e.len() as f64);
        assert!(rms(&one) > 0.004, "one step: {one:?}");
        assert!(rms(&six) < rms(&one) / 2.0, "six steps: {six:?}, one: {one:?}");
    }

    #[test]
    fn a_step_the_actuator_saw_late_is_left_out_of_the_dynamics() {
        // Six 5 V steps up and down at 1 kHz; at the third the actuator got the new voltage
        // two samples late (its node stalled), though the record says it on time. Fitted
        // together, that step alone made the lag a fifth long; its own lag is far from the
        // others', so it is left out, and the lag is right.
        let fs = 1000.0;
        let mut u: Vec<f64> = (0..2000).map(|k| 70.0 * math::sin(core::f64::consts::TAU * f64::from(k) / fs)).collect();
        let mut starts = Vec::new();
        for _ in 0..6 {
            u.extend(vec![0.0; 500]);
            starts.push(u.len());
            u.extend(vec![5.0; 500]);
        }
        u.extend(vec![0.0; 500]);
        let p = ModelParams { creep: vec![], bending: None, ..truth() };
        let seen = |u: &[f64]| {
            let mut y = vec![0.0; u.len()];
            Model::new(p.clone(), fs).unwrap().simulate_into(u, fs, &mut y).unwrap();
            y
        };
        let mut applied = u.clone();
        applied[starts[2]] = 0.0;
        applied[starts[2] + 1] = 0.0;
        let y = seen(&applied);
        let opts = ModelIdentifyOptions { creep_taus_s: vec![], ..ModelIdentifyOptions::new(fs) };
        let fit = identify_model(&u, &y, &opts).unwrap();
        let ups: Vec<usize> = fit.steps.iter().copied().filter(|&k| u[k] > u[k - 1]).collect();
        assert_eq!(ups, [starts[0], starts[1], starts[3], starts[4], starts[5]]);
        assert!(rel(fit.model.lag_tau_s.unwrap(), 1e-3) < 1e-3, "{:?}", fit.model.lag_tau_s);
        let together = ModelIdentifyOptions { steps_at: starts.clone(), ..opts };
        let two = ModelIdentifyOptions { steps_at: vec![starts[1], starts[2]], ..together.clone() };
        let joint = identify_model(&u, &y, &two).unwrap().model.lag_tau_s.unwrap();
        assert!(rel(joint, 1e-3) > 0.2, "{joint}");
    }

    #[test]
    fn creep_faster_than_the_bending_mode_settles_is_identified() {
        // A 20 ms creep mode behind a 150 Hz, ζ = 0.02 bending mode, which rings for about
        // 0.8 s after each step: waiting for it to settle, the creep fit saw nothing of the
        // fast mode and left it to the hysteresis stage (dp too large, a loop at 5–20 Hz).
        // The same with the lag alone and with the mode alone (one and two free responses).
        let fs = 2000.0;
        let u = record(fs);
        let mode = BendingMode { freq_hz: 150.0, damping: 0.02 };
        for (lag_tau_s, bending) in [(Some(1e-3), Some(mode)), (Some(1e-3), None), (None, Some(mode))] {
            let p = ModelParams {
                creep: vec![CreepMode { k_um_per_v: 0.012, tau_s: 0.02 }, CreepMode { k_um_per_v: 0.040, tau_s: 5.0 }],
                lag_tau_s,
                bending,
                ..truth()
            };
            let mut m = Model::new(p.clone(), fs).unwrap();
            let mut y = vec![0.0; u.len()];
            m.simulate_into(&u, fs, &mut y).unwrap();
            let opts = ModelIdentifyOptions {
                creep_taus_s: vec![0.02, 5.0],
                lag: lag_tau_s.is_some(),
                bending: bending.is_some(),
                ..ModelIdentifyOptions::new(fs)
            };
            let q = identify_model(&u, &y, &opts).unwrap().model;
            for (a, b) in q.creep.iter().zip(&p.creep) {
                assert!(rel(a.k_um_per_v, b.k_um_per_v) < 0.01, "{lag_tau_s:?} {bending:?}: {:?}", q.creep);
            }
            assert!(
                rel(q.hysteresis.bouc_wen().unwrap().dp, p.hysteresis.bouc_wen().unwrap().dp) < 1e-3,
                "{lag_tau_s:?} {bending:?}: {:?}",
                q.hysteresis
            );
            if lag_tau_s.is_some() {
                assert!(rel(q.lag_tau_s.unwrap(), 1e-3) < 0.01, "{bending:?}: {:?}", q.lag_tau_s);
            }
            if bending.is_some() {
                let b = q.bending.unwrap();
                assert!(rel(b.freq_hz, 150.0) < 0.01 && rel(b.damping, 0.02) < 0.01, "{lag_tau_s:?}: {b:?}");
            }
        }
    }

    #[test]
    fn shared_creep_gain_extrapolates_to_modes_slower_than_the_holds() {
        // Creep that follows the logarithmic law from 5 s on (equal gains a decade apart),
        // with a 500 s mode the record's 15 s holds cannot see on its own: sharing the gain
        // from 5 s recovers it, and the 0.5 s mode keeps its own.
        let fs = 1000.0;
        let u = record(fs);
        let law = |tau_s, k_um_per_v| CreepMode { k_um_per_v, tau_s };
        let p = ModelParams {
            creep: vec![law(0.5, 0.03), law(5.0, 0.04), law(50.0, 0.04), law(500.0, 0.04)],
            lag_tau_s: None,
            bending: None,
            ..ModelParams::hysteresis_only(BoucWenParams::PAPER)
        };
        let mut m = Model::new(p.clone(), fs).unwrap();
        let mut y = vec![0.0; u.len()];
        m.simulate_into(&u, fs, &mut y).unwrap();
        let opts = ModelIdentifyOptions {
            creep_taus_s: vec![0.5, 5.0, 50.0, 500.0],
            creep_shared_from_s: Some(5.0),
            lag: false,
            ..ModelIdentifyOptions::new(fs)
        };
        let got = identify_model(&u, &y, &opts).unwrap().model;
        for (a, b) in got.creep.iter().zip(&p.creep) {
            assert!(rel(a.k_um_per_v, b.k_um_per_v) < 0.01, "{:?}", got.creep);
        }
        let bad = ModelIdentifyOptions { creep_shared_from_s: Some(0.0), ..opts };
        assert!(matches!(
            identify_model(&u, &y, &bad),
            Err(IdentifyError::Input(InputError::OutOfRange { name: "creep_shared_from_s", .. }))
        ));
    }

    /// The record of [`record`] with its sine decaying from 70 V to 30 V (nested minor loops).
    fn nested_record(fs: f64) -> Vec<f64> {
        let mut u = record(fs);
        let (start, n) = ((0.2 * fs) as usize, (fs * 1.0) as usize);
        for k in 0..n {
            u[start + k] *= 1.0 - 0.6 * k as f64 / n as f64;
        }
        u
    }

    fn simulate(p: &ModelParams, u: &[f64], fs: f64) -> Vec<f64> {
        let mut y = vec![0.0; u.len()];
        Model::new(p.clone(), fs).unwrap().simulate_into(u, fs, &mut y).unwrap();
        y
    }

    #[test]
    fn every_family_with_creep_lag_dead_time_and_a_mode() {
        // A noise-free record of an asymmetric actuator behind a field-dependent gain, with
        // creep, a 1 ms lag, a 150 Hz mode and 1.5 samples of dead time at 2 kHz: the dynamics
        // and the dead time within 1 %, the creep gains within 1 %, the output within 0.1 % and
        // the model invertible over the record's range. (Behind the dynamics the map and the
        // family's curvature trade off: the parameters are checked by identify_families' tests.)
        use crate::generalized_boucwen::GeneralizedBoucWenParams;
        use crate::hysteresis::HysteresisParams;
        use crate::identify_families::HysteresisFamily;
        use crate::input_map::InputMap;
        use crate::prandtl_ishlinskii::{Play, PrandtlIshlinskiiParams};
        let fs = 2000.0;
        let u = nested_record(fs);
        let map = InputMap { c2_per_v: 2e-4, c3_per_v2: 5e-6 };
        let gbw = GeneralizedBoucWenParams {
            dp: 1.5,
            alpha: 0.8,
            beta: [0.006, 0.01, 0.001, -0.001, 0.0005, 0.001, -0.0005],
        };
        let range = crate::identify_families::voltage_range(&u);
        let w = |j: usize| 0.5 * (range.1 - range.0) / 13.0 * j as f64;
        let plays = PrandtlIshlinskiiParams {
            p0_um_per_v: 1.0,
            plays: (1..=12).map(|j| Play::shifted(w(j), 0.1 * w(j), 0.3 / j as f64)).collect(),
        };
        for (family, hysteresis) in [
            (HysteresisFamily::GeneralizedBoucWen, HysteresisParams::from(gbw)),
            (HysteresisFamily::PrandtlIshlinskii, plays.into()),
        ] {
            let p = ModelParams {
                hysteresis: hysteresis.clone(),
                input_map: Some(map),
                dead_time_s: 1.5 / fs,
                voltage_range_v: (-100.0, 100.0),
                ..truth()
            };
            let y = simulate(&p, &u, fs);
            let opts = ModelIdentifyOptions {
                creep_taus_s: vec![0.5, 5.0, 50.0],
                bending: true,
                dead_time: true,
                family: FamilyOptions { family, input_map: true, plays: 12, ..FamilyOptions::default() },
                ..ModelIdentifyOptions::new(fs)
            };
            let got = identify_model(&u, &y, &opts).unwrap();
            let q = &got.model;
            assert!(rel(q.lag_tau_s.unwrap(), 1e-3) < 0.01, "{family:?}: {:?}", q.lag_tau_s);
            assert!(rel(q.dead_time_s * fs, 1.5) < 0.01, "{family:?}: {} samples", q.dead_time_s * fs);
            let (b, t) = (q.bending.unwrap(), p.bending.unwrap());
            assert!(rel(b.freq_hz, t.freq_hz) < 0.01 && rel(b.damping, t.damping) < 0.01, "{b:?}");
            for (a, b) in q.creep.iter().zip(&p.creep) {
                assert!(rel(a.k_um_per_v, b.k_um_per_v) < 0.01, "{family:?}: {:?}", q.creep);
            }
            assert_eq!(q.voltage_range_v, range);
            assert!(got.fit.nrmse < 1e-3 && got.fit.invertible, "{:?}", got.fit);
            assert!(Model::new(q.clone(), fs).is_ok());
        }
    }

    /// The paper's hysteresis behind a lag of `lag_tau_s` and a dead time of `dead_time_s` [s].
    fn lag_and_delay(lag_tau_s: f64, dead_time_s: f64) -> ModelParams {
        ModelParams { creep: vec![], bending: None, lag_tau_s: Some(lag_tau_s), dead_time_s, ..truth() }
    }

    /// `sine` samples of a 70 V sine of `period` samples, then six 5 V steps up and down, each
    /// level held `hold` samples, and `hold` at 0 V.
    fn sine_then_steps(sine: u32, period: f64, hold: usize) -> Vec<f64> {
        let mut u: Vec<f64> =
            (0..sine).map(|k| 70.0 * math::sin(core::f64::consts::TAU * f64::from(k) / period)).collect();
        for _ in 0..6 {
            u.extend(vec![0.0; hold]);
            u.extend(vec![5.0; hold]);
        }
        u.extend(vec![0.0; hold]);
        u
    }

    #[test]
    fn the_dead_time_is_recovered_with_the_lag() {
        // 0, 1.5 and 3 samples of dead time at 10 kHz behind a 0.6 ms lag: the delay within 0.05
        // samples, the lag within 5 % (a fractional delay's interpolation is itself a little lag); without the dead time in the fit, the delay reads as a
        // longer lag.
        let fs = 10_000.0;
        let u = sine_then_steps(3000, 2000.0, 1500);
        let opts = ModelIdentifyOptions { creep_taus_s: vec![], dead_time: true, ..ModelIdentifyOptions::new(fs) };
        for samples in [0.0, 1.5, 3.0] {
            let p = lag_and_delay(6e-4, samples / fs);
            let y = simulate(&p, &u, fs);
            let got = identify_model(&u, &y, &opts).unwrap().model;
            assert!((got.dead_time_s * fs - samples).abs() < 0.05, "{samples}: {} samples", got.dead_time_s * fs);
            assert!(rel(got.lag_tau_s.unwrap(), 6e-4) < 0.05, "{samples}: {:?}", got.lag_tau_s);
            if samples == 0.0 {
                continue;
            }
            let without = ModelIdentifyOptions { dead_time: false, ..opts.clone() };
            let lag = identify_model(&u, &y, &without).unwrap().model.lag_tau_s.unwrap();
            let with = got.lag_tau_s.unwrap();
            assert!(lag > with + 0.1 * samples / fs, "{samples}: {lag} without the dead time, {with} with it");
        }
    }

    #[test]
    fn a_delay_shorter_than_a_sample_behind_a_lag_shorter_than_one() {
        // The demo's actuator at 1 kHz: a 0.28 ms lag behind 0.14 (or 0.5) ms of dead time, 5 nm
        // of noise, five noise draws. Both end inside the first sample after a step, where only
        // the share of the step read there tells them apart: without the level before each
        // step in its window any delay below a sample fitted as well, and the search returned
        // 0 to 1.7 samples. The second sample after a step holds the rest of the step within
        // the noise, so the lag and the delay still trade a little (measured: within 0.15
        // samples and 17 %).
        let fs = 1000.0;
        let u = sine_then_steps(2000, fs, 500);
        let opts = ModelIdentifyOptions { creep_taus_s: vec![], dead_time: true, ..ModelIdentifyOptions::new(fs) };
        for (samples, seed) in [0.14, 0.5].into_iter().flat_map(|d| (1..=5).map(move |s| (d, s))) {
            let p = lag_and_delay(2.8e-4, samples / fs);
            let noise = gaussian(seed, u.len());
            let y: Vec<f64> = simulate(&p, &u, fs).iter().zip(noise).map(|(v, e)| v + 0.005 * e).collect();
            let got = identify_model(&u, &y, &opts).unwrap().model;
            let (delay, lag) = (got.dead_time_s * fs, got.lag_tau_s.unwrap());
            assert!((delay - samples).abs() < 0.2, "{samples} (noise {seed}): {delay} samples");
            assert!(rel(lag, 2.8e-4) < 0.2, "{samples} (noise {seed}): lag {lag}");
        }
    }
}
