//! Environments by id: `smac:<map>` (and `mamujoco:<Robot>-<conf>` with the `mujoco` feature).

use crate::{EnvError, MultiAgentEnv, Result};

/// Every id this build knows.
pub fn env_ids() -> Vec<String> {
    crate::smac::MAPS
        .iter()
        .map(|m| format!("smac:{}", m.name))
        .collect()
}

/// The environment with id `id`, boxed.
pub fn make_env(id: &str) -> Result<Box<dyn MultiAgentEnv>> {
    if id.starts_with("smac:") {
        return Ok(Box::new(crate::smac::SmacEnv::from_id(id)?));
    }
    Err(EnvError::UnknownEnv {
        id: id.to_owned(),
        known: env_ids().join(", "),
    })
}
