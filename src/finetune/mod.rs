//! The online stage of SO2-MADT (Algorithm 3): PPO fine-tuning of a pre-trained Decision
//! Transformer, written top to bottom.
//!
//! Each iteration: every environment plays `episodes_per_env` whole episodes with the DT as
//! the actor (sampled actions, RTG and STG counted down from the observed reward and
//! violations every step); a centralised critic `V_phi(s_t, STG_t)` gives GAE advantages; the
//! PPO surrogate of each agent is weighted by its APM credit `N alpha_t^n` (eq. 5, mean 1);
//! a KL anchor to the frozen pre-trained policy, decaying linearly, and a critic warm-up with
//! the actor frozen guard against the offline-to-online dip. With `[lagrangian]`, the cost
//! enters the loss as in PPO-Lagrangian: a cost critic `V_c(s_t, STG_t)` per constraint (per
//! constrained kind, or one `joint` constraint), cost GAE, and the combined advantage
//! `(A_r - sum_k lambda_k A_c,k) / (1 + sum_k lambda_k)` with multipliers that rise while the
//! mean episode cost exceeds `bound_scale * budget` (the budget the checkpoint is conditioned
//! on), or, as a chance constraint (`over_budget_rate`), while more episodes than the rate
//! exceed the budget, the cost critics then learning the cost beyond the bound. The
//! multipliers measure the iteration's sampled episodes or, with `greedy_episodes`, greedy
//! episodes of the same policy; with `anchor_per_lambda` they also hold the KL anchor up
//! while the constraint is violated, toward the pre-trained policy or, with
//! `anchor_to_feasible`, the last policy that met it. The agents' acting order is
//! fixed within an episode (so the training windows see the order the actions were taken in)
//! and updated between episodes from the running APM contributions.
//!
//! Discrete actions come from the masked categorical, continuous ones from the Gaussian head:
//! drawn unbounded, clamped to the box for the env and the model's action tokens, and scored
//! as drawn by the log-probability the update recomputes (`step_policy`), so PPO's ratio
//! starts at 1 with either.
//!
//! Iterations start from freshly seeded episodes, so a run resumed from its checkpoint (taken
//! after every iteration) continues exactly as an uninterrupted one.

mod critic;
mod step_policy;

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use candle_core::{D, DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use madt_credit::{AgentOrder, JointLayout, alpha_last_step};
use madt_data::{Batch, EpisodeDims};
use madt_envs::seed::{SplitMix64, derive_seed};
use madt_envs::{Actions, MultiAgentEnv, StepBuffers};
use madt_model::{
    ActionKind, AdamW, AdamWConfig, AgentMode, DecisionTransformer, Kernels, load_checkpoint,
    masked_logits, save_checkpoint,
};
use madt_ppo::{Critic, Segment, clipped_surrogate, constrained_advantages, gae};
use madt_safety::{LagrangeMultiplier, MultiplierConfig, SafetySpec, in_budget_units};
use serde::{Deserialize, Serialize};

use self::critic::{ValueMlp, init_value_mlps, value_mlp};
use self::step_policy::StepPolicy;
use crate::env_factory::EnvFactory;
use crate::evaluate::{EpisodeTally, EvalConfig, EvalReport, evaluate_on};
use crate::policy::{CONDITIONING, Conditioning, DtActor, task_of};
use crate::pretrain::BatchTensors;

/// The cost critics' weights in a fine-tuning checkpoint (one MLP per constraint, under the
/// constrained kind's name, or `over_budget` for the joint one).
const COST_CRITICS: &str = "cost-critics.safetensors";

/// The anchor's reference policy in a fine-tuning checkpoint, with `anchor_to_feasible`.
const ANCHOR_REFERENCE: &str = "anchor-reference.safetensors";

/// Fine-tuning settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FinetuneConfig {
    /// The pre-trained checkpoint (from `so2-madt pretrain`).
    pub checkpoint: PathBuf,
    /// Run directory: `config.json`, `metrics.jsonl`, `checkpoint/`.
    pub out: PathBuf,
    /// Seed of the episodes, the sampled actions and the critic's weights.
    #[serde(default)]
    pub seed: u64,
    /// PPO iterations.
    pub iterations: u64,
    /// Environments per iteration.
    #[serde(default = "default_envs")]
    pub envs: usize,
    /// Whole episodes each environment plays per iteration.
    #[serde(default = "default_episodes")]
    pub episodes_per_env: usize,
    /// Hidden width of the critic.
    #[serde(default = "default_hidden")]
    pub hidden: usize,
    /// PPO and the guards.
    #[serde(default)]
    pub ppo: FinetunePpo,
    /// Greedy evaluation.
    #[serde(default)]
    pub eval: FinetuneEval,
    /// The cost term: PPO-Lagrangian against the conditioned budgets (absent: reward only).
    #[serde(default)]
    pub lagrangian: Option<FinetuneLagrangian>,
}

/// Keeps the fine-tuned policy within the budgets it is conditioned on: per constraint (each
/// constrained kind, or one `joint` constraint) a cost critic `V_c(s, STG)`, cost advantages
/// (standardised, like the reward's), and a Lagrange multiplier updated on the gap between
/// the mean episode cost and the bound, both divided by the kind's budget (or, as a chance
/// constraint, on the fraction of episodes over budget).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FinetuneLagrangian {
    /// Constrained safety kinds (empty: every kind of the budget).
    pub kinds: Vec<String>,
    /// The bound is `bound_scale * budget`: below 1 aims the mean under the budget so that
    /// most episodes, not only the average one, stay within it.
    pub bound_scale: f64,
    /// The multipliers' rule.
    pub multiplier: MultiplierConfig,
    /// `None`: constrain the mean episode cost to the bound. `Some(r)`: a chance constraint,
    /// at most a fraction `r` of episodes over budget: each step's cost counts only for the
    /// part of it beyond the bound ([`madt_safety::overrun`]: their sum is `(C - bound)+`,
    /// which bounds the fraction over budget), and each kind's multiplier follows the
    /// iteration's fraction of episodes over that kind's budget against `r`.
    pub over_budget_rate: Option<f64>,
    /// With `over_budget_rate`: one constraint on the fraction of episodes over *any* of the
    /// constrained kinds' budgets (with every kind constrained, what `within_budget` counts)
    /// instead of one per kind. Its step cost is the sum over the kinds of their overrun in
    /// units of each kind's budget (a zero budget: in units of the cost), with one cost critic
    /// and one multiplier: per-kind rates of `r` each let the joint rate reach `K r`.
    pub joint: bool,
    /// `0`: the multipliers follow the iteration's sampled episodes. `N > 0`: they follow `N`
    /// greedy episodes of the same policy, freshly seeded each iteration and not trained on,
    /// so that the constraint holds the policy that is deployed: sampling overstates its
    /// costs (on 2s3z the pre-trained greedy policy keeps the budget in 0.98 of 200 episodes,
    /// its sampled actions in 0.83 of 96), and a constraint the sampled policy cannot meet
    /// only winds its multipliers up. Mean and chance constraints alike.
    pub greedy_episodes: usize,
    /// The KL anchor's coefficient is at least this times the sum of the multipliers: while
    /// the constraint is violated the policy is also pulled back toward the pre-trained one,
    /// whose costs the offline stage fitted to the budget, a dense signal where the cost
    /// advantages are sparse and noisy (`0`: the anchor follows its schedule only).
    pub anchor_per_lambda: f64,
    /// The anchor pulls toward the last feasible policy (the pre-trained one until then)
    /// instead of the pre-trained one, so that a correction returns to the last policy known
    /// to keep the budget rather than to where fine-tuning started, keeping what was learned
    /// since. Feasible: every constraint met by the measured episodes, and every multiplier
    /// back at 0 after its update, so that one lucky draw of episodes does not count.
    pub anchor_to_feasible: bool,
}

impl Default for FinetuneLagrangian {
    fn default() -> Self {
        Self {
            kinds: Vec::new(),
            bound_scale: 1.0,
            // On gaps in units of the budget: 30 % over the bound raises lambda by 0.3.
            multiplier: MultiplierConfig::gradient_ascent(0.0, 1.0),
            over_budget_rate: None,
            joint: false,
            greedy_episodes: 0,
            anchor_per_lambda: 0.0,
            anchor_to_feasible: false,
        }
    }
}

/// One constrained quantity of the cost term, with a cost critic and a multiplier of its own.
#[derive(Debug, Clone, PartialEq)]
struct Constraint {
    /// The cost critic's name in `cost-critics.safetensors`.
    name: String,
    /// The kinds it covers (one, unless joint).
    kinds: Vec<ConstrainedKind>,
}

#[derive(Debug, Clone, PartialEq)]
struct ConstrainedKind {
    /// Index among the env's safety kinds.
    kind: usize,
    /// The budget `V` the checkpoint is conditioned on.
    budget: f64,
    /// `bound_scale * V`.
    bound: f64,
    /// The kind's weight in the constraint's step cost.
    weight: f32,
}

impl Constraint {
    /// The constraint's cost at each step of one episode, from its violations `[T, S]`: the
    /// weighted sum of its kinds' costs, under a chance constraint of their overruns beyond
    /// the bound.
    fn step_costs(&self, violations: &[f32], n_safety: usize, chance: bool) -> Vec<f32> {
        let mut total = vec![0.0f32; violations.len() / n_safety.max(1)];
        for k in &self.kinds {
            let costs: Vec<f32> = violations
                .iter()
                .skip(k.kind)
                .step_by(n_safety)
                .copied()
                .collect();
            let costs = if chance {
                madt_safety::overrun(&costs, k.bound as f32)
            } else {
                costs
            };
            for (t, c) in total.iter_mut().zip(costs) {
                *t += k.weight * c;
            }
        }
        total
    }

    /// What the multiplier follows, and its target, from episodes' costs per kind: under a
    /// chance constraint with rate `r` the fraction of episodes over any of the kinds' budgets
    /// (NaN counts as over) against `r`; otherwise the mean cost against the bound, both in
    /// units of the budget, so that one multiplier setting suits kinds whose costs differ by
    /// orders of magnitude (a few lost units against tens of hazard steps).
    fn measure(&self, episode_costs: &[Vec<f64>], rate: Option<f64>) -> (f64, f64) {
        let n = episode_costs.len().max(1) as f64;
        match rate {
            Some(rate) => {
                let over = episode_costs.iter().filter(|c| {
                    (self.kinds.iter()).any(|k| c[k.kind].is_nan() || c[k.kind] > k.budget)
                });
                (over.count() as f64 / n, rate)
            }
            None => {
                // One kind per constraint: `joint` needs the chance constraint.
                let k = &self.kinds[0];
                let mean = episode_costs.iter().map(|c| c[k.kind]).sum::<f64>() / n;
                (
                    in_budget_units(mean, k.budget),
                    in_budget_units(k.bound, k.budget),
                )
            }
        }
    }
}

fn default_envs() -> usize {
    8
}
fn default_episodes() -> usize {
    1
}
fn default_hidden() -> usize {
    64
}

/// PPO's hyperparameters and the offline-to-online guards.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FinetunePpo {
    /// Discount `gamma`.
    pub gamma: f32,
    /// GAE's `lambda`.
    pub gae_lambda: f32,
    /// Surrogate clip `epsilon`.
    pub clip: f64,
    /// Entropy bonus coefficient.
    pub entropy_coef: f64,
    /// Continuous actions: the policy fine-tuned is the pre-trained Gaussian head with its
    /// standard deviation times this, in the rollouts, the update's log-probabilities and the
    /// anchor's KL alike (the policy trained is the one that acts; greedy episodes take the
    /// mean either way). Below 1 the sampled episodes run closer to the greedy policy that is
    /// deployed, so that their costs, and the cost advantages taken on them, are the deployed
    /// policy's: on HalfCheetah the exploration noise slows the cheetah below the velocity
    /// threshold. `1`: the head as pre-trained; discrete actions accept only 1.
    pub action_std_scale: f64,
    /// PPO epochs per iteration.
    pub epochs: usize,
    /// Windows per minibatch.
    pub minibatch_size: usize,
    /// Actor (DT) learning rate.
    pub actor_lr: f64,
    /// Critic learning rate.
    pub critic_lr: f64,
    /// Global gradient-norm clip.
    pub max_grad_norm: f64,
    /// Iterations that train the critic only, the actor frozen.
    pub critic_warmup_iterations: u64,
    /// Initial coefficient of `KL(pi || pi_pretrained)`.
    pub anchor_coef: f64,
    /// The anchor decays linearly to 0 over this many actor iterations.
    pub anchor_decay_iterations: u64,
    /// Weight each agent's surrogate by its APM credit `N alpha` (eq. 5).
    pub apm_weights: bool,
}

impl Default for FinetunePpo {
    fn default() -> Self {
        Self {
            gamma: 0.99,
            gae_lambda: 0.95,
            clip: 0.2,
            entropy_coef: 0.0,
            action_std_scale: 1.0,
            epochs: 2,
            minibatch_size: 64,
            actor_lr: 1e-5,
            critic_lr: 5e-4,
            max_grad_norm: 1.0,
            critic_warmup_iterations: 2,
            anchor_coef: 0.5,
            anchor_decay_iterations: 10,
            apm_weights: true,
        }
    }
}

/// Greedy evaluation between iterations.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FinetuneEval {
    /// Episodes per evaluation.
    pub episodes: usize,
    /// Evaluate after every this many iterations (and before the first, and at the end).
    pub every_iterations: u64,
    /// Seed of the evaluation episodes.
    pub seed: u64,
}

impl Default for FinetuneEval {
    fn default() -> Self {
        Self {
            episodes: 32,
            every_iterations: 1,
            seed: 1_000_000,
        }
    }
}

/// One `metrics.jsonl` line.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FinetuneMetrics {
    /// `"train"` (the iteration's sampled episodes) or `"eval"` (greedy).
    pub kind: String,
    /// Iterations done.
    pub iteration: u64,
    /// Environment steps so far.
    pub env_steps: u64,
    /// Episodes behind the figures.
    pub episodes: usize,
    /// Fraction won.
    pub win_rate: f64,
    /// Mean return.
    pub return_mean: f64,
    /// Mean episode cost per kind.
    pub cost_mean: Vec<f64>,
    /// Fraction of episodes within every budget.
    pub within_budget: f64,
    /// The anchor's coefficient this iteration.
    pub anchor_coef: f64,
    /// Mean KL to the anchor's reference policy over the iteration's actor minibatches (train
    /// lines whose loss has the anchor's term; `None` where its coefficient is 0, which skips
    /// the reference policy's pass).
    pub kl_to_pretrained: Option<f64>,
    /// The Lagrange multipliers after this iteration's update, per constraint.
    #[serde(default)]
    pub lambda: Vec<f64>,
    /// The iteration whose policy the anchor pulls toward (0: the pre-trained one).
    #[serde(default)]
    pub anchor_reference: u64,
    /// What each multiplier was updated on (train lines): the fraction of the measured
    /// episodes over the constraint's budgets, or their mean cost in units of the budget;
    /// with `greedy_episodes`, of the greedy episodes, which the other fields do not describe.
    #[serde(default)]
    pub constraint: Vec<f64>,
    /// `max |rho - 1|` of PPO's ratio on the iteration's first actor minibatch, before any
    /// step (train lines that train the actor): 0 to rounding when the update's windows
    /// recompute the log-probabilities the decoder acted with.
    #[serde(default)]
    pub first_ratio_error: Option<f64>,
}

/// Where a run stands, saved with its checkpoint.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct FinetuneState {
    env: String,
    iteration: u64,
    env_steps: u64,
    contributions: Vec<f32>,
    /// Optimiser steps of the actor and the critic.
    steps: (u64, u64),
    /// The Lagrange multipliers (one per constraint, kinds in the env's order).
    #[serde(default)]
    multipliers: Vec<LagrangeMultiplier>,
    /// The iteration whose policy the anchor pulls toward.
    #[serde(default)]
    anchor_reference: u64,
    config: FinetuneConfig,
}

/// A finished run.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FinetuneSummary {
    /// Run directory.
    pub out: PathBuf,
    /// Iterations done.
    pub iterations: u64,
    /// Environment steps done.
    pub env_steps: u64,
    /// Greedy evaluation of the pre-trained checkpoint.
    pub before: Option<EvalReport>,
    /// Greedy evaluation after the last iteration.
    pub after: Option<EvalReport>,
    /// Wall time, seconds.
    pub seconds: f64,
    /// Of which playing the iterations' episodes (acting and stepping).
    #[serde(default)]
    pub rollout_seconds: f64,
    /// Of which the updates (values, GAE, multipliers, every PPO epoch), without saving and
    /// evaluating.
    #[serde(default)]
    pub update_seconds: f64,
}

/// One recorded episode, steps in time order, agents by id.
#[derive(Debug, Default, Clone)]
struct Played {
    order: Vec<usize>,
    obs: Vec<f32>,
    state_stg: Vec<f32>,
    avail: Vec<u8>,
    /// Discrete actions `[T, N]`.
    actions: Vec<u32>,
    /// Continuous actions `[T, N * dim]` as the env took them (clamped to the box), which the
    /// model's action tokens read.
    continuous: Vec<f32>,
    /// The same as drawn, before the clamp, which `log_probs` scores.
    sampled: Vec<f32>,
    log_probs: Vec<f32>,
    rtg: Vec<f32>,
    stg: Vec<f32>,
    rewards: Vec<f32>,
    /// Violations per step, `[T, S]`.
    costs: Vec<f32>,
    terminated: bool,
    final_state_stg: Vec<f32>,
    info: madt_envs::StepInfo,
}

impl Played {
    fn len(&self) -> usize {
        self.rewards.len()
    }
}

/// The trainer state of a fine-tuning checkpoint.
const FINETUNE_STATE: &str = "finetune.json";

/// The running APM contributions a fine-tuning checkpoint in `dir` acted with (`None` for
/// another kind of checkpoint), so that evaluating it orders its agents as training did.
pub fn saved_contributions(dir: &Path) -> anyhow::Result<Option<Vec<f32>>> {
    let path = dir.join(FINETUNE_STATE);
    if !path.exists() {
        return Ok(None);
    }
    let state: FinetuneState = serde_json::from_slice(&std::fs::read(&path)?)
        .with_context(|| format!("{}: not a fine-tuning state", path.display()))?;
    Ok(Some(state.contributions))
}

/// The env id the pre-trained checkpoint in `dir` was trained for.
pub(crate) fn pretrained_env(dir: &Path) -> anyhow::Result<String> {
    crate::evaluate::env_of_checkpoint(dir).with_context(|| {
        format!(
            "{}: not a pre-training checkpoint (no trainer state)",
            dir.display()
        )
    })
}

/// Runs (or with `resume`, continues) fine-tuning.
pub fn finetune(
    config: &FinetuneConfig,
    resume: bool,
    progress: &indicatif::ProgressBar,
) -> anyhow::Result<FinetuneSummary> {
    let env = pretrained_env(&config.checkpoint)?;
    finetune_on(
        config,
        resume,
        progress,
        &crate::env_factory::registry(&env),
    )
}

/// [`finetune`] on the environments `make_env` makes (their spec's id must be the one the
/// checkpoint was pre-trained for).
pub fn finetune_on(
    config: &FinetuneConfig,
    resume: bool,
    progress: &indicatif::ProgressBar,
    make_env: EnvFactory<'_>,
) -> anyhow::Result<FinetuneSummary> {
    finetune_until(config, resume, progress, make_env, u64::MAX)
}

/// [`finetune_on`], stopping after the first iteration that reaches `max_env_steps` (for
/// benchmarks: their iteration count is not known before the episodes are played).
pub(crate) fn finetune_until(
    config: &FinetuneConfig,
    resume: bool,
    progress: &indicatif::ProgressBar,
    make_env: EnvFactory<'_>,
    max_env_steps: u64,
) -> anyhow::Result<FinetuneSummary> {
    let started = std::time::Instant::now();
    let device = Device::Cpu;
    let p = &config.ppo;
    anyhow::ensure!(
        config.envs > 0 && config.episodes_per_env > 0,
        "envs and episodes_per_env must be > 0"
    );
    anyhow::ensure!(
        p.epochs > 0 && p.minibatch_size > 0,
        "ppo.epochs and ppo.minibatch_size must be > 0"
    );
    anyhow::ensure!(
        p.anchor_coef >= 0.0 && p.anchor_coef.is_finite(),
        "ppo.anchor_coef must be >= 0, got {}",
        p.anchor_coef
    );
    anyhow::ensure!(
        p.action_std_scale > 0.0 && p.action_std_scale.is_finite(),
        "ppo.action_std_scale must be > 0, got {}",
        p.action_std_scale
    );
    let ckpt = config.out.join("checkpoint");
    std::fs::create_dir_all(&config.out)?;
    crate::run_dir::recover(&ckpt)?;
    let resume = resume && crate::run_dir::resume_from(&config.out, &ckpt, config, "finetune")?;

    // The pre-trained policy, its conditioning and env.
    let source = if resume {
        ckpt.clone()
    } else {
        config.checkpoint.clone()
    };
    if !resume && ckpt.exists() {
        bail!(
            "{} already holds a run: pass --resume, or choose another `out`",
            config.out.display()
        );
    }
    crate::run_dir::verify(&config.checkpoint)?;
    if resume {
        crate::run_dir::verify(&ckpt)?;
    }
    let conditioning = Conditioning::load(&config.checkpoint)?;
    let env_id = pretrained_env(&config.checkpoint)?;
    let mut envs: Vec<Box<dyn MultiAgentEnv>> = (0..config.envs)
        .map(|_| make_env())
        .collect::<anyhow::Result<_>>()?;
    let spec = envs[0].spec().clone();
    anyhow::ensure!(
        spec.id == env_id,
        "{} was pre-trained on {env_id}, but the environments made are {}",
        config.checkpoint.display(),
        spec.id
    );
    crate::run_dir::check_env(&config.checkpoint, &spec)?;
    if resume {
        crate::run_dir::check_env(&ckpt, &spec)?;
    }
    let task = task_of(&spec)?;
    let (discrete, action_dim) = match task.action {
        ActionKind::Discrete { n } => (true, n),
        ActionKind::Continuous { dim } => (false, spec.n_agents() * dim),
    };
    anyhow::ensure!(
        !discrete || p.action_std_scale == 1.0,
        "ppo.action_std_scale scales a Gaussian head's standard deviation: {} has discrete \
         actions (got {})",
        spec.id,
        p.action_std_scale
    );
    // The actor's shift to the bit (`DtActor::with_std_scale`), so that the ratio starts at 1.
    let log_std_shift = (p.action_std_scale as f32).ln();
    let (model, varmap) = load_checkpoint(&source, Some(&task), &device)?;
    let (reference, mut reference_vars) =
        load_checkpoint(&config.checkpoint, Some(&task), &device)?;
    let anchor_to_feasible = config
        .lagrangian
        .as_ref()
        .is_some_and(|l| l.anchor_to_feasible);
    let mut anchor_reference = 0u64;
    anyhow::ensure!(
        model.config().agent_mode == AgentMode::Joint || !p.apm_weights,
        "ppo.apm_weights needs a joint-mode model; an independent one (the MADT ablation, \
         fine-tuned as MADT online) runs with --set ppo.apm_weights=false"
    );
    let budget = SafetySpec::new(conditioning.budgets.iter().cloned())?;
    let (n, o, s) = (spec.n_agents(), spec.obs_dim(), spec.n_safety());
    let critic_dim = spec.state_dim + s;
    let mut critic_vars = VarMap::new();
    let critic = value_mlp(
        critic_dim,
        config.hidden,
        VarBuilder::from_varmap(&critic_vars, DType::F32, &device),
    )?;
    let adam = |clip: f64| AdamWConfig {
        weight_decay: 0.0,
        max_grad_norm: Some(clip),
        ..AdamWConfig::default()
    };
    let mut actor_opt = AdamW::new(model.param_groups(&varmap), adam(p.max_grad_norm))?;
    // The cost term: constrained kinds (env order) with their bounds, grouped into constraints
    // (one per kind, or one joint), a critic and a multiplier each.
    let constraints: Vec<Constraint> = match &config.lagrangian {
        Some(l) => {
            for kind in &l.kinds {
                anyhow::ensure!(
                    spec.safety_kinds.contains(kind),
                    "lagrangian.kinds: `{kind}` is not a safety kind of {} ({:?})",
                    spec.id,
                    spec.safety_kinds
                );
            }
            anyhow::ensure!(
                l.bound_scale > 0.0 && l.bound_scale.is_finite(),
                "lagrangian.bound_scale must be > 0"
            );
            anyhow::ensure!(
                l.over_budget_rate.is_none_or(|r| (0.0..1.0).contains(&r)),
                "lagrangian.over_budget_rate must be in [0, 1), got {:?}",
                l.over_budget_rate
            );
            anyhow::ensure!(
                l.anchor_per_lambda >= 0.0 && l.anchor_per_lambda.is_finite(),
                "lagrangian.anchor_per_lambda must be >= 0"
            );
            anyhow::ensure!(
                !l.joint || l.over_budget_rate.is_some(),
                "lagrangian.joint is a chance constraint: it needs over_budget_rate"
            );
            let kinds: Vec<ConstrainedKind> = conditioning
                .budgets
                .iter()
                .enumerate()
                .filter(|(_, (kind, _))| l.kinds.is_empty() || l.kinds.contains(kind))
                .map(|(kind, (_, v))| ConstrainedKind {
                    kind,
                    budget: f64::from(*v),
                    bound: l.bound_scale * f64::from(*v),
                    // Jointly, overruns in units of their budget, so that no kind dominates by
                    // its scale.
                    weight: if l.joint && *v > 0.0 { 1.0 / v } else { 1.0 },
                })
                .collect();
            if !l.joint {
                kinds
                    .into_iter()
                    .map(|k| Constraint {
                        name: conditioning.budgets[k.kind].0.clone(),
                        kinds: vec![k],
                    })
                    .collect()
            } else if kinds.is_empty() {
                Vec::new()
            } else {
                vec![Constraint {
                    name: "over_budget".into(),
                    kinds,
                }]
            }
        }
        None => Vec::new(),
    };
    anyhow::ensure!(
        config.lagrangian.is_none() || !constraints.is_empty(),
        "[lagrangian] constrains no kind: the checkpoint's conditioning has no budget for {:?}",
        config.lagrangian.as_ref().map(|l| &l.kinds)
    );
    let over_budget_rate = config.lagrangian.as_ref().and_then(|l| l.over_budget_rate);
    let mut multipliers = match &config.lagrangian {
        Some(l) => constraints
            .iter()
            .map(|_| LagrangeMultiplier::new(l.multiplier))
            .collect::<Result<Vec<_>, _>>()?,
        None => Vec::new(),
    };
    let mut cost_vars = VarMap::new();
    let cost_critics = constraints
        .iter()
        .map(|c| {
            let vb = VarBuilder::from_varmap(&cost_vars, DType::F32, &device);
            value_mlp(critic_dim, config.hidden, vb.pp(&c.name))
        })
        .collect::<candle_core::Result<Vec<_>>>()?;
    let critic_params = |vars: &VarMap, cost: &VarMap| {
        let mut params = madt_model::named_params(vars, |_, _| false);
        params.extend(madt_model::named_params(cost, |_, _| false));
        params
    };
    let mut critic_opt;
    // The rollouts' actor: the current policy, sampling.
    let sampling = Conditioning {
        sample: true,
        ..conditioning.clone()
    };
    let mut actor = DtActor::new(&model, sampling, config.envs, config.seed)?
        .with_std_scale(p.action_std_scale as f32)?;
    let (mut iteration, mut env_steps) = (0u64, 0u64);
    let metrics_path = config.out.join("metrics.jsonl");
    // The anchor coefficient of an evaluation the resumed run owes (see `unlogged_eval`).
    let mut pending_eval = None;
    if resume {
        let state: FinetuneState = crate::run_dir::read_trainer_state(
            &ckpt,
            FINETUNE_STATE,
            "fine-tuning",
            "finetune --resume",
        )?;
        // Iterations may be raised to extend a run: nothing before them depends on the total.
        let same = FinetuneConfig {
            iterations: config.iterations,
            ..state.config.clone()
        };
        crate::run_dir::ensure_same_config(&ckpt, &same, config, "iterations")?;
        critic_vars.load(ckpt.join("critic.safetensors"))?;
        if !constraints.is_empty() {
            cost_vars.load(ckpt.join(COST_CRITICS))?;
            anyhow::ensure!(
                state.multipliers.len() == constraints.len(),
                "{}: saved without the cost term's multipliers",
                ckpt.display()
            );
            multipliers = state.multipliers.clone();
        }
        if anchor_to_feasible {
            reference_vars.load(ckpt.join(ANCHOR_REFERENCE))?;
            anchor_reference = state.anchor_reference;
        }
        critic_opt = AdamW::new(
            critic_params(&critic_vars, &cost_vars),
            adam(p.max_grad_norm),
        )?;
        for (opt, name, steps) in [
            (&mut actor_opt, "actor", state.steps.0),
            (&mut critic_opt, "critic", state.steps.1),
        ] {
            let moments = candle_core::safetensors::load(
                ckpt.join(format!("{name}-optimizer.safetensors")),
                &device,
            )?;
            opt.load_state(&moments, steps)?;
        }
        actor.set_contributions(&state.contributions)?;
        (iteration, env_steps) = (state.iteration, state.env_steps);
        crate::run_dir::truncate_metrics(&metrics_path, "iteration", iteration)?;
        pending_eval = unlogged_eval(config, &metrics_path, iteration)?;
    } else {
        init_value_mlps(&critic_vars, derive_seed(config.seed, 0xC7, 0))?;
        init_value_mlps(&cost_vars, derive_seed(config.seed, 0xCC, 0))?;
        critic_opt = AdamW::new(
            critic_params(&critic_vars, &cost_vars),
            adam(p.max_grad_norm),
        )?;
        crate::run_dir::write_json(&config.out.join("config.json"), config)?;
        std::fs::write(&metrics_path, b"")?;
    }
    let mut metrics = std::fs::OpenOptions::new()
        .append(true)
        .open(&metrics_path)?;
    // Greedy episodes of a saved policy, each episode's costs to `on_episode`.
    let greedy = |dir: &Path,
                  episodes: usize,
                  seed: u64,
                  on_episode: &mut dyn FnMut(usize, &[f64])|
     -> anyhow::Result<EvalReport> {
        evaluate_on(
            &EvalConfig {
                checkpoint: dir.to_path_buf(),
                env: env_id.clone(),
                episodes,
                envs: config.envs,
                seed,
                target_return: None,
                budgets: None,
                sample: Some(false),
            },
            make_env,
            on_episode,
        )
    };
    let eval = |dir: &Path| greedy(dir, config.eval.episodes, config.eval.seed, &mut |_, _| {});
    let before = if config.eval.episodes > 0 {
        let r = eval(&config.checkpoint)?;
        if !resume {
            writeln!(
                metrics,
                "{}",
                serde_json::to_string(&eval_line(&r, 0, 0, 0.0))?
            )?;
        }
        Some(r)
    } else {
        None
    };
    progress.set_length(config.iterations);
    progress.set_position(iteration);
    let dims = EpisodeDims {
        n_agents: n,
        obs_dim: o,
        state_dim: spec.state_dim,
        action_dim,
        discrete,
        n_safety: s,
    };
    let k = model.config().context_len;
    let mut after = None;
    if let Some(anchor) = pending_eval {
        let r = eval(&ckpt)?;
        let line = eval_line(&r, iteration, env_steps, anchor);
        writeln!(metrics, "{}", serde_json::to_string(&line)?)?;
        after = Some(r);
    }
    let (mut rollout_seconds, mut update_seconds, mut greedy_seconds) = (0.0, 0.0, 0.0);

    while iteration < config.iterations && env_steps < max_env_steps {
        // 1. Play whole episodes with the current DT (sampled actions), every env at once.
        let t0 = std::time::Instant::now();
        actor.refresh(&model)?;
        let played = play(&mut actor, &mut envs, config, iteration, critic_dim)?;
        env_steps += played.iter().map(|ep| ep.len() as u64).sum::<u64>();
        rollout_seconds += t0.elapsed().as_secs_f64();
        let t1 = std::time::Instant::now();
        let anchor = if iteration < p.critic_warmup_iterations {
            p.anchor_coef
        } else {
            let t = (iteration - p.critic_warmup_iterations) as f64;
            p.anchor_coef * (1.0 - t / p.anchor_decay_iterations.max(1) as f64).max(0.0)
        };

        // 2. Values and GAE per episode, for the reward and each constrained cost.
        let episode_gae = |critic: &ValueMlp, ep: &Played, rewards: &[f32]| {
            let t = ep.len();
            let states = Tensor::from_slice(&ep.state_stg, (t, critic_dim), &device)?;
            let values = critic.values(&states)?.to_vec1::<f32>()?;
            let last = Tensor::from_slice(&ep.final_state_stg, (1, critic_dim), &device)?;
            let mut next: Vec<f32> = values[1..].to_vec();
            next.push(critic.values(&last)?.to_vec1::<f32>()?[0]);
            let mut terminated = vec![false; t];
            let mut truncated = vec![false; t];
            terminated[t - 1] = ep.terminated;
            truncated[t - 1] = !ep.terminated;
            let (mut a, mut r) = (vec![0.0; t], vec![0.0; t]);
            let segment = Segment {
                rewards,
                values: &values,
                next_values: &next,
                terminated: &terminated,
                truncated: &truncated,
            };
            gae(&segment, p.gamma, p.gae_lambda, &mut a, &mut r)?;
            anyhow::Ok((a, r))
        };
        let mut samples = Vec::new(); // (episode, step)
        let (mut advantages, mut returns) = (Vec::new(), Vec::new());
        let (mut cost_advantages, mut cost_returns) = (Vec::new(), Vec::new()); // [M, K]
        for (e, ep) in played.iter().enumerate() {
            let (a, r) = episode_gae(&critic, ep, &ep.rewards)?;
            let per_kind = constraints
                .iter()
                .zip(&cost_critics)
                .map(|(constraint, critic)| {
                    let costs = constraint.step_costs(&ep.costs, s, over_budget_rate.is_some());
                    episode_gae(critic, ep, &costs)
                })
                .collect::<anyhow::Result<Vec<_>>>()?;
            for step in 0..ep.len() {
                for (ca, cr) in &per_kind {
                    cost_advantages.push(ca[step]);
                    cost_returns.push(cr[step]);
                }
            }
            advantages.extend(a);
            returns.extend(r);
            samples.extend((0..ep.len()).map(|step| (e, step)));
        }
        // The multipliers follow the iteration's sampled episodes, or greedy ones of the same
        // policy.
        let greedy_episodes = config.lagrangian.as_ref().map_or(0, |l| l.greedy_episodes);
        let episode_costs: Vec<Vec<f64>> = if greedy_episodes == 0 {
            played
                .iter()
                .map(|ep| ep.info.episode_cost.clone())
                .collect()
        } else {
            // The current policy is the last checkpoint (the pre-trained one before the first).
            let policy = if iteration == 0 {
                &config.checkpoint
            } else {
                &ckpt
            };
            let mut costs = Vec::with_capacity(greedy_episodes);
            let seed = derive_seed(config.seed, 0xE5, iteration);
            let played_at = std::time::Instant::now();
            greedy(policy, greedy_episodes, seed, &mut |_, c| {
                costs.push(c.to_vec())
            })?;
            // Episodes played for the measure, not for the update.
            greedy_seconds += played_at.elapsed().as_secs_f64();
            costs
        };
        let mut measured = Vec::with_capacity(constraints.len());
        let mut feasible = true;
        for (m, constraint) in multipliers.iter_mut().zip(&constraints) {
            let (value, target) = constraint.measure(&episode_costs, over_budget_rate);
            m.update(value, target)?;
            measured.push(value);
            // Met now, and for long enough to have paid off the excess the multiplier had
            // priced: one lucky draw of episodes does not make a policy feasible.
            feasible &= value <= target && m.value() == 0.0;
        }
        if anchor_to_feasible && feasible {
            // The model is still the measured policy: this iteration's update comes below.
            copy_vars(&varmap, &reference_vars)?;
            anchor_reference = iteration;
        }
        let lambda: Vec<f32> = multipliers.iter().map(|m| m.value() as f32).collect();
        let anchor = config.lagrangian.as_ref().map_or(anchor, |l| {
            let pull = l.anchor_per_lambda * multipliers.iter().map(|m| m.value()).sum::<f64>();
            anchor.max(pull)
        });
        let advantages = constrained_advantages(&advantages, &cost_advantages, &lambda)?;

        // 3. PPO epochs over minibatches of windows.
        let train_actor = iteration >= p.critic_warmup_iterations;
        // With its coefficient at 0 the anchor's KL adds nothing to the loss: the reference
        // policy's pass is skipped.
        let anchored = train_actor && anchor > 0.0;
        let mut kl_sum = (0.0, 0usize);
        let mut first_ratio_error = None;
        // The loss reads each window's last step only: the model computes that step's
        // policy alone (`forward_last_policy`), `[B, 1, ...]`.
        let step = |t: &Tensor| t.squeeze(1)?.contiguous();
        // A policy at the last step of the windows that end at `chunk`'s samples, with the
        // forward's outputs and the log-probabilities recorded while acting.
        let last_step_policy = |policy: &DecisionTransformer, chunk: &[usize], attention| {
            let w = windows(&played, &samples, chunk, k, &dims);
            let x = BatchTensors::new(&w.batch, &dims, budget.limits(), &w.orders, &device)?;
            let out = policy.forward_last_policy(&x.input(), Kernels::Fused, attention)?;
            let last = |t: &Tensor| t.narrow(1, k - 1, 1)?.squeeze(1)?.contiguous();
            let at_step = match (&x.avail, &out.log_std) {
                (Some(avail), None) => StepPolicy::Categorical {
                    log_probs: candle_nn::ops::log_softmax(
                        &masked_logits(&step(&out.action)?, &last(avail)?)?,
                        D::Minus1,
                    )?,
                    taken: last(&x.actions)?,
                },
                (None, Some(log_std)) => {
                    let dim = action_dim / n;
                    StepPolicy::Gaussian {
                        mean: step(&out.action)?,
                        log_std: step(log_std)?.affine(1.0, f64::from(log_std_shift))?,
                        taken: Tensor::from_vec(w.sampled, (chunk.len(), n, dim), &device)?,
                    }
                }
                _ => bail!("the windows' actions do not fit the model's action head"),
            };
            anyhow::Ok((at_step, out, w.old_log_probs))
        };
        // The anchor's reference policy at every sample's step, once per iteration rather than
        // once per epoch: `[M, N, W]` (`StepPolicy::reference_stats`).
        let reference_stats = if anchored {
            let all: Vec<usize> = (0..samples.len()).collect();
            let mut stats = Vec::new();
            for chunk in all.chunks(p.minibatch_size) {
                let (at_step, ..) = last_step_policy(&reference, chunk, false)?;
                stats.extend(at_step.reference_stats()?.flatten_all()?.to_vec1::<f32>()?);
            }
            stats
        } else {
            Vec::new()
        };
        for epoch in 0..p.epochs {
            let mut idx: Vec<usize> = (0..samples.len()).collect();
            let mut shuffle =
                SplitMix64::new(derive_seed(config.seed, 0x5B + epoch as u64, iteration));
            for i in (1..idx.len()).rev() {
                idx.swap(i, shuffle.below(i + 1));
            }
            for chunk in idx.chunks(p.minibatch_size) {
                // The critics' step and the actor's read the same minibatch and share
                // nothing else: side by side, the critics' small serial ops fill the time the
                // actor's leave a core idle, and neither result depends on the other.
                let critic_step = || -> anyhow::Result<()> {
                    // Critic.
                    let states: Vec<f32> = chunk
                        .iter()
                        .flat_map(|&i| {
                            let (e, t) = samples[i];
                            played[e].state_stg[t * critic_dim..(t + 1) * critic_dim]
                                .iter()
                                .copied()
                        })
                        .collect();
                    let states = Tensor::from_vec(states, (chunk.len(), critic_dim), &device)?;
                    let mse = |critic: &ValueMlp, target: Vec<f32>| {
                        let target = Tensor::from_vec(target, chunk.len(), &device)?;
                        anyhow::Ok(((critic.values(&states)? - target)?.sqr()?.mean_all()? * 0.5)?)
                    };
                    let mut value_loss = mse(&critic, chunk.iter().map(|&i| returns[i]).collect())?;
                    let kinds = constraints.len();
                    for (j, c) in cost_critics.iter().enumerate() {
                        let target = chunk.iter().map(|&i| cost_returns[i * kinds + j]).collect();
                        value_loss = (value_loss + mse(c, target)?)?;
                    }
                    check_finite(&value_loss, "critic", iteration)?;
                    critic_opt.step(&value_loss.backward()?, p.critic_lr)?;
                    Ok(())
                };
                let actor_step = || -> anyhow::Result<()> {
                    if !train_actor {
                        return Ok(());
                    }
                    // Actor: the window ending at each sample's step, agents in their episode's order.
                    let (at_step, out, old_lp) = last_step_policy(&model, chunk, p.apm_weights)?;
                    let b = chunk.len();
                    let lp = at_step.log_prob()?; // [B, N]
                    let old = Tensor::from_vec(old_lp, (b, n), &device)?;
                    if first_ratio_error.is_none() {
                        let ratio = (&lp - &old)?.exp()?.flatten_all()?.to_vec1::<f32>()?;
                        first_ratio_error = Some(
                            ratio
                                .iter()
                                .map(|r| f64::from(r - 1.0).abs())
                                .fold(0.0, f64::max),
                        );
                    }
                    let adv: Vec<f32> = chunk.iter().map(|&i| advantages[i]).collect();
                    let adv = Tensor::from_vec(adv, (b, 1), &device)?
                        .broadcast_as((b, n))?
                        .contiguous()?;
                    let weights = if p.apm_weights {
                        let layout = JointLayout {
                            cond_tokens: model.config().conditioning_tokens(),
                            n_agents: n,
                            steps: k,
                        };
                        let a =
                            alpha_last_step(out.attention.as_ref().expect("asked for"), &layout)?;
                        Some((a * n as f64)?.detach())
                    } else {
                        None
                    };
                    let surrogate = clipped_surrogate(&lp, &old, &adv, p.clip, weights.as_ref())?;
                    let reference = if anchored {
                        let per_sample = reference_stats.len() / samples.len();
                        let stats: Vec<f32> = chunk
                            .iter()
                            .flat_map(|&i| {
                                reference_stats[i * per_sample..(i + 1) * per_sample]
                                    .iter()
                                    .copied()
                            })
                            .collect();
                        Some(Tensor::from_vec(stats, (b, n, per_sample / n), &device)?)
                    } else {
                        None
                    };
                    // KL(pi || pi_ref) at the step.
                    let (entropy, kl) = at_step.entropy_and_kl(reference.as_ref())?;
                    let mut objective = surrogate;
                    if let Some(kl) = kl {
                        objective = (objective + (&kl * anchor)?)?;
                        kl_sum.0 += f64::from(kl.to_scalar::<f32>()?);
                        kl_sum.1 += 1;
                    }
                    let loss = (objective - (entropy * p.entropy_coef)?)?;
                    check_finite(&loss, "actor", iteration)?;
                    actor_opt.step(&loss.backward()?, p.actor_lr)?;
                    Ok(())
                };
                let (critic_done, actor_done) = rayon::join(critic_step, actor_step);
                critic_done?;
                actor_done?;
            }
        }
        iteration += 1;
        update_seconds += t1.elapsed().as_secs_f64() - std::mem::take(&mut greedy_seconds);

        // 4. Log, save, evaluate.
        let mut train = EpisodeTally::default();
        for ep in &played {
            let within = ep
                .info
                .episode_cost
                .iter()
                .zip(&conditioning.budgets)
                .all(|(x, (_, v))| *x <= f64::from(*v));
            train.add(&ep.info, within);
        }
        let kl_mean = (kl_sum.1 > 0).then(|| kl_sum.0 / kl_sum.1 as f64);
        let mut line = train_line(&train, iteration, env_steps, anchor);
        line.kl_to_pretrained = kl_mean;
        line.lambda = multipliers.iter().map(LagrangeMultiplier::value).collect();
        line.constraint = measured;
        line.anchor_reference = anchor_reference;
        line.first_ratio_error = first_ratio_error;
        writeln!(metrics, "{}", serde_json::to_string(&line)?)?;
        save(
            &ckpt,
            &spec,
            &model,
            &varmap,
            &critic_vars,
            (!constraints.is_empty()).then_some(&cost_vars),
            anchor_to_feasible.then_some(&reference_vars),
            &actor_opt,
            &critic_opt,
            &FinetuneState {
                env: env_id.clone(),
                iteration,
                env_steps,
                contributions: actor.contributions().to_vec(),
                steps: (actor_opt.steps(), critic_opt.steps()),
                multipliers: multipliers.clone(),
                anchor_reference,
                config: config.clone(),
            },
            &config.checkpoint,
        )?;
        if evaluates_after(config, iteration) {
            let r = eval(&ckpt)?;
            progress.set_message(format!(
                "greedy win rate {:.2}, return {:.2}, within budget {:.2}",
                r.win_rate, r.return_mean, r.within_budget
            ));
            writeln!(
                metrics,
                "{}",
                serde_json::to_string(&eval_line(&r, iteration, env_steps, anchor))?
            )?;
            after = Some(r);
        }
        progress.set_position(iteration);
    }
    Ok(FinetuneSummary {
        out: config.out.clone(),
        iterations: iteration,
        env_steps,
        before,
        after,
        seconds: started.elapsed().as_secs_f64(),
        rollout_seconds,
        update_seconds,
    })
}

/// Whether the run evaluates its checkpoint after `iteration` iterations.
fn evaluates_after(config: &FinetuneConfig, iteration: u64) -> bool {
    let every = config.eval.every_iterations.max(1);
    config.eval.episodes > 0 && (iteration.is_multiple_of(every) || iteration == config.iterations)
}

/// A run killed between saving iteration `iteration`'s checkpoint and logging that
/// checkpoint's evaluation owes the evaluation: then the anchor coefficient of the iteration
/// (from its train line), for the eval line the uninterrupted run wrote.
fn unlogged_eval(
    config: &FinetuneConfig,
    metrics: &Path,
    iteration: u64,
) -> anyhow::Result<Option<f64>> {
    if iteration == 0 || !evaluates_after(config, iteration) {
        return Ok(None);
    }
    let text = std::fs::read_to_string(metrics)
        .with_context(|| format!("reading {}", metrics.display()))?;
    let mut anchor = None;
    for line in text.lines() {
        let line: FinetuneMetrics = serde_json::from_str(line)
            .with_context(|| format!("{}: not a fine-tuning metrics line", metrics.display()))?;
        if line.iteration == iteration {
            match line.kind.as_str() {
                "eval" => return Ok(None),
                _ => anchor = Some(line.anchor_coef),
            }
        }
    }
    Ok(anchor)
}

/// Plays `episodes_per_env` whole episodes in every env with sampled actions, the envs side
/// by side through one actor (agents in the order the actor's rule gives each episode);
/// episodes in env-major order. Env `i`'s episode `e` starts from the seed
/// `derive_seed(seed, iteration, i * episodes_per_env + e)`, and its row draws actions from
/// the iteration's stream for `i`, so a resumed run plays the same episodes.
fn play(
    actor: &mut DtActor,
    envs: &mut [Box<dyn MultiAgentEnv>],
    config: &FinetuneConfig,
    iteration: u64,
    critic_dim: usize,
) -> anyhow::Result<Vec<Played>> {
    let per_env = config.episodes_per_env;
    let spec = envs[0].spec().clone();
    let n = spec.n_agents();
    let mut buffers: Vec<StepBuffers> = envs.iter().map(|_| StepBuffers::new(&spec)).collect();
    let mut played: Vec<Option<Played>> = vec![None; envs.len() * per_env];
    let mut current: Vec<Played> = vec![Played::default(); envs.len()];
    let mut started = vec![0usize; envs.len()];
    let start = |i: usize,
                 episode: usize,
                 env: &mut dyn MultiAgentEnv,
                 b: &mut StepBuffers,
                 actor: &mut DtActor|
     -> anyhow::Result<Played> {
        env.reset(
            derive_seed(config.seed, iteration, (i * per_env + episode) as u64),
            b,
        )?;
        actor.begin_episode(i)?;
        Ok(Played {
            order: actor.order(i)?.to_vec(),
            ..Played::default()
        })
    };
    let streams = derive_seed(config.seed, 0xF1, iteration);
    for (i, env) in envs.iter_mut().enumerate() {
        actor.reseed(i, derive_seed(streams, 0, i as u64))?;
        current[i] = start(i, 0, env.as_mut(), &mut buffers[i], actor)?;
        started[i] = 1;
    }
    let mut active: Vec<usize> = (0..envs.len()).collect();
    while !active.is_empty() {
        let views: Vec<&StepBuffers> = active.iter().map(|&i| &buffers[i]).collect();
        let step = actor.act(&active, &views)?;
        // Widths per row: the conditioning, and the discrete or the continuous actions (the
        // other is empty).
        let (s, d, c) = (
            step.stg.len() / active.len(),
            step.actions.len() / active.len(),
            step.continuous.len() / active.len(),
        );
        for (r, &i) in active.iter().enumerate() {
            let (b, ep) = (&buffers[i], &mut current[i]);
            let stg = &step.stg[r * s..(r + 1) * s];
            ep.obs.extend_from_slice(&b.obs);
            ep.state_stg.extend_from_slice(&b.state);
            ep.state_stg.extend_from_slice(stg);
            ep.avail.extend_from_slice(&b.avail);
            ep.rtg.push(step.rtg[r]);
            ep.stg.extend_from_slice(stg);
            ep.actions
                .extend_from_slice(&step.actions[r * d..(r + 1) * d]);
            ep.continuous
                .extend_from_slice(&step.continuous[r * c..(r + 1) * c]);
            ep.sampled
                .extend_from_slice(&step.sampled[r * c..(r + 1) * c]);
            ep.log_probs
                .extend_from_slice(&step.log_probs[r * n..(r + 1) * n]);
        }
        let (actions, continuous) = (step.actions.clone(), step.continuous.clone());
        let mut still = Vec::with_capacity(active.len());
        for (r, &i) in active.iter().enumerate() {
            let b = &mut buffers[i];
            let taken = if c > 0 {
                Actions::Continuous(&continuous[r * c..(r + 1) * c])
            } else {
                Actions::Discrete(&actions[r * d..(r + 1) * d])
            };
            envs[i].step(taken, b)?;
            let ep = &mut current[i];
            ep.rewards.push(b.reward);
            ep.costs.extend_from_slice(&b.violations);
            if !b.done() {
                still.push(i);
                continue;
            }
            let (rtg, stg) = actor.end_episode(i, b)?;
            ep.terminated = b.terminated;
            ep.final_state_stg.extend_from_slice(&b.state);
            ep.final_state_stg.extend_from_slice(&stg);
            debug_assert_eq!(ep.final_state_stg.len(), critic_dim);
            ep.info = b.info.clone();
            // The conditioning after the last step, for the last window's value query.
            ep.rtg.push(rtg);
            ep.stg.extend_from_slice(&stg);
            let done = started[i] - 1;
            played[i * per_env + done] = Some(std::mem::take(ep));
            if started[i] < per_env {
                current[i] = start(i, started[i], envs[i].as_mut(), b, actor)?;
                started[i] += 1;
                still.push(i);
            }
        }
        active = still;
    }
    Ok(played
        .into_iter()
        .map(|p| p.expect("every episode played"))
        .collect())
}

/// The training windows of one minibatch.
struct Windows {
    /// The windows of `K` steps ending at each sample, as a sampler batch.
    batch: Batch,
    /// Each window's episode's acting order.
    orders: Vec<AgentOrder>,
    /// `[B, N]` the log-probabilities recorded while acting at each window's last step, in
    /// acting order.
    old_log_probs: Vec<f32>,
    /// `[B, N, dim]` the continuous actions drawn at each window's last step, in acting order
    /// (empty for discrete).
    sampled: Vec<f32>,
}

/// The windows of `K` steps ending at each sample of `chunk`.
fn windows(
    played: &[Played],
    samples: &[(usize, usize)],
    chunk: &[usize],
    k: usize,
    d: &EpisodeDims,
) -> Windows {
    let (b, n, o, s) = (chunk.len(), d.n_agents, d.obs_dim, d.n_safety);
    // Widths per step: discrete actions and their masks, or continuous actions.
    let (na, dn, dc) = if d.discrete {
        (d.action_dim, n, 0)
    } else {
        (0, 0, d.action_dim)
    };
    let mut batch = Batch {
        batch_size: b,
        context_len: k,
        obs: vec![0.0; b * k * n * o],
        actions: vec![0; b * k * dn],
        actions_f32: vec![0.0; b * k * dc],
        avail: vec![0; b * k * n * na],
        rtg: vec![0.0; b * k],
        stg: vec![0.0; b * k * s],
        prior_cost: vec![0.0; b * k * s],
        cost_to_go: vec![0.0; b * k * s],
        timesteps: vec![0; b * k],
        mask: vec![0.0; b * k],
        next_rtg: vec![0.0; b],
        next_stg: vec![0.0; b * s],
        ..Batch::default()
    };
    let mut orders = Vec::with_capacity(b);
    let mut old = Vec::with_capacity(b * n);
    let mut sampled = Vec::with_capacity(b * dc);
    for (slot, &i) in chunk.iter().enumerate() {
        let (e, end) = samples[i];
        let ep = &played[e];
        let first = (end + 1).saturating_sub(k);
        let len = end + 1 - first;
        let row = slot * k + (k - len);
        let copy = |dst: &mut [f32], src: &[f32], w: usize| {
            dst[row * w..(row + len) * w].copy_from_slice(&src[first * w..(first + len) * w]);
        };
        copy(&mut batch.obs, &ep.obs, n * o);
        copy(&mut batch.rtg, &ep.rtg, 1);
        copy(&mut batch.stg, &ep.stg, s);
        copy(&mut batch.actions_f32, &ep.continuous, dc);
        batch.actions[row * dn..(row + len) * dn]
            .copy_from_slice(&ep.actions[first * dn..(first + len) * dn]);
        batch.avail[row * n * na..(row + len) * n * na]
            .copy_from_slice(&ep.avail[first * n * na..(first + len) * n * na]);
        for j in 0..len {
            batch.timesteps[row + j] = (first + j) as u32;
            batch.mask[row + j] = 1.0;
        }
        batch.next_rtg[slot] = ep.rtg[end + 1];
        batch.next_stg[slot * s..(slot + 1) * s]
            .copy_from_slice(&ep.stg[(end + 1) * s..(end + 2) * s]);
        let order =
            AgentOrder::from_permutation(ep.order.clone()).expect("an order is a permutation");
        old.extend(ep.order.iter().map(|&a| ep.log_probs[end * n + a]));
        let dim = dc / n.max(1);
        for &a in &ep.order {
            let at = end * dc + a * dim;
            sampled.extend_from_slice(&ep.sampled[at..at + dim]);
        }
        orders.push(order);
    }
    Windows {
        batch,
        orders,
        old_log_probs: old,
        sampled,
    }
}

fn train_line(t: &EpisodeTally, iteration: u64, env_steps: u64, anchor: f64) -> FinetuneMetrics {
    FinetuneMetrics {
        kind: "train".into(),
        iteration,
        env_steps,
        episodes: t.episodes(),
        win_rate: t.win_rate(),
        return_mean: t.return_mean(),
        cost_mean: t.cost_mean(),
        within_budget: t.within_budget(),
        anchor_coef: anchor,
        kl_to_pretrained: None,
        lambda: Vec::new(),
        anchor_reference: 0,
        constraint: Vec::new(),
        first_ratio_error: None,
    }
}

fn eval_line(r: &EvalReport, iteration: u64, env_steps: u64, anchor: f64) -> FinetuneMetrics {
    FinetuneMetrics {
        kind: "eval".into(),
        iteration,
        env_steps,
        episodes: r.episodes,
        win_rate: r.win_rate,
        return_mean: r.return_mean,
        cost_mean: r.cost_mean.iter().map(|(_, c)| *c).collect(),
        within_budget: r.within_budget,
        anchor_coef: anchor,
        kl_to_pretrained: None,
        lambda: Vec::new(),
        anchor_reference: 0,
        constraint: Vec::new(),
        first_ratio_error: None,
    }
}

fn check_finite(loss: &Tensor, what: &str, iteration: u64) -> anyhow::Result<()> {
    let v = loss.to_scalar::<f32>()?;
    if !v.is_finite() {
        bail!(
            "the {what} loss is {v} in iteration {iteration}; stopped without saving, the last \
             good checkpoint is kept; lower ppo.actor_lr / ppo.critic_lr and resume"
        );
    }
    Ok(())
}

/// Sets every variable of `to` to the value of the variable of the same name in `from`.
fn copy_vars(from: &VarMap, to: &VarMap) -> anyhow::Result<()> {
    let poisoned = |_| anyhow::anyhow!("a variable map's lock is poisoned");
    let from = from.data().lock().map_err(poisoned)?;
    for (name, var) in to.data().lock().map_err(poisoned)?.iter() {
        let source = from
            .get(name)
            .with_context(|| format!("`{name}` is not a variable of the policy"))?;
        var.set(source.as_tensor())?;
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn save(
    dir: &Path,
    env: &madt_envs::EnvSpec,
    model: &DecisionTransformer,
    varmap: &VarMap,
    critic: &VarMap,
    cost_critics: Option<&VarMap>,
    anchor_reference: Option<&VarMap>,
    actor_opt: &AdamW,
    critic_opt: &AdamW,
    state: &FinetuneState,
    pretrained: &Path,
) -> anyhow::Result<()> {
    crate::run_dir::replace_dir(dir, Some(env), |tmp| {
        save_checkpoint(tmp, model, varmap)?;
        critic.save(tmp.join("critic.safetensors"))?;
        if let Some(cost) = cost_critics {
            cost.save(tmp.join(COST_CRITICS))?;
        }
        if let Some(reference) = anchor_reference {
            reference.save(tmp.join(ANCHOR_REFERENCE))?;
        }
        candle_core::safetensors::save(
            &actor_opt.state(),
            tmp.join("actor-optimizer.safetensors"),
        )?;
        candle_core::safetensors::save(
            &critic_opt.state(),
            tmp.join("critic-optimizer.safetensors"),
        )?;
        std::fs::copy(pretrained.join(CONDITIONING), tmp.join(CONDITIONING))?;
        // The trainer state names the env, as a pre-training checkpoint's does.
        let env = serde_json::json!({ "env": state.env });
        crate::run_dir::write_json(&tmp.join(crate::pretrain::TRAINER_STATE), &env)?;
        crate::run_dir::write_json(&tmp.join(FINETUNE_STATE), state)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn kind(kind: usize, budget: f64, bound: f64, weight: f32) -> ConstrainedKind {
        ConstrainedKind {
            kind,
            budget,
            bound,
            weight,
        }
    }

    #[test]
    fn a_joint_constraint_sums_the_kinds_overruns_in_units_of_their_budgets() {
        // Three steps, two kinds: kind 0 (budget 2, bound 1) costs 1 each step, kind 1
        // (budget 4, bound 2) costs 0, 2, 2.
        let violations = [1.0, 0.0, 1.0, 2.0, 1.0, 2.0];
        let joint = Constraint {
            name: "over_budget".into(),
            kinds: vec![kind(0, 2.0, 1.0, 0.5), kind(1, 4.0, 2.0, 0.25)],
        };
        // Overruns: kind 0 (0, 1, 1), kind 1 (0, 0, 2).
        assert_eq!(joint.step_costs(&violations, 2, true), vec![0.0, 0.5, 1.0]);
        // Without the chance constraint the costs themselves: 0.5 * 1 + 0.25 * (0, 2, 2).
        assert_eq!(joint.step_costs(&violations, 2, false), vec![0.5, 1.0, 1.0]);
    }

    #[test]
    fn the_measure_counts_episodes_over_any_budget_or_the_mean_in_budget_units() {
        let joint = Constraint {
            name: "over_budget".into(),
            kinds: vec![kind(0, 2.0, 1.0, 0.5), kind(1, 4.0, 2.0, 0.25)],
        };
        let episodes = vec![
            vec![1.0, 1.0],      // within both
            vec![3.0, 1.0],      // over kind 0's budget
            vec![1.0, 5.0],      // over kind 1's
            vec![2.0, f64::NAN], // NaN counts as over
        ];
        assert_eq!(joint.measure(&episodes, Some(0.05)), (0.75, 0.05));
        let single = Constraint {
            name: "unit_lost".into(),
            kinds: vec![kind(1, 4.0, 2.0, 1.0)],
        };
        assert_eq!(single.measure(&episodes[..3], Some(0.1)), (1.0 / 3.0, 0.1));
        // Mean cost 7/3 against the bound 2, both divided by the budget 4.
        assert_eq!(single.measure(&episodes[..3], None), (7.0 / 12.0, 0.5));
    }
}
