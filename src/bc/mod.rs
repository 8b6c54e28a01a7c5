//! Behaviour cloning (BC), the paper's simplest offline baseline, written top to bottom: the
//! agents' actions in a dataset imitated by MAPPO's MLP actors, by maximum likelihood.
//!
//! 1. Every step of the dataset gives a row per agent: its observation, its action mask and
//!    the action it took.
//! 2. Each epoch visits the steps in a seeded order, in minibatches. Each actor (the shared
//!    one, or each agent's own) takes one AdamW step per minibatch on the mean negative
//!    log-likelihood of its rows' actions: the masked categorical's for discrete actions, the
//!    Gaussian's for continuous ones (its state-independent log-std learns the data's spread).
//! 3. The checkpoint holds the actors and their shape (`actors.json`), so `evaluate` and
//!    `collect --policy mappo:DIR` take it as they take a `train` run's; greedy episodes judge
//!    the cloned policy at the end.
//!
//! A run takes seconds to minutes, so it has no `--resume`: a stopped run is run again, into a
//! new `out` or after its directory is removed. Whatever the evaluation needs (its
//! environment, the budgets' kinds) is checked before training.
//!
//! ```no_run
//! # fn main() -> anyhow::Result<()> {
//! let text = "dataset = \"data/2s3z-good\"\nout = \"runs/bc-2s3z\"\n";
//! let config: so2_madt::bc::BcConfig = so2_madt::config::from_table(toml::from_str(text)?)?;
//! let summary = so2_madt::bc::train_bc(&config, &indicatif::ProgressBar::hidden())?;
//! println!("greedy win rate {:?}", summary.eval.map(|e| e.win_rate));
//! # Ok(())
//! # }
//! ```

mod config;

use std::io::Write;

use anyhow::Context;
use madt_data::Dataset;
use madt_envs::seed::{SplitMix64, derive_seed};
use madt_model::{AdamWConfig, FlatAdamW};
use serde::{Deserialize, Serialize};

pub use config::{BcConfig, BcEvalSection};

use crate::env_factory::EnvFactory;
use crate::evaluate::{EvalConfig, EvalReport, check_budget, evaluate_on};
use crate::mappo::{
    ActorBatch, ActorTapes, Actors, ActorsState, GradShare, backward_and_step, forward_actor,
    gather_agents, save_actors_checkpoint,
};

/// The trainer's own file in the checkpoint: the config it ran and how far.
const TRAINER_STATE: &str = "bc.json";

/// What a run did.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct BcSummary {
    /// The run directory.
    pub out: std::path::PathBuf,
    /// The dataset's environment.
    pub env: String,
    /// Agent-steps imitated per epoch.
    pub rows: usize,
    /// Epochs run.
    pub epochs: usize,
    /// AdamW steps of each actor.
    pub steps: u64,
    /// The last epoch's mean negative log-likelihood per agent-step.
    pub last_loss: f64,
    /// The greedy episodes after training (none with `eval.episodes = 0`).
    pub eval: Option<EvalReport>,
    /// Wall time, seconds.
    pub seconds: f64,
}

/// One line of `metrics.jsonl`: an epoch's mean loss (`train`), or the final evaluation
/// (`eval`, the report's fields inline, as pre-training's evaluation lines have them, so that
/// `report` reads them).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct BcMetrics {
    /// `train` or `eval`.
    pub kind: String,
    /// Epochs done (`train`: the one the line sums up is the last of them).
    pub epoch: usize,
    /// AdamW steps of each actor so far.
    pub step: u64,
    /// The epoch's mean negative log-likelihood per agent-step (`train`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub loss: Option<f64>,
    /// The greedy episodes' report (`eval`).
    #[serde(flatten)]
    pub eval: Option<EvalReport>,
}

/// `bc.json`.
#[derive(Debug, Serialize, Deserialize)]
struct TrainerState {
    config: BcConfig,
    epochs: usize,
    steps: u64,
}

/// Clones the behaviour of `config.dataset`, evaluating on the registry's environment of the
/// dataset's id.
pub fn train_bc(config: &BcConfig, progress: &indicatif::ProgressBar) -> anyhow::Result<BcSummary> {
    let data = open(config)?;
    let env = data.manifest().env_id.clone();
    run(config, data, &crate::env_factory::registry(&env), progress)
}

/// [`train_bc`] evaluating on the environments `make_env` makes (a user's own, whose spec is
/// the dataset's).
pub fn train_bc_on(
    config: &BcConfig,
    progress: &indicatif::ProgressBar,
    make_env: EnvFactory<'_>,
) -> anyhow::Result<BcSummary> {
    let data = open(config)?;
    run(config, data, make_env, progress)
}

fn open(config: &BcConfig) -> anyhow::Result<Dataset> {
    config.validate()?;
    open_for(&config.dataset, &config.out)
}

/// The dataset at `dataset` for an offline run into `out`, which must hold no run yet.
pub(crate) fn open_for(
    dataset: &std::path::Path,
    out: &std::path::Path,
) -> anyhow::Result<Dataset> {
    crate::run_dir::ensure_fresh(out)?;
    Dataset::open(dataset).with_context(|| format!("opening the dataset {}", dataset.display()))
}

fn run(
    config: &BcConfig,
    data: Dataset,
    make_env: EnvFactory<'_>,
    progress: &indicatif::ProgressBar,
) -> anyhow::Result<BcSummary> {
    let start = std::time::Instant::now();
    let spec = data.manifest().env_spec.clone();
    let dims = *data.dims();
    let steps_in_data = data.steps();
    anyhow::ensure!(
        steps_in_data > 0,
        "{}: no steps to imitate",
        config.dataset.display()
    );
    // Everything that can refuse the run before it writes anything: the actors (a dataset
    // they cannot act on), the evaluation's environment and budgets.
    let mut actors = Actors::for_spec(&spec, config.hidden, false, config.share_actor, |a| {
        derive_seed(config.seed, 0xAC, a)
    })?;
    for (kind, v) in &config.budget {
        check_budget(&spec, kind, *v, &format!("[budget] {kind} = {v}"))?;
    }
    if config.eval.episodes > 0 {
        let env = make_env()?;
        anyhow::ensure!(
            env.spec() == &spec,
            "the evaluation's environments ({}) are not those the dataset was recorded on ({})",
            env.spec().id,
            spec.id
        );
    }
    std::fs::create_dir_all(&config.out)?;
    crate::run_dir::write_json(&config.out.join("config.json"), config)?;
    let mut metrics =
        std::io::BufWriter::new(std::fs::File::create(config.out.join("metrics.jsonl"))?);

    // 1-2. Epochs of minibatches of steps, each actor on its agents' rows.
    let schedule = Schedule {
        seed: config.seed,
        epochs: config.epochs,
        batch_size: config.batch_size,
        lr: config.lr,
        max_grad_norm: config.max_grad_norm,
    };
    let (steps, last_loss) = fit(
        &mut actors,
        &data,
        &schedule,
        progress,
        |epoch, steps, loss| {
            let line = BcMetrics {
                kind: "train".into(),
                epoch,
                step: steps,
                loss: Some(loss),
                eval: None,
            };
            writeln!(metrics, "{}", serde_json::to_string(&line)?)?;
            Ok(metrics.flush()?)
        },
    )?;

    // 3. The checkpoint, then the greedy episodes.
    let ckpt = config.out.join("checkpoint");
    let state = ActorsState {
        env: spec.id.clone(),
        hidden: config.hidden,
        share_actor: config.share_actor,
    };
    save_actors_checkpoint(&ckpt, &spec, &actors, &state, |tmp| {
        let trainer = TrainerState {
            config: config.clone(),
            epochs: config.epochs,
            steps,
        };
        crate::run_dir::write_json(&tmp.join(TRAINER_STATE), &trainer)
    })?;
    let eval = if config.eval.episodes > 0 {
        let report = final_evaluation(ckpt, &spec, &config.eval, &config.budget, make_env)?;
        let line = BcMetrics {
            kind: "eval".into(),
            epoch: config.epochs,
            step: steps,
            loss: None,
            eval: Some(report.clone()),
        };
        writeln!(metrics, "{}", serde_json::to_string(&line)?)?;
        Some(report)
    } else {
        None
    };
    metrics.flush()?;
    Ok(BcSummary {
        out: config.out.clone(),
        env: spec.id,
        rows: steps_in_data * dims.n_agents,
        epochs: config.epochs,
        steps,
        last_loss,
        eval,
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// The greedy episodes `eval` asks for of the offline learner's checkpoint `ckpt` (on
/// environments of `spec`), judged against `budget`.
pub(crate) fn final_evaluation(
    ckpt: std::path::PathBuf,
    spec: &madt_envs::EnvSpec,
    eval: &BcEvalSection,
    budget: &std::collections::BTreeMap<String, f32>,
    make_env: EnvFactory<'_>,
) -> anyhow::Result<EvalReport> {
    let e = EvalConfig {
        checkpoint: ckpt,
        env: spec.id.clone(),
        episodes: eval.episodes,
        envs: 8,
        seed: eval.seed,
        target_return: None,
        budgets: (!budget.is_empty())
            .then(|| budget.iter().map(|(k, v)| (k.clone(), *v)).collect()),
        sample: None,
    };
    evaluate_on(&e, make_env, |_, _| {})
}

/// How the actors learn the data's actions: the seed of the minibatches' order, the passes,
/// the dataset steps per minibatch, AdamW's rate and the gradient clip.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Schedule {
    pub seed: u64,
    pub epochs: usize,
    pub batch_size: usize,
    pub lr: f64,
    pub max_grad_norm: f64,
}

/// Fits `actors` to the actions of `data` by maximum likelihood (steps 1-2 of the module's
/// docs), `on_epoch(epochs done, steps, mean loss)` after each epoch; returns the steps each
/// actor took and the last epoch's loss.
pub(crate) fn fit(
    actors: &mut Actors,
    data: &Dataset,
    schedule: &Schedule,
    progress: &indicatif::ProgressBar,
    mut on_epoch: impl FnMut(usize, u64, f64) -> anyhow::Result<()>,
) -> anyhow::Result<(u64, f64)> {
    let (cols, dims) = (data.columns(), *data.dims());
    let steps_in_data = data.steps();
    let adam = AdamWConfig {
        weight_decay: 0.0,
        max_grad_norm: Some(schedule.max_grad_norm),
        ..AdamWConfig::default()
    };
    let mut opts = (actors.policies().iter())
        .map(|p| FlatAdamW::new(p.n_params(), Vec::new(), adam.clone()))
        .collect::<Result<Vec<_>, _>>()?;
    let first = &actors.policies()[0];
    let mut grads = vec![0f32; first.net().n_params()];
    let mut log_std_grads = vec![0f32; first.act_dim()];
    let mut tapes = vec![ActorTapes::default(); actors.policies().len()];
    let mut batch = ActorBatch::default();
    let (n, discrete) = (dims.n_agents, dims.discrete);
    let per_agent_action = if discrete { 1 } else { dims.action_dim / n };
    let batches_per_epoch = steps_in_data.div_ceil(schedule.batch_size);
    progress.set_length((schedule.epochs * batches_per_epoch) as u64);
    let (mut steps, mut last_loss) = (0u64, f64::NAN);
    for epoch in 0..schedule.epochs {
        let mut order: Vec<usize> = (0..steps_in_data).collect();
        let mut shuffle = SplitMix64::new(derive_seed(schedule.seed, 0xBC, epoch as u64));
        for i in (1..order.len()).rev() {
            order.swap(i, shuffle.below(i + 1));
        }
        let (mut loss_sum, mut rows_seen) = (0.0f64, 0usize);
        for chunk in order.chunks(schedule.batch_size) {
            for a in 0..actors.policies().len() {
                let agents = actors.agents_of(a);
                let rows = || chunk.iter().copied();
                gather_agents(
                    &mut batch.obs,
                    &cols.obs,
                    rows(),
                    n,
                    agents.clone(),
                    dims.obs_dim,
                );
                if discrete {
                    let na = dims.action_dim;
                    gather_agents(&mut batch.avail, &cols.avail, rows(), n, agents.clone(), na);
                    gather_agents(&mut batch.actions, &cols.actions_u32, rows(), n, agents, 1);
                } else {
                    let (out, src) = (&mut batch.continuous_actions, &cols.actions_f32);
                    gather_agents(out, src, rows(), n, agents, per_agent_action);
                }
                forward_actor(&actors.policies()[a], &mut tapes[a], &mut batch, None)?;
                let count = batch.log_probs.len();
                let nll = -batch.log_probs.iter().map(|l| f64::from(*l)).sum::<f64>();
                anyhow::ensure!(
                    nll.is_finite(),
                    "epoch {epoch}: the loss is not finite (an action the data took has \
                     probability 0: is it outside its mask?)"
                );
                loss_sum += nll;
                rows_seen += count;
                batch.d_log_probs.clear();
                batch.d_log_probs.resize(count, -1.0 / count as f32);
                batch.d_entropy.clear();
                batch.d_entropy.resize(count, 0.0);
                backward_and_step(
                    &mut actors.policies_mut()[a],
                    &mut tapes[a],
                    &batch,
                    &mut grads,
                    &mut log_std_grads,
                    &mut opts[a],
                    schedule.lr,
                    GradShare::ALONE,
                )?;
            }
            steps += 1;
            progress.inc(1);
        }
        last_loss = loss_sum / rows_seen.max(1) as f64;
        on_epoch(epoch + 1, steps, last_loss)?;
    }
    Ok((steps, last_loss))
}
