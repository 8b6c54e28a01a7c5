//! A MAPPO checkpoint directory: the actor's and the critics' weights, their optimisers'
//! moments and the trainer's state, everything a run needs to go on as if never stopped
//! (the environments as their running episodes' actions, replayed on resume). This module
//! owns every file name in it.

use std::path::Path;

use anyhow::{Context, bail};
use madt_envs::{EnvSpec, VecEnvState};
use madt_model::FlatAdamW;
use madt_ppo::{EntropyCoefficient, RewardScale, ValueNorm};
use madt_safety::LagrangeMultiplier;
use serde::{Deserialize, Serialize};

use super::actors::Actors;
use super::rollout::{InputNorm, MemoryState};
use super::{CategoricalActor, Learner, MappoConfig, TrainedPolicy, categorical_actor};

/// The shared actor's weights (actor `a`'s: [`actor_weights`]).
const ACTOR_WEIGHTS: &str = "actor.safetensors";
/// The trainer's state (its config, env steps, value norms, and what resuming needs).
const TRAINER_STATE: &str = "mappo.json";
/// The optimisers' moments: `actor.m`, `actor.v` (`actor-{j}.m`, `actor-{j}.v` for actors of
/// their own), `critic-{c}.m`, `critic-{c}.v`.
const OPTIMIZERS: &str = "optimizers.safetensors";

/// Actor `a`'s name: `actor` when shared, else `actor-{a}` (agent `a`'s own).
fn actor_name(actors: &Actors, a: usize) -> String {
    if actors.is_shared() {
        "actor".into()
    } else {
        format!("actor-{a}")
    }
}

/// Actor `a`'s weights: [`ACTOR_WEIGHTS`] when shared, else `actor-{a}.safetensors`.
fn actor_weights(actors: &Actors, a: usize) -> String {
    if actors.is_shared() {
        ACTOR_WEIGHTS.into()
    } else {
        format!("{}.safetensors", actor_name(actors, a))
    }
}

/// Writes every actor's weights into `dir`.
fn save_actors(actors: &Actors, dir: &Path) -> anyhow::Result<()> {
    for (a, actor) in actors.policies().iter().enumerate() {
        actor.save(&dir.join(actor_weights(actors, a)))?;
    }
    Ok(())
}

/// Reads every actor's weights from `dir`.
fn load_actors(actors: &mut Actors, dir: &Path) -> anyhow::Result<()> {
    for a in 0..actors.policies().len() {
        let weights = dir.join(actor_weights(actors, a));
        actors.policies_mut()[a].load(&weights)?;
    }
    Ok(())
}

/// Critic `c`'s weights (`0`: the reward's, then one per constrained kind).
fn critic_weights(c: usize) -> String {
    format!("critic-{c}.safetensors")
}

/// `mappo.json`.
#[derive(Debug, Serialize, Deserialize)]
struct TrainerState {
    config: MappoConfig,
    env_steps: u64,
    value_norms: Vec<ValueNorm>,
    /// The rewards' running scale (`ppo.reward_scaling`).
    #[serde(default)]
    reward_scale: Option<RewardScale>,
    /// The networks' input statistics (`ppo.normalise_observations`): the actor acts on
    /// observations normalised by them.
    #[serde(default)]
    input_norm: Option<InputNorm>,
    /// Steps of each actor's optimiser, then each critic's (in [`optimizers`]' order).
    #[serde(default)]
    optimizer_steps: Vec<u64>,
    /// Absent from checkpoints written before `--resume` existed.
    #[serde(default)]
    run: Option<RunState>,
}

/// What the training loop carries from one iteration to the next besides the networks.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(super) struct RunState {
    /// Rollouts done.
    pub iterations: u64,
    /// The entropy bonus's coefficient.
    pub entropy_coef: EntropyCoefficient,
    /// One per constrained kind.
    pub multipliers: Vec<LagrangeMultiplier>,
    /// The sampling and shuffling stream, where it stands.
    pub rng: crate::run_dir::RngState,
    /// The environments' running episodes.
    pub envs: VecEnvState,
    /// The recurrent networks' states (rMAPPO).
    pub memory: Option<MemoryState>,
}

/// Replaces `dir` with the learner's networks, optimisers and the run's state after
/// `env_steps` steps, atomically; `reward_scale` is the whole batch's (the learner's holds
/// this process's share of it).
pub(super) fn save(
    learner: &Learner,
    dir: &Path,
    spec: &EnvSpec,
    config: &MappoConfig,
    env_steps: u64,
    run: RunState,
    reward_scale: Option<&RewardScale>,
) -> anyhow::Result<()> {
    crate::run_dir::replace_dir(dir, Some(spec), |tmp| {
        save_actors(&learner.actors, tmp)?;
        for (c, critic) in learner.critics.iter().enumerate() {
            critic.save(&tmp.join(critic_weights(c)))?;
        }
        crate::run_dir::save_moments(&tmp.join(OPTIMIZERS), &optimizers(learner))?;
        let state = TrainerState {
            config: config.clone(),
            env_steps,
            value_norms: learner.norms.clone(),
            reward_scale: reward_scale.cloned(),
            input_norm: learner.input_norm.clone(),
            optimizer_steps: optimizers(learner).iter().map(|(_, o)| o.steps()).collect(),
            run: Some(run),
        };
        crate::run_dir::write_json(&tmp.join(TRAINER_STATE), &state)
    })
}

/// The learner's optimisers under their names in [`OPTIMIZERS`], the actors' first.
fn optimizers(learner: &Learner) -> Vec<(String, &FlatAdamW)> {
    let actors = learner.actor_opts.iter().enumerate();
    actors
        .map(|(a, o)| (actor_name(&learner.actors, a), o))
        .chain(
            learner
                .critic_opts
                .iter()
                .enumerate()
                .map(|(c, o)| (format!("critic-{c}"), o)),
        )
        .collect()
}

/// Loads a checkpoint [`save`] wrote into `learner` (built for `config` and environments of
/// `spec`) and returns the
/// env steps and run state to go on from. The checkpoint's config must be `config` but for
/// `total_env_steps` (which may be raised to extend a run).
pub(super) fn resume(
    learner: &mut Learner,
    dir: &Path,
    spec: &EnvSpec,
    config: &MappoConfig,
) -> anyhow::Result<(u64, RunState)> {
    crate::run_dir::verify(dir)?;
    crate::run_dir::check_env(dir, spec)?;
    let path = dir.join(TRAINER_STATE);
    let state: TrainerState =
        crate::run_dir::read_trainer_state(dir, TRAINER_STATE, "MAPPO", "train --resume")?;
    let same = MappoConfig {
        total_env_steps: config.total_env_steps,
        ..state.config.clone()
    };
    crate::run_dir::ensure_same_config(dir, &same, config, "total_env_steps")?;
    let run = state.run.with_context(|| {
        format!(
            "{}: written before MAPPO checkpoints carried the optimisers and the environments' \
             episodes: it can be evaluated, not resumed",
            dir.display()
        )
    })?;
    let (critics, actors) = (learner.critics.len(), learner.actor_opts.len());
    let counts = [
        state.value_norms.len(),
        state.optimizer_steps.len().saturating_sub(actors),
        run.multipliers.len() + 1,
    ];
    anyhow::ensure!(
        counts == [critics; 3] && state.optimizer_steps.len() >= actors,
        "{}: the state's value norms, critic optimisers and multipliers (+ 1) count {counts:?} \
         critics, the config has {critics}",
        path.display()
    );
    anyhow::ensure!(
        state.reward_scale.is_some() == config.ppo.reward_scaling
            && state.reward_scale.as_ref().is_none_or(|r| {
                r.envs() == config.envs && r.gamma() == f64::from(config.ppo.gamma)
            }),
        "{}: the reward scale's state does not match ppo.reward_scaling, envs and ppo.gamma",
        path.display()
    );
    anyhow::ensure!(
        state.input_norm.is_some() == config.ppo.normalise_observations
            && state.input_norm.as_ref().is_none_or(|s| s.fits(spec)),
        "{}: the input statistics saved do not match ppo.normalise_observations and the \
         environment's observation and state sizes",
        path.display()
    );
    load_actors(&mut learner.actors, dir)?;
    for (c, critic) in learner.critics.iter_mut().enumerate() {
        let weights = dir.join(critic_weights(c));
        critic
            .load(&weights)
            .with_context(|| format!("{}: critic {c}'s weights", weights.display()))?;
    }
    let names: Vec<String> = optimizers(learner).into_iter().map(|(n, _)| n).collect();
    let opts = learner
        .actor_opts
        .iter_mut()
        .chain(learner.critic_opts.iter_mut());
    crate::run_dir::load_moments(
        &dir.join(OPTIMIZERS),
        names.into_iter().zip(opts),
        &state.optimizer_steps,
    )?;
    learner.norms = state.value_norms;
    learner.reward_scale = state.reward_scale;
    learner.input_norm = state.input_norm;
    Ok((state.env_steps, run))
}

/// The trainer state of the `train` checkpoint in `dir`, verified against its manifest, for
/// acting on environments of `spec` (the one it was trained on) one step at a time: a
/// recurrent checkpoint is refused.
fn trained_state(dir: &Path, spec: &EnvSpec) -> anyhow::Result<TrainerState> {
    let state_path = dir.join(TRAINER_STATE);
    if state_path.is_file() {
        crate::run_dir::verify(dir)?;
        crate::run_dir::check_env(dir, spec)?;
    }
    let text = std::fs::read(&state_path).with_context(|| {
        format!(
            "{}: not a train-mappo checkpoint directory",
            state_path.display()
        )
    })?;
    let state: TrainerState = serde_json::from_slice(&text)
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
             episode, which acting one step at a time has not",
            dir.display()
        );
    }
    Ok(state)
}

/// `actors.json`: what acting needs of a checkpoint of MLP actors that no `train` run wrote
/// (behaviour cloning's): the environment and the actors' shapes. Their inputs are raw.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct ActorsState {
    pub env: String,
    pub hidden: usize,
    pub share_actor: bool,
}

const ACTORS_STATE: &str = "actors.json";

/// Replaces `dir` with `actors`' weights, their [`ActorsState`] and what `extra` writes into
/// the new directory, atomically: a checkpoint [`load_policy`] (and so `evaluate` and
/// `collect --policy mappo:DIR`) takes.
pub(crate) fn save_actors_checkpoint(
    dir: &Path,
    spec: &EnvSpec,
    actors: &Actors,
    state: &ActorsState,
    extra: impl FnOnce(&Path) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    crate::run_dir::replace_dir(dir, Some(spec), |tmp| {
        save_actors(actors, tmp)?;
        crate::run_dir::write_json(&tmp.join(ACTORS_STATE), state)?;
        extra(tmp)
    })
}

/// Whether `dir` holds a checkpoint of MLP actors [`load_policy`] takes: a `train` run's or
/// one with an [`ActorsState`].
pub fn holds_actors(dir: &Path) -> bool {
    dir.join(TRAINER_STATE).is_file() || dir.join(ACTORS_STATE).is_file()
}

/// The environment the checkpoint of MLP actors in `dir` acts in, if it is one.
pub fn actors_env(dir: &Path) -> Option<String> {
    if let Ok(Some(c)) = trained_config(dir) {
        return Some(c.env);
    }
    let text = std::fs::read(dir.join(ACTORS_STATE)).ok()?;
    serde_json::from_slice::<ActorsState>(&text)
        .ok()
        .map(|s| s.env)
}

/// The config of the `train` checkpoint in `dir` (MAPPO, MAPPO-L or HAPPO), `None` when `dir`
/// holds no such checkpoint (a Decision Transformer's, say).
pub fn trained_config(dir: &Path) -> anyhow::Result<Option<MappoConfig>> {
    let path = dir.join(TRAINER_STATE);
    if !path.is_file() {
        return Ok(None);
    }
    let text = std::fs::read(&path).with_context(|| format!("{}", path.display()))?;
    let state: TrainerState = serde_json::from_slice(&text)
        .with_context(|| format!("{}: not a train-mappo state", path.display()))?;
    Ok(Some(state.config))
}

/// The actors of a `train` checkpoint directory (`runs/mappo-halfcheetah/checkpoint`; MAPPO,
/// MAPPO-L or HAPPO, discrete or continuous, shared or one per agent) with the input
/// statistics they were trained with, for environments of `spec` (the one it was trained on).
pub fn load_policy(dir: &Path, spec: &EnvSpec) -> anyhow::Result<TrainedPolicy> {
    let actors_state = dir.join(ACTORS_STATE);
    if !dir.join(TRAINER_STATE).is_file() && actors_state.is_file() {
        crate::run_dir::verify(dir)?;
        crate::run_dir::check_env(dir, spec)?;
        let text = std::fs::read(&actors_state)?;
        let s: ActorsState = serde_json::from_slice(&text)
            .with_context(|| format!("{}: not an actors' state", actors_state.display()))?;
        anyhow::ensure!(
            s.env == spec.id,
            "the actors in {} act in {}, not {}",
            dir.display(),
            s.env,
            spec.id
        );
        let mut actors = Actors::for_spec(spec, s.hidden, false, s.share_actor, |_| 0)?;
        load_actors(&mut actors, dir)?;
        return Ok(TrainedPolicy::new(actors, None));
    }
    let state = trained_state(dir, spec)?;
    let c = &state.config;
    anyhow::ensure!(
        c.ppo.normalise_observations == state.input_norm.is_some(),
        "{}: the trainer state's input statistics do not match its \
         ppo.normalise_observations",
        dir.display()
    );
    let mut actors = Actors::for_spec(spec, c.hidden, false, c.share_actor, |_| 0)?;
    load_actors(&mut actors, dir)?;
    if let Some(norm) = &state.input_norm {
        anyhow::ensure!(
            norm.fits(spec),
            "{}: the input statistics saved are not of {}'s observation and state sizes",
            dir.display(),
            spec.id
        );
    }
    Ok(TrainedPolicy::new(actors, state.input_norm))
}

/// The shared categorical actor of a `train-mappo` checkpoint directory
/// (`runs/mappo-3m/checkpoint`), sized by the config its trainer state records, for
/// environments of `spec` (which must be the environment it was trained on), as the
/// [`madt_ppo::Actor`] seam takes it: [`load_policy`] takes every checkpoint.
pub fn load_actor(dir: &Path, spec: &EnvSpec) -> anyhow::Result<CategoricalActor> {
    let state = trained_state(dir, spec)?;
    if !state.config.share_actor {
        bail!(
            "the MAPPO checkpoint in {} has an actor per agent (share_actor = false, as \
             HAPPO's): acting through the Actor seam takes one shared actor; load_policy \
             takes it",
            dir.display()
        );
    }
    if state.config.ppo.normalise_observations {
        bail!(
            "the MAPPO checkpoint in {} normalises its observations \
             (ppo.normalise_observations), which the Actor seam's actor does not do: \
             load_policy applies its statistics",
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
