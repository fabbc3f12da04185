//! The Prandtl–Ishlinskii fit: thresholds on a grid, weights by constrained least squares,
//! the input map by a 2-D search around that solve.
//!
//! **Thresholds.** `N` plays with half-widths `w_j = j·(span/2)/(N + 1)`, evenly spaced over
//! half the voltage span (a play wider than that moves at most once in the record), rising
//! and falling thresholds `r⁺ = (1 + ρ)·w`, `r⁻ = (1 − ρ)·w`. A play with `r⁺ ≠ r⁻` is the
//! symmetric play of half-width `w` on the input shifted by `ρ·w`: once it has moved, the shift
//! is a constant in the output, so the loops fix the widths and only the record's first
//! strokes (and the offset) tell the shift. One common `ρ` is fitted with the map; then each
//! play's own shift (`identify_play_shifts.rs`) and the weights again, in rounds, from two
//! starts, the common shift and none, the lower cost kept: the shifts' cost is not convex
//! (each play's breakpoint on the first stroke), and a start can stop in a local minimum (a
//! random actuator left 1.2 % of p-p on sines about ±40 µm so). A grid need not match the actuator's thresholds (those of a real stack are
//! irregular): the least-squares weights of the neighbouring plays interpolate a play between
//! them, and the misfit left shrinks with the grid's spacing.
//!
//! **Weights by linear least squares.** Given the thresholds (and the map) the output is
//! linear in `p0`, the weights and the offset. Written in the cumulative slopes
//! `s_j = p0 + p_1 + … + p_j` (the slopes the model can have, `y = Σ s_j·(F_j − F_(j+1))`, `F_0
//! = v`, `F_(N+1) = 0`), invertibility is `s_j > 0` for every `j`: bounds, so the constrained
//! solve is non-negative least squares on `s_j − ε` (Lawson–Hanson), the offset projected out.
//! The regressors pass through the identified dynamics (`G`, dead time), which are linear, and
//! the normal equations are streamed over the record (held runs by their summaries).
//!
//! **The map** `(c2, c3)` makes the problem nonlinear; it is found by Nelder–Mead over the
//! gain changes it makes at the voltage reach, the weights solved at every trial (variable
//! projection).

use alloc::string::String;
use alloc::vec;
use alloc::vec::Vec;

use nalgebra::{DMatrix, DVector};

use crate::hysteresis::{Hysteresis, HysteresisParams};
use crate::identify::IdentifyError;
use crate::identify_families::{FamilyProblem, FitParts, HysteresisFit};
use crate::identify_output_error::{self as oe, Layout};
use crate::identify_play_shifts::Shifts;
use crate::identify_plays_pass::{shape_map, solve, thresholds, Pass, Shape};
use crate::input_map::InputMap;
use crate::prandtl_ishlinskii::{Play, PrandtlIshlinskiiParams};

/// The least cumulative slope the solve allows, as a share of the record's mean slope.
const MIN_SLOPE_SHARE: f64 = 1e-3;

/// Rounds of the plays' own shifts, each followed by the weights.
const SHIFT_ROUNDS: usize = 6;

/// Trials rejected (each with ten times the damping) before the Gauss–Newton step gives up.
const MAX_REJECTIONS: usize = 8;

/// The largest common threshold asymmetry `|ρ|` searched.
const MAX_SHIFT_RATIO: f64 = 0.6;

/// `plays` half-widths evenly spaced over half the span of `(lo, hi)` [V].
fn half_widths(plays: usize, lo: f64, hi: f64) -> Vec<f64> {
    let step = 0.5 * (hi - lo) / (plays + 1) as f64;
    (1..=plays).map(|j| step * j as f64).collect()
}

/// The model's parameters from cumulative slopes `s` [µm/V] and thresholds.
fn params(s: &[f64], th: &[(f64, f64)]) -> PrandtlIshlinskiiParams {
    let plays = th
        .iter()
        .enumerate()
        .map(|(j, &(r_up_v, r_down_v))| Play { r_up_v, r_down_v, weight_um_per_v: s[j + 1] - s[j] })
        .collect();
    PrandtlIshlinskiiParams { p0_um_per_v: s[0], plays }
}

/// The play model as a [`Layout`] for the report's cost and standard errors: `θ = [s_0 … s_N,
/// offset, (c2, c3)]`.
struct PlayLayout<'a> {
    th: &'a [(f64, f64)],
    map: bool,
    base_map: Option<InputMap>,
    range: (f64, f64),
    u0: f64,
    std_y: f64,
    reach_v: f64,
    slope: f64,
}

impl PlayLayout<'_> {
    fn map_of(&self, t: &[f64]) -> Option<InputMap> {
        let m = self.th.len() + 2;
        if self.map {
            Some(InputMap { c2_per_v: t[m], c3_per_v2: t[m + 1] })
        } else {
            self.base_map
        }
    }
}

impl Layout for PlayLayout<'_> {
    fn len(&self) -> usize {
        self.th.len() + 2 + if self.map { 2 } else { 0 }
    }

    fn hysteresis(&self, t: &[f64]) -> Option<Hysteresis> {
        if !t.iter().all(|v| v.is_finite()) {
            return None;
        }
        let n = self.th.len() + 1;
        let p: HysteresisParams = params(&t[..n], self.th).into();
        let mut h = Hysteresis::new(&p, self.map_of(t), self.range).ok()?;
        if !h.min_slope(self.range.0, self.range.1).is_ok_and(|m| m > 0.0) {
            return None;
        }
        h.step(self.u0);
        Some(h)
    }

    fn offset(&self, t: &[f64]) -> f64 {
        t[self.th.len() + 1]
    }

    fn floor(&self, i: usize, _t: &[f64]) -> f64 {
        let n = self.th.len() + 1;
        match i {
            _ if i < n => self.slope,
            _ if i == n => self.std_y,
            _ if i == n + 1 => 1.0 / self.reach_v,
            _ => 1.0 / (self.reach_v * self.reach_v),
        }
    }

    fn names(&self) -> Vec<String> {
        let mut v: Vec<String> = (0..=self.th.len()).map(|j| alloc::format!("s[{j}]")).collect();
        v.push(String::from("offset"));
        if self.map {
            v.extend([String::from("c2_per_v"), String::from("c3_per_v2")]);
        }
        v
    }
}

/// Fits `plays` plays (and the map, if the problem asks) to the record.
pub(crate) fn fit(problem: &FamilyProblem<'_>, plays: usize) -> Result<HysteresisFit, IdentifyError> {
    let u = problem.record.u;
    let (rec_lo, rec_hi) = crate::identify_families::voltage_range(u);
    let (lo, hi) = (problem.range.0.max(rec_lo), problem.range.1.min(rec_hi));
    let widths = half_widths(plays, lo, hi);
    let slope = mean_slope(u, &problem.y_start);
    let floor = MIN_SLOPE_SHARE * slope;
    let reach = problem.reach_v();
    let none = vec![0.0; plays];
    let pass = Pass {
        record: &problem.record,
        dynamics: problem.dynamics,
        widths: &widths,
        shifts: &none,
        reach_v: reach,
        map: problem.input_map,
    };
    let (mut x, iterations) = gauss_newton(&pass, problem.range, [0.0; 3], floor, problem.max_iterations);
    // Each play's own shift, with the weights and the map held, then the weights again for
    // those thresholds, in rounds; from two starts (the common shift, and none), since the
    // shifts' cost is not convex (a play's breakpoint on the first stroke): the lower kept.
    let map = problem.input_map.then(|| shape_map(&x, reach));
    let common: Vec<f64> = widths.iter().map(|w| x[2] * w).collect();
    x[2] = 0.0;
    let refine = |start: Vec<f64>| {
        let mut shifts = start;
        let mut s = solve(&Pass { shifts: &shifts, ..pass }.sums(&x, None).centred(), floor);
        for _ in 0..SHIFT_ROUNDS {
            let weights: Vec<f64> = s.0.windows(2).map(|w| w[1] - w[0]).collect();
            let stage = Shifts {
                record: &problem.record,
                dynamics: problem.dynamics,
                widths: &widths,
                map,
                p0: s.0[0],
                weights: &weights,
            };
            shifts = stage.fit(&shifts);
            s = solve(&Pass { shifts: &shifts, ..pass }.sums(&x, None).centred(), floor);
        }
        (shifts, s)
    };
    let cost = |fit: &(Vec<f64>, (Vec<f64>, f64, f64))| fit.1 .2;
    let (shifts, (s, offset, _)) = if common == none {
        refine(common) // one start: the two are the same
    } else {
        let (a, b) = (refine(common), refine(none.clone()));
        if cost(&a) <= cost(&b) {
            a
        } else {
            b
        }
    };
    let th = thresholds(&widths, &shifts, 0.0);
    let layout = PlayLayout {
        th: &th,
        map: problem.input_map,
        base_map: None,
        range: problem.range,
        u0: u[0],
        std_y: problem.std_y(),
        reach_v: reach,
        slope,
    };
    let mut t = s.clone();
    t.push(offset);
    if let Some(m) = map {
        t.extend([m.c2_per_v, m.c3_per_v2]);
    }
    let hysteresis: HysteresisParams = params(&s, &th).into();
    let no_fit =
        |reason| IdentifyError::NoInvertibleFit { family: "Prandtl-Ishlinskii", range_v: problem.range, reason };
    Hysteresis::new(&hysteresis, map, problem.range)
        .and_then(|h| h.min_slope(problem.range.0, problem.range.1))
        .map_err(no_fit)?;
    let not_finite = IdentifyError::NotConverged { iterations, rmse: f64::NAN };
    let ne = oe::normal_equations(&problem.record, &layout, problem.dynamics, &t).ok_or(not_finite)?;
    let se = oe::std_errors(&ne.jtj, ne.cost, problem.record.readings);
    Ok(problem.report(FitParts {
        hysteresis,
        input_map: map,
        offset,
        h0: 0.0,
        cost: ne.cost,
        iterations,
        std_errors: weight_errors(&ne.jtj, &se, ne.cost, problem.record.readings, plays, problem.input_map),
    }))
}

/// Levenberg–Marquardt-damped Gauss–Newton on the shape (the map's gains and `ρ`; `ρ` alone
/// without a map), the weights solved at every trial (variable projection): the shape and the
/// iterations taken. A trial whose map does not rise over `range` or whose `|ρ|` exceeds
/// [`MAX_SHIFT_RATIO`] is rejected like one that raises the cost.
fn gauss_newton(pass: &Pass<'_>, range: (f64, f64), x0: Shape, floor: f64, max_iterations: usize) -> (Shape, usize) {
    let free: &[usize] = if pass.map { &[0, 1, 2] } else { &[2] };
    let valid = |x: &Shape| {
        let m = shape_map(x, pass.reach_v);
        x[2].abs() <= MAX_SHIFT_RATIO
            && (!pass.map || (m.validate().is_ok() && m.check_monotone(range.0, range.1).is_ok()))
    };
    let mut x = x0;
    let (mut s, _, mut cost) = solve(&pass.sums(&x, None).centred(), floor);
    let mut sums = pass.sums(&x, Some(&s));
    let mut lambda = 1e-3;
    let mut iterations = 0;
    while iterations < max_iterations {
        iterations += 1;
        let centred = sums.centred();
        let (h, g) = sums.gauss_newton(&centred, &DVector::from_column_slice(&s));
        let mut improved = false;
        for _ in 0..MAX_REJECTIONS {
            let mut lhs = h.clone();
            for i in 0..free.len() {
                lhs[(i, i)] += lambda * h[(i, i)].max(1e-300);
            }
            let Some(step) = lhs.cholesky().map(|ch| ch.solve(&(-&g))) else {
                lambda *= 10.0;
                continue;
            };
            // The decrease the quadratic model predicts: none worth a pass, converged.
            let predicted = -(g.dot(&step) + 0.5 * (step.transpose() * &h * &step)[0]);
            if predicted <= 1e-10 * cost {
                break;
            }
            let mut trial = x;
            for (&p, d) in free.iter().zip(step.iter()) {
                trial[p] += d;
            }
            if !valid(&trial) {
                lambda *= 10.0;
                continue;
            }
            let trial_sums = pass.sums(&trial, Some(&s));
            let (ts, _, tc) = solve(&trial_sums.centred(), floor);
            if tc < cost {
                let converged = cost - tc <= 1e-10 * cost;
                (x, s, cost, sums) = (trial, ts, tc, trial_sums);
                lambda = (lambda / 10.0).max(1e-12);
                improved = !converged;
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    (x, iterations)
}

/// The standard errors by name: `p0_um_per_v`, `weight_um_per_v[j]` (from the slopes'
/// covariance, `p_j = s_j − s_(j−1)`), `offset`, and the map's.
fn weight_errors(
    jtj: &DMatrix<f64>,
    se: &[f64],
    cost: f64,
    readings: usize,
    plays: usize,
    map: bool,
) -> Vec<(String, f64)> {
    let np = jtj.nrows();
    let sigma2 = cost / readings.saturating_sub(np).max(1) as f64;
    let cov = jtj.clone().try_inverse();
    let var = |i: usize, j: usize| cov.as_ref().map_or(f64::NAN, |c| sigma2 * c[(i, j)]);
    let mut out = vec![(String::from("p0_um_per_v"), se[0])];
    for j in 1..=plays {
        let v = var(j, j) + var(j - 1, j - 1) - 2.0 * var(j, j - 1);
        out.push((alloc::format!("weight_um_per_v[{}]", j - 1), crate::math::sqrt(v.max(0.0))));
    }
    out.push((String::from("offset"), se[plays + 1]));
    if map {
        out.push((String::from("c2_per_v"), se[plays + 2]));
        out.push((String::from("c3_per_v2"), se[plays + 3]));
    }
    out
}

/// The record's mean slope `|cov(u, y)/var(u)|` [µm/V].
fn mean_slope(u: &[f64], y: &[f64]) -> f64 {
    let n = u.len() as f64;
    let um = u.iter().sum::<f64>() / n;
    let ym = y.iter().sum::<f64>() / n;
    let cov: f64 = u.iter().zip(y).map(|(a, b)| (a - um) * (b - ym)).sum();
    let var: f64 = u.iter().map(|a| (a - um) * (a - um)).sum();
    (cov / var).abs().max(f64::MIN_POSITIVE)
}
