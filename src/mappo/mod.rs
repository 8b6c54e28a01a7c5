//! MAPPO (Yu et al., 2022) and MAPPO-L (with a PPO-Lagrangian cost constraint), the online
//! baselines of the paper, written top to bottom: roll out a `VecEnv`, GAE for the reward and
//! every cost, PPO epochs over minibatches, Lagrange multipliers from the measured episode
//! costs, greedy evaluation every `eval.every_steps` environment steps.

mod mlp;

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use madt_envs::seed::derive_seed;
use madt_envs::{Actions, EnvSpec, VecEnv};
use madt_model::{AdamW, AdamWConfig, named_params};
use madt_ppo::{
    ActionMode, Actor, Critic, EntropyCoefficient, PolicyBatch, Rollout, RolloutDims, ValueNorm,
    approx_kl, clipped_surrogate, clipped_value_loss, lagrangian_advantages, normalise,
};
use madt_safety::{LagrangeMultiplier, MultiplierConfig};
use rand::SeedableRng;
use serde::{Deserialize, Serialize};

use crate::evaluate::EpisodeTally;

pub use mlp::{Mlp, MlpActor, MlpCritic, init_mlp, mlp, mlp_actor, mlp_critic};

/// MAPPO's settings (the defaults are the MAPPO paper's SMAC values where CPU allows).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MappoConfig {
    /// Environment id.
    pub env: String,
    /// Run directory: `config.json`, `metrics.jsonl`, `checkpoint/`.
    pub out: PathBuf,
    /// Seed of the weights, the episodes and the sampled actions.
    #[serde(default)]
    pub seed: u64,
    /// Environment steps to train for (summed over environments).
    pub total_env_steps: u64,
    /// Environments rolled out together.
    #[serde(default = "default_envs")]
    pub envs: usize,
    /// Steps per environment per rollout.
    #[serde(default = "default_rollout")]
    pub rollout_steps: usize,
    /// Hidden width of the actor and critic MLPs.
    #[serde(default = "default_hidden")]
    pub hidden: usize,
    /// PPO's hyperparameters.
    #[serde(default)]
    pub ppo: PpoSection,
    /// With a cost constraint (MAPPO-L): the episode-cost budget per safety kind `d_k`.
    #[serde(default)]
    pub lagrangian: Option<LagrangianSection>,
    /// Greedy evaluation.
    #[serde(default)]
    pub eval: OnlineEvalSection,
}

fn default_envs() -> usize {
    8
}
fn default_rollout() -> usize {
    100
}
fn default_hidden() -> usize {
    64
}

/// PPO's hyperparameters, under the names of the MAPPO paper.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PpoSection {
    /// Discount `gamma`.
    pub gamma: f32,
    /// GAE's `lambda`.
    pub gae_lambda: f32,
    /// Surrogate clip `epsilon`.
    pub clip: f64,
    /// Value clip.
    pub value_clip: f64,
    /// Entropy bonus coefficient (the starting value with `entropy_target`).
    pub entropy_coef: f64,
    /// Keep the policy's entropy from falling below this many nats (mean over the agent-steps
    /// that have more than one available action, so that dead agents do not dilute it) by
    /// raising the entropy coefficient after each rollout ([`madt_ppo::EntropyCoefficient`]:
    /// `coef *= exp(entropy_coef_lr * (target - entropy))` within `[entropy_coef, 1]`).
    /// `None`: the coefficient stays `entropy_coef`.
    pub entropy_target: Option<f64>,
    /// The rate of `entropy_target`'s rule.
    pub entropy_coef_lr: f64,
    /// PPO epochs per rollout.
    pub epochs: usize,
    /// Minibatches per epoch.
    pub minibatches: usize,
    /// Actor learning rate.
    pub actor_lr: f64,
    /// Critic learning rate.
    pub critic_lr: f64,
    /// Global gradient-norm clip of each network.
    pub max_grad_norm: f64,
    /// Stop an update's epochs early once the approximate KL exceeds this.
    pub target_kl: Option<f64>,
}

impl Default for PpoSection {
    fn default() -> Self {
        Self {
            gamma: 0.99,
            gae_lambda: 0.95,
            clip: 0.2,
            value_clip: 0.2,
            entropy_coef: 0.05,
            entropy_target: None,
            entropy_coef_lr: 0.5,
            epochs: 5,
            minibatches: 1,
            actor_lr: 5e-4,
            critic_lr: 5e-4,
            max_grad_norm: 10.0,
            target_kl: None,
        }
    }
}

/// MAPPO-L's constraint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LagrangianSection {
    /// Episode-cost budget per constrained safety kind (others are unconstrained).
    pub budget: BTreeMap<String, f32>,
    /// The multipliers' rule.
    #[serde(default = "default_multiplier")]
    pub multiplier: MultiplierConfig,
}

fn default_multiplier() -> MultiplierConfig {
    MultiplierConfig::gradient_ascent(0.0, 0.05)
}

/// Greedy evaluation during training.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OnlineEvalSection {
    /// Evaluate every this many environment steps (and at the end).
    pub every_steps: u64,
    /// Episodes per evaluation.
    pub episodes: usize,
}

impl Default for OnlineEvalSection {
    fn default() -> Self {
        Self {
            every_steps: 50_000,
            episodes: 32,
        }
    }
}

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
    /// Approximate KL of the last update (train lines).
    pub approx_kl: f64,
    /// Mean policy entropy over the rollout's agent-steps before the update (train lines).
    pub entropy: f64,
    /// The same over the agent-steps with more than one available action (train lines).
    #[serde(default)]
    pub active_entropy: f64,
    /// The entropy coefficient the update used (train lines).
    #[serde(default)]
    pub entropy_coef: f64,
}

/// Whether an episode kept every constrained kind within its budget.
fn within(info: &madt_envs::StepInfo, budget: &[(usize, f32)]) -> bool {
    budget
        .iter()
        .all(|(k, v)| info.episode_cost[*k] <= f64::from(*v))
}

fn line(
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
    }
}

/// The networks and what they are trained with.
struct Agent {
    actor: MlpActor,
    critics: Vec<MlpCritic>,
    norms: Vec<ValueNorm>,
    actor_vars: VarMap,
    critic_vars: Vec<VarMap>,
}

/// What a run reports.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct MappoSummary {
    /// Run directory.
    pub out: PathBuf,
    /// Environment steps done.
    pub env_steps: u64,
    /// Wall time, seconds.
    pub seconds: f64,
    /// The last greedy evaluation.
    pub eval: Option<OnlineMetrics>,
}

/// Trains MAPPO (MAPPO-L with `config.lagrangian`).
pub fn train_mappo(
    config: &MappoConfig,
    progress: &indicatif::ProgressBar,
) -> anyhow::Result<MappoSummary> {
    let start = std::time::Instant::now();
    let device = Device::Cpu;
    let p = &config.ppo;
    anyhow::ensure!(
        config.envs > 0 && config.rollout_steps > 0,
        "envs and rollout_steps must be > 0"
    );
    anyhow::ensure!(
        p.epochs > 0 && p.minibatches > 0,
        "ppo.epochs and ppo.minibatches must be > 0"
    );
    let mut entropy_coef =
        EntropyCoefficient::new(p.entropy_coef, p.entropy_target, p.entropy_coef_lr)
            .context("ppo.entropy_coef, ppo.entropy_target, ppo.entropy_coef_lr")?;
    let mut vec = madt_envs::make_vec_env(&config.env, config.envs, config.seed)?;
    let spec = vec.spec().clone();
    let n_actions = spec
        .n_actions()
        .context("MAPPO's actor here is categorical: the env needs discrete actions")?;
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

    // Networks: the actor, the reward critic and one cost critic per constrained kind.
    let actor_vars = VarMap::new();
    let actor = mlp_actor(
        n,
        o,
        n_actions,
        config.hidden,
        VarBuilder::from_varmap(&actor_vars, DType::F32, &device),
    )?;
    init_mlp(&actor_vars, derive_seed(config.seed, 0xAC, 0), 2, 0.01)?;
    let mut critics = Vec::new();
    let mut critic_vars = Vec::new();
    for c in 0..=k {
        let vars = VarMap::new();
        critics.push(mlp_critic(
            sd,
            config.hidden,
            VarBuilder::from_varmap(&vars, DType::F32, &device),
        )?);
        init_mlp(&vars, derive_seed(config.seed, 0xC1, c as u64), 2, 1.0)?;
        critic_vars.push(vars);
    }
    let mut agent = Agent {
        actor,
        critics,
        norms: vec![ValueNorm::default(); k + 1],
        actor_vars,
        critic_vars,
    };
    let adam = |lr_clip: f64| AdamWConfig {
        weight_decay: 0.0,
        max_grad_norm: Some(lr_clip),
        beta2: 0.999,
        eps: 1e-5,
        ..AdamWConfig::default()
    };
    let named = |vars: &VarMap| named_params(vars, |_, _| false);
    let mut actor_opt = AdamW::new(named(&agent.actor_vars), adam(p.max_grad_norm))?;
    let mut critic_opts = agent
        .critic_vars
        .iter()
        .map(|v| AdamW::new(named(v), adam(p.max_grad_norm)))
        .collect::<Result<Vec<_>, _>>()?;

    std::fs::create_dir_all(&config.out)?;
    std::fs::write(
        config.out.join("config.json"),
        serde_json::to_vec_pretty(config)?,
    )?;
    let mut metrics = std::fs::File::create(config.out.join("metrics.jsonl"))?;
    let dims = RolloutDims {
        steps: config.rollout_steps,
        envs: config.envs,
        n_agents: n,
        obs_dim: o,
        critic_dim: sd,
        n_actions,
        n_costs: k,
    };
    let mut rollout = Rollout::new(dims);
    let mut rng = rand::rngs::StdRng::seed_from_u64(derive_seed(config.seed, 0x5A, 0));
    vec.reset()?;
    let per_iteration = (config.envs * config.rollout_steps) as u64;
    progress.set_length(config.total_env_steps);
    let (mut env_steps, mut next_eval) = (0u64, config.eval.every_steps);
    let mut last_eval = None;
    let mut actions = vec![0u32; config.envs * n];
    let e = config.envs;

    while env_steps < config.total_env_steps {
        // 1. Roll out.
        let mut finished = EpisodeTally::default();
        for t in 0..config.rollout_steps {
            let base = t * e;
            for i in 0..e {
                let b = vec.buffers(i);
                rollout.obs[(base + i) * n * o..(base + i + 1) * n * o].copy_from_slice(&b.obs);
                rollout.critic_input[(base + i) * sd..(base + i + 1) * sd]
                    .copy_from_slice(&b.state);
                rollout.avail[(base + i) * n * n_actions..(base + i + 1) * n * n_actions]
                    .copy_from_slice(&b.avail);
            }
            let obs = Tensor::from_slice(
                &rollout.obs[base * n * o..(base + e) * n * o],
                (e, n, o),
                &device,
            )?;
            let avail = Tensor::from_slice(
                &rollout.avail[base * n * n_actions..(base + e) * n * n_actions],
                (e, n, n_actions),
                &device,
            )?;
            let state = Tensor::from_slice(
                &rollout.critic_input[base * sd..(base + e) * sd],
                (e, sd),
                &device,
            )?;
            let acted = agent.actor.act(
                &PolicyBatch {
                    obs: &obs,
                    avail: Some(&avail),
                },
                ActionMode::Sample,
                &mut rng,
            )?;
            actions.copy_from_slice(&acted.actions.flatten_all()?.to_vec1::<u32>()?);
            rollout.actions[base * n..(base + e) * n].copy_from_slice(&actions);
            rollout.log_probs[base * n..(base + e) * n]
                .copy_from_slice(&acted.log_probs.flatten_all()?.to_vec1::<f32>()?);
            let values = values_of(&agent, &state)?;
            vec.step(Actions::Discrete(&actions))?;
            // The state after each step: the final state when the episode ended (bootstrap on
            // truncation), else the next one.
            let mut next_state = vec![0f32; e * sd];
            for i in 0..e {
                let (b, ended) = match vec.terminal(i) {
                    Some(term) => (term, true),
                    None => (vec.buffers(i), false),
                };
                next_state[i * sd..(i + 1) * sd].copy_from_slice(&b.state);
                rollout.rewards[base + i] = b.reward;
                rollout.terminated[base + i] = b.terminated;
                rollout.truncated[base + i] = b.truncated;
                for (j, (kind, _)) in constrained.iter().enumerate() {
                    rollout.costs[(base + i) * k + j] = b.violations[*kind];
                }
                if ended {
                    finished.add(&b.info, within(&b.info, &constrained));
                }
            }
            let next = values_of(&agent, &Tensor::from_vec(next_state, (e, sd), &device)?)?;
            for i in 0..e {
                rollout.values[base + i] = values[i][0];
                rollout.next_values[base + i] = next[i][0];
                for j in 0..k {
                    rollout.cost_values[(base + i) * k + j] = values[i][j + 1];
                    rollout.next_cost_values[(base + i) * k + j] = next[i][j + 1];
                }
            }
        }
        env_steps += per_iteration;
        progress.set_position(env_steps.min(config.total_env_steps));

        // 2. Advantages, multipliers.
        rollout.compute_advantages(p.gamma, p.gae_lambda)?;
        if finished.episodes() > 0 {
            let cost = finished.cost_mean();
            for (j, m) in multipliers.iter_mut().enumerate() {
                let (kind, budget) = constrained[j];
                m.update(cost[kind], f64::from(budget))?;
            }
        }
        let lambda: Vec<f32> = multipliers.iter().map(|m| m.value() as f32).collect();
        let mut advantages = if k > 0 {
            lagrangian_advantages(&rollout.advantages, &rollout.cost_advantages, &lambda)?
        } else {
            rollout.advantages.clone()
        };
        normalise(&mut advantages);
        let old_values: Vec<Vec<f32>> = (0..=k)
            .map(|c| {
                (0..rollout.len())
                    .map(|i| {
                        let v = if c == 0 {
                            rollout.values[i]
                        } else {
                            rollout.cost_values[i * k + c - 1]
                        };
                        agent.norms[c].normalise(v)
                    })
                    .collect()
            })
            .collect();
        let targets: Vec<Vec<f32>> = (0..=k)
            .map(|c| {
                (0..rollout.len())
                    .map(|i| {
                        if c == 0 {
                            rollout.returns[i]
                        } else {
                            rollout.cost_returns[i * k + c - 1]
                        }
                    })
                    .collect()
            })
            .collect();
        for (norm, t) in agent.norms.iter_mut().zip(&targets) {
            norm.update(t);
        }

        // 3. PPO epochs.
        let (mut kl, mut entropy, mut active_entropy) = (0.0, None, None);
        'epochs: for _ in 0..p.epochs {
            for idx in rollout.minibatches(p.minibatches, &mut rng)? {
                let m = idx.len();
                let gather = |src: &[f32], w: usize| -> Vec<f32> {
                    idx.iter()
                        .flat_map(|&i| src[i * w..(i + 1) * w].iter().copied())
                        .collect()
                };
                let obs = Tensor::from_vec(gather(&rollout.obs, n * o), (m, n, o), &device)?;
                let avail: Vec<u8> = idx
                    .iter()
                    .flat_map(|&i| {
                        rollout.avail[i * n * n_actions..(i + 1) * n * n_actions]
                            .iter()
                            .copied()
                    })
                    .collect();
                let avail = Tensor::from_vec(avail, (m, n, n_actions), &device)?;
                let acts: Vec<u32> = idx
                    .iter()
                    .flat_map(|&i| rollout.actions[i * n..(i + 1) * n].iter().copied())
                    .collect();
                let acts = Tensor::from_vec(acts, (m, n), &device)?;
                let old_lp = Tensor::from_vec(gather(&rollout.log_probs, n), (m, n), &device)?;
                let adv: Vec<f32> = idx.iter().map(|&i| advantages[i]).collect();
                let adv = Tensor::from_vec(adv, (m, 1), &device)?
                    .broadcast_as((m, n))?
                    .contiguous()?;
                let ev = agent.actor.evaluate(
                    &PolicyBatch {
                        obs: &obs,
                        avail: Some(&avail),
                    },
                    &acts,
                )?;
                if entropy.is_none() {
                    entropy = Some(f64::from(ev.entropy.mean_all()?.to_scalar::<f32>()?));
                    let active = avail
                        .to_dtype(DType::F32)?
                        .sum(2)?
                        .gt(1.5)?
                        .to_dtype(DType::F32)?;
                    let count = f64::from(active.sum_all()?.to_scalar::<f32>()?);
                    let total = f64::from((&ev.entropy * &active)?.sum_all()?.to_scalar::<f32>()?);
                    active_entropy = Some(if count > 0.0 { total / count } else { 0.0 });
                }
                let surrogate = clipped_surrogate(&ev.log_probs, &old_lp, &adv, p.clip, None)?;
                let loss = (surrogate - (ev.entropy.mean_all()? * entropy_coef.value())?)?;
                check_finite(&loss, "actor", env_steps)?;
                actor_opt.step(&loss.backward()?, p.actor_lr)?;
                let state = Tensor::from_vec(gather(&rollout.critic_input, sd), (m, sd), &device)?;
                for c in 0..=k {
                    let v = agent.critics[c].values(&state)?;
                    let old: Vec<f32> = idx.iter().map(|&i| old_values[c][i]).collect();
                    let target: Vec<f32> = idx
                        .iter()
                        .map(|&i| agent.norms[c].normalise(targets[c][i]))
                        .collect();
                    let vl = clipped_value_loss(
                        &v,
                        &Tensor::from_vec(old, m, &device)?,
                        &Tensor::from_vec(target, m, &device)?,
                        p.value_clip,
                    )?;
                    check_finite(&vl, "critic", env_steps)?;
                    critic_opts[c].step(&vl.backward()?, p.critic_lr)?;
                }
                kl = approx_kl(
                    &agent
                        .actor
                        .evaluate(
                            &PolicyBatch {
                                obs: &obs,
                                avail: Some(&avail),
                            },
                            &acts,
                        )?
                        .log_probs,
                    &old_lp,
                )?;
                if p.target_kl.is_some_and(|t| kl > t) {
                    break 'epochs;
                }
            }
        }
        let seconds = start.elapsed().as_secs_f64();
        let lambdas: Vec<f64> = multipliers.iter().map(LagrangeMultiplier::value).collect();
        if finished.episodes() > 0 {
            let mut line = line(&finished, "train", env_steps, seconds, lambdas.clone(), kl);
            line.entropy = entropy.unwrap_or(0.0);
            line.active_entropy = active_entropy.unwrap_or(0.0);
            line.entropy_coef = entropy_coef.value();
            writeln!(metrics, "{}", serde_json::to_string(&line)?)?;
        }
        if let Some(h) = active_entropy {
            entropy_coef.update(h);
        }

        // 4. Greedy evaluation.
        if env_steps >= next_eval || env_steps >= config.total_env_steps {
            next_eval += config.eval.every_steps.max(1);
            // `eval.episodes = 0` turns evaluation off; the checkpoint is still saved.
            if config.eval.episodes > 0 {
                let eval = evaluate_greedy(&agent.actor, config, &constrained)?;
                let line = line(
                    &eval,
                    "eval",
                    env_steps,
                    start.elapsed().as_secs_f64(),
                    lambdas,
                    kl,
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
            save(&agent, &config.out.join("checkpoint"), config, env_steps)?;
        }
    }
    Ok(MappoSummary {
        out: config.out.clone(),
        env_steps,
        seconds: start.elapsed().as_secs_f64(),
        eval: last_eval,
    })
}

/// `[E][1 + K]`: the reward value and every cost value, denormalised.
fn values_of(agent: &Agent, state: &Tensor) -> anyhow::Result<Vec<Vec<f32>>> {
    let cols = agent
        .critics
        .iter()
        .zip(&agent.norms)
        .map(|(c, norm)| {
            Ok(c.values(state)?
                .to_vec1::<f32>()?
                .into_iter()
                .map(|v| norm.denormalise(v))
                .collect::<Vec<f32>>())
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let e = cols[0].len();
    Ok((0..e)
        .map(|i| cols.iter().map(|c| c[i]).collect())
        .collect())
}

fn check_finite(loss: &Tensor, what: &str, env_steps: u64) -> anyhow::Result<()> {
    let v = loss.to_scalar::<f32>()?;
    if !v.is_finite() {
        bail!(
            "the {what} loss is {v} after {env_steps} env steps; the last checkpoint is kept; \
             lower ppo.actor_lr / ppo.critic_lr"
        );
    }
    Ok(())
}

fn evaluate_greedy(
    actor: &MlpActor,
    config: &MappoConfig,
    constrained: &[(usize, f32)],
) -> anyhow::Result<EpisodeTally> {
    let device = Device::Cpu;
    let e = config.envs.min(config.eval.episodes).max(1);
    let envs = (0..e)
        .map(|_| madt_envs::make_env(&config.env))
        .collect::<Result<Vec<_>, _>>()?;
    // Evaluation episodes are the same at every evaluation, apart from training's.
    let mut vec = VecEnv::new(envs, derive_seed(config.seed, 0xE7A1, 0), 1)?;
    let spec = vec.spec().clone();
    let (n, o, a) = (
        spec.n_agents(),
        spec.obs_dim(),
        spec.n_actions().unwrap_or(0),
    );
    vec.reset()?;
    // Env i runs its own share of the episodes (i, i + e, ...), so short episodes are not
    // over-represented.
    let quota: Vec<usize> = (0..e)
        .map(|i| config.eval.episodes.saturating_sub(i).div_ceil(e))
        .collect();
    let mut count = vec![0usize; e];
    let mut done = EpisodeTally::default();
    let mut rng = rand::rngs::StdRng::seed_from_u64(0);
    while count.iter().zip(&quota).any(|(c, q)| c < q) {
        let mut obs = Vec::with_capacity(e * n * o);
        let mut avail = Vec::with_capacity(e * n * a);
        for i in 0..e {
            obs.extend_from_slice(&vec.buffers(i).obs);
            avail.extend_from_slice(&vec.buffers(i).avail);
        }
        let obs = Tensor::from_vec(obs, (e, n, o), &device)?;
        let avail = Tensor::from_vec(avail, (e, n, a), &device)?;
        let acted = actor.act(
            &PolicyBatch {
                obs: &obs,
                avail: Some(&avail),
            },
            ActionMode::Greedy,
            &mut rng,
        )?;
        vec.step(Actions::Discrete(
            &acted.actions.flatten_all()?.to_vec1::<u32>()?,
        ))?;
        for i in 0..e {
            if let Some(t) = vec.terminal(i)
                && count[i] < quota[i]
            {
                done.add(&t.info, within(&t.info, constrained));
                count[i] += 1;
            }
        }
    }
    Ok(done)
}

/// The actor's weights in a checkpoint directory.
const ACTOR_WEIGHTS: &str = "actor.safetensors";
/// The trainer's state (its config, env steps, value norms) in a checkpoint directory.
const TRAINER_STATE: &str = "mappo.json";

fn save(agent: &Agent, dir: &Path, config: &MappoConfig, env_steps: u64) -> anyhow::Result<()> {
    crate::run_dir::replace_dir(dir, |tmp| {
        agent.actor_vars.save(tmp.join(ACTOR_WEIGHTS))?;
        for (c, v) in agent.critic_vars.iter().enumerate() {
            v.save(tmp.join(format!("critic-{c}.safetensors")))?;
        }
        let state = serde_json::json!({
            "config": config,
            "env_steps": env_steps,
            "value_norms": agent.norms,
        });
        crate::run_dir::write_json(&tmp.join(TRAINER_STATE), &state)
    })
}

/// The actor of a `train-mappo` checkpoint directory (`runs/mappo-3m/checkpoint`), sized by the
/// config its trainer state records, for environments of `spec` (which must be the
/// environment it was trained on).
pub fn load_actor(dir: &Path, spec: &EnvSpec) -> anyhow::Result<MlpActor> {
    #[derive(Deserialize)]
    struct State {
        config: MappoConfig,
    }
    let state_path = dir.join(TRAINER_STATE);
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
    let n_actions = spec
        .n_actions()
        .context("the MAPPO actor has discrete actions")?;
    let mut vars = VarMap::new();
    let actor = mlp_actor(
        spec.n_agents(),
        spec.obs_dim(),
        n_actions,
        state.config.hidden,
        VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu),
    )?;
    let weights = dir.join(ACTOR_WEIGHTS);
    // `VarMap::load` refuses a tensor whose shape differs from the variable's.
    vars.load(&weights)
        .with_context(|| format!("{}: the actor's weights", weights.display()))?;
    Ok(actor)
}

#[cfg(test)]
mod tests {
    use super::*;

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
            let vars = VarMap::new();
            let actor = mlp_actor(
                3,
                30,
                9,
                16,
                VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu),
            )
            .unwrap();
            init_mlp(&vars, seed, 2, 3.0).unwrap();
            let e = evaluate_greedy(&actor, &config, &[]).unwrap();
            results.push((e.episodes(), e.return_mean()));
        }
        assert_ne!(results[0], results[1]);
    }
}
