//! The hysteresis families beside `BoucWen`, as parameter values for `Model` and `Plant`:
//! `GeneralizedBoucWen` (asymmetric loops) and `PrandtlIshlinskii` (asymmetric plays), and
//! the conversion of any family object to and from the core's `HysteresisParams`.

use piezolin_core as core;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyType};

use crate::errors::{self, Cause};
use crate::model::PyBoucWen;

/// The generalized Bouc-Wen model for asymmetric loops (Flores, Aldana & Rakotondrabe, with a
/// constant term β0): y = dp·U − h, dh/dU = alpha − |h|·Φ, Φ = β0 + β1·sgn(u̇h) + β2·sgn(u̇u)
/// + β3·sgn(uh) + β4·sgn(u̇) + β5·sgn(h) + β6·sgn(u). `dp`, `alpha` [µm/V], `beta` seven
/// values [1/V]. The paper's Bouc-Wen is beta = [gamma, b, 0, 0, 0, 0, 0]. A value: it holds
/// parameters only (the state is a Model's).
#[pyclass(module = "piezolin._native", name = "GeneralizedBoucWen", frozen, eq, skip_from_py_object)]
#[derive(Clone, PartialEq)]
pub struct PyGeneralizedBoucWen {
    pub params: core::GeneralizedBoucWenParams,
}

#[pymethods]
impl PyGeneralizedBoucWen {
    #[new]
    fn new(dp: f64, alpha: f64, beta: [f64; 7]) -> PyResult<Self> {
        let params = core::GeneralizedBoucWenParams { dp, alpha, beta };
        params.validate().map_err(|e| errors::from_parameter(&e))?;
        Ok(Self { params })
    }

    /// Flores, Aldana & Rakotondrabe's identified actuator (bounded for unipolar drive only).
    #[classmethod]
    fn flores(_cls: &Bound<'_, PyType>) -> Self {
        Self { params: core::GeneralizedBoucWenParams::FLORES }
    }

    /// Piezoelectric coefficient [µm/V].
    #[getter]
    fn dp(&self) -> f64 {
        self.params.dp
    }
    /// Hysteresis amplitude alpha [µm/V].
    #[getter]
    fn alpha(&self) -> f64 {
        self.params.alpha
    }
    /// [β0, …, β6] [1/V].
    #[getter]
    fn beta(&self) -> [f64; 7] {
        self.params.beta
    }

    /// The parameters as a dict {dp, alpha, beta}; `from_dict` reverses it.
    fn to_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        d.set_item("dp", self.params.dp)?;
        d.set_item("alpha", self.params.alpha)?;
        d.set_item("beta", self.params.beta.to_vec())?;
        Ok(d)
    }

    /// From a mapping with keys dp, alpha, beta (other keys ignored); errors name the key.
    #[classmethod]
    fn from_dict(_cls: &Bound<'_, PyType>, d: &Bound<'_, PyAny>) -> PyResult<Self> {
        Self::new(key(d, "dp")?, key(d, "alpha")?, key(d, "beta")?)
    }

    fn __repr__(&self) -> String {
        let p = &self.params;
        format!("GeneralizedBoucWen(dp={:?}, alpha={:?}, beta={:?})", p.dp, p.alpha, p.beta)
    }
}

/// A Prandtl–Ishlinskii model with asymmetric plays: y = p0·v + Σ p_j·F_j[v], each play
/// F = max(v − r_up, min(v + r_down, F)). `p0_um_per_v` [µm/V], `plays` a list of (r_up_v,
/// r_down_v, weight_um_per_v), both thresholds non-decreasing along it. A value: parameters
/// only.
#[pyclass(module = "piezolin._native", name = "PrandtlIshlinskii", frozen, eq, skip_from_py_object)]
#[derive(Clone, PartialEq)]
pub struct PyPrandtlIshlinskii {
    pub params: core::PrandtlIshlinskiiParams,
}

#[pymethods]
impl PyPrandtlIshlinskii {
    #[new]
    fn new(p0_um_per_v: f64, plays: Vec<(f64, f64, f64)>) -> PyResult<Self> {
        let plays = plays
            .into_iter()
            .map(|(r_up_v, r_down_v, weight_um_per_v)| core::Play { r_up_v, r_down_v, weight_um_per_v })
            .collect();
        let params = core::PrandtlIshlinskiiParams { p0_um_per_v, plays };
        params.validate().map_err(|e| errors::from_parameter(&e))?;
        Ok(Self { params })
    }

    /// Weight of the input itself [µm/V].
    #[getter]
    fn p0_um_per_v(&self) -> f64 {
        self.params.p0_um_per_v
    }
    /// The plays as (r_up_v, r_down_v, weight_um_per_v).
    #[getter]
    fn plays(&self) -> Vec<(f64, f64, f64)> {
        self.params.plays.iter().map(|p| (p.r_up_v, p.r_down_v, p.weight_um_per_v)).collect()
    }
    /// The least slope dy/dv the model can have [µm/V]: it must be > 0 (invertible).
    #[getter]
    fn min_slope_um_per_v(&self) -> f64 {
        self.params.min_slope().0
    }

    /// The parameters as a dict {p0_um_per_v, r_up_v, r_down_v, weight_um_per_v} (arrays of
    /// one length); `from_dict` reverses it.
    fn to_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        let plays = &self.params.plays;
        d.set_item("p0_um_per_v", self.params.p0_um_per_v)?;
        d.set_item("r_up_v", plays.iter().map(|p| p.r_up_v).collect::<Vec<_>>())?;
        d.set_item("r_down_v", plays.iter().map(|p| p.r_down_v).collect::<Vec<_>>())?;
        d.set_item("weight_um_per_v", plays.iter().map(|p| p.weight_um_per_v).collect::<Vec<_>>())?;
        Ok(d)
    }

    /// From a mapping with keys p0_um_per_v, r_up_v, r_down_v, weight_um_per_v; errors name
    /// the key.
    #[classmethod]
    fn from_dict(_cls: &Bound<'_, PyType>, d: &Bound<'_, PyAny>) -> PyResult<Self> {
        let up: Vec<f64> = key(d, "r_up_v")?;
        let down: Vec<f64> = key(d, "r_down_v")?;
        let w: Vec<f64> = key(d, "weight_um_per_v")?;
        if up.len() != down.len() || up.len() != w.len() {
            return Err(errors::parameter(
                format!(
                    "r_up_v, r_down_v and weight_um_per_v must be arrays of one length, got {}, {} and {}",
                    up.len(),
                    down.len(),
                    w.len()
                ),
                Cause::named("weight_um_per_v"),
            ));
        }
        let plays = up.into_iter().zip(down).zip(w).map(|((a, b), c)| (a, b, c)).collect();
        Self::new(key(d, "p0_um_per_v")?, plays)
    }

    fn __repr__(&self) -> String {
        format!(
            "PrandtlIshlinskii(p0_um_per_v={:?}, plays=<{} plays>)",
            self.params.p0_um_per_v,
            self.params.plays.len()
        )
    }
}

/// `d[name]` as a `T`; errors name the key.
fn key<'py, T: for<'a> FromPyObject<'a, 'py>>(d: &Bound<'py, PyAny>, name: &str) -> PyResult<T> {
    let v = d
        .get_item(name)
        .map_err(|_| errors::parameter(format!("missing model parameter {name:?}"), Cause::named(name)))?;
    v.extract::<T>().map_err(|_| {
        errors::parameter(
            format!("{name} has the wrong type, got {v}"),
            Cause::named(name).expected("a number or array"),
        )
    })
}

/// The core's parameters of a family object (`BoucWen`, `GeneralizedBoucWen`,
/// `PrandtlIshlinskii`); a ParameterError naming `hysteresis` for anything else.
pub fn hysteresis_params(obj: &Bound<'_, PyAny>) -> PyResult<core::HysteresisParams> {
    if let Ok(bw) = obj.cast::<PyBoucWen>() {
        return Ok(bw.borrow().inner.params().into());
    }
    if let Ok(g) = obj.cast::<PyGeneralizedBoucWen>() {
        return Ok(g.get().params.into());
    }
    if let Ok(p) = obj.cast::<PyPrandtlIshlinskii>() {
        return Ok(p.get().params.clone().into());
    }
    Err(errors::parameter(
        format!(
            "hysteresis must be a BoucWen, GeneralizedBoucWen or PrandtlIshlinskii, got {}",
            obj.get_type().name()?
        ),
        Cause::named("hysteresis"),
    ))
}

/// The family object for `p` (a `BoucWen` at rest for the paper's family).
pub fn hysteresis_object(py: Python<'_>, p: &core::HysteresisParams) -> PyResult<Py<PyAny>> {
    Ok(match p {
        core::HysteresisParams::BoucWen(bw) => {
            let inner = core::BoucWen::new(*bw).map_err(|e| errors::from_parameter(&e))?;
            Py::new(py, PyBoucWen { inner })?.into_any()
        }
        core::HysteresisParams::GeneralizedBoucWen(g) => Py::new(py, PyGeneralizedBoucWen { params: *g })?.into_any(),
        core::HysteresisParams::PrandtlIshlinskii(pi) => {
            Py::new(py, PyPrandtlIshlinskii { params: pi.clone() })?.into_any()
        }
    })
}

/// The family's key in model files and `identify(model=…)`: "bouc-wen",
/// "generalized-bouc-wen" or "prandtl-ishlinskii".
pub fn family_key(p: &core::HysteresisParams) -> &'static str {
    match p {
        core::HysteresisParams::BoucWen(_) => "bouc-wen",
        core::HysteresisParams::GeneralizedBoucWen(_) => "generalized-bouc-wen",
        core::HysteresisParams::PrandtlIshlinskii(_) => "prandtl-ishlinskii",
    }
}
