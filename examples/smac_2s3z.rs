//! The main job on embedded defaults: `cargo run --release --example smac_2s3z`.
//!
//! The whole SO2-MADT pipeline on `smac:2s3z` of the SMAC-compatible simulator (not
//! StarCraft II): collect 1000 episodes of SMAC's heuristic (good quality), pre-train SO2-MADT
//! offline (`configs/pretrain-2s3z.toml`, 2 epochs), evaluate it, fine-tune it online
//! (`configs/finetune-2s3z.toml`, 10 iterations), evaluate again, and write the report
//! directory `runs/smac_2s3z/` (configs, both stages' metrics, `report.json`, `summary.md`,
//! learning curves as SVG and PNG). About 2 minutes on 2 cores once built.
//!
//! `-- --out DIR` writes elsewhere; `-- --quick` runs a minute-long version (tiny data, one
//! short epoch, two iterations) to check the pipeline, not to measure it.

use so2_madt::pipeline::{PipelineConfig, run_with_progress};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let out = args
        .iter()
        .position(|a| a == "--out")
        .and_then(|i| args.get(i + 1).cloned())
        .unwrap_or_else(|| "runs/smac_2s3z".into());
    let mut config = PipelineConfig::smac_2s3z(out);
    if args.iter().any(|a| a == "--quick") {
        config = quick(config);
    }
    println!("SO2-MADT on smac:2s3z, the SMAC-compatible simulator (not StarCraft II)");
    let report = run_with_progress(&config)?;
    println!(
        "\nbehaviour data: {} episodes of the heuristic\n{}",
        config.episodes,
        report.table()
    );
    println!("report: {}", report.out.display());
    Ok(())
}

/// A minute-long run of every stage.
fn quick(mut c: PipelineConfig) -> PipelineConfig {
    c.episodes = 64;
    c.pretrain_sets.extend(
        [
            "train.epochs=1",
            "train.max_steps_per_epoch=30",
            "eval.episodes=16",
        ]
        .map(String::from),
    );
    c.finetune_sets.extend(
        [
            "iterations=2",
            "envs=4",
            "episodes_per_env=1",
            "eval.episodes=8",
        ]
        .map(String::from),
    );
    c
}
