"""Cross-coupling between the axes of one actuator (an XY(Z) scanner, a 2-DOF gripper).

Each axis's model maps its own voltage to its own displacement ``z_j`` as its own sensor sees
it when it is driven alone. What the sensors read with several axes moving is
``y_i = Σ_j K_ij·z_j``: the coupling matrix ``K`` (``K_jj = 1``), static gains from axis ``j``
into sensor ``i`` (a few % on a real scanner: the flexure's geometry, the sensor's
alignment). ``identify_coupling`` reads ``K`` from records where one axis at a time is driven
and every sensor is read; ``Coupling.decouple`` turns the references the sensors should read
into the displacements each axis must make, ``z = K⁻¹·r``, which the per-axis compensators
then track. The transform is in front of the compensators, so each axis keeps its own
compensator (and its own family, limits and dynamics) unchanged; the daemon applies it per
tick (``[coupling]``). ``from_records`` identifies ``K`` from the daemon's records of
``piezolin calibrate --axis``, ``write_file`` and ``read_file`` keep it with the axes' names.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from piezolin import _toml as tomllib
from piezolin._native import MAX_AXES, InputError, ParameterError

FloatArray = npt.NDArray[np.float64]

#: The largest condition number of ``K`` accepted: beyond it the decoupled references amplify
#: the sensors' noise and the model's errors more than they remove.
MAX_CONDITION = 100.0
#: The least peak-to-peak [µm] an axis's own sensor must move in its record.
MIN_SPAN_UM = 1.0


@dataclass(frozen=True, eq=False)
class Coupling:
    """``K`` (axes × axes): sensor ``i`` reads ``Σ_j K[i, j]·z_j``; unit diagonal, finite,
    condition number at most ``MAX_CONDITION``. ``ParameterError`` naming the entry or the
    condition otherwise."""

    matrix: FloatArray

    def __post_init__(self) -> None:
        try:
            k = np.array(self.matrix, dtype=np.float64)  # a copy: the caller's array may change
        except (TypeError, ValueError) as e:
            raise ParameterError(f"the coupling matrix must be a square array of numbers, got {self.matrix!r}") from e
        if k.ndim != 2 or k.shape[0] != k.shape[1] or not 1 <= k.shape[0] <= MAX_AXES:
            raise ParameterError(f"the coupling matrix must be square with 1 to {MAX_AXES} axes, got shape {k.shape}")
        bad = np.argwhere(~np.isfinite(k))
        if bad.size:
            i, j = bad[0]
            raise ParameterError(f"coupling[{i}][{j}] = {float(k[i, j])!r} must be finite")
        off = np.argwhere(np.abs(np.diag(k) - 1.0) > 1e-12)
        if off.size:
            i = int(off[0][0])
            raise ParameterError(f"coupling[{i}][{i}] = {float(k[i, i])!r} must be 1 (each axis's model is its own sensor's)")
        cond = float(np.linalg.cond(k))
        if not cond <= MAX_CONDITION:
            raise ParameterError(f"the coupling matrix is singular or nearly so (condition number {cond:.3g} > "
                                 f"{MAX_CONDITION:g}): {k.tolist()}")
        k.setflags(write=False)  # checked once: nothing changes it afterwards
        object.__setattr__(self, "matrix", k)

    @property
    def axes(self) -> int:
        return int(self.matrix.shape[0])

    def couple(self, z_um: npt.ArrayLike) -> FloatArray:
        """What the sensors read when the axes make ``z_um`` (samples × axes) [µm]."""
        return self._check(z_um) @ self.matrix.T

    def decouple(self, r_um: npt.ArrayLike) -> FloatArray:
        """The displacements (samples × axes) [µm] the axes must make so that the sensors read
        ``r_um`` (samples × axes): ``K⁻¹·r`` per sample. ``InputError`` naming the first
        non-finite reference (it would reach every axis through the inverse)."""
        r = self._check(r_um)
        bad = np.argwhere(~np.isfinite(r))
        if bad.size:
            k, j = bad[0]
            raise InputError(f"reference sample {k} of axis {j} is {float(r[k, j])!r}: decoupling needs finite references")
        return np.linalg.solve(self.matrix, r.T).T

    def _check(self, a: npt.ArrayLike) -> FloatArray:
        try:
            x = np.asarray(a, dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise ParameterError(f"expected samples × {self.axes} axes of numbers: {e}") from e
        if x.ndim != 2 or x.shape[1] != self.axes:
            raise ParameterError(f"expected samples × {self.axes} axes, got shape {x.shape}")
        return x

    def percent(self) -> FloatArray:
        """The off-diagonal gains in % (the diagonal 0)."""
        return 100 * (self.matrix - np.eye(self.axes))


def identify_coupling(records: Sequence[npt.ArrayLike]) -> Coupling:
    """``K`` from one record per axis: ``records[j]`` the sensors' readings (samples × axes)
    [µm] while axis ``j`` alone is driven and the others hold 0 V. ``K[i, j]`` is the slope of
    sensor ``i`` on sensor ``j`` by least squares (an offset beside it), over the samples where
    both read (NaN where a reading is missing). ``InputError`` naming the record when its own
    axis did not move or a sensor has too few readings."""
    records = list(records)
    axes = len(records)
    if not 1 <= axes <= MAX_AXES:
        raise ParameterError(f"one record per axis, 1 to {MAX_AXES} axes, got {axes}")
    k = np.eye(axes)
    for j, rec in enumerate(records):
        try:
            y = np.asarray(rec, dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise InputError(f"record {j} (axis {j} driven) is not an array of readings: {e}") from e
        if y.ndim != 2 or y.shape[1] != axes or y.shape[0] == 0:
            raise InputError(f"record {j} (axis {j} driven) must be samples × {axes} sensors, got shape {y.shape}")
        own = y[:, j]
        seen = own[np.isfinite(own)]
        if seen.size == 0:
            raise InputError(f"record {j}: axis {j}'s own sensor has no reading")
        if np.ptp(seen) < MIN_SPAN_UM:
            raise InputError(f"record {j}: axis {j}'s own sensor moved {np.ptp(seen):.3g} µm, less than "
                             f"{MIN_SPAN_UM:g} µm (was the axis driven?)")
        for i in range(axes):
            if i == j:
                continue
            ok = np.isfinite(own) & np.isfinite(y[:, i])
            if np.count_nonzero(ok) < 10:
                raise InputError(f"record {j}: sensor {i} has {np.count_nonzero(ok)} readings beside axis {j}'s")
            a = np.column_stack((own[ok], np.ones(np.count_nonzero(ok))))
            (slope, _), *_ = np.linalg.lstsq(a, y[ok, i], rcond=None)
            k[i, j] = slope
    try:
        return Coupling(k)
    except ParameterError as e:
        raise InputError(f"the coupling the records give is not usable: {e}") from e


def from_records(paths: Sequence[str | Path]) -> tuple[list[str], Coupling]:
    """The axes' names and ``K`` from one daemon record per axis (``piezolin calibrate --axis
    NAME`` writes them): in each one axis is driven (the one whose voltage moves most) and the
    others rest, every sensor read. Readings the rules of ``piezolin.readings`` leave out, and
    the ramp's, are not used. ``InputError`` naming the record that has no axes, another run's
    axes, or an axis driven twice or never."""
    from piezolin import readings, record

    by_axis: dict[int, FloatArray] = {}
    names: list[str] | None = None
    for path in paths:
        with record.open_record(path) as rec:
            if rec.axes is None:
                raise InputError(f"{path}: a record of one axis: the coupling needs a run of [[axis]] tables")
            if names is not None and rec.axes != names:
                raise InputError(f"{path}: its axes are {rec.axes}, the first record's {names}")
            names = rec.axes
            u, y, flags, y_tick = rec["u_v"], rec["y_um"], rec["flags"], rec["y_tick"]
            index = np.asarray(rec["index"]).astype(np.int64)
            driven = int(np.argmax(np.ptp(np.nan_to_num(np.asarray(u)), axis=0)))
            if driven in by_axis:
                raise InputError(f"{path}: drives axis {names[driven]!r}, as an earlier record does")
            ok = np.ones(rec.rows, dtype=bool)
            for k in range(len(names)):
                f = readings.usable(index, flags[:, k], y_tick[:, k])
                ok &= readings.trusted(f) & (y_tick[:, k] >= 0) & ((f & record.RAMP) == 0)
            by_axis[driven] = np.where(ok[:, None], np.asarray(y, dtype=np.float64), np.nan)
    if names is None:
        raise InputError("no records: one per axis, each driving that axis")
    missing = [names[k] for k in range(len(names)) if k not in by_axis]
    if missing:
        raise InputError(f"no record drives the axes {missing}: one record per axis ({names})")
    return names, identify_coupling([by_axis[k] for k in range(len(names))])


def write_file(path: str | Path, axes: Sequence[str], coupling: Coupling, source: str = "") -> Path:
    """``coupling`` and its axes' names as the TOML ``[coupling]`` table ``read_file`` reads
    (``[coupling] file = "PATH"`` in the daemon's configuration)."""
    path = Path(path)
    rows = ", ".join("[" + ", ".join(repr(float(x)) for x in row) + "]" for row in coupling.matrix)
    path.write_text(f"# The axes' cross-coupling{' from ' + source if source else ''}: sensor i reads "
                    f"sum_j matrix[i][j] * z_j (piezolin.coupling)\n"
                    f"[coupling]\naxes = {json.dumps(list(axes))}\nmatrix = [{rows}]\n")
    return path


def read_file(path: str | Path) -> tuple[list[str], Coupling]:
    """The axes' names and ``K`` of a file ``write_file`` wrote; ``ValueError`` (or
    ``ParameterError``) naming what is missing or wrong, ``OSError`` if it cannot be read."""
    table = tomllib.loads(Path(path).read_text()).get("coupling")
    if not isinstance(table, dict) or "axes" not in table or "matrix" not in table:
        raise ValueError(f"{path}: no [coupling] table with axes and matrix")
    axes = table["axes"]
    if not (isinstance(axes, list) and all(isinstance(a, str) for a in axes)):
        raise ValueError(f"{path}: [coupling] axes = {axes!r}: must be the axes' names")
    coupling = Coupling(np.array(table["matrix"], dtype=np.float64))
    if coupling.axes != len(axes):
        raise ValueError(f"{path}: a {coupling.axes} × {coupling.axes} matrix for the axes {axes}")
    return axes, coupling
