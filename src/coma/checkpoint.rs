//! A COMA checkpoint directory: the agents' policy network, the critic and its target, both
//! optimisers' moments, the episodes of the batch being gathered and the trainer's state (its
//! config, env steps, the sampling stream, the environments' running episodes and the
//! agents' recurrent states in them), everything a run needs to go on with `--resume` as if
//! never stopped. This module owns every file name in it.

use std::path::Path;

use madt_envs::{EnvSpec, VecEnvState};
use serde::{Deserialize, Serialize};

use super::ComaConfig;
use super::update::Learner;
use crate::evaluate::EpisodeTally;
use crate::qmix::checkpoint::{check_running, load_net, save_net};
use crate::qmix::replay::{Episode, EpisodeBuffer, EpisodeDims};
use crate::run_dir::RngState;

/// The trainer state.
pub(crate) const TRAINER_STATE: &str = "coma.json";
/// The optimisers' moments, `agent.m`, `agent.v`, `critic.m`, `critic.v`.
const OPTIMIZER: &str = "optimizer.safetensors";
/// The episodes ended since the last update ([`EpisodeBuffer::save`]).
const BATCH: &str = "batch.safetensors";
const AGENT: &str = "agent.safetensors";
const CRITIC: &str = "critic.safetensors";
const TARGET_CRITIC: &str = "target-critic.safetensors";

/// `coma.json`.
#[derive(Debug, Serialize, Deserialize)]
struct TrainerState {
    config: ComaConfig,
    env_steps: u64,
    /// The agents' and the critic's optimiser steps.
    optimizer_steps: [u64; 2],
    critic_steps: u64,
    critic_steps_at_target: u64,
    run: RunState,
}

/// What the training loop carries from one step to the next besides the networks.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(super) struct RunState {
    pub updates: u64,
    /// Episodes ended, and how many had at the last update.
    pub episodes: u64,
    pub episodes_at_update: u64,
    /// When the next train line is due, and the episodes it will count so far.
    pub next_log: u64,
    pub tally: EpisodeTally,
    /// The action and bootstrap stream, where it stands.
    pub rng: RngState,
    /// The environments' running episodes, as the VecEnv and as the batch will keep them.
    pub envs: VecEnvState,
    pub running: Vec<Episode>,
    /// The agents' recurrent states in them, `[E, N, H]`.
    pub hidden: Vec<f32>,
    /// The batch ring's next slot.
    pub batch_next: usize,
    /// The last update's policy entropy, which the train lines report until the next one.
    pub last_entropy: f64,
}

fn trainer_state(dir: &Path) -> anyhow::Result<TrainerState> {
    let resume = "train --algo coma --resume";
    crate::run_dir::read_trainer_state(dir, TRAINER_STATE, "COMA", resume)
}

/// The config of the COMA checkpoint in `dir`.
pub(super) fn trained_config(dir: &Path) -> anyhow::Result<ComaConfig> {
    Ok(trainer_state(dir)?.config)
}

/// The file of the agents' policy network in the checkpoint `dir`.
pub(super) fn agent_file(dir: &Path) -> std::path::PathBuf {
    dir.join(AGENT)
}

/// Replaces `dir` with the learner's networks, optimisers, the gathered episodes and the
/// run's state after `env_steps` steps, atomically.
pub(super) fn save(
    learner: &Learner,
    gathered: &EpisodeBuffer,
    dir: &Path,
    spec: &EnvSpec,
    config: &ComaConfig,
    env_steps: u64,
    run: RunState,
) -> anyhow::Result<()> {
    crate::run_dir::replace_dir(dir, Some(spec), |tmp| {
        save_net(&learner.agent, &tmp.join(AGENT))?;
        super::critic::save(&learner.critic, &tmp.join(CRITIC))?;
        super::critic::save(&learner.target_critic, &tmp.join(TARGET_CRITIC))?;
        let opts = [
            ("agent".to_owned(), &learner.agent_opt),
            ("critic".to_owned(), &learner.critic_opt),
        ];
        crate::run_dir::save_moments(&tmp.join(OPTIMIZER), &opts)?;
        gathered.save(&tmp.join(BATCH))?;
        let state = TrainerState {
            config: config.clone(),
            env_steps,
            optimizer_steps: [learner.agent_opt.steps(), learner.critic_opt.steps()],
            critic_steps: learner.critic_steps,
            critic_steps_at_target: learner.critic_steps_at_target,
            run,
        };
        crate::run_dir::write_json(&tmp.join(TRAINER_STATE), &state)
    })
}

/// Loads a checkpoint [`save`] wrote into `learner` (built for `config` and environments of
/// `spec`); returns the gathered episodes, the env steps and the run state to go on from.
/// The checkpoint's config must be `config` but for `total_env_steps` (which may be raised
/// to extend a run).
pub(super) fn resume(
    learner: &mut Learner,
    dims: EpisodeDims,
    dir: &Path,
    spec: &EnvSpec,
    config: &ComaConfig,
) -> anyhow::Result<(EpisodeBuffer, u64, RunState)> {
    crate::run_dir::verify(dir)?;
    crate::run_dir::check_env(dir, spec)?;
    let state = trainer_state(dir)?;
    let same = ComaConfig {
        total_env_steps: config.total_env_steps,
        ..state.config.clone()
    };
    crate::run_dir::ensure_same_config(dir, &same, config, "total_env_steps")?;
    let run = state.run;
    let width = config.envs * dims.agents * learner.agent.hidden();
    let running = (&run.running[..], &run.hidden[..]);
    check_running(&dir.join(TRAINER_STATE), running, config.envs, width, &dims)?;
    load_net(&mut learner.agent, &dir.join(AGENT))?;
    super::critic::load(&mut learner.critic, &dir.join(CRITIC))?;
    super::critic::load(&mut learner.target_critic, &dir.join(TARGET_CRITIC))?;
    crate::run_dir::load_moments(
        &dir.join(OPTIMIZER),
        [
            ("agent".to_owned(), &mut learner.agent_opt),
            ("critic".to_owned(), &mut learner.critic_opt),
        ],
        &state.optimizer_steps,
    )?;
    (learner.critic_steps, learner.critic_steps_at_target) =
        (state.critic_steps, state.critic_steps_at_target);
    let gathered = EpisodeBuffer::load(dims, config.batch_size, &dir.join(BATCH), run.batch_next)?;
    Ok((gathered, state.env_steps, run))
}
