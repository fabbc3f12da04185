//! Random actuators drawn from realistic ranges: plants for testing identification and
//! compensation on stacks that no model family describes exactly.
//!
//! Each draw is deterministic per seed (piezolin-core's xorshift64* generator, the draws in a
//! fixed order). The hysteresis is either an asymmetric generalized Bouc-Wen or asymmetric play
//! operators whose rising and falling thresholds are drawn apart at random, off any
//! identification grid; both sit behind a gain that grows with the field.

use piezolin_core::rng::Rng;
use piezolin_core::{
    hysteresis_percent, BendingMode, GeneralizedBoucWenParams, Hysteresis, HysteresisParams, InputMap, Normalization,
    Play, PrandtlIshlinskiiParams,
};

use crate::plant::{PlantParams, RelativeCreep};

/// Which hysteresis a random actuator has.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RandomHysteresis {
    /// The generalized Bouc-Wen model with all six asymmetric terms drawn.
    GeneralizedBoucWen,
    /// Play operators with separate, randomly spaced rising and falling thresholds.
    Plays,
}

/// A generator of random actuators ([`RandomActuator::params`]), drawn from these ranges
/// (uniform unless marked log-uniform):
///
/// | part | range |
/// | --- | --- |
/// | piezo coefficient `dp` | 0.8–2 µm/V (log) |
/// | gain nonlinearity (the [`InputMap`]) | the gain at `±range_v` 3–12 % above the gain at 0 V, one polarity up to half of that more than the other |
/// | hysteresis | loop width 10–20 % of the output's span on a `±range_v` sine; asymmetric (see [`RandomHysteresis`]) |
/// | generalized Bouc-Wen shape | `β1 = B` with `B·range_v` 1–2.5, `β0 = Γ` 0.3–1.2 `B`, `β2 … β6` each within ±0.25 `B` |
/// | plays | 8–16; rising thresholds at random over 2–110 % of `range_v`, falling ones each 0.6–1.4 of its rising one (both sorted); weights 0.4–1 decaying with the threshold |
/// | creep | 0.5–3 % of `dp·U` per decade from ~10 ms to 10⁴ s, modes spaced 0.15–0.5 decades at random, each gain ±30 % about the law |
/// | lag | 0.2–3 ms (log) |
/// | dead time | 0–3 samples of `rate_hz` |
/// | bending mode | 300 Hz to `rate_hz`/10 (log; none if that is below 300 Hz), ζ 0.005–0.08 (log) |
/// | sensor noise | 1–20 nm RMS (log) |
///
/// Everything else is the default plant's (DAC, amplifier, rails, watchdog, sensor offset and
/// resolution); the noise seed is the actuator's. Every actuator is bounded and invertible
/// (its output rises with the voltage) within the rails.
///
/// ```
/// use piezolin_sim::{Plant, PlantParams, RandomActuator};
/// let a = RandomActuator::default().params(7);
/// assert_eq!(a, PlantParams::random(7)); // deterministic per seed
/// assert!(a.input_map.is_some() && a.dead_time_s <= 3e-4);
/// assert!(Plant::new(a).is_ok());
/// ```
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RandomActuator {
    /// The rate the actuator is driven and read at [Hz] (default 10 kHz): the dead time is
    /// 0–3 of its samples and the bending mode below a tenth of it.
    pub rate_hz: f64,
    /// The drive range [V] (default 75 V): the gain nonlinearity and the loop are sized for
    /// `±range_v`, within the default rails (±100 V).
    pub range_v: f64,
    /// The hysteresis (default `None`: drawn, either with even odds).
    pub hysteresis: Option<RandomHysteresis>,
}

impl Default for RandomActuator {
    fn default() -> Self {
        Self { rate_hz: 10_000.0, range_v: 75.0, hysteresis: None }
    }
}

fn uniform(rng: &mut Rng, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * rng.uniform()
}

fn log_uniform(rng: &mut Rng, lo: f64, hi: f64) -> f64 {
    (lo.ln() + (hi.ln() - lo.ln()) * rng.uniform()).exp()
}

impl RandomActuator {
    /// The actuator for `seed`: the same seed gives the same actuator.
    pub fn params(&self, seed: u64) -> PlantParams {
        let mut rng = Rng::new(seed);
        let d = PlantParams::default();
        let r = self.range_v;
        let rails = (-d.amp_limit_v, d.amp_limit_v);
        let growth = uniform(&mut rng, 0.03, 0.12);
        let tilt = uniform(&mut rng, -0.5, 0.5) * growth;
        let map = InputMap { c2_per_v: tilt / (2.0 * r), c3_per_v2: growth / (3.0 * r * r) };
        let kind = self.hysteresis.unwrap_or(if rng.uniform() < 0.5 {
            RandomHysteresis::GeneralizedBoucWen
        } else {
            RandomHysteresis::Plays
        });
        let model = loop {
            let dp = log_uniform(&mut rng, 0.8, 2.0);
            let width = uniform(&mut rng, 0.10, 0.20);
            let shape = match kind {
                RandomHysteresis::GeneralizedBoucWen => generalized_shape(&mut rng, dp, r),
                RandomHysteresis::Plays => plays_shape(&mut rng, dp, r),
            };
            if let Some(model) = scaled(&shape, width, map, r, rails) {
                break model;
            }
        };
        let per_decade = uniform(&mut rng, 0.005, 0.03);
        let creep = creep(&mut rng, per_decade);
        let lag_tau_s = log_uniform(&mut rng, 2e-4, 3e-3);
        let dead_time_s = uniform(&mut rng, 0.0, 3.0) / self.rate_hz;
        let top = self.rate_hz / 10.0;
        let bending = (top > 300.0).then(|| BendingMode {
            freq_hz: log_uniform(&mut rng, 300.0, top),
            damping: log_uniform(&mut rng, 0.005, 0.08),
        });
        let noise_um = log_uniform(&mut rng, 1e-3, 20e-3);
        PlantParams { model, input_map: Some(map), creep, lag_tau_s, bending, dead_time_s, noise_um, seed, ..d }
    }
}

impl PlantParams {
    /// A random actuator of the default [`RandomActuator`] (10 kHz, ±75 V) for `seed`.
    pub fn random(seed: u64) -> Self {
        RandomActuator::default().params(seed)
    }
}

/// A hysteresis shape whose loop scales with one number: `α` or the play weights.
enum Shape {
    Generalized(GeneralizedBoucWenParams),
    Plays(PrandtlIshlinskiiParams),
}

impl Shape {
    /// The hysteresis with its loop scaled by `c`.
    fn at(&self, c: f64) -> HysteresisParams {
        match self {
            Self::Generalized(p) => GeneralizedBoucWenParams { alpha: c * p.alpha, ..*p }.into(),
            Self::Plays(p) => PrandtlIshlinskiiParams {
                plays: p.plays.iter().map(|q| Play { weight_um_per_v: c * q.weight_um_per_v, ..*q }).collect(),
                ..p.clone()
            }
            .into(),
        }
    }
}

fn generalized_shape(rng: &mut Rng, dp: f64, r: f64) -> Shape {
    let b = uniform(rng, 1.0, 2.5) / r;
    let gamma = uniform(rng, 0.3, 1.2) * b;
    let mut beta = [gamma, b, 0.0, 0.0, 0.0, 0.0, 0.0];
    for x in &mut beta[2..] {
        *x = uniform(rng, -0.25, 0.25) * b;
    }
    Shape::Generalized(GeneralizedBoucWenParams { dp, alpha: dp, beta })
}

fn plays_shape(rng: &mut Rng, dp: f64, r: f64) -> Shape {
    let n = 8 + (rng.uniform() * 9.0) as usize;
    let mut up: Vec<f64> = (0..n).map(|_| uniform(rng, 0.02, 1.1) * r).collect();
    up.sort_by(f64::total_cmp);
    let mut down: Vec<f64> = up.iter().map(|&x| x * uniform(rng, 0.6, 1.4)).collect();
    down.sort_by(f64::total_cmp);
    let plays = up
        .iter()
        .zip(&down)
        .map(|(&r_up_v, &r_down_v)| {
            let weight_um_per_v = dp * uniform(rng, 0.4, 1.0) * (-(r_up_v + r_down_v) / (1.2 * r)).exp();
            Play { r_up_v, r_down_v, weight_um_per_v }
        })
        .collect();
    Shape::Plays(PrandtlIshlinskiiParams { p0_um_per_v: dp, plays })
}

/// The loop's width in % of the output's span on a `±r` sine (the second of two periods).
fn width_percent(p: &HysteresisParams, map: InputMap, rails: (f64, f64), r: f64) -> Option<f64> {
    let mut h = Hysteresis::new(p, Some(map), rails).ok()?;
    let u: Vec<f64> = (0..2000).map(|k| r * (std::f64::consts::TAU * f64::from(k) / 1000.0).sin()).collect();
    let y: Vec<f64> = u.iter().map(|&x| h.step(x)).collect();
    hysteresis_percent(&u[1000..], &y[1000..], Normalization::Span).ok()
}

/// The shape scaled so that its loop is `width` of the span (bisection: the width grows with
/// the scale), if it stays bounded and invertible within the rails.
fn scaled(shape: &Shape, width: f64, map: InputMap, r: f64, rails: (f64, f64)) -> Option<HysteresisParams> {
    let (mut lo, mut hi) = (0.0, 1.0);
    while width_percent(&shape.at(hi), map, rails, r)? < 100.0 * width {
        (lo, hi) = (hi, 2.0 * hi);
        if hi > 64.0 {
            return None;
        }
    }
    for _ in 0..40 {
        let mid = 0.5 * (lo + hi);
        if width_percent(&shape.at(mid), map, rails, r)? < 100.0 * width {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    let p = shape.at(0.5 * (lo + hi));
    let h = Hysteresis::new(&p, Some(map), rails).ok()?;
    h.min_slope(rails.0, rails.1).is_ok().then_some(p)
}

/// Creep of `per_decade` of `dp·U` per decade from ~10 ms to 10⁴ s, modes at random spacing.
fn creep(rng: &mut Rng, per_decade: f64) -> Vec<RelativeCreep> {
    let mut modes = Vec::new();
    let mut lg = -2.0 + uniform(rng, -0.1, 0.1);
    while lg < 4.0 {
        let step = uniform(rng, 0.15, 0.5);
        let gain = per_decade * step * uniform(rng, 0.7, 1.3);
        modes.push(RelativeCreep { gain, tau_s: 10f64.powf(lg) });
        lg += step;
    }
    modes
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plant::Plant;

    #[test]
    fn random_actuators_are_deterministic_and_within_their_ranges() {
        let gen = RandomActuator::default();
        let mut kinds = [0, 0];
        for seed in 0..24 {
            let p = gen.params(seed);
            assert_eq!(p, gen.params(seed), "seed {seed}");
            let map = p.input_map.unwrap();
            let (up, down) = (map.slope(75.0) - 1.0, map.slope(-75.0) - 1.0);
            assert!((0.03..=0.12).contains(&(0.5 * (up + down))) && (up - down).abs() <= 0.5 * (up + down) + 1e-12);
            let width = width_percent(&p.model, map, (-100.0, 100.0), 75.0).unwrap();
            assert!((9.99..=20.01).contains(&width), "seed {seed}: {width} %");
            let h = Hysteresis::new(&p.model, Some(map), (-100.0, 100.0)).unwrap();
            assert!(h.min_slope(-100.0, 100.0).unwrap() > 0.0);
            let decades = (p.creep.last().unwrap().tau_s / p.creep[0].tau_s).log10();
            let per_decade = p.creep.iter().map(|m| m.gain).sum::<f64>() / decades;
            assert!((0.004..=0.036).contains(&per_decade), "seed {seed}: {per_decade}");
            assert!(p.creep[0].tau_s < 0.013 && p.creep.last().unwrap().tau_s > 3000.0);
            assert!((2e-4..=3e-3).contains(&p.lag_tau_s) && (0.0..=3e-4).contains(&p.dead_time_s));
            let b = p.bending.unwrap();
            assert!((300.0..=1000.0).contains(&b.freq_hz) && (0.005..=0.08).contains(&b.damping));
            assert!((1e-3..=20e-3).contains(&p.noise_um));
            match &p.model {
                HysteresisParams::GeneralizedBoucWen(_) => kinds[0] += 1,
                HysteresisParams::PrandtlIshlinskii(q) => {
                    kinds[1] += 1;
                    assert!(q.plays.iter().all(|play| play.r_up_v != play.r_down_v));
                }
                HysteresisParams::BoucWen(_) => panic!("seed {seed}: a symmetric loop"),
            }
            assert!(Plant::new(p).is_ok());
        }
        assert!(kinds[0] > 3 && kinds[1] > 3, "{kinds:?}");
        assert_ne!(gen.params(1), gen.params(2));
        // No bending mode when a tenth of the rate is below 300 Hz.
        assert!(RandomActuator { rate_hz: 1000.0, ..gen }.params(3).bending.is_none());
    }
}
