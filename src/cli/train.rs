//! `so2-madt pretrain` and `so2-madt evaluate`.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use crate::evaluate::{EvalConfig, EvalReport, env_of_checkpoint, evaluate};
use crate::finetune::{FinetuneConfig, finetune};
use crate::mappo::MappoConfig;
use crate::pretrain::{PretrainConfig, pretrain};

/// What `so2-madt pretrain` trains offline.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PretrainAlgo {
    /// The Decision Transformer of SO2-MADT (with its ablations, MADT among them).
    #[value(name = "so2-madt")]
    So2Madt,
    /// Behaviour cloning of each agent's actions by an MLP actor.
    Bc,
    /// BCQ-MA: batch-constrained Q-learning on QMIX's networks, the targets' actions among
    /// those a behaviour-cloned model of the data supports.
    #[value(name = "bcq-ma")]
    BcqMa,
}

/// Arguments of `so2-madt pretrain`.
#[derive(Debug, Args)]
pub struct PretrainArgs {
    /// What to train.
    #[arg(long, value_enum, default_value_t = PretrainAlgo::So2Madt)]
    pub algo: PretrainAlgo,
    /// TOML config (see configs/, e.g. configs/pretrain-2s3z.toml, configs/bc-2s3z.toml).
    #[arg(long)]
    pub config: PathBuf,
    /// Override a config key, e.g. --set train.epochs=3 --set ablation=no_stg (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Continue the run in the config's `out` from its last checkpoint.
    #[arg(long)]
    pub resume: bool,
    /// Stop after this epoch of the schedule (continue later with --resume).
    #[arg(long, value_name = "EPOCH")]
    pub until_epoch: Option<u64>,
    /// Print the summary as one JSON object.
    #[arg(long)]
    pub json: bool,
}

/// Arguments of `so2-madt finetune`.
#[derive(Debug, Args)]
pub struct FinetuneArgs {
    /// The pre-trained checkpoint (e.g. runs/pretrain-2s3z/checkpoint); overrides the
    /// config's `checkpoint`.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// TOML config (e.g. configs/finetune-2s3z.toml).
    #[arg(long)]
    pub config: PathBuf,
    /// Override a config key, e.g. --set iterations=5 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Continue the run in the config's `out` from its last checkpoint.
    #[arg(long)]
    pub resume: bool,
    /// Print the summary as one JSON object.
    #[arg(long)]
    pub json: bool,
}

/// Arguments of `so2-madt train-mappo`.
#[derive(Debug, Args)]
pub struct TrainMappoArgs {
    /// TOML config (e.g. configs/mappo-3m.toml).
    #[arg(long)]
    pub config: PathBuf,
    /// Override a config key, e.g. --set total_env_steps=200000 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// MAPPO-L: constrain the episode cost with the config's [lagrangian] budgets; without
    /// this flag the section is ignored and plain MAPPO runs.
    #[arg(long)]
    pub lagrangian: bool,
    /// Continue the run in the config's `out` from its last checkpoint.
    #[arg(long)]
    pub resume: bool,
    /// Print the summary as one JSON object.
    #[arg(long)]
    pub json: bool,
}

/// Arguments of `so2-madt evaluate`.
#[derive(Debug, Args)]
pub struct EvaluateArgs {
    /// Checkpoint directory: a Decision Transformer's (runs/pretrain-2s3z/checkpoint) or a
    /// `train` run's MLP actors (runs/mappo-halfcheetah/checkpoint: MAPPO, MAPPO-L, HAPPO).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Environment id; defaults to the one the checkpoint was trained on.
    #[arg(long)]
    pub env: Option<String>,
    /// Episodes to run.
    #[arg(long, default_value_t = 100)]
    pub episodes: usize,
    /// Return to ask for (unscaled); defaults to the checkpoint's (Decision Transformers only).
    #[arg(long)]
    pub target_return: Option<f32>,
    /// Budget per safety kind, NAME=V (repeatable; kinds not given keep the checkpoint's: the
    /// DT's conditioning, MAPPO-L's budgets, or none).
    #[arg(long = "budget", value_name = "NAME=V")]
    pub budget: Vec<String>,
    /// Sample actions instead of taking the most likely.
    #[arg(long)]
    pub sample: bool,
    /// Seed of the episodes.
    #[arg(long, default_value_t = 1_000_000)]
    pub seed: u64,
    /// Environments stepped together.
    #[arg(long, default_value_t = 8)]
    pub envs: usize,
    /// Print the report as one JSON object.
    #[arg(long)]
    pub json: bool,
}

/// `NAME=V` pairs.
pub(crate) fn parse_budgets(args: &[String]) -> anyhow::Result<Vec<(String, f32)>> {
    args.iter()
        .map(|b| {
            let (name, value) = b
                .split_once('=')
                .with_context(|| format!("--budget {b}: expected NAME=V, e.g. unit_lost=3"))?;
            let v: f32 = value
                .parse()
                .with_context(|| format!("--budget {b}: `{value}` is not a number"))?;
            anyhow::ensure!(v.is_finite() && v > 0.0, "--budget {b}: V must be > 0");
            Ok((name.to_owned(), v))
        })
        .collect()
}

pub(crate) fn bar(len: u64, template: &str) -> ProgressBar {
    // In a process group, rank 0's bar alone.
    if !crate::distributed::world().is_root() {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(len);
    bar.set_style(ProgressStyle::with_template(template).expect("a valid template"));
    bar
}

pub(crate) fn run_pretrain(
    args: &PretrainArgs,
    out: &mut dyn std::io::Write,
) -> anyhow::Result<()> {
    if args.algo == PretrainAlgo::Bc {
        return run_bc(args, out);
    }
    if args.algo == PretrainAlgo::BcqMa {
        return run_bcq(args, out);
    }
    let config: PretrainConfig = crate::config::load(&args.config, &args.set)?;
    let progress = bar(0, "{spinner} {bar:30} step {pos}/{len}  {msg}  ETA {eta}");
    let summary = pretrain(&config, args.resume, args.until_epoch, &progress)?;
    progress.finish_and_clear();
    print_summary(&summary, args.json, out, |out| {
        writeln!(
            out,
            "pre-trained on {} for {} epochs ({} steps) in {:.0} s; run directory {}",
            summary.env,
            summary.epochs,
            summary.steps,
            summary.seconds,
            summary.out.display()
        )?;
        if let Some(m) = &summary.last {
            writeln!(
                out,
                "  last loss {:.4} (action {:.4}, q {:.4}, value {:.4}, cost {:.4}, penalty {:.4})",
                m.loss, m.action, m.q, m.value, m.cost, m.penalty
            )?;
        }
        summary
            .eval
            .as_ref()
            .map_or(Ok(()), |r| write_report(r, out))
    })
}

/// `pretrain --algo bc`.
fn run_bc(args: &PretrainArgs, out: &mut dyn std::io::Write) -> anyhow::Result<()> {
    anyhow::ensure!(
        !args.resume && args.until_epoch.is_none(),
        "--algo bc has no --resume or --until-epoch: a run takes minutes; run it again into a \
         new `out` (or after removing the stopped run's directory)"
    );
    let config: crate::bc::BcConfig = crate::config::load(&args.config, &args.set)?;
    let progress = bar(0, "{spinner} {bar:30} minibatch {pos}/{len}  ETA {eta}");
    let summary = crate::bc::train_bc(&config, &progress)?;
    progress.finish_and_clear();
    print_summary(&summary, args.json, out, |out| {
        writeln!(
            out,
            "cloned {} agent-steps of {} for {} epochs ({} steps) in {:.0} s; run directory {}",
            summary.rows,
            summary.env,
            summary.epochs,
            summary.steps,
            summary.seconds,
            summary.out.display()
        )?;
        writeln!(out, "  last loss {:.4}", summary.last_loss)?;
        summary
            .eval
            .as_ref()
            .map_or(Ok(()), |r| write_report(r, out))
    })
}

fn run_bcq(args: &PretrainArgs, out: &mut dyn std::io::Write) -> anyhow::Result<()> {
    anyhow::ensure!(
        !args.resume && args.until_epoch.is_none(),
        "--algo bcq-ma has no --resume or --until-epoch: a run takes minutes; run it again into \
         a new `out` (or after removing the stopped run's directory)"
    );
    let config: crate::bcq::BcqConfig = crate::config::load(&args.config, &args.set)?;
    let progress = bar(0, "{spinner} {bar:30} step {pos}/{len}  {msg}  ETA {eta}");
    let summary = crate::bcq::train_bcq(&config, &progress)?;
    progress.finish_and_clear();
    print_summary(&summary, args.json, out, |out| {
        writeln!(
            out,
            "BCQ-MA on {} episodes of {}: {} gradient steps in {:.0} s; run directory {}",
            summary.episodes,
            summary.env,
            summary.gradient_steps,
            summary.seconds,
            summary.out.display()
        )?;
        writeln!(
            out,
            "  behaviour model's loss {:.4}, last TD loss {:.4}",
            summary.behaviour_loss, summary.last_loss
        )?;
        summary
            .eval
            .as_ref()
            .map_or(Ok(()), |r| write_report(r, out))
    })
}

/// A run's summary as one JSON line (`--json`), or as `text` writes it for a reader.
pub(crate) fn print_summary<S: serde::Serialize>(
    summary: &S,
    json: bool,
    out: &mut dyn std::io::Write,
    text: impl FnOnce(&mut dyn std::io::Write) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    if json {
        writeln!(out, "{}", serde_json::to_string(summary)?)?;
        return Ok(());
    }
    text(out)
}

pub(crate) fn write_report(r: &EvalReport, out: &mut dyn std::io::Write) -> anyhow::Result<()> {
    let target = r.target_return.map_or_else(
        || "no return target".into(),
        |t| format!("target return {t:.1}"),
    );
    let within = if r.budgets.is_empty() {
        "no budgets".into()
    } else {
        format!("within budget {:.3}", r.within_budget)
    };
    writeln!(
        out,
        "  {} episodes of {} ({target}, {}): win rate {:.3}, return {:.2} +- {:.2}, {within}",
        r.episodes,
        r.env,
        if r.sample { "sampled" } else { "greedy" },
        r.win_rate,
        r.return_mean,
        r.return_std,
    )?;
    for ((kind, c), (_, over)) in r.cost_mean.iter().zip(&r.over_budget) {
        match r.budgets.iter().find(|(name, _)| name == kind) {
            Some((_, v)) => writeln!(
                out,
                "    cost {kind:<20} {c:8.3}  (budget {v}, exceeded in {over:.3} of episodes)"
            )?,
            None => writeln!(out, "    cost {kind:<20} {c:8.3}  (no budget)")?,
        }
    }
    Ok(())
}

pub(crate) fn run_evaluate(
    args: &EvaluateArgs,
    out: &mut dyn std::io::Write,
) -> anyhow::Result<()> {
    let env = match &args.env {
        Some(e) => e.clone(),
        None => env_of_checkpoint(&args.checkpoint).with_context(|| {
            format!(
                "{}: no trainer state says which env it was trained on; pass --env",
                args.checkpoint.display()
            )
        })?,
    };
    let config = EvalConfig {
        checkpoint: args.checkpoint.clone(),
        env,
        episodes: args.episodes,
        envs: args.envs,
        seed: args.seed,
        target_return: args.target_return,
        budgets: (!args.budget.is_empty())
            .then(|| parse_budgets(&args.budget))
            .transpose()?,
        sample: args.sample.then_some(true),
    };
    let progress = bar(
        args.episodes as u64,
        "{spinner} {bar:30} {pos}/{len} episodes  ETA {eta}",
    );
    let report = evaluate(&config, |done, _| progress.set_position(done as u64))?;
    progress.finish_and_clear();
    if args.json {
        writeln!(out, "{}", serde_json::to_string(&report)?)?;
    } else {
        write_report(&report, out)?;
    }
    Ok(())
}

pub(crate) fn run_train_mappo(
    args: &TrainMappoArgs,
    out: &mut dyn std::io::Write,
) -> anyhow::Result<()> {
    let mut config: MappoConfig = crate::config::load(&args.config, &args.set)?;
    if args.lagrangian {
        anyhow::ensure!(
            config.lagrangian.is_some(),
            "{}: --lagrangian needs a [lagrangian.budget] section (e.g. unit_lost = 2.0)",
            args.config.display()
        );
    } else {
        config.lagrangian = None;
    }
    let algo = if args.lagrangian {
        super::Algo::MappoL
    } else {
        super::Algo::Mappo
    };
    super::online::train_and_report(&config, algo, args.resume, args.json, out)
}

pub(crate) fn run_finetune(
    args: &FinetuneArgs,
    out: &mut dyn std::io::Write,
) -> anyhow::Result<()> {
    let mut sets = args.set.clone();
    if let Some(c) = &args.checkpoint {
        sets.push(format!(
            "checkpoint={}",
            toml::Value::String(c.display().to_string())
        ));
    }
    let config: FinetuneConfig = crate::config::load(&args.config, &sets)?;
    let progress = bar(
        0,
        "{spinner} {bar:30} iteration {pos}/{len}  {msg}  ETA {eta}",
    );
    let summary = finetune(&config, args.resume, &progress)?;
    progress.finish_and_clear();
    print_summary(&summary, args.json, out, |out| {
        writeln!(
            out,
            "fine-tuned {} for {} iterations ({} env steps) in {:.0} s; run directory {}",
            config.checkpoint.display(),
            summary.iterations,
            summary.env_steps,
            summary.seconds,
            summary.out.display()
        )?;
        for (label, r) in [("before", &summary.before), ("after", &summary.after)] {
            if let Some(r) = r {
                writeln!(out, "{label}:")?;
                write_report(r, out)?;
            }
        }
        Ok(())
    })
}
