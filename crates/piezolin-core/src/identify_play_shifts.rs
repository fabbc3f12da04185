//! Each play's own shift: the rising and falling thresholds of the Prandtl–Ishlinskii fit,
//! refined play by play with the weights and the map held.
//!
//! A play with thresholds `(w + s, w − s)` is the symmetric play of half-width `w` started at
//! `s` instead of 0, with `−s` added to its output: once it has moved, the shift is only a
//! constant `−p·s` in the output. Over a record whose strokes drag every play the constants sum
//! into the offset, and a common asymmetry is all the loops ask for; but on a later, smaller
//! stroke the plays it does not reach keep their rest state, and the offset still holds their
//! share: a 40 V sine on a stack calibrated at 80 V showed a constant error of `Σ p·s` over the
//! wide plays, 1.9 µm. Only where each play first moves does the record tell its shift: the
//! first strokes from rest (a rising play moves first at `v = r⁺`, a falling one at `−r⁻`).
//!
//! **The fit.** Gauss–Newton on the shifts with the offset projected out. The derivative of a
//! play's output with respect to its shift is exact and cheap: `−1` while the play is dragged,
//! held while it rests, `0` until it first moves (tangent propagation beside the play); the
//! output's derivative is the weight times that, through the dynamics. Each step is projected
//! back into the valid region: thresholds `≥ 0` and both sequences non-decreasing
//! (`|s_(j+1) − s_j| ≤ w_(j+1) − w_j`), so the model stays a valid, invertible play model.

use alloc::vec;
use alloc::vec::Vec;

use nalgebra::{DMatrix, DVector};

use crate::identify_dynamics::{Batch, Dynamics};
use crate::identify_record::{Piece, Record};
use crate::input_map::InputMap;

/// Gauss–Newton iterations of the shift fit.
const ITERATIONS: usize = 30;

/// The play model with fixed weights, its shifts the unknowns.
pub(crate) struct Shifts<'a> {
    pub record: &'a Record<'a>,
    pub dynamics: Option<&'a Dynamics>,
    pub widths: &'a [f64],
    pub map: Option<InputMap>,
    /// `p0` and the plays' weights [µm/V].
    pub p0: f64,
    pub weights: &'a [f64],
}

/// The centred sums of one pass: the cost and, with the Jacobian, `JᵀJ` and `Jᵀr`.
struct Sums {
    cost: f64,
    jtj: DMatrix<f64>,
    jtr: DVector<f64>,
}

impl Shifts<'_> {
    /// The shifts within the valid region: each `|s_j| ≤ w_j`, and neighbours within the
    /// widths' spacing (both threshold sequences non-decreasing), by a forward sweep.
    pub(crate) fn project(&self, s: &mut [f64]) {
        let mut prev: Option<(f64, f64)> = None;
        for (sj, &w) in s.iter_mut().zip(self.widths) {
            let (mut lo, mut hi) = (-w, w);
            if let Some((sp, wp)) = prev {
                let room = w - wp;
                lo = lo.max(sp - room);
                hi = hi.min(sp + room);
            }
            *sj = sj.clamp(lo, hi);
            prev = Some((*sj, w));
        }
    }

    /// One pass with the shifts `s`: the cost (offset projected out), and with `jacobian`
    /// the normal equations of the shifts.
    fn sums(&self, s: &[f64], jacobian: bool) -> Sums {
        let n = self.widths.len();
        let th = crate::identify_plays_pass::thresholds(self.widths, s, 0.0);
        let mut f = vec![0.0; n];
        let mut tangent = vec![0.0; n];
        let mut jac = vec![0.0; if jacobian { n } else { 0 }];
        let mut out = [0.0];
        let (mut g_out, mut g_jac): (Option<Batch>, Option<Batch>) = (None, None);
        let k = jac.len();
        let (mut jj, mut j_sum, mut jr) = (vec![0.0; k * k], vec![0.0; k], vec![0.0; k]);
        let (mut r_sum, mut rr, mut count) = (0.0, 0.0, 0.0);
        let record = self.record;
        let mut add = |jac: &[f64], r: f64, w: f64, ss: f64| {
            r_sum += w * r;
            rr += w * r * r + ss;
            count += w;
            for a in 0..k {
                let wa = w * jac[a];
                j_sum[a] += wa;
                jr[a] += wa * r;
                for (b, &jb) in jac[..=a].iter().enumerate() {
                    jj[a * k + b] += wa * jb;
                }
            }
        };
        for piece in &record.pieces {
            match *piece {
                Piece::Samples { start, end } => {
                    for (&uk, &yk) in record.u[start..end].iter().zip(&record.y[start..end]) {
                        let v = self.map.map_or(uk, |m| m.phi(uk));
                        let mut y = self.p0 * v;
                        for j in 0..n {
                            let (lo, hi) = (v - th[j].0, v + th[j].1);
                            if f[j] > hi {
                                (f[j], tangent[j]) = (hi, -1.0);
                            } else if f[j] < lo {
                                (f[j], tangent[j]) = (lo, -1.0);
                            }
                            y += self.weights[j] * f[j];
                        }
                        out[0] = y;
                        if let Some(d) = self.dynamics {
                            g_out.get_or_insert_with(|| Batch::new(d, &out)).apply(&mut out);
                        }
                        if jacobian {
                            jac.iter_mut().zip(&tangent).zip(self.weights).for_each(|((j, t), p)| *j = p * t);
                            if let Some(d) = self.dynamics {
                                g_jac.get_or_insert_with(|| Batch::new(d, &jac)).apply(&mut jac);
                            }
                        }
                        if !yk.is_nan() {
                            add(&jac, out[0] - yk, 1.0, 0.0);
                        }
                    }
                }
                Piece::Held(h) if h.readings > 0 => add(&jac, out[0] - h.mean, h.readings as f64, h.ss),
                Piece::Held(_) => {}
            }
        }
        let nn = count.max(1.0);
        let cost = (rr - r_sum * r_sum / nn).max(0.0);
        let jtj = DMatrix::from_fn(k, k, |a, b| {
            let (a, b) = if b <= a { (a, b) } else { (b, a) };
            jj[a * k + b] - j_sum[a] * j_sum[b] / nn
        });
        let jtr = DVector::from_fn(k, |a, _| jr[a] - j_sum[a] * r_sum / nn);
        Sums { cost, jtj, jtr }
    }

    /// The shifts from `s0` (projected) minimizing the output error: damped Gauss–Newton,
    /// each step projected, kept when the cost falls.
    pub(crate) fn fit(&self, s0: &[f64]) -> Vec<f64> {
        let mut s = s0.to_vec();
        self.project(&mut s);
        let mut current = self.sums(&s, true);
        let mut lambda = 1e-3;
        for _ in 0..ITERATIONS {
            let n = s.len();
            let scale = (0..n).map(|i| current.jtj[(i, i)]).fold(0.0, f64::max).max(f64::MIN_POSITIVE);
            let mut improved = false;
            for _ in 0..8 {
                let mut lhs = current.jtj.clone();
                for i in 0..n {
                    lhs[(i, i)] += lambda * current.jtj[(i, i)].max(1e-9 * scale);
                }
                let Some(step) = lhs.cholesky().map(|ch| ch.solve(&(-&current.jtr))) else {
                    lambda *= 10.0;
                    continue;
                };
                let mut trial: Vec<f64> = s.iter().zip(step.iter()).map(|(a, d)| a + d).collect();
                self.project(&mut trial);
                let cost = self.sums(&trial, false).cost;
                if cost < current.cost {
                    let converged = current.cost - cost <= 1e-10 * current.cost;
                    s = trial;
                    current = self.sums(&s, true);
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
        s
    }
}
