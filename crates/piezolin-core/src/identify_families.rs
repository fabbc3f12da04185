//! Identification of every hysteresis family from one record: the paper's Bouc-Wen, the
//! generalized Bouc-Wen and Prandtl–Ishlinskii with asymmetric plays, each optionally behind
//! the field-dependent gain (the [`InputMap`]).
//!
//! - **The paper's Bouc-Wen** without a map is [`identify`](crate::identify), unchanged (the
//!   same result bit for bit); with a map, the generalized fit below restricted to the paper's
//!   terms.
//! - **The generalized Bouc-Wen** (`identify_generalized.rs`): for a fixed `dp`, the state
//!   update `dh/dU = α − |h|·Φ` is linear in `(α, β0 … β6)` (the equation error, as the
//!   paper's start); a golden-section search over `dp` picks the start whose *simulation*
//!   fits best, projected into the valid region; then Levenberg–Marquardt on the output error
//!   over `dp, α, β`, the output offset, the initial state and the map.
//! - **Prandtl–Ishlinskii** (`identify_plays.rs`): thresholds on a grid over the record's
//!   voltage span; the output is linear in `p0`, the weights and the offset, so those follow
//!   by least squares with every cumulative slope `p0 + p_1 + … + p_j` held at or above a
//!   floor (non-negative least squares in the slopes); the map by a 2-D search around that
//!   solve (variable projection).
//!
//! **Invertible by construction.** Every fit stays inside the region where the model is valid
//! and invertible over the voltage range (the record's, or the one given): the generalized
//! Bouc-Wen's state bounded and `dp − α + |h|·Φ > 0` on every reachable state, the play
//! model's cumulative slopes positive, the map rising. The equation-error start is projected
//! into it, Levenberg–Marquardt rejects steps that leave it, the play weights are solved
//! under the constraint. So [`Model::new`](crate::Model::new) and
//! [`ModelCompensator::new`](crate::ModelCompensator::new) accept the result over that range,
//! and the margin is reported; when no start inside exists the error says which condition
//! failed ([`IdentifyError::NoInvertibleFit`]). Only the paper's unchanged fit may return a
//! model that is not invertible, flagged (`invertible == false`), as before.

use alloc::format;
use alloc::string::String;
use alloc::vec::Vec;

use crate::boucwen::BoucWenParams;
use crate::error::InputError;
use crate::hysteresis::{Hysteresis, HysteresisParams};
use crate::identify::{check_record, identify_through, Exponent, Fit, IdentifyError, IdentifyOptions};
use crate::identify_dynamics::Dynamics;
use crate::input_map::InputMap;

/// A hysteresis family, as identification names it.
///
/// ```
/// use piezolin_core::HysteresisFamily;
/// assert_eq!(HysteresisFamily::from_key("prandtl-ishlinskii"), Some(HysteresisFamily::PrandtlIshlinskii));
/// assert_eq!(HysteresisFamily::GeneralizedBoucWen.key(), "generalized-bouc-wen");
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum HysteresisFamily {
    /// The paper's symmetric Bouc-Wen model (the default).
    #[default]
    BoucWen,
    /// The generalized Bouc-Wen model for asymmetric loops.
    GeneralizedBoucWen,
    /// Prandtl–Ishlinskii with asymmetric play operators.
    PrandtlIshlinskii,
}

impl HysteresisFamily {
    /// Every family, in the order above.
    pub const ALL: [Self; 3] = [Self::BoucWen, Self::GeneralizedBoucWen, Self::PrandtlIshlinskii];

    /// The family's key in model files: `"bouc-wen"`, `"generalized-bouc-wen"`,
    /// `"prandtl-ishlinskii"`.
    pub fn key(self) -> &'static str {
        match self {
            Self::BoucWen => "bouc-wen",
            Self::GeneralizedBoucWen => "generalized-bouc-wen",
            Self::PrandtlIshlinskii => "prandtl-ishlinskii",
        }
    }

    /// The family of a key (see [`HysteresisFamily::key`]).
    pub fn from_key(key: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|f| f.key() == key)
    }

    /// The family's name in words, as [`HysteresisParams::family`] gives it.
    pub fn name(self) -> &'static str {
        match self {
            Self::BoucWen => "Bouc-Wen",
            Self::GeneralizedBoucWen => "generalized Bouc-Wen",
            Self::PrandtlIshlinskii => "Prandtl-Ishlinskii",
        }
    }
}

/// The default number of plays of the Prandtl–Ishlinskii fit.
pub const DEFAULT_PLAYS: usize = 24;

/// Which family a hysteresis fit identifies, and how.
///
/// ```
/// use piezolin_core::{FamilyOptions, HysteresisFamily};
/// let opts = FamilyOptions { family: HysteresisFamily::GeneralizedBoucWen, input_map: true, ..FamilyOptions::default() };
/// assert_eq!(FamilyOptions::default().family, HysteresisFamily::BoucWen);
/// assert!(opts.voltage_range_v.is_none()); // the record's own
/// ```
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FamilyOptions {
    /// The family (default: the paper's Bouc-Wen).
    pub family: HysteresisFamily,
    /// Also fit the field-dependent gain `φ(U) = U + c2·U² + c3·U³` (default: no).
    pub input_map: bool,
    /// The voltages [V] the model must be valid and invertible over, `(lo, hi)` with `lo < hi`
    /// (ends may be infinite); `None` (default): the record's voltage range. A compensator's
    /// limits should lie within it: the generalized Bouc-Wen's boundedness depends on the signs
    /// of `U` reachable, and every family's margin on how far the voltage goes.
    pub voltage_range_v: Option<(f64, f64)>,
    /// Plays of the Prandtl–Ishlinskii fit, at least 1 (default [`DEFAULT_PLAYS`]): their
    /// half-widths evenly spaced over half the voltage span.
    pub plays: usize,
}

impl Default for FamilyOptions {
    fn default() -> Self {
        Self { family: HysteresisFamily::BoucWen, input_map: false, voltage_range_v: None, plays: DEFAULT_PLAYS }
    }
}

impl FamilyOptions {
    /// Whether this is the paper's unchanged fit ([`identify`](crate::identify)).
    pub(crate) fn is_paper(&self) -> bool {
        self.family == HysteresisFamily::BoucWen && !self.input_map
    }
}

/// An identified hysteresis of any family and how well it fits.
///
/// ```
/// use piezolin_core::{identify_family, FamilyOptions, HysteresisFamily, IdentifyOptions, Model, ModelParams};
/// use piezolin_core::{GeneralizedBoucWenParams, Hysteresis};
/// // A bipolar record of an asymmetric loop: 70 V sines with minor loops, 20 samples/s.
/// let truth = GeneralizedBoucWenParams { dp: 1.5, alpha: 0.8, beta: [0.006, 0.01, 0.001, -0.001, 0.0005, 0.001, -0.0005] };
/// let u: Vec<f64> = (0..600).map(|k| { let t = f64::from(k) / 200.0; 70.0 * (6.283 * t).sin() * (1.0 - 0.25 * t) }).collect();
/// let mut m = Hysteresis::new(&truth.into(), None, (-70.0, 70.0))?;
/// let y: Vec<f64> = u.iter().map(|&x| m.step(x)).collect();
/// let opts = FamilyOptions { family: HysteresisFamily::GeneralizedBoucWen, ..FamilyOptions::default() };
/// let fit = identify_family(&u, &y, &IdentifyOptions::default(), &opts)?;
/// assert!(fit.rmse < 1e-6 && fit.margin_um_per_v > 0.0);
/// // The model is valid over the record's voltage range:
/// let params = ModelParams { voltage_range_v: fit.voltage_range_v, ..ModelParams::hysteresis_only(fit.hysteresis.clone()) };
/// assert!(Model::new(params, 20.0).is_ok());
/// # Ok::<(), Box<dyn core::error::Error>>(())
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct HysteresisFit {
    /// The identified family and its parameters.
    pub hysteresis: HysteresisParams,
    /// The identified map (`None` when not fitted).
    pub input_map: Option<InputMap>,
    /// The voltages [V] the model was held valid and invertible over.
    pub voltage_range_v: (f64, f64),
    /// Output offset [µm]: the record is `y ≈ S(φ(U)) + offset` (through the dynamics).
    pub offset: f64,
    /// The Bouc-Wen families' state at the first sample [µm] (the play model starts at rest,
    /// moved to the first voltage: 0).
    pub h0: f64,
    /// RMS of the output error [µm].
    pub rmse: f64,
    /// `rmse / std(y)`.
    pub nrmse: f64,
    /// `1 − SSR/SST`.
    pub r2: f64,
    /// Iterations of the nonlinear fit.
    pub iterations: usize,
    /// One-sigma standard errors by parameter name (`dp`, `alpha`, `beta[3]`, `p0_um_per_v`,
    /// `weight_um_per_v[2]`, `c2_per_v`, `offset`, `h0`, …).
    pub std_errors: Vec<(String, f64)>,
    /// The invertibility margin [µm/V]: the least slope `dS(φ(U))/dU` over the states reachable
    /// from rest within `voltage_range_v` (`dp − sup dh/dU` for the paper's model). A
    /// compensator needs it `> 0`.
    pub margin_um_per_v: f64,
    /// Whether the margin is positive, i.e. the model can serve as a compensator over the range.
    pub invertible: bool,
    /// The paper's `sup dh/dU` from rest [µm/V] (NaN for the other families).
    pub invertibility_bound: f64,
}

impl HysteresisFit {
    /// The standard error of the parameter `name`, if it was fitted.
    pub fn std_error(&self, name: &str) -> Option<f64> {
        self.std_errors.iter().find(|(k, _)| k == name).map(|&(_, v)| v)
    }

    /// Why the model cannot serve as a compensator, if it cannot.
    pub fn invertibility_message(&self) -> Option<String> {
        (!self.invertible).then(|| match &self.hysteresis {
            HysteresisParams::BoucWen(p) => format!(
                "identified model is not invertible: dp = {} µm/V does not exceed sup dh/dU = {} µm/V, \
                 so it cannot serve as a compensator",
                p.dp, self.invertibility_bound
            ),
            h => format!(
                "identified {} model is not invertible over {} V to {} V (margin {} µm/V)",
                h.family(),
                self.voltage_range_v.0,
                self.voltage_range_v.1,
                self.margin_um_per_v
            ),
        })
    }

    /// The paper's fit as a family fit over `range` [V].
    pub fn from_paper(fit: &Fit, range: (f64, f64)) -> Self {
        let se = fit.std_errors;
        let mut std_errors: Vec<(String, f64)> =
            [("dp", se.dp), ("a", se.a), ("b", se.b), ("gamma", se.gamma), ("offset", se.offset), ("h0", se.h0)]
                .into_iter()
                .map(|(k, v)| (String::from(k), v))
                .collect();
        if let Some(n) = se.n {
            std_errors.push((String::from("n"), n));
        }
        Self {
            hysteresis: fit.params.into(),
            input_map: None,
            voltage_range_v: range,
            offset: fit.offset,
            h0: fit.h0,
            rmse: fit.rmse,
            nrmse: fit.nrmse,
            r2: fit.r2,
            iterations: fit.iterations,
            std_errors,
            margin_um_per_v: fit.params.dp - fit.invertibility_bound,
            invertible: fit.invertible,
            invertibility_bound: fit.invertibility_bound,
        }
    }
}

/// Identifies the hysteresis family `family` names (and its map, if asked) from voltages `u`
/// [V] and displacements `y` [µm] sampled at any rate (NaN: no reading at that sample; the
/// voltage is still applied). `opts` gives the iterations (and `n` for the paper's model).
pub fn identify_family(
    u: &[f64],
    y: &[f64],
    opts: &IdentifyOptions,
    family: &FamilyOptions,
) -> Result<HysteresisFit, IdentifyError> {
    identify_family_through(u, y, opts, family, None)
}

/// [`identify_family`] for a record whose static output passes through known linear dynamics
/// (started settled at the first sample's static output) before the offset.
pub(crate) fn identify_family_through(
    u: &[f64],
    y: &[f64],
    opts: &IdentifyOptions,
    family: &FamilyOptions,
    dynamics: Option<&Dynamics>,
) -> Result<HysteresisFit, IdentifyError> {
    check_options(family)?;
    if family.is_paper() {
        let fit = identify_through(u, y, opts, dynamics)?;
        let range = family.voltage_range_v.unwrap_or_else(|| voltage_range(u));
        return Ok(HysteresisFit::from_paper(&fit, range));
    }
    let (lo, hi) = check_record(u, y, opts)?;
    let range = family.voltage_range_v.unwrap_or((lo, hi));
    let problem = FamilyProblem::new(u, y, range, dynamics, opts, family);
    match family.family {
        HysteresisFamily::BoucWen | HysteresisFamily::GeneralizedBoucWen => {
            crate::identify_generalized::fit(&problem, family.family)
        }
        HysteresisFamily::PrandtlIshlinskii => crate::identify_plays::fit(&problem, family.plays),
    }
}

/// `y` [µm] with every hold (run of constant `u`) longer than `settle` samples set to its
/// mean from `settle` samples on. The hysteresis does not move while the voltage is held, but
/// [`Dynamics::undo_lag`] leaves the bending mode in: behind a lightly damped mode the
/// reading just after a step is far from the level it rings toward, and the equation-error
/// start took it for the state's jump (the asymmetric terms and the map projected to 0, a
/// local minimum the output-error fit stayed in).
fn settled_holds(u: &[f64], y: &[f64], settle: usize) -> Vec<f64> {
    let mut out = y.to_vec();
    let mut start = 0;
    for k in 1..=u.len() {
        if k < u.len() && u[k] == u[start] {
            continue;
        }
        if k > start + settle {
            let tail = &y[start + settle..k];
            let mean = tail.iter().sum::<f64>() / tail.len() as f64;
            out[start..k].fill(mean);
        }
        start = k;
    }
    out
}

/// The record's voltage range `(min, max)` [V].
pub(crate) fn voltage_range(u: &[f64]) -> (f64, f64) {
    u.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| (a.min(x), b.max(x)))
}

/// The options' own checks; errors name the option.
fn check_options(family: &FamilyOptions) -> Result<(), IdentifyError> {
    if let Some((lo, hi)) = family.voltage_range_v {
        if lo.is_nan() || hi.is_nan() || lo >= hi {
            return Err(InputError::OutOfRange {
                name: "voltage_range_v",
                value: hi,
                expected: "an interval lo < hi [V]",
            }
            .into());
        }
    }
    if family.family == HysteresisFamily::PrandtlIshlinskii && family.plays == 0 {
        return Err(InputError::OutOfRange { name: "plays", value: 0.0, expected: ">= 1" }.into());
    }
    Ok(())
}

/// What every family's fit works on: the record (the holds summarized), the start's view of
/// it, the range, the dynamics, the options.
pub(crate) struct FamilyProblem<'a> {
    pub record: crate::identify_record::Record<'a>,
    /// The readings with the gaps filled and the dynamics roughly undone (the lag and the dead
    /// time inverted, every settled hold at its settled level), for the starts.
    pub y_start: Vec<f64>,
    pub range: (f64, f64),
    pub dynamics: Option<&'a Dynamics>,
    pub max_iterations: usize,
    pub n: Exponent,
    pub input_map: bool,
}

impl<'a> FamilyProblem<'a> {
    fn new(
        u: &'a [f64],
        y: &'a [f64],
        range: (f64, f64),
        dynamics: Option<&'a Dynamics>,
        opts: &IdentifyOptions,
        family: &FamilyOptions,
    ) -> Self {
        let settle = dynamics.map_or(1, Dynamics::constant_after);
        let record = crate::identify_record::Record::new(u, y, settle);
        let filled = crate::identify::fill_gaps(y);
        let y_start = match dynamics {
            Some(d) => settled_holds(u, &d.undo_lag(&filled), settle),
            None => filled,
        };
        Self {
            record,
            y_start,
            range,
            dynamics,
            max_iterations: opts.max_iterations,
            n: opts.n,
            input_map: family.input_map,
        }
    }

    /// `√(SST / readings)` [µm]: the readings' spread.
    pub(crate) fn std_y(&self) -> f64 {
        crate::math::sqrt(self.record.sst / self.record.readings.max(1) as f64).max(1e-12)
    }

    /// The largest voltage magnitude of the range (or of the record, for an infinite range) [V].
    pub(crate) fn reach_v(&self) -> f64 {
        let (lo, hi) = voltage_range(self.record.u);
        let (a, b) = (self.range.0.max(lo), self.range.1.min(hi));
        a.abs().max(b.abs()).max(1e-12)
    }

    /// The report for a family's fit with parameters `hysteresis`, `map`, cost and standard
    /// errors (the margin computed over the range from rest).
    pub(crate) fn report(&self, parts: FitParts) -> HysteresisFit {
        let margin = Hysteresis::new(&parts.hysteresis, parts.input_map, self.range)
            .and_then(|h| h.min_slope(self.range.0, self.range.1))
            .unwrap_or(f64::NAN);
        let nr = self.record.readings.max(1) as f64;
        let rmse = crate::math::sqrt(parts.cost / nr);
        let std_y = crate::math::sqrt(self.record.sst / nr);
        let bound = match &parts.hysteresis {
            HysteresisParams::BoucWen(p) => p.max_slope(p.saturation_pow_n()),
            _ => f64::NAN,
        };
        HysteresisFit {
            hysteresis: parts.hysteresis,
            input_map: parts.input_map,
            voltage_range_v: self.range,
            offset: parts.offset,
            h0: parts.h0,
            rmse,
            nrmse: if std_y > 0.0 { rmse / std_y } else { f64::INFINITY },
            r2: if self.record.sst > 0.0 { 1.0 - parts.cost / self.record.sst } else { f64::NAN },
            iterations: parts.iterations,
            std_errors: parts.std_errors,
            margin_um_per_v: margin,
            invertible: margin > 0.0,
            invertibility_bound: bound,
        }
    }
}

/// A family fit's result before the report.
pub(crate) struct FitParts {
    pub hysteresis: HysteresisParams,
    pub input_map: Option<InputMap>,
    pub offset: f64,
    pub h0: f64,
    pub cost: f64,
    pub iterations: usize,
    pub std_errors: Vec<(String, f64)>,
}

/// The paper's parameters from the generalized ones restricted to its terms (`α = A`,
/// `β0 = Γ`, `β1 = B`).
pub(crate) fn paper_params(dp: f64, alpha: f64, beta0: f64, beta1: f64, n: f64) -> BoucWenParams {
    BoucWenParams { dp, a: alpha, b: beta1, gamma: beta0, n }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::generalized_boucwen::GeneralizedBoucWenParams;
    use crate::model::{Model, ModelParams};
    use crate::model_compensator::{ModelCompensator, PrefilterOptions};
    use crate::prandtl_ishlinskii::{Play, PrandtlIshlinskiiParams};
    use alloc::vec::Vec;

    /// 1 Hz sines decaying from 80 V over six periods (nested minor loops), then two periods of
    /// 30 V about 25 V (offset minor loops), from rest, at `fs` [Hz].
    fn excitation(fs: f64) -> Vec<f64> {
        let tau = core::f64::consts::TAU;
        let mut u = alloc::vec![0.0; 10];
        let n = (6.0 * fs) as usize;
        u.extend((0..n).map(|k| {
            let t = k as f64 / fs;
            80.0 * (1.0 - 0.12 * t) * crate::math::sin(tau * t)
        }));
        let m = (2.0 * fs) as usize;
        u.extend((0..m).map(|k| 25.0 + 30.0 * crate::math::sin(tau * k as f64 / fs)));
        u
    }

    fn run(p: &HysteresisParams, map: Option<InputMap>, u: &[f64]) -> Vec<f64> {
        let mut h = Hysteresis::new(p, map, (-100.0, 100.0)).unwrap();
        u.iter().map(|&x| h.step(x)).collect()
    }

    fn noisy(y: &[f64], seed: u64, sigma: f64) -> Vec<f64> {
        let mut rng = crate::rng::Rng::new(seed);
        y.iter().map(|v| v + sigma * rng.gaussian()).collect()
    }

    fn rel(a: f64, b: f64) -> f64 {
        (a - b).abs() / b.abs()
    }

    const MAP: InputMap = InputMap { c2_per_v: 2e-4, c3_per_v2: 5e-6 };

    fn asymmetric() -> GeneralizedBoucWenParams {
        GeneralizedBoucWenParams { dp: 1.5, alpha: 0.8, beta: [0.006, 0.01, 0.001, -0.001, 0.0005, 0.001, -0.0005] }
    }

    /// Plays on the fit's own grid for the record `u` (half-widths `j·span/(2·(N + 1))`), each
    /// shifted by a tenth of its half-width, weights falling with the width.
    fn on_grid(u: &[f64], plays: usize) -> PrandtlIshlinskiiParams {
        let (lo, hi) = voltage_range(u);
        let w = |j: usize| 0.5 * (hi - lo) / (plays + 1) as f64 * j as f64;
        let plays = (1..=plays).map(|j| Play::shifted(w(j), 0.1 * w(j), 0.3 / j as f64)).collect();
        PrandtlIshlinskiiParams { p0_um_per_v: 1.0, plays }
    }

    fn options(family: HysteresisFamily, input_map: bool) -> FamilyOptions {
        FamilyOptions { family, input_map, plays: 12, ..FamilyOptions::default() }
    }

    fn fit(u: &[f64], y: &[f64], family: HysteresisFamily, input_map: bool) -> HysteresisFit {
        identify_family(u, y, &IdentifyOptions::default(), &options(family, input_map)).unwrap()
    }

    #[test]
    fn each_family_recovers_its_own_parameters_from_a_noise_free_record() {
        let u = excitation(200.0);
        for map in [None, Some(MAP)] {
            let truth = asymmetric();
            let got = fit(&u, &run(&truth.into(), map, &u), HysteresisFamily::GeneralizedBoucWen, map.is_some());
            let HysteresisParams::GeneralizedBoucWen(q) = got.hysteresis else { panic!("{got:?}") };
            assert!(rel(q.dp, truth.dp) < 1e-9 && rel(q.alpha, truth.alpha) < 1e-9, "{q:?}");
            for (a, b) in q.beta.iter().zip(truth.beta) {
                assert!((a - b).abs() < 1e-9 * truth.beta[1], "{q:?}");
            }
            assert!(got.rmse < 1e-9 && got.offset.abs() < 1e-9 && got.h0.abs() < 1e-9, "{got:?}");
            assert_eq!(got.voltage_range_v, voltage_range(&u));

            let truth = BoucWenParams::PAPER;
            let got = fit(&u, &run(&truth.into(), map, &u), HysteresisFamily::BoucWen, true);
            let q = got.hysteresis.bouc_wen().unwrap();
            for (a, b) in [(q.dp, truth.dp), (q.a, truth.a), (q.b, truth.b), (q.gamma, truth.gamma)] {
                assert!(rel(a, b) < 1e-9, "{q:?}");
            }

            let truth = on_grid(&u, 12);
            let got = fit(&u, &run(&truth.clone().into(), map, &u), HysteresisFamily::PrandtlIshlinskii, map.is_some());
            let HysteresisParams::PrandtlIshlinskii(q) = &got.hysteresis else { panic!("{got:?}") };
            assert!(rel(q.p0_um_per_v, 1.0) < 1e-6, "{q:?}");
            for (a, b) in q.plays.iter().zip(&truth.plays) {
                assert!((a.weight_um_per_v - b.weight_um_per_v).abs() < 1e-6, "{a:?} vs {b:?}");
                assert!((a.r_up_v - b.r_up_v).abs() < 1e-4 && (a.r_down_v - b.r_down_v).abs() < 1e-4, "{a:?} vs {b:?}");
            }
            assert!(got.rmse < 1e-5, "{}", got.rmse);
            if let (Some(m), Some(t)) = (got.input_map, map) {
                assert!(rel(m.c2_per_v, t.c2_per_v) < 1e-5 && rel(m.c3_per_v2, t.c3_per_v2) < 1e-5, "{m:?}");
            }
        }
    }

    /// The largest gap [µm] between two play models over a stroke from rest to `centre` [V]
    /// along a half cosine, then two periods of a sine of `centre` about it (offset minor
    /// loops that leave the wide plays as the first stroke left them).
    fn offset_loop_gap(
        a: (&HysteresisParams, InputMap),
        b: (&HysteresisParams, InputMap),
        offset: f64,
        centre: f64,
    ) -> f64 {
        let tau = core::f64::consts::TAU;
        let mut u: Vec<f64> = (0..500)
            .map(|k| centre * crate::math::sin(core::f64::consts::FRAC_PI_2 * f64::from(k) / 500.0).powi(2))
            .collect();
        u.extend((0..2000).map(|k| centre + centre * crate::math::sin(tau * f64::from(k) / 1000.0)));
        let (ya, yb) = (run(a.0, Some(a.1), &u), run(b.0, Some(b.1), &u));
        ya.iter().zip(&yb).map(|(p, q)| (p + offset - q).abs()).fold(0.0, f64::max)
    }

    #[test]
    fn irregular_play_shifts_are_fitted_on_the_first_stroke_for_offset_loops_from_rest() {
        // Plays whose asymmetry changes sign from one width to the next (a random actuator's,
        // seed 16): on loops about ±20 V from rest the wide plays the loops never reach keep
        // the state the first stroke gave them, so their shifts, which only that stroke shows,
        // set the error. Fitted from one start the shifts stopped in a local minimum (0.24 /
        // 0.41 µm here; with the creep and dynamics of that actuator, 1.2 % of p-p on its ±40 µm
        // sines); from two, 0.29 / 0.30 µm.
        let r_up = [12.43, 12.70, 32.26, 33.65, 35.64, 40.47, 58.97, 70.70];
        let r_down = [8.66, 12.31, 23.14, 29.51, 43.48, 46.94, 53.95, 75.73];
        let weights = [0.245, 0.222, 0.210, 0.148, 0.083, 0.135, 0.111, 0.076];
        let plays =
            (0..8).map(|j| Play { r_up_v: r_up[j], r_down_v: r_down[j], weight_um_per_v: weights[j] }).collect();
        let truth: HysteresisParams = PrandtlIshlinskiiParams { p0_um_per_v: 1.94, plays }.into();
        let map = InputMap { c2_per_v: -1.2e-4, c3_per_v2: 4.6e-6 };
        let fs = 1000.0;
        let tau = core::f64::consts::TAU;
        let mut u = alloc::vec![0.0; 10];
        u.extend((0..(3.0 * fs) as usize).map(|k| 75.0 * crate::math::sin(tau * k as f64 / fs)));
        u.extend(excitation(fs).into_iter().map(|v| 75.0 / 80.0 * v));
        let y = noisy(&run(&truth, Some(map), &u), 6, 0.010);
        let got = identify_family(
            &u,
            &y,
            &IdentifyOptions::default(),
            &FamilyOptions { family: HysteresisFamily::PrandtlIshlinskii, input_map: true, ..FamilyOptions::default() },
        )
        .unwrap();
        let model_map = got.input_map.unwrap();
        for centre in [20.0, -20.0] {
            let gap = offset_loop_gap((&got.hysteresis, model_map), (&truth, map), got.offset, centre);
            assert!(gap < 0.35, "{centre} V: {gap} µm");
        }
    }

    #[test]
    fn noisy_records_are_fitted_within_stated_tolerances() {
        // 10 nm of sensor noise at 1 kHz: the generalized Bouc-Wen within 1 % (its small
        // asymmetric terms within 5 % of β1), the map's gains within 2 %, the play weights
        // within 0.01 µm/V, and the RMSE the noise's.
        let u = excitation(1000.0);
        let truth = asymmetric();
        let y = noisy(&run(&truth.into(), Some(MAP), &u), 3, 0.010);
        let got = fit(&u, &y, HysteresisFamily::GeneralizedBoucWen, true);
        let HysteresisParams::GeneralizedBoucWen(q) = got.hysteresis else { panic!("{got:?}") };
        assert!(rel(q.dp, truth.dp) < 0.01 && rel(q.alpha, truth.alpha) < 0.01, "{q:?}");
        for (a, b) in q.beta.iter().zip(truth.beta) {
            assert!((a - b).abs() < 0.05 * truth.beta[1], "{q:?}");
        }
        let m = got.input_map.unwrap();
        assert!(rel(m.c2_per_v, MAP.c2_per_v) < 0.02 && rel(m.c3_per_v2, MAP.c3_per_v2) < 0.02, "{m:?}");
        assert!((got.rmse - 0.010).abs() < 0.001, "{}", got.rmse);
        let se = got.std_error("beta[3]").unwrap();
        assert!(se > 0.0 && se < 0.05 * truth.beta[1], "{:?}", got.std_errors);
        assert!(got.std_error("c3_per_v2").is_some() && got.std_error("h0").is_some());

        let truth = on_grid(&u, 12);
        let y = noisy(&run(&truth.clone().into(), Some(MAP), &u), 4, 0.010);
        let got = fit(&u, &y, HysteresisFamily::PrandtlIshlinskii, true);
        let HysteresisParams::PrandtlIshlinskii(q) = &got.hysteresis else { panic!("{got:?}") };
        for (a, b) in q.plays.iter().zip(&truth.plays) {
            assert!((a.weight_um_per_v - b.weight_um_per_v).abs() < 0.01, "{a:?} vs {b:?}");
        }
        assert!((got.rmse - 0.010).abs() < 0.001, "{}", got.rmse);
        let names: Vec<&str> = got.std_errors.iter().map(|(k, _)| k.as_str()).collect();
        assert_eq!(&names[..3], ["p0_um_per_v", "weight_um_per_v[0]", "weight_um_per_v[1]"]);
        assert!(names.ends_with(&["offset", "c2_per_v", "c3_per_v2"]), "{names:?}");
    }

    #[test]
    fn missing_readings_leave_the_fits_to_the_readings_that_exist() {
        let u = excitation(200.0);
        let truth = asymmetric();
        let mut y = run(&truth.into(), Some(MAP), &u);
        let mut rng = crate::rng::Rng::new(5);
        for v in &mut y {
            if rng.uniform() < 0.2 {
                *v = f64::NAN;
            }
        }
        y[0] = f64::NAN;
        let got = fit(&u, &y, HysteresisFamily::GeneralizedBoucWen, true);
        let HysteresisParams::GeneralizedBoucWen(q) = got.hysteresis else { panic!("{got:?}") };
        assert!(rel(q.dp, truth.dp) < 1e-9 && got.rmse < 1e-9, "{q:?}");
        let truth = on_grid(&u, 12);
        let mut y = run(&truth.into(), None, &u);
        y.iter_mut().step_by(3).for_each(|v| *v = f64::NAN);
        let got = fit(&u, &y, HysteresisFamily::PrandtlIshlinskii, false);
        assert!(got.rmse < 1e-5, "{}", got.rmse);
    }

    #[test]
    fn records_from_actuators_at_the_edge_give_invertible_models() {
        // Two actuators whose margin over the record's range is +2 % and −2 % of dp (the
        // second not invertible: its falling branch turns back near the tip). Noise-free, the
        // first is fitted exactly; the second's optimum lies outside the invertible region, and
        // every family's fit stays inside it (the paper's unchanged fit flags it instead). The
        // models are accepted by the model and the compensator over the record's range.
        let u = excitation(1000.0);
        let range = voltage_range(&u);
        let base = asymmetric();
        let margin = |alpha: f64| {
            let p = GeneralizedBoucWenParams { alpha, ..base };
            p.min_slope(range.0, range.1, 0.0, 0.0).map_or(-1.0, |m| m.0)
        };
        for share in [0.02, -0.02] {
            let (mut lo, mut hi) = (base.alpha, 1.2 * base.dp);
            for _ in 0..60 {
                let mid = 0.5 * (lo + hi);
                if margin(mid) > share * base.dp {
                    lo = mid;
                } else {
                    hi = mid;
                }
            }
            let truth = GeneralizedBoucWenParams { alpha: lo, ..base };
            let y = run(&truth.into(), None, &u);
            let paper = crate::identify::identify(&u, &y, &IdentifyOptions::default()).unwrap();
            assert_eq!(paper.invertible, share > 0.0, "{share}: {paper:?}");
            for (family, input_map) in [
                (HysteresisFamily::GeneralizedBoucWen, true),
                (HysteresisFamily::BoucWen, true),
                (HysteresisFamily::PrandtlIshlinskii, true),
            ] {
                let got = fit(&u, &y, family, input_map);
                assert!(got.invertible && got.margin_um_per_v > 0.0, "{share} {family:?}: {got:?}");
                let params = ModelParams {
                    input_map: got.input_map,
                    voltage_range_v: got.voltage_range_v,
                    ..ModelParams::hysteresis_only(got.hysteresis.clone())
                };
                let model = Model::new(params, 1000.0).unwrap();
                let comp = ModelCompensator::new(&model, range.0, range.1, PrefilterOptions::default()).unwrap();
                assert!((comp.margin_um_per_v() - got.margin_um_per_v).abs() <= 1e-9 * got.margin_um_per_v.max(1.0));
                if share > 0.0 && family == HysteresisFamily::GeneralizedBoucWen {
                    assert!(got.rmse < 1e-6 && rel(got.margin_um_per_v, margin(truth.alpha)) < 1e-4, "{got:?}");
                }
            }
        }
    }

    #[test]
    fn the_paper_without_a_map_is_identify_bit_for_bit() {
        let u = excitation(200.0);
        let y = noisy(&run(&BoucWenParams::PAPER.into(), None, &u), 1, 0.01);
        let paper = crate::identify::identify(&u, &y, &IdentifyOptions::default()).unwrap();
        let got = fit(&u, &y, HysteresisFamily::BoucWen, false);
        assert_eq!(got.hysteresis, paper.params.into());
        assert_eq!((got.offset.to_bits(), got.rmse.to_bits()), (paper.offset.to_bits(), paper.rmse.to_bits()));
        assert_eq!(got.std_error("gamma"), Some(paper.std_errors.gamma));
        assert_eq!(got.margin_um_per_v, paper.params.dp - paper.invertibility_bound);
    }

    #[test]
    fn errors_name_the_option_or_the_condition() {
        let u = excitation(200.0);
        let y = run(&BoucWenParams::PAPER.into(), None, &u);
        let opts = IdentifyOptions::default();
        let bad = FamilyOptions { plays: 0, ..options(HysteresisFamily::PrandtlIshlinskii, false) };
        let e = identify_family(&u, &y, &opts, &bad).unwrap_err();
        assert!(alloc::format!("{e}").starts_with("plays must be >= 1"), "{e}");
        let bad = FamilyOptions { voltage_range_v: Some((10.0, -10.0)), ..options(HysteresisFamily::BoucWen, true) };
        let e = identify_family(&u, &y, &opts, &bad).unwrap_err();
        assert!(alloc::format!("{e}").starts_with("voltage_range_v must be an interval"), "{e}");
        // A loop whose falling branch turns back: no invertible model of the paper's form fits
        // over the range it is asked for, and the error says which condition fails.
        let steep = BoucWenParams { dp: 0.8, a: 0.9, b: 0.008, gamma: 0.008, n: 1.0 };
        let y = run(&steep.into(), None, &u);
        let got = identify_family(&u, &y, &opts, &options(HysteresisFamily::BoucWen, true)).unwrap();
        assert!(got.invertible, "{got:?}");
        let e = IdentifyError::NoInvertibleFit {
            family: "generalized Bouc-Wen",
            range_v: (0.0, 1.0),
            reason: crate::ParameterError::NotInvertible { dp: 0.8, bound: 0.9 },
        };
        assert_eq!(
            alloc::format!("{e}"),
            "no invertible generalized Bouc-Wen model fits the record over 0 V to 1 V: model is not invertible: dp = \
             0.8 µm/V must exceed sup dh/dU = 0.9 µm/V (the largest hysteresis slope over the reachable states), \
             otherwise the displacement does not rise with the voltage and the compensator has no unique solution"
        );
    }
}
