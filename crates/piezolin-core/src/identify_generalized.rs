//! The Bouc-Wen families' fit: the generalized Bouc-Wen (`dp, α, β0 … β6`) and the paper's
//! model behind an input map (`dp, A = α, Γ = β0, B = β1`), with an output offset, the initial
//! state `h0` and the map's `c2, c3`.
//!
//! 1. **Start.** For a fixed `dp`, `h = dp·U − y + c` and the state update
//!    `dh = dU·(α − |h|·Φ)`, `Φ = β0 + β1·sgn(U̇h) + β2·sgn(U̇U) + β3·sgn(Uh) + β4·sgn(U̇) +
//!    β5·sgn(h) + β6·sgn(U)`, is linear in `(α, β)`: least squares on its trapezoidal form
//!    between knots of the voltage (the paper's start, seven shape terms instead of two), then
//!    projected into the valid, invertible region (the asymmetric terms shrunk toward the
//!    symmetric loop until bounded and invertible, then the amplitude). A golden-section search
//!    on `dp` with that solve inside picks the start whose *simulation* fits best; the map starts
//!    as the identity.
//! 2. **Output error.** Levenberg–Marquardt on the simulated output (`identify_output_error`),
//!    every trial model checked bounded and invertible over the range.

use alloc::string::String;
use alloc::vec;
use alloc::vec::Vec;

use nalgebra::{DMatrix, DVector};

use crate::generalized_boucwen::GeneralizedBoucWenParams;
use crate::hysteresis::{Hysteresis, HysteresisParams};
use crate::identify::{knots, Exponent, IdentifyError};
use crate::identify_families::{paper_params, FamilyProblem, FitParts, HysteresisFamily, HysteresisFit};
use crate::identify_output_error::{self as oe, Layout};
use crate::input_map::InputMap;
use crate::minimize;

/// How `θ` is laid out: `[dp, α, β…, offset, h0]`, then `n` (the paper's model with a free
/// exponent), then `c2, c3` (with a map).
#[derive(Debug, Clone, Copy)]
struct BoucWenLayout {
    /// The generalized model (seven shape terms) or the paper's (`β0 = Γ`, `β1 = B`).
    generalized: bool,
    n: Exponent,
    map: bool,
    range: (f64, f64),
    u0: f64,
    /// Scales: the readings' spread [µm], the voltage reach [V].
    std_y: f64,
    reach_v: f64,
}

const DP: usize = 0;
const ALPHA: usize = 1;
const BETA: usize = 2;

impl BoucWenLayout {
    fn betas(&self) -> usize {
        if self.generalized {
            7
        } else {
            2
        }
    }

    fn offset_index(&self) -> usize {
        BETA + self.betas()
    }

    fn n_index(&self) -> Option<usize> {
        (!self.generalized && self.n == Exponent::Free).then(|| self.offset_index() + 2)
    }

    fn map_index(&self) -> Option<usize> {
        self.map.then(|| self.offset_index() + 2 + usize::from(self.n_index().is_some()))
    }

    /// The family's parameters for `θ`.
    fn params(&self, t: &[f64]) -> HysteresisParams {
        if self.generalized {
            let mut beta = [0.0; 7];
            beta.copy_from_slice(&t[BETA..BETA + 7]);
            GeneralizedBoucWenParams { dp: t[DP], alpha: t[ALPHA], beta }.into()
        } else {
            let n = match (self.n, self.n_index()) {
                (_, Some(i)) => t[i],
                (Exponent::Fixed(n), None) => n,
                (Exponent::Free, None) => 1.0,
            };
            paper_params(t[DP], t[ALPHA], t[BETA], t[BETA + 1], n).into()
        }
    }

    fn map(&self, t: &[f64]) -> Option<InputMap> {
        self.map_index().map(|i| InputMap { c2_per_v: t[i], c3_per_v2: t[i + 1] })
    }

    /// `θ` from a start's parts (the map at the identity, `n` at 1).
    fn vector(&self, dp: f64, alpha: f64, beta: &[f64], offset: f64, h0: f64) -> Vec<f64> {
        let mut t = vec![dp, alpha];
        t.extend_from_slice(&beta[..self.betas()]);
        t.extend([offset, h0]);
        if self.n_index().is_some() {
            t.push(1.0);
        }
        if self.map {
            t.extend([0.0, 0.0]);
        }
        t
    }
}

/// The hysteresis at rest if `p` (with `map`) is valid and invertible over `range`.
fn invertible(
    p: &HysteresisParams,
    map: Option<InputMap>,
    range: (f64, f64),
) -> Result<Hysteresis, crate::ParameterError> {
    let h = Hysteresis::new(p, map, range)?;
    let margin = h.min_slope(range.0, range.1)?;
    if margin > 0.0 {
        Ok(h)
    } else {
        Err(crate::ParameterError::OutOfRange { name: "margin_um_per_v", value: margin, expected: "> 0 µm/V" })
    }
}

impl Layout for BoucWenLayout {
    fn len(&self) -> usize {
        self.offset_index() + 2 + usize::from(self.n_index().is_some()) + if self.map { 2 } else { 0 }
    }

    fn hysteresis(&self, t: &[f64]) -> Option<Hysteresis> {
        if !t.iter().all(|v| v.is_finite()) {
            return None;
        }
        let mut h = invertible(&self.params(t), self.map(t), self.range).ok()?;
        h.commit(self.u0, t[self.offset_index() + 1]);
        Some(h)
    }

    fn offset(&self, t: &[f64]) -> f64 {
        t[self.offset_index()]
    }

    fn floor(&self, i: usize, t: &[f64]) -> f64 {
        let c = self.offset_index();
        let beta_scale = t[BETA..c].iter().map(|b| b.abs()).sum::<f64>() + 1e-6 / self.reach_v;
        match i {
            DP | ALPHA => t[DP],
            _ if i < c => beta_scale,
            _ if i == c || i == c + 1 => self.std_y,
            _ if Some(i) == self.n_index() => 1.0,
            _ if Some(i) == self.map_index() => 1.0 / self.reach_v,
            _ => 1.0 / (self.reach_v * self.reach_v),
        }
    }

    fn names(&self) -> Vec<String> {
        let mut names: Vec<String> = if self.generalized {
            let mut v = vec![String::from("dp"), String::from("alpha")];
            v.extend((0..7).map(|i| alloc::format!("beta[{i}]")));
            v
        } else {
            ["dp", "a", "gamma", "b"].iter().map(|s| String::from(*s)).collect()
        };
        names.extend([String::from("offset"), String::from("h0")]);
        if self.n_index().is_some() {
            names.push(String::from("n"));
        }
        if self.map {
            names.extend([String::from("c2_per_v"), String::from("c3_per_v2")]);
        }
        names
    }
}

/// Fits the generalized Bouc-Wen (`family` = `GeneralizedBoucWen`) or the paper's model with
/// a map (`BoucWen`).
pub(crate) fn fit(problem: &FamilyProblem<'_>, family: HysteresisFamily) -> Result<HysteresisFit, IdentifyError> {
    let generalized = family == HysteresisFamily::GeneralizedBoucWen;
    let u = problem.record.u;
    let layout = BoucWenLayout {
        generalized,
        n: problem.n,
        map: problem.input_map,
        range: problem.range,
        u0: u[0],
        std_y: problem.std_y(),
        reach_v: problem.reach_v(),
    };
    let (start, iterations) = if generalized {
        generalized_start(problem, &layout)?
    } else {
        (initial_estimate(problem, &layout, family)?, 0)
    };
    let mut opt = oe::levenberg_marquardt(&problem.record, &layout, problem.dynamics, start, problem.max_iterations)?;
    opt.iterations += iterations;
    let se = oe::std_errors(&opt.jtj, opt.cost, problem.record.readings);
    let std_errors = layout.names().into_iter().zip(se).collect();
    let c = layout.offset_index();
    Ok(problem.report(FitParts {
        hysteresis: layout.params(&opt.t),
        input_map: layout.map(&opt.t),
        offset: opt.t[c],
        h0: opt.t[c + 1],
        cost: opt.cost,
        iterations: opt.iterations,
        std_errors,
    }))
}

/// The generalized model's start, and the iterations it took: the better (by the simulation's
/// cost) of its own equation-error start and the paper's model fitted first (its start, then
/// Levenberg–Marquardt) and carried over (`β0 = Γ`, `β1 = B`, the asymmetric terms 0). With
/// noisy readings seven shape terms make the equation error's start poor, and the paper's
/// model's optimum lies near the generalized one's.
fn generalized_start(problem: &FamilyProblem<'_>, layout: &BoucWenLayout) -> Result<(Vec<f64>, usize), IdentifyError> {
    let paper = BoucWenLayout { generalized: false, n: Exponent::Fixed(1.0), ..*layout };
    let record = &problem.record;
    let cost = |t: &Vec<f64>| oe::cost(record, layout, problem.dynamics, t).unwrap_or(f64::INFINITY);
    let own = initial_estimate(problem, layout, HysteresisFamily::GeneralizedBoucWen);
    let carried = initial_estimate(problem, &paper, HysteresisFamily::GeneralizedBoucWen).and_then(|t| {
        let opt = oe::levenberg_marquardt(record, &paper, problem.dynamics, t, problem.max_iterations)?;
        let c = paper.offset_index();
        let (dp, alpha, gamma, b) = (opt.t[DP], opt.t[ALPHA], opt.t[BETA], opt.t[BETA + 1]);
        let mut t = layout.vector(dp, alpha, &[gamma, b, 0.0, 0.0, 0.0, 0.0, 0.0], opt.t[c], opt.t[c + 1]);
        if let (Some(i), Some(j)) = (layout.map_index(), paper.map_index()) {
            t[i..i + 2].copy_from_slice(&opt.t[j..j + 2]);
        }
        Ok((t, opt.iterations))
    });
    match (own, carried) {
        (Ok(a), Ok((b, it))) => Ok(if cost(&a) < cost(&b) { (a, it) } else { (b, it) }),
        (Ok(a), Err(_)) => Ok((a, 0)),
        (Err(_), Ok(b)) => Ok(b),
        (Err(e), Err(_)) => Err(e),
    }
}

/// The equation-error start: golden-section search on `dp`, linear least squares inside,
/// projected into the valid region; the best simulation wins. `NoInvertibleFit` if no `dp`
/// gives a start inside.
fn initial_estimate(
    problem: &FamilyProblem<'_>,
    layout: &BoucWenLayout,
    family: HysteresisFamily,
) -> Result<Vec<f64>, IdentifyError> {
    let (u, y) = (problem.record.u, &problem.y_start[..]);
    let n = u.len() as f64;
    let um = u.iter().sum::<f64>() / n;
    let y_mean = y.iter().sum::<f64>() / n;
    let cov: f64 = u.iter().zip(y).map(|(a, b)| (a - um) * (b - y_mean)).sum();
    let var: f64 = u.iter().map(|a| (a - um) * (a - um)).sum();
    let slope = (cov / var).abs().max(f64::MIN_POSITIVE);
    let (lo, hi) = crate::identify_families::voltage_range(u);
    let knots = knots(u, (hi - lo) / 200.0);
    let mut last_reason = None;
    let mut candidate = |dp: f64| -> (Option<Vec<f64>>, f64) {
        match linear_start(u, y, dp, um, &knots, layout) {
            Ok(t) => {
                let cost = oe::cost(&problem.record, layout, problem.dynamics, &t).unwrap_or(f64::INFINITY);
                (Some(t), cost)
            }
            Err(e) => {
                last_reason = Some(e);
                (None, f64::INFINITY)
            }
        }
    };
    // dp exceeds the loop's mean slope: h rises with u.
    let (_, best) = minimize::golden_section(&mut candidate, slope, 6.0 * slope, 40);
    best.ok_or_else(|| IdentifyError::NoInvertibleFit {
        family: family.name(),
        range_v: problem.range,
        reason: last_reason.unwrap_or(crate::ParameterError::NotFinite { name: "dp", value: f64::NAN }),
    })
}

/// For a fixed `dp`: offset from the means, `h = dp·u − y + c`, then `(α, β)` by least squares
/// on the trapezoidal state update between knots, projected into the valid region; `h0` from
/// the first sample. The error says why no projection is valid.
fn linear_start(
    u: &[f64],
    y: &[f64],
    dp: f64,
    u_mean: f64,
    knots: &[usize],
    layout: &BoucWenLayout,
) -> Result<Vec<f64>, crate::ParameterError> {
    let c = y.iter().sum::<f64>() / y.len() as f64 - dp * u_mean;
    let h = |k: usize| dp * u[k] - y[k] + c;
    let cols = 1 + layout.betas();
    let mut ata = DMatrix::<f64>::zeros(cols, cols);
    let mut atb = DVector::<f64>::zeros(cols);
    let mut row = vec![0.0; cols];
    for w in knots.windows(2) {
        let (i, j) = (w[0], w[1]);
        let du = u[j] - u[i];
        let hm = 0.5 * (h(i) + h(j));
        let mu = sign(0.5 * (u[i] + u[j]));
        equation_row(&mut row, du, hm, mu, layout.generalized);
        for a in 0..cols {
            atb[a] += row[a] * (h(j) - h(i));
            for b in 0..cols {
                ata[(a, b)] += row[a] * row[b];
            }
        }
    }
    let sol = ata.svd(true, true).solve(&atb, 1e-12).ok();
    let (alpha, beta) = match sol {
        Some(s) if s.iter().all(|v| v.is_finite()) => {
            let mut beta = [0.0; 7];
            beta[..cols - 1].copy_from_slice(&s.as_slice()[1..]);
            (s[0], beta)
        }
        _ => (0.5 * dp, [0.0, 0.01, 0.0, 0.0, 0.0, 0.0, 0.0]),
    };
    let reach = layout.reach_v;
    let (alpha, beta) = project(dp, alpha, beta, layout, reach)?;
    Ok(layout.vector(dp, alpha, &beta, c, h(0)))
}

/// `±1` by the sign of `x` (`+1` for 0).
fn sign(x: f64) -> f64 {
    if x < 0.0 {
        -1.0
    } else {
        1.0
    }
}

/// The equation-error row for a move `du` [V] with mean state `hm` [µm] at a voltage of sign
/// `mu`: `Δh ≈ α·du − du·|hm|·Φ`, split into the columns of `α, β0, …` (the first three, the
/// paper's terms, when not `generalized`).
fn equation_row(row: &mut [f64], du: f64, hm: f64, mu: f64, generalized: bool) {
    let (adu, ahm) = (du.abs(), hm.abs());
    row[0] = du;
    row[1] = -du * ahm; // β0: Γ
    row[2] = -adu * hm; // β1·sgn(u̇h): B
    if generalized {
        row[3] = -adu * ahm * mu; // β2·sgn(u̇u)
        row[4] = -du * hm * mu; // β3·sgn(uh)
        row[5] = -adu * ahm; // β4·sgn(u̇)
        row[6] = -du * hm; // β5·sgn(h)
        row[7] = -du * ahm * mu; // β6·sgn(u)
    }
}

/// `(α, β)` moved into the region where the model is valid and invertible over the range: the
/// asymmetric terms `β2 … β6` shrunk (bisection on a common factor) until it is, the symmetric
/// part made bounded (`β1 ≥ 0`, `β0 + β1 > 0`), then `α` reduced. The reason when even `α = 0`
/// (a linear model) is not: only a bad `dp`.
fn project(
    dp: f64,
    alpha: f64,
    mut beta: [f64; 7],
    layout: &BoucWenLayout,
    reach: f64,
) -> Result<(f64, [f64; 7]), crate::ParameterError> {
    let valid = |alpha: f64, beta: &[f64; 7]| {
        let t = layout.vector(dp, alpha, beta, 0.0, 0.0);
        invertible(&layout.params(&t), None, layout.range)
    };
    let alpha = alpha.clamp(0.0, 0.95 * dp);
    if valid(alpha, &beta).is_ok() {
        return Ok((alpha, beta));
    }
    // The symmetric loop: B ≥ 0 and B + Γ above a floor keep it bounded.
    let floor = 1e-6 / reach;
    beta[1] = beta[1].max(0.0);
    if beta[0] + beta[1] <= floor {
        beta[0] = floor - beta[1];
    }
    let asymmetric = beta;
    let scaled = |s: f64| {
        let mut b = asymmetric;
        b[2..].iter_mut().for_each(|v| *v *= s);
        b
    };
    if valid(alpha, &scaled(1.0)).is_err() {
        let (mut ok, mut bad) = (0.0, 1.0);
        for _ in 0..30 {
            let mid = 0.5 * (ok + bad);
            if valid(alpha, &scaled(mid)).is_ok() {
                ok = mid;
            } else {
                bad = mid;
            }
        }
        beta = scaled(ok);
    }
    let mut a = alpha;
    for _ in 0..60 {
        match valid(a, &beta) {
            Ok(_) => return Ok((a, beta)),
            Err(e) if a == 0.0 => return Err(e),
            Err(_) => a = if a < 1e-9 * dp { 0.0 } else { 0.8 * a },
        }
    }
    valid(0.0, &beta).map(|_| (0.0, beta))
}
