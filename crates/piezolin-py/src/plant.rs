//! The simulated plant (`piezolin-sim`) as `Plant`.

use numpy::PyArray1;
use piezolin_core as core;
use piezolin_sim as sim;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyType};

use crate::arrays::{batch, check_finite, samples};
use crate::errors::{self, finite_scalar, Cause};
use crate::families::{hysteresis_object, hysteresis_params};

/// `Plant`'s keyword arguments for `p` (what `Plant(**d)` takes back).
fn params_dict<'py>(py: Python<'py>, p: &sim::PlantParams) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("dac_full_scale_v", p.dac.full_scale_v)?;
    d.set_item("amp_gain", p.dac.gain)?;
    d.set_item("amp_bandwidth_hz", p.amp_bandwidth_hz)?;
    d.set_item("amp_slew_v_per_s", p.amp_slew_v_per_s)?;
    d.set_item("amp_limit_v", p.amp_limit_v)?;
    d.set_item("overvoltage_v", p.overvoltage_v)?;
    d.set_item("watchdog_s", p.watchdog_s)?;
    d.set_item("watchdog_ramp_v_per_s", p.watchdog_ramp_v_per_s)?;
    d.set_item("model", hysteresis_object(py, &p.model)?)?;
    d.set_item("input_map", p.input_map.map(|m| (m.c2_per_v, m.c3_per_v2)))?;
    let creep: Vec<(f64, f64)> = p.creep.iter().map(|c| (c.gain, c.tau_s)).collect();
    d.set_item("creep", creep)?;
    d.set_item("lag_tau_s", p.lag_tau_s)?;
    d.set_item("bending", p.bending.map(|b| (b.freq_hz, b.damping)))?;
    d.set_item("dead_time_s", p.dead_time_s)?;
    d.set_item("noise_um", p.noise_um)?;
    d.set_item("offset_um", p.offset_um)?;
    d.set_item("resolution_um", p.resolution_um)?;
    d.set_item("seed", p.seed)?;
    Ok(d)
}

/// The simulated amplifier-and-cantilever plant (docs/design.md §5). All keyword arguments are
/// optional; what is left out keeps the default plant's value (`PlantParams::default`, the one
/// place the defaults live). `model` is the true hysteresis, any family (a BoucWen,
/// GeneralizedBoucWen or PrandtlIshlinskii), `input_map` (c2_per_v, c3_per_v2) the
/// field-dependent gain in front of it or None, `creep` a list of (gain, tau_s) modes (the
/// gain relative to the linear part), `bending` (freq_hz, damping), `dead_time_s` a pure delay
/// of the displacement [s].
#[pyclass(module = "piezolin._native", name = "Plant")]
pub struct PyPlant {
    inner: sim::Plant,
}

#[pymethods]
impl PyPlant {
    #[new]
    #[pyo3(signature = (
        *, dac_full_scale_v = None, amp_gain = None, amp_bandwidth_hz = None,
        amp_slew_v_per_s = None, amp_limit_v = None, overvoltage_v = None, watchdog_s = None,
        watchdog_ramp_v_per_s = None, model = None, input_map = None, creep = None, lag_tau_s = None,
        bending = None, dead_time_s = None, noise_um = None, offset_um = None, resolution_um = None, seed = None
    ))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        dac_full_scale_v: Option<f64>,
        amp_gain: Option<f64>,
        amp_bandwidth_hz: Option<f64>,
        amp_slew_v_per_s: Option<f64>,
        amp_limit_v: Option<f64>,
        overvoltage_v: Option<f64>,
        watchdog_s: Option<f64>,
        watchdog_ramp_v_per_s: Option<f64>,
        model: Option<&Bound<'_, PyAny>>,
        input_map: Option<(f64, f64)>,
        creep: Option<Vec<(f64, f64)>>,
        lag_tau_s: Option<f64>,
        bending: Option<(f64, f64)>,
        dead_time_s: Option<f64>,
        noise_um: Option<f64>,
        offset_um: Option<f64>,
        resolution_um: Option<f64>,
        seed: Option<u64>,
    ) -> PyResult<Self> {
        let d = sim::PlantParams::default();
        let p = sim::PlantParams {
            dac: core::Dac {
                full_scale_v: dac_full_scale_v.unwrap_or(d.dac.full_scale_v),
                gain: amp_gain.unwrap_or(d.dac.gain),
            },
            amp_bandwidth_hz: amp_bandwidth_hz.unwrap_or(d.amp_bandwidth_hz),
            amp_slew_v_per_s: amp_slew_v_per_s.unwrap_or(d.amp_slew_v_per_s),
            amp_limit_v: amp_limit_v.unwrap_or(d.amp_limit_v),
            overvoltage_v: overvoltage_v.unwrap_or(d.overvoltage_v),
            watchdog_s: watchdog_s.unwrap_or(d.watchdog_s),
            watchdog_ramp_v_per_s: watchdog_ramp_v_per_s.unwrap_or(d.watchdog_ramp_v_per_s),
            model: model.map(hysteresis_params).transpose()?.unwrap_or(d.model),
            input_map: input_map.map(|(c2_per_v, c3_per_v2)| core::InputMap { c2_per_v, c3_per_v2 }).or(d.input_map),
            creep: creep
                .map_or(d.creep, |c| c.into_iter().map(|(gain, tau_s)| sim::RelativeCreep { gain, tau_s }).collect()),
            lag_tau_s: lag_tau_s.unwrap_or(d.lag_tau_s),
            bending: bending.map(|(freq_hz, damping)| sim::BendingMode { freq_hz, damping }).or(d.bending),
            dead_time_s: dead_time_s.unwrap_or(d.dead_time_s),
            noise_um: noise_um.unwrap_or(d.noise_um),
            offset_um: offset_um.unwrap_or(d.offset_um),
            resolution_um: resolution_um.unwrap_or(d.resolution_um),
            seed: seed.unwrap_or(d.seed),
        };
        Ok(Self { inner: sim::Plant::new(p).map_err(|e| errors::from_parameter(&e))? })
    }

    /// The default plant's parameters (`PlantParams::default`) as `Plant`'s keyword
    /// arguments: `Plant(**Plant.default_params())` is `Plant()`.
    #[classmethod]
    fn default_params<'py>(_cls: &Bound<'py, PyType>, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        params_dict(py, &sim::PlantParams::default())
    }

    /// A random actuator's parameters as `Plant`'s keyword arguments: seeded, drawn from
    /// realistic ranges (`piezolin_sim::RandomActuator`: a field-dependent gain, an asymmetric
    /// generalized Bouc-Wen or asymmetric play operators, creep 0.5–3 %/decade on irregular
    /// modes, a 0.2–3 ms lag, 0–3 samples of dead time at `rate_hz`, a bending mode from 300 Hz
    /// to a tenth of `rate_hz`, 1–20 nm of noise), sized for ±`range_v` [V]. `hysteresis`:
    /// "generalized-bouc-wen", "plays" or None (either, drawn).
    #[classmethod]
    #[pyo3(signature = (seed, *, rate_hz = 10_000.0, range_v = 75.0, hysteresis = None))]
    fn random_params<'py>(
        _cls: &Bound<'py, PyType>,
        py: Python<'py>,
        seed: u64,
        rate_hz: f64,
        range_v: f64,
        hysteresis: Option<&str>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let kind = match hysteresis {
            None => None,
            Some("generalized-bouc-wen") => Some(sim::RandomHysteresis::GeneralizedBoucWen),
            Some("plays") => Some(sim::RandomHysteresis::Plays),
            Some(other) => {
                return Err(errors::parameter(
                    format!("hysteresis must be \"generalized-bouc-wen\", \"plays\" or None, got {other:?}"),
                    Cause::named("hysteresis").expected("\"generalized-bouc-wen\" or \"plays\""),
                ))
            }
        };
        for (name, v) in [("rate_hz", rate_hz), ("range_v", range_v)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(errors::parameter(
                    format!("{name} must be finite and > 0, got {v}"),
                    Cause::named(name).value(v).expected("finite and > 0"),
                ));
            }
        }
        params_dict(py, &sim::RandomActuator { rate_hz, range_v, hysteresis: kind }.params(seed))
    }

    /// The ideal chain's parameters (`PlantParams::ideal`: no amplifier dynamics, creep,
    /// linear dynamics, noise or sensor quantization) as `Plant`'s keyword arguments.
    #[classmethod]
    fn ideal_params<'py>(_cls: &Bound<'py, PyType>, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        params_dict(py, &sim::PlantParams::ideal())
    }

    /// Offline run: each voltage [V] (1-D) goes out as a DAC code for one period 1/fs [Hz];
    /// returns the sensor readings [µm] at the end of each period. Enables the plant.
    fn run<'py>(&mut self, py: Python<'py>, u_v: &Bound<'py, PyAny>, fs: f64) -> PyResult<Bound<'py, PyArray1<f64>>> {
        if !(fs.is_finite() && fs > 0.0) {
            return Err(errors::input(
                format!("fs must be finite and > 0 Hz, got {fs}"),
                Cause::named("fs").value(fs).expected("finite and > 0 Hz"),
            ));
        }
        let u = samples(u_v, "u_v")?;
        let u = u.as_slice()?;
        check_finite("u_v", u)?;
        let plant = &mut self.inner;
        batch(py, u.len(), |y| plant.run_into(u, fs, y))
    }

    /// One sample: sends voltage `u_v` [V] as a DAC code, holds it for `dt_s` [s], returns the
    /// sensor reading [µm].
    fn step(&mut self, u_v: f64, dt_s: f64) -> PyResult<f64> {
        let code = self.inner.params().dac.code(finite_scalar("u_v", u_v)?);
        self.inner.set_code(code);
        Ok(self.inner.advance(finite_scalar("dt_s", dt_s)?))
    }

    /// A setpoint as received from the bus: the raw int16 DAC code. Restarts the watchdog.
    fn set_code(&mut self, code: i16) {
        self.inner.set_code(code);
    }

    /// Advances `dt_s` [s] holding the setpoint; returns the sensor reading [µm].
    fn advance(&mut self, dt_s: f64) -> PyResult<f64> {
        Ok(self.inner.advance(finite_scalar("dt_s", dt_s)?))
    }

    /// NMT start (True) or stop (False); stopped, the amplifier holds 0 V.
    fn enable(&mut self, on: bool) {
        self.inner.enable(on);
    }

    /// The DAC code for actuator voltage `u_v` [V].
    fn code(&self, u_v: f64) -> i16 {
        self.inner.params().dac.code(u_v)
    }

    /// Amplifier output [V].
    #[getter]
    fn voltage_v(&self) -> f64 {
        self.inner.voltage_v()
    }
    /// True displacement [µm] (before the sensor).
    #[getter]
    fn y_true_um(&self) -> f64 {
        self.inner.y_true_um()
    }
    /// Simulated time [s].
    #[getter]
    fn time_s(&self) -> f64 {
        self.inner.time_s()
    }
    /// Status bits: 1 enabled, 2 saturated, 4 over-voltage, 8 watchdog.
    #[getter]
    fn status_bits(&self) -> u8 {
        self.inner.status().bits()
    }
    /// The cantilever's true hysteresis (a copy, at rest): a BoucWen, GeneralizedBoucWen or
    /// PrandtlIshlinskii.
    #[getter]
    fn model(&self, py: Python<'_>) -> PyResult<Py<PyAny>> {
        hysteresis_object(py, &self.inner.params().model)
    }
    /// Actuator voltage at full-scale code [V]: DAC full scale × amplifier gain.
    #[getter]
    fn span_v(&self) -> f64 {
        self.inner.params().dac.span_v()
    }
}
