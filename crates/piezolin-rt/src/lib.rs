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
pub use record::{Finished, Reading, Row, Sink};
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

/// The most axes one loop drives.
pub const MAX_AXES: usize = 4;

/// What to send this tick.
/// See [`RtLoop`] for an example.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TickOut {
    /// The tick's number since start (continuous with skipped ticks): the setpoint frame's
    /// sequence number is its low byte.
    pub index: u64,
    /// DAC code to send (−32767…32767), of the first axis.
    pub code: i16,
    /// The actuator voltage that code commands [V], of the first axis.
    pub u_v: f64,
    /// Each axis's DAC code, in the axes' order (the first [`TickOut::axes`] hold values).
    pub codes: [i16; MAX_AXES],
    /// Each axis's voltage [V], in the axes' order.
    pub u_vs: [f64; MAX_AXES],
    /// How many axes the loop drives.
    pub axes: usize,
    /// Where the loop is after this tick.
    pub phase: Phase,
    /// Deadlines skipped just before this tick.
    pub skipped: u64,
    /// How late the loop woke for this tick's deadline [ns].
    pub lateness_ns: u64,
}

/// One axis as the loop is given it: what it follows, how that becomes a voltage, how fast a
/// stop ramps it down and where its sensor reads at rest.
#[derive(Debug, Clone)]
pub struct AxisSpec {
    /// The axis's reference.
    pub reference: Reference,
    /// The axis's pipeline (mode, limits, DAC).
    pub pipeline: Pipeline,
    /// The safe-stop ramp rate [V/s], `> 0`.
    pub ramp_v_per_s: f64,
    /// The sensor's reading with the actuator at rest [µm, finite], taken off every reading.
    pub sensor_offset_um: f64,
}

/// One axis of a running loop: its reference, pipeline, latest reading and open row.
struct Axis {
    reference: Reference,
    /// How far ahead the reference is sampled for the pipeline [ticks, fractional]; `None`
    /// for a live reference or no preview.
    preview: Option<f64>,
    pipeline: Pipeline,
    ramp_v_per_s: f64,
    ramp_step_v: f64,
    /// The latest reading taken in: every row closed from now on carries it.
    last: Reading,
    sensor_offset_um: f64,
    /// The last tick's reference sample (NaN on the ramp).
    last_reference: f64,
    /// The row of the tick last served, closed at the next call.
    pending: Row,
}

impl Axis {
    /// Keeps `reading` as the latest if it holds a value (relative to rest, its flags reduced
    /// to the reading's).
    fn take_reading(&mut self, reading: Reading) {
        if reading.y_um.is_finite() {
            self.last = Reading {
                y_um: reading.y_um - self.sensor_offset_um,
                flags: reading.flags & record::reading_flags::MASK,
                ..reading
            };
        }
    }

    /// `row` closed with the latest reading.
    fn close(&self, mut row: Row) -> Row {
        row.y_um = self.last.y_um;
        row.y_tick = self.last.tick;
        row.flags |= self.last.flags;
        row
    }
}

/// The daemon's real-time loop: scheduler, the axes' references and pipelines, statistics and
/// record. The caller sends each tick's frame between two [`RtLoop::tick`] calls and passes
/// back the latest reading; every deadline, served or skipped, becomes one record row per axis.
///
/// Several axes ([`RtLoop::with_axes`], up to [`MAX_AXES`]) share the one deadline grid: every
/// tick computes all of them, the rows of a tick are stored together (axis by axis, so the
/// rows file holds `axes` rows per tick), and they have one phase: a stop ramps every axis to
/// 0 V, and the loop is done when all are there. The reference of every axis begins at the
/// same tick (the longest of their previews, [`RtLoop::lead_ticks`]); one that ends stops all.
///
/// At slow rates the caller keeps control between ticks with [`RtLoop::wait`]: it sleeps at
/// most a given slice and says whether the next tick is due, so stop requests and bus checks
/// run every slice whatever the period. The safe-stop ramp ticks at least every
/// [`RtLoop::SLICE_NS`]: at a slower rate it starts at once (not at the next
/// deadline) and steps 10 ms apart, so it keeps its rate in V/s instead of jumping to 0 V.
///
/// # Example
/// ```
/// use piezolin_core::Dac;
/// use piezolin_rt::{Clock, Mode, Phase, Pipeline, Reading, Reference, RtLoop, Safety, Sink};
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
///     let out = rt.tick(Reading::NONE).unwrap(); // no reading yet
///     assert_eq!((out.index, out.u_v, out.phase), (k, 8.0, Phase::Running));
///     // ... send `out.code` with sequence `out.index as u8` here ...
/// }
/// rt.begin_ramp();
/// let mut ramp = 0;
/// while rt.tick(Reading::NONE).is_some() {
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
    axes: Vec<Axis>,
    /// Ticks every reference's start value is held before the references begin: the longest
    /// preview, rounded up (0 without one), so that each pipeline sees the start coming.
    lead: u64,
    phase: Phase,
    recorder: record::Recorder,
    writer: Option<record::Writer>,
    /// Whether the axes hold the open rows of a tick served.
    pending: bool,
    /// Lateness of every served tick.
    pub lateness: Histogram,
    /// The caller's time per tick: from a tick's return to the next call into the loop
    /// ([`RtLoop::tick`] or [`RtLoop::wait`]), i.e. sending the frame, draining the bus and
    /// the checks around them. What a tick costs outside the loop, measured on every tick.
    pub caller: Histogram,
    /// When the last tick returned [ns]; 0: the caller's time is being measured no more.
    returned_ns: u64,
    ticks: u64,
    ended: bool,
    /// Ticks still to serve at 0 V once the ramp is done ([`RtLoop::rest`]).
    rest_ticks: u64,
    /// The inverse of the axes' coupling matrix ([`RtLoop::with_decoupling`]), zero beyond the
    /// axes; `None`: the references go to the pipelines as they are.
    decouple: Option<[[f64; MAX_AXES]; MAX_AXES]>,
}

/// No reference on any axis: the on-time references and what the pipelines get.
const NO_REFERENCES: ([f64; MAX_AXES], [f64; MAX_AXES], bool) = ([f64::NAN; MAX_AXES], [f64::NAN; MAX_AXES], false);

impl<C: Clock> RtLoop<C> {
    /// The slice [ns], 10 ms: the longest the caller should wait without checking its stops
    /// (the daemon passes it to [`RtLoop::wait`]), and the longest period of the safe-stop
    /// ramp's ticks.
    pub const SLICE_NS: u64 = 10_000_000;

    /// A loop of one axis whose tick 0 falls `start_delay_ns` from now. `period_ns` is the
    /// tick period [ns], `> 0`; `spin_ns` how long before each deadline the sleep gives way to
    /// a busy-wait [ns] (capped at the period; 0: sleep only). `ramp_v_per_s` is the safe-stop
    /// ramp rate [V/s], `> 0`; `ring` the record ring's capacity in rows (it must absorb the
    /// rows of a writer stall: the daemon uses 2¹⁸), `sink` where the rows go. With the complete
    /// compensator a reference known in advance (all but a live one) reaches the pipeline
    /// [`Pipeline::preview_s`] early (functions of time exactly, samples interpolated linearly
    /// between the two ticks around it), so the output is on time; the record keeps the
    /// on-time reference. Such a reference begins that many ticks into the run, rounded up
    /// ([`RtLoop::lead_ticks`]), its start value held until then: otherwise the first tick
    /// would get the reference from that far on, and a sine started at phase 0 would begin
    /// with a jump (a kick a lightly damped mode rings on, or one faster than the amplifier
    /// slews).
    ///
    /// # Panics
    /// If `period_ns` is 0.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        clock: C,
        period_ns: u64,
        spin_ns: u64,
        reference: Reference,
        pipeline: Pipeline,
        ramp_v_per_s: f64,
        ring: usize,
        sink: Sink,
        start_delay_ns: u64,
    ) -> Self {
        let axis = AxisSpec { reference, pipeline, ramp_v_per_s, sensor_offset_um: 0.0 };
        Self::with_axes(clock, period_ns, spin_ns, vec![axis], ring, sink, start_delay_ns)
    }

    /// A loop of `axes` (1 to [`MAX_AXES`]) on one deadline grid, as [`RtLoop::new`] says
    /// (`ring` counts rows of every axis: `axes` per tick).
    ///
    /// # Panics
    /// If `period_ns` is 0, `axes` is empty or longer than [`MAX_AXES`], or an axis's sensor
    /// offset is not finite.
    pub fn with_axes(
        mut clock: C,
        period_ns: u64,
        spin_ns: u64,
        axes: Vec<AxisSpec>,
        ring: usize,
        sink: Sink,
        start_delay_ns: u64,
    ) -> Self {
        assert!((1..=MAX_AXES).contains(&axes.len()), "1 to {MAX_AXES} axes, got {}", axes.len());
        let start = clock.now_ns() + start_delay_ns;
        let (recorder, writer) = record::channel(ring, sink);
        let period_s = period_ns as f64 * 1e-9;
        let mut lead = 0;
        let axes = axes
            .into_iter()
            .map(|a| {
                assert!(a.sensor_offset_um.is_finite(), "sensor offset must be finite, got {}", a.sensor_offset_um);
                let ahead_s = a.pipeline.preview_s();
                let preview = (ahead_s > 0.0 && !matches!(a.reference, Reference::Live(_))).then(|| ahead_s / period_s);
                if preview.is_some() {
                    lead = lead.max(piezolin_core::lead_samples(ahead_s, period_s) as u64);
                }
                Axis {
                    reference: a.reference,
                    preview,
                    pipeline: a.pipeline,
                    ramp_v_per_s: a.ramp_v_per_s,
                    ramp_step_v: a.ramp_v_per_s * period_s,
                    last: Reading::NONE,
                    sensor_offset_um: a.sensor_offset_um,
                    last_reference: f64::NAN,
                    pending: Row::default(),
                }
            })
            .collect();
        Self {
            sched: Scheduler::new(period_ns, spin_ns, start),
            clock,
            period_s,
            axes,
            lead,
            phase: Phase::Running,
            recorder,
            writer: Some(writer),
            pending: false,
            lateness: Histogram::new(),
            caller: Histogram::new(),
            returned_ns: 0,
            ticks: 0,
            ended: false,
            rest_ticks: 0,
            decouple: None,
        }
    }

    /// The axes' references are decoupled before their pipelines: each pipeline gets
    /// `z = K⁻¹·r` of every axis's (previewed) reference `r`, so that sensor `i`, which reads
    /// `Σ_j K[i][j]·z_j`, reads `r_i`. `inverse` is `K⁻¹` (its first [`RtLoop::axes`] rows and
    /// columns; the rest is ignored). The record keeps `r`. A reference that is not finite on
    /// one axis reaches every axis through the inverse (each holds its voltage, `FAULT`).
    ///
    /// # Panics
    /// If an entry of the axes' part of `inverse` is not finite.
    #[must_use]
    pub fn with_decoupling(mut self, inverse: [[f64; MAX_AXES]; MAX_AXES]) -> Self {
        let n = self.axes.len();
        let mut m = [[0.0; MAX_AXES]; MAX_AXES];
        for (i, row) in inverse.iter().take(n).enumerate() {
            for (j, &x) in row.iter().take(n).enumerate() {
                assert!(x.is_finite(), "decoupling [{i}][{j}] must be finite, got {x}");
                m[i][j] = x;
            }
        }
        self.decouple = Some(m);
        self
    }

    /// Where the loop is.
    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// How many axes the loop drives.
    pub fn axes(&self) -> usize {
        self.axes.len()
    }

    /// The first axis's pipeline, with its counters and (in compensated mode) the
    /// compensator's state.
    pub fn pipeline(&self) -> &Pipeline {
        &self.axes[0].pipeline
    }

    /// Every axis's pipeline, in the axes' order.
    pub fn pipelines(&self) -> impl Iterator<Item = &Pipeline> {
        self.axes.iter().map(|a| &a.pipeline)
    }

    /// The scheduler, with its count of missed deadlines.
    pub fn scheduler(&self) -> &Scheduler {
        &self.sched
    }

    /// Ticks served (not counting skipped ones).
    pub fn ticks(&self) -> u64 {
        self.ticks
    }

    /// The last served tick's reference sample of the first axis (µm, or V in voltage mode;
    /// NaN before the first tick and on the safe-stop ramp).
    pub fn last_reference(&self) -> f64 {
        self.axes[0].last_reference
    }

    /// Every axis's last reference sample, as [`RtLoop::last_reference`] gives the first's.
    pub fn last_references(&self) -> impl Iterator<Item = f64> + '_ {
        self.axes.iter().map(|a| a.last_reference)
    }

    /// Whether a reference ran out (a file or chirp reference).
    pub fn reference_ended(&self) -> bool {
        self.ended
    }

    /// Ticks whose rows were lost because the record ring was full (0 unless the writer
    /// thread fell behind).
    pub fn ring_overflow(&self) -> u64 {
        self.recorder.overflow() / self.axes.len() as u64
    }

    /// Start the safe stop: from the next tick the voltage ramps to 0 V.
    ///
    /// At periods above [`RtLoop::SLICE_NS`] the ramp gets its own grid: its first
    /// tick is due now (or that period after the last served tick, if later), the next ones
    /// that period apart, each stepping the ramp rate times that period.
    pub fn begin_ramp(&mut self) {
        if self.phase != Phase::Running {
            return;
        }
        self.phase = Phase::Ramping;
        if self.sched.period_ns() > Self::SLICE_NS {
            let after_last = match self.sched.next_index().checked_sub(1) {
                Some(last) => self.sched.deadline_of(last) + Self::SLICE_NS,
                None => 0,
            };
            let first = self.clock.now_ns().max(after_last);
            self.sched.regrid(first, Self::SLICE_NS);
            for a in &mut self.axes {
                a.ramp_step_v = a.ramp_v_per_s * Self::SLICE_NS as f64 * 1e-9;
            }
        }
    }

    /// Once the safe-stop ramp is done, serve `ticks` more ticks at 0 V (recorded as the ramp's
    /// rows, flagged `RAMP`) before [`RtLoop::tick`] returns `None`: the readings still on their
    /// way then reach the record (an amplifier answers a setpoint in the frame of a later one;
    /// readings that arrived in a burst wait for a row each). Replaces what was asked before.
    pub fn rest(&mut self, ticks: u64) {
        self.rest_ticks = ticks;
    }

    /// Takes `reading` (as [`RtLoop::tick`] does) and waits for the next tick, at most
    /// `max_wait_ns`: returns `true` when the tick is due (call [`RtLoop::tick`] now; it does
    /// the last sleep and the spin), `false` after a slice that ended before it. The first call
    /// after a tick marks that tick's frame as sent.
    ///
    /// With `max_wait_ns` at least the period this returns `true` at once and changes nothing.
    pub fn wait(&mut self, reading: Reading, max_wait_ns: u64) -> bool {
        self.wait_axes(&[reading], max_wait_ns)
    }

    /// [`RtLoop::wait`] with a reading per axis (`readings[i]` is axis `i`'s; missing ones
    /// are [`Reading::NONE`]).
    pub fn wait_axes(&mut self, readings: &[Reading], max_wait_ns: u64) -> bool {
        let now = self.clock.now_ns();
        self.caller_returned(now);
        self.take_readings(readings);
        if self.pending {
            for a in &mut self.axes {
                if a.pending.send_ns == 0 {
                    a.pending.send_ns = now;
                }
            }
        }
        let slice_end = now.saturating_add(max_wait_ns);
        if (self.phase == Phase::Done && self.rest_ticks == 0) || self.sched.next_wake_ns() <= slice_end {
            return true;
        }
        self.clock.sleep_until_ns(slice_end);
        false
    }

    /// The caller is back at `now_ns`: its time since the last tick returned, recorded once.
    #[inline]
    fn caller_returned(&mut self, now_ns: u64) {
        if self.returned_ns != 0 {
            self.caller.record(now_ns.saturating_sub(self.returned_ns));
            self.returned_ns = 0;
        }
    }

    fn take_readings(&mut self, readings: &[Reading]) {
        for (a, r) in self.axes.iter_mut().zip(readings) {
            a.take_reading(*r);
        }
    }

    /// Ticks the references begin into the run (their start values held before): the longest
    /// preview rounded up, 0 without one.
    pub fn lead_ticks(&self) -> u64 {
        self.lead
    }

    /// Closes the previous tick (its frame has been sent; `reading` is the latest reading,
    /// [`Reading::NONE`] if there is no new one: the previous one is kept), waits for the next
    /// deadline and computes what to send. Returns `None` once the safe-stop ramp is done
    /// (and the ticks at rest asked for, [`RtLoop::rest`], are served).
    /// Every row closed carries the latest reading, its tick and its flags.
    pub fn tick(&mut self, reading: Reading) -> Option<TickOut> {
        self.tick_axes(&[reading])
    }

    /// [`RtLoop::tick`] with a reading per axis (`readings[i]` is axis `i`'s; missing ones are
    /// [`Reading::NONE`]): every axis's voltage for the same deadline.
    pub fn tick_axes(&mut self, readings: &[Reading]) -> Option<TickOut> {
        let now = self.clock.now_ns();
        self.caller_returned(now);
        self.take_readings(readings);
        if self.pending {
            self.pending = false;
            let mut rows = [Row::default(); MAX_AXES];
            for (out, a) in rows.iter_mut().zip(&self.axes) {
                let mut row = a.pending;
                if row.send_ns == 0 {
                    row.send_ns = now;
                }
                *out = a.close(row);
            }
            self.recorder.push_all(&rows[..self.axes.len()]);
        }
        if self.phase == Phase::Done {
            if self.rest_ticks == 0 {
                return None;
            }
            self.rest_ticks -= 1;
        }
        let tick = self.sched.wait(&mut self.clock);
        self.lateness.record(tick.lateness_ns());
        let running = self.phase == Phase::Running;
        for i in tick.index - tick.skipped..tick.index {
            // What should have been sent, beside what the actuator held; the compensator's
            // model holds it too.
            let deadline = self.sched.deadline_of(i);
            let (yr, ahead, _) = if running { self.references(i, deadline) } else { NO_REFERENCES };
            let mut rows = [Row::default(); MAX_AXES];
            for (k, (out, a)) in rows.iter_mut().zip(&mut self.axes).enumerate() {
                a.pipeline.hold(ahead[k]);
                let u = a.pipeline.u_v();
                *out = Row {
                    index: i,
                    deadline_ns: deadline,
                    send_ns: 0,
                    yr: yr[k],
                    u_v: u,
                    code: a.pipeline.dac().code(u),
                    y_um: a.last.y_um,
                    y_tick: a.last.tick,
                    flags: flags::SKIPPED | a.last.flags,
                };
            }
            self.recorder.push_all(&rows[..self.axes.len()]);
        }
        // Every axis's reference first: one that ended stops them all this tick.
        let (yr, ahead) = if running {
            let (yr, ahead, all) = self.references(tick.index, tick.woke_ns);
            if !all {
                self.ended = true;
                self.begin_ramp();
            }
            (yr, ahead)
        } else {
            (NO_REFERENCES.0, NO_REFERENCES.1)
        };
        let mut out = TickOut {
            index: tick.index,
            code: 0,
            u_v: 0.0,
            codes: [0; MAX_AXES],
            u_vs: [0.0; MAX_AXES],
            axes: self.axes.len(),
            phase: self.phase,
            skipped: tick.skipped,
            lateness_ns: tick.lateness_ns(),
        };
        let mut at_rest = true;
        for (k, a) in self.axes.iter_mut().enumerate() {
            // The record keeps the on-time reference; the pipeline gets it previewed (and
            // decoupled).
            let (o, yr) = if self.phase == Phase::Running {
                (a.pipeline.step(ahead[k]), yr[k])
            } else {
                (a.pipeline.ramp_step(a.ramp_step_v), f64::NAN)
            };
            at_rest &= o.u_v == 0.0;
            a.last_reference = yr;
            a.pending = Row {
                index: tick.index,
                deadline_ns: tick.deadline_ns,
                send_ns: 0,
                yr,
                u_v: o.u_v,
                code: o.code,
                y_um: f64::NAN,
                y_tick: -1,
                flags: o.flags,
            };
            out.codes[k] = o.code;
            out.u_vs[k] = o.u_v;
        }
        if self.phase == Phase::Ramping && at_rest {
            self.phase = Phase::Done;
        }
        self.pending = true;
        self.ticks += 1;
        (out.code, out.u_v, out.phase) = (out.codes[0], out.u_vs[0], self.phase);
        self.returned_ns = self.clock.now_ns().max(1);
        Some(out)
    }

    /// Every axis's on-time reference for tick `index` (NaN for one that has ended) and what
    /// its pipeline gets: the reference previewed by the pipeline's delay or, with the
    /// decoupling, `Σ_j K⁻¹[i][j]·r_j` of every axis's reference previewed by axis `i`'s delay
    /// (what axis `i` must make when its output comes); whether every axis had a reference.
    fn references(&mut self, index: u64, now_ns: u64) -> ([f64; MAX_AXES], [f64; MAX_AXES], bool) {
        let (lead, period_s, n) = (self.lead, self.period_s, self.axes.len());
        let (mut yr, mut ahead, _) = NO_REFERENCES;
        let mut all = true;
        for (r, a) in yr.iter_mut().zip(&mut self.axes) {
            match on_time(a, lead, period_s, index, now_ns) {
                Some(x) => *r = x,
                None => all = false,
            }
        }
        match &self.decouple {
            None => {
                for (k, a) in self.axes.iter_mut().enumerate() {
                    ahead[k] = previewed(&mut a.reference, a.preview, lead, period_s, index, yr[k], now_ns);
                }
            }
            Some(inverse) => {
                for (i, row) in inverse.iter().enumerate().take(n) {
                    let preview = self.axes[i].preview;
                    ahead[i] = (0..n)
                        .map(|j| {
                            let a = &mut self.axes[j];
                            row[j] * previewed(&mut a.reference, preview, lead, period_s, index, yr[j], now_ns)
                        })
                        .sum();
                }
            }
        }
        (yr, ahead, all)
    }

    /// Closes the last tick (if its frame was sent, `sent`), waits for the writer to store
    /// every row and says what it stored (the rows themselves for [`Sink::Memory`], axis by
    /// axis within each tick).
    pub fn finish(&mut self, sent: bool) -> Finished {
        if self.pending {
            self.pending = false;
            let now = self.clock.now_ns();
            let mut rows = [Row::default(); MAX_AXES];
            for (out, a) in rows.iter_mut().zip(&self.axes) {
                let mut row = a.pending;
                if sent {
                    row.send_ns = now;
                } else {
                    row.flags |= flags::SKIPPED;
                }
                *out = a.close(row);
            }
            self.recorder.push_all(&rows[..self.axes.len()]);
        }
        self.writer.take().map(record::Writer::finish).unwrap_or_default()
    }

    /// Ticks whose rows the writer stored so far (each tick's rows are stored together).
    pub fn recorded(&self) -> u64 {
        self.writer.as_ref().map_or(0, record::Writer::len) / self.axes.len() as u64
    }

    /// Rows the writer could not store (a write error: disk full, file too large), in ticks.
    pub fn record_lost(&self) -> u64 {
        self.writer.as_ref().map_or(0, record::Writer::lost).div_ceil(self.axes.len() as u64)
    }
}

/// The on-time reference of `axis` for tick `index`: its start value for the first `lead`
/// ticks, then the reference from its start; `None` once it has ended.
#[inline]
fn on_time(axis: &mut Axis, lead: u64, period_s: f64, index: u64, now_ns: u64) -> Option<f64> {
    let k = index.saturating_sub(lead);
    axis.reference.sample(k, k as f64 * period_s, now_ns)
}

/// What a pipeline whose preview is `preview` [ticks] gets of `reference` for tick `index`
/// whose on-time sample is `r`: the reference that far ahead when there is a preview (past the
/// end of a file, its last sample held; before the reference begins, its start value), `r`
/// otherwise.
#[inline]
fn previewed(
    reference: &mut Reference,
    preview: Option<f64>,
    lead: u64,
    period_s: f64,
    index: u64,
    r: f64,
    now_ns: u64,
) -> f64 {
    match preview {
        None => r,
        Some(ticks) => {
            // Where the horizon falls in the reference's own ticks; before its start, the
            // start value (the on-time reference there).
            let at = index as f64 + ticks - lead as f64;
            if at <= 0.0 {
                return r;
            }
            let k = index.saturating_sub(lead);
            reference.sample_ahead(k, k as f64 * period_s, at - k as f64, period_s, now_ns).unwrap_or(r)
        }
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
        RtLoop::new(
            FakeClock { now: 0, read_ns: 100, stall, sleeps: 0 },
            1_000_000,
            0,
            reference,
            pipe,
            400.0,
            4096,
            Sink::Memory,
            1_000_000,
        )
    }

    #[test]
    fn injected_stall_gives_flagged_continuous_rows() {
        let mut l = rt(Some((50, 5_500_000)), Reference::Sine { amp: 10.0, freq_hz: 1.0, offset: 0.0, phase_rad: 0.0 });
        let mut outs = vec![];
        for _ in 0..200 {
            outs.push(l.tick(Reading::at(1.0, 0)).unwrap());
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
    fn ticks_at_rest_after_the_ramp_record_the_readings_still_coming() {
        // A file of 3 samples: ticks 0-2 follow it, tick 3 finds it ended and ramps from 0 V.
        // Each call hands over the reading of the tick before the last (as an amplifier that
        // answers a setpoint in the frame of the next one).
        let mut l = rt(None, Reference::Samples { values: vec![0.0, 0.0, 0.0], repeat: false });
        let answer = |k: i64| Reading::at(k as f64, k);
        let mut served = vec![];
        let mut k = -2;
        while let Some(t) = l.tick(answer(k)) {
            served.push(t.phase);
            k += 1;
        }
        assert_eq!(served, [Phase::Running, Phase::Running, Phase::Running, Phase::Done]);
        // Two more ticks at 0 V: the call that found the ramp done hands its reading over again.
        l.rest(2);
        let mut rest = vec![];
        while let Some(t) = l.tick(answer(k)) {
            rest.push((t.index, t.u_v, t.phase));
            k += 1;
        }
        assert_eq!(rest, [(4, 0.0, Phase::Done), (5, 0.0, Phase::Done)]);
        assert!(l.wait(answer(k), RtLoop::<FakeClock>::SLICE_NS), "done: nothing to wait for");
        let rows = l.finish(true).rows;
        let got: Vec<(u64, i64, bool)> = rows.iter().map(|r| (r.index, r.y_tick, r.flags & flags::RAMP != 0)).collect();
        // Without the rest, ticks 3 and 4's readings would have had no row.
        assert_eq!(got, [(0, -1, false), (1, 0, false), (2, 1, false), (3, 2, true), (4, 3, true), (5, 4, true)]);
    }

    #[test]
    fn reading_flags_follow_their_reading_into_every_row() {
        use record::reading_flags::{OUT_OF_RANGE, UNKNOWN_TICK};
        let mut l = rt(None, Reference::Sine { amp: 10.0, freq_hz: 1.0, offset: 0.0, phase_rad: 0.0 });
        let r = |y_um, tick, flags| Reading { y_um, tick, flags };
        l.tick(Reading::NONE); // row 0 closes with reading 1.0 (tick 0)
        l.tick(r(1.0, 0, 0)); // row 1 closes with the unknown-tick reading
        l.tick(r(2.0, -1, UNKNOWN_TICK | flags::CLIPPED)); // not a reading flag: dropped
        l.tick(r(f64::NAN, -1, OUT_OF_RANGE)); // no new reading: the flags stay its own
        l.tick(r(3.0, 2, OUT_OF_RANGE));
        l.tick(r(4.0, 3, 0));
        let rows = l.finish(true).rows;
        let got: Vec<(f64, i64, u8)> = rows.iter().map(|r| (r.y_um, r.y_tick, r.flags)).collect();
        assert_eq!(
            got[1..],
            [(2.0, -1, UNKNOWN_TICK), (2.0, -1, UNKNOWN_TICK), (3.0, 2, OUT_OF_RANGE), (4.0, 3, 0), (4.0, 3, 0)]
        );
        assert_eq!(got[0].2, 0);
    }

    #[test]
    fn readings_are_recorded_relative_to_rest() {
        // A sensor reading -5.9 µm with the actuator at rest: a reading of -2.4 µm is 3.5 µm
        // from rest, in the references' coordinates.
        let safety = Safety { u_min_v: -80.0, u_max_v: 80.0, slew_v_per_s: f64::INFINITY };
        let axis = AxisSpec {
            reference: Reference::Sine { amp: 0.0, freq_hz: 0.0, offset: 1.0, phase_rad: 0.0 },
            pipeline: Pipeline::new(Mode::Voltage, safety, Dac::default(), 1e-3).unwrap(),
            ramp_v_per_s: 400.0,
            sensor_offset_um: -5.9,
        };
        let clock = FakeClock { now: 0, read_ns: 100, stall: None, sleeps: 0 };
        let mut l = RtLoop::with_axes(clock, 1_000_000, 0, vec![axis], 4096, Sink::Memory, 1_000_000);
        l.tick(Reading::NONE);
        l.tick(Reading::at(-5.9, 0)); // closes row 0
        l.tick(Reading::at(-2.4, 1)); // closes row 1
        l.tick(Reading::NONE); // closes row 2: no new reading, the last one is kept as recorded
        let rows = l.finish(true).rows;
        let y: Vec<f64> = rows[..3].iter().map(|r| r.y_um).collect();
        assert!(y[0].abs() < 1e-12 && (y[1] - 3.5).abs() < 1e-12 && (y[2] - 3.5).abs() < 1e-12, "{y:?}");
    }

    #[test]
    fn the_callers_time_between_ticks_is_measured_per_tick() {
        let mut l = rt(None, Reference::Sine { amp: 0.0, freq_hz: 0.0, offset: 1.0, phase_rad: 0.0 });
        for k in 0..10u64 {
            l.tick(Reading::NONE);
            l.clock.now += if k == 9 { 300_000 } else { 30_000 }; // the caller's send and drain
        }
        l.tick(Reading::NONE);
        assert_eq!(l.caller.count(), 10); // from the first tick's return on
        let p50 = l.caller.quantile_ns(0.5);
        assert!((30_000..32_000).contains(&p50), "{p50}");
        assert!((300_000..302_000).contains(&l.caller.max_ns()), "{}", l.caller.max_ns());
        // Slices of waiting count once, up to the first call back into the loop.
        l.clock.now += 5_000;
        l.wait(Reading::NONE, 0);
        l.wait(Reading::NONE, 0);
        assert_eq!(l.caller.count(), 11);
    }

    #[test]
    fn ramp_to_zero_then_done() {
        let mut l = rt(None, Reference::Sine { amp: 40.0, freq_hz: 0.0, offset: 40.0, phase_rad: 0.0 });
        for _ in 0..5 {
            l.tick(Reading::NONE);
        }
        l.begin_ramp();
        let mut n = 0;
        while let Some(o) = l.tick(Reading::NONE) {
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

    /// A 0.05 Hz voltage-mode loop at a constant 8 V (tick 0 at 1 ms).
    fn slow() -> RtLoop<FakeClock> {
        slow_with(Reference::Sine { amp: 0.0, freq_hz: 0.0, offset: 8.0, phase_rad: 0.0 }, 1_000_000)
    }

    /// A 0.05 Hz voltage-mode loop on `reference`, tick 0 at `start_ns`.
    fn slow_with(reference: Reference, start_ns: u64) -> RtLoop<FakeClock> {
        let safety = Safety { u_min_v: -80.0, u_max_v: 80.0, slew_v_per_s: f64::INFINITY };
        let pipe = Pipeline::new(Mode::Voltage, safety, Dac::default(), 20.0).unwrap();
        RtLoop::new(
            FakeClock { now: 0, read_ns: 100, stall: None, sleeps: 0 },
            20_000_000_000,
            0,
            reference,
            pipe,
            400.0,
            64,
            Sink::Memory,
            start_ns,
        )
    }

    const SLICE_NS: u64 = RtLoop::<FakeClock>::SLICE_NS;

    #[test]
    fn slow_rate_waits_in_slices_and_a_stop_ramps_at_once() {
        let mut l = slow();
        assert!(l.wait(Reading::NONE, SLICE_NS));
        assert_eq!(l.tick(Reading::NONE).unwrap().index, 0);
        // Between two ticks 20 s apart the caller gets control back every slice.
        let mut slices = 0;
        loop {
            let before = l.clock.now;
            let due = l.wait(Reading::at(1.0, 0), SLICE_NS);
            assert!(l.clock.now - before <= SLICE_NS + 1_000);
            if due {
                break;
            }
            slices += 1;
        }
        assert!((1999..=2000).contains(&slices), "{slices}");
        let t1 = l.tick(Reading::at(1.0, 0)).unwrap();
        assert_eq!((t1.index, t1.skipped), (1, 0));
        assert!(t1.lateness_ns < 1_000, "served on its deadline after the slices");
        // A stop 30 ms into the next period: the ramp's first tick is due at the next call,
        // and it steps 4 V (400 V/s for 10 ms) every 10 ms, not 8 V at once.
        for _ in 0..3 {
            assert!(!l.wait(Reading::at(1.0, 0), SLICE_NS));
        }
        l.begin_ramp();
        let asked = l.clock.now;
        assert!(l.wait(Reading::at(1.0, 0), SLICE_NS));
        let ramp = l.tick(Reading::at(1.0, 0)).unwrap();
        assert_eq!((ramp.index, ramp.u_v, ramp.phase), (2, 4.0, Phase::Ramping));
        let mut slices = 0;
        while !l.wait(Reading::at(1.0, 0), SLICE_NS) {
            slices += 1;
        }
        assert_eq!(slices, 0, "the next ramp tick is within one slice");
        let last = l.tick(Reading::at(1.0, 0)).unwrap();
        assert_eq!((last.index, last.u_v, last.phase), (3, 0.0, Phase::Done));
        assert!(l.wait(Reading::at(1.0, 0), SLICE_NS));
        assert!(l.tick(Reading::at(1.0, 0)).is_none());
        let rows = l.finish(true).rows;
        assert_eq!(rows.iter().map(|r| r.index).collect::<Vec<_>>(), vec![0, 1, 2, 3]);
        assert_eq!(rows[1].deadline_ns - rows[0].deadline_ns, 20_000_000_000);
        assert!(rows[2].deadline_ns >= asked && rows[2].deadline_ns - asked < 1_000);
        assert_eq!(rows[3].deadline_ns - rows[2].deadline_ns, 10_000_000);
        assert!(rows.iter().all(|r| r.flags & flags::SKIPPED == 0));
        assert!(rows[2..].iter().all(|r| r.flags & flags::RAMP != 0));
        // The row of tick 1 holds its frame's send time (the first wait after it) and the reading.
        assert!(rows[1].send_ns > rows[1].deadline_ns && rows[1].send_ns < rows[1].deadline_ns + 1_000);
        assert_eq!((rows[1].y_um, rows[1].y_tick), (1.0, 0));
    }

    #[test]
    fn slow_ramp_after_a_tick_waits_its_own_period_and_an_ended_reference_ramps_too() {
        // A stop right after a tick: the first ramp step comes 10 ms after that tick.
        let mut l = slow();
        l.tick(Reading::NONE).unwrap();
        l.begin_ramp();
        let first = l.tick(Reading::NONE).unwrap();
        assert_eq!(first.u_v, 4.0);
        // A 0.05 Hz file reference that ends: the ramp after it is paced the same way.
        let mut e = slow_with(Reference::Samples { values: vec![8.0], repeat: false }, 0);
        let mut us = vec![];
        while let Some(t) = e.tick(Reading::NONE) {
            us.push(t.u_v);
        }
        assert_eq!(us, vec![8.0, 4.0, 0.0]);
        let rows = e.finish(true).rows;
        assert_eq!(rows[1].deadline_ns - rows[0].deadline_ns, 20_000_000_000);
        assert_eq!(rows[2].deadline_ns - rows[1].deadline_ns, 10_000_000);
    }

    #[test]
    fn waiting_in_slices_changes_nothing_at_khz() {
        let sine = || Reference::Sine { amp: 10.0, freq_hz: 5.0, offset: 0.0, phase_rad: 0.0 };
        let mut plain = rt(Some((50, 3_500_000)), sine());
        let mut sliced = rt(Some((50, 3_500_000)), sine());
        for k in 0..300 {
            if k == 200 {
                plain.begin_ramp();
                sliced.begin_ramp();
            }
            let a = plain.tick(Reading::at(0.5, 1));
            assert!(sliced.wait(Reading::at(0.5, 1), SLICE_NS), "a 1 ms tick is always due within a slice");
            let b = sliced.tick(Reading::at(0.5, 1));
            assert_eq!(
                a.map(|t| (t.index, t.code, t.phase, t.skipped)),
                b.map(|t| (t.index, t.code, t.phase, t.skipped))
            );
        }
        let key = |r: &Row| (r.index, r.deadline_ns, r.code, r.flags);
        let (a, b) = (plain.finish(true).rows, sliced.finish(true).rows);
        assert_eq!(a.iter().map(key).collect::<Vec<_>>(), b.iter().map(key).collect::<Vec<_>>());
    }

    #[test]
    fn complete_compensator_gets_the_reference_ahead_and_the_record_keeps_it_on_time() {
        use piezolin_core::{BoucWenParams, CreepMode, Model, ModelCompensator, ModelParams, PrefilterOptions};
        let params = ModelParams {
            creep: vec![CreepMode { k_um_per_v: 0.05, tau_s: 1.0 }],
            lag_tau_s: Some(4e-3),
            dead_time_s: 0.4e-3,
            ..ModelParams::hysteresis_only(BoucWenParams::PAPER)
        };
        let model = Model::new(params, 1e3).unwrap();
        let values: Vec<f64> = (0..400).map(|k| 30.0 * (core::f64::consts::TAU * f64::from(k) / 200.0).sin()).collect();
        // The dead time (0.4 ms, about 0.37 ticks as it shows behind the 4 ms lag) after the
        // default moving average's 1 (3 taps over half the lag) and after a longer one's 2 (5
        // taps over 5 ms).
        for (smoothing_s, lo, hi) in [(None, 1.35, 1.45), (Some(5e-3), 2.35, 2.45)] {
            let opts = PrefilterOptions { smoothing_s, ..PrefilterOptions::default() };
            let comp = ModelCompensator::new(&model, -80.0, 80.0, opts).unwrap();
            let safety = Safety { u_min_v: -80.0, u_max_v: 80.0, slew_v_per_s: f64::INFINITY };
            let pipe = Pipeline::new(Mode::Full(Box::new(comp.clone())), safety, Dac::default(), 1e-3).unwrap();
            assert_eq!(pipe.preview_s(), comp.delay_s());
            let ahead = comp.delay_s() / 1e-3;
            assert!(ahead > lo && ahead < hi, "{ahead}");
            let clock = FakeClock { now: 0, read_ns: 100, stall: None, sleeps: 0 };
            let reference = Reference::Samples { values: values.clone(), repeat: false };
            let mut l = RtLoop::new(clock, 1_000_000, 0, reference, pipe, 400.0, 4096, Sink::Memory, 1_000_000);
            // The file begins the preview's ticks, rounded up, into the run: its first sample
            // held until then, so that the pipeline sees the start coming.
            let lead = ahead.ceil() as usize;
            assert_eq!(l.lead_ticks(), lead as u64);
            let led: Vec<f64> = std::iter::repeat_n(values[0], lead).chain(values.iter().copied()).collect();
            // The same voltages as the offline batch call (what `Compensator.compensate` runs)
            // on the led-in file, to its last sample.
            let mut batch = vec![0.0; led.len()];
            comp.clone().compensate_preview_into(&led, &mut batch);
            let mut causal = comp;
            for (k, &want) in batch.iter().enumerate() {
                let out = l.tick(Reading::NONE).unwrap();
                // What the causal compensator sends for the reference `ahead` ticks on.
                let at = |j: usize| led[j.min(led.len() - 1)];
                let whole = ahead.floor() as usize;
                let previewed = at(k + whole) + ahead.fract() * (at(k + whole + 1) - at(k + whole));
                let c = causal.step(previewed);
                assert!((out.u_v - c).abs() < 1e-12, "tick {k}: {} vs {c}, {:?}", out.u_v, out.phase);
                assert!((out.u_v - want).abs() < 1e-12, "tick {k}: {} vs the batch's {want}", out.u_v);
            }
            assert!(l.tick(Reading::NONE).unwrap().phase != Phase::Running, "the file ended after its lead");
            let rows = l.finish(true).rows;
            assert_eq!(rows.iter().take(led.len()).map(|r| r.yr).collect::<Vec<_>>(), led);
        }
    }

    #[test]
    fn skipped_ticks_keep_the_complete_compensator_in_step_with_the_actuator() {
        // The actuator holds the last voltage through skipped ticks; so must the compensator's
        // model, or its creep states fall behind the actuator's and every later tick misses
        // the reference by the creep the skipped ticks made (the fast modes': tens of ms).
        // With the lag inverted exactly and the model exact, every tick sent after a stall is
        // on the reference again.
        use piezolin_core::{BoucWenParams, CreepMode, Model, ModelCompensator, ModelParams, PrefilterOptions};
        let params = ModelParams {
            creep: vec![CreepMode { k_um_per_v: 0.05, tau_s: 0.02 }, CreepMode { k_um_per_v: 0.05, tau_s: 1.0 }],
            lag_tau_s: Some(1e-3),
            ..ModelParams::hysteresis_only(BoucWenParams::PAPER)
        };
        let model = Model::new(params.clone(), 1e3).unwrap();
        let exact = PrefilterOptions { smoothing_s: Some(0.0), ..PrefilterOptions::default() };
        let comp = ModelCompensator::new(&model, -80.0, 80.0, exact).unwrap();
        let safety = Safety { u_min_v: -80.0, u_max_v: 80.0, slew_v_per_s: f64::INFINITY };
        let pipe = Pipeline::new(Mode::Full(Box::new(comp)), safety, Dac::default(), 1e-3).unwrap();
        let values: Vec<f64> = (0..400).map(|k| 40.0 * (core::f64::consts::TAU * f64::from(k) / 250.0).sin()).collect();
        // A 6.5 ms stall after the 120th sleep: six ticks skipped.
        let clock = FakeClock { now: 0, read_ns: 100, stall: Some((120, 6_500_000)), sleeps: 0 };
        let reference = Reference::Samples { values: values.clone(), repeat: false };
        let mut l = RtLoop::new(clock, 1_000_000, 0, reference, pipe, 400.0, 4096, Sink::Memory, 1_000_000);
        while l.tick(Reading::NONE).is_some() {}
        let rows = l.finish(true).rows;
        let skipped = rows.iter().filter(|r| r.flags & flags::SKIPPED != 0).count();
        assert_eq!(skipped, 6);
        let mut actuator = Model::new(params, 1e3).unwrap();
        for r in rows.iter().take(values.len()) {
            let y = actuator.step(r.u_v);
            if r.flags & flags::SKIPPED == 0 {
                assert!((y - r.yr).abs() < 1e-6, "tick {}: {y} µm for {} µm", r.index, r.yr);
            }
        }
    }

    /// Two voltage-mode axes at 1 kHz: `x` on `rx` (its stop ramp 0.4 V per tick), `y` on `ry`
    /// (0.25 V per tick), `y`'s sensor reading 1.5 µm at rest.
    fn two_axes(stall: Option<(u64, u64)>, rx: Reference, ry: Reference) -> RtLoop<FakeClock> {
        let safety = Safety { u_min_v: -80.0, u_max_v: 80.0, slew_v_per_s: f64::INFINITY };
        let pipe = Pipeline::new(Mode::Voltage, safety, Dac::default(), 1e-3).unwrap();
        let axis = |reference, ramp_v_per_s, sensor_offset_um| AxisSpec {
            reference,
            pipeline: pipe.clone(),
            ramp_v_per_s,
            sensor_offset_um,
        };
        RtLoop::with_axes(
            FakeClock { now: 0, read_ns: 100, stall, sleeps: 0 },
            1_000_000,
            0,
            vec![axis(rx, 400.0, 0.0), axis(ry, 250.0, 1.5)],
            4096,
            Sink::Memory,
            1_000_000,
        )
    }

    fn constant(v: f64) -> Reference {
        Reference::Sine { amp: 0.0, freq_hz: 0.0, offset: v, phase_rad: 0.0 }
    }

    #[test]
    fn every_tick_serves_every_axis_and_a_stop_waits_for_the_slowest_ramp() {
        let mut l = two_axes(Some((3, 2_500_000)), constant(8.0), constant(-6.0));
        let mut outs = vec![];
        for k in 0..6 {
            let r = [Reading::at(f64::from(k), i64::from(k) - 1), Reading::at(10.0 + f64::from(k), i64::from(k) - 1)];
            outs.push(l.tick_axes(&r).unwrap());
        }
        assert!(outs
            .iter()
            .all(|o| o.axes == 2 && o.codes[..2] == [Dac::default().code(8.0), Dac::default().code(-6.0)]));
        assert_eq!((outs[0].code, outs[0].u_v), (outs[0].codes[0], 8.0));
        assert_eq!(outs.iter().map(|o| o.skipped).sum::<u64>(), 2, "the stall skipped two deadlines");
        // The stop: x ramps 8 V at 0.4 V per tick (20 ticks), y 6 V at 0.25 V (24 ticks); x
        // holds 0 V meanwhile, and the loop is done once both are there.
        l.begin_ramp();
        let mut ramp = vec![];
        while let Some(o) = l.tick_axes(&[]) {
            ramp.push((o.u_vs[0], o.u_vs[1], o.phase));
        }
        assert_eq!(ramp.len(), 24);
        assert_eq!(ramp.last().unwrap(), &(0.0, 0.0, Phase::Done));
        assert!(ramp[..23].iter().all(|&(_, y, p)| y < 0.0 && p == Phase::Ramping));
        assert!(ramp[19..].iter().all(|&(x, _, _)| x == 0.0));
        let rows = l.finish(true).rows;
        assert_eq!(rows.len(), 2 * (6 + 2 + 24), "two rows per deadline, skipped ones included");
        for (pair, tick) in rows.chunks(2).zip(0u64..) {
            assert_eq!((pair[0].index, pair[1].index), (tick, tick));
            assert_eq!(pair[0].deadline_ns, pair[1].deadline_ns);
            assert_eq!(pair[0].flags & flags::SKIPPED, pair[1].flags & flags::SKIPPED);
        }
        let skipped: Vec<u64> =
            rows.iter().step_by(2).filter(|r| r.flags & flags::SKIPPED != 0).map(|r| r.index).collect();
        assert_eq!(skipped, [2, 3]);
        // Each axis's row carries its own reading, relative to its own rest.
        let last_running = &rows[2 * 7..2 * 8];
        assert_eq!((last_running[0].y_um, last_running[1].y_um), (5.0, 13.5));
        assert_eq!((last_running[0].yr, last_running[1].yr), (8.0, -6.0));
    }

    #[test]
    fn the_decoupling_gives_each_pipeline_the_inverse_of_the_coupling_and_the_record_the_reference() {
        // Y's sensor reads 5 % of X: K = [[1, 0], [0.05, 1]], K⁻¹ = [[1, 0], [-0.05, 1]]. With
        // X at 10 and Y at 2, the axes must make 10 and 2 − 0.5.
        let mut inverse = [[0.0; MAX_AXES]; MAX_AXES];
        inverse[0][0] = 1.0;
        inverse[1][0] = -0.05;
        inverse[1][1] = 1.0;
        let mut l = two_axes(Some((3, 2_500_000)), constant(10.0), constant(2.0)).with_decoupling(inverse);
        for _ in 0..6 {
            let o = l.tick_axes(&[]).unwrap();
            assert_eq!(o.u_vs[..2], [10.0, 1.5]);
        }
        let rows = l.finish(true).rows;
        // Skipped ticks hold the decoupled voltages too; the record keeps the references.
        assert!(rows.iter().any(|r| r.flags & flags::SKIPPED != 0));
        for pair in rows.chunks(2) {
            assert_eq!((pair[0].yr, pair[1].yr), (10.0, 2.0));
            assert_eq!((pair[0].u_v, pair[1].u_v), (10.0, 1.5));
        }
    }

    #[test]
    fn one_axis_reference_ending_stops_every_axis() {
        let mut l = two_axes(None, Reference::Samples { values: vec![8.0; 3], repeat: false }, constant(-2.5));
        let mut n = 0;
        while let Some(o) = l.tick_axes(&[]) {
            if n == 3 {
                assert_eq!(o.phase, Phase::Ramping, "tick 3 finds x's file ended: both ramp");
                assert_eq!(o.u_vs[1], -2.25);
            }
            n += 1;
        }
        assert!(l.reference_ended());
        assert_eq!(n, 3 + 20, "x's 8 V ramp (20 ticks) is the longer; y's 2.5 V takes 10");
    }

    #[test]
    fn samples_reference_ends_with_a_ramp() {
        let mut l = rt(None, Reference::Samples { values: vec![8.0; 10], repeat: false });
        let mut n = 0;
        while l.tick(Reading::NONE).is_some() {
            n += 1;
        }
        assert!(l.reference_ended());
        assert_eq!(n, 10 + 20); // 8 V at 0.4 V per tick
    }
}
