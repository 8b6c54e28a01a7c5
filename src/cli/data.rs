//! `so2-madt collect` and `so2-madt dataset info|export|import`.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use madt_data::{Dataset, DatasetStats};
use madt_safety::SafetySpec;

use crate::collect::{CollectConfig, PolicyName, Quality, collect};

/// Arguments of `so2-madt collect`.
#[derive(Debug, Args)]
pub struct CollectArgs {
    /// Environment id, e.g. smac:2s3z.
    #[arg(long)]
    pub env: String,
    /// Behaviour policy: heuristic (SMAC's), cautious (avoids hazards, retreats when low),
    /// reckless (ignores hazards, never holds back), patient (waits for the enemy to come
    /// into range, avoids hazards), random, checkpoint:DIR (a saved
    /// Decision Transformer) or mappo:DIR (a `train` checkpoint of MAPPO, MAPPO-L or HAPPO,
    /// discrete or continuous, sampling; mappo:DIR,DIR,... draws one of several per episode).
    #[arg(long, default_value = "heuristic")]
    pub policy: PolicyName,
    /// Data quality: the policy's chance of a random action (good 0.05, medium 0.3,
    /// poor 0.7); mixed draws level and temper per episode.
    #[arg(long, value_enum, default_value = "good")]
    pub quality: Quality,
    /// Episodes to record.
    #[arg(long, default_value_t = 1000)]
    pub episodes: usize,
    /// Base seed: same seed, same dataset.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Environments stepped together.
    #[arg(long, default_value_t = 16)]
    pub envs: usize,
    /// Shard size, MiB of arrays.
    #[arg(long, default_value_t = 64)]
    pub shard_mib: usize,
    /// Output directory (must not hold a dataset already).
    #[arg(long)]
    pub out: PathBuf,
}

/// `so2-madt dataset ...`.
#[derive(Debug, Subcommand)]
pub enum DatasetCommand {
    /// Episodes, steps, return, win rate, episode cost per safety kind (mean and quantiles),
    /// and with --budget the fraction of episodes within it.
    Info {
        /// Dataset directory.
        dir: PathBuf,
        /// A safety limit, NAME=V; give one per kind to report the fraction within budget.
        #[arg(long = "budget", value_name = "NAME=V")]
        budget: Vec<String>,
        /// One JSON object instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Writes a dataset as one NumPy archive (`numpy.load` reads it; keys as D4RL's:
    /// observations, states, actions, action_masks, rewards, costs, terminals, timeouts,
    /// episode_starts, won, manifest).
    Export {
        /// Dataset directory.
        dir: PathBuf,
        /// Archive format.
        #[arg(long, value_enum, default_value = "npz")]
        format: ArchiveFormat,
        /// The archive to write (must not exist).
        #[arg(long)]
        out: PathBuf,
    },
    /// Reads a NumPy archive (ours, or `np.savez[_compressed]` of the same keys from
    /// elsewhere) into a dataset directory, validating every episode.
    Import {
        /// The archive.
        file: PathBuf,
        /// The environment it was recorded on; needed when the archive has no manifest.
        #[arg(long)]
        env: Option<String>,
        /// Shard size, MiB of arrays.
        #[arg(long, default_value_t = 64)]
        shard_mib: usize,
        /// Output directory (must not hold a dataset already).
        #[arg(long)]
        out: PathBuf,
    },
}

/// Archive formats of `dataset export`.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum ArchiveFormat {
    /// NumPy's `.npz`: a zip of `.npy` arrays.
    Npz,
}

pub(crate) fn run_collect(args: &CollectArgs, out: &mut dyn std::io::Write) -> anyhow::Result<()> {
    let config = CollectConfig {
        env: args.env.clone(),
        policy: args.policy.clone(),
        quality: args.quality,
        episodes: args.episodes,
        seed: args.seed,
        envs: args.envs,
        shard_bytes: args.shard_mib.max(1) << 20,
        out: args.out.clone(),
    };
    let bar = ProgressBar::new(args.episodes as u64);
    bar.set_style(
        ProgressStyle::with_template("{spinner} {bar:30} {pos}/{len} episodes  {msg}  ETA {eta}")
            .expect("a valid template"),
    );
    let start = std::time::Instant::now();
    let manifest = collect(&config, |episodes, steps| {
        bar.set_position(episodes as u64);
        bar.set_message(format!(
            "{:.0} steps/s",
            steps as f64 / start.elapsed().as_secs_f64().max(1e-9)
        ));
    })?;
    bar.finish_and_clear();
    let m = &manifest.measured;
    writeln!(
        out,
        "{}: {} episodes, {} steps in {} shard(s); return {:.2}, win rate {:.2}, mean cost {:?}",
        args.out.display(),
        manifest.episodes,
        manifest.steps,
        manifest.shards.len(),
        m.return_mean,
        m.win_rate,
        m.cost_mean
            .iter()
            .map(|c| (c * 100.0).round() / 100.0)
            .collect::<Vec<_>>()
    )?;
    Ok(())
}

pub(crate) fn run_dataset(
    command: &DatasetCommand,
    out: &mut dyn std::io::Write,
) -> anyhow::Result<()> {
    let (dir, budget, json) = match command {
        DatasetCommand::Info { dir, budget, json } => (dir, budget, json),
        DatasetCommand::Export {
            dir,
            format,
            out: file,
        } => {
            let ArchiveFormat::Npz = format;
            let data = Dataset::open(dir)
                .with_context(|| format!("reading the dataset in {}", dir.display()))?;
            madt_data::npz::export(&data, file)?;
            writeln!(
                out,
                "{}: {} episodes, {} steps",
                file.display(),
                data.len(),
                data.steps()
            )?;
            return Ok(());
        }
        DatasetCommand::Import {
            file,
            env,
            shard_mib,
            out: dir,
        } => {
            let spec = env
                .as_deref()
                .map(|id| madt_envs::make_env(id).map(|e| e.spec().clone()))
                .transpose()?;
            let manifest =
                madt_data::npz::import(file, spec.as_ref(), dir, shard_mib.max(&1) << 20)?;
            writeln!(
                out,
                "{}: {} episodes, {} steps of {} in {} shard(s)",
                dir.display(),
                manifest.episodes,
                manifest.steps,
                manifest.env_id,
                manifest.shards.len()
            )?;
            return Ok(());
        }
    };
    let data =
        Dataset::open(dir).with_context(|| format!("reading the dataset in {}", dir.display()))?;
    let spec = if budget.is_empty() {
        None
    } else {
        let kinds = &data.manifest().env_spec.safety_kinds;
        let given = super::train::parse_budgets(budget)?;
        let mut limits = Vec::new();
        for kind in kinds {
            let value = given
                .iter()
                .find(|(name, _)| name == kind)
                .map(|(_, v)| *v)
                .with_context(|| {
                    format!(
                        "--budget needs every safety kind ({}); `{kind}` is missing",
                        kinds.join(", ")
                    )
                })?;
            limits.push((kind.clone(), value));
        }
        Some(SafetySpec::new(limits)?)
    };
    let stats = DatasetStats::compute(&data, spec.as_ref())?;
    if *json {
        writeln!(out, "{}", serde_json::to_string(&stats)?)?;
        return Ok(());
    }
    writeln!(
        out,
        "{} ({} data from `{}`)",
        stats.env_id, stats.quality, stats.policy
    )?;
    writeln!(
        out,
        "  episodes {}, steps {}, win rate {:.3}",
        stats.episodes, stats.steps, stats.win_rate
    )?;
    let line = |name: &str, s: &madt_data::Summary| {
        format!(
            "  {name:<20} mean {:8.3}  std {:7.3}  min {:8.3}  p10 {:8.3}  p50 {:8.3}  p90 {:8.3}  p95 {:8.3}  max {:8.3}",
            s.mean, s.std, s.min, s.p10, s.p50, s.p90, s.p95, s.max
        )
    };
    writeln!(out, "{}", line("return", &stats.episode_return))?;
    writeln!(out, "{}", line("length", &stats.length))?;
    for (kind, s) in &stats.cost {
        writeln!(out, "{}", line(&format!("cost {kind}"), s))?;
    }
    if let Some(w) = stats.within_budget {
        writeln!(out, "  within budget        {w:.3} of episodes")?;
    }
    if let Some(w) = stats.won_within_budget {
        writeln!(out, "  won within budget    {w:.3} of episodes")?;
    }
    Ok(())
}
