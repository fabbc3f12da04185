//! Array arguments: any 1-D array-like of real numbers becomes a contiguous float64 array,
//! and batch results come back as new float64 arrays.

use numpy::{
    AllowTypeChange, PyArray1, PyArrayDescrMethods, PyArrayLike1, PyArrayMethods, PyReadonlyArray1, PyUntypedArray,
    PyUntypedArrayMethods,
};
use pyo3::prelude::*;
use pyo3::sync::PyOnceLock;
use pyo3::types::PyType;

use crate::errors::{self, Cause};

/// `obj` (list, float32, non-contiguous view, ...) as a contiguous float64 array: the array
/// itself when it already is one, otherwise a converted copy. Refuses, with an `InputError`
/// naming `name`, what a conversion would silently damage: masked arrays (the mask would be
/// dropped), complex numbers (the imaginary part) and datetime64/timedelta64 values.
///
/// Batch calls read it with the GIL released; like numpy's own functions, they expect no other
/// thread to write to the array during the call.
pub fn samples<'py>(obj: &Bound<'py, PyAny>, name: &str) -> PyResult<PyReadonlyArray1<'py, f64>> {
    static MASKED: PyOnceLock<Py<PyType>> = PyOnceLock::new();
    let py = obj.py();
    if let Ok(arr) = obj.cast_exact::<PyArray1<f64>>() {
        if arr.is_contiguous() {
            return Ok(arr.readonly());
        }
    }
    if obj.is_instance(MASKED.import(py, "numpy.ma", "MaskedArray")?)? {
        return Err(refuse(name, "a masked array (its mask would be ignored)"));
    }
    let np = py.import("numpy")?;
    let arr = match obj.cast::<PyUntypedArray>() {
        Ok(a) => a.clone(),
        Err(_) => np
            .call_method1("asarray", (obj,))
            .and_then(|a| Ok(a.cast_into::<PyUntypedArray>()?))
            .map_err(|e| must_be_numbers(name, &e))?,
    };
    match arr.dtype().kind() {
        b'c' => return Err(refuse(name, "complex (the imaginary part would be dropped)")),
        b'M' | b'm' => return Err(refuse(name, "datetime64/timedelta64, not numbers")),
        _ => {}
    }
    if arr.ndim() != 1 {
        return Err(errors::input(
            format!("{name} must be 1-D, got an array of shape {:?}", arr.shape()),
            Cause::named(name).expected("1-D"),
        ));
    }
    let like: PyArrayLike1<'py, f64, AllowTypeChange> = arr.extract().map_err(|e| must_be_numbers(name, &e))?;
    if like.is_contiguous() {
        return Ok(like.readonly());
    }
    Ok(np.call_method1("ascontiguousarray", (&**like,))?.extract()?)
}

fn must_be_numbers(name: &str, e: &PyErr) -> PyErr {
    errors::input(format!("{name} must be a 1-D array of numbers: {e}"), Cause::named(name).expected("real numbers"))
}

fn refuse(name: &str, what: &str) -> PyErr {
    errors::input(format!("{name} must be real numbers, got {what}"), Cause::named(name).expected("real numbers"))
}

/// A new float64 array of `n` samples, filled by `fill` with the GIL released.
pub fn batch(py: Python<'_>, n: usize, fill: impl FnOnce(&mut [f64]) + Send) -> PyResult<Bound<'_, PyArray1<f64>>> {
    let out = PyArray1::<f64>::zeros(py, n, false);
    {
        let mut rw = out.readwrite();
        let slice = rw.as_slice_mut()?;
        py.detach(|| fill(slice));
    }
    Ok(out)
}

/// The first non-finite sample of `xs` as an `InputError` naming `name`.
pub fn check_finite(name: &'static str, xs: &[f64]) -> PyResult<()> {
    piezolin_core::error::check_finite(name, xs).map_err(|e| errors::from_input(&e))
}
