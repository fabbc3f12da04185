//! The simulated amplifier-and-cantilever plant that stands in for the hardware.
//!
//! ```text
//! DAC code ─▶ HV amplifier ─▶ cantilever ─────────────────────────────────▶ sensor
//!  (int16,     (gain, first-     the core's Model with the true parameters:
//!   ZOH)        order lag,       y = e^(−s·Td)·D(s)·[S(φ(U)) + Σ creep_i(s)·dp·U], (noise,
//!               slew limit,      S any hysteresis family, φ the field-        offset,
//!               rails,           dependent gain, D = first-order lag ·        resolution)
//!               watchdog)        optional bending mode, Td the dead time,
//!                                discretized exactly (ZOH) per step
//! ```
//!
//! Seeded and deterministic. Each step holds the input over the step (zero-order hold); the
//! linear parts are piezolin-core's blocks ([`piezolin_core::Lag`], [`piezolin_core::Creep`],
//! [`piezolin_core::Bending`], inside a [`piezolin_core::Model`]) with their exact ZOH
//! discretization for the step's length, recomputed only when the length changes. The dead
//! time is the core model's too, exact for steps of varying length (it keeps each step's
//! length and reads the output `Td` earlier inside the step that holds it).

use piezolin_core::rng::Rng;
pub use piezolin_core::BendingMode;
use piezolin_core::{
    BoucWenParams, Dac, Hysteresis, HysteresisParams, InputMap, Lag, Model, ModelParams, ParameterError,
};

/// A slow first-order creep mode relative to the piezo coefficient: adds `gain · dp·U` with
/// time constant `tau_s`, i.e. the core's [`piezolin_core::CreepMode`] with `k = gain·dp`
/// ([`HysteresisParams::dp`]).
/// # Example
/// ```
/// use piezolin_core::{BoucWenParams, Dac};
/// use piezolin_sim::{Plant, PlantParams, RelativeCreep};
///
/// // A linear cantilever (A = 0) with one 5 % creep mode of 1 s, fed 50 V from t = 0.
/// let p = PlantParams {
///     model: BoucWenParams { a: 0.0, ..BoucWenParams::PAPER }.into(),
///     creep: vec![RelativeCreep { gain: 0.05, tau_s: 1.0 }],
///     ..PlantParams::ideal()
/// };
/// let mut plant = Plant::new(p)?;
/// plant.enable(true);
/// plant.set_code(Dac::default().code(50.0));
/// let at_once = plant.advance(0.001);
/// let mut later = at_once;
/// for _ in 0..299 {
///     later = plant.advance(0.001); // 0.3 s in all, under the 0.5 s watchdog
/// }
/// let dp_u = 1.6 * Dac::default().volts(Dac::default().code(50.0));
/// assert!((later - dp_u * (1.0 + 0.05 * (1.0 - (-0.3f64).exp()))).abs() < 1e-9);
/// assert!(later > at_once);
/// # Ok::<(), piezolin_core::ParameterError>(())
/// ```
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RelativeCreep {
    /// Fraction of `dp·U` the mode adds at steady state (dimensionless, `≥ 0`).
    pub gain: f64,
    /// Time constant [s], `> 0`.
    pub tau_s: f64,
}

/// Everything that defines a plant. [`PlantParams::default`] is the default plant of
/// docs/design.md §5; each default says where it comes from.
/// # Example
/// ```
/// use piezolin_core::BoucWenParams;
/// use piezolin_sim::PlantParams;
///
/// let p = PlantParams::default();
/// assert_eq!(p.model, BoucWenParams::PAPER.into());
/// assert_eq!((p.lag_tau_s, p.noise_um, p.amp_limit_v), (1e-3, 0.010, 100.0));
/// assert!(p.validate().is_ok());
/// let bad = PlantParams { lag_tau_s: -1.0, ..p };
/// assert!(bad.validate().unwrap_err().to_string().starts_with("lag_tau_s"));
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct PlantParams {
    /// DAC scaling (default ±10 V full scale, amplifier gain 10 V/V: docs/design.md §4).
    pub dac: Dac,
    /// Amplifier small-signal bandwidth [Hz] (default 5 kHz: an estimate for a lab HV
    /// amplifier driving a small piezo; `inf` = ideal).
    pub amp_bandwidth_hz: f64,
    /// Amplifier slew-rate limit [V/s] (default 1e5 V/s = 0.1 V/µs: an estimate; `inf` = none).
    pub amp_slew_v_per_s: f64,
    /// Amplifier output rails [V] (default 100 V: ±10 V × 10 V/V, docs/design.md §4).
    pub amp_limit_v: f64,
    /// The actuator's safe voltage [V]: beyond it (by more than one DAC code step) the plant
    /// flags over-voltage (default 80 V, the actuator limit of docs/design.md §4).
    pub overvoltage_v: f64,
    /// Setpoint watchdog [s]: without a setpoint for this long the amplifier ramps to 0 V
    /// (default 0.5 s: an estimate; generous, since the simulated plant shares a preempted VM
    /// with the daemon and a stall of its own process looks like a setpoint gap).
    pub watchdog_s: f64,
    /// Ramp rate of the watchdog's return to 0 V [V/s] (default 400 V/s: 80 V in 0.2 s, estimate).
    pub watchdog_ramp_v_per_s: f64,
    /// The cantilever's *true* hysteresis, any family (default: the seed paper's identified
    /// Bouc-Wen parameters). It must stay bounded for voltages within the rails.
    pub model: HysteresisParams,
    /// The field-dependent gain in front of the hysteresis (default none: the paper's actuator
    /// has a constant `dp`). It must rise over the rails.
    pub input_map: Option<InputMap>,
    /// Creep modes (default [`PlantParams::creep_law`]: 1.5 %/decade from 10 ms to 10⁴ s, in
    /// the 1–2 %/decade that vendors state for the logarithmic creep law).
    pub creep: Vec<RelativeCreep>,
    /// First-order lag of the linear dynamics [s] (default 1 ms: identified for this actuator
    /// family, docs/design.md §1; 0 = none).
    pub lag_tau_s: f64,
    /// Optional bending mode in series with the lag (default none; the family's first mode is
    /// in the kHz range).
    pub bending: Option<BendingMode>,
    /// Dead time [s], finite and `≥ 0` (default 0): the DAC update, the amplifier, the sensor's
    /// filters and the bus delay the reading by this much (a pure delay at the cantilever's
    /// output, exact for the plant's steps of varying length).
    pub dead_time_s: f64,
    /// Sensor noise [µm RMS] (default 10 nm: docs/design.md §5).
    pub noise_um: f64,
    /// Sensor offset [µm] (default 0).
    pub offset_um: f64,
    /// Sensor resolution [µm] (default 1 nm, the protocol's unit; 0 = continuous).
    pub resolution_um: f64,
    /// Noise seed (default 1): the same seed gives the same readings.
    pub seed: u64,
}

impl Default for PlantParams {
    fn default() -> Self {
        Self {
            dac: Dac::default(),
            amp_bandwidth_hz: 5000.0,
            amp_slew_v_per_s: 1e5,
            amp_limit_v: 100.0,
            overvoltage_v: 80.0,
            watchdog_s: 0.5,
            watchdog_ramp_v_per_s: 400.0,
            model: BoucWenParams::PAPER.into(),
            input_map: None,
            creep: Self::creep_law(0.015),
            lag_tau_s: 1e-3,
            bending: None,
            dead_time_s: 0.0,
            noise_um: 0.010,
            offset_um: 0.0,
            resolution_um: 0.001,
            seed: 1,
        }
    }
}

impl PlantParams {
    /// The logarithmic creep law `y(t) = y₀·[1 + γ·log10(t/t₀)]` with `γ = per_decade` from
    /// about 10 ms to 10⁴ s, as a Prony series: one mode per third of a decade, each adding
    /// `γ/3`. The time constants start at 12.5 ms, off the decades on purpose: an
    /// identification grid on the decades must not find the true modes by coincidence.
    ///
    /// ```
    /// let law = piezolin_sim::PlantParams::creep_law(0.015);
    /// assert_eq!(law.len(), 19);
    /// assert!((law.iter().map(|m| m.gain).sum::<f64>() - 19.0 * 0.005).abs() < 1e-12);
    /// ```
    pub fn creep_law(per_decade: f64) -> Vec<RelativeCreep> {
        (0..19)
            .map(|i| RelativeCreep { gain: per_decade / 3.0, tau_s: 0.0125 * 10f64.powf(f64::from(i) / 3.0) })
            .collect()
    }

    /// An ideal chain: no amplifier dynamics, no creep, no linear dynamics, no sensor noise or
    /// quantization. Only the DAC quantization and the hysteresis remain.
    pub fn ideal() -> Self {
        Self {
            amp_bandwidth_hz: f64::INFINITY,
            amp_slew_v_per_s: f64::INFINITY,
            creep: Vec::new(),
            lag_tau_s: 0.0,
            bending: None,
            noise_um: 0.0,
            resolution_um: 0.0,
            ..Self::default()
        }
    }

    /// Checks every value; errors name the parameter (the hysteresis's, the input map's, or
    /// the condition that keeps the hysteresis bounded and the map rising within the rails).
    pub fn validate(&self) -> Result<(), ParameterError> {
        let pos = |name: &'static str, v: f64, inf_ok: bool| {
            if v > 0.0 && (v.is_finite() || inf_ok) {
                Ok(())
            } else {
                Err(ParameterError::OutOfRange {
                    name,
                    value: v,
                    expected: if inf_ok { "> 0 (inf allowed)" } else { "finite and > 0" },
                })
            }
        };
        let nonneg = |name: &'static str, v: f64| {
            if v >= 0.0 && v.is_finite() {
                Ok(())
            } else {
                Err(ParameterError::OutOfRange { name, value: v, expected: "finite and >= 0" })
            }
        };
        Dac::new(self.dac.full_scale_v, self.dac.gain)?;
        pos("amp_bandwidth_hz", self.amp_bandwidth_hz, true)?;
        pos("amp_slew_v_per_s", self.amp_slew_v_per_s, true)?;
        pos("amp_limit_v", self.amp_limit_v, false)?;
        pos("overvoltage_v", self.overvoltage_v, false)?;
        pos("watchdog_s", self.watchdog_s, true)?;
        pos("watchdog_ramp_v_per_s", self.watchdog_ramp_v_per_s, false)?;
        Hysteresis::new(&self.model, self.input_map, (-self.amp_limit_v, self.amp_limit_v))?;
        for m in &self.creep {
            nonneg("creep.gain", m.gain)?;
            pos("creep.tau_s", m.tau_s, false)?;
        }
        nonneg("lag_tau_s", self.lag_tau_s)?;
        if let Some(b) = self.bending {
            b.validate()?;
        }
        nonneg("dead_time_s", self.dead_time_s)?;
        nonneg("noise_um", self.noise_um)?;
        if !self.offset_um.is_finite() {
            return Err(ParameterError::NotFinite { name: "offset_um", value: self.offset_um });
        }
        nonneg("resolution_um", self.resolution_um)
    }

    /// The cantilever as the core's model: creep gains as `k = gain·dp` [µm/V], valid within
    /// the rails.
    pub fn cantilever(&self) -> ModelParams {
        let dp = self.model.dp();
        ModelParams {
            hysteresis: self.model.clone(),
            input_map: self.input_map,
            creep: self
                .creep
                .iter()
                .map(|m| piezolin_core::CreepMode { k_um_per_v: m.gain * dp, tau_s: m.tau_s })
                .collect(),
            lag_tau_s: Some(self.lag_tau_s),
            bending: self.bending,
            dead_time_s: self.dead_time_s,
            voltage_range_v: (-self.amp_limit_v, self.amp_limit_v),
        }
    }
}

/// What the amplifier reports about itself (the monitor frame's status bits).
/// # Example
/// ```
/// use piezolin_sim::Status;
///
/// let s = Status { enabled: true, overvoltage: true, ..Status::default() };
/// assert_eq!(s.bits(), 0b0101);
/// assert_eq!(Status::default().bits(), 0);
/// ```
#[allow(clippy::struct_excessive_bools)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Status {
    /// Started (NMT operational): follows setpoints. Otherwise it holds 0 V.
    pub enabled: bool,
    /// The output is at a rail.
    pub saturated: bool,
    /// The output exceeds the actuator's safe voltage.
    pub overvoltage: bool,
    /// Setpoints stopped for the watchdog time: ramping to 0 V.
    pub watchdog: bool,
}

impl Status {
    /// Status bits as sent in the monitor frame: bit 0 enabled, 1 saturated, 2 over-voltage,
    /// 3 watchdog.
    pub fn bits(self) -> u8 {
        u8::from(self.enabled)
            | u8::from(self.saturated) << 1
            | u8::from(self.overvoltage) << 2
            | u8::from(self.watchdog) << 3
    }
}

/// The plant with its state.
/// # Example
/// ```
/// use piezolin_core::{BoucWen, BoucWenParams, Dac};
/// use piezolin_sim::{Plant, PlantParams};
///
/// // The ideal plant is the true model fed the DAC-quantized voltage.
/// let mut plant = Plant::new(PlantParams::ideal())?;
/// let u: Vec<f64> = (0..1000).map(|k| 80.0 * (core::f64::consts::TAU * f64::from(k) / 1000.0).sin()).collect();
/// let mut y = vec![0.0; u.len()];
/// plant.run_into(&u, 1000.0, &mut y);
/// let (dac, mut m) = (Dac::default(), BoucWen::new(BoucWenParams::PAPER)?);
/// for (&uk, &yk) in u.iter().zip(&y) {
///     assert!((yk - m.step(dac.volts(dac.code(uk)))).abs() < 1e-9);
/// }
/// // Not started, the amplifier holds 0 V whatever it is sent.
/// let mut idle = Plant::new(PlantParams::default())?;
/// idle.set_code(dac.code(40.0));
/// idle.advance(0.01);
/// assert_eq!(idle.voltage_v(), 0.0);
/// assert!(!idle.status().enabled);
/// # Ok::<(), piezolin_core::ParameterError>(())
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct Plant {
    p: PlantParams,
    cantilever: Model,
    /// The amplifier's bandwidth as a first-order lag on the command [V].
    amp: Lag,
    /// The step length the blocks are discretized for [s].
    dt_s: f64,
    code: i16,
    enabled: bool,
    since_setpoint_s: f64,
    watchdog: bool,
    /// Command after the watchdog's override [V].
    command_v: f64,
    amp_v: f64,
    y_true: f64,
    rng: Rng,
    time_s: f64,
}

impl Plant {
    /// A plant at rest: 0 V, not enabled.
    pub fn new(p: PlantParams) -> Result<Self, ParameterError> {
        p.validate()?;
        // Discretized for 1 ms until the first step says its length.
        let dt_s = 1e-3;
        let cantilever = Model::new(p.cantilever(), 1.0 / dt_s)?;
        let amp = Lag::new(1.0 / (std::f64::consts::TAU * p.amp_bandwidth_hz), dt_s)?;
        Ok(Self {
            rng: Rng::new(p.seed),
            cantilever,
            amp,
            dt_s,
            code: 0,
            enabled: false,
            since_setpoint_s: 0.0,
            watchdog: false,
            command_v: 0.0,
            amp_v: 0.0,
            y_true: 0.0,
            time_s: 0.0,
            p,
        })
    }

    /// The parameters the plant was built with.
    pub fn params(&self) -> &PlantParams {
        &self.p
    }

    /// NMT start (`true`) or stop (`false`). Stopped, the amplifier holds 0 V.
    pub fn enable(&mut self, on: bool) {
        self.enabled = on;
        self.since_setpoint_s = 0.0;
        self.watchdog = false;
    }

    /// A new setpoint code; restarts the watchdog.
    pub fn set_code(&mut self, code: i16) {
        self.code = code;
        self.since_setpoint_s = 0.0;
        self.watchdog = false;
    }

    /// The amplifier's output [V].
    pub fn voltage_v(&self) -> f64 {
        self.amp_v
    }

    /// The cantilever's true displacement [µm], before the sensor's noise, offset and
    /// resolution (and after the dead time: as the sensor sees it).
    pub fn y_true_um(&self) -> f64 {
        self.y_true
    }

    /// Simulated time [s].
    pub fn time_s(&self) -> f64 {
        self.time_s
    }

    /// The amplifier's status now: enabled, at a rail, over the actuator's safe voltage
    /// (by more than one DAC code step), watchdog ramp.
    pub fn status(&self) -> Status {
        Status {
            enabled: self.enabled,
            saturated: self.amp_v.abs() >= self.p.amp_limit_v,
            // One code step of tolerance: a setpoint at the limit may round just past it.
            overvoltage: self.amp_v.abs() > self.p.overvoltage_v + self.p.dac.lsb_v(),
            watchdog: self.watchdog,
        }
    }

    /// Re-discretizes the linear blocks for steps of `dt` [s] (finite, `> 0`).
    fn set_step(&mut self, dt: f64) {
        if self.dt_s != dt {
            self.cantilever.set_period(dt).expect("dt is finite and > 0");
            self.amp.set_period(dt).expect("dt is finite and > 0");
            self.dt_s = dt;
        }
    }

    /// Advances by `dt_s` [s] holding the current setpoint; returns the sensor reading [µm].
    /// A non-positive or non-finite `dt_s` advances nothing.
    pub fn advance(&mut self, dt_s: f64) -> f64 {
        if dt_s > 0.0 && dt_s.is_finite() {
            self.integrate(dt_s);
        }
        self.measure()
    }

    fn integrate(&mut self, dt: f64) {
        self.set_step(dt);
        self.time_s += dt;
        // Amplifier command: the setpoint while enabled and fed; otherwise a ramp to 0 V.
        self.since_setpoint_s += dt;
        if self.enabled && self.since_setpoint_s > self.p.watchdog_s {
            self.watchdog = true;
        }
        let target = if self.enabled && !self.watchdog {
            self.p.dac.volts(self.code)
        } else {
            let step = self.p.watchdog_ramp_v_per_s * dt;
            self.command_v - self.command_v.clamp(-step, step)
        };
        self.command_v = target;
        let mut v = self.amp.step(target);
        let slew = self.p.amp_slew_v_per_s * dt;
        v = self.amp_v + (v - self.amp_v).clamp(-slew, slew);
        self.amp_v = v.clamp(-self.p.amp_limit_v, self.p.amp_limit_v);
        self.amp.set_output(self.amp_v);
        self.y_true = self.cantilever.step(self.amp_v);
    }

    fn measure(&mut self) -> f64 {
        let noise = if self.p.noise_um > 0.0 { self.p.noise_um * self.rng.gaussian() } else { 0.0 };
        let y = self.y_true + self.p.offset_um + noise;
        if self.p.resolution_um > 0.0 {
            f64::round(y / self.p.resolution_um) * self.p.resolution_um
        } else {
            y
        }
    }

    /// Offline run: enables the plant, feeds each voltage [V] as a DAC code for one sample
    /// period `1/fs_hz`, writes the sensor readings [µm] at the end of each period into `y`.
    pub fn run_into(&mut self, u_v: &[f64], fs_hz: f64, y: &mut [f64]) {
        if !self.enabled {
            self.enable(true);
        }
        let dt = 1.0 / fs_hz;
        for (yk, &uk) in y.iter_mut().zip(u_v) {
            self.set_code(self.p.dac.code(uk));
            *yk = self.advance(dt);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::sine;
    use piezolin_core::BoucWen;

    /// Amplitude and phase [rad] of the response `y` to the unit-phase sine `u` at `f`, over
    /// the last half (past the start-up transient), by the shared metrics.
    fn response(u: &[f64], y: &[f64], f: f64, fs: f64) -> (f64, f64) {
        let per = (fs / f).round() as usize;
        let start = y.len() - (y.len() / 2 / per) * per;
        let (u, y) = (&u[start..], &y[start..]);
        let amp_u = f64::sqrt(2.0 * u.iter().map(|v| v * v).sum::<f64>() / u.len() as f64);
        let g = piezolin_core::metrics::gain(u, y, fs, f).unwrap();
        let lag = piezolin_core::metrics::phase_lag_deg(u, y, fs, f).unwrap();
        (g * amp_u, -lag.to_radians())
    }

    #[test]
    fn ideal_plant_is_the_model_through_the_dac() {
        let mut plant = Plant::new(PlantParams::ideal()).unwrap();
        let u = sine(80.0, 0.1, 1000.0, 20_000);
        let mut y = vec![0.0; u.len()];
        plant.run_into(&u, 1000.0, &mut y);
        let mut m = BoucWen::new(BoucWenParams::PAPER).unwrap();
        let dac = Dac::default();
        let lsb_um = dac.lsb_v() * (1.6 + 0.9);
        for (k, (&uk, &yk)) in u.iter().zip(&y).enumerate() {
            // Exactly the model fed the quantized voltage; within quantization of the ideal.
            let exact = m.step(dac.volts(dac.code(uk)));
            assert!((yk - exact).abs() < 1e-9, "{k}");
        }
        let mut ideal = BoucWen::new(BoucWenParams::PAPER).unwrap();
        let worst = u.iter().zip(&y).map(|(&uk, &yk)| (ideal.step(uk) - yk).abs()).fold(0.0, f64::max);
        assert!(worst <= lsb_um, "{worst} vs {lsb_um}");
    }

    fn linear_only(lag: f64, bending: Option<BendingMode>) -> PlantParams {
        PlantParams {
            model: BoucWenParams { dp: 1.0, a: 0.0, b: 0.01, gamma: 0.0, n: 1.0 }.into(),
            lag_tau_s: lag,
            bending,
            dac: Dac { full_scale_v: 10.0, gain: 10.0 },
            ..PlantParams::ideal()
        }
    }

    #[test]
    fn lag_matches_its_frequency_response() {
        let fs = 100_000.0;
        for f in [50.0, 160.0, 1000.0] {
            let mut plant = Plant::new(linear_only(1e-3, None)).unwrap();
            let u = sine(50.0, f, fs, (fs / f * 20.0) as usize);
            let mut y = vec![0.0; u.len()];
            plant.run_into(&u, fs, &mut y);
            let (amp, ph) = response(&u, &y, f, fs);
            let wt = std::f64::consts::TAU * f * 1e-3;
            let want_amp = 50.0 / f64::sqrt(1.0 + wt * wt);
            // Readings come at the end of each hold (one sample early) and the hold itself
            // delays by half a sample: a net lead of half a sample.
            let want_ph = -f64::atan2(wt, 1.0) + std::f64::consts::PI * f / fs;
            assert!((amp / want_amp - 1.0).abs() < 2e-3, "{f}: {amp} vs {want_amp}");
            assert!((ph - want_ph).abs() < 1e-3, "{f}: {ph} vs {want_ph}");
        }
    }

    #[test]
    fn bending_mode_matches_its_frequency_response() {
        let fs = 200_000.0;
        let mode = BendingMode { freq_hz: 2000.0, damping: 0.05 };
        for f in [500.0, 2000.0, 4000.0] {
            let mut plant = Plant::new(linear_only(0.0, Some(mode))).unwrap();
            let u = sine(10.0, f, fs, (fs / f * 200.0) as usize);
            let mut y = vec![0.0; u.len()];
            plant.run_into(&u, fs, &mut y);
            let (amp, _) = response(&u, &y, f, fs);
            let r = f / mode.freq_hz;
            let want =
                10.0 / f64::sqrt((1.0 - r * r) * (1.0 - r * r) + (2.0 * mode.damping * r) * (2.0 * mode.damping * r));
            assert!((amp / want - 1.0).abs() < 0.02, "{f}: {amp} vs {want}");
        }
    }

    #[test]
    fn creep_step_response_has_its_time_constants() {
        let p = PlantParams {
            creep: vec![RelativeCreep { gain: 0.03, tau_s: 5.0 }, RelativeCreep { gain: 0.02, tau_s: 50.0 }],
            model: BoucWenParams { dp: 1.0, a: 0.0, b: 0.01, gamma: 0.0, n: 1.0 }.into(),
            watchdog_s: f64::INFINITY,
            ..PlantParams::ideal()
        };
        let mut plant = Plant::new(p).unwrap();
        plant.enable(true);
        plant.set_code(Dac::default().code(50.0));
        let v = Dac::default().volts(Dac::default().code(50.0));
        let fs = 100.0;
        for k in 1..=20_000 {
            let y = plant.advance(1.0 / fs);
            let t = f64::from(k) / fs;
            let want = v * (1.0 + 0.03 * (1.0 - f64::exp(-t / 5.0)) + 0.02 * (1.0 - f64::exp(-t / 50.0)));
            assert!((y - want).abs() < 1e-9 * want, "t={t}: {y} vs {want}");
        }
    }

    #[test]
    fn watchdog_ramps_to_zero_and_disabled_holds_zero() {
        let mut plant = Plant::new(PlantParams { watchdog_s: 0.05, ..PlantParams::ideal() }).unwrap();
        plant.set_code(Dac::default().code(40.0));
        plant.advance(0.01);
        assert_eq!(plant.voltage_v(), 0.0, "holds 0 V until started");
        plant.enable(true);
        plant.set_code(Dac::default().code(40.0));
        plant.advance(0.001);
        assert!((plant.voltage_v() - 40.0).abs() < 0.01);
        // No further setpoints: after 50 ms the watchdog ramps at 400 V/s.
        for _ in 0..48 {
            plant.advance(0.001);
        }
        assert!(!plant.status().watchdog && (plant.voltage_v() - 40.0).abs() < 0.01);
        // A ramp at 400 V/s, 0.4 V per 1 ms step, not a jump: 40 V takes 100 steps.
        let mut last = plant.voltage_v();
        let mut ramp_steps = 0;
        for _ in 0..200 {
            plant.advance(0.001);
            let v = plant.voltage_v();
            let drop = last - v;
            assert!((0.0..=0.4 + 1e-9).contains(&drop), "dropped {drop} V in 1 ms (400 V/s is 0.4 V)");
            if v > 0.0 {
                assert!((drop - 0.4).abs() < 1e-9 || ramp_steps == 0, "{drop} V: the ramp is steady");
            }
            ramp_steps += usize::from(drop > 0.0);
            last = v;
        }
        assert!(plant.status().watchdog);
        assert_eq!(plant.voltage_v(), 0.0);
        assert!((100..=101).contains(&ramp_steps), "{ramp_steps} ms from 40 V to 0 V");
    }

    #[test]
    fn amplifier_follows_its_bandwidth_for_small_steps() {
        // 5 kHz: τ = 1/(2π·5 kHz) ≈ 31.8 µs; a 1 V step reaches 1 − 1/e of it one τ later.
        let p = PlantParams { amp_bandwidth_hz: 5000.0, ..PlantParams::ideal() };
        let tau_s = 1.0 / (std::f64::consts::TAU * 5000.0);
        let mut plant = Plant::new(p).unwrap();
        plant.enable(true);
        let code = Dac::default().code(1.0);
        plant.set_code(code);
        let target = Dac::default().volts(code);
        let n = 100;
        for _ in 0..n {
            plant.advance(tau_s / f64::from(n));
        }
        let frac = plant.voltage_v() / target;
        assert!((frac - (1.0 - (-1.0f64).exp())).abs() < 1e-3, "{frac} of the step after one τ");
        for _ in 0..10 {
            plant.advance(tau_s);
        }
        assert!((plant.voltage_v() / target - 1.0).abs() < 1e-4, "settled after 11 τ");
    }

    #[test]
    fn amplifier_slews_large_steps_at_its_rate() {
        // 1e5 V/s: 1 V per 10 µs step, so 0 → 50 V takes 50 steps (0.5 ms).
        let p = PlantParams { amp_slew_v_per_s: 1e5, ..PlantParams::ideal() };
        let mut plant = Plant::new(p).unwrap();
        plant.enable(true);
        let code = Dac::default().code(50.0);
        plant.set_code(code);
        for k in 1..=49 {
            plant.advance(1e-5);
            assert!((plant.voltage_v() - f64::from(k)).abs() < 1e-9, "step {k}: {} V", plant.voltage_v());
        }
        plant.advance(1e-5);
        plant.advance(1e-5);
        assert_eq!(plant.voltage_v(), Dac::default().volts(code), "there, and no overshoot");
        // The cantilever sees the slewed voltage: after 10 µs, as 1 V, not 50 V.
        let mut ideal = Plant::new(PlantParams::ideal()).unwrap();
        ideal.enable(true);
        let mut slewed = Plant::new(PlantParams { amp_slew_v_per_s: 1e5, ..PlantParams::ideal() }).unwrap();
        slewed.enable(true);
        slewed.set_code(code);
        ideal.set_code(Dac::default().code(1.0));
        let (a, b) = (slewed.advance(1e-5), ideal.advance(1e-5));
        assert!((a - b).abs() < 0.01, "{a} µm vs {b} µm");
    }

    #[test]
    fn saturation_and_overvoltage_are_reported() {
        let mut plant = Plant::new(PlantParams { amp_limit_v: 60.0, ..PlantParams::ideal() }).unwrap();
        plant.enable(true);
        plant.set_code(Dac::default().code(90.0));
        plant.advance(0.001);
        assert_eq!(plant.voltage_v(), 60.0);
        assert!(plant.status().saturated && !plant.status().overvoltage);
        let mut plant = Plant::new(PlantParams::ideal()).unwrap();
        plant.enable(true);
        plant.set_code(Dac::default().code(90.0));
        plant.advance(0.001);
        assert!(plant.status().overvoltage && !plant.status().saturated);
        assert_eq!(plant.status().bits(), 0b0101);
    }

    #[test]
    fn seeded_noise_is_deterministic_with_the_right_level() {
        let run = |seed| {
            let mut plant = Plant::new(PlantParams { seed, ..PlantParams::default() }).unwrap();
            let u = vec![0.0; 20_000];
            let mut y = vec![0.0; u.len()];
            plant.run_into(&u, 1000.0, &mut y);
            y
        };
        let (a, b, c) = (run(3), run(3), run(4));
        assert_eq!(a, b);
        assert_ne!(a, c);
        let rms = f64::sqrt(a.iter().map(|v| v * v).sum::<f64>() / a.len() as f64);
        assert!((rms - 0.010).abs() < 0.0005, "{rms}");
        assert!(a.iter().all(|v| (v / 0.001 - f64::round(v / 0.001)).abs() < 1e-6));
    }

    #[test]
    fn core_identification_recovers_the_plants_cantilever() {
        // The core's Model has the plant's structure: identified on a record of the default
        // plant (sensor noise, DAC, amplifier bandwidth and slew limit) with an 800 Hz bending
        // mode, it recovers the cantilever. The dynamics come from a small step the amplifier
        // does not slew (8 V; it slews 10 V per 0.1 ms sample). Two creep modes on the
        // identification's grid: the test is about the structure, not the creep law's grid.
        let fs = 10_000.0;
        let p = PlantParams {
            bending: Some(BendingMode { freq_hz: 800.0, damping: 0.02 }),
            creep: vec![RelativeCreep { gain: 0.03, tau_s: 5.0 }, RelativeCreep { gain: 0.02, tau_s: 50.0 }],
            ..PlantParams::default()
        };
        let mut u = vec![0.0; 4000];
        u.extend((0..10_000).map(|k| 70.0 * (std::f64::consts::TAU * f64::from(k) / fs).sin()));
        u.extend(vec![0.0; 6000]);
        u.extend(vec![8.0; 3000]);
        u.extend(vec![0.0; 3000]);
        for level in [60.0, -40.0] {
            u.extend(vec![level; 60_000]);
        }
        let mut plant = Plant::new(p.clone()).unwrap();
        let mut y = vec![0.0; u.len()];
        plant.run_into(&u, fs, &mut y);
        let dac = p.dac;
        let applied: Vec<f64> = u.iter().map(|&v| dac.volts(dac.code(v))).collect();
        let opts = piezolin_core::ModelIdentifyOptions {
            creep_taus_s: vec![5.0, 50.0],
            bending: true,
            step_max_v: 10.0,
            min_hold_s: 5.0,
            ..piezolin_core::ModelIdentifyOptions::new(fs)
        };
        let fit = piezolin_core::identify_model(&applied, &y, &opts).unwrap();
        let rel = |a: f64, b: f64| (a - b).abs() / b.abs();
        let want = p.cantilever();
        for (got, want) in fit.model.creep.iter().zip(&want.creep) {
            assert!(rel(got.k_um_per_v, want.k_um_per_v) < 0.01, "{:?}", fit.model.creep);
        }
        // The amplifier's 5 kHz bandwidth (32 µs) adds to the 1 ms lag.
        assert!(rel(fit.model.lag_tau_s.unwrap(), 1e-3) < 0.01, "{:?}", fit.model.lag_tau_s);
        let b = fit.model.bending.unwrap();
        assert!(rel(b.freq_hz, 800.0) < 0.01 && rel(b.damping, 0.02) < 0.01, "{b:?}");
        let (h, t) = (fit.model.hysteresis.bouc_wen().unwrap(), p.model.bouc_wen().unwrap());
        for (a, b) in [(h.dp, t.dp), (h.a, t.a), (h.b, t.b), (h.gamma, t.gamma)] {
            assert!(rel(a, b) < 0.01, "{h:?}");
        }
    }

    #[test]
    fn hysteresis_only_identification_of_the_default_plant_says_how_far_creep_and_lag_move_it() {
        // The demo's identification: an 80 V sine, 3 periods at 1 kHz, on the default plant
        // (the logarithmic creep law, 1.5 %/decade over 19 modes from 12.5 ms; 1 ms lag, 5 kHz
        // amplifier, 10 nm noise), fitted with the static Bouc-Wen model, which has no creep or
        // lag. The creep the model cannot represent goes into dp and A (up) and Γ (down); with
        // modes from 12.5 ms on, even a 1 Hz sine sees much of it. Measured (seeded): at 0.1 Hz
        // dp +7.1 %, A +6.6 %, B +0.9 %, Γ −12.3 %, RMSE 0.19 µm; at 1 Hz dp +6.4 %, A +8.2 %,
        // B +0.4 %, Γ −13.7 %, RMSE 0.23 µm. The bounds leave room for a changed seed or
        // solver, not for a fit that ignores the data.
        struct Want {
            f_hz: f64,
            dp: (f64, f64),
            a: (f64, f64),
            b: (f64, f64),
            gamma: (f64, f64),
            rmse_um: f64,
        }
        let fs = 1000.0;
        for w in [
            Want {
                f_hz: 0.1,
                dp: (0.05, 0.09),
                a: (0.045, 0.085),
                b: (-0.01, 0.025),
                gamma: (-0.17, -0.08),
                rmse_um: 0.25,
            },
            Want {
                f_hz: 1.0,
                dp: (0.045, 0.08),
                a: (0.06, 0.10),
                b: (-0.01, 0.02),
                gamma: (-0.18, -0.09),
                rmse_um: 0.3,
            },
        ] {
            let n = (3.0 * fs / w.f_hz) as usize;
            let u: Vec<f64> = (0..n).map(|k| 80.0 * (std::f64::consts::TAU * w.f_hz * k as f64 / fs).sin()).collect();
            let mut plant = Plant::new(PlantParams::default()).unwrap();
            let mut y = vec![0.0; n];
            plant.run_into(&u, fs, &mut y);
            let dac = PlantParams::default().dac;
            let applied: Vec<f64> = u.iter().map(|&v| dac.volts(dac.code(v))).collect();
            let fit = piezolin_core::identify(&applied, &y, &piezolin_core::IdentifyOptions::default()).unwrap();
            let (h, t) = (fit.params, BoucWenParams::PAPER);
            let f = w.f_hz;
            for (name, got, want, (lo, hi)) in [
                ("dp", h.dp, t.dp, w.dp),
                ("A", h.a, t.a, w.a),
                ("B", h.b, t.b, w.b),
                ("gamma", h.gamma, t.gamma, w.gamma),
            ] {
                let rel = (got - want) / want;
                assert!((lo..=hi).contains(&rel), "{f} Hz: {name} {got} is {:+.1} % off the true {want}", 100.0 * rel);
            }
            assert!(fit.rmse < w.rmse_um && fit.r2 > 0.9999, "{f} Hz: RMSE {} µm, R² {}", fit.rmse, fit.r2);
            assert!(fit.invertible, "{f} Hz: still usable as a compensator");
        }
    }

    #[test]
    fn dead_time_and_asymmetric_hysteresis_match_the_core_model_at_the_plants_rate() {
        // Random actuators of both asymmetric kinds (input map, creep, lag, bending mode, a dead
        // time of 0–3 samples), the amplifier made ideal and the sensor exact: the plant reads
        // what the core Model says for the DAC-quantized voltages, at its own rate.
        use crate::random_actuator::{RandomActuator, RandomHysteresis};
        for (seed, fs, kind) in [
            (1, 10_000.0, RandomHysteresis::GeneralizedBoucWen),
            (2, 10_000.0, RandomHysteresis::Plays),
            (3, 2000.0, RandomHysteresis::GeneralizedBoucWen),
            (4, 2000.0, RandomHysteresis::Plays),
        ] {
            let p = PlantParams {
                amp_bandwidth_hz: f64::INFINITY,
                amp_slew_v_per_s: f64::INFINITY,
                noise_um: 0.0,
                resolution_um: 0.0,
                ..RandomActuator { rate_hz: fs, hysteresis: Some(kind), ..RandomActuator::default() }.params(seed)
            };
            assert!(p.dead_time_s > 0.0);
            let u: Vec<f64> =
                sine(60.0, 3.0, fs, 3000).iter().zip(sine(15.0, 41.0, fs, 3000)).map(|(a, b)| a + b).collect();
            let mut plant = Plant::new(p.clone()).unwrap();
            let mut y = vec![0.0; u.len()];
            plant.run_into(&u, fs, &mut y);
            let mut model = Model::new(p.cantilever(), fs).unwrap();
            for (k, (&uk, &yk)) in u.iter().zip(&y).enumerate() {
                let want = model.step(p.dac.volts(p.dac.code(uk)));
                assert!((yk - want).abs() < 1e-9, "seed {seed}, {k}: {yk} vs {want}");
            }
        }
    }

    #[test]
    fn dead_time_is_exact_for_steps_of_varying_length() {
        // A linear cantilever with a lag, fed a step at t = 0 and advanced by uneven steps: each
        // reading is the lag's step response Td earlier, to rounding.
        let (tau, td) = (1e-3, 0.37e-3);
        let p = PlantParams { dead_time_s: td, watchdog_s: f64::INFINITY, ..linear_only(tau, None) };
        let mut plant = Plant::new(p).unwrap();
        plant.enable(true);
        let code = Dac::default().code(50.0);
        plant.set_code(code);
        let v = Dac::default().volts(code);
        let mut rng = piezolin_core::rng::Rng::new(9);
        while plant.time_s() < 0.01 {
            let y = plant.advance(1e-5 + 2e-4 * rng.uniform());
            let t = plant.time_s() - td;
            let want = if t > 0.0 { v * (1.0 - (-t / tau).exp()) } else { 0.0 };
            assert!((y - want).abs() < 1e-9, "t = {}: {y} vs {want}", plant.time_s());
        }
    }

    #[test]
    fn rejects_bad_parameters_by_name() {
        let e = Plant::new(PlantParams { lag_tau_s: -1.0, ..PlantParams::default() }).unwrap_err();
        assert!(format!("{e}").starts_with("lag_tau_s"));
        let e = Plant::new(PlantParams {
            bending: Some(BendingMode { freq_hz: 1e3, damping: 1.5 }),
            ..PlantParams::default()
        })
        .unwrap_err();
        assert!(format!("{e}").starts_with("bending.damping"));
    }

    #[test]
    fn rejects_new_parameters_by_name_or_condition() {
        let e = Plant::new(PlantParams { dead_time_s: -1e-3, ..PlantParams::default() }).unwrap_err();
        assert!(format!("{e}").starts_with("dead_time_s"), "{e}");
        let map = InputMap { c2_per_v: f64::NAN, c3_per_v2: 0.0 };
        let e = Plant::new(PlantParams { input_map: Some(map), ..PlantParams::default() }).unwrap_err();
        assert!(format!("{e}").starts_with("input_map.c2_per_v"), "{e}");
        // A map that turns back within the rails, a loop that is unbounded for negative voltages.
        let map = InputMap { c2_per_v: 0.006, c3_per_v2: 0.0 };
        let e = Plant::new(PlantParams { input_map: Some(map), ..PlantParams::default() }).unwrap_err();
        assert!(format!("{e}").starts_with("input map"), "{e}");
        let flores = piezolin_core::GeneralizedBoucWenParams::FLORES.into();
        let e = Plant::new(PlantParams { model: flores, ..PlantParams::default() }).unwrap_err();
        assert!(format!("{e}").contains("loading branch"), "{e}");
    }
}
