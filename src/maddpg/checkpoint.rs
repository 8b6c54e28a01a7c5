//! A MADDPG checkpoint directory: every actor's and the critic's weights and their targets,
//! the optimisers' moments, the replay buffer and the trainer's state (its config, env
//! steps, the sampling stream, the environments' running episodes), everything a run needs
//! to go on with `--resume` as if never stopped. This module owns every file name in it.

use std::path::Path;

use anyhow::Context;
use madt_envs::{EnvSpec, VecEnvState};
use serde::{Deserialize, Serialize};

use super::MaddpgConfig;
use super::replay::{ReplayBuffer, TransitionDims};
use super::update::Learner;
use crate::evaluate::EpisodeTally;
use crate::run_dir::RngState;

/// The trainer state.
const TRAINER_STATE: &str = "maddpg.json";
/// The optimisers' moments: `actor-{j}.m`, `actor-{j}.v`, `critic.m`, `critic.v`.
const OPTIMIZERS: &str = "optimizers.safetensors";
/// The replay buffer's transitions ([`ReplayBuffer::save`]).
const REPLAY: &str = "replay.safetensors";

/// Actor `j`'s weights and its target's.
fn actor_files(j: usize) -> (String, String) {
    (
        format!("actor-{j}.safetensors"),
        format!("target-actor-{j}.safetensors"),
    )
}

/// `maddpg.json`.
#[derive(Debug, Serialize, Deserialize)]
struct TrainerState {
    config: MaddpgConfig,
    env_steps: u64,
    /// Steps of each actor's optimiser, then the critic's.
    #[serde(default)]
    optimizer_steps: Vec<u64>,
    /// Absent from checkpoints written before `--resume` existed.
    #[serde(default)]
    run: Option<RunState>,
}

/// What the training loop carries from one step to the next besides the networks.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(super) struct RunState {
    /// Critic steps taken (the actors step every `policy_frequency`-th).
    pub gradient_steps: u64,
    /// When the next train line is due, and the episodes it will count so far.
    pub next_log: u64,
    pub tally: EpisodeTally,
    /// The exploration and sampling stream, where it stands.
    pub rng: RngState,
    /// The environments' running episodes.
    pub envs: VecEnvState,
    /// The replay buffer's next slot.
    pub replay_next: usize,
}

/// The learner's optimisers under their names in [`OPTIMIZERS`], the actors' first.
fn optimizers(learner: &Learner) -> Vec<(String, &madt_model::FlatAdamW)> {
    let actors = learner.actor_opts.iter().enumerate();
    actors
        .map(|(j, o)| (format!("actor-{j}"), o))
        .chain([("critic".to_owned(), &learner.critic_opt)])
        .collect()
}

/// Replaces `dir` with the learner's networks, optimisers, the replay buffer and the run's
/// state after `env_steps` steps, atomically.
pub(super) fn save(
    learner: &Learner,
    buffer: &ReplayBuffer,
    dir: &Path,
    spec: &EnvSpec,
    config: &MaddpgConfig,
    env_steps: u64,
    run: RunState,
) -> anyhow::Result<()> {
    crate::run_dir::replace_dir(dir, Some(spec), |tmp| {
        for (j, (actor, target)) in learner
            .actors
            .iter()
            .zip(&learner.target_actors)
            .enumerate()
        {
            let (own, targets) = actor_files(j);
            actor.net.save(&[], &tmp.join(own))?;
            target.net.save(&[], &tmp.join(targets))?;
        }
        learner.critic.save(&[], &tmp.join("critic.safetensors"))?;
        learner
            .target_critic
            .save(&[], &tmp.join("target-critic.safetensors"))?;
        crate::run_dir::save_moments(&tmp.join(OPTIMIZERS), &optimizers(learner))?;
        buffer.save(&tmp.join(REPLAY))?;
        let state = TrainerState {
            config: config.clone(),
            env_steps,
            optimizer_steps: optimizers(learner).iter().map(|(_, o)| o.steps()).collect(),
            run: Some(run),
        };
        crate::run_dir::write_json(&tmp.join(TRAINER_STATE), &state)
    })
}

/// Loads a checkpoint [`save`] wrote into `learner` (built for `config` and environments of
/// `spec`); returns the replay buffer, the env steps and the run state to go on from. The
/// checkpoint's config must be `config` but for `total_env_steps` (which may be raised to
/// extend a run).
pub(super) fn resume(
    learner: &mut Learner,
    dims: TransitionDims,
    dir: &Path,
    spec: &EnvSpec,
    config: &MaddpgConfig,
) -> anyhow::Result<(ReplayBuffer, u64, RunState)> {
    crate::run_dir::verify(dir)?;
    crate::run_dir::check_env(dir, spec)?;
    let state: TrainerState = crate::run_dir::read_trainer_state(
        dir,
        TRAINER_STATE,
        "MADDPG",
        "train --algo maddpg --resume",
    )?;
    let same = MaddpgConfig {
        total_env_steps: config.total_env_steps,
        ..state.config.clone()
    };
    crate::run_dir::ensure_same_config(dir, &same, config, "total_env_steps")?;
    let run = state.run.with_context(|| {
        format!(
            "{}: written before MADDPG checkpoints carried the replay buffer and the \
             optimisers: its networks can be read, the run not resumed",
            dir.display()
        )
    })?;
    let load = |net: &mut crate::mappo::Trunk, file: &str| {
        let path = dir.join(file);
        net.load(&mut [], &path)
            .with_context(|| format!("{}", path.display()))
    };
    for j in 0..learner.actors.len() {
        let (own, targets) = actor_files(j);
        load(&mut learner.actors[j].net, &own)?;
        load(&mut learner.target_actors[j].net, &targets)?;
    }
    load(&mut learner.critic, "critic.safetensors")?;
    load(&mut learner.target_critic, "target-critic.safetensors")?;
    let names: Vec<String> = optimizers(learner).into_iter().map(|(n, _)| n).collect();
    anyhow::ensure!(
        state.optimizer_steps.len() == names.len(),
        "{}: {} optimisers' steps, the learner has {}",
        dir.join(TRAINER_STATE).display(),
        state.optimizer_steps.len(),
        names.len()
    );
    let opts = learner
        .actor_opts
        .iter_mut()
        .chain(std::iter::once(&mut learner.critic_opt));
    crate::run_dir::load_moments(
        &dir.join(OPTIMIZERS),
        names.into_iter().zip(opts),
        &state.optimizer_steps,
    )?;
    learner.steps = run.gradient_steps;
    let buffer = ReplayBuffer::load(dims, config.buffer_size, &dir.join(REPLAY), run.replay_next)?;
    Ok((buffer, state.env_steps, run))
}
