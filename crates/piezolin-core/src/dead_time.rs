//! A pure delay `y(t) = x(t − Td)` at the model's output, exact for steps of any length.
//!
//! DAC update, amplifier, sensor filters and the bus delay the response by whole and
//! fractional samples. A pure delay commutes with every time-invariant block of the model
//! (rate-independent hysteresis, creep, lag, mode), so it sits at the output, after `G`: the
//! compensator's static state (hysteresis, creep) is never delayed, and the compensator
//! reports the delay (so previewed references cover it) without inverting it.
//!
//! **Exact.** Within each step the last linear block (the mode, else the lag) holds its input,
//! so its output at any instant inside the step is its exact response from its state at the
//! step's start over that part of the step: a second exact discretization for the fraction,
//! not an interpolation between samples. The delay keeps, per step, the step's length, that
//! state, the held input and the output at the step's end, and reads `x(t − Td)` from the
//! step that contains `t − Td`. At a fixed rate the fraction is the same at every step and its
//! discretization is computed once; steps of varying length (the simulated plant) are exact
//! too, at the cost of re-discretizing when the fraction changes. Without a lag or a mode `x`
//! is a staircase held over each step, so only whole samples of the delay show at the samples.

use alloc::vec::Vec;

use crate::linear::{Bending, Lag};
use crate::math;

/// The last linear block before the delay, discretized for the part of a step it is read at.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Last {
    /// No dynamics: the output is held over each step.
    Held,
    /// A first-order lag.
    Lag(Lag),
    /// A bending mode.
    Bending(Bending),
}

/// One step of the last block: its length [s], its state at the start, the input it held and
/// its output at the end.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Segment {
    len_s: f64,
    start: [f64; 2],
    input: f64,
    end: f64,
}

impl Segment {
    fn rest(len_s: f64) -> Self {
        Self { len_s, start: [0.0; 2], input: 0.0, end: 0.0 }
    }
}

/// The delay line: the last steps, enough of them to span the delay.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct DeadTime {
    delay_s: f64,
    ts_s: f64,
    last: Last,
    /// A ring of steps, the newest at `head`.
    ring: Vec<Segment>,
    head: usize,
}

/// The most steps the ring keeps: steps shorter than `Td / MAX_STEPS` lose the oldest
/// history the delay reads (the simulated plant advances by ticks, far longer).
pub(crate) const MAX_STEPS: usize = 1 << 16;

/// Steps the ring needs to span `delay_s` with steps of `ts_s`, and one to spare.
fn needed(delay_s: f64, ts_s: f64) -> usize {
    (math::ceil(delay_s / ts_s).min(MAX_STEPS as f64) as usize + 2).min(MAX_STEPS)
}

impl DeadTime {
    /// A delay of `delay_s` [s] (finite, `> 0`) at rest, for steps of `ts_s` [s], reading `last`
    /// (a copy of the model's last block, or [`Last::Held`]).
    pub(crate) fn new(delay_s: f64, ts_s: f64, last: Last) -> Self {
        let ring = alloc::vec![Segment::rest(ts_s); needed(delay_s, ts_s)];
        Self { delay_s, ts_s, last, ring, head: 0 }
    }

    /// The delay [s].
    pub(crate) fn delay_s(&self) -> f64 {
        self.delay_s
    }

    /// The low-frequency delay at the samples [samples of the current period], what a
    /// preview must cover: its whole samples, and of the fraction `f` what shows at the
    /// samples. Behind a held output none; behind a lag (`a = exp(−ts/τ)`) the delayed lag
    /// samples as `y_k = a·y_{k−1} + b0·x_k + b1·x_{k−1}` with `b1 = a^(1−f) − a`, a delay of
    /// `b1/(1 − a)` (from 0 for a lag much shorter than a sample to `f` for a long one: a lag
    /// of 0.28 samples behind 0.14 samples of delay shows 0.019 of them, and previewing all
    /// 0.14 led by 0.9° at 20 Hz and 1 kHz). Behind a mode (at most a tenth of the rate, slow
    /// within a sample) the whole fraction.
    pub(crate) fn delay_samples(&self) -> f64 {
        let samples = self.delay_s / self.ts_s;
        let whole = math::floor(samples * (1.0 + 1e-9));
        let f = (samples - whole).max(0.0);
        match &self.last {
            Last::Lag(l) if l.tau_s() > 0.0 => {
                let a = math::exp(-self.ts_s / l.tau_s());
                whole + (math::exp(-(1.0 - f) * self.ts_s / l.tau_s()) - a) / (1.0 - a)
            }
            Last::Held | Last::Lag(_) => whole,
            Last::Bending(_) => samples,
        }
    }

    /// Steps of `ts_s` [s] from now on; the ring grows to span the delay with them.
    pub(crate) fn set_period(&mut self, ts_s: f64) {
        self.ts_s = ts_s;
        let extra = needed(self.delay_s, ts_s).saturating_sub(self.ring.len());
        if extra > 0 {
            // Oldest first, then older copies of it in front (beyond what the delay reads).
            self.ring.rotate_left(self.head + 1);
            let oldest = self.ring[0];
            self.ring.splice(0..0, core::iter::repeat_n(oldest, extra));
            self.head = self.ring.len() - 1;
        }
    }

    /// Back to rest.
    pub(crate) fn reset(&mut self) {
        self.ring.fill(Segment::rest(self.ts_s));
    }

    /// At rest with the last block's state `start` and its input and output `x` [µm] held for
    /// long (every step in the ring the same).
    pub(crate) fn settle_at(&mut self, start: [f64; 2], x: f64) {
        self.ring.fill(Segment { len_s: self.ts_s, start, input: x, end: x });
    }

    /// Records a step of the current period (the last block's state at its start, the input it
    /// held, its output at the end) and returns the output `Td` earlier [µm].
    #[inline]
    pub(crate) fn push(&mut self, start: [f64; 2], input: f64, end: f64) -> f64 {
        let n = self.ring.len();
        self.head = if self.head + 1 == n { 0 } else { self.head + 1 };
        self.ring[self.head] = Segment { len_s: self.ts_s, start, input, end };
        let (mut rem, mut i) = (self.delay_s, self.head);
        let mut seg = self.ring[i];
        for _ in 0..n {
            seg = self.ring[i];
            // Within a billionth of a step of its end: its end (whole-sample delays exactly).
            let tol = 1e-9 * seg.len_s;
            if rem <= tol {
                return seg.end;
            }
            if rem < seg.len_s - tol {
                return self.within(&seg, seg.len_s - rem);
            }
            rem -= seg.len_s;
            i = if i == 0 { n - 1 } else { i - 1 };
        }
        // Not reached: the ring spans the delay.
        seg.end
    }

    /// Where [`DeadTime::push`] reads the delayed output when every step is `ts_s` long: the
    /// step that many steps before the newest (0: the newest), and the offset [s] into it
    /// (`None`: its end). The same walk as `push`, so the same answer.
    pub(crate) fn read_point(&self) -> (usize, Option<f64>) {
        let (mut rem, len) = (self.delay_s, self.ts_s);
        let tol = 1e-9 * len;
        for back in 0..self.ring.len() {
            if rem <= tol {
                return (back, None);
            }
            if rem < len - tol {
                return (back, Some(len - rem));
            }
            rem -= len;
        }
        (self.ring.len() - 1, None)
    }

    /// The last block as discretized for the delay (a copy).
    pub(crate) fn last(&self) -> &Last {
        &self.last
    }

    /// The last block's output `offset_s` [s] into `seg` (`0 < offset < len`).
    #[inline]
    fn within(&mut self, seg: &Segment, offset_s: f64) -> f64 {
        match &mut self.last {
            Last::Held => seg.end,
            Last::Lag(l) => {
                // Cannot fail: the offset is finite and > 0. Re-discretizes only when it changed.
                let _ = l.set_period(offset_s);
                l.response(seg.start[0], seg.input)
            }
            Last::Bending(b) => {
                let _ = b.set_period(offset_s);
                b.response(seg.start, seg.input)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use crate::boucwen::BoucWenParams;
    use crate::generalized_boucwen::GeneralizedBoucWenParams;
    use crate::linear::{BendingMode, CreepMode};
    use crate::model::{Model, ModelParams};
    use crate::testutil::sine;
    use alloc::vec::Vec;
    use proptest::prelude::*;

    fn params(lag: Option<f64>, bending: Option<BendingMode>, dead_time_s: f64) -> ModelParams {
        ModelParams {
            creep: alloc::vec![CreepMode { k_um_per_v: 0.03, tau_s: 0.05 }],
            lag_tau_s: lag,
            bending,
            dead_time_s,
            voltage_range_v: (0.0, 150.0),
            ..ModelParams::hysteresis_only(GeneralizedBoucWenParams::FLORES)
        }
    }

    fn run(p: ModelParams, fs: f64, u: &[f64]) -> Vec<f64> {
        let mut m = Model::new(p, fs).unwrap();
        let mut y = alloc::vec![0.0; u.len()];
        m.simulate_into(u, fs, &mut y).unwrap();
        y
    }

    fn drive(fs: f64, n: usize) -> Vec<f64> {
        sine(60.0, 37.0, fs, n).into_iter().map(|u| 70.0 + u).collect()
    }

    const MODE: BendingMode = BendingMode { freq_hz: 700.0, damping: 0.03 };

    #[test]
    fn whole_samples_delay_the_output_exactly() {
        let fs = 10_000.0;
        let u = drive(fs, 3000);
        for (lag, bending) in [(None, None), (Some(1e-3), None), (Some(1e-3), Some(MODE))] {
            let plain = run(params(lag, bending, 0.0), fs, &u);
            let late = run(params(lag, bending, 3.0 / fs), fs, &u);
            assert!(late[..3].iter().all(|&y| y == 0.0));
            for k in 3..u.len() {
                assert_eq!(late[k].to_bits(), plain[k - 3].to_bits(), "{lag:?} {bending:?} {k}");
            }
        }
    }

    #[test]
    fn a_fraction_is_read_inside_the_period_exactly() {
        // 1.3 samples at 2 kHz: the output 0.7 of a period into the step before last, which
        // the same model at 20 kHz, each voltage held for ten of its samples, passes at the end
        // of its sample 10·k − 4 (sample k ends at (k + 1)/fs).
        // (Without creep: its output enters the lag per step, so substeps would change it.)
        let fs = 2000.0;
        let u = drive(fs, 800);
        let fine_u: Vec<f64> = u.iter().flat_map(|&x| [x; 10]).collect();
        for (lag, bending) in [(Some(1e-3), None), (None, Some(MODE)), (None, None)] {
            let p = |dead_time_s| ModelParams { creep: Vec::new(), ..params(lag, bending, dead_time_s) };
            let fine = run(p(0.0), 10.0 * fs, &fine_u);
            let late = run(p(1.3 / fs), fs, &u);
            for k in 2..u.len() {
                // Without dynamics the output is held over each step: only the whole sample shows.
                let want = if lag.is_none() && bending.is_none() { fine[10 * k - 1] } else { fine[10 * k - 4] };
                assert!((late[k] - want).abs() < 1e-9, "{lag:?} {bending:?} {k}: {} vs {want}", late[k]);
            }
        }
    }

    #[test]
    fn errors_name_dead_time_s() {
        for bad in [-1e-3, f64::NAN, f64::INFINITY, 10.0] {
            let e =
                Model::new(ModelParams { dead_time_s: bad, ..ModelParams::hysteresis_only(BoucWenParams::PAPER) }, 1e4)
                    .unwrap_err();
            assert!(alloc::format!("{e}").starts_with("dead_time_s"), "{bad}: {e}");
        }
    }

    proptest! {
        #[test]
        fn exact_for_steps_of_varying_length(dts in proptest::collection::vec(2e-5f64..4e-4, 10..200), td in 0.0f64..8e-4, us in proptest::collection::vec(0.0f64..150.0, 10..200)) {
            // Steps of random lengths (the plant's): the delayed output at each step's end is the
            // undelayed lag's output Td earlier, evaluated in closed form inside its step.
            let tau = 3e-4;
            let p = |dead_time_s| ModelParams { creep: Vec::new(), ..params(Some(tau), None, dead_time_s) };
            let (mut late, mut plain) = (Model::new(p(td), 1e4).unwrap(), Model::new(p(0.0), 1e4).unwrap());
            let mut history: Vec<(f64, f64, f64, f64)> = Vec::new(); // (start, length, lag at start, held input)
            let mut t = 0.0;
            for (&dt, &u) in dts.iter().zip(&us) {
                late.set_period(dt).unwrap();
                plain.set_period(dt).unwrap();
                let y0 = plain.lag().unwrap().output();
                plain.step(u);
                history.push((t, dt, y0, plain.hysteresis().y()));
                t += dt;
                let y = late.step(u);
                let at = t - td;
                let want = match history.iter().rev().find(|h| h.0 < at) {
                    Some(&(start, _, y0, x)) => x + (y0 - x) * libm::exp(-(at - start) / tau),
                    None => 0.0,
                };
                prop_assert!((y - want).abs() <= 1e-9 * want.abs().max(1.0), "{} vs {}", y, want);
            }
        }
    }
}
