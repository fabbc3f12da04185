"""Type stubs for the Rust extension ``piezolin._native`` (kept by hand, checked by stubtest)."""

import os
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar, Literal, TypeAlias, TypedDict, final

import numpy as np
import numpy.typing as npt

from piezolin._native import _bench as _bench

__all__ = [
    "DAC_DEFAULTS",
    "MAX_AXES",
    "MAX_RATE_HZ",
    "SLICE_S",
    "BoucWen",
    "Compensator",
    "FitResult",
    "Finished",
    "GeneralizedBoucWen",
    "IdentificationError",
    "InputError",
    "LiveHandle",
    "LoopConfig",
    "LoopWidth",
    "Mode",
    "Model",
    "ParameterError",
    "Phase",
    "Plant",
    "PrandtlIshlinskii",
    "Reading",
    "RtLoop",
    "Stats",
    "Tick",
    "gain",
    "hysteresis_percent",
    "identify_defaults",
    "identify_model_raw",
    "identify_raw",
    "phase_lag_deg",
    "pin_cpu",
    "record_layout",
    "request_realtime",
    "rms_error",
    "tracking_error",
    "__version__",
    "_bench",
]
__version__: str
#: The highest loop rate [Hz].
MAX_RATE_HZ: float
#: The most axes one ``RtLoop`` drives.
MAX_AXES: int
#: The longest the daemon waits without checking its stops [s]; the safe ramp's longest period.
SLICE_S: float

class _DacDefaults(TypedDict):
    dac_full_scale_v: float
    amp_gain: float

#: The DAC scaling's defaults (the core's ``Dac::default()``).
DAC_DEFAULTS: _DacDefaults

_ArrayLike: TypeAlias = npt.ArrayLike
_FloatArray: TypeAlias = npt.NDArray[np.float64]

class ParameterError(ValueError):
    """A model, compensator or configuration parameter is invalid; the message names it."""

    #: The parameter at fault (e.g. ``"u_max_v"``, ``"dp"``, ``"reference.amp"``), if known.
    name: str | None
    #: Its value, when it is a number.
    value: float | None
    #: What it must be, when the rule says so (e.g. ``"a number in (0, 100000]"``).
    expected: str | None

class IdentificationError(RuntimeError):
    """Identification did not converge; the message gives the iteration count."""

class InputError(ValueError):
    """Input samples cannot be processed; the message names the first bad one."""

    #: The input at fault (e.g. ``"u"``, ``"ramp_s"``), if known.
    name: str | None
    #: The first bad sample or value, when it is a number.
    value: float | None
    #: What it must be, when the rule says so.
    expected: str | None

@final
class BoucWen:
    """Static Bouc-Wen hysteresis model (voltage in V, displacement in µm)."""

    def __new__(cls, dp: float, a: float, b: float, gamma: float, n: float = 1.0) -> BoucWen: ...
    @property
    def dp(self) -> float: ...
    @property
    def a(self) -> float: ...
    @property
    def b(self) -> float: ...
    @property
    def gamma(self) -> float: ...
    @property
    def n(self) -> float: ...
    @property
    def h(self) -> float: ...
    @property
    def u(self) -> float: ...
    @property
    def y(self) -> float: ...
    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> BoucWen: ...
    def to_dict(self) -> dict[str, float]: ...
    def params(self) -> dict[str, float]: ...
    def step(self, u: float) -> float: ...
    def simulate(self, u: _ArrayLike) -> _FloatArray:
        """The displacements [µm] of the model run from its current state over ``u`` [V]; the
        model itself does not change."""
    def reset(self) -> None: ...
    def set_state(self, u: float, h: float) -> None: ...
    def __eq__(self, value: object, /) -> bool: ...
    def __getnewargs__(self) -> tuple[float, float, float, float, float]: ...
    def __getstate__(self) -> tuple[float, float]: ...
    def __setstate__(self, state: tuple[float, float]) -> None: ...
    def __copy__(self) -> BoucWen: ...
    def __deepcopy__(self, _memo: Any) -> BoucWen: ...

@final
class GeneralizedBoucWen:
    """The generalized Bouc-Wen model for asymmetric loops (parameters only)."""

    def __new__(cls, dp: float, alpha: float, beta: Sequence[float]) -> GeneralizedBoucWen: ...
    @classmethod
    def flores(cls) -> GeneralizedBoucWen: ...
    @property
    def dp(self) -> float: ...
    @property
    def alpha(self) -> float: ...
    @property
    def beta(self) -> list[float]: ...
    def to_dict(self) -> dict[str, Any]: ...
    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> GeneralizedBoucWen: ...
    def __eq__(self, other: object, /) -> bool: ...

@final
class PrandtlIshlinskii:
    """A Prandtl–Ishlinskii model with asymmetric plays (parameters only)."""

    def __new__(cls, p0_um_per_v: float, plays: Sequence[tuple[float, float, float]]) -> PrandtlIshlinskii: ...
    @property
    def p0_um_per_v(self) -> float: ...
    @property
    def plays(self) -> list[tuple[float, float, float]]: ...
    @property
    def min_slope_um_per_v(self) -> float: ...
    def to_dict(self) -> dict[str, Any]: ...
    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PrandtlIshlinskii: ...
    def __eq__(self, other: object, /) -> bool: ...

_Hysteresis: TypeAlias = BoucWen | GeneralizedBoucWen | PrandtlIshlinskii

@final
class Model:
    """The actuator model y = G(s)·[S(φ(U)) + Cr(s)·U], delayed by a dead time (voltage in V,
    displacement in µm)."""

    def __new__(
        cls,
        hysteresis: _Hysteresis,
        *,
        creep: list[tuple[float, float]] | None = None,
        lag_tau_s: float | None = None,
        bending: tuple[float, float] | None = None,
        input_map: tuple[float, float] | None = None,
        dead_time_s: float = 0.0,
        voltage_range_v: tuple[float, float] | None = None,
    ) -> Model: ...
    @property
    def hysteresis(self) -> _Hysteresis: ...
    @property
    def family(self) -> Literal["bouc-wen", "generalized-bouc-wen", "prandtl-ishlinskii"]: ...
    @property
    def input_map(self) -> tuple[float, float] | None: ...
    @property
    def dead_time_s(self) -> float: ...
    @property
    def voltage_range_v(self) -> tuple[float, float]: ...
    @property
    def creep(self) -> list[tuple[float, float]]: ...
    @property
    def lag_tau_s(self) -> float | None: ...
    @property
    def bending(self) -> tuple[float, float] | None: ...
    @property
    def creep_dc_gain_um_per_v(self) -> float: ...
    @property
    def u(self) -> float: ...
    @property
    def y(self) -> float: ...
    def simulate(self, u: _ArrayLike, fs: float) -> _FloatArray:
        """The displacements [µm] of the model run from its current state over ``u`` [V] held
        for a sample each at ``fs`` [Hz]; the model itself does not change."""
    def reset(self) -> None: ...
    def to_dict(self) -> dict[str, Any]: ...
    def __eq__(self, value: object, /) -> bool: ...
    def __copy__(self) -> Model: ...
    def __deepcopy__(self, _memo: Any) -> Model: ...

@final
class Compensator:
    """Inverse multiplicative compensator, U = (yr + h(U)) / dp solved within each sample;
    with a ``Model``, a prefilter for the dynamics and creep solved with the hysteresis."""

    def __new__(
        cls,
        model: BoucWen | Model,
        *,
        u_min: float,
        u_max: float,
        delayed: bool = False,
        fs: float | None = None,
        smoothing_s: float | None = None,
        shaper: Literal["zvd", "zv"] = "zvd",
        keep_state: bool = False,
        slew_v_per_s: float | None = None,
        flat_gain: bool = False,
    ) -> Compensator:
        """A compensator holding its own copy of ``model``, at rest (``keep_state``: in the
        state the model is in); ``slew_v_per_s`` the amplifier's slew rate [V/s] (a ``Model``'s
        compensator only), which every state then follows; ``flat_gain`` (a ``Model``'s only)
        flattens the prefilter's gain on sines, for steps that dip and overshoot about 3 %."""
    def step(self, yr: float) -> float: ...
    def compensate(self, yr: _ArrayLike) -> _FloatArray: ...
    def reset(self) -> None: ...
    @property
    def model(self) -> BoucWen | Model: ...
    @property
    def u_min(self) -> float: ...
    @property
    def u_max(self) -> float: ...
    @property
    def delayed(self) -> bool: ...
    @property
    def delay_s(self) -> float: ...
    @property
    def lead_samples(self) -> int: ...
    @property
    def faults(self) -> int: ...
    @property
    def clipped(self) -> int: ...
    @property
    def slewed(self) -> int: ...
    @property
    def margin_um_per_v(self) -> float:
        """The least slope of the static part within the limits [µm/V] (> 0)."""

@final
class LoopWidth:
    """``hysteresis_percent`` accumulated over a series given in parts, in order."""

    def __new__(cls, x_min: float, x_max: float) -> LoopWidth:
        """An empty loop over inputs in ``[x_min, x_max]``, the range of every x to come."""
    def add(self, x: _ArrayLike, y: _ArrayLike) -> None:
        """Adds the next part of the series."""
    @property
    def samples(self) -> int:
        """Samples added so far."""
    def hysteresis_percent(self, *, span: bool = False) -> float:
        """The number ``hysteresis_percent`` gives on the samples added, all at once."""

@final
class Plant:
    """The simulated amplifier-and-cantilever plant."""

    def __new__(
        cls,
        *,
        dac_full_scale_v: float | None = None,
        amp_gain: float | None = None,
        amp_bandwidth_hz: float | None = None,
        amp_slew_v_per_s: float | None = None,
        amp_limit_v: float | None = None,
        overvoltage_v: float | None = None,
        watchdog_s: float | None = None,
        watchdog_ramp_v_per_s: float | None = None,
        model: _Hysteresis | None = None,
        input_map: tuple[float, float] | None = None,
        creep: list[tuple[float, float]] | None = None,
        lag_tau_s: float | None = None,
        bending: tuple[float, float] | None = None,
        dead_time_s: float | None = None,
        noise_um: float | None = None,
        offset_um: float | None = None,
        resolution_um: float | None = None,
        seed: int | None = None,
    ) -> Plant: ...
    def run(self, u_v: _ArrayLike, fs: float) -> _FloatArray: ...
    def step(self, u_v: float, dt_s: float) -> float: ...
    def set_code(self, code: int) -> None: ...
    def advance(self, dt_s: float) -> float: ...
    def enable(self, on: bool) -> None: ...
    def code(self, u_v: float) -> int: ...
    @classmethod
    def default_params(cls) -> dict[str, Any]:
        """The default plant's keyword arguments: ``Plant(**Plant.default_params())`` is ``Plant()``."""
    @classmethod
    def random_params(
        cls, seed: int, *, rate_hz: float = 10000.0, range_v: float = 75.0,
        hysteresis: Literal["generalized-bouc-wen", "plays"] | None = None,
    ) -> dict[str, Any]:
        """A random actuator's keyword arguments, drawn from realistic ranges."""
    @classmethod
    def ideal_params(cls) -> dict[str, Any]:
        """The ideal chain's keyword arguments (no amplifier dynamics, creep, lag, noise)."""
    @property
    def voltage_v(self) -> float: ...
    @property
    def y_true_um(self) -> float: ...
    @property
    def time_s(self) -> float: ...
    @property
    def status_bits(self) -> int: ...
    @property
    def model(self) -> _Hysteresis: ...
    @property
    def span_v(self) -> float: ...

@final
class LiveHandle:
    """Handle to a live reference, usable from another thread."""

    def command(self, target: float, ramp_s: float) -> None: ...
    def touch(self) -> None: ...
    def age_s(self) -> float: ...

@final
class Phase:
    """Where the loop is."""

    RUNNING: ClassVar[Phase]
    RAMPING: ClassVar[Phase]
    DONE: ClassVar[Phase]
    def __eq__(self, other: object, /) -> bool: ...
    def __hash__(self) -> int: ...

@final
class Mode:
    """How the reference becomes a voltage."""

    COMPENSATED: ClassVar[Mode]
    UNCOMPENSATED: ClassVar[Mode]
    VOLTAGE: ClassVar[Mode]
    def __eq__(self, other: object, /) -> bool: ...
    def __hash__(self) -> int: ...
    @property
    def value(self) -> Literal["compensated", "uncompensated", "voltage"]:
        """The configuration's name of the mode."""
    @property
    def reference_column(self) -> Literal["yr_um", "ur_v"]:
        """The record's reference column: ``yr_um`` [µm], or ``ur_v`` [V] in voltage mode."""

@final
class Reading:
    """A displacement reading as the links hand it to the loop (``piezolin.readings``)."""

    def __new__(cls, y_um: float, tick: int = ..., flags: int = 0) -> Reading:
        """``tick`` defaults to −1 (none)."""
    @property
    def y_um(self) -> float:
        """The displacement [µm]; NaN: no reading."""
    @property
    def tick(self) -> int:
        """The tick whose voltage it answers (−1: none, or it cannot be known)."""
    @property
    def flags(self) -> int:
        """Its reading flags (``Y_UNKNOWN_TICK``, ``Y_OUT_OF_RANGE``)."""

@final
class Tick:
    """What to send this tick."""

    @property
    def index(self) -> int:
        """Tick index (deadline number since the start)."""
    @property
    def code(self) -> int:
        """The int16 DAC code to send (of the first axis)."""
    @property
    def u_v(self) -> float:
        """The voltage it stands for [V] (of the first axis)."""
    @property
    def codes(self) -> list[int]:
        """Every axis's DAC code, in the axes' order."""
    @property
    def u_vs(self) -> list[float]:
        """Every axis's voltage [V], in the axes' order."""
    @property
    def phase(self) -> Phase:
        """Where the loop is after this tick."""
    @property
    def skipped(self) -> int:
        """Deadlines skipped before this one."""
    @property
    def lateness_ns(self) -> int:
        """How late the wake-up was [ns]."""

class _StatsDict(TypedDict):
    rate_hz: float
    ticks: int
    missed_ticks: int
    lateness_p50_us: float
    lateness_p99_us: float
    lateness_p999_us: float
    lateness_max_us: float
    lateness_mean_us: float
    caller_p50_us: float
    caller_p99_us: float
    clipped: int
    slewed: int
    faults: int
    ring_overflow: int
    rows_lost: int
    rows_recorded: int
    reference_ended: bool
    reference_lead_ticks: int
    u_v: float
    reference: float

@final
class Stats:
    """The loop's statistics so far."""

    @property
    def rate_hz(self) -> float: ...
    @property
    def ticks(self) -> int:
        """Ticks served (skipped ones not counted)."""
    @property
    def missed_ticks(self) -> int:
        """Deadlines skipped."""
    @property
    def lateness_p50_us(self) -> float: ...
    @property
    def lateness_p99_us(self) -> float: ...
    @property
    def lateness_p999_us(self) -> float: ...
    @property
    def lateness_max_us(self) -> float: ...
    @property
    def lateness_mean_us(self) -> float: ...
    @property
    def caller_p50_us(self) -> float:
        """The caller's time per tick, median [µs]: from a tick's return to the next call into
        the loop (the frame sent, the bus drained, the checks)."""
    @property
    def caller_p99_us(self) -> float:
        """The caller's time per tick, 99th percentile [µs]."""
    @property
    def clipped(self) -> int: ...
    @property
    def slewed(self) -> int: ...
    @property
    def faults(self) -> int: ...
    @property
    def ring_overflow(self) -> int:
        """Rows lost because the record ring was full."""
    @property
    def rows_lost(self) -> int:
        """Rows the writer could not store (a write error)."""
    @property
    def rows_recorded(self) -> int:
        """Rows the writer has stored so far."""
    @property
    def reference_ended(self) -> bool: ...
    @property
    def reference_lead_ticks(self) -> int:
        """Ticks the reference began into the run, its start value held until then."""
    @property
    def u_v(self) -> float:
        """The last voltage sent [V]."""
    @property
    def reference(self) -> float:
        """The last served tick's reference sample (µm, or V in voltage mode; NaN before the
        first tick and on the safe-stop ramp)."""
    @property
    def u_vs(self) -> list[float]:
        """Every axis's last voltage [V], in the axes' order."""
    @property
    def references(self) -> list[float]:
        """Every axis's last reference sample, in the axes' order."""
    def to_dict(self) -> _StatsDict:
        """The statistics as a plain dict (for the record's JSON)."""

@final
class Finished:
    """What the record's writer stored when the run finished."""

    @property
    def rows(self) -> int:
        """Rows stored (in the rows file, or counted without one)."""
    @property
    def lost(self) -> int:
        """Rows lost after a write error."""
    @property
    def error(self) -> str | None:
        """The first write error, or None."""

@final
class LoopConfig:
    """A run's settings, checked once (rate, limits in the DAC span, invertibility, reference).

    ``reference`` holds ``kind`` (sine, triangle, multisine, chirp, file or socket: the
    configuration's names) and that kind's keys; ``file``
    takes its samples as ``values``, ``socket`` its start as ``initial``. Errors are
    ``ParameterError`` whose ``name`` is the argument at fault."""

    def __new__(
        cls,
        *,
        rate_hz: float,
        mode: Mode,
        reference: Mapping[str, Any],
        model: BoucWen | Model | None,
        u_min_v: float,
        u_max_v: float,
        slew_v_per_s: float,
        dac_full_scale_v: float,
        amp_gain: float,
        ramp_v_per_s: float,
        spin_us: float,
        sensor_offset_um: float = 0.0,
    ) -> LoopConfig: ...
    @property
    def rate_hz(self) -> float: ...
    @property
    def mode(self) -> Mode: ...
    @property
    def spin_us(self) -> float:
        """How long before each deadline the scheduler stops sleeping and spins [µs]."""
    @property
    def sensor_offset_um(self) -> float:
        """The sensor's reading with the actuator at rest [µm], taken off every reading:
        references and recorded readings are positions relative to rest."""
    def measure_tick_cost_s(self) -> float:
        """One tick's computation on this machine [s]: the fastest of a few batches of ticks
        of the configured reference and pipeline (at most about 0.2 s of measuring)."""
    @property
    def delay_s(self) -> float:
        """The complete compensator's prefilter delay [s] (0 otherwise): references known in
        advance are sampled this far ahead; a live reference follows this late."""

@final
class RtLoop:
    """The daemon's real-time loop: call ``tick(reading)`` once per period."""

    def __new__(
        cls,
        *,
        config: LoopConfig | Sequence[LoopConfig],
        rows_path: str | os.PathLike[str] | None,
        rows_metadata: str,
        ring: int = ...,
        start_delay_s: float = 0.01,
        decouple: Sequence[Sequence[float]] | None = None,
    ) -> RtLoop: ...
    def tick(self, reading: Reading | tuple[Reading, ...]) -> Tick | None:
        """Waits for the next deadline; None once the safe-stop ramp has reached 0 V (and the
        ticks asked for by ``rest`` are served)."""
    def wait(self, reading: Reading | tuple[Reading, ...], *, max_wait_s: float) -> bool:
        """Waits at most ``max_wait_s`` for the next tick: True when it is due (call ``tick``),
        False after a slice that ended first."""
    def begin_ramp(self) -> None:
        """Starts the safe stop; below 100 Hz the ramp ticks every 10 ms, the first one now."""
    def rest(self, ticks: int) -> None:
        """Once the ramp is done, ``ticks`` more ticks at 0 V before ``tick`` returns None."""
    @property
    def phase(self) -> Phase: ...
    @property
    def rate_hz(self) -> float: ...
    def live_handle(self) -> LiveHandle | None: ...
    def stats(self) -> Stats: ...
    def lateness_histogram(self) -> list[tuple[int, int]]: ...
    def finish(self, sent: bool) -> Finished: ...

@final
class FitResult:
    """The result of ``identify_raw`` and ``identify_model_raw``; ``piezolin.identify`` wraps it
    in a ``Fit``."""

    @property
    def model(self) -> BoucWen | GeneralizedBoucWen | PrandtlIshlinskii:
        """The identified hysteresis, at rest."""
    @property
    def offset(self) -> float: ...
    @property
    def h0(self) -> float: ...
    @property
    def rmse(self) -> float: ...
    @property
    def nrmse(self) -> float: ...
    @property
    def r2(self) -> float: ...
    @property
    def iterations(self) -> int: ...
    @property
    def invertible(self) -> bool: ...
    @property
    def invertibility_bound(self) -> float: ...
    @property
    def margin_um_per_v(self) -> float:
        """The least slope of the static model over ``voltage_range_v`` [µm/V]."""
    @property
    def voltage_range_v(self) -> tuple[float, float]: ...
    @property
    def message(self) -> str | None: ...
    @property
    def samples(self) -> int: ...
    @property
    def steps(self) -> list[int]:
        """The first samples of the steps the dynamics were fitted on (empty for the static fit)."""
    @property
    def std_errors(self) -> dict[str, float]: ...

class _RecordLayout(TypedDict):
    magic: bytes
    row_bytes: int
    fields: list[tuple[str, str, int]]
    flags: dict[str, int]

def record_layout() -> _RecordLayout:
    """The rows file's layout as the Rust writer defines it."""
def request_realtime(priority: int = 80, cpu: int | None = None) -> list[str]: ...
def pin_cpu(cpu: int) -> str: ...
def hysteresis_percent(x: _ArrayLike, y: _ArrayLike, *, span: bool = False) -> float: ...
def phase_lag_deg(reference: _ArrayLike, output: _ArrayLike, fs: float, f: float) -> float: ...
def gain(reference: _ArrayLike, output: _ArrayLike, fs: float, f: float) -> float: ...
def tracking_error(reference: _ArrayLike, output: _ArrayLike) -> tuple[float, float, float]: ...
def rms_error(reference: _ArrayLike, output: _ArrayLike) -> float: ...
def identify_raw(
    u: _ArrayLike,
    y: _ArrayLike,
    *,
    n: float = 1.0,
    free_n: bool = False,
    max_iterations: int | None = None,
) -> FitResult: ...

class _IdentifyDefaults(TypedDict):
    max_iterations: int
    min_hold_s: float
    step_window_s: float
    step_max_v: float

def identify_defaults() -> _IdentifyDefaults:
    """The identification options' defaults, defined once in the core."""
def identify_model_raw(
    u: _ArrayLike,
    y: _ArrayLike,
    *,
    fs: float,
    creep_taus_s: list[float],
    lag: bool,
    bending: bool,
    creep_shared_from_s: float | None = None,
    min_hold_s: float | None = None,
    step_window_s: float | None = None,
    step_max_v: float | None = None,
    steps_at: list[int] = ...,
    n: float = 1.0,
    free_n: bool = False,
    max_iterations: int | None = None,
    family: str = "bouc-wen",
    input_map: bool = False,
    dead_time: bool = False,
    voltage_range_v: tuple[float, float] | None = None,
    plays: int | None = None,
) -> tuple[Model, FitResult]: ...
