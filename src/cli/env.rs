//! `so2-madt env info` and `so2-madt bench env`.

use std::time::Instant;

use anyhow::Context;
use clap::{Args, Subcommand};
use madt_envs::seed::{SplitMix64, derive_seed};
use madt_envs::{
    Actions, MultiAgentEnv, VecEnv, make_env, random_box_actions, random_valid_actions,
};
use serde::Serialize;

/// `so2-madt env ...`.
#[derive(Debug, Subcommand)]
pub enum EnvCommand {
    /// Print an environment's spec: agents, observation/state/action sizes, episode limit,
    /// safety kinds (ids: `smac:<map>`, e.g. smac:2s3z; with the `mujoco` feature
    /// `mamujoco:<Robot>-<conf>`, e.g. mamujoco:HalfCheetah-2x3).
    Info {
        /// Environment id.
        id: String,
        /// One JSON object instead of text.
        #[arg(long)]
        json: bool,
    },
    /// List the environment ids this build knows.
    List,
}

/// Arguments of `so2-madt bench env`.
#[derive(Debug, Args)]
pub struct BenchEnvArgs {
    /// Environment id, e.g. smac:2s3z.
    #[arg(long)]
    pub env: String,
    /// Environments stepped together (on min(envs, cores) threads; 1 = one env on one thread).
    #[arg(long, default_value_t = 1)]
    pub envs: usize,
    /// Steps per environment to time (after 10% warm-up).
    #[arg(long, default_value_t = 20_000)]
    pub steps: usize,
    /// Seed of the episodes and of the random actions.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// One JSON line instead of text.
    #[arg(long)]
    pub json: bool,
}

/// The spec as `env info --json` prints it.
#[derive(Debug, Serialize)]
struct EnvInfo<'a> {
    id: &'a str,
    n_agents: usize,
    n_enemies: Option<usize>,
    obs_dim: usize,
    obs_dims: &'a [usize],
    state_dim: usize,
    n_actions: Option<usize>,
    action_dims: Vec<usize>,
    episode_limit: usize,
    safety_kinds: &'a [String],
}

pub(crate) fn run(command: &EnvCommand, out: &mut dyn std::io::Write) -> anyhow::Result<()> {
    match command {
        EnvCommand::List => {
            for id in madt_envs::env_ids() {
                writeln!(out, "{id}")?;
            }
        }
        EnvCommand::Info { id, json } => {
            let env = make_env(id).context("see `so2-madt env list` for the known ids")?;
            let s = env.spec();
            let n_enemies = match s.n_actions() {
                Some(n) if id.starts_with("smac:") => {
                    Some(n - madt_envs::smac::N_ACTIONS_NO_ATTACK)
                }
                _ => None,
            };
            let info = EnvInfo {
                id: &s.id,
                n_agents: s.n_agents(),
                n_enemies,
                obs_dim: s.obs_dim(),
                obs_dims: &s.obs_dims,
                state_dim: s.state_dim,
                n_actions: s.n_actions(),
                action_dims: s.action_dims(),
                episode_limit: s.episode_limit,
                safety_kinds: &s.safety_kinds,
            };
            if *json {
                writeln!(out, "{}", serde_json::to_string(&info)?)?;
            } else {
                writeln!(out, "{}", info.id)?;
                writeln!(out, "  agents        {}", info.n_agents)?;
                if let Some(e) = info.n_enemies {
                    writeln!(out, "  enemies       {e}")?;
                }
                writeln!(
                    out,
                    "  obs_dim       {} (per agent: {:?})",
                    info.obs_dim, info.obs_dims
                )?;
                writeln!(out, "  state_dim     {}", info.state_dim)?;
                match info.n_actions {
                    Some(n) => {
                        writeln!(out, "  actions       {n} discrete, with availability masks")?
                    }
                    None => writeln!(
                        out,
                        "  actions       continuous, dims {:?}",
                        info.action_dims
                    )?,
                }
                writeln!(out, "  episode_limit {}", info.episode_limit)?;
                writeln!(out, "  safety kinds  {}", info.safety_kinds.join(", "))?;
            }
        }
    }
    Ok(())
}

/// What `bench env` measured.
#[derive(Debug, Serialize)]
pub struct EnvBenchReport {
    /// Environment id.
    pub env: String,
    /// Environments stepped together.
    pub envs: usize,
    /// Threads they ran on.
    pub threads: usize,
    /// Steps timed, over all environments.
    pub env_steps: usize,
    /// Episodes finished during the timed steps.
    pub episodes: u64,
    /// Wall-clock seconds of the timed steps.
    pub seconds: f64,
    /// Environment steps per second (random valid actions and auto-reset included).
    pub env_steps_per_s: f64,
}

/// Times `steps` steps of `envs` environments with uniformly random valid actions.
pub fn bench_env(id: &str, envs: usize, steps: usize, seed: u64) -> anyhow::Result<EnvBenchReport> {
    anyhow::ensure!(
        envs >= 1 && steps >= 1,
        "--envs and --steps must be at least 1"
    );
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let threads = envs.min(cores);
    let batch = (0..envs)
        .map(|_| make_env(id))
        .collect::<Result<Vec<_>, _>>()?;
    let mut vec = VecEnv::new(batch, seed, threads)?;
    let spec = vec.spec().clone();
    let n = spec.n_agents();
    let mut rngs: Vec<SplitMix64> = (0..envs)
        .map(|i| SplitMix64::new(derive_seed(seed, 1 << 32, i as u64)))
        .collect();
    let per_env = spec.joint_action_len();
    let mut discrete = vec![0u32; envs * n];
    let mut continuous = vec![0.0f32; envs * per_env];
    vec.reset()?;
    let mut step = |vec: &mut VecEnv<Box<dyn MultiAgentEnv>>| -> anyhow::Result<()> {
        match spec.n_actions() {
            Some(n_actions) => {
                for (i, rng) in rngs.iter_mut().enumerate() {
                    let slots = &mut discrete[i * n..(i + 1) * n];
                    random_valid_actions(&vec.buffers(i).avail, n_actions, rng, slots);
                }
                vec.step(Actions::Discrete(&discrete))?;
            }
            None => {
                for (i, rng) in rngs.iter_mut().enumerate() {
                    let slots = &mut continuous[i * per_env..(i + 1) * per_env];
                    random_box_actions(&spec, rng, slots);
                }
                vec.step(Actions::Continuous(&continuous))?;
            }
        }
        Ok(())
    };
    for _ in 0..steps.div_ceil(10) {
        step(&mut vec)?;
    }
    let episodes_before: u64 = (0..envs).map(|i| vec.episodes_started(i)).sum();
    let start = Instant::now();
    for _ in 0..steps {
        step(&mut vec)?;
    }
    let seconds = start.elapsed().as_secs_f64();
    let episodes = (0..envs).map(|i| vec.episodes_started(i)).sum::<u64>() - episodes_before;
    Ok(EnvBenchReport {
        env: id.to_owned(),
        envs,
        threads,
        env_steps: envs * steps,
        episodes,
        seconds,
        env_steps_per_s: (envs * steps) as f64 / seconds,
    })
}

pub(crate) fn run_bench(args: &BenchEnvArgs, out: &mut dyn std::io::Write) -> anyhow::Result<()> {
    let report = bench_env(&args.env, args.envs, args.steps, args.seed)?;
    if args.json {
        writeln!(out, "{}", serde_json::to_string(&report)?)?;
    } else {
        writeln!(
            out,
            "{}: {:.0} env-steps/s ({} envs on {} threads, {} steps, {} episodes, {:.2} s)",
            report.env,
            report.env_steps_per_s,
            report.envs,
            report.threads,
            report.env_steps,
            report.episodes,
            report.seconds
        )?;
    }
    Ok(())
}
