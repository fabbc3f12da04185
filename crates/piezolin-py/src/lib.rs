//! Python bindings of `piezolin-core`: the module `piezolin._native`.
//!
//! Thin by design: argument conversion, error mapping and GIL release around batch work.
//! Every computation lives in the core crate.

// Doc comments here become Python docstrings (no Markdown), and pyo3 hands arguments by value.
#![allow(clippy::doc_markdown, clippy::needless_pass_by_value)]

use numpy::{PyArray1, PyArrayMethods, PyReadonlyArray1, PyUntypedArrayMethods};
use piezolin_core as core;
use piezolin_rt as rt;
use piezolin_sim as sim;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

pyo3::create_exception!(
    piezolin,
    ParameterError,
    PyValueError,
    "A model, compensator or configuration parameter is invalid; the message names it."
);
pyo3::create_exception!(
    piezolin,
    InputError,
    PyValueError,
    "Input samples cannot be processed (non-finite sample, wrong shape or length); the message names the first bad one."
);

pyo3::create_exception!(
    piezolin,
    IdentificationError,
    pyo3::exceptions::PyRuntimeError,
    "Identification did not converge; the message gives the iteration count."
);

fn param_err(e: &core::ParameterError) -> PyErr {
    ParameterError::new_err(e.to_string())
}

fn input_err(e: &core::InputError) -> PyErr {
    InputError::new_err(e.to_string())
}

/// Any 1-D array-like of numbers (lists, float32, non-contiguous views) as a contiguous
/// float64 array: the array itself when it already is one, otherwise a converted copy.
///
/// Batch calls read it with the GIL released; like numpy's own functions, they expect no other
/// thread to write to the array during the call.
fn samples<'py>(obj: &Bound<'py, PyAny>, name: &str) -> PyResult<PyReadonlyArray1<'py, f64>> {
    if let Ok(arr) = obj.cast::<PyArray1<f64>>() {
        if arr.is_contiguous() {
            return Ok(arr.readonly());
        }
    }
    let py = obj.py();
    let kwargs = PyDict::new(py);
    kwargs.set_item("dtype", "float64")?;
    let np = py.import("numpy")?;
    let converted = np
        .call_method("asarray", (obj,), Some(&kwargs))
        .map_err(|e| InputError::new_err(format!("{name} must be a 1-D array of numbers: {e}")))?;
    let shape: Vec<usize> = converted.getattr("shape")?.extract()?;
    if shape.len() != 1 {
        return Err(InputError::new_err(format!(
            "{name} must be 1-D, got an array of shape {shape:?}"
        )));
    }
    Ok(np.call_method1("ascontiguousarray", (converted,))?.extract()?)
}

/// A new float64 array of `n` samples, filled by `fill` with the GIL released.
fn batch(
    py: Python<'_>,
    n: usize,
    fill: impl FnOnce(&mut [f64]) + Send,
) -> PyResult<Bound<'_, PyArray1<f64>>> {
    let out = PyArray1::<f64>::zeros(py, n, false);
    {
        let mut rw = out.readwrite();
        let slice = rw.as_slice_mut()?;
        py.detach(|| fill(slice));
    }
    Ok(out)
}

fn first_non_finite(name: &'static str, xs: &[f64]) -> PyResult<()> {
    core::error::check_finite(name, xs).map_err(|e| input_err(&e))
}

fn finite_scalar(name: &str, x: f64) -> PyResult<f64> {
    if x.is_finite() {
        Ok(x)
    } else {
        Err(InputError::new_err(format!("{name} is {x}; it must be finite")))
    }
}

/// Static Bouc-Wen hysteresis model of a piezo actuator (voltage in V, displacement in µm).
///
/// y = dp·U − h,  dh = a·dU − b·|dU|·h·|h|^(n−1) − gamma·dU·|h|^n.
/// Starts at rest (U = 0, h = 0). Exact for n = 1 at any sample rate.
#[pyclass(module = "piezolin._native", name = "BoucWen")]
pub struct PyBoucWen {
    pub(crate) inner: core::BoucWen,
}

#[pymethods]
impl PyBoucWen {
    #[new]
    #[pyo3(signature = (dp, a, b, gamma, n = 1.0))]
    fn new(dp: f64, a: f64, b: f64, gamma: f64, n: f64) -> PyResult<Self> {
        let p = core::BoucWenParams { dp, a, b, gamma, n };
        Ok(Self {
            inner: core::BoucWen::new(p).map_err(|e| param_err(&e))?,
        })
    }

    /// Piezoelectric coefficient [µm/V].
    #[getter]
    fn dp(&self) -> f64 {
        self.inner.params().dp
    }
    /// Hysteresis amplitude A [µm/V].
    #[getter]
    fn a(&self) -> f64 {
        self.inner.params().a
    }
    /// Loop shape B [1/V].
    #[getter]
    fn b(&self) -> f64 {
        self.inner.params().b
    }
    /// Loop shape Γ [1/V].
    #[getter]
    fn gamma(&self) -> f64 {
        self.inner.params().gamma
    }
    /// Exponent n.
    #[getter]
    fn n(&self) -> f64 {
        self.inner.params().n
    }
    /// Hysteresis state h [µm].
    #[getter]
    fn h(&self) -> f64 {
        self.inner.h()
    }
    /// Last applied voltage [V].
    #[getter]
    fn u(&self) -> f64 {
        self.inner.u()
    }
    /// Current displacement dp·u − h [µm].
    #[getter]
    fn y(&self) -> f64 {
        self.inner.y()
    }

    /// A model at rest from a mapping with keys dp, a, b, gamma and optionally n (default 1);
    /// other keys are ignored.
    #[classmethod]
    fn from_dict(_cls: &Bound<'_, pyo3::types::PyType>, d: &Bound<'_, PyAny>) -> PyResult<Self> {
        let get = |k: &str| -> PyResult<Option<f64>> {
            match d.get_item(k) {
                Ok(v) => v
                    .extract::<f64>()
                    .map(Some)
                    .map_err(|_| ParameterError::new_err(format!("{k} must be a number, got {v}"))),
                Err(e) if e.is_instance_of::<pyo3::exceptions::PyKeyError>(d.py()) => Ok(None),
                Err(e) => Err(e),
            }
        };
        let need = |k: &str| -> PyResult<f64> {
            get(k)?.ok_or_else(|| ParameterError::new_err(format!("missing model parameter {k:?}")))
        };
        Self::new(need("dp")?, need("a")?, need("b")?, need("gamma")?, get("n")?.unwrap_or(1.0))
    }

    /// The parameters as a dict {dp, a, b, gamma, n}; `BoucWen.from_dict` reverses it.
    fn to_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        self.params(py)
    }

    /// The parameters as a dict {dp, a, b, gamma, n}.
    fn params<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let p = self.inner.params();
        let d = PyDict::new(py);
        for (k, v) in [("dp", p.dp), ("a", p.a), ("b", p.b), ("gamma", p.gamma), ("n", p.n)] {
            d.set_item(k, v)?;
        }
        Ok(d)
    }

    /// Advances to voltage `u` [V]; returns the displacement [µm].
    fn step(&mut self, u: f64) -> PyResult<f64> {
        Ok(self.inner.step(finite_scalar("u", u)?))
    }

    /// Runs the model over the voltages `u` [V] (1-D), advancing its state; returns the
    /// displacements [µm] as float64. Nothing changes if a sample is not finite.
    fn simulate<'py>(&mut self, py: Python<'py>, u: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let u = samples(u, "u")?;
        let u = u.as_slice()?;
        first_non_finite("u", u)?;
        let model = &mut self.inner;
        batch(py, u.len(), |y| model.simulate_into(u, y))
    }

    /// Back to rest (U = 0, h = 0).
    fn reset(&mut self) {
        self.inner.reset();
    }

    /// Sets the state: last voltage `u` [V] and hysteresis `h` [µm].
    fn set_state(&mut self, u: f64, h: f64) -> PyResult<()> {
        self.inner.set_state(u, h).map_err(|e| param_err(&e))
    }

    fn __repr__(&self) -> String {
        let p = self.inner.params();
        format!(
            "BoucWen(dp={:?}, a={:?}, b={:?}, gamma={:?}, n={:?})",
            p.dp, p.a, p.b, p.gamma, p.n
        )
    }

    fn __eq__(&self, other: &Bound<'_, PyAny>) -> bool {
        other
            .cast::<Self>()
            .is_ok_and(|o| o.borrow().inner == self.inner)
    }

    fn __getnewargs__(&self) -> (f64, f64, f64, f64, f64) {
        let p = self.inner.params();
        (p.dp, p.a, p.b, p.gamma, p.n)
    }

    fn __getstate__(&self) -> (f64, f64) {
        (self.inner.u(), self.inner.h())
    }

    fn __setstate__(&mut self, state: (f64, f64)) -> PyResult<()> {
        self.set_state(state.0, state.1)
    }

    fn __copy__(&self) -> Self {
        Self { inner: self.inner.clone() }
    }

    fn __deepcopy__(&self, _memo: &Bound<'_, PyAny>) -> Self {
        self.__copy__()
    }
}

/// Inverse multiplicative compensator: U = (yr + h(U)) / dp, solved within each sample.
///
/// Holds its own copy of `model` (state included). Refuses a model whose output does not rise
/// with the voltage everywhere (dp ≤ sup dh/dU). Voltages are clipped to [u_min, u_max] V and
/// the internal model advances with the clipped voltage.
#[pyclass(module = "piezolin._native", name = "Compensator")]
pub struct PyCompensator {
    inner: core::Compensator,
}

#[pymethods]
impl PyCompensator {
    #[new]
    #[pyo3(signature = (model, *, u_min, u_max, delayed = false))]
    fn new(model: PyRef<'_, PyBoucWen>, u_min: f64, u_max: f64, delayed: bool) -> PyResult<Self> {
        let inner = core::Compensator::new(model.inner.clone(), u_min, u_max, delayed)
            .map_err(|e| param_err(&e))?;
        Ok(Self { inner })
    }

    /// The voltage [V] for one reference sample [µm]. A non-finite reference holds the last
    /// voltage, leaves the state unchanged and counts a fault.
    fn step(&mut self, yr: f64) -> f64 {
        self.inner.step(yr)
    }

    /// Voltages [V] for a whole reference [µm] (1-D), advancing the state. Raises InputError
    /// naming the first non-finite sample, and then changes nothing.
    fn compensate<'py>(&mut self, py: Python<'py>, yr: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let yr = samples(yr, "yr")?;
        let yr = yr.as_slice()?;
        first_non_finite("yr", yr)?;
        let comp = &mut self.inner;
        batch(py, yr.len(), |u| comp.compensate_into(yr, u))
    }

    /// Back to rest, counters cleared.
    fn reset(&mut self) {
        self.inner.reset();
    }

    /// A copy of the internal model with its current state.
    #[getter]
    fn model(&self) -> PyBoucWen {
        PyBoucWen { inner: self.inner.model().clone() }
    }
    /// Lower voltage limit [V].
    #[getter]
    fn u_min(&self) -> f64 {
        self.inner.u_min()
    }
    /// Upper voltage limit [V].
    #[getter]
    fn u_max(&self) -> f64 {
        self.inner.u_max()
    }
    /// Whether this is the one-sample-delay variant.
    #[getter]
    fn delayed(&self) -> bool {
        self.inner.delayed()
    }
    /// Non-finite reference samples met by `step` (each held the last voltage).
    #[getter]
    fn faults(&self) -> u64 {
        self.inner.faults()
    }
    /// Samples clipped to a voltage limit.
    #[getter]
    fn clipped(&self) -> u64 {
        self.inner.clipped()
    }

    fn __repr__(&self) -> String {
        let p = self.inner.model().params();
        format!(
            "Compensator(BoucWen(dp={:?}, a={:?}, b={:?}, gamma={:?}, n={:?}), u_min={:?}, u_max={:?}, delayed={})",
            p.dp,
            p.a,
            p.b,
            p.gamma,
            p.n,
            self.inner.u_min(),
            self.inner.u_max(),
            if self.inner.delayed() { "True" } else { "False" }
        )
    }
}

/// Largest vertical width of the (x, y) loop over its output's peak |y| (or span, with
/// span=True), in percent. Pass whole steady periods.
#[pyfunction]
#[pyo3(signature = (x, y, *, span = false))]
fn hysteresis_percent(py: Python<'_>, x: &Bound<'_, PyAny>, y: &Bound<'_, PyAny>, span: bool) -> PyResult<f64> {
    let (x, y) = (samples(x, "x")?, samples(y, "y")?);
    let (x, y) = (x.as_slice()?, y.as_slice()?);
    let norm = if span { core::Normalization::Span } else { core::Normalization::Peak };
    py.detach(|| core::hysteresis_percent(x, y, norm)).map_err(|e| input_err(&e))
}

/// Phase of the reference's fundamental at `f` [Hz] minus the output's, in degrees, by DFT
/// over whole periods sampled at `fs` [Hz].
#[pyfunction]
fn phase_lag_deg(py: Python<'_>, reference: &Bound<'_, PyAny>, output: &Bound<'_, PyAny>, fs: f64, f: f64) -> PyResult<f64> {
    let (r, o) = (samples(reference, "reference")?, samples(output, "output")?);
    let (r, o) = (r.as_slice()?, o.as_slice()?);
    py.detach(|| core::phase_lag_deg(r, o, fs, f)).map_err(|e| input_err(&e))
}

/// Output fundamental amplitude over the reference's at `f` [Hz], sampled at `fs` [Hz].
#[pyfunction]
fn gain(py: Python<'_>, reference: &Bound<'_, PyAny>, output: &Bound<'_, PyAny>, fs: f64, f: f64) -> PyResult<f64> {
    let (r, o) = (samples(reference, "reference")?, samples(output, "output")?);
    let (r, o) = (r.as_slice()?, o.as_slice()?);
    py.detach(|| core::gain(r, o, fs, f)).map_err(|e| input_err(&e))
}

/// Tracking error of `output` against `reference`: (rms, max, nrmse), same unit as the inputs.
#[pyfunction]
fn tracking_error(py: Python<'_>, reference: &Bound<'_, PyAny>, output: &Bound<'_, PyAny>) -> PyResult<(f64, f64, f64)> {
    let (r, o) = (samples(reference, "reference")?, samples(output, "output")?);
    let (r, o) = (r.as_slice()?, o.as_slice()?);
    let t = py.detach(|| core::tracking_error(r, o)).map_err(|e| input_err(&e))?;
    Ok((t.rms, t.max, t.nrmse))
}

/// RMS of `output − reference`.
#[pyfunction]
fn rms_error(py: Python<'_>, reference: &Bound<'_, PyAny>, output: &Bound<'_, PyAny>) -> PyResult<f64> {
    Ok(tracking_error(py, reference, output)?.0)
}

/// The simulated amplifier-and-cantilever plant (DESIGN.md §5). All keyword arguments are
/// optional; what is left out keeps the default plant's value (`PlantParams::default`, the one
/// place the defaults live). `creep` is a list of (gain, tau_s) modes, `bending` is
/// (freq_hz, damping), `model` a BoucWen with the true parameters.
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
        watchdog_ramp_v_per_s = None, model = None, creep = None, lag_tau_s = None,
        bending = None, noise_um = None, offset_um = None, resolution_um = None, seed = None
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
        model: Option<PyRef<'_, PyBoucWen>>,
        creep: Option<Vec<(f64, f64)>>,
        lag_tau_s: Option<f64>,
        bending: Option<(f64, f64)>,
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
            model: model.map_or(d.model, |m| m.inner.params()),
            creep: creep.map_or(d.creep, |c| {
                c.into_iter().map(|(gain, tau_s)| sim::CreepMode { gain, tau_s }).collect()
            }),
            lag_tau_s: lag_tau_s.unwrap_or(d.lag_tau_s),
            bending: bending.map(|(freq_hz, damping)| sim::BendingMode { freq_hz, damping }).or(d.bending),
            noise_um: noise_um.unwrap_or(d.noise_um),
            offset_um: offset_um.unwrap_or(d.offset_um),
            resolution_um: resolution_um.unwrap_or(d.resolution_um),
            seed: seed.unwrap_or(d.seed),
        };
        Ok(Self { inner: sim::Plant::new(p).map_err(|e| param_err(&e))? })
    }

    /// Offline run: each voltage [V] (1-D) goes out as a DAC code for one period 1/fs [Hz];
    /// returns the sensor readings [µm] at the end of each period. Enables the plant.
    fn run<'py>(&mut self, py: Python<'py>, u_v: &Bound<'py, PyAny>, fs: f64) -> PyResult<Bound<'py, PyArray1<f64>>> {
        if !(fs.is_finite() && fs > 0.0) {
            return Err(InputError::new_err(format!("fs must be finite and > 0 Hz, got {fs}")));
        }
        let u = samples(u_v, "u_v")?;
        let u = u.as_slice()?;
        first_non_finite("u_v", u)?;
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
    /// The cantilever's true hysteresis model (a copy, at rest).
    #[getter]
    fn model(&self) -> PyResult<PyBoucWen> {
        Ok(PyBoucWen { inner: core::BoucWen::new(self.inner.params().model).map_err(|e| param_err(&e))? })
    }
    /// Actuator voltage at full-scale code [V]: DAC full scale × amplifier gain.
    #[getter]
    fn span_v(&self) -> f64 {
        self.inner.params().dac.span_v()
    }
}

fn get_f64(spec: &Bound<'_, PyDict>, key: &str, default: Option<f64>) -> PyResult<f64> {
    match spec.get_item(key)? {
        Some(v) => v.extract::<f64>().map_err(|_| ParameterError::new_err(format!("reference.{key} must be a number, got {v}"))),
        None => default.ok_or_else(|| ParameterError::new_err(format!("reference.{key} is required"))),
    }
}

fn reference_from(spec: &Bound<'_, PyDict>) -> PyResult<(rt::Reference, Option<std::sync::Arc<rt::LiveInput>>)> {
    let kind: String = spec
        .get_item("kind")?
        .ok_or_else(|| ParameterError::new_err("reference.kind is required"))?
        .extract()?;
    let offset = get_f64(spec, "offset", Some(0.0))?;
    let r = match kind.as_str() {
        "sine" => rt::Reference::Sine {
            amp: get_f64(spec, "amp", None)?,
            freq_hz: get_f64(spec, "freq_hz", None)?,
            offset,
            phase_rad: get_f64(spec, "phase_rad", Some(0.0))?,
        },
        "triangle" => rt::Reference::Triangle { amp: get_f64(spec, "amp", None)?, freq_hz: get_f64(spec, "freq_hz", None)?, offset },
        "multisine" => {
            let tones: Vec<(f64, f64, f64)> = spec
                .get_item("tones")?
                .ok_or_else(|| ParameterError::new_err("reference.tones is required"))?
                .extract()
                .map_err(|_| ParameterError::new_err("reference.tones must be a list of [amp, freq_hz, phase_rad]"))?;
            rt::Reference::Multisine { tones, offset }
        }
        "chirp" => rt::Reference::Chirp {
            amp: get_f64(spec, "amp", None)?,
            f0_hz: get_f64(spec, "f0_hz", None)?,
            f1_hz: get_f64(spec, "f1_hz", None)?,
            duration_s: get_f64(spec, "duration_s", None)?,
            offset,
        },
        "samples" => {
            let v = spec.get_item("values")?.ok_or_else(|| ParameterError::new_err("reference.values is required"))?;
            let values = samples(&v, "reference.values")?.as_slice()?.to_vec();
            let repeat = spec.get_item("repeat")?.map(|r| r.is_truthy()).transpose()?.unwrap_or(false);
            rt::Reference::Samples { values, repeat }
        }
        "live" => {
            let input = std::sync::Arc::new(rt::LiveInput::default());
            input.touch(rt::monotonic_ns());
            let r = rt::Reference::Live(rt::LiveState::new(input.clone(), offset));
            return Ok((r, Some(input)));
        }
        other => {
            return Err(ParameterError::new_err(format!(
                "reference.kind must be one of sine, triangle, multisine, chirp, samples, live; got {other:?}"
            )))
        }
    };
    Ok((r, None))
}

/// The daemon's real-time loop (Rust): deadline scheduler, reference, compensator, safety,
/// DAC codes, lateness statistics and the lock-free record ring. The bus I/O is the caller's:
/// call `tick(y_um)` once per period; it waits (GIL released) for the next deadline and returns
/// what to send. Every tick's row is streamed to `rows_path` (a rows file whose header holds
/// `rows_metadata`; see `piezolin.record`) or, without one, only counted.
#[pyclass(module = "piezolin._native", name = "RtLoop", unsendable)]
pub struct PyRtLoop {
    inner: rt::RtLoop,
    live: Option<std::sync::Arc<rt::LiveInput>>,
    rate_hz: f64,
}

fn phase_name(p: rt::Phase) -> &'static str {
    match p {
        rt::Phase::Running => "running",
        rt::Phase::Ramping => "ramping",
        rt::Phase::Done => "done",
    }
}

/// A handle to a live reference, usable from another thread while the loop runs.
#[pyclass(module = "piezolin._native", name = "LiveHandle")]
pub struct PyLiveHandle {
    input: std::sync::Arc<rt::LiveInput>,
}

#[pymethods]
impl PyLiveHandle {
    /// Move to `target` (µm, or V in voltage mode) over `ramp_s` seconds.
    fn command(&self, target: f64, ramp_s: f64) -> PyResult<()> {
        finite_scalar("target", target)?;
        if !(ramp_s.is_finite() && ramp_s >= 0.0) {
            return Err(InputError::new_err(format!("ramp_s must be finite and >= 0, got {ramp_s}")));
        }
        self.input.command(target, ramp_s, rt::monotonic_ns());
        Ok(())
    }
    /// Marks the live source alive.
    fn touch(&self) {
        self.input.touch(rt::monotonic_ns());
    }
    /// Seconds since the last command or touch.
    fn age_s(&self) -> f64 {
        rt::monotonic_ns().saturating_sub(self.input.last_ns()) as f64 * 1e-9
    }
}

#[pymethods]
impl PyRtLoop {
    #[new]
    #[pyo3(signature = (
        *, rate_hz, mode, reference, model = None, u_min_v = -80.0, u_max_v = 80.0,
        slew_v_per_s = f64::INFINITY, dac_full_scale_v = 10.0, amp_gain = 10.0,
        ramp_v_per_s = 400.0, spin_us = 50.0, ring = 1 << 18, start_delay_s = 0.01, rows_path = None,
        rows_metadata = ""
    ))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        rate_hz: f64,
        mode: &str,
        reference: &Bound<'_, PyDict>,
        model: Option<PyRef<'_, PyBoucWen>>,
        u_min_v: f64,
        u_max_v: f64,
        slew_v_per_s: f64,
        dac_full_scale_v: f64,
        amp_gain: f64,
        ramp_v_per_s: f64,
        spin_us: f64,
        ring: usize,
        start_delay_s: f64,
        rows_path: Option<std::path::PathBuf>,
        rows_metadata: &str,
    ) -> PyResult<Self> {
        if !(rate_hz.is_finite() && rate_hz > 0.0 && rate_hz <= 100_000.0) {
            return Err(ParameterError::new_err(format!("rate_hz must be in (0, 100000], got {rate_hz}")));
        }
        if !(ramp_v_per_s.is_finite() && ramp_v_per_s > 0.0) {
            return Err(ParameterError::new_err(format!("ramp_v_per_s must be finite and > 0, got {ramp_v_per_s}")));
        }
        if !(spin_us.is_finite() && spin_us >= 0.0) {
            return Err(ParameterError::new_err(format!("spin_us must be finite and >= 0, got {spin_us}")));
        }
        if ring < 2 {
            return Err(ParameterError::new_err(format!("ring must be >= 2 rows, got {ring}")));
        }
        let dac = core::Dac::new(dac_full_scale_v, amp_gain).map_err(|e| param_err(&e))?;
        let need_model = || model.as_ref().ok_or_else(|| ParameterError::new_err(format!("mode {mode:?} needs a model")));
        let m = match mode {
            "compensated" => rt::Mode::Compensated(
                core::Compensator::new(need_model()?.inner.clone(), u_min_v, u_max_v, false).map_err(|e| param_err(&e))?,
            ),
            "uncompensated" => rt::Mode::Uncompensated { dp: need_model()?.inner.params().dp },
            "voltage" => rt::Mode::Voltage,
            other => {
                return Err(ParameterError::new_err(format!(
                    "mode must be compensated, uncompensated or voltage; got {other:?}"
                )))
            }
        };
        let period_ns = (1e9 / rate_hz).round() as u64;
        let safety = rt::Safety { u_min_v, u_max_v, slew_v_per_s };
        let pipeline = rt::Pipeline::new(m, safety, dac, period_ns as f64 * 1e-9).map_err(|e| param_err(&e))?;
        rt::clock::set_timer_slack_1ns();
        let (reference, live) = reference_from(reference)?;
        let sink = match &rows_path {
            Some(p) => rt::Sink::create_file(p, rows_metadata).map_err(|e| {
                ParameterError::new_err(format!("cannot create the rows file {}: {e}", p.display()))
            })?,
            None => rt::Sink::Discard,
        };
        let inner = rt::RtLoop::new(
            rt::Monotonic,
            period_ns,
            (spin_us * 1e3) as u64,
            reference,
            pipeline,
            ramp_v_per_s,
            ring,
            sink,
            (start_delay_s.max(0.0) * 1e9) as u64,
        );
        Ok(Self { inner, live, rate_hz })
    }

    /// Closes the previous tick with the latest measurement `y_um` (NaN if none) and the tick
    /// whose voltage it answers (`y_tick`, −1 if none), waits for the next deadline (GIL
    /// released) and returns (index, code, u_v, phase, skipped, lateness_ns), or None once the
    /// safe-stop ramp has reached 0 V.
    #[pyo3(signature = (y_um, y_tick = -1))]
    fn tick(&mut self, py: Python<'_>, y_um: f64, y_tick: i64) -> Option<(u64, i16, f64, &'static str, u64, u64)> {
        let inner = &mut self.inner;
        py.detach(|| inner.tick(y_um, y_tick))
            .map(|t| (t.index, t.code, t.u_v, phase_name(t.phase), t.skipped, t.lateness_ns))
    }

    /// Starts the safe stop: the voltage ramps to 0 V from the next tick.
    fn begin_ramp(&mut self) {
        self.inner.begin_ramp();
    }

    /// "running", "ramping" or "done".
    #[getter]
    fn phase(&self) -> &'static str {
        phase_name(self.inner.phase())
    }

    #[getter]
    fn rate_hz(&self) -> f64 {
        self.rate_hz
    }

    /// The live reference's handle (None unless reference kind is "live").
    fn live_handle(&self) -> Option<PyLiveHandle> {
        self.live.as_ref().map(|i| PyLiveHandle { input: i.clone() })
    }

    /// Tick statistics so far.
    fn stats<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        let h = &self.inner.lateness;
        let p = self.inner.pipeline();
        d.set_item("rate_hz", self.rate_hz)?;
        d.set_item("ticks", self.inner.ticks())?;
        d.set_item("missed_ticks", self.inner.scheduler().missed())?;
        d.set_item("lateness_p50_us", h.quantile_ns(0.5) as f64 * 1e-3)?;
        d.set_item("lateness_p99_us", h.quantile_ns(0.99) as f64 * 1e-3)?;
        d.set_item("lateness_p999_us", h.quantile_ns(0.999) as f64 * 1e-3)?;
        d.set_item("lateness_max_us", h.max_ns() as f64 * 1e-3)?;
        d.set_item("lateness_mean_us", h.mean_ns() * 1e-3)?;
        d.set_item("clipped", p.clipped)?;
        d.set_item("slewed", p.slewed)?;
        d.set_item("faults", p.faults)?;
        d.set_item("ring_overflow", self.inner.ring_overflow())?;
        d.set_item("rows_lost", self.inner.record_lost())?;
        d.set_item("reference_ended", self.inner.reference_ended())?;
        d.set_item("u_v", p.u_v())?;
        Ok(d)
    }

    /// Lateness histogram: list of (bin lower edge ns, count), 1 µs bins.
    fn lateness_histogram(&self) -> Vec<(u64, u64)> {
        self.inner.lateness.nonzero_bins()
    }

    /// Closes the last tick (sent or not), waits for every row to be stored and returns what
    /// was: `rows` stored (in the rows file, or counted without one), `lost` after a write
    /// error, `error` (the first write error, or None). Read the rows with
    /// `piezolin.record.read_rows`.
    fn finish<'py>(&mut self, py: Python<'py>, sent: bool) -> PyResult<Bound<'py, PyDict>> {
        let inner = &mut self.inner;
        let done = py.detach(|| inner.finish(sent));
        let d = PyDict::new(py);
        d.set_item("rows", done.count)?;
        d.set_item("lost", done.lost)?;
        d.set_item("error", done.error)?;
        Ok(d)
    }
}

/// Asks for SCHED_FIFO at `priority`, mlockall and (optionally) a CPU; returns one line per
/// request saying whether the system granted it.
#[pyfunction]
#[pyo3(signature = (priority = 80, cpu = None))]
fn request_realtime(priority: i32, cpu: Option<usize>) -> Vec<String> {
    rt::realtime::request(priority, cpu)
}

/// `n` deadlines of the daemon's scheduler with their lateness, for the benchmark loops below.
struct BenchTicks {
    sched: rt::Scheduler,
    clock: rt::Monotonic,
    lateness: rt::Histogram,
    served: u64,
    n: u64,
}

impl BenchTicks {
    fn new(rate_hz: f64, n: u64, spin_us: f64) -> PyResult<Self> {
        if !(rate_hz.is_finite() && rate_hz > 0.0) {
            return Err(ParameterError::new_err(format!("rate_hz must be > 0, got {rate_hz}")));
        }
        if !(spin_us.is_finite() && spin_us >= 0.0) {
            return Err(ParameterError::new_err(format!("spin_us must be >= 0, got {spin_us}")));
        }
        let period = (1e9 / rate_hz).round() as u64;
        let sched = rt::Scheduler::new(period, (spin_us * 1e3) as u64, rt::monotonic_ns() + period);
        Ok(Self { sched, clock: rt::Monotonic, lateness: rt::Histogram::new(), served: 0, n })
    }

    /// Waits for the next deadline (skipping missed ones, as the daemon does); None after `n`.
    fn next(&mut self) -> Option<rt::Tick> {
        if self.served + self.sched.missed() >= self.n {
            return None;
        }
        let tick = self.sched.wait(&mut self.clock);
        self.lateness.record(tick.lateness_ns());
        self.served += 1;
        Some(tick)
    }

    /// Lateness `p50_us`, `p99_us`, `p999_us`, `max_us`; `ticks` served, `missed` (skipped).
    fn stats<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        for (key, q) in [("p50_us", 0.5), ("p99_us", 0.99), ("p999_us", 0.999)] {
            d.set_item(key, self.lateness.quantile_ns(q) as f64 * 1e-3)?;
        }
        d.set_item("max_us", self.lateness.max_ns() as f64 * 1e-3)?;
        d.set_item("ticks", self.served)?;
        d.set_item("missed", self.sched.missed())?;
        Ok(d)
    }
}

/// A bare `clock_nanosleep` periodic loop (no work), for comparing the daemon's lateness with
/// the machine's in the same run, on the same scheduler and skip policy: `n` deadlines; returns
/// a dict of lateness `p50_us`, `p99_us`, `p999_us`, `max_us`, and `ticks` served, `missed`
/// (skipped).
#[pyfunction]
#[pyo3(signature = (rate_hz, n, spin_us = 0.0))]
fn bare_sleep_loop(py: Python<'_>, rate_hz: f64, n: u64, spin_us: f64) -> PyResult<Bound<'_, PyDict>> {
    let mut t = BenchTicks::new(rate_hz, n, spin_us)?;
    py.detach(|| {
        rt::clock::set_timer_slack_1ns();
        while t.next().is_some() {}
    });
    t.stats(py)
}

/// The two ways the daemon's tick can reach the bus, on the same work, for the design
/// comparison in `bench/daemon_latency.py`: `n` deadlines, and after each wake-up
/// `callback(index)` with the GIL. With `rust_thread = False` this thread waits with the GIL
/// released and then calls (the daemon's design, as `RtLoop.tick`); with `True` a Rust thread
/// owns the deadlines and takes the GIL for each call while this thread waits with the GIL
/// released. An exception from `callback` ends the loop and is raised. Returns the same dict
/// as `bare_sleep_loop`, plus `call_p50_us`, `call_p99_us`, `call_max_us`: deadline to the
/// call's start with the GIL held (what the bus sees).
#[pyfunction]
#[pyo3(signature = (rate_hz, n, callback, spin_us = 0.0, rust_thread = false))]
fn callback_loop(
    py: Python<'_>,
    rate_hz: f64,
    n: u64,
    callback: Py<PyAny>,
    spin_us: f64,
    rust_thread: bool,
) -> PyResult<Bound<'_, PyDict>> {
    let mut t = BenchTicks::new(rate_hz, n, spin_us)?;
    let mut call = rt::Histogram::new();
    if rust_thread {
        let worker = std::thread::spawn(move || {
            rt::clock::set_timer_slack_1ns();
            while let Some(tick) = t.next() {
                Python::attach(|py| {
                    call.record(rt::monotonic_ns().saturating_sub(tick.deadline_ns));
                    callback.call1(py, (tick.index,)).map(drop)
                })?;
            }
            Ok::<_, PyErr>((t, call))
        });
        (t, call) = py.detach(|| worker.join()).map_err(|_| PyValueError::new_err("the tick thread panicked"))??;
    } else {
        py.detach(rt::clock::set_timer_slack_1ns);
        while let Some(tick) = py.detach(|| t.next()) {
            call.record(rt::monotonic_ns().saturating_sub(tick.deadline_ns));
            callback.call1(py, (tick.index,))?;
        }
    }
    let d = t.stats(py)?;
    for (key, q) in [("call_p50_us", 0.5), ("call_p99_us", 0.99)] {
        d.set_item(key, call.quantile_ns(q) as f64 * 1e-3)?;
    }
    d.set_item("call_max_us", call.max_ns() as f64 * 1e-3)?;
    Ok(d)
}

/// Identifies the static Bouc-Wen model from voltages `u` [V] and displacements `y` [µm].
/// Returns a dict of the fit; `piezolin.identify` wraps it in a `Fit`.
#[pyfunction]
#[pyo3(signature = (u, y, *, n = 1.0, free_n = false, max_iterations = 200))]
fn identify_raw<'py>(
    py: Python<'py>,
    u: &Bound<'py, PyAny>,
    y: &Bound<'py, PyAny>,
    n: f64,
    free_n: bool,
    max_iterations: usize,
) -> PyResult<Bound<'py, PyDict>> {
    let (u, y) = (samples(u, "u")?, samples(y, "y")?);
    let (u, y) = (u.as_slice()?, y.as_slice()?);
    let opts = core::IdentifyOptions {
        n: if free_n { core::Exponent::Free } else { core::Exponent::Fixed(n) },
        max_iterations,
    };
    let fit = py.detach(|| core::identify(u, y, &opts)).map_err(|e| match e {
        core::IdentifyError::NotConverged { .. } => IdentificationError::new_err(e.to_string()),
        _ => InputError::new_err(e.to_string()),
    })?;
    let d = PyDict::new(py);
    let p = fit.params;
    d.set_item("model", Py::new(py, PyBoucWen { inner: core::BoucWen::new(p).map_err(|e| param_err(&e))? })?)?;
    d.set_item("offset", fit.offset)?;
    d.set_item("h0", fit.h0)?;
    d.set_item("rmse", fit.rmse)?;
    d.set_item("nrmse", fit.nrmse)?;
    d.set_item("r2", fit.r2)?;
    d.set_item("iterations", fit.iterations)?;
    d.set_item("invertible", fit.invertible)?;
    d.set_item("invertibility_bound", fit.invertibility_bound)?;
    d.set_item("message", fit.invertibility_message())?;
    let se = fit.std_errors;
    let sd = PyDict::new(py);
    for (k, v) in [("dp", se.dp), ("a", se.a), ("b", se.b), ("gamma", se.gamma), ("offset", se.offset), ("h0", se.h0)] {
        sd.set_item(k, v)?;
    }
    if let Some(n) = se.n {
        sd.set_item("n", n)?;
    }
    d.set_item("std_errors", sd)?;
    d.set_item("samples", u.len())?;
    Ok(d)
}

#[pymodule]
mod _native {
    #[pymodule_export]
    use super::{
        gain, hysteresis_percent, identify_raw, phase_lag_deg, rms_error, tracking_error, IdentificationError,
        InputError, ParameterError, PyBoucWen, PyCompensator, PyLiveHandle, PyPlant, PyRtLoop,
        bare_sleep_loop, callback_loop, request_realtime,
    };

    #[pymodule_init]
    fn init(m: &pyo3::Bound<'_, pyo3::types::PyModule>) -> pyo3::PyResult<()> {
        use pyo3::types::PyModuleMethods;
        m.add("__version__", env!("CARGO_PKG_VERSION"))
    }
}
