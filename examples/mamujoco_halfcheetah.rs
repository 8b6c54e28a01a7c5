//! SO2-MADT on multi-agent MuJoCo:
//! `cargo run --release --features mujoco --example mamujoco_halfcheetah`.
//!
//! The whole pipeline on `mamujoco:HalfCheetah-2x3` (real MuJoCo; two agents of three joints
//! each, the velocity cost of Safety-Gymnasium's convention): train MAPPO for 1 M env steps as
//! the behaviour policy (`configs/mappo-halfcheetah.toml`, seed 1), collect 100 episodes of it
//! at medium quality, pre-train SO2-MADT offline (`configs/pretrain-halfcheetah.toml`),
//! evaluate it, fine-tune it online with the cost term against the velocity budget of 25 an
//! episode (`configs/finetune-halfcheetah.toml`), evaluate again, and write the report
//! directory `runs/mamujoco_halfcheetah/` (configs, the behaviour's and both stages' metrics,
//! `report.json`, `summary.md`, learning curves as SVG and PNG). About 3.5 minutes on 2 cores
//! once built.
//!
//! `-- --out DIR` writes elsewhere; `-- --quick` runs a short version (a behaviour trained
//! for 20k steps, tiny data, one short epoch, two iterations) to check the pipeline, not to
//! measure it.

use so2_madt::pipeline::{BehaviourSource, PipelineConfig, run_with_progress};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let out = args
        .iter()
        .position(|a| a == "--out")
        .and_then(|i| args.get(i + 1).cloned())
        .unwrap_or_else(|| "runs/mamujoco_halfcheetah".into());
    let mut config = PipelineConfig::mamujoco_halfcheetah(out);
    if args.iter().any(|a| a == "--quick") {
        config = quick(config);
    }
    println!("SO2-MADT on mamujoco:HalfCheetah-2x3 (real MuJoCo)");
    let report = run_with_progress(&config)?;
    println!(
        "\nbehaviour data: {} episodes of the MAPPO policy at {} quality\n{}",
        config.episodes,
        config.quality.name(),
        report.table()
    );
    println!("report: {}", report.out.display());
    Ok(())
}

/// A short run of every stage.
fn quick(mut c: PipelineConfig) -> PipelineConfig {
    if let BehaviourSource::Mappo { sets } = &mut c.behaviour {
        sets.extend(["total_env_steps=20000", "eval.episodes=1"].map(String::from));
    }
    c.episodes = 8;
    c.pretrain_sets.extend(
        [
            "train.epochs=1",
            "train.max_steps_per_epoch=30",
            "eval.episodes=2",
        ]
        .map(String::from),
    );
    c.finetune_sets.extend(
        [
            "iterations=2",
            "envs=2",
            "eval.episodes=2",
            "lagrangian.greedy_episodes=2",
        ]
        .map(String::from),
    );
    c
}
