"""CiA 401 analog I/O: the objects (sub-index = channel) and the scaling of analog values
between counts and volts.

Vendors differ: ±10 V = ±32767 left-justified (a converter of ``bits`` < 16 ignores the low
16 − ``bits`` bits) is common; a right-justified 12-bit module has ±10 V = ±2047."""

from __future__ import annotations

import math
from dataclasses import dataclass

#: Analog inputs, 16 and 32 bits (sub = channel).
AI16 = 0x6401
AI32 = 0x6402
#: Analog outputs, 16 bits (sub = channel).
AO16 = 0x6411
#: "Analog input global interrupt enable": event-driven analog-input TPDOs only while TRUE.
AI_INTERRUPT_ENABLE = 0x6423
#: Analog output error mode (per channel): 1 = go to the error value on a communication
#: error, 0 = keep the output; and that error value (counts).
AO_ERROR_MODE = 0x6443
AO_ERROR_VALUE = 0x6444


class ScalingError(ValueError):
    pass


@dataclass(frozen=True)
class Scaling:
    full_scale_v: float = 10.0
    full_scale_count: int = 32767
    #: The converter's resolution [bits]; with ``left_justified`` the value keeps 16 bits.
    bits: int = 16
    left_justified: bool = True

    def __post_init__(self) -> None:
        if not (math.isfinite(self.full_scale_v) and self.full_scale_v > 0):
            raise ScalingError(f"full_scale_v must be > 0 V, got {self.full_scale_v}")
        if not 2 <= self.bits <= 16:
            raise ScalingError(f"bits must be 2..16, got {self.bits}")
        top = 32767 if self.left_justified else (1 << (self.bits - 1)) - 1
        if not 1 <= self.full_scale_count <= top:
            how = "left" if self.left_justified else "right"
            raise ScalingError(f"full_scale_count must be 1..{top} ({how}-justified, {self.bits} bits), got {self.full_scale_count}")

    def count(self, volts: float) -> int:
        """The count for ``volts`` (rounded, saturated at ±full scale; NaN → 0)."""
        if math.isnan(volts):
            return 0
        c = round(max(-1.0, min(1.0, volts / self.full_scale_v)) * self.full_scale_count)
        return int(c)

    def volts(self, count: int) -> float:
        """What the converter makes of ``count``: the ignored low bits of a left-justified
        value dropped, then scaled."""
        if self.left_justified and self.bits < 16:
            count &= ~((1 << (16 - self.bits)) - 1)
        return count / self.full_scale_count * self.full_scale_v
