//! The complete actuator model (hysteresis, creep, lag, bending mode) as `Model`, and its
//! identification `identify_model_raw`.

use numpy::PyArray1;
use piezolin_core as core;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use crate::arrays::{batch, check_finite, samples};
use crate::errors::{self, Cause};
use crate::identify::{identify_error, PyFitResult};
use crate::model::PyBoucWen;

/// The actuator model y = G(s)·[dp·U − h(U) + Cr(s)·U] (voltage in V, displacement in µm).
///
/// `hysteresis` is the static Bouc-Wen part (dp included); `creep` a list of (k_um_per_v,
/// tau_s) first-order modes, Cr(s) = Σ k/(τs + 1); `lag_tau_s` a first-order lag [s] (None or
/// 0: none); `bending` the first bending mode as (freq_hz, damping) or None. Every part is
/// discretized exactly for the rate given to `simulate`. With hysteresis only it computes
/// exactly what `BoucWen` does. Starts at rest.
#[pyclass(module = "piezolin._native", name = "Model")]
pub struct PyModel {
    pub inner: core::Model,
}

/// The rate a `Model` is discretized at before it is told one [Hz]: only its state matters
/// until `simulate` or a `Compensator` gives the real rate.
const UNSET_RATE_HZ: f64 = 1.0;

/// The Bouc-Wen parameters of a model's hysteresis: the one family Python builds models of
/// (`Model(hysteresis=BoucWen)`, `identify`).
pub fn bouc_wen(p: &core::ModelParams) -> core::BoucWenParams {
    p.hysteresis.bouc_wen().expect("Python builds Bouc-Wen models only")
}

impl PyModel {
    /// A model at rest for `params`; errors name the bad parameter.
    pub fn from_params(params: core::ModelParams) -> PyResult<Self> {
        let inner = core::Model::new(params, UNSET_RATE_HZ).map_err(|e| errors::from_parameter(&e))?;
        Ok(Self { inner })
    }

    /// Whether the model has more than hysteresis.
    pub fn is_hysteresis_only(&self) -> bool {
        let p = self.inner.params();
        p.creep.is_empty() && p.lag_tau_s.is_none_or(|t| t == 0.0) && p.bending.is_none()
    }
}

#[pymethods]
impl PyModel {
    #[new]
    #[pyo3(signature = (hysteresis, *, creep = None, lag_tau_s = None, bending = None))]
    fn new(
        hysteresis: PyRef<'_, PyBoucWen>,
        creep: Option<Vec<(f64, f64)>>,
        lag_tau_s: Option<f64>,
        bending: Option<(f64, f64)>,
    ) -> PyResult<Self> {
        let params = core::ModelParams {
            creep: creep
                .unwrap_or_default()
                .into_iter()
                .map(|(k_um_per_v, tau_s)| core::CreepMode { k_um_per_v, tau_s })
                .collect(),
            lag_tau_s,
            bending: bending.map(|(freq_hz, damping)| core::BendingMode { freq_hz, damping }),
            ..core::ModelParams::hysteresis_only(hysteresis.inner.params())
        };
        Self::from_params(params)
    }

    /// The hysteresis part (at rest).
    #[getter]
    fn hysteresis(&self) -> PyResult<PyBoucWen> {
        let inner = core::BoucWen::new(bouc_wen(self.inner.params())).map_err(|e| errors::from_parameter(&e))?;
        Ok(PyBoucWen { inner })
    }
    /// Creep modes as (k_um_per_v, tau_s).
    #[getter]
    fn creep(&self) -> Vec<(f64, f64)> {
        self.inner.params().creep.iter().map(|m| (m.k_um_per_v, m.tau_s)).collect()
    }
    /// First-order lag time constant [s], or None.
    #[getter]
    fn lag_tau_s(&self) -> Option<f64> {
        self.inner.params().lag_tau_s
    }
    /// The bending mode as (freq_hz, damping), or None.
    #[getter]
    fn bending(&self) -> Option<(f64, f64)> {
        self.inner.params().bending.map(|b| (b.freq_hz, b.damping))
    }
    /// Creep's share of the static gain at DC, Σ k [µm/V].
    #[getter]
    fn creep_dc_gain_um_per_v(&self) -> f64 {
        self.inner.params().creep.iter().map(|m| m.k_um_per_v).sum()
    }
    /// Last applied voltage [V].
    #[getter]
    fn u(&self) -> f64 {
        self.inner.u()
    }
    /// Displacement at the end of the last sample [µm].
    #[getter]
    fn y(&self) -> f64 {
        self.inner.y()
    }

    /// The displacements [µm, float64] of the model run from its current state over the
    /// voltages `u` [V] (1-D, each held for one sample at `fs` Hz). The model itself does not
    /// change (it is a value: run a copy, or `Compensator`, to carry a state on).
    fn simulate<'py>(&self, py: Python<'py>, u: &Bound<'py, PyAny>, fs: f64) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let u = samples(u, "u")?;
        let u = u.as_slice()?;
        check_finite("u", u)?;
        if !(fs.is_finite() && fs > 0.0) {
            return Err(errors::parameter(
                format!("fs must be finite and > 0 Hz, got {fs}"),
                Cause::named("fs").value(fs).expected("finite and > 0 Hz"),
            ));
        }
        let mut model = self.inner.clone();
        // Cannot fail: lengths agree and the rate was checked.
        batch(py, u.len(), |y| {
            let _ = model.simulate_into(u, fs, y);
        })
    }

    /// Back to rest.
    fn reset(&mut self) {
        self.inner.reset();
    }

    /// The parameters as plain data: {"hysteresis": {dp, a, b, gamma, n}, "creep": [[k_um_per_v,
    /// tau_s], ...], "lag_tau_s": float | None, "bending": [freq_hz, damping] | None}.
    fn to_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        d.set_item("hysteresis", self.hysteresis()?.to_dict(py)?)?;
        let creep = PyList::empty(py);
        for (k, tau) in self.creep() {
            creep.append(PyList::new(py, [k, tau])?)?;
        }
        d.set_item("creep", creep)?;
        d.set_item("lag_tau_s", self.lag_tau_s())?;
        d.set_item("bending", self.bending().map(|(f, z)| PyList::new(py, [f, z])).transpose()?)?;
        Ok(d)
    }

    fn __repr__(&self) -> String {
        let p = self.inner.params();
        let h = bouc_wen(p);
        let lag = p.lag_tau_s.map_or_else(|| "None".to_owned(), |t| format!("{t:?}"));
        let bending = p.bending.map_or_else(|| "None".to_owned(), |b| format!("({:?}, {:?})", b.freq_hz, b.damping));
        format!(
            "Model(BoucWen(dp={:?}, a={:?}, b={:?}, gamma={:?}, n={:?}), creep=<{} modes>, lag_tau_s={lag}, bending={bending})",
            h.dp,
            h.a,
            h.b,
            h.gamma,
            h.n,
            p.creep.len(),
        )
    }

    fn __eq__(&self, other: &Bound<'_, PyAny>) -> bool {
        other.cast::<Self>().is_ok_and(|o| o.borrow().inner.params() == self.inner.params())
    }

    fn __copy__(&self) -> Self {
        Self { inner: self.inner.clone() }
    }

    fn __deepcopy__(&self, _memo: &Bound<'_, PyAny>) -> Self {
        self.__copy__()
    }
}

/// Identifies the complete model from voltages `u` [V] and displacements `y` [µm] sampled at
/// `fs` [Hz]: creep gains on the time constants `creep_taus_s` (empty: no creep; those of
/// `creep_shared_from_s` [s] and more share one gain), a lag
/// (`lag`), a bending mode (`bending`), then the hysteresis on what is left. `step_max_v`
/// bounds the voltage step the dynamics are fitted on (keep it within the amplifier's
/// one-sample slew); `steps_at` names the steps fitted together by their first samples
/// (default, empty: the record's smallest size class). `y` may hold NaN where a reading is
/// missing. Options left None take the core's defaults (`identify_defaults()`).
/// Returns the model and the fit of its output error.
#[pyfunction]
#[pyo3(signature = (
    u, y, *, fs, creep_taus_s, lag, bending, creep_shared_from_s = None, min_hold_s = None, step_window_s = None,
    step_max_v = None, steps_at = Vec::new(), n = 1.0, free_n = false, max_iterations = None
))]
#[allow(clippy::too_many_arguments, clippy::fn_params_excessive_bools)]
pub fn identify_model_raw<'py>(
    py: Python<'py>,
    u: &Bound<'py, PyAny>,
    y: &Bound<'py, PyAny>,
    fs: f64,
    creep_taus_s: Vec<f64>,
    lag: bool,
    bending: bool,
    creep_shared_from_s: Option<f64>,
    min_hold_s: Option<f64>,
    step_window_s: Option<f64>,
    step_max_v: Option<f64>,
    steps_at: Vec<usize>,
    n: f64,
    free_n: bool,
    max_iterations: Option<usize>,
) -> PyResult<(PyModel, PyFitResult)> {
    let (u, y) = (samples(u, "u")?, samples(y, "y")?);
    let (u, y) = (u.as_slice()?, y.as_slice()?);
    let d = core::ModelIdentifyOptions::new(fs);
    let opts = core::ModelIdentifyOptions {
        creep_taus_s,
        creep_shared_from_s,
        lag,
        bending,
        min_hold_s: min_hold_s.unwrap_or(d.min_hold_s),
        step_window_s: step_window_s.unwrap_or(d.step_window_s),
        step_max_v: step_max_v.unwrap_or(d.step_max_v),
        steps_at,
        hysteresis: core::IdentifyOptions {
            n: if free_n { core::Exponent::Free } else { core::Exponent::Fixed(n) },
            max_iterations: max_iterations.unwrap_or(d.hysteresis.max_iterations),
        },
        ..d
    };
    let fit = py.detach(|| core::identify_model(u, y, &opts)).map_err(|e| identify_error(&e))?;
    let result = PyFitResult::from_fit(py, &fit.fit, u.len(), fit.steps)?;
    Ok((PyModel::from_params(fit.model)?, result))
}
