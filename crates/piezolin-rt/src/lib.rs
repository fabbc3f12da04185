//! # piezolin-rt
//!
//! The real-time side of the piezolin daemon: the periodic [`Scheduler`] on absolute
//! `CLOCK_MONOTONIC` deadlines, the per-tick [`Pipeline`] (reference → compensator → safety →
//! DAC code), tick statistics ([`Histogram`]) and the lock-free record ring ([`record`]).
//! [`RtLoop`] puts them together; the bus I/O lives outside (the Python layer), called once
//! per tick between [`RtLoop::tick`] calls.
#![deny(missing_docs)]

pub mod clock;
pub mod pipeline;
pub mod realtime;
pub mod record;
pub mod reference;
pub mod scheduler;
pub mod stats;

pub use clock::{monotonic_ns, Clock, Monotonic};
pub use pipeline::{flags, Mode, Output, Pipeline, Safety};
pub use record::{Finished, Row, Sink};
pub use reference::{LiveInput, LiveState, Reference};
pub use scheduler::{Scheduler, Tick};
pub use stats::Histogram;

/// Where the loop is.
/// See [`RtLoop`] for an example.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// Following the reference.
    Running,
    /// Ramping to 0 V for a safe stop.
    Ramping,
    /// At 0 V after a ramp: nothing more to send.
    Done,
}

/// What to send this tick.
/// See [`RtLoop`] for an example.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TickOut {
    /// The tick's number since start (continuous with skipped ticks): the setpoint frame's
    /// sequence number is its low byte.
    pub index: u64,
    /// DAC code to send (−32767…32767).
    pub code: i16,
    /// The actuator voltage that code commands [V].
    pub u_v: f64,
    /// Where the loop is after this tick.
    pub phase: Phase,
    /// Deadlines skipped just before this tick.
    pub skipped: u64,
    /// How late the loop woke for this tick's deadline [ns].
    pub lateness_ns: u64,
}

/// The daemon's real-time loop: scheduler, reference, pipeline, statistics and record.
/// The caller sends each tick's frame between two [`RtLoop::tick`] calls and passes back the
/// latest reading; every deadline, served or skipped, becomes one record row.
///
/// # Example
/// ```
/// use piezolin_core::Dac;
/// use piezolin_rt::{Clock, Mode, Phase, Pipeline, Reference, RtLoop, Safety, Sink};
///
/// /// A clock that reads 1 µs later each time and wakes exactly on time.
/// struct Fake(u64);
/// impl Clock for Fake {
///     fn now_ns(&mut self) -> u64 {
///         self.0 += 1_000;
///         self.0
///     }
///     fn sleep_until_ns(&mut self, t_ns: u64) {
///         self.0 = self.0.max(t_ns);
///     }
/// }
///
/// // Voltage mode at 1 kHz: a constant 8 V, then a stop ramp at 400 V/s (0.4 V per tick).
/// let safety = Safety { u_min_v: -80.0, u_max_v: 80.0, slew_v_per_s: f64::INFINITY };
/// let pipeline = Pipeline::new(Mode::Voltage, safety, Dac::default(), 1e-3)?;
/// let reference = Reference::Sine { amp: 0.0, freq_hz: 0.0, offset: 8.0, phase_rad: 0.0 };
/// let mut rt = RtLoop::new(Fake(0), 1_000_000, 0, reference, pipeline, 400.0, 1024, Sink::Memory, 0);
/// for k in 0..5 {
///     let out = rt.tick(f64::NAN, -1).unwrap(); // no reading yet
///     assert_eq!((out.index, out.u_v, out.phase), (k, 8.0, Phase::Running));
///     // ... send `out.code` with sequence `out.index as u8` here ...
/// }
/// rt.begin_ramp();
/// let mut ramp = 0;
/// while rt.tick(f64::NAN, -1).is_some() {
///     ramp += 1;
/// }
/// assert_eq!(ramp, 20); // 8 V down to 0 V at 0.4 V per tick
/// let rows = rt.finish(true).rows;
/// assert_eq!(rows.len(), 25);
/// assert_eq!(rows.last().unwrap().u_v, 0.0);
/// # Ok::<(), piezolin_core::ParameterError>(())
/// ```
pub struct RtLoop<C: Clock = Monotonic> {
    clock: C,
    sched: Scheduler,
    period_s: f64,
    reference: Reference,
    /// How far ahead the reference is sampled for the pipeline, in ticks (for samples) and in
    /// seconds (for functions of time); `None` for a live reference or no preview.
    preview: Option<(u64, f64)>,
    pipeline: Pipeline,
    ramp_step_v: f64,
    phase: Phase,
    recorder: record::Recorder,
    writer: Option<record::Writer>,
    pending: Option<Row>,
    /// Lateness of every served tick.
    pub lateness: Histogram,
    ticks: u64,
    last_y_um: f64,
    last_y_tick: i64,
    ended: bool,
}

impl<C: Clock> RtLoop<C> {
    /// A loop whose tick 0 falls `start_delay_ns` from now. `period_ns` is the tick period
    /// [ns], `> 0`; `spin_ns` how long before each deadline the sleep gives way to a busy-wait
    /// [ns] (capped at the period; 0: sleep only). `ramp_v_per_s` is the safe-stop ramp rate
    /// [V/s], `> 0`; `ring` the record ring's capacity in rows (it must absorb the rows of a
    /// writer stall: the daemon uses 2¹⁸), `sink` where the rows go. With the complete
    /// compensator a reference known in advance (all but a live one) reaches the pipeline
    /// [`Pipeline::preview_s`] early (functions of time exactly, samples to the nearest tick),
    /// so the output is on time; the record keeps the on-time reference.
    ///
    /// # Panics
    /// If `period_ns` is 0.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        mut clock: C,
        period_ns: u64,
        spin_ns: u64,
        reference: Reference,
        pipeline: Pipeline,
        ramp_v_per_s: f64,
        ring: usize,
        sink: Sink,
        start_delay_ns: u64,
    ) -> Self {
        let start = clock.now_ns() + start_delay_ns;
        let (recorder, writer) = record::channel(ring, sink);
        let period_s = period_ns as f64 * 1e-9;
        let ahead_s = pipeline.preview_s();
        let preview = (ahead_s > 0.0 && !matches!(reference, Reference::Live(_)))
            .then(|| ((ahead_s / (period_ns as f64 * 1e-9)).round() as u64, ahead_s));
        Self {
            sched: Scheduler::new(period_ns, spin_ns, start),
            clock,
            period_s,
            reference,
            preview,
            pipeline,
            ramp_step_v: ramp_v_per_s * period_s,
            phase: Phase::Running,
            recorder,
            writer: Some(writer),
            pending: None,
            lateness: Histogram::new(),
            ticks: 0,
            last_y_um: f64::NAN,
            last_y_tick: -1,
            ended: false,
        }
    }

    /// Where the loop is.
    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// The pipeline, with its counters and (in compensated mode) the compensator's state.
    pub fn pipeline(&self) -> &Pipeline {
        &self.pipeline
    }

    /// The scheduler, with its count of missed deadlines.
    pub fn scheduler(&self) -> &Scheduler {
        &self.sched
    }

    /// Ticks served (not counting skipped ones).
    pub fn ticks(&self) -> u64 {
        self.ticks
    }

    /// Whether the reference ran out (a file or chirp reference).
    pub fn reference_ended(&self) -> bool {
        self.ended
    }

    /// Rows lost because the record ring was full (0 unless the writer thread fell behind).
    pub fn ring_overflow(&self) -> u64 {
        self.recorder.overflow()
    }

    /// Start the safe stop: from the next tick the voltage ramps to 0 V.
    pub fn begin_ramp(&mut self) {
        if self.phase == Phase::Running {
            self.phase = Phase::Ramping;
        }
    }

    /// Closes the previous tick (its frame has been sent; `y_um` is the latest measurement,
    /// NaN if none, answering the voltage of tick `y_tick`), waits for the next deadline and
    /// computes what to send. Returns `None` once the safe-stop ramp is done.
    pub fn tick(&mut self, y_um: f64, y_tick: i64) -> Option<TickOut> {
        let now = self.clock.now_ns();
        if y_um.is_finite() {
            self.last_y_um = y_um;
            self.last_y_tick = y_tick;
        }
        if let Some(mut row) = self.pending.take() {
            row.send_ns = now;
            row.y_um = self.last_y_um;
            row.y_tick = self.last_y_tick;
            self.recorder.push(row);
        }
        if self.phase == Phase::Done {
            return None;
        }
        let tick = self.sched.wait(&mut self.clock);
        self.lateness.record(tick.lateness_ns());
        for i in tick.index - tick.skipped..tick.index {
            // What should have been sent, beside what the actuator held.
            let deadline = self.sched.deadline_of(i);
            let yr = match self.phase {
                Phase::Running => self.reference.sample(i, i as f64 * self.period_s, deadline).unwrap_or(f64::NAN),
                _ => f64::NAN,
            };
            let u = self.pipeline.u_v();
            self.recorder.push(Row {
                index: i,
                deadline_ns: deadline,
                send_ns: 0,
                yr,
                u_v: u,
                code: self.pipeline.dac().code(u),
                y_um: self.last_y_um,
                y_tick: self.last_y_tick,
                flags: flags::SKIPPED,
            });
        }
        let t_s = tick.index as f64 * self.period_s;
        let (out, yr) = match self.phase {
            Phase::Running => {
                if let Some(r) = self.reference.sample(tick.index, t_s, tick.woke_ns) {
                    // The record keeps the on-time reference; the pipeline gets it previewed
                    // (near the end of a file, the last samples on time).
                    let ahead = match self.preview {
                        None => r,
                        Some((ticks, s)) => {
                            self.reference.sample(tick.index + ticks, t_s + s, tick.woke_ns).unwrap_or(r)
                        }
                    };
                    (self.pipeline.step(ahead), r)
                } else {
                    self.ended = true;
                    self.phase = Phase::Ramping;
                    (self.pipeline.ramp_step(self.ramp_step_v), f64::NAN)
                }
            }
            _ => (self.pipeline.ramp_step(self.ramp_step_v), f64::NAN),
        };
        if self.phase == Phase::Ramping && out.u_v == 0.0 {
            self.phase = Phase::Done;
        }
        self.ticks += 1;
        self.pending = Some(Row {
            index: tick.index,
            deadline_ns: tick.deadline_ns,
            send_ns: 0,
            yr,
            u_v: out.u_v,
            code: out.code,
            y_um: f64::NAN,
            y_tick: -1,
            flags: out.flags,
        });
        Some(TickOut {
            index: tick.index,
            code: out.code,
            u_v: out.u_v,
            phase: self.phase,
            skipped: tick.skipped,
            lateness_ns: tick.lateness_ns(),
        })
    }

    /// Closes the last tick (if its frame was sent, `sent`), waits for the writer to store
    /// every row and says what it stored (the rows themselves for [`Sink::Memory`]).
    pub fn finish(&mut self, sent: bool) -> Finished {
        if let Some(mut row) = self.pending.take() {
            if sent {
                row.send_ns = self.clock.now_ns();
            } else {
                row.flags |= flags::SKIPPED;
            }
            row.y_um = self.last_y_um;
            row.y_tick = self.last_y_tick;
            self.recorder.push(row);
        }
        self.writer.take().map(record::Writer::finish).unwrap_or_default()
    }

    /// Rows stored by the writer so far.
    pub fn recorded(&self) -> u64 {
        self.writer.as_ref().map_or(0, record::Writer::len)
    }

    /// Rows the writer could not store (a write error: disk full, file too large).
    pub fn record_lost(&self) -> u64 {
        self.writer.as_ref().map_or(0, record::Writer::lost)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use piezolin_core::Dac;

    use crate::clock::FakeClock;

    fn rt(stall: Option<(u64, u64)>, reference: Reference) -> RtLoop<FakeClock> {
        let safety = Safety { u_min_v: -80.0, u_max_v: 80.0, slew_v_per_s: f64::INFINITY };
        let pipe = Pipeline::new(Mode::Voltage, safety, Dac::default(), 1e-3).unwrap();
        RtLoop::new(FakeClock { now: 0, read_ns: 100, stall, sleeps: 0 }, 1_000_000, 0, reference, pipe, 400.0, 4096, Sink::Memory, 1_000_000)
    }

    #[test]
    fn injected_stall_gives_flagged_continuous_rows() {
        let mut l = rt(Some((50, 5_500_000)), Reference::Sine { amp: 10.0, freq_hz: 1.0, offset: 0.0, phase_rad: 0.0 });
        let mut outs = vec![];
        for _ in 0..200 {
            outs.push(l.tick(1.0, 0).unwrap());
        }
        let rows = l.finish(true).rows;
        assert_eq!(l.scheduler().missed(), 5);
        assert_eq!(rows.len(), 205);
        assert!(rows.iter().enumerate().all(|(i, r)| r.index == i as u64));
        let skipped: Vec<u64> = rows.iter().filter(|r| r.flags & flags::SKIPPED != 0).map(|r| r.index).collect();
        assert_eq!(skipped, vec![49, 50, 51, 52, 53]);
        // The tick after the stall is computed for its own deadline (no stale burst).
        let after = outs.iter().find(|o| o.skipped > 0).unwrap();
        assert_eq!(after.index, 54);
        assert!((after.u_v - 10.0 * (core::f64::consts::TAU * 0.054).sin()).abs() < 0.01);
    }

    #[test]
    fn ramp_to_zero_then_done() {
        let mut l = rt(None, Reference::Sine { amp: 40.0, freq_hz: 0.0, offset: 40.0, phase_rad: 0.0 });
        for _ in 0..5 {
            l.tick(f64::NAN, -1);
        }
        l.begin_ramp();
        let mut n = 0;
        while let Some(o) = l.tick(f64::NAN, -1) {
            assert!(o.u_v >= 0.0);
            n += 1;
            assert!(n < 1000);
        }
        // 40 V at 400 V/s: 100 ticks of 1 ms (one more for rounding).
        assert!((100..=101).contains(&n), "{n}");
        let rows = l.finish(true).rows;
        assert_eq!(rows.last().unwrap().u_v, 0.0);
        assert!(rows[5..].iter().all(|r| r.flags & flags::RAMP != 0));
    }

    #[test]
    fn complete_compensator_gets_the_reference_ahead_and_the_record_keeps_it_on_time() {
        use piezolin_core::{BoucWenParams, CreepMode, Model, ModelCompensator, ModelParams, PrefilterOptions};
        let params = ModelParams {
            creep: vec![CreepMode { k_um_per_v: 0.05, tau_s: 1.0 }],
            lag_tau_s: Some(4e-3),
            ..ModelParams::hysteresis_only(BoucWenParams::PAPER)
        };
        let model = Model::new(params, 1e3).unwrap();
        let comp = ModelCompensator::new(&model, -80.0, 80.0, PrefilterOptions::default()).unwrap();
        let safety = Safety { u_min_v: -80.0, u_max_v: 80.0, slew_v_per_s: f64::INFINITY };
        let pipe = Pipeline::new(Mode::Full(Box::new(comp.clone())), safety, Dac::default(), 1e-3).unwrap();
        assert_eq!(pipe.preview_s(), comp.delay_s());
        let d = comp.delay_samples() as u64;
        assert!(d >= 1);
        let values: Vec<f64> = (0..400).map(|k| 30.0 * (core::f64::consts::TAU * f64::from(k) / 200.0).sin()).collect();
        let clock = FakeClock { now: 0, read_ns: 100, stall: None, sleeps: 0 };
        let reference = Reference::Samples { values: values.clone(), repeat: false };
        let mut l = RtLoop::new(clock, 1_000_000, 0, reference, pipe, 400.0, 4096, Sink::Memory, 1_000_000);
        let mut causal = comp;
        for k in 0..300 {
            let out = l.tick(f64::NAN, -1).unwrap();
            // What the causal compensator sends for the sample d ticks ahead.
            assert!((out.u_v - causal.step(values[k + d as usize])).abs() < 1e-12);
        }
        let rows = l.finish(true).rows;
        assert!(rows.iter().zip(&values).all(|(r, v)| r.yr == *v));
    }

    #[test]
    fn samples_reference_ends_with_a_ramp() {
        let mut l = rt(None, Reference::Samples { values: vec![8.0; 10], repeat: false });
        let mut n = 0;
        while l.tick(f64::NAN, -1).is_some() {
            n += 1;
        }
        assert!(l.reference_ended());
        assert_eq!(n, 10 + 20); // 8 V at 0.4 V per tick
    }
}
