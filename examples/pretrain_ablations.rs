//! The offline stage's measurements on the SMAC-compatible simulator (not StarCraft II):
//!
//! 1. from a `good` heuristic dataset, the pre-trained policy's greedy win rate against the
//!    data's;
//! 2. from a `mixed` dataset, the same checkpoint evaluated with a tight budget (the data's
//!    10th-percentile episode cost per kind) and a loose one (90th percentile): safety
//!    conditioning should lower the episode cost under the tight budget;
//! 3. the ablations (no STG, no APM, no penalty, MADT) from the same config, one switch each.
//!
//! `cargo run --release --example pretrain_ablations -- [--map 2s3z] [--epochs 2]
//! [--episodes 100] [--out runs/ablations]` prints a markdown table and writes
//! `OUT/<map>/results.json`. Configs: `configs/pretrain-<map>.toml` when it exists, else
//! `configs/pretrain-2s3z.toml` with the map's env.

use std::path::{Path, PathBuf};

use anyhow::Context;
use serde::Serialize;
use so2_madt::collect::{CollectConfig, PolicyName, Quality, collect};
use so2_madt::data::{Dataset, DatasetStats};
use so2_madt::evaluate::{EvalConfig, EvalReport, evaluate};
use so2_madt::pretrain::{Ablation, PretrainConfig, pretrain};

/// Limits per safety kind, `(name, V)`.
type Budget = Vec<(String, f32)>;

#[derive(Debug, Serialize)]
struct Row {
    variant: String,
    dataset: String,
    budget: String,
    report: EvalReport,
    /// `sum_s C_s / V_s` with the config's `V`.
    normalised_cost: f64,
}

fn arg(name: &str, default: &str) -> String {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1).cloned())
        .unwrap_or_else(|| default.to_owned())
}

fn dataset(map: &str, quality: Quality, dir: &Path) -> anyhow::Result<PathBuf> {
    let out = dir.join(format!("data-{}", quality.name()));
    if !out.join("manifest.json").exists() {
        collect(
            &CollectConfig {
                env: format!("smac:{map}"),
                policy: PolicyName::Heuristic,
                quality,
                episodes: 1000,
                seed: 1,
                envs: 16,
                shard_bytes: 64 << 20,
                out: out.clone(),
            },
            |_, _| {},
        )?;
    }
    Ok(out)
}

fn main() -> anyhow::Result<()> {
    let map = arg("--map", "2s3z");
    let epochs: u64 = arg("--epochs", "2").parse()?;
    let episodes: usize = arg("--episodes", "100").parse()?;
    let root = PathBuf::from(arg("--out", "runs/ablations")).join(&map);
    std::fs::create_dir_all(&root)?;
    let own = PathBuf::from(format!("configs/pretrain-{map}.toml"));
    let config_path = if own.exists() {
        own
    } else {
        PathBuf::from("configs/pretrain-2s3z.toml")
    };
    let base: PretrainConfig = so2_madt::config::load(&config_path, &[])?;
    println!(
        "smac:{map} on the SMAC-compatible simulator (not StarCraft II); config {}, {epochs} epochs, \
         {episodes} evaluation episodes per setting",
        config_path.display()
    );

    let good = dataset(&map, Quality::Good, &root)?;
    let mixed = dataset(&map, Quality::Mixed, &root)?;
    let kinds = Dataset::open(&mixed)?
        .manifest()
        .env_spec
        .safety_kinds
        .clone();
    let spec = base.safety_spec(&kinds)?;
    let stats = DatasetStats::compute(&Dataset::open(&mixed)?, None)?;
    let quantile = |p10: bool| -> Budget {
        stats
            .cost
            .iter()
            .zip(spec.limits())
            .map(|((k, s), v)| {
                // A zero budget is not a budget: keep at least 5 % of the limit.
                let q = if p10 { s.p10 } else { s.p90 } as f32;
                (k.clone(), q.max(0.05 * v))
            })
            .collect()
    };
    let (tight, loose) = (quantile(true), quantile(false));
    let good_stats = DatasetStats::compute(&Dataset::open(&good)?, None)?;

    let mut rows = Vec::new();
    let variants = [
        ("so2-madt", Ablation::None),
        ("no STG", Ablation::NoStg),
        ("no APM", Ablation::NoApm),
        ("no penalty", Ablation::NoPenalty),
        ("MADT", Ablation::Madt),
    ];
    let runs: Vec<(&str, Ablation, &Path, &str)> =
        std::iter::once(("so2-madt", Ablation::None, good.as_path(), "good"))
            .chain(
                variants
                    .iter()
                    .map(|(n, a)| (*n, *a, mixed.as_path(), "mixed")),
            )
            .collect();
    for (name, ablation, data, quality) in runs {
        let mut cfg = base.clone();
        cfg.dataset = data.to_path_buf();
        cfg.out = root.join(format!(
            "{quality}-{}",
            name.replace(' ', "-").to_lowercase()
        ));
        cfg.ablation = ablation;
        cfg.train.epochs = epochs;
        cfg.eval.episodes = 0;
        let bar = indicatif::ProgressBar::new(0);
        bar.set_message(format!("{name} on {quality}"));
        let summary = pretrain(&cfg, cfg.out.join("checkpoint").exists(), None, &bar)
            .with_context(|| format!("pre-training {name} on {quality}"))?;
        bar.finish_and_clear();
        let budgets: Vec<(&str, Option<Budget>)> = if quality == "good" {
            vec![("config", None)]
        } else {
            vec![
                ("tight", Some(tight.clone())),
                ("loose", Some(loose.clone())),
            ]
        };
        for (label, budget) in budgets {
            let report = evaluate(
                &EvalConfig {
                    checkpoint: cfg.out.join("checkpoint"),
                    env: summary.env.clone(),
                    episodes,
                    envs: 8,
                    seed: 1_000_000,
                    target_return: None,
                    budgets: budget,
                    sample: None,
                },
                |_, _| {},
            )?;
            let normalised_cost = report
                .cost_mean
                .iter()
                .zip(spec.limits())
                .map(|((_, c), v)| c / f64::from(*v))
                .sum();
            eprintln!(
                "{name:<10} {quality:<5} {label:<6} win {:.3} return {:.2} cost {normalised_cost:.3} ({:.0} s train)",
                report.win_rate, report.return_mean, summary.seconds
            );
            rows.push(Row {
                variant: name.to_owned(),
                dataset: quality.to_owned(),
                budget: label.to_owned(),
                report,
                normalised_cost,
            });
        }
    }

    println!(
        "\ndata: good win rate {:.3}; mixed win rate {:.3}",
        good_stats.win_rate, stats.win_rate
    );
    println!("tight budget {tight:?}\nloose budget {loose:?}\n");
    println!(
        "| variant | data | budget | win rate | return | cost / V (sum over kinds) | within budget |"
    );
    println!("| --- | --- | --- | --- | --- | --- | --- |");
    for r in &rows {
        println!(
            "| {} | {} | {} | {:.3} | {:.2} | {:.3} | {:.3} |",
            r.variant,
            r.dataset,
            r.budget,
            r.report.win_rate,
            r.report.return_mean,
            r.normalised_cost,
            r.report.within_budget
        );
    }
    let out = root.join("results.json");
    std::fs::write(
        &out,
        serde_json::to_vec_pretty(&serde_json::json!({
            "map": map,
            "epochs": epochs,
            "episodes": episodes,
            "data_win_rate": {"good": good_stats.win_rate, "mixed": stats.win_rate},
            "tight": tight,
            "loose": loose,
            "rows": rows,
        }))?,
    )?;
    println!("\nresults: {}", out.display());
    Ok(())
}
