//! Python bindings of `piezolin-core`, `piezolin-sim` and `piezolin-rt`: the module
//! `piezolin._native`.
//!
//! Thin by design: argument conversion, error mapping and GIL release around batch work.
//! Every computation lives in the Rust crates. One file per concern: `errors` (exceptions),
//! `arrays` (array arguments), `model` (BoucWen, Compensator, metrics), `plant`, `rt` (the
//! real-time loop and its values), `identify`, and `bench` (the benchmark harnesses, in the
//! submodule `piezolin._native._bench`).

// Doc comments here become Python docstrings (no Markdown), and pyo3 hands arguments by value.
#![allow(clippy::doc_markdown, clippy::needless_pass_by_value)]

mod arrays;
mod bench;
mod errors;
mod families;
mod full_model;
mod identify;
mod model;
mod plant;
mod rt;

#[pyo3::pymodule]
mod _native {
    use pyo3::pymodule;

    #[pymodule_export]
    use super::errors::{IdentificationError, InputError, ParameterError};
    #[pymodule_export]
    use super::families::{PyGeneralizedBoucWen, PyPrandtlIshlinskii};
    #[pymodule_export]
    use super::full_model::{identify_model_raw, PyModel};
    #[pymodule_export]
    use super::identify::{identify_defaults, identify_raw, PyFitResult};
    #[pymodule_export]
    use super::model::{
        gain, hysteresis_percent, phase_lag_deg, rms_error, tracking_error, PyBoucWen, PyCompensator, PyLoopWidth,
    };
    #[pymodule_export]
    use super::plant::PyPlant;
    #[pymodule_export]
    use super::rt::{
        pin_cpu, record_layout, request_realtime, PyFinished, PyLiveHandle, PyLoopConfig, PyMode, PyPhase, PyReading,
        PyRtLoop, PyStats, PyTick,
    };

    /// Benchmark harnesses over the daemon's scheduler (bench/daemon_latency.py); not part of
    /// the production API.
    #[pymodule]
    mod _bench {
        #[pymodule_export]
        use crate::bench::{bare_sleep_loop, callback_loop};

        #[pymodule_init]
        fn init(m: &pyo3::Bound<'_, pyo3::types::PyModule>) -> pyo3::PyResult<()> {
            use pyo3::types::PyAnyMethods;
            // `import piezolin._native._bench` finds it only in sys.modules.
            let py = m.py();
            py.import("sys")?.getattr("modules")?.set_item("piezolin._native._bench", m)?;
            m.setattr("__name__", "piezolin._native._bench")?;
            Ok(())
        }
    }

    #[pymodule_init]
    fn init(m: &pyo3::Bound<'_, pyo3::types::PyModule>) -> pyo3::PyResult<()> {
        use pyo3::types::PyModuleMethods;
        crate::errors::add_class_attributes(m)?;
        m.add("MAX_RATE_HZ", crate::rt::MAX_RATE_HZ)?;
        m.add("SLICE_S", crate::rt::SLICE_S)?;
        m.add("MAX_AXES", piezolin_rt::MAX_AXES)?;
        m.add("DAC_DEFAULTS", crate::rt::dac_defaults(m.py())?)?;
        m.add("__version__", env!("CARGO_PKG_VERSION"))
    }
}
