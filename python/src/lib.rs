//! `so2_madt._core`: the Rust side of the Python package.
//!
//! Thin bindings over `madt-envs`, `madt-data` and the `so2-madt` library: `Env` (one
//! environment of any id the registry knows), `VecEnv` (a batch stepped on Rust threads, the
//! GIL released), the dataset reader and `Policy` (a saved Decision Transformer acting). The Python modules around it (`so2_madt.smac`, `so2_madt.datasets`) give
//! the interfaces Python users know: SMAC v1's method set, PettingZoo's `ParallelEnv`, D4RL's
//! key names.

use std::sync::{Mutex, MutexGuard};

use pyo3::create_exception;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::sync::MutexExt;

mod dataset;
mod env;
mod policy;
mod spec;
mod vec_env;

create_exception!(
    so2_madt,
    EnvError,
    PyValueError,
    "An environment refused a call: an unknown id, a bad action, a step before reset."
);
create_exception!(
    so2_madt,
    DatasetError,
    PyValueError,
    "A dataset file is missing, unreadable or fails validation; the message names the file."
);
create_exception!(
    so2_madt,
    CheckpointError,
    PyValueError,
    "A checkpoint is missing, altered, or does not fit the environment; or a policy was fed \
     what it cannot act on."
);

/// Locks `m` without deadlocking with the interpreter: a thread that has to wait releases the
/// GIL meanwhile, since the holder may be stepping with the GIL released or calling into
/// Python (NumPy's conversions). A lock poisoned by a panic is an error from then on: the
/// object's state (episodes half stepped, a policy's budgets to go) cannot be trusted.
fn lock<'a, T>(py: Python<'_>, m: &'a Mutex<T>) -> PyResult<MutexGuard<'a, T>> {
    m.lock_py_attached(py).map_err(|_| {
        pyo3::exceptions::PyRuntimeError::new_err(
            "an earlier call on this object panicked and left it in an unknown state: make a new one",
        )
    })
}

fn env_error(e: madt_envs::EnvError) -> PyErr {
    EnvError::new_err(e.to_string())
}

/// The seed of item `index` of `stream` under a base `seed`: episode `k` of environment `i`
/// of a batch seeded `seed` is reset with `derive_seed(seed, i, k)`, in Rust and here.
#[pyfunction]
fn derive_seed(seed: u64, stream: u64, index: u64) -> u64 {
    madt_envs::seed::derive_seed(seed, stream, index)
}

/// Every environment id this build knows (`smac:<map>`, and `mamujoco:<Robot>-<conf>` in a
/// build with the `mujoco` feature).
#[pyfunction]
fn env_ids() -> Vec<String> {
    madt_envs::env_ids()
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add("EnvError", m.py().get_type::<EnvError>())?;
    m.add("DatasetError", m.py().get_type::<DatasetError>())?;
    m.add("CheckpointError", m.py().get_type::<CheckpointError>())?;
    m.add_function(wrap_pyfunction!(derive_seed, m)?)?;
    m.add_function(wrap_pyfunction!(env_ids, m)?)?;
    m.add_class::<env::Env>()?;
    m.add_class::<vec_env::VecEnv>()?;
    m.add_class::<policy::Policy>()?;
    m.add_function(wrap_pyfunction!(dataset::load_dataset, m)?)?;
    m.add_function(wrap_pyfunction!(dataset::read_manifest, m)?)?;
    Ok(())
}
