//! The main job on embedded defaults: `cargo run --release --example smac_2s3z`.
//!
//! What it runs today (the pipeline grows as the stages land): the behaviour policies that
//! offline datasets are collected with -- SMAC's heuristic and a uniform random valid policy --
//! on the SMAC-compatible simulator's `smac:2s3z`, with every episode's safety costs tracked by
//! the same STG tracker the model will be conditioned on. It writes `runs/smac_2s3z/report.json`
//! (config and per-policy metrics) and prints the headline numbers.
//!
//! This is the SMAC-compatible simulator, not StarCraft II.

use std::io::Write;

use anyhow::Context;
use serde::Serialize;
use so2_madt::envs::seed::{SplitMix64, derive_seed};
use so2_madt::envs::smac::{HeuristicPolicy, SmacEnv};
use so2_madt::envs::{Actions, MultiAgentEnv, StepBuffers, random_valid_actions};
use so2_madt::safety::{SafetySpec, Stg};

/// Embedded defaults.
#[derive(Debug, Serialize)]
struct Config {
    env: &'static str,
    episodes: usize,
    seed: u64,
    /// Episode budget per safety kind (`V_s`).
    budgets: Vec<(&'static str, f32)>,
}

#[derive(Debug, Serialize)]
struct PolicyReport {
    policy: &'static str,
    episodes: usize,
    win_rate: f64,
    return_mean: f64,
    length_mean: f64,
    cost_mean: Vec<(String, f64)>,
    within_budget: f64,
    steps_per_s: f64,
}

fn main() -> anyhow::Result<()> {
    let config = Config {
        env: "smac:2s3z",
        episodes: 200,
        seed: 0,
        budgets: vec![
            ("unit_lost", 4.0),
            ("resource_waste", 3.0),
            ("dangerous_area", 60.0),
            ("exposed_low_health", 12.0),
        ],
    };
    let spec = SafetySpec::new(config.budgets.iter().copied())?;
    let mut env = SmacEnv::from_id(config.env)?;
    println!(
        "{} on the SMAC-compatible simulator (not StarCraft II), {} episodes per policy",
        config.env, config.episodes
    );
    let mut reports = Vec::new();
    for policy in ["heuristic", "random"] {
        reports.push(evaluate(&mut env, &spec, policy, &config)?);
    }
    let dir = std::path::Path::new("runs/smac_2s3z");
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let report = serde_json::json!({ "config": config, "policies": reports });
    // Written atomically: a reader never sees half a report.
    let tmp = dir.join("report.json.tmp");
    std::fs::write(&tmp, serde_json::to_string_pretty(&report)?)?;
    std::fs::rename(&tmp, dir.join("report.json"))?;
    println!();
    println!(
        "{:<10} {:>8} {:>8} {:>7}  {:>13}  mean episode cost per kind (budget)",
        "policy", "win rate", "return", "length", "within budget"
    );
    for r in &reports {
        let costs: Vec<String> = r
            .cost_mean
            .iter()
            .zip(spec.limits())
            .map(|((k, c), v)| format!("{k} {c:.2} ({v})"))
            .collect();
        println!(
            "{:<10} {:>8.2} {:>8.2} {:>7.1}  {:>13.2}  {}",
            r.policy,
            r.win_rate,
            r.return_mean,
            r.length_mean,
            r.within_budget,
            costs.join(", ")
        );
    }
    println!("\nreport: {}", dir.join("report.json").display());
    Ok(())
}

fn evaluate(
    env: &mut SmacEnv,
    spec: &SafetySpec,
    policy: &'static str,
    config: &Config,
) -> anyhow::Result<PolicyReport> {
    let env_spec = env.spec().clone();
    let n_actions = env_spec.n_actions().context("discrete env")?;
    let mut out = StepBuffers::new(&env_spec);
    let mut heuristic = HeuristicPolicy::new(env);
    let mut rng = SplitMix64::new(derive_seed(config.seed, 7, 0));
    let mut actions = vec![0u32; env_spec.n_agents()];
    let mut stg = Stg::new(spec);
    let (mut wins, mut ret, mut len, mut within) = (0usize, 0.0, 0usize, 0usize);
    let mut cost = vec![0.0; spec.len()];
    let start = std::time::Instant::now();
    for e in 0..config.episodes {
        env.reset(derive_seed(config.seed, 0, e as u64), &mut out)?;
        heuristic.reset();
        stg.reset();
        while !out.done() {
            match policy {
                "heuristic" => heuristic.actions(env, &out.avail, &mut actions),
                _ => random_valid_actions(&out.avail, n_actions, &mut rng, &mut actions),
            }
            env.step(Actions::Discrete(&actions), &mut out)?;
            stg.update(&out.violations)?;
        }
        wins += usize::from(out.info.battle_won);
        ret += out.info.episode_return;
        len += out.info.episode_step;
        within += usize::from(!stg.any_exceeded());
        for (c, v) in cost.iter_mut().zip(stg.cumulative()) {
            *c += v;
        }
        if e % 20 == 19 {
            print!("\r{policy}: {}/{} episodes", e + 1, config.episodes);
            std::io::stdout().flush()?;
        }
    }
    println!();
    let n = config.episodes as f64;
    Ok(PolicyReport {
        policy,
        episodes: config.episodes,
        win_rate: wins as f64 / n,
        return_mean: ret / n,
        length_mean: len as f64 / n,
        cost_mean: spec
            .names()
            .zip(cost)
            .map(|(k, c)| (k.to_owned(), c / n))
            .collect(),
        within_budget: within as f64 / n,
        steps_per_s: len as f64 / start.elapsed().as_secs_f64(),
    })
}
