//! The complete actuator model (hysteresis of any family, input map, creep, lag, bending
//! mode, dead time) as `Model`, and its identification `identify_model_raw`.

use numpy::PyArray1;
use piezolin_core as core;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use crate::arrays::{batch, check_finite, samples};
use crate::errors::{self, Cause};
use crate::families::{family_key, hysteresis_object, hysteresis_params};
use crate::identify::{identify_error, PyFitResult};

/// The actuator model y = G(s)·[S(φ(U)) + Cr(s)·U], delayed by a dead time (voltage in V,
/// displacement in µm).
///
/// `hysteresis` is the static part S, any family: a `BoucWen` (the paper's, dp included), a
/// `GeneralizedBoucWen` or a `PrandtlIshlinskii`; `input_map` (c2_per_v, c3_per_v2) the
/// field-dependent gain φ(U) = U + c2·U² + c3·U³ in front of it (None: the identity);
/// `creep` a list of (k_um_per_v, tau_s) first-order modes, Cr(s) = Σ k/(τs + 1);
/// `lag_tau_s` a first-order lag [s] (None or 0: none); `bending` the first bending mode as
/// (freq_hz, damping) or None; `dead_time_s` a pure delay of the output [s];
/// `voltage_range_v` (lo, hi) the voltages the model is valid for (the generalized
/// Bouc-Wen's state must stay bounded and the map rise over it; default ±10 kV). Every part is
/// discretized exactly for the rate given to `simulate`. With the paper's hysteresis only it
/// computes exactly what `BoucWen` does. Starts at rest.
#[pyclass(module = "piezolin._native", name = "Model")]
pub struct PyModel {
    pub inner: core::Model,
}

/// The rate a `Model` is discretized at before it is told one [Hz]: only its state matters
/// until `simulate` or a `Compensator` gives the real rate.
const UNSET_RATE_HZ: f64 = 1.0;

impl PyModel {
    /// A model at rest for `params`; errors name the bad parameter.
    pub fn from_params(params: core::ModelParams) -> PyResult<Self> {
        let inner = core::Model::new(params, UNSET_RATE_HZ).map_err(|e| errors::from_parameter(&e))?;
        Ok(Self { inner })
    }

    /// Whether the model is the paper's Bouc-Wen alone (no map, creep, dynamics or delay):
    /// the hysteresis compensator serves it.
    pub fn is_plain_bouc_wen(&self) -> bool {
        let p = self.inner.params();
        p.hysteresis.bouc_wen().is_some() && p.input_map.is_none() && self.is_static()
    }

    /// Whether the model has no creep, dynamics or delay (a compensator needs no rate).
    pub fn is_static(&self) -> bool {
        let p = self.inner.params();
        p.creep.is_empty() && p.lag_tau_s.is_none_or(|t| t == 0.0) && p.bending.is_none() && p.dead_time_s == 0.0
    }
}

#[pymethods]
impl PyModel {
    #[new]
    #[pyo3(signature = (
        hysteresis, *, creep = None, lag_tau_s = None, bending = None, input_map = None, dead_time_s = 0.0,
        voltage_range_v = None
    ))]
    fn new(
        hysteresis: &Bound<'_, PyAny>,
        creep: Option<Vec<(f64, f64)>>,
        lag_tau_s: Option<f64>,
        bending: Option<(f64, f64)>,
        input_map: Option<(f64, f64)>,
        dead_time_s: f64,
        voltage_range_v: Option<(f64, f64)>,
    ) -> PyResult<Self> {
        let d = core::ModelParams::hysteresis_only(hysteresis_params(hysteresis)?);
        let params = core::ModelParams {
            creep: creep
                .unwrap_or_default()
                .into_iter()
                .map(|(k_um_per_v, tau_s)| core::CreepMode { k_um_per_v, tau_s })
                .collect(),
            lag_tau_s,
            bending: bending.map(|(freq_hz, damping)| core::BendingMode { freq_hz, damping }),
            input_map: input_map.map(|(c2_per_v, c3_per_v2)| core::InputMap { c2_per_v, c3_per_v2 }),
            dead_time_s,
            voltage_range_v: voltage_range_v.unwrap_or(d.voltage_range_v),
            ..d
        };
        Self::from_params(params)
    }

    /// The hysteresis part, at rest: a BoucWen, GeneralizedBoucWen or PrandtlIshlinskii.
    #[getter]
    fn hysteresis(&self, py: Python<'_>) -> PyResult<Py<PyAny>> {
        hysteresis_object(py, &self.inner.params().hysteresis)
    }
    /// The hysteresis family: "bouc-wen", "generalized-bouc-wen" or "prandtl-ishlinskii".
    #[getter]
    fn family(&self) -> &'static str {
        family_key(&self.inner.params().hysteresis)
    }
    /// The input map as (c2_per_v, c3_per_v2), or None.
    #[getter]
    fn input_map(&self) -> Option<(f64, f64)> {
        self.inner.params().input_map.map(|m| (m.c2_per_v, m.c3_per_v2))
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
    /// Pure delay of the output [s].
    #[getter]
    fn dead_time_s(&self) -> f64 {
        self.inner.params().dead_time_s
    }
    /// The voltages the model is valid for, (lo, hi) [V].
    #[getter]
    fn voltage_range_v(&self) -> (f64, f64) {
        self.inner.params().voltage_range_v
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

    /// The parameters as plain data: {"family": str, "hysteresis": {the family's keys},
    /// "input_map": [c2_per_v, c3_per_v2] | None, "creep": [[k_um_per_v, tau_s], ...],
    /// "lag_tau_s": float | None, "bending": [freq_hz, damping] | None, "dead_time_s": float}.
    fn to_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        d.set_item("family", self.family())?;
        d.set_item("hysteresis", self.hysteresis(py)?.bind(py).call_method0("to_dict")?)?;
        d.set_item("input_map", self.input_map().map(|(a, b)| PyList::new(py, [a, b])).transpose()?)?;
        let creep = PyList::empty(py);
        for (k, tau) in self.creep() {
            creep.append(PyList::new(py, [k, tau])?)?;
        }
        d.set_item("creep", creep)?;
        d.set_item("lag_tau_s", self.lag_tau_s())?;
        d.set_item("bending", self.bending().map(|(f, z)| PyList::new(py, [f, z])).transpose()?)?;
        d.set_item("dead_time_s", self.dead_time_s())?;
        Ok(d)
    }

    fn __repr__(&self, py: Python<'_>) -> PyResult<String> {
        let p = self.inner.params();
        let lag = p.lag_tau_s.map_or_else(|| "None".to_owned(), |t| format!("{t:?}"));
        let bending = p.bending.map_or_else(|| "None".to_owned(), |b| format!("({:?}, {:?})", b.freq_hz, b.damping));
        let map = self.input_map().map_or_else(|| "None".to_owned(), |(a, b)| format!("({a:?}, {b:?})"));
        let h = self.hysteresis(py)?.bind(py).repr()?.to_string();
        Ok(format!(
            "Model({h}, input_map={map}, creep=<{} modes>, lag_tau_s={lag}, bending={bending}, dead_time_s={:?})",
            p.creep.len(),
            p.dead_time_s
        ))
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
/// (default, empty: the record's smallest size class), with `dead_time` a pure delay too.
/// `family` ("bouc-wen", "generalized-bouc-wen", "prandtl-ishlinskii") is the hysteresis
/// fitted, `input_map` adds the field-dependent gain, `voltage_range_v` the voltages [V] the
/// model must be invertible over (None: the record's), `plays` the Prandtl-Ishlinskii plays.
/// `y` may hold NaN where a reading is missing. Options left None take the core's defaults
/// (`identify_defaults()`). Returns the model and the fit of its output error.
#[pyfunction]
#[pyo3(signature = (
    u, y, *, fs, creep_taus_s, lag, bending, creep_shared_from_s = None, min_hold_s = None, step_window_s = None,
    step_max_v = None, steps_at = Vec::new(), n = 1.0, free_n = false, max_iterations = None,
    family = "bouc-wen", input_map = false, dead_time = false, voltage_range_v = None, plays = None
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
    family: &str,
    input_map: bool,
    dead_time: bool,
    voltage_range_v: Option<(f64, f64)>,
    plays: Option<usize>,
) -> PyResult<(PyModel, PyFitResult)> {
    let (u, y) = (samples(u, "u")?, samples(y, "y")?);
    let (u, y) = (u.as_slice()?, y.as_slice()?);
    let d = core::ModelIdentifyOptions::new(fs);
    let Some(family) = core::HysteresisFamily::from_key(family) else {
        return Err(errors::parameter(
            format!(
                "family must be one of {}, got {family:?}",
                core::HysteresisFamily::ALL.map(core::HysteresisFamily::key).join(", ")
            ),
            Cause::named("family"),
        ));
    };
    let family = core::FamilyOptions {
        family,
        input_map,
        voltage_range_v,
        plays: plays.unwrap_or(core::FamilyOptions::default().plays),
    };
    let opts = core::ModelIdentifyOptions {
        creep_taus_s,
        creep_shared_from_s,
        lag,
        bending,
        min_hold_s: min_hold_s.unwrap_or(d.min_hold_s),
        step_window_s: step_window_s.unwrap_or(d.step_window_s),
        step_max_v: step_max_v.unwrap_or(d.step_max_v),
        steps_at,
        dead_time,
        family,
        hysteresis: core::IdentifyOptions {
            n: if free_n { core::Exponent::Free } else { core::Exponent::Fixed(n) },
            max_iterations: max_iterations.unwrap_or(d.hysteresis.max_iterations),
        },
        ..d
    };
    let fit = py.detach(|| core::identify_model(u, y, &opts)).map_err(|e| identify_error(&e))?;
    let result = PyFitResult::from_family_fit(py, &fit.fit, u.len(), fit.steps)?;
    Ok((PyModel::from_params(fit.model)?, result))
}
