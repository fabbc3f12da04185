//! The per-tick pipeline: reference sample → compensator → safety (finite check, clamp, slew
//! limit) → DAC code. Parameters are checked once at construction; `step` cannot fail and does
//! not allocate.

use piezolin_core::{Compensator, Dac, ModelCompensator, ParameterError, StepFlags};

/// Row flags.
/// # Example
/// ```
/// use piezolin_core::Dac;
/// use piezolin_rt::{flags, Mode, Pipeline, Safety};
///
/// let safety = Safety { u_min_v: -80.0, u_max_v: 80.0, slew_v_per_s: f64::INFINITY };
/// let mut p = Pipeline::new(Mode::Voltage, safety, Dac::default(), 1e-3)?;
/// assert_eq!(p.step(120.0).flags, flags::CLIPPED);
/// assert_eq!(p.step(f64::NAN).flags, flags::FAULT);
/// assert_eq!(p.ramp_step(1.0).flags, flags::RAMP);
/// # Ok::<(), piezolin_core::ParameterError>(())
/// ```
pub mod flags {
    /// The voltage was clipped to a limit.
    pub const CLIPPED: u8 = 1;
    /// The slew-rate limit cut the voltage step.
    pub const SLEWED: u8 = 2;
    /// The reference sample was not finite: the last voltage was held.
    pub const FAULT: u8 = 4;
    /// The deadline was missed and skipped: nothing was sent.
    pub const SKIPPED: u8 = 8;
    /// The safe-stop ramp to 0 V.
    pub const RAMP: u8 = 16;
    /// Every flag by name (the record's readers take them from here).
    pub const ALL: [(&str, u8); 5] =
        [("CLIPPED", CLIPPED), ("SLEWED", SLEWED), ("FAULT", FAULT), ("SKIPPED", SKIPPED), ("RAMP", RAMP)];
}

/// How the reference becomes a voltage.
/// # Example
/// ```
/// use piezolin_core::Dac;
/// use piezolin_rt::{Mode, Pipeline, Safety};
///
/// let safety = Safety { u_min_v: -80.0, u_max_v: 80.0, slew_v_per_s: f64::INFINITY };
/// let mut open = Pipeline::new(Mode::Uncompensated { dp: 1.6 }, safety, Dac::default(), 1e-3)?;
/// assert_eq!(open.step(16.0).u_v, 10.0); // 16 µm / 1.6 µm/V
/// assert!(Pipeline::new(Mode::Uncompensated { dp: 0.0 }, safety, Dac::default(), 1e-3).is_err());
/// # Ok::<(), piezolin_core::ParameterError>(())
/// ```
#[derive(Debug, Clone)]
pub enum Mode {
    /// The inverse multiplicative compensator (the reference is a displacement [µm]).
    Compensated(Compensator),
    /// The complete compensator: prefilter for the dynamics, hysteresis and creep (the
    /// reference is a displacement [µm]). Its prefilter delays the output by
    /// [`Pipeline::preview_s`]; references known in advance are sampled that far ahead.
    Full(Box<ModelCompensator>),
    /// `U = yr / dp` (the reference is a displacement [µm]).
    Uncompensated {
        /// Piezo coefficient [µm/V], finite and `> 0`.
        dp: f64,
    },
    /// The reference is the voltage [V] itself (identification runs).
    Voltage,
}

/// Actuator protection applied to every voltage.
/// # Example
/// ```
/// use piezolin_core::Dac;
/// use piezolin_rt::{flags, Mode, Pipeline, Safety};
///
/// // 1000 V/s at 1 kHz: at most 1 V per tick.
/// let safety = Safety { u_min_v: -80.0, u_max_v: 80.0, slew_v_per_s: 1000.0 };
/// let mut p = Pipeline::new(Mode::Voltage, safety, Dac::default(), 1e-3)?;
/// let out = p.step(50.0);
/// assert_eq!((out.u_v, out.flags), (1.0, flags::SLEWED));
/// // Limits beyond the DAC's ±100 V span are refused.
/// let wide = Safety { u_min_v: -120.0, ..safety };
/// assert!(Pipeline::new(Mode::Voltage, wide, Dac::default(), 1e-3).is_err());
/// # Ok::<(), piezolin_core::ParameterError>(())
/// ```
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Safety {
    /// Lower voltage limit [V], finite and `< 0`, within the DAC span.
    pub u_min_v: f64,
    /// Upper voltage limit [V], finite and `> 0`, within the DAC span.
    pub u_max_v: f64,
    /// Largest voltage rate [V/s] (`inf`: none).
    pub slew_v_per_s: f64,
}

/// One tick's result.
/// # Example
/// ```
/// use piezolin_core::Dac;
/// use piezolin_rt::{Mode, Output, Pipeline, Safety};
///
/// let safety = Safety { u_min_v: -80.0, u_max_v: 80.0, slew_v_per_s: f64::INFINITY };
/// let mut p = Pipeline::new(Mode::Voltage, safety, Dac::default(), 1e-3)?;
/// assert_eq!(p.step(80.0), Output { u_v: 80.0, code: 26214, flags: 0 });
/// # Ok::<(), piezolin_core::ParameterError>(())
/// ```
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Output {
    /// Voltage to apply [V], within the limits.
    pub u_v: f64,
    /// Its DAC code.
    pub code: i16,
    /// What safety did on the way ([`flags`] bits).
    pub flags: u8,
}

/// One reference sample in, one DAC code out: the mode's conversion, then safety (finite
/// check, clamp to the limits, slew limit), then the DAC. In compensated mode the
/// compensator's model advances with the voltage actually sent.
/// # Example
/// ```
/// use piezolin_core::{BoucWen, BoucWenParams, Compensator, Dac};
/// use piezolin_rt::{Mode, Pipeline, Safety};
///
/// let model = BoucWen::new(BoucWenParams::PAPER)?;
/// let comp = Compensator::new(model.clone(), -80.0, 80.0, false)?;
/// let safety = Safety { u_min_v: -80.0, u_max_v: 80.0, slew_v_per_s: f64::INFINITY };
/// let mut p = Pipeline::new(Mode::Compensated(comp), safety, Dac::default(), 1e-3)?;
/// let mut actuator = model;
/// for k in 0..100 {
///     let yr = 0.5 * f64::from(k); // µm
///     let out = p.step(yr);
///     assert_eq!(out.code, Dac::default().code(out.u_v));
///     assert!((actuator.step(out.u_v) - yr).abs() < 1e-9);
/// }
/// # Ok::<(), piezolin_core::ParameterError>(())
/// ```
#[derive(Debug, Clone)]
pub struct Pipeline {
    mode: Mode,
    safety: Safety,
    max_step_v: f64,
    dac: Dac,
    u_v: f64,
    /// Ticks whose voltage was clipped to a limit.
    pub clipped: u64,
    /// Ticks whose voltage step the slew-rate limit cut.
    pub slewed: u64,
    /// Ticks whose reference sample was not finite (the last voltage was held).
    pub faults: u64,
}

impl Pipeline {
    /// Checks the limits (finite, `u_min < 0 < u_max`, inside the DAC's span), the slew rate
    /// (`> 0`) and the period (`> 0`).
    pub fn new(mode: Mode, safety: Safety, dac: Dac, period_s: f64) -> Result<Self, ParameterError> {
        let Safety { u_min_v, u_max_v, slew_v_per_s } = safety;
        let span = dac.span_v();
        if !(u_min_v.is_finite() && u_max_v.is_finite() && u_min_v < 0.0 && u_max_v > 0.0) {
            return Err(ParameterError::Limits { u_min: u_min_v, u_max: u_max_v });
        }
        for (name, v) in [("u_min_v", u_min_v), ("u_max_v", u_max_v)] {
            if v.abs() > span {
                return Err(ParameterError::OutOfRange {
                    name,
                    value: v,
                    expected: "within the DAC span (gain × full scale)",
                });
            }
        }
        if slew_v_per_s.is_nan() || slew_v_per_s <= 0.0 {
            return Err(ParameterError::OutOfRange {
                name: "slew_v_per_s",
                value: slew_v_per_s,
                expected: "> 0 (inf: no limit)",
            });
        }
        if !(period_s > 0.0 && period_s.is_finite()) {
            return Err(ParameterError::OutOfRange { name: "period_s", value: period_s, expected: "finite and > 0" });
        }
        let limits = match &mode {
            Mode::Compensated(c) => Some((c.u_min(), c.u_max())),
            Mode::Full(c) => Some((c.u_min(), c.u_max())),
            _ => None,
        };
        if let Some((u_min, u_max)) = limits {
            if u_min < u_min_v || u_max > u_max_v {
                return Err(ParameterError::Limits { u_min, u_max });
            }
        }
        if let Mode::Uncompensated { dp } = mode {
            if !(dp > 0.0 && dp.is_finite()) {
                return Err(ParameterError::OutOfRange { name: "dp", value: dp, expected: "finite and > 0 µm/V" });
            }
        }
        Ok(Self { mode, safety, max_step_v: slew_v_per_s * period_s, dac, u_v: 0.0, clipped: 0, slewed: 0, faults: 0 })
    }

    /// The last voltage sent [V].
    pub fn u_v(&self) -> f64 {
        self.u_v
    }

    /// The DAC scaling.
    pub fn dac(&self) -> Dac {
        self.dac
    }

    /// The compensator, in compensated mode.
    pub fn compensator(&self) -> Option<&Compensator> {
        match &self.mode {
            Mode::Compensated(c) => Some(c),
            _ => None,
        }
    }

    /// How far ahead [s] a reference known in advance is sampled so that the output is on
    /// time: the complete compensator's delay, 0 otherwise.
    pub fn preview_s(&self) -> f64 {
        match &self.mode {
            Mode::Full(c) => c.delay_s(),
            _ => 0.0,
        }
    }

    /// One reference sample to one DAC code.
    #[inline]
    pub fn step(&mut self, reference: f64) -> Output {
        let (last, max) = (self.u_v, self.max_step_v);
        let mut fl = 0u8;
        let u = match &mut self.mode {
            Mode::Compensated(c) => {
                let mut slewed = false;
                let (u, f) = c.step_limited(reference, |u| {
                    let v = piezolin_core::slew_limited(last, u, max);
                    slewed = v != u;
                    v
                });
                fl |= Self::solver_flags(f, slewed);
                u
            }
            Mode::Full(c) => {
                // Every state (hysteresis, creep, lag, bending) advances with the slewed voltage.
                let mut slewed = false;
                let (u, f) = c.step_limited(reference, |u| {
                    let v = piezolin_core::slew_limited(last, u, max);
                    slewed = v != u;
                    v
                });
                fl |= Self::solver_flags(f, slewed);
                u
            }
            Mode::Uncompensated { dp } => Self::limit(reference / *dp, last, max, &self.safety, &mut fl),
            Mode::Voltage => Self::limit(reference, last, max, &self.safety, &mut fl),
        };
        self.count(fl);
        self.emit(u, fl)
    }

    fn solver_flags(f: StepFlags, slewed: bool) -> u8 {
        let mut fl = 0;
        if f.clipped {
            fl |= flags::CLIPPED;
        }
        if f.fault {
            fl |= flags::FAULT;
        }
        if slewed {
            fl |= flags::SLEWED;
        }
        fl
    }

    fn limit(u: f64, last: f64, max: f64, s: &Safety, fl: &mut u8) -> f64 {
        if !u.is_finite() {
            *fl |= flags::FAULT;
            return last;
        }
        let c = u.clamp(s.u_min_v, s.u_max_v);
        if c != u {
            *fl |= flags::CLIPPED;
        }
        let v = piezolin_core::slew_limited(last, c, max);
        if v != c {
            *fl |= flags::SLEWED;
        }
        v
    }

    fn count(&mut self, fl: u8) {
        self.clipped += u64::from(fl & flags::CLIPPED != 0);
        self.slewed += u64::from(fl & flags::SLEWED != 0);
        self.faults += u64::from(fl & flags::FAULT != 0);
    }

    /// A tick the loop skipped: nothing is sent and the actuator keeps the last voltage; the
    /// complete compensator's model advances with it ([`ModelCompensator::hold`]), its
    /// prefilter with `reference` (the tick's, previewed as a sent one would be; NaN: none).
    /// The hysteresis-only compensator needs nothing: a held voltage moves no hysteresis.
    pub fn hold(&mut self, reference: f64) {
        if let Mode::Full(c) = &mut self.mode {
            c.hold(reference);
        }
    }

    /// One tick of the safe-stop ramp: the voltage moves toward 0 V by at most `step_v`.
    pub fn ramp_step(&mut self, step_v: f64) -> Output {
        let u = self.u_v - self.u_v.clamp(-step_v, step_v);
        match &mut self.mode {
            Mode::Compensated(c) => c.apply(u),
            Mode::Full(c) => c.apply(u),
            _ => {}
        }
        self.emit(u, flags::RAMP)
    }

    fn emit(&mut self, u: f64, fl: u8) -> Output {
        self.u_v = u;
        Output { u_v: u, code: self.dac.code(u), flags: fl }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use piezolin_core::{BoucWen, BoucWenParams};

    fn comp() -> Compensator {
        Compensator::new(BoucWen::new(BoucWenParams::PAPER).unwrap(), -80.0, 80.0, false).unwrap()
    }

    fn safety(slew: f64) -> Safety {
        Safety { u_min_v: -80.0, u_max_v: 80.0, slew_v_per_s: slew }
    }

    #[test]
    fn compensated_tracks_and_codes() {
        let mut p = Pipeline::new(Mode::Compensated(comp()), safety(f64::INFINITY), Dac::default(), 1e-3).unwrap();
        let mut m = BoucWen::new(BoucWenParams::PAPER).unwrap();
        for k in 0..1000 {
            let r = 60.0 * (core::f64::consts::TAU * f64::from(k) / 1000.0).sin();
            let o = p.step(r);
            assert_eq!(o.flags, 0);
            assert!((m.step(o.u_v) - r).abs() < 1e-9);
            assert_eq!(o.code, Dac::default().code(o.u_v));
        }
    }

    #[test]
    fn safety_clamps_slews_and_holds_faults() {
        let mut p = Pipeline::new(Mode::Voltage, safety(1000.0), Dac::default(), 1e-3).unwrap();
        let o = p.step(50.0);
        assert_eq!((o.u_v, o.flags), (1.0, flags::SLEWED)); // 1000 V/s at 1 kHz: 1 V per tick
        let o = p.step(f64::NAN);
        assert_eq!((o.u_v, o.flags), (1.0, flags::FAULT));
        let mut p = Pipeline::new(Mode::Voltage, safety(f64::INFINITY), Dac::default(), 1e-3).unwrap();
        assert_eq!(p.step(120.0).u_v, 80.0);
        assert_eq!(p.clipped, 1);
    }

    #[test]
    fn compensator_state_follows_the_slewed_voltage() {
        let mut p = Pipeline::new(Mode::Compensated(comp()), safety(2000.0), Dac::default(), 1e-3).unwrap();
        let mut m = BoucWen::new(BoucWenParams::PAPER).unwrap();
        for _ in 0..10 {
            let o = p.step(40.0);
            m.step(o.u_v);
            let c = p.compensator().unwrap().model();
            assert_eq!(c.u(), o.u_v);
            assert!((c.h() - m.h()).abs() < 1e-12);
        }
        assert!(p.slewed > 0);
    }

    fn full_model(fs_hz: f64) -> piezolin_core::Model {
        use piezolin_core::{BendingMode, CreepMode, Model, ModelParams};
        let params = ModelParams {
            creep: vec![CreepMode { k_um_per_v: 0.048, tau_s: 5.0 }],
            lag_tau_s: Some(1e-3),
            bending: Some(BendingMode { freq_hz: 800.0, damping: 0.02 }),
            ..ModelParams::hysteresis_only(BoucWenParams::PAPER)
        };
        Model::new(params, fs_hz).unwrap()
    }

    #[test]
    fn full_model_state_follows_the_slewed_voltage() {
        // 10 V per tick at 10 kHz: a 60 µm step is slewed over several ticks; the model the
        // compensator holds must have seen exactly the voltages sent, or its hysteresis
        // remembers a peak that never happened.
        let model = full_model(1e4);
        let comp = ModelCompensator::new(&model, -80.0, 80.0, piezolin_core::PrefilterOptions::default()).unwrap();
        let mut p = Pipeline::new(Mode::Full(Box::new(comp)), safety(1e5), Dac::default(), 1e-4).unwrap();
        assert!(p.preview_s() > 0.0);
        let mut actuator = model;
        let mut y = 0.0;
        for k in 0..20_000 {
            let o = p.step(if k < 100 { 0.0 } else { 60.0 });
            y = actuator.step(o.u_v);
        }
        assert!(p.slewed > 0);
        assert!((y - 60.0).abs() < 1e-6, "{y}");
    }

    #[test]
    fn ramp_reaches_zero() {
        let mut p = Pipeline::new(Mode::Compensated(comp()), safety(f64::INFINITY), Dac::default(), 1e-3).unwrap();
        p.step(60.0);
        let mut n = 0;
        while p.u_v() != 0.0 {
            let o = p.ramp_step(0.4);
            assert_eq!(o.flags, flags::RAMP);
            n += 1;
        }
        assert!((100..200).contains(&n), "{n}");
        assert_eq!(p.compensator().unwrap().model().u(), 0.0);
    }

    /// The error `Pipeline::new` gives for these arguments (it must refuse them).
    fn refusal(mode: Mode, s: Safety, period_s: f64) -> ParameterError {
        Pipeline::new(mode, s, Dac::default(), period_s).expect_err("must be refused")
    }

    fn out_of_range(name: &'static str, value: f64, expected: &'static str) -> ParameterError {
        ParameterError::OutOfRange { name, value, expected }
    }

    #[test]
    fn bad_parameters_are_refused_naming_the_check() {
        let span = "within the DAC span (gain × full scale)";
        let limits = |u_min_v, u_max_v| Safety { u_min_v, u_max_v, slew_v_per_s: 1.0 };
        // Limits: finite, u_min < 0 < u_max, inside the DAC's ±100 V.
        assert_eq!(refusal(Mode::Voltage, limits(-120.0, 80.0), 1e-3), out_of_range("u_min_v", -120.0, span));
        assert_eq!(refusal(Mode::Voltage, limits(-80.0, 100.5), 1e-3), out_of_range("u_max_v", 100.5, span));
        for (lo, hi) in [(5.0, 80.0), (-80.0, -5.0), (0.0, 80.0), (f64::NEG_INFINITY, 80.0)] {
            assert_eq!(refusal(Mode::Voltage, limits(lo, hi), 1e-3), ParameterError::Limits { u_min: lo, u_max: hi });
        }
        assert!(matches!(refusal(Mode::Voltage, limits(f64::NAN, 80.0), 1e-3), ParameterError::Limits { .. }));
        // The span follows the DAC: ±100 V is inside a ±10 V × 12 V/V DAC.
        let wide = Dac::new(10.0, 12.0).unwrap();
        assert!(Pipeline::new(Mode::Voltage, limits(-100.0, 100.0), wide, 1e-3).is_ok());
        // Slew rate > 0 (inf allowed); period finite and > 0.
        let slew = "> 0 (inf: no limit)";
        assert_eq!(refusal(Mode::Voltage, safety(0.0), 1e-3), out_of_range("slew_v_per_s", 0.0, slew));
        assert_eq!(refusal(Mode::Voltage, safety(-5.0), 1e-3), out_of_range("slew_v_per_s", -5.0, slew));
        assert!(matches!(
            refusal(Mode::Voltage, safety(f64::NAN), 1e-3),
            ParameterError::OutOfRange { name: "slew_v_per_s", .. }
        ));
        for period in [0.0, -1e-3, f64::INFINITY] {
            assert_eq!(refusal(Mode::Voltage, safety(1.0), period), out_of_range("period_s", period, "finite and > 0"));
        }
        // dp finite and > 0.
        for dp in [-1.0, 0.0, f64::INFINITY] {
            assert_eq!(
                refusal(Mode::Uncompensated { dp }, safety(1.0), 1e-3),
                out_of_range("dp", dp, "finite and > 0 µm/V")
            );
        }
        // The compensator's own limits inside the safety limits.
        let c = Compensator::new(BoucWen::new(BoucWenParams::PAPER).unwrap(), -90.0, 80.0, false).unwrap();
        assert_eq!(
            refusal(Mode::Compensated(c), safety(1.0), 1e-3),
            ParameterError::Limits { u_min: -90.0, u_max: 80.0 }
        );
        let inner = Compensator::new(BoucWen::new(BoucWenParams::PAPER).unwrap(), -60.0, 60.0, false).unwrap();
        assert!(Pipeline::new(Mode::Compensated(inner), safety(1.0), Dac::default(), 1e-3).is_ok());
        // The same for the complete compensator.
        let model = full_model(1e4);
        let opts = piezolin_core::PrefilterOptions::default();
        let wide = ModelCompensator::new(&model, -80.0, 85.0, opts).unwrap();
        assert_eq!(
            refusal(Mode::Full(Box::new(wide)), safety(1.0), 1e-4),
            ParameterError::Limits { u_min: -80.0, u_max: 85.0 }
        );
        let inner = ModelCompensator::new(&model, -60.0, 60.0, opts).unwrap();
        assert!(Pipeline::new(Mode::Full(Box::new(inner)), safety(1.0), Dac::default(), 1e-4).is_ok());
    }
}
