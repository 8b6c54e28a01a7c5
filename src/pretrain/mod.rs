//! The offline stage (Algorithms 1 and 2 of the paper): pre-training the multi-agent Decision
//! Transformer on a dataset with the APM-weighted action loss, head regressions and the
//! safety penalty.
//!
//! A run directory holds `config.json` (the resolved config), `metrics.jsonl` (one line per
//! logged step and per evaluation), `checkpoint/` (after every epoch: weights, model config,
//! conditioning, optimiser moments, trainer state; replaced atomically) and `eval.json`.
//! `resume` continues from `checkpoint/` and gives the same weights as an uninterrupted run.

mod config;
mod loss;

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use madt_data::{Batch, Dataset, WindowSampler};
use madt_model::{
    AdamW, LrSchedule, decision_transformer, load_checkpoint, reinitialise, save_checkpoint,
};
use madt_ppo::Collective;
use madt_safety::{LagrangeMultiplier, SafetyPenalty};
use serde::{Deserialize, Serialize};

pub use config::{
    Ablation, EvalSection, LossConfig, Penalty, PretrainConfig, SamplerSection, TrainSection,
};
pub use loss::{BatchTensors, OfflineLoss, offline_loss, offline_loss_across, window_orders};

use crate::evaluate::{EvalConfig, EvalReport, evaluate};
use crate::policy::{CONDITIONING, Conditioning, task_of};
use crate::run_dir::{recover, replace_dir, write_json};

/// The checkpoint directory inside a run directory.
pub const CHECKPOINT: &str = "checkpoint";
/// The trainer state inside a checkpoint directory.
pub const TRAINER_STATE: &str = "trainer.json";
/// The optimiser moments inside a checkpoint directory.
pub const OPTIMIZER: &str = "optimizer.safetensors";
/// The metrics file inside a run directory.
pub const METRICS: &str = "metrics.jsonl";

/// Where a run stands after an epoch, saved with its checkpoint.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainerState {
    /// The env the checkpoint acts in.
    pub env: String,
    /// Epochs completed.
    pub epochs_done: u64,
    /// Optimiser steps taken.
    pub step: u64,
    /// The penalty's adaptive multipliers, one per kind.
    pub multipliers: Option<Vec<LagrangeMultiplier>>,
    /// The resolved config of the run (a resume must use the same).
    pub config: PretrainConfig,
}

/// One logged training step.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StepMetrics {
    /// `"train"`.
    pub kind: String,
    /// Epoch (0-based).
    pub epoch: u64,
    /// Optimiser steps taken, this one included.
    pub step: u64,
    /// Learning rate of this step.
    pub lr: f64,
    /// Total loss.
    pub loss: f32,
    /// APM-weighted action loss.
    pub action: f32,
    /// Q regression.
    pub q: f32,
    /// Value regression.
    pub value: f32,
    /// Cost regression.
    pub cost: f32,
    /// Safety penalty.
    pub penalty: f32,
    /// The penalty's lambda per kind.
    pub lambda: Vec<f32>,
    /// Mean predicted episode cost per kind.
    pub predicted_cost: Vec<f64>,
    /// Gradient norm before clipping.
    pub grad_norm: f64,
    /// Largest APM weight.
    pub max_weight: f32,
    /// Tokens per second over the steps since the last line.
    pub tokens_per_s: f64,
}

/// What a finished run reports.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PretrainSummary {
    /// Run directory.
    pub out: PathBuf,
    /// Environment of the dataset.
    pub env: String,
    /// Epochs and steps done.
    pub epochs: u64,
    /// Optimiser steps.
    pub steps: u64,
    /// Last logged training metrics.
    pub last: Option<StepMetrics>,
    /// Final evaluation (if `eval.episodes > 0`).
    pub eval: Option<EvalReport>,
    /// Wall time of this invocation in seconds.
    pub seconds: f64,
    /// Rank 0's collectives over the run, in a process group (`mpirun`).
    pub collectives: Option<crate::distributed::CollectiveCost>,
}

/// The device training runs on: the first CUDA GPU with the `cuda` feature, else the CPU.
pub fn device() -> anyhow::Result<Device> {
    #[cfg(feature = "cuda")]
    {
        return Ok(Device::cuda_if_available(0)?);
    }
    #[allow(unreachable_code)]
    Ok(Device::Cpu)
}

/// Runs (or with `resume`, continues) the offline stage; with `until_epoch`, stops after
/// that epoch (of the configured schedule), to be resumed later. `progress` is ticked once
/// per step and gets a short message.
///
/// In a process group ([`crate::distributed::world`], under `mpirun`), each batch of windows
/// is split across the processes, each computing its share of the loss over the whole
/// batch's counts; the gradients are summed before every step, so the run is the one
/// process's (see docs/distributed.md). Rank 0 writes the run directory and evaluates.
pub fn pretrain(
    config: &PretrainConfig,
    resume: bool,
    until_epoch: Option<u64>,
    progress: &indicatif::ProgressBar,
) -> anyhow::Result<PretrainSummary> {
    let started = std::time::Instant::now();
    let cfg = config.resolved();
    cfg.validate()?;
    let data = Dataset::open(&cfg.dataset).with_context(|| {
        format!(
            "dataset {} (make one with `so2-madt collect`)",
            cfg.dataset.display()
        )
    })?;
    let env_spec = data.manifest().env_spec.clone();
    let env = env_spec.id.clone();
    let dims = *data.dims();
    let spec = cfg.safety_spec(&env_spec.safety_kinds)?;
    let task = task_of(&env_spec)?;
    let sampler = WindowSampler::new(&data, &spec, cfg.sampler_config())?;
    let device = device()?;
    let limits = Tensor::new(spec.limits(), &device)?;
    let safety_penalty = SafetyPenalty::new(&spec, &device)?;

    // Model, optimiser and multipliers: fresh, or as the last checkpoint left them. Rank 0
    // opens the run directory and says whether the run resumes; the others read the same
    // checkpoint.
    let group = crate::distributed::world();
    let out = &cfg.out;
    let ckpt = out.join(CHECKPOINT);
    let mut resuming = [0f32];
    if group.is_root() {
        std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
        recover(&ckpt)?;
        let resume = resume && crate::run_dir::resume_from(out, &ckpt, &cfg, "pretrain")?;
        if !resume && ckpt.exists() {
            bail!(
                "{} already holds a run: pass --resume to continue it, or choose another `out`",
                out.display()
            );
        }
        resuming[0] = f32::from(u8::from(resume));
    }
    group.broadcast(&mut resuming);
    let resume = resuming[0] == 1.0;
    let (model, varmap, state) = if resume {
        crate::run_dir::verify(&ckpt)?;
        let state = load_state(&ckpt, &cfg)?;
        let (model, varmap) = load_checkpoint(&ckpt, Some(&task), &device)?;
        (model, varmap, Some(state))
    } else {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &device);
        let model = decision_transformer(&cfg.model, &task, vb)?;
        reinitialise(&varmap, cfg.train.seed)?;
        (model, varmap, None)
    };
    let mut opt = AdamW::new(model.param_groups(&varmap), cfg.train.adamw.clone())?;
    let mut multipliers = match &cfg.loss.penalty {
        Penalty::Adaptive { multiplier } => Some(
            (0..spec.len())
                .map(|_| LagrangeMultiplier::new(*multiplier))
                .collect::<Result<Vec<_>, _>>()?,
        ),
        _ => None,
    };
    let (mut epoch, mut step) = (0, 0);
    if let Some(state) = &state {
        let moments = candle_core::safetensors::load(ckpt.join(OPTIMIZER), &device)
            .with_context(|| format!("{}", ckpt.join(OPTIMIZER).display()))?;
        opt.load_state(&moments, state.step)?;
        multipliers = state.multipliers.clone();
        (epoch, step) = (state.epochs_done, state.step);
        if group.is_root() {
            crate::run_dir::truncate_metrics(&out.join(METRICS), "step", step)?;
        }
    } else if group.is_root() {
        write_json(&out.join("config.json"), &cfg)?;
        std::fs::write(out.join(METRICS), b"")?;
    }
    take_roots_parameters(&mut opt, group)?;
    let windows = sampler.windows() as u64;
    let per_epoch = {
        let all = windows.div_ceil(cfg.train.batch_size as u64);
        match cfg.train.max_steps_per_epoch {
            0 => all,
            m => m.min(all),
        }
    };
    let schedule = LrSchedule {
        peak: cfg.train.lr,
        warmup_steps: cfg.train.warmup_steps,
        total_steps: per_epoch * cfg.train.epochs,
        min_ratio: cfg.train.min_lr_ratio,
    };
    let conditioning = conditioning_of(&cfg, &data, &spec)?;
    let tokens_per_window = cfg.model.context_len * cfg.model.tokens_per_step(dims.n_agents)
        + cfg.model.conditioning_tokens();
    progress.set_length(per_epoch * cfg.train.epochs);
    progress.set_position(step);

    let mut metrics = match group.is_root() {
        true => Some(
            std::fs::OpenOptions::new()
                .append(true)
                .open(out.join(METRICS))?,
        ),
        false => None,
    };
    let mut batch = Batch::default();
    let mut last = None;
    let mut window_start = (std::time::Instant::now(), 0u64);
    let stop = until_epoch.map_or(cfg.train.epochs, |u| u.min(cfg.train.epochs));
    while epoch < stop {
        let order = sampler.epoch(cfg.train.seed, epoch);
        for ends in order.chunks(cfg.train.batch_size).take(per_epoch as usize) {
            let (mine, none) = share_of_windows(ends, group);
            sampler.fill(mine, &mut batch);
            if none {
                // This process holds none of the batch's windows: it takes part in the
                // step's collectives with one window whose every step is padding.
                batch.mask.fill(0.0);
            }
            // The acting order of each window, then the loss with agents in that order.
            let last_good = || {
                format!(
                    "stopped at epoch {epoch}, step {step} without saving; the last good checkpoint \
                     is {} ({}); lower train.lr or raise train.warmup_steps and resume",
                    ckpt.display(),
                    if ckpt.exists() {
                        format!("after epoch {epoch}")
                    } else {
                        "none yet".into()
                    }
                )
            };
            let orders = if cfg.loss.apm_order {
                window_orders(&model, &batch, &dims, spec.limits(), &device)
                    .with_context(last_good)?
            } else {
                vec![madt_credit::AgentOrder::identity(dims.n_agents); batch.batch_size]
            };
            let x = BatchTensors::new(&batch, &dims, spec.limits(), &orders, &device)?;
            let lambda: Vec<f32> = match (&cfg.loss.penalty, &multipliers) {
                (Penalty::Fixed { lambda }, _) => vec![*lambda as f32; spec.len()],
                (Penalty::Adaptive { .. }, Some(m)) => m.iter().map(|m| m.value() as f32).collect(),
                _ => vec![0.0; spec.len()],
            };
            let loss = offline_loss_across(
                &model,
                &x,
                &cfg.loss,
                Some((&safety_penalty, &lambda)),
                &limits,
                group,
            )?;
            let total = loss.total_value;
            let terms = [
                ("action", loss.action),
                ("q", loss.q),
                ("value", loss.value),
                ("cost", loss.cost),
                ("penalty", loss.penalty),
            ];
            if let Some((name, v)) = terms.iter().find(|(_, v)| !v.is_finite()) {
                bail!("the {name} loss is {v}: {}", last_good());
            }
            let lr = schedule.at(step);
            let mut gradients = opt.gradients(&loss.total.backward()?)?;
            for g in gradients.iter_mut().flatten() {
                group.sum_f32(g);
            }
            let stats = opt.step_values(&gradients, lr).with_context(last_good)?;
            if let Some(m) = &mut multipliers {
                for ((m, c), v) in m.iter_mut().zip(&loss.predicted_cost).zip(spec.limits()) {
                    m.update(*c, f64::from(*v))?;
                }
            }
            step += 1;
            progress.inc(1);
            if group.size() > 1 && step.is_multiple_of(crate::distributed::CHECK_EVERY) {
                let sum =
                    crate::distributed::checksum(opt.parameter_values()?.iter().map(Vec::as_slice));
                group.agree(&format!("the parameters after step {step}"), sum)?;
            }
            let Some(metrics) = metrics.as_mut() else {
                continue;
            };
            if step % cfg.train.log_every == 0 {
                let (t0, s0) = window_start;
                let tokens =
                    ((step - s0) as usize * cfg.train.batch_size * tokens_per_window) as f64;
                let line = StepMetrics {
                    kind: "train".into(),
                    epoch,
                    step,
                    lr,
                    loss: total,
                    action: loss.action,
                    q: loss.q,
                    value: loss.value,
                    cost: loss.cost,
                    penalty: loss.penalty,
                    lambda,
                    predicted_cost: loss.predicted_cost.clone(),
                    grad_norm: stats.grad_norm,
                    max_weight: loss.max_weight,
                    tokens_per_s: tokens / t0.elapsed().as_secs_f64().max(1e-9),
                };
                progress.set_message(format!(
                    "epoch {}/{} loss {total:.3} ({:.0} tok/s)",
                    epoch + 1,
                    cfg.train.epochs,
                    line.tokens_per_s
                ));
                writeln!(metrics, "{}", serde_json::to_string(&line)?)?;
                window_start = (std::time::Instant::now(), step);
                last = Some(line);
            }
        }
        epoch += 1;
        let Some(metrics) = metrics.as_mut() else {
            continue;
        };
        save_all(
            &ckpt,
            &env_spec,
            &model,
            &varmap,
            &opt,
            &conditioning,
            &TrainerState {
                env: env.clone(),
                epochs_done: epoch,
                step,
                multipliers: multipliers.clone(),
                config: cfg.clone(),
            },
        )?;
        let every = cfg.eval.every_epochs;
        if cfg.eval.episodes > 0 && every > 0 && epoch % every == 0 && epoch < cfg.train.epochs {
            let report = run_eval(&cfg, &ckpt, &env)?;
            writeln!(metrics, "{}", eval_line(epoch, step, &report)?)?;
        }
    }
    let eval = if let (true, Some(metrics)) = (
        cfg.eval.episodes > 0 && epoch == cfg.train.epochs,
        metrics.as_mut(),
    ) {
        progress.set_message("evaluating");
        let report = run_eval(&cfg, &ckpt, &env)?;
        writeln!(metrics, "{}", eval_line(epoch, step, &report)?)?;
        write_json(&out.join("eval.json"), &report)?;
        Some(report)
    } else {
        None
    };
    Ok(PretrainSummary {
        out: out.clone(),
        env,
        epochs: epoch,
        steps: step,
        last,
        eval,
        seconds: started.elapsed().as_secs_f64(),
        collectives: (group.size() > 1).then(|| group.cost()),
    })
}

/// This process's share of a batch's windows `ends` (consecutive, by rank), and whether it
/// holds none (then the first window, to be masked out).
fn share_of_windows<'a>(ends: &'a [u32], group: &crate::distributed::Group) -> (&'a [u32], bool) {
    let (r, n, len) = (group.rank(), group.size(), ends.len());
    let mine = &ends[r * len / n..(r + 1) * len / n];
    match mine.is_empty() {
        true => (&ends[..1], true),
        false => (mine, false),
    }
}

/// Every parameter set to rank 0's.
fn take_roots_parameters(opt: &mut AdamW, group: &crate::distributed::Group) -> anyhow::Result<()> {
    if group.size() == 1 {
        return Ok(());
    }
    let mut values = opt.parameter_values()?;
    for v in &mut values {
        group.broadcast(v);
    }
    Ok(opt.set_parameter_values(&values)?)
}

/// How the trained checkpoint is asked to act: the configured (or the data's best) return,
/// the config's budgets, greedy actions, agents ordered as trained.
fn conditioning_of(
    cfg: &PretrainConfig,
    data: &Dataset,
    spec: &madt_safety::SafetySpec,
) -> anyhow::Result<Conditioning> {
    let target_return = match cfg.eval.target_return {
        Some(r) => r,
        None => data
            .episode_ranges()
            .iter()
            .map(|r| {
                data.columns().reward[r.start..r.start + r.len]
                    .iter()
                    .sum::<f32>()
            })
            .fold(f32::NEG_INFINITY, f32::max),
    };
    Ok(Conditioning {
        target_return,
        rtg_scale: cfg.sampler.rtg_scale,
        budgets: spec
            .names()
            .map(str::to_owned)
            .zip(spec.limits().iter().copied())
            .collect(),
        stg_scale: spec.limits().to_vec(),
        apm_order: cfg.loss.apm_order,
        sample: cfg.eval.sample,
    })
}

fn run_eval(cfg: &PretrainConfig, ckpt: &Path, env: &str) -> anyhow::Result<EvalReport> {
    evaluate(
        &EvalConfig {
            checkpoint: ckpt.to_path_buf(),
            env: env.to_owned(),
            episodes: cfg.eval.episodes,
            envs: cfg.eval.envs,
            seed: cfg.eval.seed,
            target_return: None,
            budgets: None,
            sample: None,
        },
        |_, _| {},
    )
}

fn eval_line(epoch: u64, step: u64, report: &EvalReport) -> anyhow::Result<String> {
    let mut v = serde_json::to_value(report)?;
    let obj = v.as_object_mut().expect("a report is an object");
    obj.insert("kind".into(), "eval".into());
    obj.insert("epoch".into(), epoch.into());
    obj.insert("step".into(), step.into());
    Ok(serde_json::to_string(&v)?)
}

/// Writes the whole checkpoint, replacing the previous one atomically.
fn save_all(
    dir: &Path,
    env: &madt_envs::EnvSpec,
    model: &madt_model::DecisionTransformer,
    varmap: &VarMap,
    opt: &AdamW,
    conditioning: &Conditioning,
    state: &TrainerState,
) -> anyhow::Result<()> {
    replace_dir(dir, Some(env), |tmp| {
        save_checkpoint(tmp, model, varmap)?;
        candle_core::safetensors::save(&opt.state(), tmp.join(OPTIMIZER))?;
        write_json(&tmp.join(CONDITIONING), conditioning)?;
        write_json(&tmp.join(TRAINER_STATE), state)
    })
}

/// The trainer state of the checkpoint in `dir`, which must come from a run with `cfg`.
fn load_state(dir: &Path, cfg: &PretrainConfig) -> anyhow::Result<TrainerState> {
    let path = dir.join(TRAINER_STATE);
    let text = std::fs::read(&path).with_context(|| {
        format!(
            "{}: not a pre-training checkpoint (no {TRAINER_STATE}): `pretrain --resume` \
             continues a run of `pretrain`",
            dir.display()
        )
    })?;
    let state: TrainerState = serde_json::from_slice(&text).with_context(|| {
        format!(
            "{}: not a pre-training checkpoint's state: `pretrain --resume` continues a run of \
             `pretrain`",
            path.display()
        )
    })?;
    if &state.config != cfg {
        bail!(
            "{}: the run was started with another config (differs at {}); resume with the same \
             config and --set values",
            dir.display(),
            crate::run_dir::differs_at(&state.config, cfg)?
        );
    }
    Ok(state)
}
