//! Benchmark harnesses over the daemon's scheduler (`piezolin._native._bench`), kept out of
//! the production namespace: `bench/daemon_latency.py` compares the daemon's lateness with a
//! bare loop's and the two ways a tick can reach the bus.

use piezolin_rt as rt;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::errors::{self, Cause};

/// `n` deadlines of the daemon's scheduler with their lateness, for the benchmark loops below.
struct BenchTicks {
    sched: rt::Scheduler,
    clock: rt::Monotonic,
    lateness: rt::Histogram,
    served: u64,
    n: u64,
}

impl BenchTicks {
    fn new(rate_hz: f64, n: u64, spin_us: f64) -> PyResult<Self> {
        if !(rate_hz.is_finite() && rate_hz > 0.0) {
            return Err(errors::parameter(
                format!("rate_hz must be > 0, got {rate_hz}"),
                Cause::named("rate_hz").value(rate_hz).expected("> 0"),
            ));
        }
        if !(spin_us.is_finite() && spin_us >= 0.0) {
            return Err(errors::parameter(
                format!("spin_us must be >= 0, got {spin_us}"),
                Cause::named("spin_us").value(spin_us).expected(">= 0"),
            ));
        }
        let period = (1e9 / rate_hz).round() as u64;
        let sched = rt::Scheduler::new(period, (spin_us * 1e3) as u64, rt::monotonic_ns() + period);
        Ok(Self { sched, clock: rt::Monotonic, lateness: rt::Histogram::new(), served: 0, n })
    }

    /// Waits for the next deadline (skipping missed ones, as the daemon does); None once all
    /// `n` are served or missed (`served + missed == n`, however late the last wake-up).
    fn next(&mut self) -> Option<rt::Tick> {
        let tick = self.sched.wait_within(&mut self.clock, self.n)?;
        self.lateness.record(tick.lateness_ns());
        self.served += 1;
        Some(tick)
    }

    /// Lateness `p50_us`, `p99_us`, `p999_us`, `max_us`; `ticks` served, `missed` (skipped).
    fn stats<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        for (key, q) in [("p50_us", 0.5), ("p99_us", 0.99), ("p999_us", 0.999)] {
            d.set_item(key, self.lateness.quantile_ns(q) as f64 * 1e-3)?;
        }
        d.set_item("max_us", self.lateness.max_ns() as f64 * 1e-3)?;
        d.set_item("ticks", self.served)?;
        d.set_item("missed", self.sched.missed())?;
        Ok(d)
    }
}

/// A bare `clock_nanosleep` periodic loop (no work), for comparing the daemon's lateness with
/// the machine's in the same run, on the same scheduler and skip policy: `n` deadlines; returns
/// a dict of lateness `p50_us`, `p99_us`, `p999_us`, `max_us`, and `ticks` served, `missed`
/// (skipped).
#[pyfunction]
#[pyo3(signature = (rate_hz, n, spin_us = 0.0))]
pub fn bare_sleep_loop(py: Python<'_>, rate_hz: f64, n: u64, spin_us: f64) -> PyResult<Bound<'_, PyDict>> {
    let mut t = BenchTicks::new(rate_hz, n, spin_us)?;
    py.detach(|| {
        rt::clock::set_timer_slack_1ns();
        while t.next().is_some() {}
    });
    t.stats(py)
}

/// The two ways the daemon's tick can reach the bus, on the same work, for the design
/// comparison in `bench/daemon_latency.py`: `n` deadlines, and after each wake-up
/// `callback(index)` with the GIL. With `rust_thread = False` this thread waits with the GIL
/// released and then calls (the daemon's design, as `RtLoop.tick`); with `True` a Rust thread
/// owns the deadlines and takes the GIL for each call while this thread waits with the GIL
/// released. An exception from `callback` ends the loop and is raised. Returns the same dict
/// as `bare_sleep_loop`, plus `call_p50_us`, `call_p99_us`, `call_max_us`: deadline to the
/// call's start with the GIL held (what the bus sees).
#[pyfunction]
#[pyo3(signature = (rate_hz, n, callback, spin_us = 0.0, rust_thread = false))]
pub fn callback_loop(
    py: Python<'_>,
    rate_hz: f64,
    n: u64,
    callback: Py<PyAny>,
    spin_us: f64,
    rust_thread: bool,
) -> PyResult<Bound<'_, PyDict>> {
    let mut t = BenchTicks::new(rate_hz, n, spin_us)?;
    let mut call = rt::Histogram::new();
    if rust_thread {
        let worker = std::thread::spawn(move || {
            rt::clock::set_timer_slack_1ns();
            while let Some(tick) = t.next() {
                Python::attach(|py| {
                    call.record(rt::monotonic_ns().saturating_sub(tick.deadline_ns));
                    callback.call1(py, (tick.index,)).map(drop)
                })?;
            }
            Ok::<_, PyErr>((t, call))
        });
        (t, call) = py.detach(|| worker.join()).map_err(|_| PyValueError::new_err("the tick thread panicked"))??;
    } else {
        py.detach(rt::clock::set_timer_slack_1ns);
        while let Some(tick) = py.detach(|| t.next()) {
            call.record(rt::monotonic_ns().saturating_sub(tick.deadline_ns));
            callback.call1(py, (tick.index,))?;
        }
    }
    let d = t.stats(py)?;
    for (key, q) in [("call_p50_us", 0.5), ("call_p99_us", 0.99)] {
        d.set_item(key, call.quantile_ns(q) as f64 * 1e-3)?;
    }
    d.set_item("call_max_us", call.max_ns() as f64 * 1e-3)?;
    Ok(d)
}
