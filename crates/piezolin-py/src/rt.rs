//! The daemon's real-time loop (`piezolin-rt`): `LoopConfig`, `RtLoop`, `LiveHandle`, the
//! values a tick, the statistics and the end of a run return, and the record's layout.
//!
//! The physical rules of a run (rate ≤ 100 kHz, voltage limits inside the DAC span, an
//! invertible model, the live ramp's range) are checked here, once, and each error names the
//! `LoopConfig` argument at fault; `piezolin.config` maps that name to its `[section] key`.

use std::path::PathBuf;
use std::sync::Arc;

use piezolin_core as core;
use piezolin_rt as rt;
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict, PyTuple};

use crate::arrays::samples;
use crate::errors::{self, finite_scalar, Cause};
use crate::full_model::PyModel;
use crate::model::PyBoucWen;

/// The highest loop rate [Hz]: the setpoint frame and the deadline scheduler's resolution
/// (`piezolin._native.MAX_RATE_HZ`).
pub const MAX_RATE_HZ: f64 = 100_000.0;
/// The longest the daemon waits without checking its stops [s] (`piezolin._native.SLICE_S`):
/// the loop's slice, also the longest period of the safe-stop ramp's ticks.
pub const SLICE_S: f64 = rt::RtLoop::<rt::Monotonic>::SLICE_NS as f64 * 1e-9;
/// The longest live ramp [s].
const MAX_LIVE_RAMP_S: f64 = 3600.0;

/// Where the loop is.
#[pyclass(module = "piezolin._native", name = "Phase", eq, frozen, hash, skip_from_py_object)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PyPhase {
    /// Following the reference.
    #[pyo3(name = "RUNNING")]
    Running,
    /// Ramping to 0 V for a safe stop.
    #[pyo3(name = "RAMPING")]
    Ramping,
    /// At 0 V after the ramp: nothing more to send.
    #[pyo3(name = "DONE")]
    Done,
}

impl PyPhase {
    fn repr(self) -> &'static str {
        match self {
            Self::Running => "Phase.RUNNING",
            Self::Ramping => "Phase.RAMPING",
            Self::Done => "Phase.DONE",
        }
    }
}

impl From<rt::Phase> for PyPhase {
    fn from(p: rt::Phase) -> Self {
        match p {
            rt::Phase::Running => Self::Running,
            rt::Phase::Ramping => Self::Ramping,
            rt::Phase::Done => Self::Done,
        }
    }
}

/// How the reference becomes a voltage.
#[pyclass(module = "piezolin._native", name = "Mode", eq, frozen, hash, from_py_object)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PyMode {
    /// The inverse compensator; the reference is a displacement [µm].
    #[pyo3(name = "COMPENSATED")]
    Compensated,
    /// U = yr / dp; the reference is a displacement [µm].
    #[pyo3(name = "UNCOMPENSATED")]
    Uncompensated,
    /// The reference is the voltage [V] itself (identification runs).
    #[pyo3(name = "VOLTAGE")]
    Voltage,
}

// pyo3 methods take `&self`, even of a one-byte enum.
#[allow(clippy::trivially_copy_pass_by_ref)]
#[pymethods]
impl PyMode {
    /// The configuration's name of the mode: "compensated", "uncompensated" or "voltage".
    #[getter]
    fn value(&self) -> &'static str {
        match self {
            Self::Compensated => "compensated",
            Self::Uncompensated => "uncompensated",
            Self::Voltage => "voltage",
        }
    }

    /// What the record's reference column holds in this mode: "yr_um" (a displacement [µm])
    /// or, in voltage mode, "ur_v" (a voltage [V]).
    #[getter]
    fn reference_column(&self) -> &'static str {
        match self {
            Self::Voltage => "ur_v",
            _ => "yr_um",
        }
    }
}

/// A displacement reading as the links hand it to the loop: `y_um` [µm] (NaN: no reading),
/// the tick whose voltage it answers (`tick`, −1: none, or it cannot be known) and its reading
/// flags (`flags`: `Y_UNKNOWN_TICK`, `Y_OUT_OF_RANGE` of `record_layout()["flags"]`). The
/// rules that set them are `piezolin.readings`'.
#[pyclass(module = "piezolin._native", name = "Reading", frozen, get_all, skip_from_py_object)]
#[derive(Clone, Copy)]
pub struct PyReading {
    /// The displacement [µm]; NaN: no reading.
    y_um: f64,
    /// The tick whose voltage it answers (−1: none, or it cannot be known).
    tick: i64,
    /// Its reading flags.
    flags: u8,
}

#[pymethods]
impl PyReading {
    /// Raises ParameterError naming `flags` when it holds a bit that is not a reading flag.
    #[new]
    #[pyo3(signature = (y_um, tick = -1, flags = 0))]
    fn new(y_um: f64, tick: i64, flags: u8) -> PyResult<Self> {
        let mask = rt::record::reading_flags::MASK;
        if flags & !mask != 0 {
            return Err(errors::parameter(
                format!("flags must hold reading flags only (bits {mask:#04x}), got {flags:#04x}"),
                Cause::named("flags").value(f64::from(flags)).expected("Y_UNKNOWN_TICK and Y_OUT_OF_RANGE bits only"),
            ));
        }
        Ok(Self { y_um, tick, flags })
    }

    fn __repr__(&self) -> String {
        format!("Reading(y_um={:?}, tick={}, flags={})", self.y_um, self.tick, self.flags)
    }
}

impl PyReading {
    fn value(&self) -> rt::Reading {
        rt::Reading { y_um: self.y_um, tick: self.tick, flags: self.flags }
    }
}

/// What to send this tick.
#[pyclass(module = "piezolin._native", name = "Tick", frozen)]
pub struct PyTick {
    out: rt::TickOut,
}

#[pymethods]
impl PyTick {
    /// Tick index (deadline number since the start).
    #[getter]
    fn index(&self) -> u64 {
        self.out.index
    }
    /// The int16 DAC code to send (of the first axis).
    #[getter]
    fn code(&self) -> i16 {
        self.out.code
    }
    /// The voltage it stands for [V] (of the first axis).
    #[getter]
    fn u_v(&self) -> f64 {
        self.out.u_v
    }
    /// Every axis's DAC code, in the axes' order.
    #[getter]
    fn codes(&self) -> Vec<i16> {
        self.out.codes[..self.out.axes].to_vec()
    }
    /// Every axis's voltage [V], in the axes' order.
    #[getter]
    fn u_vs(&self) -> Vec<f64> {
        self.out.u_vs[..self.out.axes].to_vec()
    }
    /// Where the loop is after this tick.
    #[getter]
    fn phase(&self) -> PyPhase {
        self.out.phase.into()
    }
    /// Deadlines skipped before this one.
    #[getter]
    fn skipped(&self) -> u64 {
        self.out.skipped
    }
    /// How late the wake-up was [ns].
    #[getter]
    fn lateness_ns(&self) -> u64 {
        self.out.lateness_ns
    }

    fn __repr__(&self) -> String {
        let t = &self.out;
        let values = if t.axes == 1 {
            format!("code={}, u_v={:?}", t.code, t.u_v)
        } else {
            format!("codes={:?}, u_vs={:?}", &t.codes[..t.axes], &t.u_vs[..t.axes])
        };
        format!(
            "Tick(index={}, {values}, phase={}, skipped={}, lateness_ns={})",
            t.index,
            PyPhase::from(t.phase).repr(),
            t.skipped,
            t.lateness_ns
        )
    }
}

/// The loop's statistics so far.
#[pyclass(module = "piezolin._native", name = "Stats", frozen, get_all)]
pub struct PyStats {
    /// Loop rate [Hz].
    rate_hz: f64,
    /// Ticks served (skipped ones not counted).
    ticks: u64,
    /// Deadlines skipped.
    missed_ticks: u64,
    /// Wake-up lateness quantiles, maximum and mean [µs].
    lateness_p50_us: f64,
    lateness_p99_us: f64,
    lateness_p999_us: f64,
    lateness_max_us: f64,
    lateness_mean_us: f64,
    /// The caller's time per tick (from a tick's return to the next call into the loop: the
    /// frame's send, the bus drained, the checks), median and 99th percentile [µs].
    caller_p50_us: f64,
    caller_p99_us: f64,
    /// Ticks whose voltage was clipped to a limit, slowed by the slew limit, or held on a
    /// non-finite reference.
    clipped: u64,
    slewed: u64,
    faults: u64,
    /// Rows lost because the record ring was full (ticks: with several axes, a tick's rows
    /// are kept or lost together).
    ring_overflow: u64,
    /// Rows the writer could not store (a write error), in ticks.
    rows_lost: u64,
    /// Rows the writer has stored so far, in ticks (one row per axis each).
    rows_recorded: u64,
    /// Whether the reference ran out (a file or chirp reference).
    reference_ended: bool,
    /// Ticks the reference began into the run, its start value held until then (the
    /// complete compensator's preview, rounded up; 0 without one): the reference's sample `k`
    /// is tick `k + reference_lead_ticks`.
    reference_lead_ticks: u64,
    /// The last voltage sent [V].
    u_v: f64,
    /// The last served tick's reference sample (µm, or V in voltage mode; NaN before the
    /// first tick and on the safe-stop ramp).
    reference: f64,
    /// Every axis's last voltage [V] and reference sample, in the axes' order (`u_v` and
    /// `reference` are the first's).
    u_vs: Vec<f64>,
    references: Vec<f64>,
}

#[pymethods]
impl PyStats {
    /// The scalar statistics as a plain dict (for the record's JSON), keyed by attribute name
    /// (every attribute but the per-axis `u_vs` and `references`).
    fn to_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        d.set_item("rate_hz", self.rate_hz)?;
        d.set_item("ticks", self.ticks)?;
        d.set_item("missed_ticks", self.missed_ticks)?;
        d.set_item("lateness_p50_us", self.lateness_p50_us)?;
        d.set_item("lateness_p99_us", self.lateness_p99_us)?;
        d.set_item("lateness_p999_us", self.lateness_p999_us)?;
        d.set_item("lateness_max_us", self.lateness_max_us)?;
        d.set_item("lateness_mean_us", self.lateness_mean_us)?;
        d.set_item("caller_p50_us", self.caller_p50_us)?;
        d.set_item("caller_p99_us", self.caller_p99_us)?;
        d.set_item("clipped", self.clipped)?;
        d.set_item("slewed", self.slewed)?;
        d.set_item("faults", self.faults)?;
        d.set_item("ring_overflow", self.ring_overflow)?;
        d.set_item("rows_lost", self.rows_lost)?;
        d.set_item("rows_recorded", self.rows_recorded)?;
        d.set_item("reference_ended", self.reference_ended)?;
        d.set_item("reference_lead_ticks", self.reference_lead_ticks)?;
        d.set_item("u_v", self.u_v)?;
        d.set_item("reference", self.reference)?;
        Ok(d)
    }
}

/// What the record's writer stored when the run finished.
#[pyclass(module = "piezolin._native", name = "Finished", frozen, get_all)]
pub struct PyFinished {
    /// Rows stored (in the rows file, or counted without one), in ticks (one row per axis each).
    rows: u64,
    /// Rows lost after a write error, in ticks.
    lost: u64,
    /// The first write error, or None.
    error: Option<String>,
}

/// A handle to a live reference, usable from another thread while the loop runs.
#[pyclass(module = "piezolin._native", name = "LiveHandle")]
pub struct PyLiveHandle {
    input: Arc<rt::LiveInput>,
}

#[pymethods]
impl PyLiveHandle {
    /// Move to `target` (µm, or V in voltage mode) over `ramp_s` seconds, in [0, 3600).
    /// Raises InputError naming `target` or `ramp_s`.
    fn command(&self, target: f64, ramp_s: f64) -> PyResult<()> {
        finite_scalar("target", target)?;
        if !(0.0..MAX_LIVE_RAMP_S).contains(&ramp_s) {
            return Err(errors::input(
                format!("ramp_s must be in [0, 3600), got {ramp_s}"),
                Cause::named("ramp_s").value(ramp_s).expected("in [0, 3600)"),
            ));
        }
        self.input.command(target, ramp_s, rt::monotonic_ns());
        Ok(())
    }
    /// Marks the live source alive.
    fn touch(&self) {
        self.input.touch(rt::monotonic_ns());
    }
    /// Seconds since the last command or touch.
    fn age_s(&self) -> f64 {
        rt::monotonic_ns().saturating_sub(self.input.last_ns()) as f64 * 1e-9
    }
}

/// A checked reference: a signal, or a live source made afresh for each loop.
#[derive(Clone)]
enum ReferenceSpec {
    Signal(rt::Reference),
    Live { initial: f64 },
}

fn reference_key(spec: &Bound<'_, PyDict>, kind: &str, key: &str, default: Option<f64>) -> PyResult<f64> {
    let name = format!("reference.{key}");
    match spec.get_item(key)? {
        Some(v) => v.extract::<f64>().map_err(|_| {
            errors::parameter(format!("{name} must be a number, got {v}"), Cause::named(&name).expected("a number"))
        }),
        None => default
            .ok_or_else(|| errors::parameter(format!("reference kind {kind:?} needs {key}"), Cause::named(&name))),
    }
}

/// The reference from its spec: `kind` (sine, triangle, multisine, chirp, file, socket; the
/// configuration's names) and that kind's keys, the configuration's names too.
fn reference_from(spec: &Bound<'_, PyDict>) -> PyResult<ReferenceSpec> {
    let kind: String = spec
        .get_item("kind")?
        .ok_or_else(|| errors::parameter("reference.kind is required", Cause::named("reference.kind")))?
        .extract()?;
    let key = |k: &str, default: Option<f64>| reference_key(spec, &kind, k, default);
    let r = match kind.as_str() {
        "sine" => rt::Reference::Sine {
            amp: key("amp", None)?,
            freq_hz: key("freq_hz", None)?,
            offset: key("offset", Some(0.0))?,
            phase_rad: key("phase_rad", Some(0.0))?,
        },
        "triangle" => rt::Reference::Triangle {
            amp: key("amp", None)?,
            freq_hz: key("freq_hz", None)?,
            offset: key("offset", Some(0.0))?,
        },
        "multisine" => {
            let bad = || {
                errors::parameter(
                    "reference.tones must be a list of [amp, freq_hz, phase_rad]",
                    Cause::named("reference.tones").expected("a list of [amp, freq_hz, phase_rad]"),
                )
            };
            let tones: Vec<Vec<f64>> = spec
                .get_item("tones")?
                .ok_or_else(|| {
                    errors::parameter(format!("reference kind {kind:?} needs tones"), Cause::named("reference.tones"))
                })?
                .extract()
                .map_err(|_| bad())?;
            let tones = tones
                .into_iter()
                .map(|t| match t[..] {
                    [amp, freq_hz, phase_rad] => Ok((amp, freq_hz, phase_rad)),
                    _ => Err(bad()),
                })
                .collect::<PyResult<Vec<_>>>()?;
            rt::Reference::Multisine { tones, offset: key("offset", Some(0.0))? }
        }
        "chirp" => rt::Reference::Chirp {
            amp: key("amp", None)?,
            f0_hz: key("f0_hz", None)?,
            f1_hz: key("f1_hz", None)?,
            duration_s: key("duration_s", None)?,
            offset: key("offset", Some(0.0))?,
        },
        "file" => {
            let v = spec.get_item("values")?.ok_or_else(|| {
                errors::parameter(format!("reference kind {kind:?} needs values"), Cause::named("reference.values"))
            })?;
            let values = samples(&v, "reference.values")?.as_slice()?.to_vec();
            let repeat = spec.get_item("repeat")?.map(|r| r.is_truthy()).transpose()?.unwrap_or(false);
            rt::Reference::Samples { values, repeat }
        }
        "socket" => return Ok(ReferenceSpec::Live { initial: key("initial", Some(0.0))? }),
        other => {
            return Err(errors::parameter(
                format!("reference.kind must be one of sine, triangle, multisine, chirp, file, socket; got {other:?}"),
                Cause::named("reference.kind"),
            ))
        }
    };
    Ok(ReferenceSpec::Signal(r))
}

fn checked(name: &str, x: f64, ok: bool, expected: &str) -> PyResult<f64> {
    if ok {
        Ok(x)
    } else {
        Err(errors::parameter(
            format!("{name} must be {expected}, got {x}"),
            Cause::named(name).value(x).expected(expected),
        ))
    }
}

/// A run's settings, checked once: every physical rule holds when this exists. Errors are
/// ParameterErrors whose `name` is the argument at fault (`dp` for a model that is not
/// invertible, `reference.KEY` for a reference key).
///
/// `mode` COMPENSATED and UNCOMPENSATED need `model`: a BoucWen, or a Model (with creep or
/// dynamics, COMPENSATED runs the complete compensator at the loop's rate and samples references
/// known in advance ahead by its delay). `reference` is a dict: `kind` and that
/// kind's keys (`file` takes the samples as `values`, `socket` its start as `initial`).
/// `ramp_v_per_s` is the safe-stop ramp rate, `spin_us` how long before each deadline the
/// scheduler stops sleeping and spins. References are positions relative to rest, and so is
/// every reading recorded: `sensor_offset_um` [µm, finite] is the sensor's reading with the
/// actuator at rest (0 V, relaxed), taken off each reading (what `identify` fits as `offset`).
#[pyclass(module = "piezolin._native", name = "LoopConfig", frozen)]
pub struct PyLoopConfig {
    rate_hz: f64,
    mode: PyMode,
    period_ns: u64,
    spin_ns: u64,
    sensor_offset_um: f64,
    ramp_v_per_s: f64,
    pipeline: rt::Pipeline,
    reference: ReferenceSpec,
}

#[pymethods]
impl PyLoopConfig {
    #[new]
    #[pyo3(signature = (
        *, rate_hz, mode, reference, model, u_min_v, u_max_v, slew_v_per_s, dac_full_scale_v,
        amp_gain, ramp_v_per_s, spin_us, sensor_offset_um = 0.0
    ))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        rate_hz: f64,
        mode: PyMode,
        reference: &Bound<'_, PyDict>,
        model: Option<&Bound<'_, PyAny>>,
        u_min_v: f64,
        u_max_v: f64,
        slew_v_per_s: f64,
        dac_full_scale_v: f64,
        amp_gain: f64,
        ramp_v_per_s: f64,
        spin_us: f64,
        sensor_offset_um: f64,
    ) -> PyResult<Self> {
        let rate_hz = checked("rate_hz", rate_hz, rate_hz > 0.0 && rate_hz <= MAX_RATE_HZ, "a number in (0, 100000]")?;
        let ramp_v_per_s =
            checked("ramp_v_per_s", ramp_v_per_s, ramp_v_per_s.is_finite() && ramp_v_per_s > 0.0, "finite and > 0")?;
        let spin_us = checked("spin_us", spin_us, spin_us.is_finite() && spin_us >= 0.0, "finite and >= 0")?;
        let sensor_offset_um = checked("sensor_offset_um", sensor_offset_um, sensor_offset_um.is_finite(), "finite")?;
        let dac = core::Dac::new(dac_full_scale_v, amp_gain).map_err(|e| errors::from_parameter(&e))?;
        let need_model = || {
            model
                .ok_or_else(|| errors::parameter(format!("mode {} needs a model", mode.value()), Cause::named("model")))
        };
        let m = match mode {
            PyMode::Compensated => compensated_mode(need_model()?, rate_hz, u_min_v, u_max_v)?,
            PyMode::Uncompensated => rt::Mode::Uncompensated { dp: model_dp(need_model()?)? },
            PyMode::Voltage => rt::Mode::Voltage,
        };
        let period_ns = (1e9 / rate_hz).round() as u64;
        let safety = rt::Safety { u_min_v, u_max_v, slew_v_per_s };
        let pipeline = rt::Pipeline::new(m, safety, dac, period_ns as f64 * 1e-9).map_err(|e| limits_err(&e))?;
        Ok(Self {
            rate_hz,
            mode,
            period_ns,
            spin_ns: (spin_us * 1e3) as u64,
            sensor_offset_um,
            ramp_v_per_s,
            pipeline,
            reference: reference_from(reference)?,
        })
    }

    /// Loop rate [Hz].
    #[getter]
    fn rate_hz(&self) -> f64 {
        self.rate_hz
    }
    /// How the reference becomes a voltage.
    #[getter]
    fn mode(&self) -> PyMode {
        self.mode
    }
    /// How long before each deadline the scheduler stops sleeping and spins [µs] (whole ns).
    #[getter]
    fn spin_us(&self) -> f64 {
        self.spin_ns as f64 / 1e3
    }
    /// The sensor's reading at rest [µm], taken off every reading.
    #[getter]
    fn sensor_offset_um(&self) -> f64 {
        self.sensor_offset_um
    }

    /// What one tick's computation costs on this machine [s]: the configured reference
    /// through a copy of the configured pipeline (compensator, limits, DAC code), the fastest
    /// of up to 5 batches of 100 ticks (a live reference: a triangle over ± the DAC span, as
    /// a displacement in compensated mode). Stops after about 0.2 s, so a model far
    /// too slow is measured on fewer ticks. The daemon refuses a rate it cannot hold.
    fn measure_tick_cost_s(&self, py: Python<'_>) -> f64 {
        let mut pipeline = self.pipeline.clone();
        let mut reference = match &self.reference {
            ReferenceSpec::Signal(r) => r.clone(),
            ReferenceSpec::Live { .. } => {
                let span_v = self.pipeline.dac().span_v();
                let amp = self.pipeline.compensator().map_or(span_v, |c| c.model().params().dp * span_v);
                rt::Reference::Triangle { amp, freq_hz: self.rate_hz / f64::from(COST_BATCH_TICKS), offset: 0.0 }
            }
        };
        let period_s = self.period_ns as f64 * 1e-9;
        py.detach(move || {
            let start = rt::monotonic_ns();
            let mut best_ns = f64::INFINITY;
            let mut index = 0u64;
            for _ in 0..COST_BATCHES {
                let t0 = rt::monotonic_ns();
                let mut n = 0u32;
                let mut now = t0;
                while n < COST_BATCH_TICKS && now - start < COST_BUDGET_NS {
                    let r = reference.sample(index, index as f64 * period_s, now).unwrap_or(0.0);
                    std::hint::black_box(pipeline.step(r));
                    index += 1;
                    n += 1;
                    now = rt::monotonic_ns();
                }
                best_ns = best_ns.min((now - t0) as f64 / f64::from(n));
                if now - start >= COST_BUDGET_NS {
                    break;
                }
            }
            best_ns * 1e-9
        })
    }
    /// How late the actuator's output follows the reference the compensator is given [s]:
    /// the complete compensator's prefilter delay (0 otherwise). References known in advance
    /// are sampled this far ahead; a live (socket) reference follows this late.
    #[getter]
    fn delay_s(&self) -> f64 {
        self.pipeline.preview_s()
    }
}

/// The compensator for `model` (a `BoucWen`, or a `Model` of the paper's Bouc-Wen alone: the
/// hysteresis compensator, as fast as ever; any other `Model`: the complete one at the loop's
/// rate).
fn compensated_mode(model: &Bound<'_, PyAny>, rate_hz: f64, u_min_v: f64, u_max_v: f64) -> PyResult<rt::Mode> {
    if let Ok(full) = model.cast::<PyModel>() {
        let full = full.borrow();
        if !full.is_plain_bouc_wen() {
            let mut m = full.inner.clone();
            m.set_period(1.0 / rate_hz).map_err(|e| errors::from_parameter(&e))?;
            let comp = core::ModelCompensator::new(&m, u_min_v, u_max_v, core::PrefilterOptions::default())
                .map_err(|e| limits_err(&e))?;
            return Ok(rt::Mode::Full(Box::new(comp)));
        }
    }
    let hysteresis = hysteresis_of(model)?;
    Ok(rt::Mode::Compensated(core::Compensator::new(hysteresis, u_min_v, u_max_v, false).map_err(|e| limits_err(&e))?))
}

/// The Bouc-Wen hysteresis of a `BoucWen`, or of a `Model` of the paper's family (at rest).
fn hysteresis_of(model: &Bound<'_, PyAny>) -> PyResult<core::BoucWen> {
    if let Ok(bw) = model.cast::<PyBoucWen>() {
        return Ok(bw.borrow().inner.clone());
    }
    if let Ok(full) = model.cast::<PyModel>() {
        if let Some(p) = full.borrow().inner.params().hysteresis.bouc_wen() {
            return core::BoucWen::new(p).map_err(|e| errors::from_parameter(&e));
        }
    }
    Err(errors::parameter(
        format!("model must be a BoucWen or a Model, got {}", model.get_type().name()?),
        Cause::named("model"),
    ))
}

/// The piezo coefficient [µm/V] of a `BoucWen` or of any `Model`'s hysteresis (the
/// uncompensated mode's `U = yr / dp`).
fn model_dp(model: &Bound<'_, PyAny>) -> PyResult<f64> {
    if let Ok(full) = model.cast::<PyModel>() {
        return Ok(full.borrow().inner.params().hysteresis.dp());
    }
    Ok(hysteresis_of(model)?.params().dp)
}

/// `LoopConfig.measure_tick_cost_s`: batches, ticks per batch, and the time it may take [ns].
const COST_BATCHES: usize = 5;
const COST_BATCH_TICKS: u32 = 100;
const COST_BUDGET_NS: u64 = 200_000_000;

/// The core's error, with `u_min`/`u_max` named as `LoopConfig`'s `u_min_v`/`u_max_v`.
fn limits_err(e: &core::ParameterError) -> PyErr {
    match *e {
        core::ParameterError::Limits { u_min, .. } => {
            errors::parameter(e.to_string(), Cause::named("u_min_v").value(u_min).expected("u_min_v < 0 < u_max_v"))
        }
        _ => errors::from_parameter(e),
    }
}

/// The daemon's real-time loop (Rust): deadline scheduler, reference, compensator, safety,
/// DAC codes, lateness statistics and the lock-free record ring, as `config` says (a
/// `LoopConfig`, or a list of 1 to `MAX_AXES` of them: one per axis, ticked together). The bus
/// I/O is the caller's: call `tick(reading)` once per period; it waits (GIL released) for the
/// next deadline and returns what to send. Every tick's rows (one per axis) are streamed to
/// `rows_path` (a rows file whose header holds `rows_metadata`; see `piezolin.record`) or, with
/// None, only counted. `ring` is the record ring's capacity [ticks], `start_delay_s` the time
/// to tick 0. `decouple`: the inverse of the axes' coupling matrix `K` (one row per axis; see
/// `piezolin.coupling`): each axis's pipeline gets `K⁻¹·r` of the axes' references `r`, so that
/// the coupled sensors read `r`; the record keeps `r`.
#[pyclass(module = "piezolin._native", name = "RtLoop", unsendable)]
pub struct PyRtLoop {
    inner: rt::RtLoop,
    live: Option<Arc<rt::LiveInput>>,
    rate_hz: f64,
    /// The readings handed to a tick, one per axis (kept: no allocation per tick).
    readings: Vec<rt::Reading>,
}

#[pymethods]
impl PyRtLoop {
    #[new]
    #[pyo3(signature = (*, config, rows_path, rows_metadata, ring = 1 << 18, start_delay_s = 0.01, decouple = None))]
    fn new(
        config: &Bound<'_, PyAny>,
        rows_path: Option<PathBuf>,
        rows_metadata: &str,
        ring: usize,
        start_delay_s: f64,
        decouple: Option<Vec<Vec<f64>>>,
    ) -> PyResult<Self> {
        if ring < 2 {
            return Err(errors::parameter(
                format!("ring must be >= 2 rows, got {ring}"),
                Cause::named("ring").value(ring as f64).expected(">= 2"),
            ));
        }
        let configs = axis_configs(config)?;
        let first = configs[0].get();
        let decouple = decouple.map(|m| decoupling(&m, &configs)).transpose()?;
        let mut live = None;
        let mut axes = Vec::with_capacity(configs.len());
        for c in &configs {
            let c = c.get();
            let reference = match &c.reference {
                ReferenceSpec::Signal(r) => r.clone(),
                ReferenceSpec::Live { initial } => {
                    let input = Arc::new(rt::LiveInput::default());
                    input.touch(rt::monotonic_ns());
                    live = Some(input.clone());
                    rt::Reference::Live(rt::LiveState::new(input, *initial))
                }
            };
            axes.push(rt::AxisSpec {
                reference,
                pipeline: c.pipeline.clone(),
                ramp_v_per_s: c.ramp_v_per_s,
                sensor_offset_um: c.sensor_offset_um,
            });
        }
        let sink = match &rows_path {
            Some(p) => rt::Sink::create_file(p, rows_metadata).map_err(|e| {
                errors::parameter(
                    format!("cannot create the rows file {}: {e}", p.display()),
                    Cause::named("rows_path"),
                )
            })?,
            None => rt::Sink::Discard,
        };
        rt::clock::set_timer_slack_1ns();
        let mut inner = rt::RtLoop::with_axes(
            rt::Monotonic,
            first.period_ns,
            first.spin_ns,
            axes,
            ring.saturating_mul(configs.len()),
            sink,
            (start_delay_s.max(0.0) * 1e9) as u64,
        );
        if let Some(inverse) = decouple {
            inner = inner.with_decoupling(inverse);
        }
        Ok(Self { inner, live, rate_hz: first.rate_hz, readings: Vec::with_capacity(rt::MAX_AXES) })
    }

    /// Closes the previous tick with `reading` (the latest reading, or one whose `y_um` is
    /// NaN when there is no new one: the previous one is kept; every row closed carries it,
    /// its tick and its flags; several axes: a tuple of one reading per axis), waits for the
    /// next deadline (GIL released) and returns what to send, or None once the safe-stop ramp
    /// has reached 0 V. Raises InputError naming `reading` if it is neither.
    fn tick(&mut self, py: Python<'_>, reading: &Bound<'_, PyAny>) -> PyResult<Option<PyTick>> {
        self.take(reading)?;
        let (inner, readings) = (&mut self.inner, &self.readings);
        Ok(py.detach(|| inner.tick_axes(readings)).map(|out| PyTick { out }))
    }

    /// Takes `reading` as `tick` does and waits (GIL released) for the next tick, at most
    /// `max_wait_s` [s, >= 0]: True when it is due (call `tick` now), False after a slice that
    /// ended before it. The daemon waits in slices of `SLICE_S`, so its stop and bus checks
    /// run every slice at any rate; at rates above 1/`max_wait_s` it is True at once.
    /// Raises InputError naming `max_wait_s` if it is negative or NaN.
    #[pyo3(signature = (reading, *, max_wait_s))]
    fn wait(&mut self, py: Python<'_>, reading: &Bound<'_, PyAny>, max_wait_s: f64) -> PyResult<bool> {
        if max_wait_s.is_nan() || max_wait_s < 0.0 {
            return Err(errors::input(
                format!("max_wait_s must be >= 0, got {max_wait_s}"),
                Cause::named("max_wait_s").value(max_wait_s).expected(">= 0"),
            ));
        }
        // Saturates: inf waits for the deadline itself.
        let max_wait_ns = (max_wait_s * 1e9) as u64;
        self.take(reading)?;
        let (inner, readings) = (&mut self.inner, &self.readings);
        Ok(py.detach(|| inner.wait_axes(readings, max_wait_ns)))
    }

    /// Starts the safe stop: the voltage ramps to 0 V from the next tick. Below 100 Hz the
    /// ramp ticks every 10 ms instead, its first tick due now (10 ms after the last tick at
    /// the earliest), so a slow loop stops at once and at the ramp's rate.
    fn begin_ramp(&mut self) {
        self.inner.begin_ramp();
    }

    /// Once the safe-stop ramp is done, `ticks` more ticks at 0 V before `tick` returns None
    /// (recorded as the ramp's rows), so the readings still on their way reach the record.
    fn rest(&mut self, ticks: u64) {
        self.inner.rest(ticks);
    }

    /// Where the loop is.
    #[getter]
    fn phase(&self) -> PyPhase {
        self.inner.phase().into()
    }

    /// Loop rate [Hz].
    #[getter]
    fn rate_hz(&self) -> f64 {
        self.rate_hz
    }

    /// The live reference's handle (None unless the reference kind is "socket").
    fn live_handle(&self) -> Option<PyLiveHandle> {
        self.live.as_ref().map(|i| PyLiveHandle { input: i.clone() })
    }

    /// Tick statistics so far.
    fn stats(&self) -> PyStats {
        let h = &self.inner.lateness;
        let p = self.inner.pipeline();
        PyStats {
            rate_hz: self.rate_hz,
            ticks: self.inner.ticks(),
            missed_ticks: self.inner.scheduler().missed(),
            lateness_p50_us: h.quantile_ns(0.5) as f64 * 1e-3,
            lateness_p99_us: h.quantile_ns(0.99) as f64 * 1e-3,
            lateness_p999_us: h.quantile_ns(0.999) as f64 * 1e-3,
            lateness_max_us: h.max_ns() as f64 * 1e-3,
            lateness_mean_us: h.mean_ns() * 1e-3,
            caller_p50_us: self.inner.caller.quantile_ns(0.5) as f64 * 1e-3,
            caller_p99_us: self.inner.caller.quantile_ns(0.99) as f64 * 1e-3,
            clipped: self.inner.pipelines().map(|p| p.clipped).sum(),
            slewed: self.inner.pipelines().map(|p| p.slewed).sum(),
            faults: self.inner.pipelines().map(|p| p.faults).sum(),
            ring_overflow: self.inner.ring_overflow(),
            rows_lost: self.inner.record_lost(),
            rows_recorded: self.inner.recorded(),
            reference_ended: self.inner.reference_ended(),
            reference_lead_ticks: self.inner.lead_ticks(),
            u_v: p.u_v(),
            reference: self.inner.last_reference(),
            u_vs: self.inner.pipelines().map(rt::Pipeline::u_v).collect(),
            references: self.inner.last_references().collect(),
        }
    }

    /// Lateness histogram: list of (bin lower edge ns, count), 1 µs bins.
    fn lateness_histogram(&self) -> Vec<(u64, u64)> {
        self.inner.lateness.nonzero_bins()
    }

    /// Closes the last tick (sent or not), waits for every row to be stored and says what
    /// was. Read the rows with `piezolin.record.read_rows`.
    fn finish(&mut self, py: Python<'_>, sent: bool) -> PyFinished {
        let inner = &mut self.inner;
        let axes = inner.axes() as u64;
        let done = py.detach(|| inner.finish(sent));
        PyFinished { rows: done.count / axes, lost: done.lost.div_ceil(axes), error: done.error }
    }
}

impl PyRtLoop {
    /// `reading` (a Reading, or a tuple of one per axis) into `self.readings`.
    fn take(&mut self, reading: &Bound<'_, PyAny>) -> PyResult<()> {
        self.readings.clear();
        let axes = self.inner.axes();
        if axes == 1 {
            if let Ok(r) = reading.cast::<PyReading>() {
                self.readings.push(r.get().value());
                return Ok(());
            }
        }
        let bad = || {
            errors::input(
                if axes == 1 {
                    format!("reading must be a Reading or a tuple of 1 Reading, got {reading}")
                } else {
                    format!("reading must be a tuple of {axes} Readings (one per axis), got {reading}")
                },
                Cause::named("reading"),
            )
        };
        let tuple = reading.cast::<PyTuple>().map_err(|_| bad())?;
        if tuple.len() != axes {
            return Err(bad());
        }
        for r in tuple.iter() {
            self.readings.push(r.cast::<PyReading>().map_err(|_| bad())?.get().value());
        }
        Ok(())
    }
}

/// The axes' settings of one loop: a `LoopConfig`, or a list of 1 to `MAX_AXES` of them at
/// one rate and spin (a live reference on one axis only, of a single-axis loop).
fn axis_configs<'py>(config: &Bound<'py, PyAny>) -> PyResult<Vec<Bound<'py, PyLoopConfig>>> {
    if let Ok(c) = config.cast::<PyLoopConfig>() {
        return Ok(vec![c.clone()]);
    }
    let bad = |why: String| errors::parameter(why, Cause::named("config"));
    let configs: Vec<Bound<'py, PyLoopConfig>> = config.extract().map_err(|_| {
        bad(format!(
            "config must be a LoopConfig or a list of them, got {}",
            config.get_type().name().map_or_else(|_| "?".into(), |n| n.to_string())
        ))
    })?;
    if !(1..=rt::MAX_AXES).contains(&configs.len()) {
        return Err(bad(format!("config must hold 1 to {} axes, got {}", rt::MAX_AXES, configs.len())));
    }
    let first = configs[0].get();
    for (k, c) in configs.iter().enumerate() {
        let c = c.get();
        if c.period_ns != first.period_ns || c.spin_ns != first.spin_ns {
            return Err(bad(format!(
                "every axis runs at one rate and spin: axis {k} has rate_hz {} and spin_us {}, axis 0 {} and {}",
                c.rate_hz,
                c.spin_ns as f64 / 1e3,
                first.rate_hz,
                first.spin_ns as f64 / 1e3
            )));
        }
        if configs.len() > 1 && matches!(c.reference, ReferenceSpec::Live { .. }) {
            return Err(errors::parameter(
                format!("axis {k}: a live (socket) reference drives a single-axis loop only"),
                Cause::named("reference.kind"),
            ));
        }
    }
    Ok(configs)
}

/// `decouple` (the inverse of the coupling matrix, one row per axis) checked for `configs`: as
/// many rows and columns as axes, finite, and the references displacements (not voltage mode).
fn decoupling(m: &[Vec<f64>], configs: &[Bound<'_, PyLoopConfig>]) -> PyResult<[[f64; rt::MAX_AXES]; rt::MAX_AXES]> {
    let n = configs.len();
    let bad = |why: String| errors::parameter(why, Cause::named("decouple"));
    if m.len() != n || m.iter().any(|row| row.len() != n) {
        return Err(bad(format!("decouple must be {n} rows of {n} numbers (one per axis), got {m:?}")));
    }
    if configs.iter().any(|c| c.get().mode == PyMode::Voltage) {
        return Err(bad("decouple: the references of voltage mode are voltages, not displacements".into()));
    }
    let mut out = [[0.0; rt::MAX_AXES]; rt::MAX_AXES];
    for (i, row) in m.iter().enumerate() {
        for (j, &x) in row.iter().enumerate() {
            if !x.is_finite() {
                return Err(bad(format!("decouple[{i}][{j}] must be finite, got {x}")));
            }
            out[i][j] = x;
        }
    }
    Ok(out)
}

/// The rows file's layout, as `piezolin_rt::record` writes it: `magic` (bytes), `row_bytes`,
/// `fields` (a list of (name, numpy dtype string, byte offset); the reference column is
/// `reference`, named for its unit by `Mode.reference_column` in the record), `flags` (name to
/// bit of the `flags` column).
#[pyfunction]
pub fn record_layout(py: Python<'_>) -> PyResult<Bound<'_, PyDict>> {
    use rt::record;
    let d = PyDict::new(py);
    d.set_item("magic", PyBytes::new(py, record::FILE_MAGIC))?;
    d.set_item("row_bytes", record::ROW_BYTES)?;
    let fields: Vec<(&str, &str, usize)> = record::FIELDS.iter().map(|f| (f.name, f.dtype, f.offset)).collect();
    d.set_item("fields", fields)?;
    let flags = PyDict::new(py);
    for (name, bit) in record::all_flags() {
        flags.set_item(name, bit)?;
    }
    d.set_item("flags", flags)?;
    Ok(d)
}

/// The DAC scaling's defaults, the core's `Dac::default()`: `dac_full_scale_v` [V] and
/// `amp_gain` [V/V] (`piezolin._native.DAC_DEFAULTS`).
pub fn dac_defaults(py: Python<'_>) -> PyResult<Bound<'_, PyDict>> {
    let dac = core::Dac::default();
    let d = PyDict::new(py);
    d.set_item("dac_full_scale_v", dac.full_scale_v)?;
    d.set_item("amp_gain", dac.gain)?;
    Ok(d)
}

/// Asks for SCHED_FIFO at `priority`, mlockall and (optionally) a CPU; returns one line per
/// request saying whether the system granted it.
#[pyfunction]
#[pyo3(signature = (priority = 80, cpu = None))]
pub fn request_realtime(priority: i32, cpu: Option<usize>) -> Vec<String> {
    rt::realtime::request(priority, cpu)
}

/// Pins the calling thread (and the threads it starts afterwards) to `cpu`, without asking for
/// anything else; the line saying whether the system granted it.
#[pyfunction]
pub fn pin_cpu(cpu: usize) -> String {
    rt::realtime::pin(cpu)
}
