//! The exceptions of `piezolin._native` and the mapping from the core's errors to them.
//!
//! Each exception carries `name` (the parameter or input at fault), `value` (its value, when
//! it is a number) and `expected` (what it must be, when the rule says so) as attributes, so
//! callers such as `piezolin.config` can say which of their own keys is wrong without parsing
//! the message. The classes hold `None` for all three; a raised instance holds what is known.

use piezolin_core as core;
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;

pyo3::create_exception!(
    piezolin,
    ParameterError,
    PyValueError,
    "A model, compensator or configuration parameter is invalid. `name` is the parameter, `value` its value (None if missing or not a number), `expected` the rule it breaks (None if the message says it)."
);
pyo3::create_exception!(
    piezolin,
    InputError,
    PyValueError,
    "Input samples cannot be processed (non-finite sample, wrong shape, type or length). `name` is the input, `value` the first bad sample (or None), `expected` the rule (or None)."
);
pyo3::create_exception!(
    piezolin,
    IdentificationError,
    PyRuntimeError,
    "Identification did not converge; the message gives the iteration count."
);

/// What an error says about its cause, beyond the message.
#[derive(Debug, Clone, Copy, Default)]
pub struct Cause<'a> {
    pub name: Option<&'a str>,
    pub value: Option<f64>,
    pub expected: Option<&'a str>,
}

impl<'a> Cause<'a> {
    pub fn named(name: &'a str) -> Self {
        Self { name: Some(name), ..Self::default() }
    }

    pub fn value(self, value: f64) -> Self {
        Self { value: Some(value), ..self }
    }

    pub fn expected(self, expected: &'a str) -> Self {
        Self { expected: Some(expected), ..self }
    }
}

/// `err` with the cause's attributes set on its instance.
fn with_cause(err: PyErr, cause: Cause<'_>) -> PyErr {
    Python::attach(|py| {
        let value = err.value(py);
        let set = || -> PyResult<()> {
            value.setattr("name", cause.name)?;
            value.setattr("value", cause.value)?;
            value.setattr("expected", cause.expected)
        };
        match set() {
            Ok(()) => err,
            Err(e) => e,
        }
    })
}

/// A `ParameterError` with `message` and `cause`.
pub fn parameter(message: impl Into<String>, cause: Cause<'_>) -> PyErr {
    with_cause(ParameterError::new_err(message.into()), cause)
}

/// An `InputError` with `message` and `cause`.
pub fn input(message: impl Into<String>, cause: Cause<'_>) -> PyErr {
    with_cause(InputError::new_err(message.into()), cause)
}

/// The core's parameter error as a `ParameterError`. `NotInvertible` names `dp` (the value
/// that is too small for the hysteresis), `Limits` names `u_min`.
pub fn from_parameter(e: &core::ParameterError) -> PyErr {
    use core::ParameterError as E;
    let cause = match *e {
        E::NotFinite { name, value } => Cause::named(name).value(value).expected("finite"),
        E::OutOfRange { name, value, expected } => Cause::named(name).value(value).expected(expected),
        E::NotInvertible { dp, .. } => Cause::named("dp").value(dp),
        E::Limits { u_min, .. } => Cause::named("u_min").value(u_min).expected("u_min < u_max"),
        E::CreepNotInvertible { k_um_per_v, .. } => Cause::named("creep.k_um_per_v").value(k_um_per_v).expected(">= 0"),
        E::Condition { value, .. } => Cause::named("hysteresis").value(value),
    };
    parameter(e.to_string(), cause)
}

/// The core's input error as an `InputError`.
pub fn from_input(e: &core::InputError) -> PyErr {
    use core::InputError as E;
    let cause = match *e {
        E::NonFinite { name, value, .. } => Cause::named(name).value(value).expected("finite"),
        E::LengthMismatch { left, .. } => Cause::named(left).expected("the same length"),
        E::TooShort { name, len, .. } => Cause::named(name).value(len as f64),
        E::TooFewReadings { name, readings, .. } => Cause::named(name).value(readings as f64),
        E::OutOfRange { name, value, expected } => Cause::named(name).value(value).expected(expected),
    };
    input(e.to_string(), cause)
}

/// `x` if finite, else an `InputError` naming `name`.
pub fn finite_scalar(name: &str, x: f64) -> PyResult<f64> {
    if x.is_finite() {
        Ok(x)
    } else {
        Err(input(format!("{name} is {x}; it must be finite"), Cause::named(name).value(x).expected("finite")))
    }
}

/// Sets the class attributes `name`, `value`, `expected` to None on each exception class, so
/// they exist before any instance is raised.
pub fn add_class_attributes(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    for class in [py.get_type::<ParameterError>(), py.get_type::<InputError>()] {
        for attr in ["name", "value", "expected"] {
            class.setattr(attr, py.None())?;
        }
    }
    Ok(())
}
