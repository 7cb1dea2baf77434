//! Python bindings of the tensor-free crates: `viper-metrics`, `viper-memory`, `viper-mining`.
//!
//! This crate is the native module `viper_rs._native` of the Python package `viper_rs`
//! (packaging in `python/`, built by maturin: `pip install ./python`). It is the only crate of
//! the workspace that depends on PyO3; the crates it wraps stay plain Rust.
//!
//! The bindings are behind the `python` feature, which maturin enables: a plain
//! `cargo build --workspace` compiles this crate to an empty library and needs no Python.
//! To lint the bindings: `cargo clippy -p viper-py --features python --all-targets`.
//!
//! Rules every binding follows:
//! - inputs are validated before they reach the Rust API, so no Rust panic reaches Python;
//!   bad shapes, dtypes and non-finite values raise `ValueError`, wrong types `TypeError`;
//! - matrices are read in place (zero copy) when they are C-contiguous and aligned, and the
//!   heavy metric computations run with the GIL released, rows in parallel (rayon), exactly
//!   as `viper metrics` does.
#![warn(missing_docs)]

#[cfg(feature = "python")]
mod arrays;
#[cfg(feature = "python")]
mod memory;
#[cfg(feature = "python")]
mod metrics;
#[cfg(feature = "python")]
mod mining;

#[cfg(feature = "python")]
use pyo3::prelude::*;

#[cfg(feature = "python")]
pyo3::create_exception!(
    viper_rs,
    SampleError,
    pyo3::exceptions::PyRuntimeError,
    "No tuples could be drawn from a replay memory: it is empty, or every try drew an anchor \
     without a positive or a negative."
);

/// Native part of the `viper_rs` package (import `viper_rs`, not this module).
#[cfg(feature = "python")]
#[pymodule]
#[pyo3(name = "_native")]
fn native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    metrics::register(m)?;
    memory::register(m)?;
    mining::register(m)?;
    m.add("SampleError", m.py().get_type::<SampleError>())?;
    Ok(())
}
