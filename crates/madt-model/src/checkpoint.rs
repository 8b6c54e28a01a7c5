//! Checkpoints: `model.safetensors` (the weights, under their `VarBuilder` paths) and
//! `config.json` (architecture and task), each written atomically and validated on load.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use serde::{Deserialize, Serialize};

use crate::{DecisionTransformer, DtConfig, DtTask, ModelError, Result, decision_transformer};

/// Name of the weights file in a checkpoint directory.
pub const WEIGHTS: &str = "model.safetensors";
/// Name of the config file in a checkpoint directory.
pub const CONFIG: &str = "config.json";

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Saved {
    config: DtConfig,
    task: DtTask,
}

fn err(path: &Path, what: impl Into<String>) -> ModelError {
    ModelError::Checkpoint {
        path: path.to_path_buf(),
        what: what.into(),
    }
}

fn write_atomically(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp: PathBuf = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).map_err(|e| err(&tmp, e.to_string()))?;
    std::fs::rename(&tmp, path).map_err(|e| err(path, e.to_string()))
}

/// Saves `model`'s weights (held in `varmap`) and config into `dir` (created if needed).
pub fn save_checkpoint(
    dir: impl AsRef<Path>,
    model: &DecisionTransformer,
    varmap: &VarMap,
) -> Result<()> {
    let dir = dir.as_ref();
    std::fs::create_dir_all(dir).map_err(|e| err(dir, e.to_string()))?;
    let tensors: Vec<(String, candle_core::Tensor)> = {
        let data = varmap
            .data()
            .lock()
            .map_err(|_| err(dir, "the variable map is poisoned"))?;
        let mut v: Vec<_> = data
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
            .collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    };
    let weights = dir.join(WEIGHTS);
    let tmp = weights.with_extension("tmp");
    candle_core::safetensors::save(&tensors.into_iter().collect(), &tmp)
        .map_err(|e| err(&tmp, e.to_string()))?;
    std::fs::rename(&tmp, &weights).map_err(|e| err(&weights, e.to_string()))?;
    let saved = Saved {
        config: model.config().clone(),
        task: *model.task(),
    };
    let json = serde_json::to_vec_pretty(&saved).map_err(|e| err(dir, e.to_string()))?;
    write_atomically(&dir.join(CONFIG), &json)
}

/// Loads a checkpoint: the config is validated, the model is built from it, and every tensor
/// of the file must match one of the model's by name and shape, with none missing.
/// With `expect`, the checkpoint must have been saved for exactly that task.
pub fn load_checkpoint(
    dir: impl AsRef<Path>,
    expect: Option<&DtTask>,
    device: &Device,
) -> Result<(DecisionTransformer, VarMap)> {
    let dir = dir.as_ref();
    let config_path = dir.join(CONFIG);
    let text = std::fs::read(&config_path).map_err(|e| err(&config_path, e.to_string()))?;
    let saved: Saved =
        serde_json::from_slice(&text).map_err(|e| err(&config_path, e.to_string()))?;
    if let Some(task) = expect
        && task != &saved.task
    {
        return Err(err(
            &config_path,
            format!("saved for {:?}, but the task is {task:?}", saved.task),
        ));
    }
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, device);
    let model = decision_transformer(&saved.config, &saved.task, vb)?;
    let weights = dir.join(WEIGHTS);
    let tensors = candle_core::safetensors::load(&weights, device)
        .map_err(|e| err(&weights, e.to_string()))?;
    let data = varmap
        .data()
        .lock()
        .map_err(|_| err(dir, "the variable map is poisoned"))?;
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for name in names {
        let var = &data[name];
        let t = tensors
            .get(name)
            .ok_or_else(|| err(&weights, format!("tensor `{name}` is missing")))?;
        if t.dims() != var.dims() || t.dtype() != DType::F32 {
            return Err(err(
                &weights,
                format!(
                    "tensor `{name}` is {:?} {:?}, the model needs F32 {:?}",
                    t.dtype(),
                    t.dims(),
                    var.dims()
                ),
            ));
        }
        var.set(t)?;
    }
    if let Some(extra) = tensors.keys().find(|k| !data.contains_key(*k)) {
        return Err(err(
            &weights,
            format!("tensor `{extra}` is not part of this model"),
        ));
    }
    drop(data);
    Ok((model, varmap))
}
