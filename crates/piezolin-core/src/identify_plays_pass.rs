//! One pass of the Prandtl–Ishlinskii fit over the record: the play regressors through the
//! dynamics and their normal equations, the weights solved under the slope constraint, and
//! for the map's Gauss–Newton step the output's sensitivities to the nonlinear parameters.
//!
//! The regressors are `z_j = F_j − F_(j+1)` (`F_0 = v = φ(U)`, `F_(N+1) = 0`), so that the
//! output is `Σ s_j·z_j` in the cumulative slopes `s_j`; each passes through `G` (a copy of the
//! dynamics per regressor, settled at its first value, as the model's are). The sums are taken
//! about the first reading's values (then centred, the offset projected out) to keep their
//! magnitudes small. Held runs count by their summaries.

use alloc::vec;
use alloc::vec::Vec;

use nalgebra::{DMatrix, DVector};

use crate::identify_dynamics::{Batch, Dynamics};
use crate::identify_record::{Piece, Record};
use crate::input_map::InputMap;
use crate::minimize;

/// The nonlinear parameters: the map's relative gain changes at the reach `R` [V], `c2·R` and
/// `c3·R²`, and the threshold asymmetry `ρ`.
pub(crate) type Shape = [f64; 3];

/// The map of a shape, for a reach `reach_v` [V] (`None` when both gain changes are 0 and the
/// map is not fitted).
pub(crate) fn shape_map(x: &Shape, reach_v: f64) -> InputMap {
    InputMap { c2_per_v: x[0] / reach_v, c3_per_v2: x[1] / (reach_v * reach_v) }
}

/// The plays for half-widths `widths` [V], shifts `shifts` [V] and a common asymmetry `rho`:
/// `(r⁺, r⁻) = (w + s + ρ·w, w − s − ρ·w)`, each sequence held non-decreasing and `≥ 0`
/// against rounding (the shifts are kept within that, `|s_(j+1) − s_j| ≤ w_(j+1) − w_j`).
pub(crate) fn thresholds(widths: &[f64], shifts: &[f64], rho: f64) -> Vec<(f64, f64)> {
    let (mut up, mut down) = (0.0f64, 0.0f64);
    (widths.iter().zip(shifts))
        .map(|(&w, &s)| {
            up = up.max(w + s + rho * w);
            down = down.max(w - s - rho * w);
            (up, down)
        })
        .collect()
}

/// The plays with their state and the map before them: raw regressors sample by sample.
struct Bank {
    th: Vec<(f64, f64)>,
    map: Option<InputMap>,
    f: Vec<f64>,
}

impl Bank {
    fn new(widths: &[f64], shifts: &[f64], x: &Shape, map: bool, reach_v: f64) -> Self {
        let th = thresholds(widths, shifts, x[2]);
        let f = vec![0.0; th.len()];
        Self { th, map: map.then(|| shape_map(x, reach_v)), f }
    }

    /// Moves to voltage `u` [V]; writes `z` (`plays + 1` values).
    #[inline]
    fn step(&mut self, u: f64, z: &mut [f64]) {
        let v = self.map.map_or(u, |m| m.phi(u));
        for (f, &(up, down)) in self.f.iter_mut().zip(&self.th) {
            // max(v − r⁺, min(v + r⁻, f)) as plain comparisons (finite values).
            let hi = v + down;
            let lo = v - up;
            let m = if *f < hi { *f } else { hi };
            *f = if m > lo { m } else { lo };
        }
        // z_0 = v − F_1, z_j = F_j − F_(j+1), z_N = F_N.
        let next = self.f.iter().copied().chain(core::iter::once(0.0));
        let this = core::iter::once(v).chain(self.f.iter().copied());
        for ((zj, a), b) in z.iter_mut().zip(this).zip(next) {
            *zj = a - b;
        }
    }
}

/// The dynamics for several signals, started at the first values seen.
struct Filters<'a> {
    template: Option<&'a Dynamics>,
    batch: Option<Batch>,
}

impl<'a> Filters<'a> {
    fn new(template: Option<&'a Dynamics>) -> Self {
        Self { template, batch: None }
    }

    /// The signals `x` through the dynamics (settled at the first values seen).
    #[inline]
    fn apply(&mut self, x: &mut [f64]) {
        let Some(d) = self.template else {
            return;
        };
        self.batch.get_or_insert_with(|| Batch::new(d, x)).apply(x);
    }
}

/// What a pass needs to know: the record, the dynamics, the play half-widths, the reach, and
/// whether the map is fitted.
#[derive(Clone, Copy)]
pub(crate) struct Pass<'a> {
    pub record: &'a Record<'a>,
    pub dynamics: Option<&'a Dynamics>,
    pub widths: &'a [f64],
    /// Each play's shift [V] (before the common asymmetry).
    pub shifts: &'a [f64],
    pub reach_v: f64,
    pub map: bool,
}

/// The sums of one pass: of the regressors `z`, the sensitivities `j` (if asked) and `y`, all
/// about the first reading's values. Symmetric sums are kept as packed lower triangles.
pub(crate) struct Sums {
    m: usize,
    k: usize,
    zz: Vec<f64>,
    z: Vec<f64>,
    zy: Vec<f64>,
    y: f64,
    yy: f64,
    n: f64,
    jj: Vec<f64>,
    j: Vec<f64>,
    jz: Vec<f64>,
    jy: Vec<f64>,
    z_ref: Vec<f64>,
    y_ref: f64,
    /// `z − z_ref` of the sample being added.
    dz: Vec<f64>,
}

/// The centred normal equations: `A = Σ z̃z̃ᵀ`, `b = Σ z̃ỹ`, `yy = Σ ỹ²` (tildes: deviations
/// from the means over the readings), and the means.
pub(crate) struct Centred {
    pub a: DMatrix<f64>,
    pub b: DVector<f64>,
    pub yy: f64,
    pub z_mean: DVector<f64>,
    pub y_mean: f64,
}

/// `Σ_(i ≤ j)` packed lower triangle of an `n × n` symmetric matrix, unpacked.
fn unpack(packed: &[f64], n: usize) -> DMatrix<f64> {
    let mut out = DMatrix::zeros(n, n);
    let mut idx = 0;
    for a in 0..n {
        for b in 0..=a {
            out[(a, b)] = packed[idx];
            out[(b, a)] = packed[idx];
            idx += 1;
        }
    }
    out
}

impl Sums {
    fn new(m: usize, k: usize) -> Self {
        Self {
            m,
            k,
            zz: vec![0.0; m * (m + 1) / 2],
            z: vec![0.0; m],
            zy: vec![0.0; m],
            y: 0.0,
            yy: 0.0,
            n: 0.0,
            jj: vec![0.0; k * (k + 1) / 2],
            j: vec![0.0; k],
            jz: vec![0.0; k * m],
            jy: vec![0.0; k],
            z_ref: vec![0.0; m],
            y_ref: f64::NAN,
            dz: vec![0.0; m],
        }
    }

    /// Adds a reading `y` with regressors `z` and sensitivities `j`, of weight `w` (a held run's
    /// readings; its spread `ss` about its mean `y` added to `Σ y²`).
    #[inline]
    fn add(&mut self, z: &[f64], j: &[f64], y: f64, w: f64, ss: f64) {
        if self.y_ref.is_nan() {
            self.y_ref = y;
            self.z_ref.copy_from_slice(z);
        }
        let y = y - self.y_ref;
        for ((d, &v), &r) in self.dz.iter_mut().zip(z).zip(&self.z_ref) {
            *d = v - r;
        }
        let dz = &self.dz[..];
        let mut packed = self.zz.iter_mut();
        for (a, &za) in dz.iter().enumerate() {
            let wa = w * za;
            self.z[a] += wa;
            self.zy[a] += wa * y;
            // The finite slice first: zip stops before taking an element it would drop.
            for (&zb, p) in dz[..=a].iter().zip(packed.by_ref()) {
                *p += wa * zb;
            }
        }
        let mut packed = self.jj.iter_mut();
        for (p, &jp) in j.iter().enumerate() {
            let wj = w * jp;
            self.j[p] += wj;
            self.jy[p] += wj * y;
            for (&jq, q) in j[..=p].iter().zip(packed.by_ref()) {
                *q += wj * jq;
            }
            for (s, &za) in self.jz[p * self.m..(p + 1) * self.m].iter_mut().zip(dz) {
                *s += wj * za;
            }
        }
        self.y += w * y;
        self.yy += w * y * y + ss;
        self.n += w;
    }

    /// The regressors' centred normal equations.
    pub(crate) fn centred(&self) -> Centred {
        let n = self.n.max(1.0);
        let z = DVector::from_column_slice(&self.z);
        let z_ref = DVector::from_column_slice(&self.z_ref);
        Centred {
            a: unpack(&self.zz, self.m) - &z * z.transpose() / n,
            b: DVector::from_column_slice(&self.zy) - &z * (self.y / n),
            yy: self.yy - self.y * self.y / n,
            z_mean: &z / n + z_ref,
            y_mean: self.y / n + if self.y_ref.is_nan() { 0.0 } else { self.y_ref },
        }
    }

    /// The Gauss–Newton step's matrix and gradient for the nonlinear parameters at the
    /// weights `s` (variable projection, Kaufman's form): `H = J̃ᵀJ̃ − (J̃ᵀZ̃)·A⁻¹·(Z̃ᵀJ̃)` and
    /// `g = J̃ᵀ(Z̃s − ỹ)`.
    pub(crate) fn gauss_newton(&self, centred: &Centred, s: &DVector<f64>) -> (DMatrix<f64>, DVector<f64>) {
        let n = self.n.max(1.0);
        let (j, z) = (DVector::from_column_slice(&self.j), DVector::from_column_slice(&self.z));
        let jj = unpack(&self.jj, self.k) - &j * j.transpose() / n;
        let jz = DMatrix::from_row_slice(self.k, self.m, &self.jz) - &j * z.transpose() / n;
        let jy = DVector::from_column_slice(&self.jy) - &j * (self.y / n);
        let g = &jz * s - jy;
        let h = match centred.a.clone().cholesky() {
            Some(ch) => &jj - &jz * ch.solve(&jz.transpose()),
            None => jj,
        };
        (h, g)
    }
}

impl Pass<'_> {
    /// The sums over the record for the shape `x`; with `weights`, also the output's
    /// sensitivities to `x` at those weights (forward differences of `δ`).
    pub(crate) fn sums(&self, x: &Shape, weights: Option<&[f64]>) -> Sums {
        const DELTA: f64 = 1e-6;
        let m = self.widths.len() + 1;
        let k = if weights.is_some() {
            if self.map {
                3
            } else {
                1
            }
        } else {
            0
        };
        let free: &[usize] = if self.map { &[0, 1, 2] } else { &[2] };
        let mut base = Bank::new(self.widths, self.shifts, x, self.map, self.reach_v);
        let mut perturbed: Vec<Bank> = free[..k]
            .iter()
            .map(|&p| {
                let mut xp = *x;
                xp[p] += DELTA;
                Bank::new(self.widths, self.shifts, &xp, self.map, self.reach_v)
            })
            .collect();
        let mut z_filters = Filters::new(self.dynamics);
        let mut out_filters = Filters::new(self.dynamics);
        let (mut z, mut raw, mut outs, mut j) = (vec![0.0; m], vec![0.0; m], vec![0.0; k + 1], vec![0.0; k]);
        let combine = |w: &[f64], z: &[f64]| w.iter().zip(z).map(|(a, b)| a * b).sum::<f64>();
        let mut sums = Sums::new(m, k);
        let record = self.record;
        for piece in &record.pieces {
            match *piece {
                Piece::Samples { start, end } => {
                    for (&uk, &yk) in record.u[start..end].iter().zip(&record.y[start..end]) {
                        base.step(uk, &mut z);
                        if let Some(w) = weights {
                            outs[0] = combine(w, &z);
                            for (o, bank) in outs[1..].iter_mut().zip(&mut perturbed) {
                                bank.step(uk, &mut raw);
                                *o = combine(w, &raw);
                            }
                            out_filters.apply(&mut outs);
                            j.iter_mut().zip(&outs[1..]).for_each(|(d, o)| *d = (o - outs[0]) / DELTA);
                        }
                        z_filters.apply(&mut z);
                        if !yk.is_nan() {
                            sums.add(&z, &j, yk, 1.0, 0.0);
                        }
                    }
                }
                Piece::Held(h) if h.readings > 0 => sums.add(&z, &j, h.mean, h.readings as f64, h.ss),
                Piece::Held(_) => {}
            }
        }
        sums
    }
}

/// The slopes `s ≥ floor` [µm/V] and the offset [µm] that solve the centred normal equations
/// (non-negative least squares on `s − floor`), and the cost [µm²].
pub(crate) fn solve(c: &Centred, floor: f64) -> (Vec<f64>, f64, f64) {
    let m = c.b.len();
    let mut a = c.a.clone();
    let ridge = 1e-12 * (0..m).map(|i| a[(i, i)]).sum::<f64>() / m as f64;
    for i in 0..m {
        a[(i, i)] += ridge;
    }
    let rhs = &c.b - &a * DVector::from_element(m, floor);
    let s: Vec<f64> = minimize::nnls(&a, &rhs).iter().map(|v| v + floor).collect();
    let sv = DVector::from_column_slice(&s);
    let offset = c.y_mean - c.z_mean.dot(&sv);
    let cost = (c.yy - 2.0 * sv.dot(&c.b) + (sv.transpose() * &c.a * &sv)[0]).max(0.0);
    (s, offset, cost)
}
