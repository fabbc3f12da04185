//! Derivative-free minimizers for the identification's few nonlinear parameters.

use alloc::vec;
use alloc::vec::Vec;

use nalgebra::{DMatrix, DVector};

use crate::math;

/// Golden-section search for a minimum of `f` on `[lo, hi]` (`f` unimodal there), over
/// `iterations` interval reductions (each by 0.618). `f` returns a value worth keeping with
/// its cost; the best of the last two points evaluated is returned as `(x, value)`.
pub(crate) fn golden_section<T>(
    mut f: impl FnMut(f64) -> (T, f64),
    mut lo: f64,
    mut hi: f64,
    iterations: usize,
) -> (f64, T) {
    let phi = 0.5 * (math::sqrt(5.0) - 1.0);
    let (mut x1, mut x2) = (hi - phi * (hi - lo), lo + phi * (hi - lo));
    let (mut f1, mut f2) = (f(x1), f(x2));
    for _ in 0..iterations {
        if f1.1 <= f2.1 {
            (hi, x2, f2) = (x2, x1, f1);
            x1 = hi - phi * (hi - lo);
            f1 = f(x1);
        } else {
            (lo, x1, f1) = (x1, x2, f2);
            x2 = lo + phi * (hi - lo);
            f2 = f(x2);
        }
    }
    if f1.1 <= f2.1 {
        (x1, f1.0)
    } else {
        (x2, f2.0)
    }
}

/// Nelder–Mead minimum of `f` over `N` dimensions from `x0` with initial steps `step`, within
/// `max_evals` evaluations (or until the simplex spans less than `1e-10` in every coordinate).
pub(crate) fn nelder_mead<const N: usize>(
    f: impl Fn(&[f64; N]) -> f64,
    x0: [f64; N],
    step: [f64; N],
    max_evals: usize,
) -> [f64; N] {
    let mut simplex: Vec<([f64; N], f64)> = (0..=N)
        .map(|i| {
            let mut x = x0;
            if i > 0 {
                x[i - 1] += step[i - 1];
            }
            (x, f(&x))
        })
        .collect();
    let mut evals = N + 1;
    let comb = |a: &[f64; N], b: &[f64; N], t: f64| -> [f64; N] { core::array::from_fn(|i| a[i] + t * (b[i] - a[i])) };
    while evals < max_evals {
        simplex.sort_by(|a, b| a.1.total_cmp(&b.1));
        let spread = (0..N).map(|i| (simplex[N].0[i] - simplex[0].0[i]).abs()).fold(0.0, f64::max);
        if spread < 1e-10 {
            break;
        }
        let centroid: [f64; N] = core::array::from_fn(|i| {
            let sum = simplex[1..N].iter().fold(simplex[0].0[i], |acc, s| acc + s.0[i]);
            sum / N as f64
        });
        let worst = simplex[N];
        let xr = comb(&centroid, &worst.0, -1.0);
        let fr = f(&xr);
        evals += 1;
        if fr < simplex[0].1 {
            let xe = comb(&centroid, &worst.0, -2.0);
            let fe = f(&xe);
            evals += 1;
            simplex[N] = if fe < fr { (xe, fe) } else { (xr, fr) };
        } else if fr < simplex[N - 1].1 {
            simplex[N] = (xr, fr);
        } else {
            let xc = comb(&centroid, &worst.0, 0.5);
            let fc = f(&xc);
            evals += 1;
            if fc < worst.1 {
                simplex[N] = (xc, fc);
            } else {
                let best = simplex[0].0;
                for s in simplex.iter_mut().skip(1) {
                    s.0 = comb(&best, &s.0, 0.5);
                    s.1 = f(&s.0);
                }
                evals += N;
            }
        }
    }
    simplex.sort_by(|a, b| a.1.total_cmp(&b.1));
    simplex[0].0
}

/// Lawson–Hanson non-negative least squares on the normal equations `AᵀA·x = Aᵀb`. The
/// result does not depend on the scale of `A` and `b`: the tolerance on the gradient is in
/// `AᵀA`'s units, and a variable leaves the passive set only when the step reaches its bound.
pub(crate) fn nnls(ata: &DMatrix<f64>, atb: &DVector<f64>) -> Vec<f64> {
    let n = atb.len();
    let mut x = DVector::<f64>::zeros(n);
    let mut passive = vec![false; n];
    let tol = 1e-12 * ata.iter().fold(0.0f64, |m, v| m.max(v.abs())).max(f64::MIN_POSITIVE);
    for _ in 0..3 * n + 3 {
        let w = atb - ata * &x;
        let Some(j) = (0..n).filter(|&i| !passive[i] && w[i] > tol).max_by(|&a, &b| w[a].total_cmp(&w[b])) else {
            break;
        };
        passive[j] = true;
        for _ in 0..3 * n + 3 {
            let idx: Vec<usize> = (0..n).filter(|&i| passive[i]).collect();
            let sub = DMatrix::from_fn(idx.len(), idx.len(), |r, c| ata[(idx[r], idx[c])]);
            let rhs = DVector::from_fn(idx.len(), |r, _| atb[idx[r]]);
            let Some(sol) = sub.cholesky().map(|c| c.solve(&rhs)) else {
                break;
            };
            let mut s = DVector::<f64>::zeros(n);
            for (r, &i) in idx.iter().enumerate() {
                s[i] = sol[r];
            }
            if idx.iter().all(|&i| s[i] > 0.0) {
                x = s;
                break;
            }
            // The longest step towards `s` that keeps x ≥ 0; the variable that bounds it is
            // set to 0 exactly (not compared with `tol`, whose units are AᵀA's, not x's).
            let (alpha, bound) = idx
                .iter()
                .filter(|&&i| s[i] <= 0.0)
                .map(|&i| (x[i] / (x[i] - s[i]), i))
                .fold((f64::INFINITY, usize::MAX), |m, v| if v.0 < m.0 { v } else { m });
            x += (s - &x) * alpha;
            if bound < n {
                x[bound] = 0.0;
            }
            for &i in &idx {
                if x[i] <= 0.0 {
                    x[i] = 0.0;
                    passive[i] = false;
                }
            }
        }
    }
    x.iter().copied().collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn golden_section_finds_the_minimum_and_keeps_its_value() {
        let (x, v) = golden_section(|x| (x * 10.0, (x - 0.3) * (x - 0.3)), -1.0, 2.0, 60);
        assert!((x - 0.3).abs() < 1e-9 && (v - 3.0).abs() < 1e-8, "{x} {v}");
    }

    #[test]
    fn nelder_mead_finds_a_3d_minimum() {
        let sq = |v: f64| v * v;
        let f = |x: &[f64; 3]| sq(x[0] - 1.0) + 2.0 * sq(x[1] + 0.5) + 3.0 * sq(x[2] - 2.0);
        let x = nelder_mead(f, [0.0; 3], [0.5; 3], 2000);
        for (a, b) in x.iter().zip([1.0, -0.5, 2.0]) {
            assert!((a - b).abs() < 1e-4, "{x:?}");
        }
    }

    #[test]
    fn nnls_keeps_gains_non_negative() {
        // Unconstrained LS gives x = [11/3, −3/4]; with x ≥ 0 the slope is 0 and the
        // intercept the mean, 13/6.
        let a = DMatrix::from_row_slice(3, 2, &[1.0, 1.0, 1.0, 2.0, 1.0, 3.0]);
        let b = DVector::from_row_slice(&[3.0, 2.0, 1.5]);
        let x = nnls(&(a.transpose() * &a), &(a.transpose() * &b));
        assert!(x[1] == 0.0 && (x[0] - 13.0 / 6.0).abs() < 1e-12, "{x:?}");
    }

    #[test]
    fn nnls_does_not_depend_on_the_regressors_scale() {
        // Creep's regressors: first-order responses of a step, a decade apart, strongly
        // correlated; gains of a few nm/V, some 0, and a misfit that makes the active set
        // move. Scaling A and b together (volts over a million samples instead of one over
        // a few hundred) must not change the gains: a threshold in AᵀA's units must not
        // zero them.
        let rows = 400;
        let taus = [0.01, 0.03, 0.1, 0.3, 1.0, 3.0];
        let a = DMatrix::from_fn(rows, taus.len(), |r, c| 1.0 - (-(r as f64 / rows as f64) / taus[c]).exp());
        let gains = [0.002, 0.0, 0.003, 0.0005, 0.0, 0.001];
        let b = DVector::from_fn(rows, |r, _| {
            let wobble = 2e-5 * (r as f64 * 0.37).sin();
            (0..taus.len()).map(|c| a[(r, c)] * gains[c]).sum::<f64>() + wobble
        });
        let x1 = nnls(&(a.transpose() * &a), &(a.transpose() * &b));
        let (a2, b2) = (&a * 5e4, &b * 5e4);
        let x2 = nnls(&(a2.transpose() * &a2), &(a2.transpose() * &b2));
        assert!(x1.iter().all(|&v| v >= 0.0) && x1.iter().sum::<f64>() > 0.005, "{x1:?}");
        for (p, q) in x1.iter().zip(&x2) {
            assert!((p - q).abs() < 1e-9, "{x1:?} against {x2:?}");
        }
    }
}
