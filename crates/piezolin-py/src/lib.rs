//! Python bindings of `piezolin-core`: the module `piezolin._native`.
//!
//! Thin by design: argument conversion, error mapping and GIL release around batch work.
//! Every computation lives in the core crate.

// Doc comments here become Python docstrings (no Markdown), and pyo3 hands arguments by value.
#![allow(clippy::doc_markdown, clippy::needless_pass_by_value)]

use numpy::{PyArray1, PyArrayMethods, PyReadonlyArray1, PyUntypedArrayMethods};
use piezolin_core as core;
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

fn first_non_finite(name: &str, xs: &[f64]) -> PyResult<()> {
    match xs.iter().position(|x| !x.is_finite()) {
        Some(i) => Err(InputError::new_err(format!(
            "{name}[{i}] is {}; every sample must be finite",
            xs[i]
        ))),
        None => Ok(()),
    }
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
/// optional; the defaults are the default plant. `creep` is a list of (gain, tau_s) modes,
/// `bending` is (freq_hz, damping) or None, `model` a BoucWen with the true parameters.
#[pyclass(module = "piezolin._native", name = "Plant")]
pub struct PyPlant {
    inner: core::Plant,
}

#[pymethods]
impl PyPlant {
    #[new]
    #[pyo3(signature = (
        *, dac_full_scale_v = 10.0, amp_gain = 10.0, amp_bandwidth_hz = 5000.0,
        amp_slew_v_per_s = 1e5, amp_limit_v = 100.0, overvoltage_v = 80.0, watchdog_s = 0.05,
        watchdog_ramp_v_per_s = 400.0, model = None, creep = None, lag_tau_s = 1e-3,
        bending = None, noise_um = 0.010, offset_um = 0.0, resolution_um = 0.001, seed = 1
    ))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        dac_full_scale_v: f64,
        amp_gain: f64,
        amp_bandwidth_hz: f64,
        amp_slew_v_per_s: f64,
        amp_limit_v: f64,
        overvoltage_v: f64,
        watchdog_s: f64,
        watchdog_ramp_v_per_s: f64,
        model: Option<PyRef<'_, PyBoucWen>>,
        creep: Option<Vec<(f64, f64)>>,
        lag_tau_s: f64,
        bending: Option<(f64, f64)>,
        noise_um: f64,
        offset_um: f64,
        resolution_um: f64,
        seed: u64,
    ) -> PyResult<Self> {
        let defaults = core::PlantParams::default();
        let p = core::PlantParams {
            dac: core::Dac { full_scale_v: dac_full_scale_v, gain: amp_gain },
            amp_bandwidth_hz,
            amp_slew_v_per_s,
            amp_limit_v,
            overvoltage_v,
            watchdog_s,
            watchdog_ramp_v_per_s,
            model: model.map_or(defaults.model, |m| m.inner.params()),
            creep: creep.map_or(defaults.creep, |c| {
                c.into_iter().map(|(gain, tau_s)| core::CreepMode { gain, tau_s }).collect()
            }),
            lag_tau_s,
            bending: bending.map(|(freq_hz, damping)| core::BendingMode { freq_hz, damping }),
            noise_um,
            offset_um,
            resolution_um,
            seed,
        };
        Ok(Self { inner: core::Plant::new(p).map_err(|e| param_err(&e))? })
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
        InputError, ParameterError, PyBoucWen, PyCompensator, PyPlant,
    };

    #[pymodule_init]
    fn init(m: &pyo3::Bound<'_, pyo3::types::PyModule>) -> pyo3::PyResult<()> {
        use pyo3::types::PyModuleMethods;
        m.add("__version__", env!("CARGO_PKG_VERSION"))
    }
}
