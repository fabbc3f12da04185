"""A simulated actuator of several axes whose sensors see each other's axes: each axis a
``Plant`` of its own (hysteresis, creep, dynamics, noise), the sensors' readings mixed by a
static coupling matrix (``piezolin.coupling.Coupling``)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import cast

import numpy as np
import numpy.typing as npt

from piezolin._native import ParameterError
from piezolin.coupling import Coupling
from piezolin.sim.plant import Plant

FloatArray = npt.NDArray[np.float64]


class CoupledPlant:
    """``axes`` plants (one per axis) behind the coupling matrix ``coupling`` (axes × axes, unit
    diagonal): sensor ``i`` reads ``Σ_j K[i, j]·z_j``, ``z_j`` axis ``j``'s own reading (its
    sensor's noise included, so a few % of each axis's noise reaches the others' sensors)."""

    def __init__(self, axes: Sequence[Plant], coupling: npt.ArrayLike) -> None:
        self.axes = list(axes)
        self.coupling = coupling if isinstance(coupling, Coupling) else Coupling(cast(FloatArray, coupling))  # Coupling checks and converts it
        if self.coupling.axes != len(self.axes):
            raise ParameterError(f"{len(self.axes)} plants for a coupling matrix of {self.coupling.axes} axes")

    def run(self, u_v: npt.ArrayLike, fs: float) -> FloatArray:
        """Offline: the voltages (samples × axes) [V], each held 1/fs [s]; the sensors'
        readings (samples × axes) [µm]."""
        u = np.asarray(u_v, dtype=np.float64)
        if u.ndim != 2 or u.shape[1] != len(self.axes):
            raise ParameterError(f"voltages must be samples × {len(self.axes)} axes, got shape {u.shape}")
        z = np.column_stack([p.run(u[:, j], fs) for j, p in enumerate(self.axes)])
        return self.coupling.couple(z)
