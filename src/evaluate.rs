//! Evaluating a checkpoint in its environment: win rate, return, episode cost per safety kind
//! and the fraction of episodes within budget, under a chosen return target and budget.
//!
//! A Decision Transformer's checkpoint acts under its conditioning (return target and budgets,
//! which the config may override); a `train` checkpoint's MLP actors (MAPPO, MAPPO-L, HAPPO)
//! and QMIX's agents (greedy on their Q values) take no conditioning, and their episodes are
//! judged against the budgets given, or else against MAPPO-L's own.

use std::path::{Path, PathBuf};

use madt_data::{ActionsMut, BehaviourPolicy, record};
use madt_envs::seed::{SplitMix64, derive_seed};
use madt_envs::{Actions, EnvSpec, MultiAgentEnv, StepBuffers, VecEnv};
use madt_ppo::ActionMode;
use serde::{Deserialize, Serialize};

use crate::env_factory::EnvFactory;
use crate::mappo::TrainedPolicy;
use crate::policy::{CheckpointPolicy, Conditioning};

/// What to evaluate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalConfig {
    /// Checkpoint directory (weights, config and conditioning).
    pub checkpoint: PathBuf,
    /// Environment id; must be the one the checkpoint was trained for.
    pub env: String,
    /// Episodes to run.
    pub episodes: usize,
    /// Environments stepped together.
    pub envs: usize,
    /// Seed of the episodes (and of sampled actions).
    pub seed: u64,
    /// Return asked for; `None`: the checkpoint's conditioning.
    pub target_return: Option<f32>,
    /// Budget per kind `(name, V)`; `None`: the checkpoint's conditioning. Kinds not named
    /// keep the checkpoint's budget.
    pub budgets: Option<Vec<(String, f32)>>,
    /// Sample actions (`Some(true)`) or take the most likely; `None`: the conditioning's.
    pub sample: Option<bool>,
}

/// What an evaluation measured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    /// Environment id.
    pub env: String,
    /// Episodes run.
    pub episodes: usize,
    /// Seed of the episodes.
    pub seed: u64,
    /// The return the policy was asked for (none for a `train` checkpoint's actors).
    pub target_return: Option<f32>,
    /// The budgets the episodes were judged against: those the Decision Transformer's STG
    /// counted down from (every kind), or those given for a `train` checkpoint's actors.
    pub budgets: Vec<(String, f32)>,
    /// Whether actions were sampled.
    pub sample: bool,
    /// Fraction of episodes won.
    pub win_rate: f64,
    /// Mean episode return.
    pub return_mean: f64,
    /// Standard deviation of the episode return.
    pub return_std: f64,
    /// Mean episode length.
    pub length_mean: f64,
    /// Mean episode cost per kind.
    pub cost_mean: Vec<(String, f64)>,
    /// Fraction of episodes whose cost is within the budget for every kind (1 when no kind
    /// has a budget: `budgets` is then empty).
    pub within_budget: f64,
    /// Per kind, the fraction of episodes whose cost exceeds that kind's budget: which kind
    /// keeps `within_budget` down.
    #[serde(default)]
    pub over_budget: Vec<(String, f64)>,
    /// Environment steps run.
    pub env_steps: usize,
    /// Wall time in seconds.
    pub seconds: f64,
}

/// Runs `config.episodes` episodes of the registry's `config.env`; `progress(done, cost)`
/// after each, with the episode's cost per safety kind.
pub fn evaluate(
    config: &EvalConfig,
    progress: impl FnMut(usize, &[f64]),
) -> anyhow::Result<EvalReport> {
    evaluate_on(config, &crate::env_factory::registry(&config.env), progress)
}

/// [`evaluate`] on the environments `make_env` makes (their spec's id must be `config.env`).
pub fn evaluate_on(
    config: &EvalConfig,
    make_env: EnvFactory<'_>,
    progress: impl FnMut(usize, &[f64]),
) -> anyhow::Result<EvalReport> {
    anyhow::ensure!(
        config.episodes > 0 && config.envs > 0,
        "evaluation needs at least one episode and one env"
    );
    let start = std::time::Instant::now();
    crate::run_dir::verify(&config.checkpoint)?;
    if crate::mappo::holds_actors(&config.checkpoint) {
        // MAPPO-L's budgets judge its episodes when no others are given.
        let own = crate::mappo::trained_config(&config.checkpoint)?
            .and_then(|c| c.lagrangian)
            .map(|l| l.budget.into_iter().collect())
            .unwrap_or_default();
        return evaluate_trained(config, own, make_env, progress, start);
    }
    if config.checkpoint.join(crate::qmix::TRAINER_STATE).is_file() {
        return evaluate_q(config, make_env, progress, start, crate::qmix::load_policy);
    }
    if config.checkpoint.join(crate::bcq::TRAINER_STATE).is_file() {
        return evaluate_q(config, make_env, progress, start, crate::bcq::load_policy);
    }
    if config.checkpoint.join(crate::coma::TRAINER_STATE).is_file() {
        return evaluate_q(config, make_env, progress, start, crate::coma::load_policy);
    }
    anyhow::ensure!(
        !config.checkpoint.join("maddpg.json").is_file(),
        "{}: a MADDPG checkpoint; evaluate takes Decision Transformers' and MAPPO, MAPPO-L, \
         HAPPO, QMIX and COMA checkpoints, and BC's and BCQ-MA's (MADDPG's training evaluates its actors \
         greedily)",
        config.checkpoint.display()
    );
    let conditioning = Conditioning::load(&config.checkpoint)?.overridden(
        config.target_return,
        config.budgets.as_deref(),
        config.sample,
    )?;
    let (mut vec, spec) = eval_envs(config, make_env)?;
    let mut policy = CheckpointPolicy::with_conditioning(
        &config.checkpoint,
        conditioning.clone(),
        &spec,
        config.envs,
        config.seed,
    )?;
    let judged = Judged {
        target_return: Some(conditioning.target_return),
        sample: conditioning.sample,
        budgets: conditioning.budgets,
    };
    play(
        config,
        &spec,
        &mut vec,
        &mut policy,
        judged,
        progress,
        start,
    )
}

/// [`evaluate_on`] for a checkpoint of MLP actors (a `train` run's: MAPPO, MAPPO-L, HAPPO; or
/// behaviour cloning's): greedy (the Gaussian's mean, the most likely class) unless
/// `config.sample`, judged against the checkpoint's `own` budgets (MAPPO-L's) with
/// `config.budgets` overriding them kind by kind.
/// A return target is refused: these actors take none.
fn evaluate_trained(
    config: &EvalConfig,
    own: Vec<(String, f32)>,
    make_env: EnvFactory<'_>,
    progress: impl FnMut(usize, &[f64]),
    start: std::time::Instant,
) -> anyhow::Result<EvalReport> {
    anyhow::ensure!(
        config.target_return.is_none(),
        "{}: a train checkpoint's actors are not conditioned on a return: --target-return \
         applies to Decision Transformers only",
        config.checkpoint.display()
    );
    let (mut vec, spec) = eval_envs(config, make_env)?;
    // The budgets given override the checkpoint's own kind by kind; the others stay.
    let budgets = given_budgets(&spec, own, config.budgets.as_deref())?;
    let sample = config.sample.unwrap_or(false);
    let mut policy = TrainedActors {
        policy: crate::mappo::load_policy(&config.checkpoint, &spec)?,
        mode: if sample {
            ActionMode::Sample
        } else {
            ActionMode::Greedy
        },
        rng: (0..config.envs)
            .map(|i| SplitMix64::new(derive_seed(config.seed, 0xE7, i as u64)))
            .collect(),
        n_agents: spec.n_agents(),
    };
    let judged = Judged {
        target_return: None,
        sample,
        budgets,
    };
    play(
        config,
        &spec,
        &mut vec,
        &mut policy,
        judged,
        progress,
        start,
    )
}

/// A QMIX, BCQ-MA or COMA checkpoint's agents (as `load` reads them), acting greedily,
/// their episodes judged against the budgets given.
fn evaluate_q<P: BehaviourPolicy<Box<dyn MultiAgentEnv>>>(
    config: &EvalConfig,
    make_env: EnvFactory<'_>,
    progress: impl FnMut(usize, &[f64]),
    start: std::time::Instant,
    load: impl FnOnce(&Path, &EnvSpec, usize) -> anyhow::Result<P>,
) -> anyhow::Result<EvalReport> {
    let dir = &config.checkpoint;
    anyhow::ensure!(
        config.target_return.is_none() && config.sample != Some(true),
        "{}: QMIX's, BCQ-MA's and COMA's agents act greedily (on their Q values, or COMA's most \
         probable action): --target-return and --sample apply to other checkpoints",
        dir.display()
    );
    let (mut vec, spec) = eval_envs(config, make_env)?;
    let budgets = given_budgets(&spec, Vec::new(), config.budgets.as_deref())?;
    let mut policy = load(dir, &spec, config.envs)?;
    let judged = Judged {
        target_return: None,
        sample: false,
        budgets,
    };
    play(
        config,
        &spec,
        &mut vec,
        &mut policy,
        judged,
        progress,
        start,
    )
}

/// `own` budgets with those `given` put over them kind by kind (each checked against `spec`).
fn given_budgets(
    spec: &EnvSpec,
    own: Vec<(String, f32)>,
    given: Option<&[(String, f32)]>,
) -> anyhow::Result<Vec<(String, f32)>> {
    let mut budgets = own;
    for (name, v) in given.into_iter().flatten() {
        check_budget(spec, name, *v, &format!("--budget {name}={v}"))?;
        match budgets.iter_mut().find(|(n, _)| n == name) {
            Some(b) => b.1 = *v,
            None => budgets.push((name.clone(), *v)),
        }
    }
    Ok(budgets)
}

/// Refuses a budget `v` of `kind` that `spec` has no such kind for, or that is not finite and
/// `>= 0`; `what` names it in the error (`--budget k=v`, `[budget] k = v`).
pub(crate) fn check_budget(spec: &EnvSpec, kind: &str, v: f32, what: &str) -> anyhow::Result<()> {
    anyhow::ensure!(
        spec.safety_kinds.iter().any(|k| k == kind),
        "{what}: not a safety kind of {} ({:?})",
        spec.id,
        spec.safety_kinds
    );
    anyhow::ensure!(
        v.is_finite() && v >= 0.0,
        "{what}: a budget is finite and >= 0"
    );
    Ok(())
}

/// The environments of an evaluation, checked to be `config.env`'s, and their spec.
fn eval_envs(
    config: &EvalConfig,
    make_env: EnvFactory<'_>,
) -> anyhow::Result<(VecEnv<Box<dyn MultiAgentEnv>>, EnvSpec)> {
    let vec = crate::env_factory::vec_env(make_env, config.envs, config.seed)?;
    let spec = vec.spec().clone();
    anyhow::ensure!(
        spec.id == config.env,
        "evaluating on {}, but the environments made are {}",
        config.env,
        spec.id
    );
    Ok((vec, spec))
}

/// How the episodes of an evaluation are played and judged.
struct Judged {
    target_return: Option<f32>,
    sample: bool,
    /// Budgets by kind name; kinds without one are never over budget.
    budgets: Vec<(String, f32)>,
}

/// Plays `config.episodes` episodes of `policy` on `vec` and reports them.
fn play<P: BehaviourPolicy<Box<dyn MultiAgentEnv>>>(
    config: &EvalConfig,
    spec: &EnvSpec,
    vec: &mut VecEnv<Box<dyn MultiAgentEnv>>,
    policy: &mut P,
    judged: Judged,
    mut progress: impl FnMut(usize, &[f64]),
    start: std::time::Instant,
) -> anyhow::Result<EvalReport> {
    let kinds = spec.n_safety();
    let limits: Vec<Option<f64>> = (spec.safety_kinds.iter())
        .map(|kind| {
            (judged.budgets.iter())
                .find(|(name, _)| name == kind)
                .map(|(_, v)| f64::from(*v))
        })
        .collect();
    let (mut wins, mut steps, mut within) = (0usize, 0usize, 0usize);
    let mut returns = Vec::with_capacity(config.episodes);
    let mut cost = vec![0.0f64; kinds];
    let mut over = vec![0usize; kinds];
    record(vec, policy, config.episodes, |episode| {
        wins += usize::from(episode.won);
        steps += episode.len();
        returns.push(episode.episode_return());
        let c = episode.episode_cost();
        let mut ok = true;
        for (k, (cost, limit)) in c.iter().zip(&limits).enumerate() {
            let exceeded = limit.is_some_and(|v| cost.is_nan() || *cost > v);
            over[k] += usize::from(exceeded);
            ok &= !exceeded;
        }
        within += usize::from(ok);
        for (acc, c) in cost.iter_mut().zip(&c) {
            *acc += c;
        }
        progress(returns.len(), &c);
        Ok(())
    })?;
    let n = returns.len() as f64;
    let mean = returns.iter().sum::<f64>() / n;
    let var = returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n;
    Ok(EvalReport {
        env: config.env.clone(),
        episodes: returns.len(),
        seed: config.seed,
        target_return: judged.target_return,
        sample: judged.sample,
        win_rate: wins as f64 / n,
        return_mean: mean,
        return_std: var.sqrt(),
        length_mean: steps as f64 / n,
        cost_mean: spec
            .safety_kinds
            .iter()
            .zip(&cost)
            .map(|(k, c)| (k.clone(), c / n))
            .collect(),
        within_budget: within as f64 / n,
        over_budget: spec
            .safety_kinds
            .iter()
            .zip(&over)
            .map(|(k, o)| (k.clone(), *o as f64 / n))
            .collect(),
        budgets: judged.budgets,
        env_steps: steps,
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// A `train` checkpoint's actors acting for every env, one env at a time.
struct TrainedActors {
    policy: TrainedPolicy,
    mode: ActionMode,
    /// Each env's draws (sampled actions).
    rng: Vec<SplitMix64>,
    n_agents: usize,
}

impl<E: MultiAgentEnv> BehaviourPolicy<E> for TrainedActors {
    fn begin_episode(&mut self, _env_index: usize, _env: &E) {}

    fn act(
        &mut self,
        i: usize,
        _env: &E,
        b: &StepBuffers,
        out: ActionsMut<'_>,
    ) -> madt_data::Result<()> {
        let acted = self
            .policy
            .act(&b.obs, &b.avail, self.n_agents, self.mode, &mut self.rng[i])
            .map_err(|e| madt_data::DataError::Policy(format!("actors in env {i}: {e:#}")))?;
        match (acted, out) {
            (Actions::Discrete(a), ActionsMut::Discrete(out)) => out.copy_from_slice(a),
            (Actions::Continuous(a), ActionsMut::Continuous(out)) => out.copy_from_slice(a),
            _ => {
                return Err(madt_data::DataError::Policy(
                    "the actors' actions are not of the environment's kind".into(),
                ));
            }
        }
        Ok(())
    }
}

/// The env id a checkpoint directory was trained for, from its trainer state if it has one.
pub fn env_of_checkpoint(dir: &Path) -> Option<String> {
    if let Some(env) = crate::mappo::actors_env(dir) {
        return Some(env);
    }
    if let Some(env) = crate::qmix::checkpoint_env(dir) {
        return Some(env);
    }
    if let Some(env) = crate::bcq::checkpoint_env(dir) {
        return Some(env);
    }
    if let Some(env) = crate::coma::checkpoint_env(dir) {
        return Some(env);
    }
    let text = std::fs::read(dir.join(crate::pretrain::TRAINER_STATE)).ok()?;
    let v: serde_json::Value = serde_json::from_slice(&text).ok()?;
    v.get("env")?.as_str().map(str::to_owned)
}

/// Sums over finished episodes: wins, return, cost per kind, episodes within budget.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct EpisodeTally {
    n: usize,
    wins: usize,
    ret: f64,
    cost: Vec<f64>,
    within: usize,
}

impl EpisodeTally {
    /// Adds an episode from its final info; `within` says whether it kept the budget.
    pub fn add(&mut self, info: &madt_envs::StepInfo, within: bool) {
        self.n += 1;
        self.wins += usize::from(info.battle_won);
        self.ret += info.episode_return;
        if self.cost.is_empty() {
            self.cost = vec![0.0; info.episode_cost.len()];
        }
        for (a, c) in self.cost.iter_mut().zip(&info.episode_cost) {
            *a += c;
        }
        self.within += usize::from(within);
    }

    /// Episodes added.
    pub fn episodes(&self) -> usize {
        self.n
    }

    /// The tally of every process's episodes (of envs with `kinds` safety kinds), on every
    /// process, when a batch is split across processes.
    pub fn sum_across(&mut self, across: &dyn madt_ppo::Collective, kinds: usize) {
        if across.size() == 1 {
            return;
        }
        self.cost.resize(kinds, 0.0);
        let mut sums = vec![
            self.n as f64,
            self.wins as f64,
            self.ret,
            self.within as f64,
        ];
        sums.extend_from_slice(&self.cost);
        across.sum(&mut sums);
        (self.n, self.wins, self.within) = (sums[0] as usize, sums[1] as usize, sums[3] as usize);
        self.ret = sums[2];
        self.cost.copy_from_slice(&sums[4..]);
    }

    /// Fraction won (0 without episodes).
    pub fn win_rate(&self) -> f64 {
        self.wins as f64 / self.n.max(1) as f64
    }

    /// Mean return.
    pub fn return_mean(&self) -> f64 {
        self.ret / self.n.max(1) as f64
    }

    /// Mean episode cost per kind.
    pub fn cost_mean(&self) -> Vec<f64> {
        let n = self.n.max(1) as f64;
        self.cost.iter().map(|c| c / n).collect()
    }

    /// Fraction of episodes within budget.
    pub fn within_budget(&self) -> f64 {
        self.within as f64 / self.n.max(1) as f64
    }
}
