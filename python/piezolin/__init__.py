"""piezolin: open-loop hysteresis compensation for piezoelectric actuators.

The static Bouc-Wen model (``BoucWen``) and the inverse multiplicative compensator
(``Compensator``), which uses the identified direct model as its own inverse:
``U = (yr + H(U)) / dp``, solved within each sample. Voltages in V, displacements in µm.
"""

from piezolin._native import (
    BoucWen,
    Compensator,
    InputError,
    ParameterError,
    __version__,
    gain,
    hysteresis_percent,
    phase_lag_deg,
    rms_error,
    tracking_error,
)

__all__ = [
    "BoucWen",
    "Compensator",
    "InputError",
    "ParameterError",
    "__version__",
    "gain",
    "hysteresis_percent",
    "phase_lag_deg",
    "rms_error",
    "tracking_error",
]
