//! The DAC and amplifier scaling shared by the daemon, the plant and the codec: `CiA 401` style
//! left-adjusted int16 codes, `code = round(U / gain / full_scale · 32767)`.

use crate::error::ParameterError;
use crate::math;

/// Largest code magnitude (codes are symmetric, −32767…32767).
pub const CODE_MAX: i16 = i16::MAX;

/// Voltage scaling between actuator volts and DAC codes.
/// # Example
/// ```
/// use piezolin_core::Dac;
///
/// let dac = Dac::default(); // ±10 V DAC, 10 V/V amplifier: ±100 V at full scale
/// assert_eq!(dac.code(80.0), 26214); // round(80 / 100 · 32767)
/// assert_eq!(dac.code(-1e9), -32767); // saturated
/// assert!((dac.volts(dac.code(42.0)) - 42.0).abs() <= dac.lsb_v() / 2.0);
/// assert!(Dac::new(0.0, 10.0).is_err());
/// ```
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Dac {
    /// DAC full scale [V], `> 0` (default 10 V: the DAC spans ±10 V).
    pub full_scale_v: f64,
    /// Amplifier gain [V/V], `> 0` (default 10: ±10 V DAC → ±100 V).
    pub gain: f64,
}

impl Default for Dac {
    fn default() -> Self {
        Self { full_scale_v: 10.0, gain: 10.0 }
    }
}

impl Dac {
    /// Checks both scales are finite and positive.
    pub fn new(full_scale_v: f64, gain: f64) -> Result<Self, ParameterError> {
        for (name, value) in [("dac_full_scale_v", full_scale_v), ("amp_gain", gain)] {
            if !(value.is_finite() && value > 0.0) {
                return Err(ParameterError::OutOfRange { name, value, expected: "finite and > 0" });
            }
        }
        Ok(Self { full_scale_v, gain })
    }

    /// Actuator voltage [V] at full-scale code: `gain · full_scale`.
    pub fn span_v(&self) -> f64 {
        self.gain * self.full_scale_v
    }

    /// The code for actuator voltage `u_v` [V], saturated to ±32767 (NaN → 0).
    #[inline]
    pub fn code(&self, u_v: f64) -> i16 {
        let c = math::round(u_v / self.span_v() * f64::from(CODE_MAX));
        if c.is_nan() {
            0
        } else {
            c.clamp(-f64::from(CODE_MAX), f64::from(CODE_MAX)) as i16
        }
    }

    /// The actuator voltage [V] a code commands.
    #[inline]
    pub fn volts(&self, code: i16) -> f64 {
        f64::from(code) / f64::from(CODE_MAX) * self.span_v()
    }

    /// One code step [V]: the quantization of the voltage.
    pub fn lsb_v(&self) -> f64 {
        self.span_v() / f64::from(CODE_MAX)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_round_trip_within_half_lsb_and_saturate() {
        let d = Dac::default();
        for u in [-100.0, -80.0, -0.001, 0.0, 0.0015, 42.0, 79.999] {
            assert!((d.volts(d.code(u)) - u).abs() <= 0.5 * d.lsb_v() + 1e-12);
        }
        assert_eq!(d.code(1e9), CODE_MAX);
        assert_eq!(d.code(-1e9), -CODE_MAX);
        assert_eq!(d.code(f64::NAN), 0);
        assert_eq!(d.code(100.0), CODE_MAX);
        assert!(Dac::new(0.0, 10.0).is_err());
    }
}
