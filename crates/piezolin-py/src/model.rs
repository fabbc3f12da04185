//! The model: `BoucWen`, `Compensator` and the loop metrics.

use numpy::PyArray1;
use piezolin_core as core;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::arrays::{batch, check_finite, samples};
use crate::errors::{self, finite_scalar, Cause};
use crate::full_model::PyModel;

/// Static Bouc-Wen hysteresis model of a piezo actuator (voltage in V, displacement in µm).
///
/// y = dp·U − h,  dh = a·dU − b·|dU|·h·|h|^(n−1) − gamma·dU·|h|^n.
/// Starts at rest (U = 0, h = 0). Exact for n = 1 at any sample rate.
#[pyclass(module = "piezolin._native", name = "BoucWen")]
pub struct PyBoucWen {
    pub inner: core::BoucWen,
}

#[pymethods]
impl PyBoucWen {
    #[new]
    #[pyo3(signature = (dp, a, b, gamma, n = 1.0))]
    fn new(dp: f64, a: f64, b: f64, gamma: f64, n: f64) -> PyResult<Self> {
        let p = core::BoucWenParams { dp, a, b, gamma, n };
        Ok(Self { inner: core::BoucWen::new(p).map_err(|e| errors::from_parameter(&e))? })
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
                Ok(v) => v.extract::<f64>().map(Some).map_err(|_| {
                    errors::parameter(format!("{k} must be a number, got {v}"), Cause::named(k).expected("a number"))
                }),
                Err(e) if e.is_instance_of::<pyo3::exceptions::PyKeyError>(d.py()) => Ok(None),
                Err(e) => Err(e),
            }
        };
        let need = |k: &str| -> PyResult<f64> {
            get(k)?.ok_or_else(|| errors::parameter(format!("missing model parameter {k:?}"), Cause::named(k)))
        };
        Self::new(need("dp")?, need("a")?, need("b")?, need("gamma")?, get("n")?.unwrap_or(1.0))
    }

    /// The parameters as a dict {dp, a, b, gamma, n}; `BoucWen.from_dict` reverses it.
    pub fn to_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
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

    /// The displacements [µm, float64] of the model run from its current state over the
    /// voltages `u` [V] (1-D). The model itself does not change (it is a value: `step`
    /// advances it sample by sample).
    fn simulate<'py>(&self, py: Python<'py>, u: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let u = samples(u, "u")?;
        let u = u.as_slice()?;
        check_finite("u", u)?;
        let mut model = self.inner.clone();
        batch(py, u.len(), |y| model.simulate_into(u, y))
    }

    /// Back to rest (U = 0, h = 0).
    fn reset(&mut self) {
        self.inner.reset();
    }

    /// Sets the state: last voltage `u` [V] and hysteresis `h` [µm].
    fn set_state(&mut self, u: f64, h: f64) -> PyResult<()> {
        self.inner.set_state(u, h).map_err(|e| errors::from_parameter(&e))
    }

    fn __repr__(&self) -> String {
        let p = self.inner.params();
        format!("BoucWen(dp={:?}, a={:?}, b={:?}, gamma={:?}, n={:?})", p.dp, p.a, p.b, p.gamma, p.n)
    }

    fn __eq__(&self, other: &Bound<'_, PyAny>) -> bool {
        other.cast::<Self>().is_ok_and(|o| o.borrow().inner == self.inner)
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
/// `model` is a `BoucWen` (hysteresis only) or a `Model` (any hysteresis family, input map,
/// creep, dynamics, dead time); a `Model` with creep, dynamics or a dead time needs the
/// sample rate `fs` [Hz] and gets the complete compensator: a prefilter inverting the
/// dynamics (a centred moving average of the reference over `smoothing_s` [s], default half
/// the lag but at least 0.3 ms, then the lag's exact inverse; 0: no average; a ZVD or ZV
/// `shaper` for the bending mode; `flat_gain=True`: their gain on sines flattened, for a step
/// that dips and overshoots about 3 %), then hysteresis and creep
/// solved together within the sample; a dead time is reported in `delay_s`, not inverted.
/// Holds its own copy of the model, at rest (`keep_state=True`: in the state the model is in).
/// Refuses a model whose output does not rise with the voltage over the limits (for the
/// paper's model dp ≤ sup dh/dU; `margin_um_per_v` is the least slope it keeps) and a negative
/// creep gain (dp + Cr(s) must stay positive-real). Voltages are clipped to [u_min, u_max] V
/// and, with `slew_v_per_s` (a `Model`'s compensator only), moved by at most that rate [V/s]
/// per sample, as the amplifier would; every state advances with the voltage applied.
#[pyclass(module = "piezolin._native", name = "Compensator")]
pub struct PyCompensator {
    inner: Inner,
    /// The most a voltage may move in one sample [V] (`slew_v_per_s / fs`; infinite: no limit).
    max_step_v: f64,
    /// Samples whose voltage step the slew limit cut.
    slewed: u64,
}

/// Which compensator, and whether it was built from a `Model`.
enum Inner {
    Hysteresis(core::Compensator),
    Full(Box<core::ModelCompensator>),
}

impl PyCompensator {
    /// The complete compensator for `model` at `fs_hz` (`None`: the model's own rate, only for
    /// a hysteresis-only model).
    fn full(
        model: &PyModel,
        u_min: f64,
        u_max: f64,
        fs: Option<f64>,
        opts: core::PrefilterOptions,
        keep_state: bool,
    ) -> PyResult<core::ModelCompensator> {
        let mut m = model.inner.clone();
        if !keep_state {
            m.reset();
        }
        match fs {
            Some(fs) => {
                if !(fs.is_finite() && fs > 0.0) {
                    return Err(errors::parameter(
                        format!("fs must be finite and > 0 Hz, got {fs}"),
                        Cause::named("fs").value(fs).expected("finite and > 0 Hz"),
                    ));
                }
                m.set_period(1.0 / fs).map_err(|e| errors::from_parameter(&e))?;
            }
            None if !model.is_static() => {
                return Err(errors::parameter(
                    "a Model with creep, dynamics or a dead time needs the sample rate fs [Hz]",
                    Cause::named("fs"),
                ))
            }
            None => {}
        }
        core::ModelCompensator::new(&m, u_min, u_max, opts).map_err(|e| errors::from_parameter(&e))
    }
}

#[pymethods]
impl PyCompensator {
    #[new]
    #[pyo3(signature = (
        model, *, u_min, u_max, delayed = false, fs = None, smoothing_s = None, shaper = "zvd", keep_state = false,
        slew_v_per_s = None, flat_gain = false
    ))]
    #[allow(clippy::too_many_arguments, clippy::fn_params_excessive_bools)]
    fn new(
        model: &Bound<'_, PyAny>,
        u_min: f64,
        u_max: f64,
        delayed: bool,
        fs: Option<f64>,
        smoothing_s: Option<f64>,
        shaper: &str,
        keep_state: bool,
        slew_v_per_s: Option<f64>,
        flat_gain: bool,
    ) -> PyResult<Self> {
        if let Some(slew) = slew_v_per_s {
            if slew.is_nan() || slew <= 0.0 {
                return Err(errors::parameter(
                    format!("slew_v_per_s must be > 0 V/s, got {slew}"),
                    Cause::named("slew_v_per_s").value(slew).expected("> 0 V/s"),
                ));
            }
        }
        if let Ok(bw) = model.cast::<PyBoucWen>() {
            if let Some(slew) = slew_v_per_s {
                return Err(errors::parameter(
                    format!(
                        "slew_v_per_s = {slew} needs a sample rate: it applies to a Model's compensator (with fs), \
                         not a BoucWen's"
                    ),
                    Cause::named("slew_v_per_s").value(slew),
                ));
            }
            if flat_gain {
                return Err(errors::parameter(
                    "flat_gain=True flattens a Model's prefilter: a BoucWen's compensator has none",
                    Cause::named("flat_gain"),
                ));
            }
            let mut m = bw.borrow().inner.clone();
            if !keep_state {
                m.reset();
            }
            let inner = core::Compensator::new(m, u_min, u_max, delayed).map_err(|e| errors::from_parameter(&e))?;
            return Ok(Self { inner: Inner::Hysteresis(inner), max_step_v: f64::INFINITY, slewed: 0 });
        }
        let Ok(full) = model.cast::<PyModel>() else {
            return Err(errors::parameter(
                format!("model must be a BoucWen or a Model, got {}", model.get_type().name()?),
                Cause::named("model"),
            ));
        };
        if delayed {
            return Err(errors::parameter(
                "delayed=True is the hysteresis-only variant: pass a BoucWen",
                Cause::named("delayed"),
            ));
        }
        let shaper = match shaper {
            "zvd" => core::ShaperKind::Zvd,
            "zv" => core::ShaperKind::Zv,
            other => {
                return Err(errors::parameter(
                    format!("shaper must be \"zvd\" or \"zv\", got {other:?}"),
                    Cause::named("shaper").expected("\"zvd\" or \"zv\""),
                ))
            }
        };
        if let (Some(slew), None) = (slew_v_per_s, fs) {
            return Err(errors::parameter(
                format!("slew_v_per_s = {slew} needs the sample rate fs [Hz]"),
                Cause::named("fs"),
            ));
        }
        let opts = core::PrefilterOptions { smoothing_s, shaper, flat_gain };
        let comp = Self::full(&full.borrow(), u_min, u_max, fs, opts, keep_state)?;
        let max_step_v = slew_v_per_s.map_or(f64::INFINITY, |slew| slew * comp.period_s());
        Ok(Self { inner: Inner::Full(Box::new(comp)), max_step_v, slewed: 0 })
    }

    /// The voltage [V] for one reference sample [µm], causally: with a prefilter the output
    /// follows the reference `delay_s` late. A non-finite reference holds the last voltage
    /// and counts a fault: the prefilter leaves it out, and a `Model`'s creep, lag and mode
    /// advance with the held voltage, as the actuator's do.
    fn step(&mut self, yr: f64) -> f64 {
        let (max, slewed) = (self.max_step_v, &mut self.slewed);
        match &mut self.inner {
            Inner::Hysteresis(c) => c.step(yr),
            Inner::Full(c) => {
                let last = c.u_v();
                c.step_limited(yr, |u| slew(last, u, max, slewed)).0
            }
        }
    }

    /// Voltages [V] for a whole reference [µm] (1-D), advancing the state. The reference is
    /// known in advance, so sample k is computed from yr[k + delay] (the last sample repeated
    /// past the end): the actuator's output is on time. Raises InputError naming the first
    /// non-finite sample, and then changes nothing.
    fn compensate<'py>(&mut self, py: Python<'py>, yr: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let yr = samples(yr, "yr")?;
        let yr = yr.as_slice()?;
        check_finite("yr", yr)?;
        match &mut self.inner {
            Inner::Hysteresis(c) => batch(py, yr.len(), |u| c.compensate_into(yr, u)),
            Inner::Full(c) => {
                let (max, slewed) = (self.max_step_v, &mut self.slewed);
                batch(py, yr.len(), |u| c.compensate_preview_limited_into(yr, u, |last, v| slew(last, v, max, slewed)))
            }
        }
    }

    /// Back to rest, counters cleared.
    fn reset(&mut self) {
        match &mut self.inner {
            Inner::Hysteresis(c) => c.reset(),
            Inner::Full(c) => c.reset(),
        }
        self.slewed = 0;
    }

    /// Samples whose voltage step `slew_v_per_s` cut (0 without it).
    #[getter]
    fn slewed(&self) -> u64 {
        self.slewed
    }

    /// A copy of the internal model with its current state (a BoucWen or a Model, as given).
    #[getter]
    fn model(&self, py: Python<'_>) -> PyResult<Py<PyAny>> {
        Ok(match &self.inner {
            Inner::Hysteresis(c) => Py::new(py, PyBoucWen { inner: c.model().clone() })?.into_any(),
            Inner::Full(c) => Py::new(py, PyModel { inner: c.model() })?.into_any(),
        })
    }
    /// Lower voltage limit [V].
    #[getter]
    fn u_min(&self) -> f64 {
        match &self.inner {
            Inner::Hysteresis(c) => c.u_min(),
            Inner::Full(c) => c.u_min(),
        }
    }
    /// Upper voltage limit [V].
    #[getter]
    fn u_max(&self) -> f64 {
        match &self.inner {
            Inner::Hysteresis(c) => c.u_max(),
            Inner::Full(c) => c.u_max(),
        }
    }
    /// Whether this is the one-sample-delay variant.
    #[getter]
    fn delayed(&self) -> bool {
        match &self.inner {
            Inner::Hysteresis(c) => c.delayed(),
            Inner::Full(_) => false,
        }
    }
    /// How late `step`'s output follows a slow reference [s] (the prefilter's delay; 0 for
    /// hysteresis only). `compensate` previews by this much.
    #[getter]
    fn delay_s(&self) -> f64 {
        match &self.inner {
            Inner::Hysteresis(_) => 0.0,
            Inner::Full(c) => c.delay_s(),
        }
    }
    /// `delay_s` rounded up to whole samples (0 for hysteresis only): begin a reference given
    /// to `compensate` with this many samples of its first value, as the daemon does, or its
    /// first voltage is computed from where the reference is `delay_s` later (a jump at the
    /// start).
    #[getter]
    fn lead_samples(&self) -> usize {
        match &self.inner {
            Inner::Hysteresis(_) => 0,
            Inner::Full(c) => c.lead_samples(),
        }
    }
    /// Non-finite reference samples met by `step` (each held the last voltage).
    #[getter]
    fn faults(&self) -> u64 {
        match &self.inner {
            Inner::Hysteresis(c) => c.faults(),
            Inner::Full(c) => c.faults(),
        }
    }
    /// Samples clipped to a voltage limit.
    #[getter]
    fn clipped(&self) -> u64 {
        match &self.inner {
            Inner::Hysteresis(c) => c.clipped(),
            Inner::Full(c) => c.clipped(),
        }
    }

    /// The invertibility margin [µm/V]: the least slope of the static part within the limits
    /// over the states it can reach (dp − sup dh/dU for the paper's model); > 0.
    #[getter]
    fn margin_um_per_v(&self) -> f64 {
        match &self.inner {
            Inner::Hysteresis(c) => {
                let p = c.model().params();
                p.dp - p.max_slope(p.saturation_pow_n())
            }
            Inner::Full(c) => c.margin_um_per_v(),
        }
    }

    fn __repr__(&self, py: Python<'_>) -> PyResult<String> {
        let model = self.model(py)?.bind(py).repr()?.to_string();
        Ok(format!(
            "Compensator({model}, u_min={:?}, u_max={:?}, delayed={}, delay_s={:?}, margin_um_per_v={:?})",
            self.u_min(),
            self.u_max(),
            if self.delayed() { "True" } else { "False" },
            self.delay_s(),
            self.margin_um_per_v()
        ))
    }
}

/// Largest vertical width of the (x, y) loop over its output's peak |y| (or span, with
/// span=True), in percent. Pass whole steady periods.
#[pyfunction]
#[pyo3(signature = (x, y, *, span = false))]
pub fn hysteresis_percent(py: Python<'_>, x: &Bound<'_, PyAny>, y: &Bound<'_, PyAny>, span: bool) -> PyResult<f64> {
    let (x, y) = (samples(x, "x")?, samples(y, "y")?);
    let (x, y) = (x.as_slice()?, y.as_slice()?);
    let norm = if span { core::Normalization::Span } else { core::Normalization::Peak };
    py.detach(|| core::hysteresis_percent(x, y, norm)).map_err(|e| errors::from_input(&e))
}

/// `hysteresis_percent` accumulated over a series given in parts (a long record read in
/// chunks), in memory that does not grow with it: `LoopWidth(x_min, x_max)` with the range of
/// every x to come, `add(x, y)` for each part in order, then `hysteresis_percent()`, the
/// number `hysteresis_percent` gives on the whole series.
#[pyclass(module = "piezolin._native", name = "LoopWidth")]
pub struct PyLoopWidth {
    inner: core::LoopWidth,
}

#[pymethods]
impl PyLoopWidth {
    #[new]
    fn new(x_min: f64, x_max: f64) -> PyResult<Self> {
        Ok(Self { inner: core::LoopWidth::new(x_min, x_max).map_err(|e| errors::from_input(&e))? })
    }

    /// Adds the next part of the series (x within [x_min, x_max]).
    fn add(&mut self, py: Python<'_>, x: &Bound<'_, PyAny>, y: &Bound<'_, PyAny>) -> PyResult<()> {
        let (x, y) = (samples(x, "x")?, samples(y, "y")?);
        let (x, y) = (x.as_slice()?, y.as_slice()?);
        let inner = &mut self.inner;
        py.detach(|| inner.add(x, y)).map_err(|e| errors::from_input(&e))
    }

    /// Samples added so far.
    #[getter]
    fn samples(&self) -> usize {
        self.inner.samples()
    }

    /// Hysteresis [%] of the samples added (over the output's peak, or its span with span=True).
    #[pyo3(signature = (*, span = false))]
    fn hysteresis_percent(&self, span: bool) -> PyResult<f64> {
        let norm = if span { core::Normalization::Span } else { core::Normalization::Peak };
        self.inner.percent(norm).map_err(|e| errors::from_input(&e))
    }
}

/// Phase of the reference's fundamental at `f` [Hz] minus the output's, in degrees, by DFT
/// over whole periods sampled at `fs` [Hz].
#[pyfunction]
pub fn phase_lag_deg(
    py: Python<'_>,
    reference: &Bound<'_, PyAny>,
    output: &Bound<'_, PyAny>,
    fs: f64,
    f: f64,
) -> PyResult<f64> {
    let (r, o) = (samples(reference, "reference")?, samples(output, "output")?);
    let (r, o) = (r.as_slice()?, o.as_slice()?);
    py.detach(|| core::phase_lag_deg(r, o, fs, f)).map_err(|e| errors::from_input(&e))
}

/// Output fundamental amplitude over the reference's at `f` [Hz], sampled at `fs` [Hz].
#[pyfunction]
pub fn gain(py: Python<'_>, reference: &Bound<'_, PyAny>, output: &Bound<'_, PyAny>, fs: f64, f: f64) -> PyResult<f64> {
    let (r, o) = (samples(reference, "reference")?, samples(output, "output")?);
    let (r, o) = (r.as_slice()?, o.as_slice()?);
    py.detach(|| core::gain(r, o, fs, f)).map_err(|e| errors::from_input(&e))
}

/// Tracking error of `output` against `reference`: (rms, max, nrmse), same unit as the inputs.
#[pyfunction]
pub fn tracking_error(
    py: Python<'_>,
    reference: &Bound<'_, PyAny>,
    output: &Bound<'_, PyAny>,
) -> PyResult<(f64, f64, f64)> {
    let (r, o) = (samples(reference, "reference")?, samples(output, "output")?);
    let (r, o) = (r.as_slice()?, o.as_slice()?);
    let t = py.detach(|| core::tracking_error(r, o)).map_err(|e| errors::from_input(&e))?;
    Ok((t.rms, t.max, t.nrmse))
}

/// RMS of `output − reference`.
#[pyfunction]
pub fn rms_error(py: Python<'_>, reference: &Bound<'_, PyAny>, output: &Bound<'_, PyAny>) -> PyResult<f64> {
    Ok(tracking_error(py, reference, output)?.0)
}

/// [`core::slew_limited`], counting a cut in `slewed`.
fn slew(last_v: f64, u_v: f64, max_step_v: f64, slewed: &mut u64) -> f64 {
    let v = core::slew_limited(last_v, u_v, max_step_v);
    if v != u_v {
        *slewed += 1;
    }
    v
}
