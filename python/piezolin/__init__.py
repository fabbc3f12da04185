"""piezolin: open-loop hysteresis compensation for piezoelectric actuators.

The static Bouc-Wen model (``BoucWen``) and the inverse multiplicative compensator
(``Compensator``), which uses the identified direct model as its own inverse:
``U = (yr + H(U)) / dp``, solved within each sample. The complete ``Model`` takes any
hysteresis family (``BoucWen``, the asymmetric ``GeneralizedBoucWen`` and
``PrandtlIshlinskii``), a field-dependent gain, creep, the linear dynamics and a dead time, and
its ``Compensator`` inverts them too. ``calibration_signal`` is the excitation ``identify``
needs for all of it. Voltages in V, displacements in µm.
"""

from piezolin._native import (
    BoucWen,
    Compensator,
    GeneralizedBoucWen,
    IdentificationError,
    InputError,
    Model,
    ParameterError,
    PrandtlIshlinskii,
    __version__,
    gain,
    hysteresis_percent,
    phase_lag_deg,
    rms_error,
    tracking_error,
)
from piezolin.calibration import calibration_signal
from piezolin.identification import Fit, identify, load_record
from piezolin.model_file import load_model
from piezolin.record import Record, open_record

__all__ = [
    "BoucWen",
    "Compensator",
    "Fit",
    "GeneralizedBoucWen",
    "IdentificationError",
    "InputError",
    "Model",
    "ParameterError",
    "PrandtlIshlinskii",
    "Record",
    "__version__",
    "calibration_signal",
    "gain",
    "hysteresis_percent",
    "identify",
    "load_model",
    "load_record",
    "open_record",
    "phase_lag_deg",
    "rms_error",
    "tracking_error",
]
