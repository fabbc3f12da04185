//! The two kinds of error the core reports. Both name the offending value.

use core::fmt;

/// A model or compensator parameter that cannot be used. Raised once, at construction;
/// nothing on a per-sample path returns it.
/// # Example
/// ```
/// use piezolin_core::{BoucWen, BoucWenParams, ParameterError};
///
/// let e = BoucWen::new(BoucWenParams { dp: 0.0, ..BoucWenParams::PAPER }).unwrap_err();
/// assert_eq!(e, ParameterError::OutOfRange { name: "dp", value: 0.0, expected: "> 0 µm/V" });
/// assert_eq!(e.to_string(), "dp must be > 0 µm/V, got 0");
/// ```
#[derive(Debug, Clone, PartialEq)]
pub enum ParameterError {
    /// A parameter is NaN or infinite.
    NotFinite {
        /// The parameter's name as the caller spells it (`"dp"`, `"amp_gain"`, …).
        name: &'static str,
        /// The value given.
        value: f64,
    },
    /// A parameter is outside its valid range; `expected` says the range.
    OutOfRange {
        /// The parameter's name.
        name: &'static str,
        /// The value given.
        value: f64,
        /// The valid range, in words (`"> 0 µm/V"`).
        expected: &'static str,
    },
    /// `dp ≤ sup dh/dU`: the output does not rise with the voltage everywhere, so
    /// `dp·U − h(U) = yr` may have several solutions and the model cannot serve as a compensator.
    NotInvertible {
        /// The model's piezo coefficient [µm/V].
        dp: f64,
        /// `sup dh/dU` over the states the model can reach [µm/V]; `dp` must exceed it.
        bound: f64,
    },
    /// The voltage limits are not an interval.
    Limits {
        /// Lower limit given [V].
        u_min: f64,
        /// Upper limit given [V].
        u_max: f64,
    },
    /// Creep mode `index` has a negative gain: `dp + Cr(s)` is then not positive-real and the
    /// creep inverse may be unstable.
    CreepNotInvertible {
        /// Which mode (0-based, in the model's order).
        index: usize,
        /// Its gain [µm/V].
        k_um_per_v: f64,
    },
    /// A hysteresis family's condition fails on a state it can reach: its state would grow
    /// without bound there, or its output would not rise with the voltage (then it cannot serve
    /// as a compensator). Raised by the families other than the paper's Bouc-Wen, whose bound
    /// is [`ParameterError::NotInvertible`].
    Condition {
        /// The condition, in words, naming the parameters it involves.
        condition: &'static str,
        /// Where it fails, in words (a branch of the loop, a play, a voltage).
        at: &'static str,
        /// A number locating it further, its meaning given by `at` (a play's index, a voltage
        /// [V], a state [µm]); NaN when `at` says all.
        at_value: f64,
        /// What the quantity the condition bounds came to.
        value: f64,
    },
}

impl fmt::Display for ParameterError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::NotFinite { name, value } => write!(f, "{name} must be finite, got {value}"),
            Self::OutOfRange { name, value, expected } => write!(f, "{name} must be {expected}, got {value}"),
            Self::NotInvertible { dp, bound } => write!(
                f,
                "model is not invertible: dp = {dp} µm/V must exceed sup dh/dU = {bound} µm/V \
                 (the largest hysteresis slope over the reachable states), otherwise the \
                 displacement does not rise with the voltage and the compensator has no unique solution"
            ),
            Self::Limits { u_min, u_max } => write!(
                f,
                "voltage limits must satisfy u_min < u_max (neither NaN), got u_min = {u_min} V, u_max = {u_max} V"
            ),
            Self::CreepNotInvertible { index, k_um_per_v } => write!(
                f,
                "creep mode {index} has gain k = {k_um_per_v} µm/V < 0: the creep inverse is stable \
                 when every k_i >= 0 (then dp + Cr(s) is positive-real), so this model cannot \
                 serve as a compensator"
            ),
            Self::Condition { condition, at, at_value, value } => {
                write!(f, "{condition} fails at {at}")?;
                if !at_value.is_nan() {
                    write!(f, " {at_value}")?;
                }
                write!(f, ": got {value}")
            }
        }
    }
}

impl core::error::Error for ParameterError {}

/// A batch of samples that cannot be processed. Nothing is changed when it is returned.
/// # Example
/// ```
/// use piezolin_core::{hysteresis_percent, InputError, Normalization};
///
/// let e = hysteresis_percent(&[0.0, 1.0, f64::NAN], &[0.0; 3], Normalization::Peak).unwrap_err();
/// assert!(matches!(e, InputError::NonFinite { name: "x", index: 2, .. }));
/// assert_eq!(e.to_string(), "x[2] is NaN; every sample must be finite");
/// ```
#[derive(Debug, Clone, PartialEq)]
pub enum InputError {
    /// Sample `index` of `name` is NaN or infinite.
    NonFinite {
        /// The series' name (`"u"`, `"y"`, `"reference"`, …).
        name: &'static str,
        /// Index of the first non-finite sample.
        index: usize,
        /// That sample.
        value: f64,
    },
    /// Two series that must pair up have different lengths.
    LengthMismatch {
        /// The first series' name.
        left: &'static str,
        /// Its length [samples].
        left_len: usize,
        /// The second series' name.
        right: &'static str,
        /// Its length [samples].
        right_len: usize,
    },
    /// A series is too short for the computation.
    TooShort {
        /// The series' name.
        name: &'static str,
        /// Its length [samples].
        len: usize,
        /// The least length the computation accepts [samples].
        needed: usize,
        /// Why that many are needed, in words.
        why: &'static str,
    },
    /// A series of readings holds too few that are not NaN (missing).
    TooFewReadings {
        /// The series' name.
        name: &'static str,
        /// Its readings (samples that are not NaN).
        readings: usize,
        /// The least the computation accepts.
        needed: usize,
    },
    /// A scalar argument is out of range.
    OutOfRange {
        /// The argument's name (`"fs"`, `"f"`, `"n"`, …).
        name: &'static str,
        /// The value given.
        value: f64,
        /// The valid range, in words.
        expected: &'static str,
    },
}

impl fmt::Display for InputError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::NonFinite { name, index, value } => {
                write!(f, "{name}[{index}] is {value}; every sample must be finite")
            }
            Self::LengthMismatch { left, left_len, right, right_len } => {
                write!(f, "{left} and {right} must have the same length, got {left_len} and {right_len}")
            }
            Self::TooShort { name, len, needed, why } => {
                write!(f, "{name} has {len} samples, needs at least {needed}: {why}")
            }
            Self::TooFewReadings { name, readings, needed } => write!(
                f,
                "{name} holds {readings} readings (its other samples are NaN: missing), too few: at least {needed} \
                 are needed"
            ),
            Self::OutOfRange { name, value, expected } => write!(f, "{name} must be {expected}, got {value}"),
        }
    }
}

impl core::error::Error for InputError {}

/// The first non-finite sample of `xs`, as an [`InputError`] naming the series.
pub fn check_finite(name: &'static str, xs: &[f64]) -> Result<(), InputError> {
    match xs.iter().position(|x| !x.is_finite()) {
        Some(index) => Err(InputError::NonFinite { name, index, value: xs[index] }),
        None => Ok(()),
    }
}

/// `Ok` when every value of `xs` is finite or NaN (a reading that is missing); the first
/// infinite one is named otherwise.
pub fn check_readings(name: &'static str, xs: &[f64]) -> Result<(), InputError> {
    match xs.iter().position(|x| x.is_infinite()) {
        Some(index) => Err(InputError::NonFinite { name, index, value: xs[index] }),
        None => Ok(()),
    }
}

pub(crate) fn check_same_len(left: &'static str, a: &[f64], right: &'static str, b: &[f64]) -> Result<(), InputError> {
    if a.len() == b.len() {
        Ok(())
    } else {
        Err(InputError::LengthMismatch { left, left_len: a.len(), right, right_len: b.len() })
    }
}
