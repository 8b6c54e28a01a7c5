//! The whole paper pipeline in one call, as `examples/smac_2s3z.rs` and
//! `examples/mamujoco_halfcheetah.rs` run it: (train a behaviour policy,) collect a dataset,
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
/// The embedded pre-training config for HalfCheetah (`configs/pretrain-halfcheetah.toml`).
pub const PRETRAIN_HALFCHEETAH: &str = include_str!("../configs/pretrain-halfcheetah.toml");
/// The embedded fine-tuning config for HalfCheetah (`configs/finetune-halfcheetah.toml`).
pub const FINETUNE_HALFCHEETAH: &str = include_str!("../configs/finetune-halfcheetah.toml");

/// Where the behaviour data comes from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BehaviourSource {
    /// A policy `collect --policy` names that needs no training (SMAC's heuristic and its
    /// tempers, `random`, `checkpoint:DIR`, `mappo:DIR`).
    Named {
        /// As `collect --policy` takes it.
        policy: String,
    },
    /// A MAPPO policy trained first, as `train --algo mappo --env ENV` does on its embedded
    /// defaults with these overrides; the data comes from its checkpoint (`mappo:DIR`).
    Mappo {
        /// `--set` overrides of the MAPPO config.
        sets: Vec<String>,
    },
}

/// What to run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PipelineConfig {
    /// Report directory.
    pub out: PathBuf,
    /// Environment id.
    pub env: String,
    /// The behaviour policy of the data.
    pub behaviour: BehaviourSource,
    /// Behaviour data: the policy's episodes at this quality.
    pub quality: Quality,
    /// Episodes to collect.
    pub episodes: usize,
    /// Seed of the data (the stages have their own in their configs).
    pub seed: u64,
    /// The pre-training config (TOML text) that `pretrain_sets` override.
    pub pretrain_config: String,
    /// `--set` overrides of the pre-training config.
    pub pretrain_sets: Vec<String>,
    /// The fine-tuning config (TOML text) that `finetune_sets` override.
    pub finetune_config: String,
    /// `--set` overrides of the fine-tuning config.
    pub finetune_sets: Vec<String>,
}

impl PipelineConfig {
    /// The main job's defaults: SMAC's heuristic on `smac:2s3z` (about 2 minutes on 2 cores).
    pub fn smac_2s3z(out: impl Into<PathBuf>) -> Self {
        Self {
            out: out.into(),
            env: "smac:2s3z".into(),
            behaviour: BehaviourSource::Named {
                policy: "heuristic".into(),
            },
            quality: Quality::Good,
            episodes: 1000,
            seed: 1,
            pretrain_config: PRETRAIN_2S3Z.into(),
            pretrain_sets: vec!["train.epochs=2".into()],
            finetune_config: FINETUNE_2S3Z.into(),
            finetune_sets: vec!["iterations=10".into()],
        }
    }

    /// Multi-agent MuJoCo's HalfCheetah-2x3 (real MuJoCo, the `mujoco` feature): MAPPO
    /// trained for 1 M env steps (seed 1) as the behaviour policy, 100 episodes of it at
    /// medium quality, SO2-MADT pre-trained on them and fine-tuned with the velocity budget's
    /// cost term (about 3.5 minutes on 2 cores).
    pub fn mamujoco_halfcheetah(out: impl Into<PathBuf>) -> Self {
        Self {
            out: out.into(),
            env: "mamujoco:HalfCheetah-2x3".into(),
            behaviour: BehaviourSource::Mappo {
                sets: vec!["seed=1".into()],
            },
            quality: Quality::Medium,
            episodes: 100,
            seed: 12,
            pretrain_config: PRETRAIN_HALFCHEETAH.into(),
            pretrain_sets: Vec::new(),
            finetune_config: FINETUNE_HALFCHEETAH.into(),
            finetune_sets: Vec::new(),
        }
    }

    /// The stages [`run`] announces.
    pub fn stages(&self) -> usize {
        match self.behaviour {
            BehaviourSource::Named { .. } => 5,
            BehaviourSource::Mappo { .. } => 6,
        }
    }
}

/// Wall time per stage, seconds.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize)]
pub struct StageSeconds {
    /// Training the behaviour policy (0 for a named one).
    pub behaviour: f64,
    /// Collecting the dataset.
    pub collect: f64,
    /// Pre-training, its evaluation included.
    pub pretrain: f64,
    /// Fine-tuning, its evaluations included.
    pub finetune: f64,
}

/// The headline numbers and where everything is.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PipelineReport {
    /// Environment.
    pub env: String,
    /// The behaviour data's win rate and mean return.
    pub data: (f64, f64),
    /// The behaviour data's mean episode cost per safety kind.
    pub data_cost: Vec<f64>,
    /// Greedy evaluation after pre-training.
    pub pretrained: EvalReport,
    /// Greedy evaluation after fine-tuning.
    pub finetuned: EvalReport,
    /// Report directory.
    pub out: PathBuf,
    /// Wall time per stage.
    pub seconds: StageSeconds,
}

impl PipelineReport {
    /// The headline table: the data, then the pre-trained and fine-tuned policies' win rate,
    /// return, fraction of episodes within budget and mean episode cost per kind (budget);
    /// then the stages' wall times.
    pub fn table(&self) -> String {
        let (win, ret) = self.data;
        let data_cost: Vec<String> = (self.pretrained.cost_mean.iter().zip(&self.data_cost))
            .map(|((k, _), c)| format!("{k} {c:.2}"))
            .collect();
        let mut s = format!(
            "{:<12} {:>8} {:>8} {:>14}  mean episode cost per kind (budget)\n\
             {:<12} {win:>8.3} {ret:>8.2} {:>14}  {}\n",
            "policy",
            "win rate",
            "return",
            "within budget",
            "data",
            "",
            data_cost.join(", ")
        );
        for (name, r) in [
            ("pre-trained", &self.pretrained),
            ("fine-tuned", &self.finetuned),
        ] {
            let costs: Vec<String> = (r.cost_mean.iter().zip(&r.budgets))
                .map(|((k, c), (_, v))| format!("{k} {c:.2} ({v})"))
                .collect();
            s += &format!(
                "{name:<12} {:>8.3} {:>8.2} {:>14.3}  {}\n",
                r.win_rate,
                r.return_mean,
                r.within_budget,
                costs.join(", ")
            );
        }
        let t = &self.seconds;
        let behaviour = if t.behaviour > 0.0 {
            format!("behaviour {:.0} s, ", t.behaviour)
        } else {
            String::new()
        };
        s += &format!(
            "\n{} greedy episodes each; {behaviour}collect {:.0} s, pre-train {:.0} s, \
             fine-tune {:.0} s\n",
            self.pretrained.episodes, t.collect, t.pretrain, t.finetune
        );
        s
    }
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

/// [`run`] on a terminal: each stage announced as `[n/N] name` above a progress bar.
pub fn run_with_progress(config: &PipelineConfig) -> anyhow::Result<PipelineReport> {
    let bar = indicatif::ProgressBar::new(0);
    let (mut n, stages) = (0, config.stages());
    let report = run(
        config,
        |stage| {
            n += 1;
            bar.set_position(0);
            bar.set_message(String::new());
            bar.println(format!("[{n}/{stages}] {stage}"));
        },
        &bar,
    )?;
    bar.finish_and_clear();
    Ok(report)
}

/// Runs the pipeline; `stage(name)` announces each stage, `bar` shows its progress.
pub fn run(
    config: &PipelineConfig,
    mut stage: impl FnMut(&str),
    bar: &indicatif::ProgressBar,
) -> anyhow::Result<PipelineReport> {
    let out = &config.out;
    claim(out)?;
    let mut seconds = StageSeconds::default();
    let policy: PolicyName = match &config.behaviour {
        BehaviourSource::Named { policy } => policy
            .parse()
            .map_err(|e: String| anyhow::anyhow!("behaviour policy: {e}"))?,
        BehaviourSource::Mappo { sets } => {
            let mut sets = sets.clone();
            let run = out.join("behaviour");
            sets.push(format!(
                "out={}",
                toml::Value::String(run.display().to_string())
            ));
            let mappo =
                crate::cli::online_config(crate::cli::Algo::Mappo, Some(&config.env), None, &sets)?;
            replace_own(out, &mappo.out)?;
            stage("training the behaviour policy (MAPPO)");
            let t = std::time::Instant::now();
            crate::mappo::train_mappo(&mappo, false, bar)?;
            seconds.behaviour = t.elapsed().as_secs_f64();
            PolicyName::Mappo(vec![mappo.out.join("checkpoint")])
        }
    };
    let t0 = std::time::Instant::now();
    let data = out.join("data");
    stage("collecting the dataset");
    replace_own(out, &data)?;
    let manifest = collect(
        &CollectConfig {
            env: config.env.clone(),
            policy,
            quality: config.quality,
            episodes: config.episodes,
            seed: config.seed,
            envs: 16,
            shard_bytes: 64 << 20,
            out: data.clone(),
        },
        |done, _| bar.set_position(done as u64),
    )?;
    seconds.collect = t0.elapsed().as_secs_f64();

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
    let pre: PretrainConfig = config_of(&config.pretrain_config, &pre_sets)?;
    replace_own(out, &pre.out)?;
    stage("pre-training SO2-MADT offline");
    let t1 = std::time::Instant::now();
    let summary = pretrain(&pre, false, None, bar)?;
    let pretrained = summary
        .eval
        .context("pre-training evaluates its checkpoint (eval.episodes > 0)")?;
    seconds.pretrain = t1.elapsed().as_secs_f64();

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
    let ft: FinetuneConfig = config_of(&config.finetune_config, &ft_sets)?;
    replace_own(out, &ft.out)?;
    stage("fine-tuning online");
    let t2 = std::time::Instant::now();
    finetune(&ft, false, bar)?;
    seconds.finetune = t2.elapsed().as_secs_f64();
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
        data_cost: manifest.measured.cost_mean.clone(),
        pretrained,
        finetuned,
        out: out.clone(),
        seconds,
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
