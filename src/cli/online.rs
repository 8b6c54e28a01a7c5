//! `so2-madt train --algo ...` (the online learners from scratch) and `so2-madt bench train`
//! (their whole training loop's throughput).

use std::path::PathBuf;

use clap::{Args, ValueEnum};
use serde::Serialize;

use crate::maddpg::MaddpgConfig;
#[cfg(test)]
use crate::mappo::RecurrentSection;
use crate::mappo::{MappoConfig, MappoSummary, train_mappo};
use crate::qmix::QmixConfig;

/// The embedded default of the online learners but rMAPPO's (and on SMAC-compatible maps):
/// MAPPO's 2s3z recipe, whose `[lagrangian]` section MAPPO-L uses.
pub const MAPPO_2S3Z: &str = include_str!("../../configs/mappo-2s3z.toml");

/// The embedded default of `--algo rmappo`: the same recipe on the recurrent network of
/// JaxMARL's MAPPO (128 wide) with MAPPO's 10-step training sequences.
pub const RMAPPO_2S3Z: &str = include_str!("../../configs/rmappo-2s3z.toml");

/// The embedded default of MAPPO, MAPPO-L and HAPPO on multi-agent MuJoCo (a `mamujoco:` id
/// by `--env` or `--set env=...`, without `--config`): CleanRL's PPO recipe for MuJoCo on
/// HalfCheetah-2x3, with its velocity budget for MAPPO-L.
pub const MAPPO_HALFCHEETAH: &str = include_str!("../../configs/mappo-halfcheetah.toml");

/// The online learners' progress bar.
const ENV_STEPS_BAR: &str = "{spinner} {bar:30} {pos}/{len} env steps  {msg}  ETA {eta}";

/// The embedded default of `--algo maddpg`.
pub const MADDPG_HALFCHEETAH: &str = include_str!("../../configs/maddpg-halfcheetah.toml");

/// The embedded default of `--algo qmix`.
pub const QMIX_3M: &str = include_str!("../../configs/qmix-3m.toml");

/// The embedded default of `--algo coma`.
pub const COMA_3M: &str = include_str!("../../configs/coma-3m.toml");

/// The embedded default of `bench train --algo finetune`.
pub const FINETUNE_2S3Z: &str = include_str!("../../configs/finetune-2s3z.toml");

/// An online learner.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Algo {
    /// MAPPO (Yu et al., 2022), MLP actor and critics (a config's `[recurrent]` and
    /// `[lagrangian]` sections are left out).
    Mappo,
    /// MAPPO-L: MAPPO with the PPO-Lagrangian cost term under the config's budgets, MLP
    /// networks (a `[recurrent]` section is left out).
    MappoL,
    /// rMAPPO: MAPPO with recurrent (GRU) actor and critics (the config's `[recurrent]`
    /// section, or its defaults); no cost term.
    Rmappo,
    /// HAPPO (Kuba et al., 2022): an actor per agent, updated one after another in a random
    /// order with the ratio product of those before (`share_actor = false`,
    /// `sequential_update = true`), MLP networks; no cost term.
    Happo,
    /// MADDPG (Lowe et al., 2017): deterministic actors, one per agent, and a centralised
    /// critic, off-policy from a replay buffer with target networks (continuous actions; its
    /// own config, embedded configs/maddpg-halfcheetah.toml; `--resume` as the others; `bench
    /// train` times its gradient steps).
    Maddpg,
    /// QMIX (Rashid et al., 2018): recurrent Q networks the agents share, mixed into the
    /// team's value by a monotonic hypernetwork mixer, off-policy from a replay of whole
    /// episodes with target networks and epsilon-greedy exploration (discrete actions; its own
    /// config, embedded configs/qmix-3m.toml, pymarl's values; `--resume` as the others; `bench
    /// train` times its gradient steps).
    Qmix,
    /// COMA (Foerster et al., 2018): a recurrent stochastic policy the agents share, trained
    /// on-policy from the latest episodes with the counterfactual baseline of a centralised
    /// critic over joint actions, TD(lambda) critic targets from a target network (discrete
    /// actions; its own config, embedded configs/coma-3m.toml, pymarl's values; `--resume` as
    /// the others).
    Coma,
    /// SO2-MADT's online stage: PPO fine-tuning of a pre-trained checkpoint (`bench train`
    /// only; runs are `so2-madt finetune`).
    Finetune,
}

impl Algo {
    /// The name `--algo` takes.
    pub fn name(self) -> &'static str {
        match self {
            Algo::Mappo => "mappo",
            Algo::MappoL => "mappo-l",
            Algo::Rmappo => "rmappo",
            Algo::Happo => "happo",
            Algo::Maddpg => "maddpg",
            Algo::Qmix => "qmix",
            Algo::Coma => "coma",
            Algo::Finetune => "finetune",
        }
    }
}

/// What selects and configures an online learner, shared by `train` and `bench train`.
#[derive(Debug, Args)]
pub struct LearnerArgs {
    /// The learner.
    #[arg(long, value_enum)]
    pub algo: Algo,
    /// Environment id (overrides the config's `env`; unless `--set out=...`, the run goes to
    /// runs/<algo>-<env>).
    #[arg(long)]
    pub env: Option<String>,
    /// TOML config; without it the embedded configs/mappo-2s3z.toml (configs/rmappo-2s3z.toml
    /// for rmappo; its budgets are 2s3z's: give another map's config, or `--set
    /// lagrangian.budget...`, for MAPPO-L elsewhere), or configs/mappo-halfcheetah.toml for a
    /// `mamujoco:` env.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Override a config key, e.g. --set total_env_steps=200000 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
}

impl LearnerArgs {
    /// The learner's config: the file (or the embedded default), `--env`, then the overrides.
    pub fn config(&self) -> anyhow::Result<MappoConfig> {
        online_config(
            self.algo,
            self.env.as_deref(),
            self.config.as_deref(),
            &self.set,
        )
    }
}

/// Arguments of `so2-madt train`.
#[derive(Debug, Args)]
pub struct TrainArgs {
    /// The learner and its config.
    #[command(flatten)]
    pub learner: LearnerArgs,
    /// Continue the run in the config's `out` from its last checkpoint (the same config;
    /// `total_env_steps` may be raised).
    #[arg(long)]
    pub resume: bool,
    /// Print the summary as one JSON object.
    #[arg(long)]
    pub json: bool,
}

/// Arguments of `so2-madt bench train`.
#[derive(Debug, Args)]
pub struct BenchTrainArgs {
    /// The learner and its config.
    #[command(flatten)]
    pub learner: LearnerArgs,
    /// Environment steps to train for (rollouts and updates; no evaluation).
    #[arg(long, default_value_t = 32_000)]
    pub steps: u64,
    /// The pre-trained checkpoint `--algo finetune` starts from (default: the config's).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// One JSON line instead of text.
    #[arg(long)]
    pub json: bool,
}

/// A learner's config: the file `config` (or the embedded `default`, its name and text),
/// `env` put in, then the overrides. Another env's run directory is not this run's: unless
/// `out` is set, a run on another env than the config's goes to runs/<algo>-<env>.
fn learner_config<T: serde::de::DeserializeOwned>(
    algo: Algo,
    (default_name, default_text): (&str, &str),
    env: Option<&str>,
    config: Option<&std::path::Path>,
    sets: &[String],
) -> anyhow::Result<T> {
    let name = config.map_or(default_name.to_owned(), |p| p.display().to_string());
    let mut table = match config {
        Some(path) => crate::config::read_table(path)?,
        None => crate::config::parse_table(default_text, &name)?,
    };
    let sets_key = |key: &str| sets.iter().any(|s| crate::config::set_key(s) == Some(key));
    if let Some(env) = env {
        anyhow::ensure!(
            !sets_key("env"),
            "--env and --set env=... name the environment twice"
        );
        let other = table.get("env").and_then(|v| v.as_str()) != Some(env);
        if other && !sets_key("out") {
            let out = format!("runs/{}-{}", algo.name(), env.replace(':', "-"));
            table.insert("out".into(), toml::Value::String(out));
        }
        table.insert("env".into(), toml::Value::String(env.to_owned()));
    }
    crate::config::with_sets(table, sets, &name)
}

/// The config of `algo` from `config` (or the embedded default), `env` and the overrides.
pub fn online_config(
    algo: Algo,
    env: Option<&str>,
    config: Option<&std::path::Path>,
    sets: &[String],
) -> anyhow::Result<MappoConfig> {
    let mujoco = env.is_some_and(|e| e.starts_with("mamujoco:"))
        || sets
            .iter()
            .any(|s| crate::config::set_key(s) == Some("env") && s.contains("mamujoco:"));
    let (default_name, default_text) = match algo {
        Algo::Rmappo => ("configs/rmappo-2s3z.toml", RMAPPO_2S3Z),
        _ if mujoco => ("configs/mappo-halfcheetah.toml", MAPPO_HALFCHEETAH),
        _ => ("configs/mappo-2s3z.toml", MAPPO_2S3Z),
    };
    let mut c: MappoConfig = learner_config(algo, (default_name, default_text), env, config, sets)?;
    // The learner picks the update: HAPPO's sequential one is `--algo happo`'s alone (MAPPO
    // may still have actors of its own, `share_actor = false`).
    c.sequential_update = algo == Algo::Happo;
    match algo {
        Algo::Mappo => {
            c.lagrangian = None;
            c.recurrent = None;
        }
        Algo::Rmappo => {
            c.lagrangian = None;
            c.recurrent.get_or_insert_with(Default::default);
            c.validate()?;
        }
        Algo::Happo => {
            c.lagrangian = None;
            c.recurrent = None;
            c.share_actor = false;
            c.sequential_update = true;
        }
        Algo::MappoL => {
            c.recurrent = None;
            anyhow::ensure!(
                c.lagrangian.is_some(),
                "--algo mappo-l needs a [lagrangian.budget] section (e.g. dangerous_area = 40.0)"
            );
        }
        Algo::Finetune => anyhow::bail!(
            "fine-tuning starts from a pre-trained checkpoint: run `so2-madt finetune \
             --checkpoint DIR` (or `bench train --algo finetune --checkpoint DIR`)"
        ),
        Algo::Maddpg => anyhow::bail!(
            "MADDPG has its own config (configs/maddpg-halfcheetah.toml): `train --algo \
             maddpg` and `bench train --algo maddpg` read it"
        ),
        Algo::Qmix => anyhow::bail!(
            "QMIX has its own config (configs/qmix-3m.toml): `train --algo qmix` reads it"
        ),
        Algo::Coma => anyhow::bail!(
            "COMA has its own config (configs/coma-3m.toml): `train --algo coma` reads it"
        ),
    }
    Ok(c)
}

pub(crate) fn run_train(args: &TrainArgs, out: &mut dyn std::io::Write) -> anyhow::Result<()> {
    if args.learner.algo == Algo::Maddpg {
        return train_maddpg_and_report(args, out);
    }
    if args.learner.algo == Algo::Qmix {
        return train_qmix_and_report(args, out);
    }
    if args.learner.algo == Algo::Coma {
        return train_coma_and_report(args, out);
    }
    train_and_report(
        &args.learner.config()?,
        args.learner.algo,
        args.resume,
        args.json,
        out,
    )
}

/// MADDPG's config: the file (or the embedded default), `--env`, then the overrides.
pub fn maddpg_config(args: &LearnerArgs) -> anyhow::Result<MaddpgConfig> {
    let c: MaddpgConfig = learner_config(
        Algo::Maddpg,
        ("configs/maddpg-halfcheetah.toml", MADDPG_HALFCHEETAH),
        args.env.as_deref(),
        args.config.as_deref(),
        &args.set,
    )?;
    c.validate()?;
    Ok(c)
}

fn train_maddpg_and_report(args: &TrainArgs, out: &mut dyn std::io::Write) -> anyhow::Result<()> {
    let config = maddpg_config(&args.learner)?;
    let progress = super::train::bar(0, ENV_STEPS_BAR);
    let summary = crate::maddpg::train_maddpg(&config, args.resume, &progress)?;
    progress.finish_and_clear();
    super::train::print_summary(&summary, args.json, out, |out| {
        writeln!(
            out,
            "MADDPG on {}: {} env steps, {} gradient steps in {:.0} s; run directory {}",
            config.env,
            summary.env_steps,
            summary.gradient_steps,
            summary.seconds,
            summary.out.display()
        )?;
        if let Some(e) = &summary.eval {
            writeln!(
                out,
                "  greedy: return {:.2}, cost {:?}",
                e.return_mean, e.cost_mean
            )?;
        }
        Ok(())
    })
}

/// QMIX's config: the file (or the embedded default), `--env`, then the overrides.
pub fn qmix_config(args: &LearnerArgs) -> anyhow::Result<QmixConfig> {
    let c: QmixConfig = learner_config(
        Algo::Qmix,
        ("configs/qmix-3m.toml", QMIX_3M),
        args.env.as_deref(),
        args.config.as_deref(),
        &args.set,
    )?;
    c.validate()?;
    Ok(c)
}

fn train_qmix_and_report(args: &TrainArgs, out: &mut dyn std::io::Write) -> anyhow::Result<()> {
    let config = qmix_config(&args.learner)?;
    let progress = super::train::bar(0, ENV_STEPS_BAR);
    let summary = crate::qmix::train_qmix(&config, args.resume, &progress)?;
    progress.finish_and_clear();
    super::train::print_summary(&summary, args.json, out, |out| {
        writeln!(
            out,
            "QMIX on {}: {} env steps, {} episodes, {} gradient steps in {:.0} s; run directory {}",
            config.env,
            summary.env_steps,
            summary.episodes,
            summary.gradient_steps,
            summary.seconds,
            summary.out.display()
        )?;
        if let Some(e) = &summary.eval {
            writeln!(
                out,
                "  greedy: win rate {:.3}, return {:.2}",
                e.win_rate, e.return_mean
            )?;
        }
        Ok(())
    })
}

/// COMA's config: the file (or the embedded default), `--env`, then the overrides.
pub fn coma_config(args: &LearnerArgs) -> anyhow::Result<crate::coma::ComaConfig> {
    let c: crate::coma::ComaConfig = learner_config(
        Algo::Coma,
        ("configs/coma-3m.toml", COMA_3M),
        args.env.as_deref(),
        args.config.as_deref(),
        &args.set,
    )?;
    c.validate()?;
    Ok(c)
}

fn train_coma_and_report(args: &TrainArgs, out: &mut dyn std::io::Write) -> anyhow::Result<()> {
    let config = coma_config(&args.learner)?;
    let progress = super::train::bar(0, ENV_STEPS_BAR);
    let summary = crate::coma::train_coma(&config, args.resume, &progress)?;
    progress.finish_and_clear();
    super::train::print_summary(&summary, args.json, out, |out| {
        writeln!(
            out,
            "COMA on {}: {} env steps, {} episodes, {} updates ({} critic steps) in {:.0} s; run \
             directory {}",
            config.env,
            summary.env_steps,
            summary.episodes,
            summary.updates,
            summary.critic_steps,
            summary.seconds,
            summary.out.display()
        )?;
        if let Some(e) = &summary.eval {
            writeln!(
                out,
                "  greedy: win rate {:.3}, return {:.2}",
                e.win_rate, e.return_mean
            )?;
        }
        Ok(())
    })
}

/// Trains MAPPO or MAPPO-L (the `lagrangian` section decides) and prints the summary.
pub(crate) fn train_and_report(
    config: &MappoConfig,
    algo: Algo,
    resume: bool,
    json: bool,
    out: &mut dyn std::io::Write,
) -> anyhow::Result<()> {
    let progress = super::train::bar(0, ENV_STEPS_BAR);
    let summary = train_mappo(config, resume, &progress)?;
    progress.finish_and_clear();
    if json {
        writeln!(out, "{}", serde_json::to_string(&summary)?)?;
        return Ok(());
    }
    writeln!(
        out,
        "{} on {}: {} env steps in {:.0} s; run directory {}",
        match algo {
            Algo::Mappo => "MAPPO",
            Algo::MappoL => "MAPPO-L",
            Algo::Rmappo => "rMAPPO",
            Algo::Happo => "HAPPO",
            Algo::Maddpg => "MADDPG",
            Algo::Qmix => "QMIX",
            Algo::Coma => "COMA",
            Algo::Finetune => "SO2-MADT fine-tuning",
        },
        config.env,
        summary.env_steps,
        summary.seconds,
        summary.out.display()
    )?;
    if let Some(e) = &summary.eval {
        writeln!(
            out,
            "  greedy: win rate {:.3}, return {:.2}, cost {:?}, within budget {:.3}",
            e.win_rate, e.return_mean, e.cost_mean, e.within_budget
        )?;
    }
    Ok(())
}

/// What `bench train` measured.
#[derive(Debug, Clone, Serialize)]
pub struct TrainBenchReport {
    /// The learner.
    pub algo: Algo,
    /// Environment id.
    pub env: String,
    /// Environment steps trained.
    pub env_steps: u64,
    /// The whole loop: rollouts and updates.
    pub env_steps_per_s: f64,
    /// Rollouts alone (acting, stepping, the critics' values).
    pub rollout_env_steps_per_s: f64,
    /// Mean wall time of one update (GAE, multipliers and every PPO epoch).
    pub update_ms: f64,
    /// The networks' multiply-adds in one update, times two, over its wall time: how near the
    /// FMA peak (`bench peak`) the update runs (the MLP and recurrent learners).
    pub update_gflop_per_s: Option<f64>,
    /// Threads of the pool the update's chunks run on.
    pub threads: usize,
    /// SIMD tier of the element-wise kernels.
    pub simd_tier: &'static str,
    /// SIMD tier of the GEMM.
    pub gemm_tier: &'static str,
    /// Processes the run is split across (`mpirun -np`); the figures are the whole run's.
    pub ranks: usize,
    /// Rank 0's collectives per update (calls, bytes, seconds), across processes only.
    pub collectives_per_update: Option<crate::distributed::CollectiveCost>,
}

/// FLOPs of one update of `config` on an env with these sizes: per PPO epoch, every row of
/// the actor (an agent-step) and of each critic (a step) through the forward (`2 in out` a
/// matrix), the weight gradient (the same) and the input gradient (the same, but not for the
/// first layer). The recurrent network's matrices are its encoder's `[in, H]`, the GRU's two
/// `[H, 3H]` and its head's `[H, H]` and `[H, out]`.
fn update_flops(config: &MappoConfig, spec: &madt_envs::EnvSpec) -> f64 {
    let h = config.hidden;
    let net = |i: usize, out: usize| -> f64 {
        let matrices = if config.recurrent.is_some() {
            vec![(i, h), (h, 3 * h), (h, 3 * h), (h, h), (h, out)]
        } else {
            vec![(i, h), (h, h), (h, out)]
        };
        trained_row_flops(&matrices)
    };
    let (n, o) = (spec.n_agents(), spec.obs_dim());
    // Logits for discrete actions, means for continuous ones.
    let out = spec
        .n_actions()
        .unwrap_or_else(|| spec.action_dims().first().copied().unwrap_or(0));
    let ids = if config.share_actor { n } else { 1 };
    let actor = net(o + ids, out);
    let critic = net(spec.state_dim, 1);
    let critics = 1 + config.lagrangian.as_ref().map_or(0, |l| l.budget.len());
    let steps = (config.envs * config.rollout_steps) as f64;
    config.ppo.epochs as f64 * steps * (n as f64 * actor + critics as f64 * critic)
}

/// FLOPs of one row through matrices `[in, out]`: the forward.
fn forward_row_flops(matrices: &[(usize, usize)]) -> f64 {
    matrices.iter().map(|(a, b)| 2.0 * (a * b) as f64).sum()
}

/// The same with the backward for the weights (the forward again) and the inputs (but the
/// first layer's).
fn trained_row_flops(matrices: &[(usize, usize)]) -> f64 {
    let first = matrices.first().map_or(0.0, |(a, b)| 2.0 * (a * b) as f64);
    3.0 * forward_row_flops(matrices) - first
}

/// FLOPs of one MADDPG gradient step (`Learner::step`) on a batch: every target actor's and
/// the target critic's forward, the critic's training rows, and every `policy_frequency`
/// steps the actors' training rows with the critic's forward and backward to its inputs.
fn maddpg_step_flops(config: &MaddpgConfig, spec: &madt_envs::EnvSpec) -> f64 {
    let (h, n, o, s) = (
        config.hidden,
        spec.n_agents(),
        spec.obs_dim(),
        spec.state_dim,
    );
    let a = spec.action_dims().first().copied().unwrap_or(0);
    let actor = [(o, h), (h, h), (h, a)];
    let critic = [(s + n * a, h), (h, h), (h, 1)];
    let nf = n as f64;
    let targets = nf * forward_row_flops(&actor) + forward_row_flops(&critic);
    let actors = nf * trained_row_flops(&actor) + 3.0 * forward_row_flops(&critic);
    config.batch_size as f64
        * (targets + trained_row_flops(&critic) + actors / config.policy_frequency as f64)
}

/// `bench train --algo maddpg`: the loop learning from its first full batch (no uniform
/// warm-up, so that every step is what the loop does once learning), no evaluation.
fn bench_maddpg(args: &BenchTrainArgs) -> anyhow::Result<TrainBenchReport> {
    let mut config = maddpg_config(&args.learner)?;
    anyhow::ensure!(
        args.steps > config.batch_size as u64,
        "--steps {} takes no gradient step: learning starts after batch_size = {} env steps",
        args.steps,
        config.batch_size
    );
    config.total_env_steps = args.steps;
    config.learning_starts = config.batch_size as u64;
    config.eval.episodes = 0;
    config.eval.every_steps = u64::MAX;
    let spec = madt_envs::make_env(&config.env)?.spec().clone();
    let s = in_scratch(|out| {
        config.out = out;
        crate::maddpg::train_maddpg(&config, false, &indicatif::ProgressBar::hidden())
    })?;
    let steps = s.gradient_steps.max(1);
    let flops = maddpg_step_flops(&config, &spec) * steps as f64;
    let times = (s.seconds, s.seconds - s.update_seconds, s.update_seconds);
    let env = config.env.clone();
    Ok(TrainBenchReport::of(
        Algo::Maddpg,
        env,
        s.env_steps,
        times,
        steps,
        Some(flops),
    ))
}

/// FLOPs of QMIX's gradient steps that put `rows` through the networks: each agent-step
/// through the agents' network trained (encoder `[in, H]`, the GRU's two `[H, 3H]`, the head's
/// `[H, H]` and `[H, A]`) and through its target, each team step through the four
/// hypernetworks trained and through their targets (the mixing itself, `O(N E)` a row, left
/// out).
fn qmix_flops(
    config: &QmixConfig,
    spec: &madt_envs::EnvSpec,
    rows: crate::qmix::TrainedRows,
) -> f64 {
    let n = spec.n_agents();
    let ids = (config.obs_last_action, config.obs_agent_id);
    let agent = recurrent_agent_matrices(spec, config.rnn_hidden_dim, ids);
    let (s, e, he) = (
        spec.state_dim,
        config.mixing_embed_dim,
        config.hypernet_embed,
    );
    let hypernets: [&[(usize, usize)]; 4] = [
        &[(s, he), (he, n * e)],
        &[(s, he), (he, e)],
        &[(s, e)],
        &[(s, e), (e, 1)],
    ];
    let mixer: f64 = hypernets
        .iter()
        .map(|m| trained_row_flops(m) + forward_row_flops(m))
        .sum();
    let agent = trained_row_flops(&agent) + forward_row_flops(&agent);
    rows.agent as f64 * agent + rows.mixer as f64 * mixer
}

/// `bench train --algo qmix`: the loop from its first episodes (epsilon's anneal as
/// configured), no evaluation.
fn bench_qmix(args: &BenchTrainArgs) -> anyhow::Result<TrainBenchReport> {
    let mut config = qmix_config(&args.learner)?;
    config.total_env_steps = args.steps;
    config.eval.episodes = 0;
    config.eval.every_steps = u64::MAX;
    let spec = madt_envs::make_env(&config.env)?.spec().clone();
    let s = in_scratch(|out| {
        config.out = out;
        crate::qmix::train_qmix(&config, false, &indicatif::ProgressBar::hidden())
    })?;
    anyhow::ensure!(
        s.gradient_steps > 0,
        "--steps {} took no gradient step: the replay needs batch_size = {} episodes first",
        args.steps,
        config.batch_size
    );
    let flops = qmix_flops(&config, &spec, s.trained_rows);
    let times = (s.seconds, s.seconds - s.update_seconds, s.update_seconds);
    let (env, steps) = (config.env.clone(), s.gradient_steps);
    Ok(TrainBenchReport::of(
        Algo::Qmix,
        env,
        s.env_steps,
        times,
        steps,
        Some(flops),
    ))
}

/// A fresh scratch run directory's path under the system's temporary directory.
/// The matrices of QMIX's and COMA's shared recurrent network, `hidden` wide, on `spec` (its
/// input with the previous action and the id as `(last_action, agent_id)` say).
fn recurrent_agent_matrices(
    spec: &madt_envs::EnvSpec,
    h: usize,
    (last_action, agent_id): (bool, bool),
) -> [(usize, usize); 5] {
    let (n, a) = (spec.n_agents(), spec.n_actions().unwrap_or(0));
    let input = spec.obs_dim() + if last_action { a } else { 0 } + if agent_id { n } else { 0 };
    [(input, h), (h, 3 * h), (h, 3 * h), (h, h), (h, a)]
}

/// FLOPs of the COMA updates that put `rows` through the networks of `config` on `spec`: each
/// agent-step through the policy network trained, through the critic trained and through the
/// target critic's forward.
fn coma_flops(
    config: &crate::coma::ComaConfig,
    spec: &madt_envs::EnvSpec,
    rows: crate::coma::TrainedRows,
) -> f64 {
    let (c, n, a) = (
        config.critic_hidden_dim,
        spec.n_agents(),
        spec.n_actions().unwrap_or(0),
    );
    let ids = (config.obs_last_action, config.obs_agent_id);
    let agent = recurrent_agent_matrices(spec, config.rnn_hidden_dim, ids);
    let critic_in = spec.state_dim + spec.obs_dim() + 2 * n * a + n;
    let critic = [(critic_in, c), (c, c), (c, a)];
    rows.agent as f64 * trained_row_flops(&agent)
        + rows.critic as f64 * trained_row_flops(&critic)
        + rows.target as f64 * forward_row_flops(&critic)
}

fn bench_coma(args: &BenchTrainArgs) -> anyhow::Result<TrainBenchReport> {
    let mut config = coma_config(&args.learner)?;
    config.total_env_steps = args.steps;
    config.eval.episodes = 0;
    config.eval.every_steps = u64::MAX;
    let spec = madt_envs::make_env(&config.env)?.spec().clone();
    let s = in_scratch(|out| {
        config.out = out;
        crate::coma::train_coma(&config, false, &indicatif::ProgressBar::hidden())
    })?;
    anyhow::ensure!(
        s.updates > 0,
        "--steps {} took no update: one needs batch_size = {} episodes",
        args.steps,
        config.batch_size
    );
    let flops = coma_flops(&config, &spec, s.trained_rows);
    let times = (s.seconds, s.seconds - s.update_seconds, s.update_seconds);
    let (env, updates) = (config.env.clone(), s.updates);
    Ok(TrainBenchReport::of(
        Algo::Coma,
        env,
        s.env_steps,
        times,
        updates,
        Some(flops),
    ))
}

/// Runs `train` on a scratch run directory of this command's own (nothing else is in it),
/// removed after.
fn in_scratch<S>(train: impl FnOnce(PathBuf) -> anyhow::Result<S>) -> anyhow::Result<S> {
    let scratch = scratch_dir()?;
    let result = train(scratch.clone());
    let _ = std::fs::remove_dir_all(&scratch);
    result
}

impl TrainBenchReport {
    /// `algo`'s report on `env`: `env_steps` in `seconds`, of which `rollout_seconds` acting
    /// and `update_seconds` in `updates` updates of `flops` FLOPs in all (where counted).
    fn of(
        algo: Algo,
        env: String,
        env_steps: u64,
        (seconds, rollout_seconds, update_seconds): (f64, f64, f64),
        updates: u64,
        flops: Option<f64>,
    ) -> Self {
        let group = crate::distributed::world();
        let per_update = |c: crate::distributed::CollectiveCost| {
            let u = updates.max(1);
            crate::distributed::CollectiveCost {
                calls: c.calls / u,
                bytes: c.bytes / u,
                seconds: c.seconds / u as f64,
            }
        };
        Self {
            algo,
            env,
            env_steps,
            env_steps_per_s: env_steps as f64 / seconds,
            rollout_env_steps_per_s: env_steps as f64 / rollout_seconds,
            update_ms: 1e3 * update_seconds / updates.max(1) as f64,
            update_gflop_per_s: flops.map(|f| f / update_seconds / 1e9),
            threads: rayon::current_num_threads(),
            simd_tier: madt_model::kernels::simd_tier().name(),
            gemm_tier: madt_model::kernels::gemm_tier().name(),
            ranks: group.size(),
            collectives_per_update: (group.size() > 1).then(|| per_update(group.cost())),
        }
    }
}

fn scratch_dir() -> anyhow::Result<PathBuf> {
    let scratch = std::env::temp_dir().join(format!(
        "so2-madt-bench-train-{}-{}",
        std::process::id(),
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos())
    ));
    anyhow::ensure!(
        !scratch.exists(),
        "{}: the scratch directory exists",
        scratch.display()
    );
    Ok(scratch)
}

/// Trains `args.steps` env steps in a scratch run directory (removed after) and reports the
/// loop's throughput.
pub fn bench_train(args: &BenchTrainArgs) -> anyhow::Result<TrainBenchReport> {
    anyhow::ensure!(args.steps > 0, "--steps must be at least 1");
    if args.learner.algo == Algo::Finetune {
        return bench_finetune(args);
    }
    anyhow::ensure!(
        args.checkpoint.is_none(),
        "--checkpoint is for --algo finetune"
    );
    if args.learner.algo == Algo::Maddpg {
        return bench_maddpg(args);
    }
    if args.learner.algo == Algo::Qmix {
        return bench_qmix(args);
    }
    if args.learner.algo == Algo::Coma {
        return bench_coma(args);
    }
    let mut config = args.learner.config()?;
    config.total_env_steps = args.steps;
    config.eval.episodes = 0;
    config.eval.every_steps = u64::MAX;
    let spec = madt_envs::make_env(&config.env)?.spec().clone();
    let s: MappoSummary = in_scratch(|out| {
        config.out = out;
        train_mappo(&config, false, &indicatif::ProgressBar::hidden())
    })?;
    let updates = s.iterations.max(1);
    let flops = update_flops(&config, &spec) * updates as f64;
    let times = (s.seconds, s.rollout_seconds, s.update_seconds);
    let env = config.env.clone();
    Ok(TrainBenchReport::of(
        args.learner.algo,
        env,
        s.env_steps,
        times,
        updates,
        Some(flops),
    ))
}

/// `bench train --algo finetune`: fine-tunes the checkpoint for `args.steps` env steps (the
/// critic warm-up included, no evaluation) in a scratch run directory.
fn bench_finetune(args: &BenchTrainArgs) -> anyhow::Result<TrainBenchReport> {
    let l = &args.learner;
    let name = l
        .config
        .as_ref()
        .map_or("configs/finetune-2s3z.toml".to_owned(), |p| {
            p.display().to_string()
        });
    let mut table = match &l.config {
        Some(path) => crate::config::read_table(path)?,
        None => crate::config::parse_table(FINETUNE_2S3Z, &name)?,
    };
    if let Some(c) = &args.checkpoint {
        table.insert(
            "checkpoint".into(),
            toml::Value::String(c.display().to_string()),
        );
    }
    let mut config: crate::finetune::FinetuneConfig =
        crate::config::with_sets(table, &l.set, &name)?;
    let env = crate::finetune::pretrained_env(&config.checkpoint)?;
    if let Some(e) = &l.env {
        anyhow::ensure!(
            *e == env,
            "--env {e}: the checkpoint was trained on {env}; fine-tuning runs there"
        );
    }
    config.iterations = u64::MAX;
    config.eval.episodes = 0;
    let s = in_scratch(|out| {
        config.out = out;
        crate::finetune::finetune_until(
            &config,
            false,
            &indicatif::ProgressBar::hidden(),
            &crate::env_factory::registry(&env),
            args.steps,
        )
    })?;
    let times = (s.seconds, s.rollout_seconds, s.update_seconds);
    Ok(TrainBenchReport::of(
        Algo::Finetune,
        env,
        s.env_steps,
        times,
        s.iterations,
        None,
    ))
}

pub(crate) fn run_bench(args: &BenchTrainArgs, out: &mut dyn std::io::Write) -> anyhow::Result<()> {
    let r = bench_train(args)?;
    if args.json {
        writeln!(out, "{}", serde_json::to_string(&r)?)?;
    } else {
        writeln!(
            out,
            "{} on {}: {:.0} env-steps/s (rollouts {:.0}/s), {:.1} ms an update{} ({} env \
             steps, {} threads, kernels {}, gemm {})",
            r.algo.name(),
            r.env,
            r.env_steps_per_s,
            r.rollout_env_steps_per_s,
            r.update_ms,
            r.update_gflop_per_s
                .map_or(String::new(), |g| format!(" at {g:.1} GFLOP/s")),
            r.env_steps,
            r.threads,
            r.simd_tier,
            r.gemm_tier
        )?;
        if let Some(c) = &r.collectives_per_update {
            writeln!(
                out,
                "  across {} processes: {} collectives of {} bytes in all, {:.2} ms, an update \
                 (rank 0)",
                r.ranks,
                c.calls,
                c.bytes,
                1e3 * c.seconds
            )?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `--algo happo` is actors of their own with the sequential update, whatever the config
    /// says, and no other learner runs the sequential update; a `mamujoco:` id without a
    /// config gets the MuJoCo recipe.
    #[test]
    fn happo_and_the_mujoco_default() {
        let id = "mamujoco:HalfCheetah-2x3";
        let h = online_config(Algo::Happo, Some(id), None, &[]).unwrap();
        assert!(!h.share_actor && h.sequential_update && h.lagrangian.is_none());
        assert_eq!((h.envs, h.rollout_steps, h.ppo.epochs), (4, 512, 10));
        h.validate().unwrap();
        let set = online_config(Algo::MappoL, None, None, &[format!("env=\"{id}\"")]).unwrap();
        assert_eq!(
            set.lagrangian.unwrap().budget.keys().collect::<Vec<_>>(),
            ["velocity"]
        );
        let sets = [
            "sequential_update=true".to_owned(),
            "share_actor=false".to_owned(),
        ];
        let m = online_config(Algo::Mappo, None, None, &sets).unwrap();
        assert!(!m.share_actor && !m.sequential_update);
    }

    /// MADDPG reads its own config: the embedded default, `--env` naming the run, the
    /// overrides checked before anything is written.
    #[test]
    fn maddpg_has_its_own_config() {
        let args = |env: Option<&str>, set: &[&str]| LearnerArgs {
            algo: Algo::Maddpg,
            env: env.map(String::from),
            config: None,
            set: set.iter().map(|s| s.to_string()).collect(),
        };
        let c = maddpg_config(&args(None, &[])).unwrap();
        assert_eq!(
            (c.env.as_str(), c.batch_size),
            ("mamujoco:HalfCheetah-2x3", 256)
        );
        let w = maddpg_config(&args(Some("mamujoco:Walker2d-3x2"), &[])).unwrap();
        assert_eq!(w.out, PathBuf::from("runs/maddpg-mamujoco-Walker2d-3x2"));
        assert!(maddpg_config(&args(None, &["batch_size=0"])).is_err());
        assert!(maddpg_config(&args(None, &["tau=2.0"])).is_err());
        assert!(online_config(Algo::Maddpg, None, None, &[]).is_err());
    }

    #[test]
    fn env_names_the_run_and_cannot_be_given_twice() {
        let c = online_config(Algo::MappoL, Some("smac:3m"), None, &[]).unwrap();
        assert_eq!(c.env, "smac:3m");
        assert_eq!(c.out, PathBuf::from("runs/mappo-l-smac-3m"));
        assert!(c.lagrangian.is_some());
        let plain = online_config(Algo::Mappo, None, None, &["out=\"x\"".into()]).unwrap();
        assert_eq!((plain.env.as_str(), plain.lagrangian), ("smac:2s3z", None));
        assert_eq!(plain.out, PathBuf::from("x"));
        assert!(
            online_config(
                Algo::Mappo,
                Some("smac:3m"),
                None,
                &["env=\"smac:8m\"".into()]
            )
            .is_err()
        );
        // Values a run cannot start with are refused before it writes anything.
        for bad in [
            "ppo.gamma=1.5",
            "ppo.minibatches=100000",
            "ppo.actor_lr=inf",
            "envs=0",
        ] {
            let c = online_config(Algo::MappoL, None, None, &[bad.into()]).unwrap();
            assert!(c.validate().is_err(), "{bad}");
        }
        let negative = "lagrangian.budget.dangerous_area=-1.0".to_owned();
        let c = online_config(Algo::MappoL, None, None, &[negative]).unwrap();
        assert!(c.validate().is_err(), "a negative budget");
    }

    #[test]
    fn rmappo_runs_recurrent_networks_without_a_cost_term() {
        let c = online_config(Algo::Rmappo, None, None, &[]).unwrap();
        assert_eq!((c.env.as_str(), c.hidden), ("smac:2s3z", 128));
        assert_eq!(c.recurrent.map(|r| r.chunk_length), Some(10));
        assert!(c.lagrangian.is_none());
        // Another learner's config gets the recurrent defaults.
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/mappo-3m.toml");
        let c = online_config(Algo::Rmappo, None, Some(&path), &[]).unwrap();
        assert_eq!(c.recurrent, Some(RecurrentSection::default()));
        // Sequences must tile the rollout.
        let e = online_config(
            Algo::Rmappo,
            None,
            None,
            &["recurrent.chunk_length=7".into()],
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("recurrent.chunk_length"), "{e}");
        // MAPPO and MAPPO-L run MLPs on rMAPPO's config.
        let path =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/rmappo-2s3z.toml");
        let budget = ["lagrangian.budget.dangerous_area=40.0".to_string()];
        for (algo, sets) in [(Algo::Mappo, &[][..]), (Algo::MappoL, &budget[..])] {
            let c = online_config(algo, None, Some(&path), sets).unwrap();
            assert!(c.recurrent.is_none(), "{algo:?}");
        }
    }

    #[test]
    fn train_sends_finetuning_to_its_own_command() {
        let e = online_config(Algo::Finetune, None, None, &[])
            .unwrap_err()
            .to_string();
        assert!(e.contains("so2-madt finetune"), "{e}");
    }

    /// The whole loop, a few iterations, in the test profile (with overflow checks on).
    #[test]
    fn bench_train_reports_the_loop() {
        let args = BenchTrainArgs {
            learner: LearnerArgs {
                algo: Algo::MappoL,
                env: Some("smac:3m".into()),
                config: None,
                set: vec![
                    "envs=2".into(),
                    "rollout_steps=50".into(),
                    "hidden=16".into(),
                ],
            },
            steps: 200,
            checkpoint: None,
            json: true,
        };
        let r = bench_train(&args).unwrap();
        assert_eq!((r.env_steps, r.env.as_str()), (200, "smac:3m"));
        assert!(r.env_steps_per_s > 0.0 && r.update_ms > 0.0);
        assert!(r.update_gflop_per_s.is_some_and(|g| g > 0.0));
    }
}
