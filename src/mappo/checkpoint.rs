//! A MAPPO checkpoint directory: the actor's and the critics' weights and the trainer's state.
//! This module owns every file name in it.

use std::path::Path;

use anyhow::{Context, bail};
use madt_envs::EnvSpec;
use serde::Deserialize;

use super::{CategoricalActor, Learner, MappoConfig, categorical_actor};

/// The actor's weights.
const ACTOR_WEIGHTS: &str = "actor.safetensors";
/// The trainer's state (its config, env steps, value norms).
const TRAINER_STATE: &str = "mappo.json";

/// Critic `c`'s weights (`0`: the reward's, then one per constrained kind).
fn critic_weights(c: usize) -> String {
    format!("critic-{c}.safetensors")
}

/// Replaces `dir` with the learner's networks after `env_steps` steps, atomically.
pub(super) fn save(
    learner: &Learner,
    dir: &Path,
    config: &MappoConfig,
    env_steps: u64,
) -> anyhow::Result<()> {
    crate::run_dir::replace_dir(dir, |tmp| {
        learner.policy.save(&tmp.join(ACTOR_WEIGHTS))?;
        for (c, critic) in learner.critics.iter().enumerate() {
            critic.save(&tmp.join(critic_weights(c)))?;
        }
        let state = serde_json::json!({
            "config": config,
            "env_steps": env_steps,
            "value_norms": learner.norms,
        });
        crate::run_dir::write_json(&tmp.join(TRAINER_STATE), &state)
    })
}

/// The actor of a `train-mappo` checkpoint directory (`runs/mappo-3m/checkpoint`), sized by the
/// config its trainer state records, for environments of `spec` (which must be the
/// environment it was trained on).
pub fn load_actor(dir: &Path, spec: &EnvSpec) -> anyhow::Result<CategoricalActor> {
    #[derive(Deserialize)]
    struct State {
        config: MappoConfig,
    }
    let state_path = dir.join(TRAINER_STATE);
    if state_path.is_file() {
        crate::run_dir::verify(dir)?;
    }
    let text = std::fs::read(&state_path).with_context(|| {
        format!(
            "{}: not a train-mappo checkpoint directory",
            state_path.display()
        )
    })?;
    let state: State = serde_json::from_slice(&text)
        .with_context(|| format!("{}: not a train-mappo state", state_path.display()))?;
    if state.config.env != spec.id {
        bail!(
            "the MAPPO checkpoint in {} was trained on {}, not {}",
            dir.display(),
            state.config.env,
            spec.id
        );
    }
    if state.config.recurrent.is_some() {
        bail!(
            "the MAPPO checkpoint in {} is recurrent (rMAPPO): its actor keeps a state per \
             episode, which acting one step at a time through the Actor seam has not",
            dir.display()
        );
    }
    let n_actions = spec
        .n_actions()
        .context("the MAPPO actor has discrete actions")?;
    let mut actor = categorical_actor(
        spec.n_agents(),
        spec.obs_dim(),
        n_actions,
        state.config.hidden,
        false,
        0,
    )?;
    let weights = dir.join(ACTOR_WEIGHTS);
    actor
        .load(&weights)
        .with_context(|| format!("{}: the actor's weights", weights.display()))?;
    Ok(actor)
}
