//! The whole paper pipeline in one call, as `examples/smac_2s3z.rs` runs it: collect a dataset,
//! pre-train SO2-MADT, evaluate, fine-tune online, evaluate again, and write a report
//! directory (the configs used, both stages' metrics, a summary, plots).

use std::path::{Path, PathBuf};

use anyhow::Context;
use serde::{Deserialize, Serialize};

use crate::collect::{CollectConfig, PolicyName, Quality, collect};
use crate::evaluate::EvalReport;
use crate::finetune::{FinetuneConfig, finetune};
use crate::pretrain::{PretrainConfig, pretrain};
use crate::run_dir::write_json;

/// The embedded pre-training config (`configs/pretrain-2s3z.toml`).
pub const PRETRAIN_2S3Z: &str = include_str!("../configs/pretrain-2s3z.toml");
/// The embedded fine-tuning config (`configs/finetune-2s3z.toml`).
pub const FINETUNE_2S3Z: &str = include_str!("../configs/finetune-2s3z.toml");

/// What to run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PipelineConfig {
    /// Report directory.
    pub out: PathBuf,
    /// Behaviour data: episodes of SMAC's heuristic at this quality.
    pub quality: Quality,
    /// Episodes to collect.
    pub episodes: usize,
    /// Seed of the data (the stages have their own in their configs).
    pub seed: u64,
    /// `--set` overrides of the pre-training config.
    pub pretrain_sets: Vec<String>,
    /// `--set` overrides of the fine-tuning config.
    pub finetune_sets: Vec<String>,
}

impl PipelineConfig {
    /// The main job's defaults (about 8 minutes on 2 cores).
    pub fn smac_2s3z(out: impl Into<PathBuf>) -> Self {
        Self {
            out: out.into(),
            quality: Quality::Good,
            episodes: 1000,
            seed: 1,
            pretrain_sets: vec!["train.epochs=2".into()],
            finetune_sets: vec!["iterations=10".into()],
        }
    }
}

/// The headline numbers and where everything is.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PipelineReport {
    /// Environment.
    pub env: String,
    /// The behaviour data's win rate and mean return.
    pub data: (f64, f64),
    /// Greedy evaluation after pre-training.
    pub pretrained: EvalReport,
    /// Greedy evaluation after fine-tuning.
    pub finetuned: EvalReport,
    /// Report directory.
    pub out: PathBuf,
    /// Wall time per stage, seconds: collect, pretrain, finetune.
    pub seconds: (f64, f64, f64),
}

fn config_of<T: serde::de::DeserializeOwned>(text: &str, sets: &[String]) -> anyhow::Result<T> {
    let mut table: toml::Table = toml::from_str(text)?;
    for s in sets {
        crate::config::apply(&mut table, s)?;
    }
    crate::config::from_table(table)
}

/// Marks a report directory as the pipeline's, so that a later run may replace what it made.
const OWNER: &str = ".so2-madt-pipeline";

/// Takes `out` for the pipeline: a new or empty directory, or one an earlier run of it made
/// (its marker file); anything else is refused rather than written into.
fn claim(out: &Path) -> anyhow::Result<()> {
    let marker = out.join(OWNER);
    if out.exists() && !marker.exists() {
        let empty = std::fs::read_dir(out)
            .with_context(|| format!("reading {}", out.display()))?
            .next()
            .is_none();
        anyhow::ensure!(
            empty,
            "{} is not empty and was not made by the pipeline (no {OWNER}): choose another \
             --out, or remove it if it is an earlier build's report",
            out.display()
        );
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    std::fs::write(&marker, b"a report directory of `so2-madt pipeline`\n")
        .with_context(|| format!("writing {}", marker.display()))?;
    Ok(())
}

/// Removes `dir` before a stage writes it again, only when it lies inside the pipeline's own
/// `out` (an override that points a stage elsewhere leaves that directory alone: the stage
/// then refuses one that holds a run).
fn replace_own(out: &Path, dir: &Path) -> anyhow::Result<()> {
    if dir.starts_with(out) && dir != out && dir.exists() {
        std::fs::remove_dir_all(dir).with_context(|| format!("removing {}", dir.display()))?;
    }
    Ok(())
}

/// Runs the pipeline; `stage(name)` announces each stage, `bar` shows its progress.
pub fn run(
    config: &PipelineConfig,
    mut stage: impl FnMut(&str),
    bar: &indicatif::ProgressBar,
) -> anyhow::Result<PipelineReport> {
    let out = &config.out;
    claim(out)?;
    let t0 = std::time::Instant::now();
    let data = out.join("data");
    stage("collecting the dataset");
    replace_own(out, &data)?;
    let manifest = collect(
        &CollectConfig {
            env: "smac:2s3z".into(),
            policy: PolicyName::Heuristic,
            quality: config.quality,
            episodes: config.episodes,
            seed: config.seed,
            envs: 16,
            shard_bytes: 64 << 20,
            out: data.clone(),
        },
        |done, _| bar.set_position(done as u64),
    )?;
    let t_collect = t0.elapsed().as_secs_f64();

    let mut pre_sets = vec![
        format!(
            "dataset={}",
            toml::Value::String(data.display().to_string())
        ),
        format!(
            "out={}",
            toml::Value::String(out.join("pretrain").display().to_string())
        ),
    ];
    pre_sets.extend(config.pretrain_sets.iter().cloned());
    let pre: PretrainConfig = config_of(PRETRAIN_2S3Z, &pre_sets)?;
    replace_own(out, &pre.out)?;
    stage("pre-training SO2-MADT offline");
    let t1 = std::time::Instant::now();
    let summary = pretrain(&pre, false, None, bar)?;
    let pretrained = summary
        .eval
        .context("pre-training evaluates its checkpoint (eval.episodes > 0)")?;
    let t_pre = t1.elapsed().as_secs_f64();

    let mut ft_sets = vec![
        format!(
            "checkpoint={}",
            toml::Value::String(pre.out.join("checkpoint").display().to_string())
        ),
        format!(
            "out={}",
            toml::Value::String(out.join("finetune").display().to_string())
        ),
    ];
    ft_sets.extend(config.finetune_sets.iter().cloned());
    let ft: FinetuneConfig = config_of(FINETUNE_2S3Z, &ft_sets)?;
    replace_own(out, &ft.out)?;
    stage("fine-tuning online");
    let t2 = std::time::Instant::now();
    finetune(&ft, false, bar)?;
    let t_ft = t2.elapsed().as_secs_f64();
    // The fine-tuning run's own last evaluation uses its (smaller) episode count; evaluate
    // the result exactly as the pre-trained checkpoint was.
    stage("evaluating the fine-tuned policy");
    let finetuned = crate::evaluate::evaluate(
        &crate::evaluate::EvalConfig {
            checkpoint: ft.out.join("checkpoint"),
            env: pretrained.env.clone(),
            episodes: pretrained.episodes,
            envs: pre.eval.envs,
            seed: pretrained.seed,
            target_return: None,
            budgets: None,
            sample: Some(false),
        },
        |_, _| {},
    )?;
    let report = PipelineReport {
        env: pretrained.env.clone(),
        data: (manifest.measured.win_rate, manifest.measured.return_mean),
        pretrained,
        finetuned,
        out: out.clone(),
        seconds: (t_collect, t_pre, t_ft),
    };
    write_json(
        &out.join("pipeline.json"),
        &serde_json::json!({ "pipeline": config, "pretrain": pre, "finetune": ft }),
    )?;
    write_json(&out.join("report.json"), &report)?;
    stage("writing the report");
    crate::report::render(&[out.join("pretrain"), out.join("finetune")], out)?;
    Ok(report)
}
