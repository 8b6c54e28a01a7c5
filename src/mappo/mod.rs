//! MAPPO (Yu et al., 2022) and MAPPO-L (with a PPO-Lagrangian cost constraint), the online
//! baselines of the paper, written top to bottom: roll out a `VecEnv` (`rollout`), GAE for the
//! reward and every cost, Lagrange multipliers from the measured episode costs, PPO epochs
//! over minibatches (`update`), greedy evaluation every `eval.every_steps` environment steps
//! and a checkpoint (`checkpoint`). The networks (`trunk`) are fused MLPs, or with
//! `[recurrent]` the GRU networks of rMAPPO, whose states the rollout carries from step to
//! step and records for the update's sequences. The agents share one actor or have one each
//! (`actors`); HAPPO (Kuba et al., 2022) is the latter with the update's sequential form.

mod actors;
mod categorical;
mod checkpoint;
mod config;
mod critic;
mod gaussian;
mod rollout;
mod shares;
mod trained;
mod trunk;
mod update;

use std::io::Write;
use std::time::Instant;

use anyhow::{Context, bail};
use madt_data::ActionsMut;
use madt_envs::seed::derive_seed;
use madt_envs::{Actions, EnvSpec, VecEnv};
use madt_model::{AdamWConfig, FlatAdamW};
use madt_ppo::{
    ActionMode, EntropyCoefficient, RewardScale, Rollout, RolloutDims, ValueNorm,
    constrained_advantages_across,
};
use madt_safety::{LagrangeMultiplier, in_budget_units};
use rand::SeedableRng;
use rand_chacha::ChaCha12Rng;
use serde::{Deserialize, Serialize};

use crate::evaluate::EpisodeTally;
use actors::AgentRows;
pub(crate) use actors::{ActorTapes, Actors, gather_agents, scatter_agent_rows};
pub(crate) use checkpoint::{ActorsState, save_actors_checkpoint};
use rollout::{InputNorm, Memory, within};
pub(crate) use update::{ActorBatch, GradShare, backward_and_step, forward_actor};

pub use categorical::{ActorTape, CategoricalActor, categorical_actor};
pub use checkpoint::{actors_env, holds_actors, load_actor, load_policy, trained_config};
pub use config::{LagrangianSection, MappoConfig, OnlineEvalSection, PpoSection, RecurrentSection};
pub use critic::{StateCritic, state_critic};
pub use gaussian::{GaussianActor, GaussianTape, gaussian_actor};
pub use trained::TrainedPolicy;
pub(crate) use trunk::{NamedTensor, layout_of, load_tensors, mlp_tensors, save_tensors};
pub use trunk::{Sequences, Trunk, TrunkTape};

pub use crate::env_factory::EnvFactory;

/// One line of `metrics.jsonl`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct OnlineMetrics {
    /// `"train"` (rollout episodes, sampled actions) or `"eval"` (greedy).
    pub kind: String,
    /// Environment steps so far.
    pub env_steps: u64,
    /// Wall time so far, seconds.
    pub seconds: f64,
    /// Episodes behind the figures.
    pub episodes: usize,
    /// Fraction won.
    pub win_rate: f64,
    /// Mean return.
    pub return_mean: f64,
    /// Mean episode cost per kind.
    pub cost_mean: Vec<f64>,
    /// Fraction of episodes within the constraint's budgets (1 without constraint).
    pub within_budget: f64,
    /// Lagrange multipliers (constrained kinds, in the env's order).
    pub lambda: Vec<f64>,
    /// Approximate KL of the policy before the update's last minibatch step against the
    /// rollout's (train lines; 0 when that is the first minibatch, as with one epoch of one).
    pub approx_kl: f64,
    /// Mean policy entropy over the agent-steps of the update's first minibatch, before any
    /// step (train lines; with one minibatch, the whole rollout).
    pub entropy: f64,
    /// The same over the agent-steps with more than one available action (train lines).
    #[serde(default)]
    pub active_entropy: f64,
    /// The entropy coefficient the update used (train lines).
    #[serde(default)]
    pub entropy_coef: f64,
    /// `max |rho - 1|` on the update's first minibatch before any step (train lines): 0 to
    /// rounding when the update recomputes the log-probabilities the rollout recorded.
    #[serde(default)]
    pub first_ratio_error: f64,
}

pub(crate) fn line(
    t: &EpisodeTally,
    kind: &str,
    env_steps: u64,
    seconds: f64,
    lambda: Vec<f64>,
    kl: f64,
) -> OnlineMetrics {
    OnlineMetrics {
        kind: kind.into(),
        env_steps,
        seconds,
        episodes: t.episodes(),
        win_rate: t.win_rate(),
        return_mean: t.return_mean(),
        cost_mean: t.cost_mean(),
        within_budget: t.within_budget(),
        lambda,
        approx_kl: kl,
        entropy: 0.0,
        active_entropy: 0.0,
        entropy_coef: 0.0,
        first_ratio_error: 0.0,
    }
}

/// MAPPO's actor: categorical on discrete action spaces, Gaussian on continuous ones.
#[derive(Debug, Clone)]
pub enum Policy {
    /// Masked categorical over `n_actions`.
    Categorical(CategoricalActor),
    /// Diagonal Gaussian, actions clipped to the box for the environment.
    Gaussian(GaussianActor),
}

impl Policy {
    /// The actor for `spec`'s action spaces (every agent's the same: discrete with one `n`,
    /// or one box of one size) on a trunk `hidden` wide, recurrent or not, acting for
    /// `n_agents` agents (all of `spec`'s, the agent's one-hot id in its input, or 1 for an
    /// agent's actor of its own).
    pub fn for_spec(
        spec: &EnvSpec,
        n_agents: usize,
        hidden: usize,
        recurrent: bool,
        seed: u64,
    ) -> anyhow::Result<Self> {
        let (n, o) = (n_agents, spec.obs_dim());
        if let Some(n_actions) = spec.n_actions() {
            return Ok(Policy::Categorical(categorical_actor(
                n, o, n_actions, hidden, recurrent, seed,
            )?));
        }
        let (dim, low, high) = crate::env_factory::common_action_box(spec)?;
        Ok(Policy::Gaussian(gaussian_actor(
            n,
            o,
            dim,
            (low, high),
            hidden,
            recurrent,
            seed,
        )?))
    }

    /// The actor's network.
    pub(crate) fn net(&self) -> &Trunk {
        match self {
            Policy::Categorical(a) => a.net(),
            Policy::Gaussian(a) => a.net(),
        }
    }

    /// The parameters, in the optimiser's parts.
    pub(crate) fn params(&self) -> Vec<&[f32]> {
        match self {
            Policy::Categorical(a) => a.net().params(),
            Policy::Gaussian(a) => {
                let mut parts = a.net().params();
                parts.push(a.log_std());
                parts
            }
        }
    }

    /// The parameters, in the optimiser's parts.
    pub(crate) fn params_mut(&mut self) -> Vec<&mut [f32]> {
        match self {
            Policy::Categorical(a) => a.net_mut().params_mut(),
            Policy::Gaussian(a) => a.params_mut(),
        }
    }

    /// Parameters in all.
    pub(crate) fn n_params(&self) -> usize {
        match self {
            Policy::Categorical(a) => a.net().n_params(),
            Policy::Gaussian(a) => a.n_params(),
        }
    }

    /// Continuous action dimensions per agent (0 for discrete).
    pub(crate) fn act_dim(&self) -> usize {
        match self {
            Policy::Categorical(_) => 0,
            Policy::Gaussian(a) => a.dims().2,
        }
    }

    fn save(&self, path: &std::path::Path) -> anyhow::Result<()> {
        match self {
            Policy::Categorical(a) => a.save(path),
            Policy::Gaussian(a) => a.save(path),
        }
    }

    fn load(&mut self, path: &std::path::Path) -> anyhow::Result<()> {
        match self {
            Policy::Categorical(a) => a.load(path),
            Policy::Gaussian(a) => a.load(path),
        }
        .with_context(|| format!("{}: the actor's weights", path.display()))
    }
}

/// Recurrent critics' step: each one's state before it, the envs' episode starts, and where
/// each one's state after it goes.
type CriticSteps<'a> = (&'a [Vec<f32>], &'a [bool], &'a mut [Vec<f32>]);

/// The networks, their optimisers and the buffers their forward and backward reuse.
pub(crate) struct Learner {
    actors: Actors,
    /// One per actor.
    actor_opts: Vec<FlatAdamW>,
    /// One per actor.
    actor_tapes: Vec<ActorTapes>,
    /// An agent's rows, for actors of their own.
    agent_rows: AgentRows,
    /// The gradients of one actor (all have the same shapes).
    actor_grads: Vec<f32>,
    log_std_grads: Vec<f32>,
    /// HAPPO's sequential update (`sequential_update`).
    sequential: bool,
    /// The reward critic, then one cost critic per constrained kind.
    critics: Vec<StateCritic>,
    critic_opts: Vec<FlatAdamW>,
    critic_tape: TrunkTape,
    critic_grads: Vec<Vec<f32>>,
    critic_out: Vec<f32>,
    norms: Vec<ValueNorm>,
    /// The rewards' scale (`ppo.reward_scaling`), carried from rollout to rollout.
    reward_scale: Option<RewardScale>,
    /// The networks' input statistics (`ppo.normalise_observations`).
    input_norm: Option<InputNorm>,
}

impl Learner {
    /// The networks of `config` for `spec` with `k` cost critics, the rewards' scale (if
    /// any) for `envs` environments.
    fn new(config: &MappoConfig, spec: &EnvSpec, k: usize, envs: usize) -> anyhow::Result<Self> {
        let adam = AdamWConfig {
            weight_decay: 0.0,
            max_grad_norm: Some(config.ppo.max_grad_norm),
            beta2: 0.999,
            eps: 1e-5,
            ..AdamWConfig::default()
        };
        let recurrent = config.recurrent.is_some();
        let actors = Actors::for_spec(spec, config.hidden, recurrent, config.share_actor, |a| {
            derive_seed(config.seed, 0xAC, a)
        })?;
        let critics = (0..=k)
            .map(|c| {
                state_critic(
                    spec.state_dim,
                    config.hidden,
                    recurrent,
                    derive_seed(config.seed, 0xC1, c as u64),
                )
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        let opt = |n: usize| FlatAdamW::new(n, Vec::new(), adam.clone());
        let first = &actors.policies()[0];
        Ok(Self {
            actor_opts: actors
                .policies()
                .iter()
                .map(|a| opt(a.n_params()))
                .collect::<Result<_, _>>()?,
            actor_grads: vec![0.0; first.net().n_params()],
            log_std_grads: vec![0.0; first.act_dim()],
            actor_tapes: vec![ActorTapes::default(); actors.policies().len()],
            agent_rows: AgentRows::default(),
            sequential: config.sequential_update,
            critic_opts: critics
                .iter()
                .map(|c| opt(c.net().n_params()))
                .collect::<Result<_, _>>()?,
            critic_grads: critics
                .iter()
                .map(|c| vec![0.0; c.net().n_params()])
                .collect(),
            critic_tape: TrunkTape::default(),
            critic_out: Vec::new(),
            norms: vec![ValueNorm::default(); k + 1],
            reward_scale: config
                .ppo
                .reward_scaling
                .then(|| RewardScale::new(envs, config.ppo.gamma, 10.0))
                .transpose()?,
            input_norm: config
                .ppo
                .normalise_observations
                .then(|| InputNorm::new(spec))
                .transpose()?,
            actors,
            critics,
        })
    }

    /// Every critic's denormalised values of `states [E, state_dim]` into `out [1 + K, E]`.
    /// Recurrent critics step from `(h0[c], starts)`, each one's state after the step into
    /// `after[c]`.
    fn values(
        &mut self,
        states: &[f32],
        recurrent: Option<CriticSteps<'_>>,
        out: &mut Vec<f32>,
    ) -> anyhow::Result<()> {
        out.clear();
        let mut recurrent = recurrent;
        for (c, (critic, norm)) in self.critics.iter().zip(&self.norms).enumerate() {
            let seq = recurrent
                .as_ref()
                .map(|(h0, starts, _)| Sequences { h0: &h0[c], starts });
            critic.forward(states, seq, &mut self.critic_tape, &mut self.critic_out)?;
            if let Some((_, _, after)) = recurrent.as_mut() {
                after[c].clear();
                after[c].extend_from_slice(self.critic_tape.last_state());
            }
            out.extend(self.critic_out.iter().map(|v| norm.denormalise(*v)));
        }
        Ok(())
    }
}

/// What a run reports.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct MappoSummary {
    /// Run directory.
    pub out: std::path::PathBuf,
    /// Environment steps done (a resumed run's include those before its checkpoint).
    pub env_steps: u64,
    /// Wall time of this invocation (a resumed run's from its resumption), seconds; so are
    /// the two below and the metrics lines' `seconds`.
    pub seconds: f64,
    /// Of which collecting rollouts (acting, stepping the envs, the critics' values).
    pub rollout_seconds: f64,
    /// Of which PPO updates.
    pub update_seconds: f64,
    /// Rollouts (and updates) done, those before a resumed run's checkpoint included.
    pub iterations: u64,
    /// The last greedy evaluation.
    pub eval: Option<OnlineMetrics>,
}

/// Trains MAPPO (MAPPO-L with `config.lagrangian`) on the registry's `config.env` (with
/// `resume`, continues the run in `config.out` from its checkpoint).
pub fn train_mappo(
    config: &MappoConfig,
    resume: bool,
    progress: &indicatif::ProgressBar,
) -> anyhow::Result<MappoSummary> {
    let id = config.env.clone();
    train_mappo_on(config, resume, progress, &crate::env_factory::registry(&id))
}

/// [`train_mappo`] on the environments `make_env` makes (a user's own [`MultiAgentEnv`],
/// deterministic given its seed and actions for `resume`); `config.env` must be their spec's
/// id.
///
/// A checkpoint is taken at every evaluation; a resumed run replays the environments'
/// running episodes from their recorded actions and goes on exactly as an uninterrupted one.
///
/// In a process group ([`crate::distributed::world`], under `mpirun`), each process steps
/// its share of the `envs` and the run is the one process's, split (see
/// [`crate::distributed`]); rank 0 writes the run directory.
pub fn train_mappo_on(
    config: &MappoConfig,
    resume: bool,
    progress: &indicatif::ProgressBar,
    make_env: EnvFactory<'_>,
) -> anyhow::Result<MappoSummary> {
    let start = Instant::now();
    let p = &config.ppo;
    config.validate()?;
    let mut entropy_coef =
        EntropyCoefficient::new(p.entropy_coef, p.entropy_target, p.entropy_coef_lr)
            .context("ppo.entropy_coef, ppo.entropy_target, ppo.entropy_coef_lr")?;
    let group = crate::distributed::world();
    let sharing = shares::Sharing::new(group, config.envs)?;
    let e = sharing.envs.len();
    let mut vec = crate::env_factory::vec_env_of(make_env, e, config.seed, &config.env)?
        .numbered_from(sharing.envs.start);
    let spec = vec.spec().clone();
    let n_actions = spec.n_actions().unwrap_or(0);
    let (n, o, sd) = (spec.n_agents(), spec.obs_dim(), spec.state_dim);
    // Constrained kinds, in the env's order.
    let constrained: Vec<(usize, f32)> = match &config.lagrangian {
        Some(l) => {
            for k in l.budget.keys() {
                if !spec.safety_kinds.contains(k) {
                    bail!(
                        "lagrangian.budget.{k}: not a safety kind of {} ({:?})",
                        spec.id,
                        spec.safety_kinds
                    );
                }
            }
            spec.safety_kinds
                .iter()
                .enumerate()
                .filter_map(|(i, k)| l.budget.get(k).map(|v| (i, *v)))
                .collect()
        }
        None => Vec::new(),
    };
    let mut multipliers = match &config.lagrangian {
        Some(l) => constrained
            .iter()
            .map(|_| LagrangeMultiplier::new(l.multiplier))
            .collect::<Result<Vec<_>, _>>()?,
        None => Vec::new(),
    };
    let k = constrained.len();
    let mut learner = Learner::new(config, &spec, k, e)?;

    let ckpt = config.out.join("checkpoint");
    let metrics_path = config.out.join("metrics.jsonl");
    // Rank 0 opens (or starts) the run directory, then tells the others whether it resumes;
    // they read the same checkpoint.
    let (mut saved, mut metrics) = (None, None);
    if group.is_root() {
        let (s, m) = crate::run_dir::open_online_run(&config.out, resume, config, |c| {
            let (env_steps, run) = checkpoint::resume(&mut learner, c, &spec, config)?;
            Ok(((env_steps, run), env_steps))
        })?;
        (saved, metrics) = (s, Some(m));
    }
    let mut resuming = [f32::from(u8::from(saved.is_some()))];
    group.broadcast(&mut resuming);
    if !group.is_root() && resuming[0] == 1.0 {
        saved = Some(checkpoint::resume(&mut learner, &ckpt, &spec, config)?);
    }
    learner.take_roots_parameters(group);
    let mut rollout = Rollout::new(RolloutDims {
        steps: config.rollout_steps,
        envs: e,
        n_agents: n,
        obs_dim: o,
        critic_dim: sd,
        n_actions,
        act_dim: learner.actors.act_dim(),
        n_costs: k,
    });
    let mut memory = config
        .recurrent
        .as_ref()
        .map(|r| (Memory::new(&learner, &rollout.dims), r.chunk_length));
    let mut minibatch = update::Minibatch::default();
    // The stream of `StdRng` (ChaCha12), whose position a checkpoint can keep.
    let mut rng = ChaCha12Rng::seed_from_u64(derive_seed(config.seed, 0x5A, 0));
    vec.keep_journal();
    let per_iteration = (config.envs * config.rollout_steps) as u64;
    progress.set_length(config.total_env_steps);
    let (mut env_steps, mut next_eval) = (0u64, config.eval.every_steps);
    let mut last_eval = None;
    let (mut rollout_seconds, mut update_seconds, mut iterations) = (0.0, 0.0, 0u64);
    match saved {
        Some((steps, run)) => {
            // The checkpoint holds the whole batch: this process goes on from its share.
            let mine = shares::ShareState {
                envs: run.envs,
                memory: run.memory,
                reward_scale: learner.reward_scale.take(),
            }
            .share(&sharing)
            .with_context(|| format!("{}", ckpt.display()))?;
            learner.reward_scale = mine.reward_scale;
            vec.restore(&mine.envs)
                .context("--resume: bringing the environments back to the checkpoint")?;
            if let (Some((m, _)), Some(state)) = (memory.as_mut(), &mine.memory) {
                m.restore(state)?;
            }
            anyhow::ensure!(
                memory.is_some() == mine.memory.is_some(),
                "{}: the recurrent states do not match the config's `recurrent`",
                ckpt.display()
            );
            rng = run.rng.rng()?;
            entropy_coef = run.entropy_coef;
            multipliers = run.multipliers;
            (env_steps, iterations) = (steps, run.iterations);
            next_eval = eval_after(env_steps, config.eval.every_steps);
            last_eval = last_eval_line(&metrics_path)?;
            progress.set_position(env_steps.min(config.total_env_steps));
        }
        None => vec.reset()?,
    }

    while env_steps < config.total_env_steps {
        // 1. Roll out.
        let t0 = Instant::now();
        let finished = rollout::collect(
            &mut vec,
            &mut learner,
            &mut rollout,
            memory.as_mut().map(|(m, _)| m),
            &constrained,
            &mut rng,
            &sharing,
        )?;
        rollout_seconds += t0.elapsed().as_secs_f64();
        env_steps += per_iteration;
        iterations += 1;
        progress.set_position(env_steps.min(config.total_env_steps));

        // 2. Advantages, multipliers.
        let t1 = Instant::now();
        rollout.compute_advantages(p.gamma, p.gae_lambda)?;
        if finished.episodes() > 0 {
            let cost = finished.cost_mean();
            let bound_scale = config.lagrangian.as_ref().map_or(1.0, |l| l.bound_scale);
            for (m, &(kind, budget)) in multipliers.iter_mut().zip(&constrained) {
                let budget = f64::from(budget);
                m.update(
                    in_budget_units(cost[kind], budget),
                    in_budget_units(bound_scale * budget, budget),
                )?;
            }
        }
        let lambda: Vec<f32> = multipliers.iter().map(|m| m.value() as f32).collect();
        let advantages = constrained_advantages_across(
            &rollout.advantages,
            &rollout.cost_advantages,
            &lambda,
            group,
        )?;

        // 3. PPO epochs.
        let stats = update::update(
            &mut learner,
            &rollout,
            memory.as_ref().map(|(m, chunk)| (m, *chunk)),
            &advantages,
            p,
            entropy_coef.value(),
            &mut rng,
            &mut minibatch,
            env_steps,
            &sharing,
        )?;
        update_seconds += t1.elapsed().as_secs_f64();
        if iterations.is_multiple_of(crate::distributed::CHECK_EVERY) {
            learner.check_agreement(group, env_steps)?;
        }
        let seconds = start.elapsed().as_secs_f64();
        let lambdas: Vec<f64> = multipliers.iter().map(LagrangeMultiplier::value).collect();
        if finished.episodes() > 0 {
            let mut line = line(
                &finished,
                "train",
                env_steps,
                seconds,
                lambdas.clone(),
                stats.kl,
            );
            line.entropy = stats.entropy;
            line.active_entropy = stats.active_entropy;
            line.entropy_coef = entropy_coef.value();
            line.first_ratio_error = stats.first_ratio_error;
            if let Some(metrics) = metrics.as_mut() {
                writeln!(metrics, "{}", serde_json::to_string(&line)?)?;
            }
        }
        entropy_coef.update(stats.active_entropy);

        // 4. Greedy evaluation.
        if env_steps >= next_eval || env_steps >= config.total_env_steps {
            next_eval = eval_after(env_steps, config.eval.every_steps);
            // `eval.episodes = 0` turns evaluation off; the checkpoint is still saved. Rank 0
            // evaluates, the others go on to their next rollout.
            if let (true, Some(metrics)) = (config.eval.episodes > 0, metrics.as_mut()) {
                let eval = evaluate_greedy(
                    &learner.actors,
                    learner.input_norm.as_ref(),
                    &spec,
                    config,
                    make_env,
                    &constrained,
                )?;
                let line = line(
                    &eval,
                    "eval",
                    env_steps,
                    start.elapsed().as_secs_f64(),
                    lambdas,
                    stats.kl,
                );
                progress.set_message(format!(
                    "greedy win rate {:.2}, return {:.2}, lambda {:?}",
                    line.win_rate,
                    line.return_mean,
                    line.lambda
                        .iter()
                        .map(|l| (l * 100.0).round() / 100.0)
                        .collect::<Vec<_>>()
                ));
                writeln!(metrics, "{}", serde_json::to_string(&line)?)?;
                last_eval = Some(line);
            }
            let whole = shares::ShareState {
                envs: vec.state()?,
                memory: memory.as_ref().map(|(m, _)| m.state()),
                reward_scale: learner.reward_scale.clone(),
            }
            .joined_across(&sharing)?;
            if group.is_root() {
                let run = checkpoint::RunState {
                    iterations,
                    entropy_coef,
                    multipliers: multipliers.clone(),
                    rng: crate::run_dir::RngState::of(&rng),
                    envs: whole.envs,
                    memory: whole.memory,
                };
                let scale = whole.reward_scale.as_ref();
                checkpoint::save(&learner, &ckpt, &spec, config, env_steps, run, scale)?;
            }
        }
    }
    Ok(MappoSummary {
        out: config.out.clone(),
        env_steps,
        seconds: start.elapsed().as_secs_f64(),
        rollout_seconds,
        update_seconds,
        iterations,
        eval: last_eval,
    })
}

/// When the evaluation after one at `env_steps` is due: the next multiple of `every` after
/// now (a rollout may span several).
pub(crate) fn eval_after(env_steps: u64, every: u64) -> u64 {
    let every = every.max(1);
    (env_steps / every).saturating_add(1).saturating_mul(every)
}

/// The last `"eval"` line of the metrics file at `path`, if any.
pub(crate) fn last_eval_line(path: &std::path::Path) -> anyhow::Result<Option<OnlineMetrics>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    for line in text.lines().rev() {
        let m: OnlineMetrics = serde_json::from_str(line)
            .with_context(|| format!("{}: not a metrics line: {line}", path.display()))?;
        if m.kind == "eval" {
            return Ok(Some(m));
        }
    }
    Ok(None)
}

/// The actors' greedy episodes, their inputs normalised by `input_norm`'s statistics as they
/// stand (when they were trained with them).
fn evaluate_greedy(
    actors: &Actors,
    input_norm: Option<&InputNorm>,
    spec: &EnvSpec,
    config: &MappoConfig,
    make_env: EnvFactory<'_>,
    constrained: &[(usize, f32)],
) -> anyhow::Result<EpisodeTally> {
    let e = config.envs.min(config.eval.episodes).max(1);
    let n = actors.n_agents();
    let mut rng = rand::rngs::StdRng::seed_from_u64(0);
    let mut tapes = vec![ActorTapes::default(); actors.policies().len()];
    let mut rows = AgentRows::default();
    let mut obs = Vec::new();
    // A recurrent actor's state per agent and whether its episode starts at the next step.
    let mut state = vec![0f32; e * n * actors.state_dim()];
    let mut agent_starts = vec![true; e * n];
    let (mut log_probs, mut means) = (vec![0f32; e * n], vec![0f32; e * n * actors.act_dim()]);
    let mut unused_discrete = vec![0u32; e * n];
    let episodes = GreedyEpisodes {
        spec,
        envs: e,
        episodes: config.eval.episodes,
        seed: derive_seed(config.seed, 0xE7A1, 0),
    };
    let mut act = |raw: &[f32], avail: &[u8], starts: &[bool], out: ActionsMut<'_>| {
        obs.clear();
        obs.extend_from_slice(raw);
        if let Some(norm) = input_norm {
            norm.observations(&mut obs)?;
        }
        for (i, s) in starts.iter().enumerate() {
            agent_starts[i * n..(i + 1) * n].fill(*s);
        }
        let seq = actors.is_recurrent().then_some(Sequences {
            h0: &state,
            starts: &agent_starts,
        });
        // The actors write a discrete action slot per agent row whatever the kind.
        let (discrete, continuous) = match out {
            ActionsMut::Discrete(a) => (a, &mut [][..]),
            ActionsMut::Continuous(c) => (&mut unused_discrete[..], c),
        };
        let mode = ActionMode::Greedy;
        let scratch = if continuous.is_empty() {
            &mut [][..]
        } else {
            &mut means[..]
        };
        actors.act(
            &obs,
            avail,
            seq,
            mode,
            &mut rng,
            &mut tapes,
            &mut rows,
            discrete,
            scratch,
            &mut log_probs,
        )?;
        actors.clip(scratch, continuous);
        if actors.is_recurrent() {
            state.copy_from_slice(actors.last_state(&tapes));
        }
        Ok(())
    };
    greedy_episodes(&episodes, make_env, constrained, &mut act)
}

/// Where an online learner's greedy evaluation runs: `episodes` episodes on at most `envs`
/// environments of the training's `spec`, the same episodes at every evaluation (`seed`),
/// apart from training's.
pub(crate) struct GreedyEpisodes<'a> {
    pub spec: &'a EnvSpec,
    pub envs: usize,
    pub episodes: usize,
    pub seed: u64,
}

impl GreedyEpisodes<'_> {
    /// The environments the episodes run on: `envs`, no more than there are episodes.
    pub(crate) fn envs_used(&self) -> usize {
        self.envs.min(self.episodes).max(1)
    }
}

/// A learner's joint actions for every environment's step: raw observations `[E, N,
/// obs_dim]`, masks `[E, N, n_actions]`, which environments start an episode `[E]`, and where
/// the actions go (discrete `[E, N]`, or continuous `[E, sum(action_dims)]` in the box).
pub(crate) type ActGreedy<'a> =
    dyn FnMut(&[f32], &[u8], &[bool], ActionsMut<'_>) -> anyhow::Result<()> + 'a;

/// Runs `at`'s episodes with `act` and tallies them (within `constrained`'s budgets or not).
/// Env `i` runs its own share of the episodes (`i, i + e, ...`), so that short episodes are
/// not over-represented.
pub(crate) fn greedy_episodes(
    at: &GreedyEpisodes<'_>,
    make_env: EnvFactory<'_>,
    constrained: &[(usize, f32)],
    act: &mut ActGreedy<'_>,
) -> anyhow::Result<EpisodeTally> {
    let e = at.envs_used();
    let envs = (0..e)
        .map(|_| make_env())
        .collect::<anyhow::Result<Vec<_>>>()?;
    let mut vec = VecEnv::new(envs, at.seed, 1)?;
    let spec = vec.spec().clone();
    anyhow::ensure!(
        &spec == at.spec,
        "the evaluation's environments ({}) are not of the training's spec ({})",
        spec.id,
        at.spec.id
    );
    let (n, o, a) = (
        spec.n_agents(),
        spec.obs_dim(),
        spec.n_actions().unwrap_or(0),
    );
    let width: usize = spec.action_dims().iter().sum();
    vec.reset()?;
    let quota: Vec<usize> = (0..e)
        .map(|i| at.episodes.saturating_sub(i).div_ceil(e))
        .collect();
    let mut count = vec![0usize; e];
    let mut done = EpisodeTally::default();
    let (mut obs, mut avail) = (Vec::with_capacity(e * n * o), Vec::with_capacity(e * n * a));
    let mut starts = vec![true; e];
    let (mut actions, mut continuous) = (vec![0u32; e * n], vec![0f32; e * width]);
    while count.iter().zip(&quota).any(|(c, q)| c < q) {
        obs.clear();
        avail.clear();
        for i in 0..e {
            obs.extend_from_slice(&vec.buffers(i).obs);
            avail.extend_from_slice(&vec.buffers(i).avail);
        }
        if spec.n_actions().is_some() {
            act(&obs, &avail, &starts, ActionsMut::Discrete(&mut actions))?;
            vec.step(Actions::Discrete(&actions))?;
        } else {
            act(
                &obs,
                &avail,
                &starts,
                ActionsMut::Continuous(&mut continuous),
            )?;
            vec.step(Actions::Continuous(&continuous))?;
        }
        for i in 0..e {
            let ended = vec.terminal(i);
            starts[i] = ended.is_some();
            if let Some(t) = ended
                && count[i] < quota[i]
            {
                done.add(&t.info, within(&t.info, constrained));
                count[i] += 1;
            }
        }
    }
    Ok(done)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A process alone with all `envs` environments.
    fn alone(envs: usize) -> shares::Sharing<'static> {
        shares::Sharing::new(crate::distributed::world(), envs).unwrap()
    }

    #[test]
    fn greedy_evaluation_depends_on_the_actor() {
        let config: MappoConfig = crate::config::from_table(
            toml::from_str(
                "env = \"smac:3m\"\nout = \"unused\"\ntotal_env_steps = 1\n[eval]\nepisodes = 8\n",
            )
            .unwrap(),
        )
        .unwrap();
        let mut results = Vec::new();
        for seed in [1, 2] {
            let spec = madt_envs::make_env("smac:3m").unwrap().spec().clone();
            let actors = Actors::for_spec(&spec, 16, false, true, |_| seed).unwrap();
            let make = || Ok(madt_envs::make_env("smac:3m")?);
            let e = evaluate_greedy(&actors, None, &spec, &config, &make, &[]).unwrap();
            results.push((e.episodes(), e.return_mean()));
        }
        assert_ne!(results[0], results[1]);
        // Environments of another spec than the training's are refused, not evaluated.
        let spec = madt_envs::make_env("smac:3m").unwrap().spec().clone();
        let actors = Actors::for_spec(&spec, 16, false, true, |_| 1).unwrap();
        let other = || Ok(madt_envs::make_env("smac:8m")?);
        let e = evaluate_greedy(&actors, None, &spec, &config, &other, &[]).unwrap_err();
        assert!(e.to_string().contains("not of the training's spec"), "{e}");
    }

    /// A recurrent update's sequences start from the states the rollout recorded: with them
    /// its ratio starts at 1; from zero states instead (as if the states were misaligned or
    /// lost) it does not, so the ratio check sees the states' alignment.
    #[test]
    fn recurrent_sequences_start_from_the_recorded_states() {
        let text = "env = \"smac:3m\"\nout = \"unused\"\ntotal_env_steps = 1\nenvs = 3\n\
                    rollout_steps = 40\nhidden = 16\n[recurrent]\nchunk_length = 8\n\
                    [ppo]\nepochs = 1\nminibatches = 3\n";
        let config: MappoConfig = crate::config::from_table(toml::from_str(text).unwrap()).unwrap();
        let mut vec = madt_envs::make_vec_env("smac:3m", 3, 4).unwrap();
        let spec = vec.spec().clone();
        let mut learner = Learner::new(&config, &spec, 0, 3).unwrap();
        let mut rollout = Rollout::new(RolloutDims {
            steps: 40,
            envs: 3,
            n_agents: 3,
            obs_dim: spec.obs_dim(),
            critic_dim: spec.state_dim,
            n_actions: spec.n_actions().unwrap(),
            act_dim: 0,
            n_costs: 0,
        });
        let mut memory = Memory::new(&learner, &rollout.dims);
        let mut rng = rand::rngs::StdRng::seed_from_u64(9);
        vec.reset().unwrap();
        // A second rollout: its first steps start from states the first one left.
        for _ in 0..2 {
            rollout::collect(
                &mut vec,
                &mut learner,
                &mut rollout,
                Some(&mut memory),
                &[],
                &mut rng,
                &alone(3),
            )
            .unwrap();
        }
        rollout.compute_advantages(0.99, 0.95).unwrap();
        let adv = madt_ppo::constrained_advantages(&rollout.advantages, &[], &[]).unwrap();
        let ratio_error = |memory: &Memory| {
            let mut learner = Learner::new(&config, &spec, 0, 3).unwrap();
            let mut rng = rand::rngs::StdRng::seed_from_u64(1);
            update::update(
                &mut learner,
                &rollout,
                Some((memory, 8)),
                &adv,
                &config.ppo,
                0.01,
                &mut rng,
                &mut update::Minibatch::default(),
                0,
                &alone(3),
            )
            .unwrap()
            .first_ratio_error
        };
        let recorded = ratio_error(&memory);
        assert!(recorded < 1e-5, "ratio off 1 by {recorded}");
        let mut zeroed = memory.clone();
        zeroed.actor_h0.fill(0.0);
        let lost = ratio_error(&zeroed);
        assert!(lost > 1e-3, "zero states give the same ratio: {lost}");
    }

    /// The log-probabilities the update recomputes on its first minibatch are the ones the
    /// rollout recorded while acting (masks, agent ids and row order aligned): PPO's ratio
    /// starts at exactly 1, with and without a cost critic, with a shared actor and with
    /// actors of their own (MAPPO's joint update and HAPPO's sequential one, where each
    /// agent's first minibatch comes before its own steps).
    #[test]
    fn the_first_minibatch_has_ratio_one() {
        let actors = [
            "",
            "share_actor = false\n",
            "share_actor = false\nsequential_update = true\n",
        ];
        for (lagrangian, actors) in [false, true]
            .into_iter()
            .flat_map(|l| actors.map(|a| (l, a)))
        {
            let mut text = format!(
                "env = \"smac:3m\"\nout = \"unused\"\ntotal_env_steps = 1\nenvs = 3\n\
                 rollout_steps = 40\nhidden = 16\n{actors}[ppo]\nepochs = 1\nminibatches = 2\n",
            );
            if lagrangian {
                text.push_str("[lagrangian]\nbudget = { dangerous_area = 1.0 }\n");
            }
            let config: MappoConfig =
                crate::config::from_table(toml::from_str(&text).unwrap()).unwrap();
            let mut vec = madt_envs::make_vec_env("smac:3m", 3, 4).unwrap();
            let spec = vec.spec().clone();
            let k = usize::from(lagrangian);
            let (n, o, a, sd) = (3, spec.obs_dim(), spec.n_actions().unwrap(), spec.state_dim);
            let mut learner = Learner::new(&config, &spec, k, 3).unwrap();
            let mut rollout = Rollout::new(RolloutDims {
                steps: 40,
                envs: 3,
                n_agents: n,
                obs_dim: o,
                critic_dim: sd,
                n_actions: a,
                act_dim: 0,
                n_costs: k,
            });
            let constrained: Vec<(usize, f32)> = (0..k).map(|j| (j, 1.0)).collect();
            let mut rng = rand::rngs::StdRng::seed_from_u64(9);
            vec.reset().unwrap();
            rollout::collect(
                &mut vec,
                &mut learner,
                &mut rollout,
                None,
                &constrained,
                &mut rng,
                &alone(3),
            )
            .unwrap();
            rollout.compute_advantages(0.99, 0.95).unwrap();
            let adv = madt_ppo::constrained_advantages(
                &rollout.advantages,
                &rollout.cost_advantages,
                &vec![0.5; k],
            )
            .unwrap();
            let stats = update::update(
                &mut learner,
                &rollout,
                None,
                &adv,
                &config.ppo,
                0.01,
                &mut rng,
                &mut update::Minibatch::default(),
                0,
                &alone(3),
            )
            .unwrap();
            assert!(
                stats.first_ratio_error < 1e-5,
                "{actors}: ratio off 1 by {} on the first minibatch",
                stats.first_ratio_error
            );
            assert!(
                stats.kl > 0.0,
                "{actors}: the second minibatch sees the first one's step"
            );
        }
    }
}
