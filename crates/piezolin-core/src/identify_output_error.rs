//! Levenberg–Marquardt on the *simulated* output for any hysteresis family: the engine of the
//! families' fits ([`identify_family`](crate::identify_family)), as
//! [`identify`](crate::identify)'s own loop is the paper's model's.
//!
//! A [`Layout`] says how a parameter vector `θ` makes a model: the family's parameters, the
//! input map, the output offset and the initial state. It returns no model for `θ` outside the
//! family's valid region, and none outside the *invertible* region over the fit's voltage
//! range: a step that would leave it is rejected like one that raises the cost (the damping
//! grows and a shorter step is tried), so the fit never leaves it. The Jacobian is by forward
//! differences (backward where the forward step leaves the region); the base and perturbed
//! models run side by side over the [`Record`] and each sample's row is accumulated at once,
//! so memory does not grow with the record. Held runs count by their summaries.

use alloc::string::String;
use alloc::vec;
use alloc::vec::Vec;

use nalgebra::{DMatrix, DVector};

use crate::hysteresis::Hysteresis;
use crate::identify::IdentifyError;
use crate::identify_dynamics::Dynamics;
use crate::identify_record::{Piece, Record};
use crate::math;

/// How a parameter vector makes a model.
pub(crate) trait Layout {
    /// The number of parameters.
    fn len(&self) -> usize;
    /// The hysteresis for `θ` in the state it has at the record's first sample, or `None` when
    /// `θ` is outside the valid and invertible region.
    fn hysteresis(&self, t: &[f64]) -> Option<Hysteresis>;
    /// The output offset [µm].
    fn offset(&self, t: &[f64]) -> f64;
    /// A scale for parameter `i` near zero (finite-difference steps, convergence).
    fn floor(&self, i: usize, t: &[f64]) -> f64;
    /// The parameters' names, for the standard errors.
    fn names(&self) -> Vec<String>;
}

/// One run of the model over the record.
pub(crate) struct Simulation {
    pub hysteresis: Hysteresis,
    pub dynamics: Option<Dynamics>,
    pub offset: f64,
    /// The last output [µm].
    pub last: f64,
}

impl Simulation {
    /// The model for `θ` (the dynamics settled at its first static output), if valid.
    pub(crate) fn new(layout: &impl Layout, dynamics: Option<&Dynamics>, t: &[f64]) -> Option<Self> {
        let hysteresis = layout.hysteresis(t)?;
        let dynamics = dynamics.map(|d| d.settled_at(hysteresis.y()));
        Some(Self { hysteresis, dynamics, offset: layout.offset(t), last: f64::NAN })
    }

    /// The next output sample [µm] for voltage `u` [V].
    #[inline]
    pub(crate) fn output(&mut self, u: f64) -> f64 {
        let x = self.hysteresis.step(u);
        let x = match &mut self.dynamics {
            Some(g) => g.step(x),
            None => x,
        };
        self.last = x + self.offset;
        self.last
    }
}

/// The sum of squared output errors for `θ`, streamed over the record; `None` outside the
/// region or for a non-finite cost.
pub(crate) fn cost(record: &Record<'_>, layout: &impl Layout, dynamics: Option<&Dynamics>, t: &[f64]) -> Option<f64> {
    let mut sim = Simulation::new(layout, dynamics, t)?;
    let mut cost = 0.0;
    for piece in &record.pieces {
        match *piece {
            Piece::Samples { start, end } => {
                for (&uk, &yk) in record.u[start..end].iter().zip(&record.y[start..end]) {
                    let r = sim.output(uk) - yk;
                    if !yk.is_nan() {
                        cost += r * r;
                    }
                }
            }
            Piece::Held(h) => cost += h.cost(sim.last),
        }
    }
    cost.is_finite().then_some(cost)
}

/// `JᵀJ` and `Jᵀr` at one parameter vector, and the cost there.
pub(crate) struct NormalEquations {
    pub jtj: DMatrix<f64>,
    pub jtr: DVector<f64>,
    pub cost: f64,
}

/// The Gauss-Newton normal equations at `θ` (`None` if it is outside the region or the cost
/// is not finite). A column whose steps both ways leave the region is zero.
pub(crate) fn normal_equations(
    record: &Record<'_>,
    layout: &impl Layout,
    dynamics: Option<&Dynamics>,
    t: &[f64],
) -> Option<NormalEquations> {
    let np = t.len();
    let mut base = Simulation::new(layout, dynamics, t)?;
    let mut eps = Vec::with_capacity(np);
    let mut perturbed = Vec::with_capacity(np);
    let mut tp = t.to_vec();
    for i in 0..np {
        let e = 1e-7 * t[i].abs().max(layout.floor(i, t));
        tp[i] = t[i] + e;
        let mut sim = Simulation::new(layout, dynamics, &tp);
        let mut step = e;
        if sim.is_none() {
            tp[i] = t[i] - e;
            sim = Simulation::new(layout, dynamics, &tp);
            step = -e;
        }
        tp[i] = t[i];
        eps.push(step);
        perturbed.push(sim);
    }
    let mut jtj = DMatrix::<f64>::zeros(np, np);
    let mut jtr = DVector::<f64>::zeros(np);
    let mut row = vec![0.0; np];
    let mut cost = 0.0;
    let mut accumulate = |row: &[f64], r: f64, weight: f64| {
        for i in 0..np {
            jtr[i] += weight * row[i] * r;
            for j in 0..=i {
                jtj[(i, j)] += weight * row[i] * row[j];
            }
        }
    };
    for piece in &record.pieces {
        match *piece {
            Piece::Samples { start, end } => {
                for (&uk, &yk) in record.u[start..end].iter().zip(&record.y[start..end]) {
                    let out = base.output(uk);
                    for ((v, sim), e) in row.iter_mut().zip(&mut perturbed).zip(&eps) {
                        *v = sim.as_mut().map_or(0.0, |s| (s.output(uk) - out) / e);
                    }
                    if yk.is_nan() {
                        continue; // every model still steps through the voltage
                    }
                    let r = out - yk;
                    cost += r * r;
                    accumulate(&row, r, 1.0);
                }
            }
            Piece::Held(h) => {
                if h.readings == 0 {
                    continue;
                }
                for ((v, sim), e) in row.iter_mut().zip(&perturbed).zip(&eps) {
                    *v = sim.as_ref().map_or(0.0, |s| (s.last - base.last) / e);
                }
                cost += h.cost(base.last);
                accumulate(&row, base.last - h.mean, h.readings as f64);
            }
        }
    }
    if !cost.is_finite() || !jtj.iter().all(|v| v.is_finite()) {
        return None;
    }
    jtj.fill_upper_triangle_with_lower_triangle();
    Some(NormalEquations { jtj, jtr, cost })
}

/// Where Levenberg–Marquardt ended: the parameters, the cost there, the iterations taken and
/// the normal equations at the optimum.
pub(crate) struct Optimum {
    pub t: Vec<f64>,
    pub cost: f64,
    pub iterations: usize,
    pub jtj: DMatrix<f64>,
}

/// Levenberg–Marquardt from `t` (inside the region) on the record's output error.
pub(crate) fn levenberg_marquardt(
    record: &Record<'_>,
    layout: &impl Layout,
    dynamics: Option<&Dynamics>,
    mut t: Vec<f64>,
    max_iterations: usize,
) -> Result<Optimum, IdentifyError> {
    let np = layout.len();
    let not_finite = |iterations| IdentifyError::NotConverged { iterations, rmse: f64::NAN };
    let mut cost = cost(record, layout, dynamics, &t).ok_or(not_finite(0))?;
    let mut lambda = 1e-3;
    let mut converged = false;
    let mut iterations = 0;
    while iterations < max_iterations && !converged {
        iterations += 1;
        let ne = normal_equations(record, layout, dynamics, &t).ok_or(not_finite(iterations))?;
        let mut improved = false;
        while lambda < 1e16 {
            let mut lhs = ne.jtj.clone();
            for i in 0..np {
                lhs[(i, i)] += lambda * ne.jtj[(i, i)].max(1e-300);
            }
            let Some(step) = lhs.cholesky().map(|ch| ch.solve(&(-&ne.jtr))) else {
                lambda *= 10.0;
                continue;
            };
            let trial: Vec<f64> = t.iter().zip(step.iter()).map(|(a, d)| a + d).collect();
            match self::cost(record, layout, dynamics, &trial) {
                Some(c) if c <= cost => {
                    let small_step = (step.iter().zip(&t).enumerate())
                        .all(|(i, (d, v))| d.abs() <= 1e-12 * v.abs().max(layout.floor(i, &t)));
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
            // No step lowers the cost any more (or every shorter one leaves the region).
            converged = true;
        }
    }
    let rmse = math::sqrt(cost / record.readings.max(1) as f64);
    if !converged {
        return Err(IdentifyError::NotConverged { iterations, rmse });
    }
    let at = normal_equations(record, layout, dynamics, &t).ok_or(not_finite(iterations))?;
    Ok(Optimum { t, cost, iterations, jtj: at.jtj })
}

/// One-sigma standard errors `√(σ²·(JᵀJ)⁻¹)ᵢᵢ`, `σ² = cost / (readings − parameters)` (NaN
/// when `JᵀJ` is singular).
pub(crate) fn std_errors(jtj: &DMatrix<f64>, cost: f64, readings: usize) -> Vec<f64> {
    let np = jtj.nrows();
    let sigma2 = cost / readings.saturating_sub(np).max(1) as f64;
    let cov = jtj.clone().try_inverse();
    (0..np).map(|i| cov.as_ref().map_or(f64::NAN, |c| math::sqrt((sigma2 * c[(i, i)]).max(0.0)))).collect()
}
