//! Identification of the static Bouc-Wen model from a record (`identify_raw`) and the result
//! of every identification (`FitResult`).

use piezolin_core as core;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::arrays::samples;
use crate::errors::{self, IdentificationError};
use crate::families::hysteresis_object;

/// The result of `identify_raw` and `identify_model_raw`; `piezolin.identify` wraps it in a
/// `Fit`.
#[pyclass(module = "piezolin._native", name = "FitResult", frozen)]
pub struct PyFitResult {
    /// The identified hysteresis, at rest (`BoucWen`, `GeneralizedBoucWen` or
    /// `PrandtlIshlinskii`).
    #[pyo3(get)]
    model: Py<PyAny>,
    /// Output offset c [µm]: the record is y ≈ dp·u − h + c.
    #[pyo3(get)]
    offset: f64,
    /// Hysteresis state at the record's first sample [µm].
    #[pyo3(get)]
    h0: f64,
    /// RMS output error [µm].
    #[pyo3(get)]
    rmse: f64,
    /// rmse / std(y).
    #[pyo3(get)]
    nrmse: f64,
    /// 1 − SSR/SST.
    #[pyo3(get)]
    r2: f64,
    /// Gauss-Newton iterations taken.
    #[pyo3(get)]
    iterations: usize,
    /// Whether dp > sup dh/dU, i.e. the model can serve as a compensator.
    #[pyo3(get)]
    invertible: bool,
    /// sup dh/dU from rest [µm/V] (the paper's family; NaN for the others).
    #[pyo3(get)]
    invertibility_bound: f64,
    /// The least slope of the static model over the voltages reachable within
    /// `voltage_range_v` [µm/V] (`dp − sup dh/dU` for the paper's family): > 0 to compensate.
    #[pyo3(get)]
    margin_um_per_v: f64,
    /// The voltages [V] the fit was held invertible over (the record's range by default).
    #[pyo3(get)]
    voltage_range_v: (f64, f64),
    /// Why the model cannot serve as a compensator, or None.
    #[pyo3(get)]
    message: Option<String>,
    /// Samples in the record.
    #[pyo3(get)]
    samples: usize,
    /// The first samples of the steps the dynamics were fitted on (empty for the static fit).
    #[pyo3(get)]
    steps: Vec<usize>,
    std_errors: Vec<(String, f64)>,
}

#[pymethods]
impl PyFitResult {
    /// One-sigma standard errors by parameter name (dp, a, b, gamma, offset, h0, and n when
    /// it was fitted; alpha, beta[i], p0_um_per_v, weight_um_per_v[i], c2_per_v, c3_per_v2 for
    /// the other families and the map).
    #[getter]
    fn std_errors<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        for (k, v) in &self.std_errors {
            d.set_item(k, *v)?;
        }
        Ok(d)
    }

    fn __repr__(&self) -> String {
        format!(
            "FitResult(rmse={:?}, r2={:?}, iterations={}, invertible={})",
            self.rmse,
            self.r2,
            self.iterations,
            if self.invertible { "True" } else { "False" }
        )
    }
}

/// Identifies the static Bouc-Wen model from voltages `u` [V] and displacements `y` [µm].
/// `max_iterations` None: the core's default (`identify_defaults()`).
#[pyfunction]
#[pyo3(signature = (u, y, *, n = 1.0, free_n = false, max_iterations = None))]
pub fn identify_raw<'py>(
    py: Python<'py>,
    u: &Bound<'py, PyAny>,
    y: &Bound<'py, PyAny>,
    n: f64,
    free_n: bool,
    max_iterations: Option<usize>,
) -> PyResult<PyFitResult> {
    let (u, y) = (samples(u, "u")?, samples(y, "y")?);
    let (u, y) = (u.as_slice()?, y.as_slice()?);
    let opts = core::IdentifyOptions {
        n: if free_n { core::Exponent::Free } else { core::Exponent::Fixed(n) },
        max_iterations: max_iterations.unwrap_or(core::IdentifyOptions::default().max_iterations),
    };
    let fit = py.detach(|| core::identify(u, y, &opts)).map_err(|e| identify_error(&e))?;
    PyFitResult::from_fit(py, &fit, u.len(), Vec::new())
}

/// The identification options' defaults, defined once in the core (`IdentifyOptions`,
/// `ModelIdentifyOptions`): `max_iterations`, `min_hold_s` [s], `step_window_s` [s],
/// `step_max_v` [V].
#[pyfunction]
pub fn identify_defaults(py: Python<'_>) -> PyResult<Bound<'_, PyDict>> {
    let d = core::ModelIdentifyOptions::new(1.0);
    let out = PyDict::new(py);
    out.set_item("max_iterations", d.hysteresis.max_iterations)?;
    out.set_item("min_hold_s", d.min_hold_s)?;
    out.set_item("step_window_s", d.step_window_s)?;
    out.set_item("step_max_v", d.step_max_v)?;
    Ok(out)
}

/// The identification error as the Python exception that names its cause.
pub fn identify_error(e: &core::IdentifyError) -> PyErr {
    match e {
        core::IdentifyError::NotConverged { .. } | core::IdentifyError::NoInvertibleFit { .. } => {
            IdentificationError::new_err(e.to_string())
        }
        core::IdentifyError::Input(i) => errors::from_input(i),
        core::IdentifyError::ConstantInput { value } => {
            errors::input(e.to_string(), errors::Cause::named("u").value(*value))
        }
        core::IdentifyError::TooFewReversals { .. }
        | core::IdentifyError::NoLongHold { .. }
        | core::IdentifyError::NoStep { .. } => errors::input(e.to_string(), errors::Cause::named("u")),
        core::IdentifyError::StepsWithoutReadings { .. } => errors::input(e.to_string(), errors::Cause::named("y")),
    }
}

impl PyFitResult {
    /// The result for `fit`, identified from `samples` samples (the dynamics on `steps`).
    pub fn from_fit(py: Python<'_>, fit: &core::Fit, samples: usize, steps: Vec<usize>) -> PyResult<Self> {
        // The paper's bound holds for every voltage.
        let range = (f64::NEG_INFINITY, f64::INFINITY);
        Self::from_family_fit(py, &core::HysteresisFit::from_paper(fit, range), samples, steps)
    }

    /// The result for a family's `fit` (`identify_model`'s), from `samples` samples (the
    /// dynamics on `steps`).
    pub fn from_family_fit(
        py: Python<'_>,
        fit: &core::HysteresisFit,
        samples: usize,
        steps: Vec<usize>,
    ) -> PyResult<Self> {
        Ok(Self {
            model: hysteresis_object(py, &fit.hysteresis)?,
            offset: fit.offset,
            h0: fit.h0,
            rmse: fit.rmse,
            nrmse: fit.nrmse,
            r2: fit.r2,
            iterations: fit.iterations,
            invertible: fit.invertible,
            invertibility_bound: fit.invertibility_bound,
            margin_um_per_v: fit.margin_um_per_v,
            voltage_range_v: fit.voltage_range_v,
            message: fit.invertibility_message(),
            samples,
            steps,
            std_errors: fit.std_errors.clone(),
        })
    }
}
