//! Environments by id: `smac:<map>` (and `mamujoco:<Robot>-<conf>` with the `mujoco` feature),
//! each also with global observations as `<id>:global` ([`GlobalObservation`]).

use crate::{EnvError, GLOBAL_SUFFIX, GlobalObservation, MultiAgentEnv, Result, VecEnv};

/// Every id this build knows.
pub fn env_ids() -> Vec<String> {
    let smac = crate::smac::MAPS.iter().map(|m| format!("smac:{}", m.name));
    let mamujoco = crate::mamujoco::TASKS
        .iter()
        .filter(|_| cfg!(feature = "mujoco"))
        .map(crate::mamujoco::Task::id);
    smac.chain(mamujoco).collect()
}

/// The environment with id `id`, boxed; `<id>:global` is `<id>` with global observations.
pub fn make_env(id: &str) -> Result<Box<dyn MultiAgentEnv>> {
    if let Some(base) = id.strip_suffix(GLOBAL_SUFFIX) {
        return Ok(Box::new(GlobalObservation::new(make_env(base)?)));
    }
    if id.starts_with("smac:") {
        return Ok(Box::new(crate::smac::SmacEnv::from_id(id)?));
    }
    if id.starts_with(crate::mamujoco::PREFIX) {
        #[cfg(feature = "mujoco")]
        return Ok(Box::new(crate::mamujoco::MaMujocoEnv::from_id(id)?));
        #[cfg(not(feature = "mujoco"))]
        {
            crate::mamujoco::Task::from_id(id)?;
            return Err(EnvError::MujocoUnavailable(format!(
                "{id} needs the `mujoco` cargo feature (and scripts/setup-mujoco.sh)"
            )));
        }
    }
    Err(EnvError::UnknownEnv {
        id: id.to_owned(),
        known: env_ids().join(", "),
    })
}

/// `envs` environments with id `id` on a [`VecEnv`] seeded with `seed` ([`VecEnv::on_cores`]).
pub fn make_vec_env(id: &str, envs: usize, seed: u64) -> Result<VecEnv<Box<dyn MultiAgentEnv>>> {
    let boxed = (0..envs)
        .map(|_| make_env(id))
        .collect::<Result<Vec<_>>>()?;
    VecEnv::on_cores(boxed, seed)
}
