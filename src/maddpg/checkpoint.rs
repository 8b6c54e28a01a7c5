//! A MADDPG checkpoint directory: every actor's and the critic's weights and their targets,
//! and the trainer state (its config and env steps). This module owns every file name in it.
//! Nothing in the project loads it yet (the weights are safetensors for inspection); `--resume`
//! would need the replay buffer and the optimisers too, which it does not keep yet.

use std::path::Path;

use madt_envs::EnvSpec;
use serde::{Deserialize, Serialize};

use super::MaddpgConfig;
use super::update::Learner;

/// The trainer state.
const TRAINER_STATE: &str = "maddpg.json";

/// `maddpg.json`.
#[derive(Debug, Serialize, Deserialize)]
struct TrainerState {
    config: MaddpgConfig,
    env_steps: u64,
}

/// Replaces `dir` with the learner's networks after `env_steps` steps, atomically.
pub(super) fn save(
    learner: &Learner,
    dir: &Path,
    spec: &EnvSpec,
    config: &MaddpgConfig,
    env_steps: u64,
) -> anyhow::Result<()> {
    crate::run_dir::replace_dir(dir, Some(spec), |tmp| {
        for (j, (actor, target)) in learner
            .actors
            .iter()
            .zip(&learner.target_actors)
            .enumerate()
        {
            actor
                .net
                .save(&[], &tmp.join(format!("actor-{j}.safetensors")))?;
            target
                .net
                .save(&[], &tmp.join(format!("target-actor-{j}.safetensors")))?;
        }
        learner.critic.save(&[], &tmp.join("critic.safetensors"))?;
        learner
            .target_critic
            .save(&[], &tmp.join("target-critic.safetensors"))?;
        let state = TrainerState {
            config: config.clone(),
            env_steps,
        };
        crate::run_dir::write_json(&tmp.join(TRAINER_STATE), &state)
    })
}
