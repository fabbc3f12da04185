//! Reference signals, evaluated per tick without allocation.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use core::f64::consts::TAU;

/// A mailbox from the live-control thread to the real-time loop: lock-free, one writer.
/// # Example
/// ```
/// use std::sync::Arc;
/// use piezolin_rt::{LiveInput, LiveState, Reference};
///
/// let input = Arc::new(LiveInput::default());
/// let mut r = Reference::Live(LiveState::new(input.clone(), 0.0));
/// input.command(10.0, 1.0, 1_000); // to 10 over 1 s, from the next tick
/// assert_eq!(input.last_ns(), 1_000);
/// assert_eq!(r.sample(0, 0.0, 1_000), Some(0.0));
/// assert!((r.sample(1, 0.0, 500_001_000).unwrap() - 5.0).abs() < 1e-9); // half-way
/// assert_eq!(r.sample(2, 0.0, 2_000_000_000), Some(10.0));
/// ```
#[derive(Debug, Default)]
pub struct LiveInput {
    target_bits: AtomicU64,
    ramp_bits: AtomicU64,
    generation: AtomicU64,
    /// Last command of any kind [ns, `CLOCK_MONOTONIC`] (a liveness signal).
    last_ns: AtomicU64,
}

impl LiveInput {
    /// Move to `target` over `ramp_s` seconds, starting at the next tick.
    pub fn command(&self, target: f64, ramp_s: f64, now_ns: u64) {
        self.target_bits.store(target.to_bits(), Ordering::Relaxed);
        self.ramp_bits.store(ramp_s.max(0.0).to_bits(), Ordering::Relaxed);
        self.generation.fetch_add(1, Ordering::Release);
        self.touch(now_ns);
    }

    /// Marks the source alive without moving.
    pub fn touch(&self, now_ns: u64) {
        self.last_ns.store(now_ns, Ordering::Release);
    }

    /// When the last command or touch arrived [ns, `CLOCK_MONOTONIC`] (0: never).
    pub fn last_ns(&self) -> u64 {
        self.last_ns.load(Ordering::Acquire)
    }
}

/// A reference signal (displacement [µm] or, in voltage mode, voltage [V]).
/// # Example
/// ```
/// use piezolin_rt::Reference;
///
/// let mut tri = Reference::Triangle { amp: 2.0, freq_hz: 1.0, offset: 0.0 };
/// assert!((tri.sample(0, 0.25, 0).unwrap() - 2.0).abs() < 1e-12); // the peak, a quarter period in
/// let mut file = Reference::Samples { values: vec![1.0, 2.0], repeat: false };
/// assert_eq!(file.sample(1, 0.0, 0), Some(2.0));
/// assert_eq!(file.sample(2, 0.0, 0), None); // ended: the loop ramps to 0 V
/// ```
#[derive(Debug, Clone)]
pub enum Reference {
    /// `offset + amp·sin(2π·f·t + phase)`.
    Sine {
        /// Amplitude [µm, or V].
        amp: f64,
        /// Frequency [Hz] (0: the constant `offset + amp·sin(phase)`).
        freq_hz: f64,
        /// Centre value [µm, or V].
        offset: f64,
        /// Phase at `t = 0` [rad].
        phase_rad: f64,
    },
    /// Symmetric triangle starting at `offset` rising, peaks `offset ± amp`.
    Triangle {
        /// Amplitude [µm, or V].
        amp: f64,
        /// Frequency [Hz].
        freq_hz: f64,
        /// Centre value [µm, or V].
        offset: f64,
    },
    /// Sum of sines `(amp, freq_hz, phase_rad)` plus `offset`.
    Multisine {
        /// The tones: amplitude [µm, or V], frequency [Hz], phase at `t = 0` [rad].
        tones: Vec<(f64, f64, f64)>,
        /// Centre value [µm, or V].
        offset: f64,
    },
    /// Linear chirp from `f0_hz` to `f1_hz` over `duration_s`, then it ends.
    Chirp {
        /// Amplitude [µm, or V].
        amp: f64,
        /// Start frequency [Hz].
        f0_hz: f64,
        /// End frequency [Hz].
        f1_hz: f64,
        /// Length [s]; the reference ends after it.
        duration_s: f64,
        /// Centre value [µm, or V].
        offset: f64,
    },
    /// One sample per tick; after the last it ends, or starts over with `repeat`.
    Samples {
        /// The samples [µm, or V], one per tick; a non-finite one holds the last voltage.
        values: Vec<f64>,
        /// Start over after the last sample instead of ending.
        repeat: bool,
    },
    /// Commands from the live-control socket, ramped linearly.
    Live(LiveState),
}

/// The real-time side of a live reference.
/// See [`LiveInput`] for an example.
#[derive(Debug, Clone)]
pub struct LiveState {
    /// The mailbox the live-control thread writes to.
    pub input: Arc<LiveInput>,
    seen: u64,
    from: f64,
    to: f64,
    start_ns: u64,
    ramp_ns: u64,
}

impl LiveState {
    /// Reads `input`, holding `initial` [µm, or V] until the first command.
    pub fn new(input: Arc<LiveInput>, initial: f64) -> Self {
        Self { input, seen: 0, from: initial, to: initial, start_ns: 0, ramp_ns: 0 }
    }

    fn value(&mut self, now_ns: u64) -> f64 {
        let g = self.input.generation.load(Ordering::Acquire);
        if g != self.seen {
            self.seen = g;
            self.from = self.value_at(now_ns);
            self.to = f64::from_bits(self.input.target_bits.load(Ordering::Relaxed));
            self.ramp_ns = (f64::from_bits(self.input.ramp_bits.load(Ordering::Relaxed)) * 1e9) as u64;
            self.start_ns = now_ns;
        }
        self.value_at(now_ns)
    }

    fn value_at(&self, now_ns: u64) -> f64 {
        let dt = now_ns.saturating_sub(self.start_ns);
        if self.ramp_ns == 0 || dt >= self.ramp_ns {
            self.to
        } else {
            self.from + (self.to - self.from) * dt as f64 / self.ramp_ns as f64
        }
    }
}

impl Reference {
    /// The sample for tick `index` at `t_s` since start (`now_ns` for live sources); `None`
    /// when the reference has ended.
    #[inline]
    pub fn sample(&mut self, index: u64, t_s: f64, now_ns: u64) -> Option<f64> {
        Some(match self {
            Self::Sine { amp, freq_hz, offset, phase_rad } => {
                *offset + *amp * (TAU * *freq_hz * t_s + *phase_rad).sin()
            }
            Self::Triangle { amp, freq_hz, offset } => {
                let x = (*freq_hz * t_s + 0.25).rem_euclid(1.0); // phase so it starts at 0 rising
                *offset + *amp * (1.0 - 4.0 * (x - 0.5).abs())
            }
            Self::Multisine { tones, offset } => {
                *offset + tones.iter().map(|(a, f, p)| a * (TAU * f * t_s + p).sin()).sum::<f64>()
            }
            Self::Chirp { amp, f0_hz, f1_hz, duration_s, offset } => {
                if t_s > *duration_s {
                    return None;
                }
                let k = (*f1_hz - *f0_hz) / *duration_s;
                *offset + *amp * (TAU * (*f0_hz * t_s + 0.5 * k * t_s * t_s)).sin()
            }
            Self::Samples { values, repeat } => {
                let n = values.len() as u64;
                if n == 0 || (!*repeat && index >= n) {
                    return None;
                }
                values[(index % n) as usize]
            }
            Self::Live(s) => s.value(now_ns),
        })
    }

    /// The reference `ahead_ticks` (fractional, `≥ 0`) after tick `index` at `t_s`, for a
    /// compensator that needs it early: a function of time at `t_s + ahead_ticks·period_s`,
    /// samples interpolated linearly between the two ticks around it, the last sample held
    /// past the end of a file that does not repeat, as the batch call
    /// (`ModelCompensator::compensate_preview_into`) does; where the later sample is not
    /// finite, the earlier one. `None` when tick `index` itself is past the end. A live
    /// reference has no future: its value at `now_ns`.
    #[inline]
    pub fn sample_ahead(&mut self, index: u64, t_s: f64, ahead_ticks: f64, period_s: f64, now_ns: u64) -> Option<f64> {
        match self {
            Self::Samples { values, repeat } => {
                let n = values.len() as u64;
                if n == 0 || (!*repeat && index >= n) {
                    return None;
                }
                let at = |k: u64| values[(if *repeat { k % n } else { k.min(n - 1) }) as usize];
                let whole = ahead_ticks.floor();
                let k = index.saturating_add(whole as u64);
                let (a, b, frac) = (at(k), at(k.saturating_add(1)), ahead_ticks - whole);
                Some(if frac > 0.0 && b.is_finite() { a + frac * (b - a) } else { a })
            }
            // A function of time; a live reference reads `now_ns` and has no future.
            _ => self.sample(index, t_s + ahead_ticks * period_s, now_ns),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shapes() {
        let mut tri = Reference::Triangle { amp: 2.0, freq_hz: 1.0, offset: 0.0 };
        let v: Vec<f64> = [0.0, 0.25, 0.5, 0.75, 1.0].iter().map(|&t| tri.sample(0, t, 0).unwrap()).collect();
        for (a, b) in v.iter().zip([0.0, 2.0, 0.0, -2.0, 0.0]) {
            assert!((a - b).abs() < 1e-12, "{v:?}");
        }
        let mut s = Reference::Samples { values: vec![1.0, 2.0], repeat: false };
        assert_eq!(s.sample(1, 0.0, 0), Some(2.0));
        assert_eq!(s.sample(2, 0.0, 0), None);
        let mut c = Reference::Chirp { amp: 1.0, f0_hz: 1.0, f1_hz: 2.0, duration_s: 1.0, offset: 0.0 };
        assert!(c.sample(0, 0.5, 0).is_some() && c.sample(0, 1.5, 0).is_none());
    }

    fn close(a: Option<f64>, b: f64) -> bool {
        a.is_some_and(|a| (a - b).abs() < 1e-12)
    }

    #[test]
    fn sample_ahead_interpolates_samples_and_shifts_functions_of_time() {
        // A 1.25-tick preview: between the samples 1 and 2 ticks on. (The daemon rounded it to
        // whole ticks: at 1 kHz the lead of a 1 ms lag, 0.018 ticks, became none, and the
        // output came 18 µs late, 0.13° at 20 Hz.)
        let mut s = Reference::Samples { values: vec![0.0, 4.0, 8.0, 20.0, f64::NAN, 1.0], repeat: false };
        assert!(close(s.sample_ahead(0, 0.0, 1.25, 1e-3, 0), 5.0));
        assert!(close(s.sample_ahead(1, 0.0, 1.25, 1e-3, 0), 11.0));
        assert!(close(s.sample_ahead(1, 0.0, 1.0, 1e-3, 0), 8.0));
        assert!(close(s.sample_ahead(2, 0.0, 1.25, 1e-3, 0), 20.0), "the later sample not finite: the earlier");
        assert!(s.sample_ahead(4, 0.0, 0.5, 1e-3, 0).is_some_and(f64::is_nan), "the earlier not finite: held");
        assert!(close(s.sample_ahead(4, 0.0, 1.25, 1e-3, 0), 1.0), "the last sample held past the end");
        assert!(close(s.sample_ahead(5, 0.0, 3.5, 1e-3, 0), 1.0));
        assert!(close(s.sample_ahead(5, 0.0, f64::INFINITY, 1e-3, 0), 1.0), "no overflow");
        assert_eq!(s.sample_ahead(6, 0.0, 1.25, 1e-3, 0), None, "the file ended");
        let mut looped = Reference::Samples { values: vec![0.0, 4.0, 8.0], repeat: true };
        assert!(close(looped.sample_ahead(1, 0.0, 1.5, 1e-3, 0), 4.0), "8 then 0 again");
        assert!(close(looped.sample_ahead(2, 0.0, 2.0, 1e-3, 0), 4.0), "a whole-tick preview wraps");
        let mut sine = Reference::Sine { amp: 1.0, freq_hz: 50.0, offset: 0.0, phase_rad: 0.0 };
        assert!(close(sine.sample_ahead(3, 0.003, 2.0, 1e-3, 0), (TAU * 50.0 * 0.005).sin()));
    }

    #[test]
    fn sine_has_its_amplitude_frequency_offset_and_phase() {
        let mut s = Reference::Sine { amp: 3.0, freq_hz: 2.0, offset: 1.0, phase_rad: core::f64::consts::FRAC_PI_2 };
        // cos-shaped from the quarter-period phase: peak at t = 0, trough half a period (0.25 s) on.
        for (t, want) in [(0.0, 4.0), (0.125, 1.0), (0.25, -2.0), (0.375, 1.0), (0.5, 4.0)] {
            assert!(close(s.sample(0, t, 0), want), "t = {t}: {:?}", s.sample(0, t, 0));
        }
        let mut constant =
            Reference::Sine { amp: 2.0, freq_hz: 0.0, offset: 1.0, phase_rad: -core::f64::consts::FRAC_PI_2 };
        assert!(close(constant.sample(0, 7.3, 0), -1.0), "0 Hz: offset + amp·sin(phase)");
    }

    #[test]
    fn multisine_sums_its_tones_around_the_offset() {
        let tones = vec![(2.0, 1.0, 0.0), (0.5, 10.0, core::f64::consts::FRAC_PI_2)];
        let mut m = Reference::Multisine { tones, offset: -1.0 };
        for t in [0.0, 0.01, 0.025, 0.3, 1.77] {
            let want = -1.0 + 2.0 * (TAU * t).sin() + 0.5 * (TAU * 10.0 * t + core::f64::consts::FRAC_PI_2).sin();
            assert!(close(m.sample(0, t, 0), want), "t = {t}");
        }
        assert!(close(m.sample(0, 0.0, 0), -0.5)); // the second tone starts at its peak
        let mut silent = Reference::Multisine { tones: vec![], offset: 2.5 };
        assert!(close(silent.sample(0, 0.4, 0), 2.5));
    }

    #[test]
    fn repeated_samples_start_over_and_never_end() {
        let mut s = Reference::Samples { values: vec![1.0, 2.0, 3.0], repeat: true };
        let v: Vec<Option<f64>> = (0..7).map(|i| s.sample(i, 0.0, 0)).collect();
        assert_eq!(v, [1.0, 2.0, 3.0, 1.0, 2.0, 3.0, 1.0].map(Some));
        assert_eq!(s.sample(3_000_000_001, 0.0, 0), Some(2.0), "index 3e9 + 1 is sample 1 of 3");
        let mut empty = Reference::Samples { values: vec![], repeat: true };
        assert_eq!(empty.sample(0, 0.0, 0), None, "nothing to repeat: ended");
    }

    #[test]
    fn live_ramps_to_commands() {
        let input = Arc::new(LiveInput::default());
        let mut r = Reference::Live(LiveState::new(input.clone(), 0.0));
        assert_eq!(r.sample(0, 0.0, 1_000), Some(0.0));
        input.command(10.0, 1.0, 1_000);
        assert_eq!(r.sample(1, 0.0, 1_000), Some(0.0));
        assert!((r.sample(2, 0.0, 500_001_000).unwrap() - 5.0).abs() < 1e-9);
        assert_eq!(r.sample(3, 0.0, 2_000_000_000), Some(10.0));
    }
}
