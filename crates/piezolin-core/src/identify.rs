//! Identification of the static Bouc-Wen model from a sampled `(u, y)` record.
//!
//! 1. **Start without a guess.** With `h = dp·u − y + c`, each step's state update is linear in
//!    `(A, B, Γ)` once `dp` is fixed (trapezoidal form on a decimated record, which averages the
//!    sensor noise). A golden-section search over `dp` with that linear least-squares solve
//!    inside picks the start with the smallest *simulation* error.
//! 2. **Minimize the output error.** Levenberg–Marquardt on the simulated output — the model run
//!    from the record's first sample — over `dp, A, B, Γ` (and `n` if free), an output offset
//!    `c` and the initial state `h0`, since real records do not start at rest. Fitting the
//!    simulated output rather than the equation error keeps noise on `y` from biasing the
//!    result.
//! 3. **Report** parameters, RMSE, NRMSE, R², iterations, standard errors from the Jacobian,
//!    and whether the model can serve as a compensator.
//!
//! **Missing readings.** A record's `y` may hold NaN where no reading was taken (skipped
//! ticks, lost frames): the model still runs through every voltage sample as the actuator saw
//! it, and only the readings that exist enter the errors and the statistics (the start's
//! equation error uses the readings interpolated across the gaps).

use alloc::vec;
use alloc::vec::Vec;
use core::fmt;

use nalgebra::{DMatrix, DVector, Matrix3, Vector3};

use crate::boucwen::{BoucWen, BoucWenParams};
use crate::error::{check_finite, check_readings, check_same_len, InputError, ParameterError};
use crate::math;
use crate::minimize;

/// How the exponent `n` is treated.
/// # Example
/// ```
/// use piezolin_core::{Exponent, IdentifyOptions};
///
/// let opts = IdentifyOptions { n: Exponent::Free, ..IdentifyOptions::default() };
/// assert_eq!(IdentifyOptions::default().n, Exponent::Fixed(1.0));
/// assert_eq!(opts.max_iterations, 200);
/// ```
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Exponent {
    /// Held at this value (`1` uses the exact solution and is the paper's model).
    Fixed(f64),
    /// Estimated with the other parameters (starting from 1).
    Free,
}

/// Options of [`identify`].
/// # Example
/// ```
/// use piezolin_core::IdentifyOptions;
///
/// let opts = IdentifyOptions { max_iterations: 50, ..IdentifyOptions::default() };
/// assert_eq!(opts.max_iterations, 50);
/// ```
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IdentifyOptions {
    /// Whether the exponent `n` is held or estimated (default: held at 1, the exact model).
    pub n: Exponent,
    /// Levenberg–Marquardt iterations before giving up with [`IdentifyError::NotConverged`].
    pub max_iterations: usize,
}

impl Default for IdentifyOptions {
    fn default() -> Self {
        Self { n: Exponent::Fixed(1.0), max_iterations: 200 }
    }
}

/// Standard errors (one sigma, from `σ²·(JᵀJ)⁻¹` at the optimum) of the estimates.
/// See [`Fit`] for an example.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StdErrors {
    /// Of `dp` [µm/V].
    pub dp: f64,
    /// Of `A` [µm/V].
    pub a: f64,
    /// Of `B` [1/V for n = 1].
    pub b: f64,
    /// Of `Γ` [1/V for n = 1].
    pub gamma: f64,
    /// Of `n`; `None` when `n` was held fixed.
    pub n: Option<f64>,
    /// Of the output offset [µm].
    pub offset: f64,
    /// Of the initial hysteresis state [µm].
    pub h0: f64,
}

/// An identified model and how well it fits.
/// # Example
/// ```
/// use piezolin_core::{identify, BoucWen, BoucWenParams, IdentifyOptions};
///
/// // Two periods of an 80 V, 0.1 Hz sine, 20 samples/s, through the paper's model.
/// let u: Vec<f64> = (0..400).map(|k| 80.0 * (core::f64::consts::TAU * f64::from(k) / 200.0).sin()).collect();
/// let mut m = BoucWen::new(BoucWenParams::PAPER)?;
/// let y: Vec<f64> = u.iter().map(|&v| m.step(v)).collect();
/// let fit = identify(&u, &y, &IdentifyOptions::default())?;
/// assert!((fit.params.dp - 1.6).abs() < 1e-6 && (fit.params.a - 0.9).abs() < 1e-6);
/// assert!(fit.rmse < 1e-6 && fit.std_errors.n.is_none());
/// assert!(fit.invertible && fit.invertibility_message().is_none());
/// # Ok::<(), Box<dyn core::error::Error>>(())
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct Fit {
    /// The identified parameters.
    pub params: BoucWenParams,
    /// Output offset `c` [µm]: the record is `y ≈ dp·u − h + c`.
    pub offset: f64,
    /// Hysteresis state at the first sample [µm].
    pub h0: f64,
    /// RMS of the output error [µm].
    pub rmse: f64,
    /// `rmse / std(y)`.
    pub nrmse: f64,
    /// Coefficient of determination `1 − SSR/SST`.
    pub r2: f64,
    /// Levenberg–Marquardt iterations taken.
    pub iterations: usize,
    /// One-sigma standard errors of the estimates.
    pub std_errors: StdErrors,
    /// `sup dh/dU` from rest [µm/V]; the model serves as a compensator when `dp` exceeds it.
    pub invertibility_bound: f64,
    /// Whether `dp > sup dh/dU`, i.e. the model can serve as a compensator.
    pub invertible: bool,
}

impl Fit {
    /// Why the model cannot serve as a compensator, if it cannot.
    pub fn invertibility_message(&self) -> Option<alloc::string::String> {
        (!self.invertible).then(|| {
            alloc::format!(
                "identified model is not invertible: dp = {} µm/V does not exceed sup dh/dU = {} µm/V, \
                 so it cannot serve as a compensator",
                self.params.dp,
                self.invertibility_bound
            )
        })
    }
}

/// Why identification failed.
/// # Example
/// ```
/// use piezolin_core::{identify, IdentifyError, IdentifyOptions};
///
/// let ramp: Vec<f64> = (0..100).map(f64::from).collect(); // a monotone sweep
/// let e = identify(&ramp, &ramp, &IdentifyOptions::default()).unwrap_err();
/// assert_eq!(e, IdentifyError::TooFewReversals { found: 0 });
/// ```
#[derive(Debug, Clone, PartialEq)]
pub enum IdentifyError {
    /// Mismatched lengths, a non-finite sample, too few samples.
    Input(InputError),
    /// The input is constant: nothing can be identified.
    ConstantInput {
        /// The one voltage the record holds [V].
        value: f64,
    },
    /// `B` and `Γ` are identifiable only from a record that reverses direction at least twice.
    TooFewReversals {
        /// Direction reversals of `u` in the record.
        found: usize,
    },
    /// Levenberg–Marquardt did not converge.
    NotConverged {
        /// Iterations taken before giving up.
        iterations: usize,
        /// Output RMSE at the last accepted estimate [µm] (NaN if the start could not be simulated).
        rmse: f64,
    },
    /// Creep was asked for, but the record holds no constant voltage for `needed_s` [s]
    /// (its longest hold is `longest_s`).
    NoLongHold {
        /// The least hold needed [s].
        needed_s: f64,
        /// The record's longest hold [s].
        longest_s: f64,
    },
    /// Dynamics were asked for, but the record has no voltage step with `window_s` [s] of
    /// constant voltage before and after it.
    NoStep {
        /// The hold needed on each side [s].
        window_s: f64,
        /// The largest step allowed [V].
        max_v: f64,
        /// The step asked for by its first sample that is none (`ModelIdentifyOptions::steps_at`).
        at: Option<usize>,
    },
    /// No model of the family asked for is invertible (its output rising with the voltage on
    /// every reachable state) over the voltage range and fits the record: the record's loop
    /// asks for more hysteresis than that. `reason` is the condition that failed at the best
    /// start found.
    NoInvertibleFit {
        /// The family (`"generalized Bouc-Wen"`, …).
        family: &'static str,
        /// The voltage range [V] the model must be invertible over.
        range_v: (f64, f64),
        /// The condition that fails.
        reason: ParameterError,
    },
    /// Dynamics were asked for and the record has such steps, but none has readings for
    /// at least a fifth of its window (the others were missing: NaN).
    StepsWithoutReadings {
        /// The steps the dynamics would be fitted on.
        steps: usize,
        /// The window after each step [s].
        window_s: f64,
        /// The share of a window that must be read for its step to be fitted [%].
        needed_percent: f64,
        /// The largest share of a window that was read [%].
        best_percent: f64,
    },
}

impl fmt::Display for IdentifyError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Input(e) => e.fmt(f),
            Self::ConstantInput { value } => {
                write!(f, "u is constant ({value} V): a record must sweep the voltage")
            }
            Self::TooFewReversals { found } => write!(
                f,
                "u reverses direction {found} time(s); at least 2 are needed, since B and gamma \
                 are not identifiable from a monotone sweep"
            ),
            Self::NotConverged { iterations, rmse } => {
                write!(f, "identification did not converge in {iterations} iterations (output RMSE {rmse} µm)")
            }
            Self::NoLongHold { needed_s, longest_s } => write!(
                f,
                "no hold longer than {needed_s} s (the longest constant voltage lasts {longest_s} s): \
                 creep cannot be identified"
            ),
            Self::NoStep { window_s, max_v, at: None } => write!(
                f,
                "no voltage step of at most {max_v} V with {window_s} s of constant voltage before \
                 and after it: the lag and bending mode cannot be identified"
            ),
            Self::NoStep { window_s, max_v, at: Some(k) } => write!(
                f,
                "steps_at: {k} is not the first sample of a voltage step of at most {max_v} V with \
                 {window_s} s of constant voltage before and after it"
            ),
            Self::NoInvertibleFit { family, range_v, reason } => write!(
                f,
                "no invertible {family} model fits the record over {} V to {} V: {reason}",
                range_v.0, range_v.1
            ),
            Self::StepsWithoutReadings { steps, window_s, needed_percent, best_percent } => write!(
                f,
                "none of the {steps} voltage step(s) the dynamics are fitted on has readings for {needed_percent:.0} % \
                 of the {window_s} s after it (the best: {best_percent:.0} %; the others are missing): the lag and \
                 bending mode cannot be identified"
            ),
        }
    }
}

impl core::error::Error for IdentifyError {}

impl From<InputError> for IdentifyError {
    fn from(e: InputError) -> Self {
        Self::Input(e)
    }
}

/// Least samples in a record.
const MIN_SAMPLES: usize = 10;

/// Identifies `dp, A, B, Γ` (and `n` if free), an output offset and the initial state from
/// voltages `u` [V] and displacements `y` [µm] sampled at any rate (NaN: no reading at that
/// sample; the voltage is still applied).
pub fn identify(u: &[f64], y: &[f64], opts: &IdentifyOptions) -> Result<Fit, IdentifyError> {
    identify_through(u, y, opts, None)
}

/// [`identify`] for a record whose static output passes through known linear dynamics
/// `dynamics` (started settled at the first sample's static output) before the offset.
pub(crate) fn identify_through(
    u: &[f64],
    y: &[f64],
    opts: &IdentifyOptions,
    dynamics: Option<&crate::identify_dynamics::Dynamics>,
) -> Result<Fit, IdentifyError> {
    let (umin, umax) = check_record(u, y, opts)?;
    let readings = y.iter().filter(|v| !v.is_nan()).count();
    let mut problem = Problem::new(u, y, opts.n);
    let filled = (readings < y.len()).then(|| fill_gaps(y));
    let seen = filled.as_deref().unwrap_or(y);
    if let Some(d) = dynamics {
        problem.y_start = Some(d.undo_lag(seen));
        problem.dynamics = Some(d);
    } else if filled.is_some() {
        problem.y_start = filled;
    }
    let start = problem.initial_estimate(umax - umin);
    problem.levenberg_marquardt(start, opts.max_iterations)
}

/// The checks of a record for a hysteresis fit (lengths, finite voltages, readings, a valid
/// `n`, a voltage that moves and reverses twice); the voltage's range `(min, max)` [V].
pub(crate) fn check_record(u: &[f64], y: &[f64], opts: &IdentifyOptions) -> Result<(f64, f64), IdentifyError> {
    check_same_len("u", u, "y", y)?;
    if u.len() < MIN_SAMPLES {
        return Err(InputError::TooShort {
            name: "u",
            len: u.len(),
            needed: MIN_SAMPLES,
            why: "a record must hold at least two voltage reversals",
        }
        .into());
    }
    check_finite("u", u)?;
    check_readings("y", y)?;
    let readings = y.iter().filter(|v| !v.is_nan()).count();
    if readings < MIN_SAMPLES {
        return Err(InputError::TooFewReadings { name: "y", readings, needed: MIN_SAMPLES }.into());
    }
    if let Exponent::Fixed(n) = opts.n {
        if !(n.is_finite() && n >= 1.0) {
            return Err(InputError::OutOfRange { name: "n", value: n, expected: "finite and >= 1" }.into());
        }
    }
    let (umin, umax) = u.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| (a.min(x), b.max(x)));
    if umax == umin {
        return Err(IdentifyError::ConstantInput { value: umin });
    }
    let reversals = count_reversals(u);
    if reversals < 2 {
        return Err(IdentifyError::TooFewReversals { found: reversals });
    }
    Ok((umin, umax))
}

/// `y` with its NaN samples (missing readings) filled in linearly between the readings around
/// them (held at the first and last reading beyond the ends): for the equation-error start.
pub(crate) fn fill_gaps(y: &[f64]) -> Vec<f64> {
    let mut out = y.to_vec();
    let mut last: Option<usize> = None;
    for k in 0..out.len() {
        if out[k].is_nan() {
            continue;
        }
        match last {
            Some(j) if k > j + 1 => {
                for i in j + 1..k {
                    let w = (i - j) as f64 / (k - j) as f64;
                    out[i] = out[j] + w * (out[k] - out[j]);
                }
            }
            None => {
                let first = out[k];
                out[..k].fill(first);
            }
            _ => {}
        }
        last = Some(k);
    }
    if let Some(j) = last {
        let v = out[j];
        out[j + 1..].fill(v);
    }
    out
}

/// Direction changes of `u`, ignoring repeated samples.
fn count_reversals(u: &[f64]) -> usize {
    let mut last = 0.0;
    let mut count = 0;
    for w in u.windows(2) {
        let d = w[1] - w[0];
        if d != 0.0 {
            let s = d.signum();
            if last != 0.0 && s != last {
                count += 1;
            }
            last = s;
        }
    }
    count
}

/// The record and how parameters are laid out in the vector `θ`:
/// `[dp, a, b, gamma, offset, h0]`, then `n` when it is free.
struct Problem<'a> {
    u: &'a [f64],
    /// The readings, NaN where there is none.
    y: &'a [f64],
    n: Exponent,
    /// How many readings there are, and their sum of squares about their mean.
    readings: usize,
    sst: f64,
    /// Linear dynamics after the static model, if any.
    dynamics: Option<&'a crate::identify_dynamics::Dynamics>,
    /// The record with the dynamics roughly undone, for the equation-error start.
    y_start: Option<Vec<f64>>,
}

const DP: usize = 0;
const A: usize = 1;
const B: usize = 2;
const G: usize = 3;
const C: usize = 4;
const H0: usize = 5;
const N: usize = 6;

impl<'a> Problem<'a> {
    fn new(u: &'a [f64], y: &'a [f64], n: Exponent) -> Self {
        let seen = || y.iter().filter(|v| !v.is_nan());
        let readings = seen().count();
        let y_mean = seen().sum::<f64>() / readings as f64;
        let sst = seen().map(|v| (v - y_mean) * (v - y_mean)).sum();
        Self { u, y, n, readings, sst, dynamics: None, y_start: None }
    }

    fn len(&self) -> usize {
        if self.n == Exponent::Free {
            7
        } else {
            6
        }
    }

    fn params(&self, t: &[f64]) -> BoucWenParams {
        let n = match self.n {
            Exponent::Fixed(n) => n,
            Exponent::Free => t[N],
        };
        BoucWenParams { dp: t[DP], a: t[A], b: t[B], gamma: t[G], n }
    }

    /// The model (and the dynamics, if any) for parameters `t`, started at the record's first
    /// sample; `None` for parameters outside the model's valid range.
    fn simulation(&self, t: &[f64]) -> Option<Simulation> {
        let mut model = BoucWen::new(self.params(t)).ok()?;
        model.set_state(self.u[0], t[H0]).ok()?;
        let dynamics = self.dynamics.map(|d| d.settled_at(model.y()));
        Some(Simulation { model, dynamics, offset: t[C] })
    }

    /// The sum of squared output errors for `t`, streamed over the record; `None` for
    /// parameters outside the model's valid range or a non-finite cost.
    fn cost(&self, t: &[f64]) -> Option<f64> {
        let mut sim = self.simulation(t)?;
        let cost: f64 = self
            .u
            .iter()
            .zip(self.y)
            .map(|(&uk, &yk)| {
                let r = sim.output(uk) - yk;
                if yk.is_nan() {
                    0.0
                } else {
                    r * r
                }
            })
            .sum();
        cost.is_finite().then_some(cost)
    }

    /// The Gauss-Newton normal equations at `t`, `JᵀJ` and `Jᵀr` (`None` if the cost is not
    /// finite), with the
    /// Jacobian by forward differences (steps upward stay inside the valid range; a column
    /// whose step leaves it, or whose output is not finite, is zero). The base and the
    /// perturbed models run side by side over the record and each sample's Jacobian row is
    /// accumulated at once, so memory does not grow with the record's length.
    fn normal_equations(&self, t: &[f64]) -> Option<NormalEquations> {
        let np = t.len();
        let mut base = self.simulation(t)?;
        let mut eps = Vec::with_capacity(np);
        let mut perturbed = Vec::with_capacity(np);
        let mut tp = t.to_vec();
        for i in 0..np {
            let e = 1e-7 * t[i].abs().max(self.floor(i, t));
            tp[i] = t[i] + e;
            eps.push(e);
            perturbed.push(self.simulation(&tp));
            tp[i] = t[i];
        }
        let mut jtj = DMatrix::<f64>::zeros(np, np);
        let mut jtr = DVector::<f64>::zeros(np);
        let mut perturbed_cost = vec![0.0; np];
        let mut row = vec![0.0; np];
        let mut cost = 0.0;
        for (&uk, &yk) in self.u.iter().zip(self.y) {
            let r = base.output(uk) - yk;
            let missing = yk.is_nan(); // every model still steps through the voltage
            for (i, sim) in perturbed.iter_mut().enumerate() {
                row[i] = match sim {
                    Some(sim) => {
                        let rp = sim.output(uk) - yk;
                        if !missing {
                            perturbed_cost[i] += rp * rp;
                        }
                        (rp - r) / eps[i]
                    }
                    None => 0.0,
                };
            }
            if missing {
                continue;
            }
            cost += r * r;
            for i in 0..np {
                jtr[i] += row[i] * r;
                for j in 0..=i {
                    jtj[(i, j)] += row[i] * row[j];
                }
            }
        }
        if !cost.is_finite() {
            return None;
        }
        for i in 0..np {
            if !perturbed_cost[i].is_finite() {
                jtr[i] = 0.0;
                for j in 0..np {
                    jtj[(i, j)] = 0.0;
                    jtj[(j, i)] = 0.0;
                }
            }
            for j in 0..i {
                jtj[(j, i)] = jtj[(i, j)];
            }
        }
        Some(NormalEquations { jtj, jtr })
    }

    /// Equation-error start: golden-section search on `dp`, linear least squares inside.
    fn initial_estimate(&self, span_u: f64) -> Vec<f64> {
        let (u, y) = (self.u, self.y_start.as_deref().unwrap_or(self.y));
        let n = u.len() as f64;
        let um = u.iter().sum::<f64>() / n;
        let y_mean = y.iter().sum::<f64>() / n;
        let cov: f64 = u.iter().zip(y).map(|(a, b)| (a - um) * (b - y_mean)).sum();
        let var: f64 = u.iter().map(|a| (a - um) * (a - um)).sum();
        let slope = (cov / var).abs().max(f64::MIN_POSITIVE);
        let knots = knots(u, span_u / 200.0);
        let candidate = |dp: f64| -> (Vec<f64>, f64) {
            let t = self.linear_start(dp, um, &knots);
            let cost = self.cost(&t).unwrap_or(f64::INFINITY);
            (t, cost)
        };
        // dp exceeds the loop's mean slope: h rises with u.
        minimize::golden_section(candidate, slope, 6.0 * slope, 40).1
    }

    /// For fixed `dp`: offset from the means, `h = dp·u − y + c`, then `(A, B, Γ)` by linear
    /// least squares on the trapezoidal state update between knots, projected onto the valid
    /// range; `h0` from the first sample.
    fn linear_start(&self, dp: f64, u_mean: f64, knots: &[usize]) -> Vec<f64> {
        let (u, y) = (self.u, self.y_start.as_deref().unwrap_or(self.y));
        let c = y.iter().sum::<f64>() / y.len() as f64 - dp * u_mean;
        let h = |k: usize| dp * u[k] - y[k] + c;
        let mut ata = Matrix3::<f64>::zeros();
        let mut atb = Vector3::<f64>::zeros();
        for w in knots.windows(2) {
            let (i, j) = (w[0], w[1]);
            let du = u[j] - u[i];
            let hm = 0.5 * (h(i) + h(j));
            let row = Vector3::new(du, -du.abs() * hm, -du * hm.abs());
            ata += row * row.transpose();
            atb += row * (h(j) - h(i));
        }
        let sol = ata.try_inverse().map_or_else(|| Vector3::new(0.5 * dp, 0.01, 0.0), |inv| inv * atb);
        let a = sol[0].clamp(0.0, 0.95 * dp);
        let b = sol[1].max(0.0);
        let mut gamma = sol[2];
        let floor = 1e-6 / (u.iter().fold(0.0f64, |m, x| m.max(x.abs())).max(1e-12));
        if b + gamma <= floor {
            gamma = floor - b;
        }
        let mut t = vec![dp, a, b, gamma, c, h(0)];
        if self.n == Exponent::Free {
            t.push(1.0);
        }
        t
    }

    fn levenberg_marquardt(&self, mut t: Vec<f64>, max_iterations: usize) -> Result<Fit, IdentifyError> {
        let np = self.len();
        let nr = self.readings;
        let not_finite = |iterations| IdentifyError::NotConverged { iterations, rmse: f64::NAN };
        let mut cost = self.cost(&t).ok_or(not_finite(0))?;
        let mut lambda = 1e-3;
        let mut converged = false;
        let mut iterations = 0;
        while iterations < max_iterations && !converged {
            iterations += 1;
            let NormalEquations { jtj, jtr } = self.normal_equations(&t).ok_or(not_finite(iterations))?;
            let mut improved = false;
            while lambda < 1e16 {
                let mut lhs = jtj.clone();
                for i in 0..np {
                    lhs[(i, i)] += lambda * jtj[(i, i)].max(1e-300);
                }
                let Some(step) = lhs.cholesky().map(|ch| ch.solve(&(-&jtr))) else {
                    lambda *= 10.0;
                    continue;
                };
                let trial: Vec<f64> = t.iter().zip(step.iter()).map(|(a, d)| a + d).collect();
                match self.cost(&trial) {
                    Some(c) if c <= cost => {
                        let small_step = step
                            .iter()
                            .zip(&t)
                            .enumerate()
                            .all(|(i, (d, v))| d.abs() <= 1e-12 * v.abs().max(self.floor(i, &t)));
                        converged = small_step || cost - c <= 1e-15 * cost || c == 0.0;
                        t = trial;
                        cost = c;
                        lambda = (lambda / 10.0).max(1e-12);
                        improved = true;
                        break;
                    }
                    _ => lambda *= 10.0,
                }
            }
            if !improved {
                // No step lowers the cost any more: a minimum to within rounding.
                converged = true;
            }
        }
        let rmse = math::sqrt(cost / nr as f64);
        if !converged {
            return Err(IdentifyError::NotConverged { iterations, rmse });
        }
        let at_fit = self.normal_equations(&t).ok_or(not_finite(iterations))?;
        Ok(self.report(&t, cost, iterations, &at_fit.jtj))
    }

    /// A scale for parameter `i` when its value is near zero.
    fn floor(&self, i: usize, t: &[f64]) -> f64 {
        match i {
            DP | A => t[DP],
            B | G => t[B].abs() + t[G].abs(),
            C | H0 => math::sqrt(self.sst / self.readings as f64).max(1e-12),
            _ => 1.0,
        }
    }

    fn report(&self, t: &[f64], cost: f64, iterations: usize, jtj: &DMatrix<f64>) -> Fit {
        let nr = self.readings;
        let np = t.len();
        let params = self.params(t);
        let dof = nr.saturating_sub(np).max(1) as f64;
        let sigma2 = cost / dof;
        let cov = jtj.clone().try_inverse();
        let se = |i: usize| cov.as_ref().map_or(f64::NAN, |c| math::sqrt((sigma2 * c[(i, i)]).max(0.0)));
        let bound = params.max_slope(params.saturation_pow_n());
        let rmse = math::sqrt(cost / nr as f64);
        let std_y = math::sqrt(self.sst / nr as f64);
        Fit {
            params,
            offset: t[C],
            h0: t[H0],
            rmse,
            nrmse: if std_y > 0.0 { rmse / std_y } else { f64::INFINITY },
            r2: if self.sst > 0.0 { 1.0 - cost / self.sst } else { f64::NAN },
            iterations,
            std_errors: StdErrors {
                dp: se(DP),
                a: se(A),
                b: se(B),
                gamma: se(G),
                n: (self.n == Exponent::Free).then(|| se(N)),
                offset: se(C),
                h0: se(H0),
            },
            invertibility_bound: bound,
            invertible: params.dp > bound,
        }
    }
}

/// One run of the model over the record (see [`Problem::simulation`]).
struct Simulation {
    model: BoucWen,
    dynamics: Option<crate::identify_dynamics::Dynamics>,
    offset: f64,
}

impl Simulation {
    /// The simulated record's next output sample [µm] for voltage `u` [V].
    #[inline]
    fn output(&mut self, u: f64) -> f64 {
        let x = self.model.step(u);
        let x = match &mut self.dynamics {
            Some(g) => g.step(x),
            None => x,
        };
        x + self.offset
    }
}

/// `JᵀJ` and `Jᵀr` at one parameter vector.
struct NormalEquations {
    jtj: DMatrix<f64>,
    jtr: DVector<f64>,
}

/// Sample indices at least `dv` volts of travel apart, plus every reversal and both ends.
pub(crate) fn knots(u: &[f64], dv: f64) -> Vec<usize> {
    let mut out = vec![0];
    let mut travel = 0.0;
    let mut last_dir = 0.0;
    for k in 1..u.len() {
        let d = u[k] - u[k - 1];
        let dir = d.signum();
        if d != 0.0 && last_dir != 0.0 && dir != last_dir && *out.last().unwrap_or(&0) != k - 1 {
            out.push(k - 1);
            travel = 0.0;
        }
        if d != 0.0 {
            last_dir = dir;
        }
        travel += d.abs();
        if travel >= dv {
            out.push(k);
            travel = 0.0;
        }
    }
    if *out.last().unwrap_or(&0) != u.len() - 1 {
        out.push(u.len() - 1);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gaussian(seed: u64, n: usize) -> Vec<f64> {
        let mut rng = crate::rng::Rng::new(seed);
        (0..n).map(|_| rng.gaussian()).collect()
    }

    fn sine_record(p: BoucWenParams, amp: f64, fs: f64, f: f64, periods: f64, skip: usize) -> (Vec<f64>, Vec<f64>) {
        let n = (periods * fs / f) as usize + skip;
        let u: Vec<f64> = (0..n).map(|k| amp * math::sin_cos(core::f64::consts::TAU * f * k as f64 / fs).0).collect();
        let mut m = BoucWen::new(p).unwrap();
        let y: Vec<f64> = u.iter().map(|&x| m.step(x)).collect();
        (u[skip..].to_vec(), y[skip..].to_vec())
    }

    fn rel(a: f64, b: f64) -> f64 {
        (a - b).abs() / b.abs()
    }

    #[test]
    fn missing_readings_leave_the_fit_to_the_readings_that_exist() {
        // A fifth of the readings missing, in gaps of 1 to 7 samples (skipped ticks, lost
        // frames), and the record's first: the model runs through their voltages and the fit
        // is as exact as on the whole record; the statistics count the readings there are.
        let p = BoucWenParams { dp: 1.4, a: 0.7, b: 0.01, gamma: 0.005, n: 1.0 };
        let (u, y) = sine_record(p, 80.0, 200.0, 0.1, 2.0, 0);
        let mut gaps = y.clone();
        let mut rng = crate::rng::Rng::new(7);
        let mut k = 0;
        while k < gaps.len() {
            if rng.uniform() < 0.06 {
                let len = 1 + (rng.uniform() * 7.0) as usize;
                gaps[k..(k + len).min(y.len())].fill(f64::NAN);
                k += len;
            }
            k += 1;
        }
        gaps[0] = f64::NAN;
        let missing = gaps.iter().filter(|v| v.is_nan()).count();
        assert!((y.len() / 8..y.len() / 3).contains(&missing), "{missing}");
        let fit = identify(&u, &gaps, &IdentifyOptions::default()).unwrap();
        let q = fit.params;
        for (got, want) in [(q.dp, p.dp), (q.a, p.a), (q.b, p.b), (q.gamma, p.gamma)] {
            assert!(rel(got, want) < 1e-6, "got {q:?}");
        }
        assert!(fit.rmse < 1e-6 && fit.r2 > 1.0 - 1e-12, "{fit:?}");
    }

    #[test]
    fn recovers_noise_free_parameters() {
        let sets = [
            BoucWenParams::PAPER,
            BoucWenParams { dp: 1.2, a: 0.5, b: 0.012, gamma: 0.004, n: 1.0 },
            BoucWenParams { dp: 2.0, a: 1.1, b: 0.003, gamma: 0.009, n: 1.0 },
        ];
        for p in sets {
            let (u, y) = sine_record(p, 80.0, 200.0, 0.1, 2.0, 0);
            let fit = identify(&u, &y, &IdentifyOptions::default()).unwrap();
            let q = fit.params;
            for (got, want) in [(q.dp, p.dp), (q.a, p.a), (q.b, p.b), (q.gamma, p.gamma)] {
                assert!(rel(got, want) < 1e-6, "{p:?}: got {q:?}");
            }
            assert!(fit.h0.abs() < 1e-6 && fit.offset.abs() < 1e-6, "{fit:?}");
            assert!(fit.rmse < 1e-6 && fit.invertible);
        }
    }

    #[test]
    fn noisy_offset_mid_loop_record() {
        let p = BoucWenParams::PAPER;
        let (u, y0) = sine_record(p, 80.0, 1000.0, 0.1, 3.0, 2500);
        let noise = gaussian(7, u.len());
        let y: Vec<f64> = y0.iter().zip(&noise).map(|(v, e)| v + 1.0 + 0.010 * e).collect();
        let fit = identify(&u, &y, &IdentifyOptions::default()).unwrap();
        let q = fit.params;
        for (got, want) in [(q.dp, p.dp), (q.a, p.a), (q.b, p.b), (q.gamma, p.gamma)] {
            assert!(rel(got, want) < 0.01, "got {q:?}");
        }
        assert!((fit.offset - 1.0).abs() < 0.01, "{}", fit.offset);
        assert!((fit.rmse - 0.010).abs() < 0.001, "{}", fit.rmse);
        assert!(fit.std_errors.dp > 0.0 && fit.std_errors.dp < 0.01 * p.dp);
        assert!(fit.r2 > 0.9999);
    }

    #[test]
    fn free_exponent_recovers_n() {
        let p = BoucWenParams { dp: 1.6, a: 0.6, b: 0.004, gamma: 0.006, n: 1.3 };
        let (u, y) = sine_record(p, 70.0, 50.0, 0.1, 2.0, 0);
        let opts = IdentifyOptions { n: Exponent::Free, ..IdentifyOptions::default() };
        let fit = identify(&u, &y, &opts).unwrap();
        assert!(rel(fit.params.n, 1.3) < 1e-4, "{:?}", fit.params);
        assert!(fit.std_errors.n.is_some());
    }

    #[test]
    fn errors_name_the_problem() {
        let u: Vec<f64> = (0..100).map(f64::from).collect();
        let y = u.clone();
        assert_eq!(identify(&u, &y, &IdentifyOptions::default()), Err(IdentifyError::TooFewReversals { found: 0 }));
        assert!(matches!(
            identify(&u, &y[..99], &IdentifyOptions::default()),
            Err(IdentifyError::Input(InputError::LengthMismatch { .. }))
        ));
        let mut bad = y.clone();
        bad[42] = f64::INFINITY; // NaN is a missing reading, an infinity is not a reading at all
        assert!(matches!(
            identify(&u, &bad, &IdentifyOptions::default()),
            Err(IdentifyError::Input(InputError::NonFinite { name: "y", index: 42, .. }))
        ));
        let none = vec![f64::NAN; 100];
        assert!(matches!(
            identify(&u, &none, &IdentifyOptions::default()),
            Err(IdentifyError::Input(InputError::TooFewReadings { name: "y", readings: 0, needed: 10 }))
        ));
        assert_eq!(
            identify(&[3.0; 50], &[1.0; 50], &IdentifyOptions::default()),
            Err(IdentifyError::ConstantInput { value: 3.0 })
        );
        let (u, y) = sine_record(BoucWenParams::PAPER, 80.0, 100.0, 0.1, 2.0, 0);
        let opts = IdentifyOptions { max_iterations: 1, ..IdentifyOptions::default() };
        let e = identify(&u, &y, &opts).unwrap_err();
        assert!(matches!(e, IdentifyError::NotConverged { iterations: 1, .. }), "{e:?}");
        assert!(alloc::format!("{e}").contains("1 iterations"));
    }

    #[test]
    fn flags_a_model_that_cannot_compensate() {
        let p = BoucWenParams { dp: 0.8, a: 0.9, b: 0.008, gamma: 0.008, n: 1.0 };
        let (u, y) = sine_record(p, 80.0, 100.0, 0.1, 2.0, 0);
        let fit = identify(&u, &y, &IdentifyOptions::default()).unwrap();
        assert!(!fit.invertible);
        assert!(fit.invertibility_message().unwrap().contains("not invertible"));
    }
}
