//! The dataset reader: a dataset directory as NumPy arrays under D4RL's and DSRL's key names.

use std::path::PathBuf;

use madt_data::{Dataset, Manifest};
use numpy::{PyArray1, PyArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::DatasetError;

/// Opens and validates the dataset in `path` (every shard's checksum, names, dtypes, shapes
/// and values) and returns its arrays, concatenated along time over all episodes:
///
/// | key | dtype | shape |
/// | --- | --- | --- |
/// | `observations` | float32 | `[T, n_agents, obs_dim]` |
/// | `states` | float32 | `[T, state_dim]` |
/// | `actions` | uint32 / float32 | `[T, n_agents]` / `[T, action_dim]` |
/// | `action_masks` | int8 | `[T, n_agents, n_actions]` (discrete only) |
/// | `rewards` | float32 | `[T]` |
/// | `costs` | float32 | `[T, n_safety]` |
/// | `terminals`, `timeouts` | bool | `[T]` |
/// | `episode_starts` | int64 | `[E + 1]`: episode `e` is steps `starts[e]..starts[e+1]` |
/// | `won` | bool | `[E]` |
///
/// The arrays are the reader's own, moved into NumPy without a copy.
#[pyfunction]
pub fn load_dataset<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyDict>> {
    let dataset = py
        .detach(|| Dataset::open(&path))
        .map_err(|e| DatasetError::new_err(e.to_string()))?;
    let (manifest, columns, episodes) = dataset.into_parts();
    let dims = manifest.dims;
    let t = columns.reward.len();
    let (n, s) = (dims.n_agents, dims.n_safety);
    let out = PyDict::new(py);
    out.set_item(
        "observations",
        PyArray1::from_vec(py, columns.obs).reshape([t, n, dims.obs_dim])?,
    )?;
    out.set_item(
        "states",
        PyArray1::from_vec(py, columns.state).reshape([t, dims.state_dim])?,
    )?;
    if dims.discrete {
        out.set_item(
            "actions",
            PyArray1::from_vec(py, columns.actions_u32).reshape([t, n])?,
        )?;
        let masks = columns.avail.into_iter().map(|a| a as i8).collect();
        out.set_item(
            "action_masks",
            PyArray1::<i8>::from_vec(py, masks).reshape([t, n, dims.action_dim])?,
        )?;
    } else {
        out.set_item(
            "actions",
            PyArray1::from_vec(py, columns.actions_f32).reshape([t, dims.action_dim])?,
        )?;
    }
    out.set_item("rewards", PyArray1::from_vec(py, columns.reward))?;
    out.set_item(
        "costs",
        PyArray1::from_vec(py, columns.violations).reshape([t, s])?,
    )?;
    let flags = |v: Vec<u8>| v.into_iter().map(|x| x != 0).collect::<Vec<bool>>();
    out.set_item(
        "terminals",
        PyArray1::from_vec(py, flags(columns.terminated)),
    )?;
    out.set_item("timeouts", PyArray1::from_vec(py, flags(columns.truncated)))?;
    let mut starts: Vec<i64> = episodes.iter().map(|e| e.start as i64).collect();
    starts.push(t as i64);
    out.set_item("episode_starts", PyArray1::from_vec(py, starts))?;
    let won = episodes.iter().map(|e| e.won).collect::<Vec<bool>>();
    out.set_item("won", PyArray1::from_vec(py, won))?;
    Ok(out)
}

/// The dataset's `manifest.json` as JSON text, read and checked against the schema (not
/// the shards: `load_dataset` checks those).
#[pyfunction]
pub fn read_manifest(path: PathBuf) -> PyResult<String> {
    let file = path.join(madt_data::format::MANIFEST);
    let text = std::fs::read(&file)
        .map_err(|e| DatasetError::new_err(format!("{}: {e}", file.display())))?;
    let manifest: Manifest = serde_json::from_slice(&text)
        .map_err(|e| DatasetError::new_err(format!("{}: manifest: {e}", file.display())))?;
    serde_json::to_string(&manifest)
        .map_err(|e| DatasetError::new_err(format!("{}: {e}", file.display())))
}
