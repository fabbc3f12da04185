//! Derivative-free minimizers for the identification's few nonlinear parameters.

use alloc::vec::Vec;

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

/// Nelder–Mead minimum of `f` from `x0` with initial steps `step`.
pub(crate) fn nelder_mead(f: impl Fn(&[f64; 3]) -> f64, x0: [f64; 3], step: [f64; 3], max_evals: usize) -> [f64; 3] {
    let mut simplex: Vec<([f64; 3], f64)> = (0..4)
        .map(|i| {
            let mut x = x0;
            if i > 0 {
                x[i - 1] += step[i - 1];
            }
            (x, f(&x))
        })
        .collect();
    let mut evals = 4;
    let comb = |a: &[f64; 3], b: &[f64; 3], t: f64| -> [f64; 3] { core::array::from_fn(|i| a[i] + t * (b[i] - a[i])) };
    while evals < max_evals {
        simplex.sort_by(|a, b| a.1.total_cmp(&b.1));
        let spread = (0..3).map(|i| (simplex[3].0[i] - simplex[0].0[i]).abs()).fold(0.0, f64::max);
        if spread < 1e-10 {
            break;
        }
        let centroid: [f64; 3] = core::array::from_fn(|i| (simplex[0].0[i] + simplex[1].0[i] + simplex[2].0[i]) / 3.0);
        let worst = simplex[3];
        let xr = comb(&centroid, &worst.0, -1.0);
        let fr = f(&xr);
        evals += 1;
        if fr < simplex[0].1 {
            let xe = comb(&centroid, &worst.0, -2.0);
            let fe = f(&xe);
            evals += 1;
            simplex[3] = if fe < fr { (xe, fe) } else { (xr, fr) };
        } else if fr < simplex[2].1 {
            simplex[3] = (xr, fr);
        } else {
            let xc = comb(&centroid, &worst.0, 0.5);
            let fc = f(&xc);
            evals += 1;
            if fc < worst.1 {
                simplex[3] = (xc, fc);
            } else {
                let best = simplex[0].0;
                for s in simplex.iter_mut().skip(1) {
                    s.0 = comb(&best, &s.0, 0.5);
                    s.1 = f(&s.0);
                }
                evals += 3;
            }
        }
    }
    simplex.sort_by(|a, b| a.1.total_cmp(&b.1));
    simplex[0].0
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
}
