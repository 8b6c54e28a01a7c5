//! The dataset reader: a dataset directory as NumPy arrays under D4RL's and DSRL's key names.

use std::path::PathBuf;

use madt_data::Dataset;
use madt_data::npz::ArrayData;
use numpy::{PyArray1, PyArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::DatasetError;

/// Opens and validates the dataset in `path` (every shard's checksum, names, dtypes, shapes
/// and values) and returns its arrays, concatenated along time over all episodes, under the
/// keys and dtypes of `madt_data::npz`'s table (`manifest` aside): the arrays are the reader's
/// own, moved into NumPy (the masks and flags converted).
#[pyfunction]
pub fn load_dataset<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyDict>> {
    let dataset = py
        .detach(|| Dataset::open(&path))
        .map_err(|e| DatasetError::new_err(e.to_string()))?;
    let out = PyDict::new(py);
    for a in madt_data::npz::arrays(dataset).1 {
        let array = match a.data {
            ArrayData::F32(v) => PyArray1::from_vec(py, v).reshape(a.shape)?.into_any(),
            ArrayData::U32(v) => PyArray1::from_vec(py, v).reshape(a.shape)?.into_any(),
            ArrayData::I8(v) => PyArray1::from_vec(py, v).reshape(a.shape)?.into_any(),
            ArrayData::I64(v) => PyArray1::from_vec(py, v).reshape(a.shape)?.into_any(),
            ArrayData::Bool(v) => PyArray1::from_vec(py, v).reshape(a.shape)?.into_any(),
        };
        out.set_item(a.name, array)?;
    }
    Ok(out)
}

/// The dataset's `manifest.json` as JSON text, read and checked (schema, dims against the env
/// spec, shard counts; not the shards themselves: `load_dataset` checks those).
#[pyfunction]
pub fn read_manifest(path: PathBuf) -> PyResult<String> {
    let manifest =
        madt_data::read_manifest(&path).map_err(|e| DatasetError::new_err(e.to_string()))?;
    serde_json::to_string(&manifest).map_err(|e| DatasetError::new_err(e.to_string()))
}
