//! MADDPG (Lowe et al., 2017), the paper's off-policy baseline on multi-agent MuJoCo, written
//! top to bottom: step the `VecEnv` with every agent's deterministic action plus Gaussian
//! exploration noise (uniform actions before `learning_starts`), keep the transitions in a
//! replay buffer (`replay`), take `gradient_steps` steps per environment step on uniform
//! samples of it (`update`: the centralised critic toward its target networks' bootstrap,
//! the actors up its action gradient, the soft target updates), evaluate the actors without
//! noise every `eval.every_steps` environment steps and save a checkpoint (`checkpoint`), from
//! which `--resume` goes on exactly as an uninterrupted run.
//!
//! ```no_run
//! use so2_madt::maddpg::{MaddpgConfig, train_maddpg};
//!
//! let text = "env = \"mamujoco:HalfCheetah-2x3\"\nout = \"runs/maddpg\"\ntotal_env_steps = 100000\n";
//! let config: MaddpgConfig = so2_madt::config::from_table(toml::from_str(text)?)?;
//! let summary = train_maddpg(&config, false, &indicatif::ProgressBar::hidden())?;
//! println!("{:?}", summary.eval.map(|e| e.return_mean));
//! # Ok::<(), anyhow::Error>(())
//! ```

mod checkpoint;
mod config;
mod networks;
mod replay;
mod update;

use std::io::Write;
use std::time::Instant;

use anyhow::Context;
use madt_data::ActionsMut;
use madt_envs::Actions;
use madt_envs::seed::derive_seed;
use madt_model::AdamWConfig;
use madt_ppo::gaussian::standard_normal;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha12Rng;
use serde::{Deserialize, Serialize};

use crate::env_factory::EnvFactory;
use crate::evaluate::EpisodeTally;
use crate::mappo::{GreedyEpisodes, OnlineMetrics, Trunk, eval_after, greedy_episodes, line};
pub use config::MaddpgConfig;
use networks::DeterministicActor;
use replay::{Batch, ReplayBuffer, Transition, TransitionDims};
use update::Learner;

/// What a run reports.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct MaddpgSummary {
    /// Run directory.
    pub out: std::path::PathBuf,
    /// Environment steps done.
    pub env_steps: u64,
    /// Wall time, seconds.
    pub seconds: f64,
    /// Gradient steps taken (critic steps; the actors take one per `policy_frequency`).
    pub gradient_steps: u64,
    /// Of the wall time, in gradient steps (sampling the buffer included).
    pub update_seconds: f64,
    /// The last greedy evaluation.
    pub eval: Option<OnlineMetrics>,
}

/// Trains MADDPG on the registry's `config.env` (with `resume`, continues the run in
/// `config.out` from its checkpoint).
pub fn train_maddpg(
    config: &MaddpgConfig,
    resume: bool,
    progress: &indicatif::ProgressBar,
) -> anyhow::Result<MaddpgSummary> {
    train_maddpg_on(
        config,
        resume,
        progress,
        &crate::env_factory::registry(&config.env),
    )
}

/// [`train_maddpg`] on the environments `make_env` makes (a user's own continuous-action
/// [`MultiAgentEnv`](madt_envs::MultiAgentEnv), deterministic given its seed and actions for
/// `resume`); `config.env` must be their spec's id.
pub fn train_maddpg_on(
    config: &MaddpgConfig,
    resume: bool,
    progress: &indicatif::ProgressBar,
    make_env: EnvFactory<'_>,
) -> anyhow::Result<MaddpgSummary> {
    let start = Instant::now();
    config.validate()?;
    let mut vec = crate::env_factory::vec_env_of(make_env, config.envs, config.seed, &config.env)?;
    let spec = vec.spec().clone();
    let (dim, low, high) = crate::env_factory::common_action_box(&spec)
        .context("MADDPG's deterministic actors need continuous actions")?;
    let (n, o, s) = (spec.n_agents(), spec.obs_dim(), spec.state_dim);
    let actors = (0..n)
        .map(|j| {
            let seed = derive_seed(config.seed, 0xAC, j as u64);
            DeterministicActor::new(o, dim, (low, high), config.hidden, seed)
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let critic_seed = derive_seed(config.seed, 0xC1, 0);
    let critic = Trunk::new(s + n * dim, config.hidden, 1, false, critic_seed, 1.0)?;
    let adam = AdamWConfig {
        weight_decay: 0.0,
        max_grad_norm: Some(config.max_grad_norm),
        beta2: 0.999,
        eps: 1e-8,
        ..AdamWConfig::default()
    };
    let mut learner = Learner::new(actors, critic, &adam, (n, o, dim, s))?;

    let dims = TransitionDims {
        obs: n * o,
        state: s,
        action: n * dim,
    };
    let ckpt = config.out.join("checkpoint");
    let metrics_path = config.out.join("metrics.jsonl");
    let (saved, mut metrics) = crate::run_dir::open_online_run(&config.out, resume, config, |c| {
        let saved = checkpoint::resume(&mut learner, dims, c, &spec, config)?;
        let env_steps = saved.1;
        Ok((saved, env_steps))
    })?;

    let mut buffer = ReplayBuffer::new(dims, config.buffer_size);
    let mut batch = Batch::default();
    // ChaCha12, whose position a checkpoint can keep.
    let mut rng = ChaCha12Rng::seed_from_u64(derive_seed(config.seed, 0x5A, 1));
    let e = config.envs;
    let (mut obs, mut state) = (vec![0f32; e * n * o], vec![0f32; e * s]);
    let mut actions = vec![0f32; e * n * dim];
    let half = 0.5 * (high - low);
    let (mut env_steps, mut gradient_steps, mut update_seconds) = (0u64, 0u64, 0.0);
    let (mut next_eval, mut next_log) = (config.eval.every_steps, config.log_every_steps);
    let (mut tally, mut last_eval) = (EpisodeTally::default(), None);
    let mut last = update::StepStats::default();
    progress.set_length(config.total_env_steps);
    vec.keep_journal();
    match saved {
        Some((saved_buffer, steps, run)) => {
            vec.restore(&run.envs)
                .context("--resume: bringing the environments back to the checkpoint")?;
            buffer = saved_buffer;
            rng = run.rng.rng()?;
            (env_steps, gradient_steps) = (steps, run.gradient_steps);
            (next_log, tally) = (run.next_log, run.tally);
            next_eval = eval_after(env_steps, config.eval.every_steps);
            last_eval = crate::mappo::last_eval_line(&metrics_path)?;
            progress.set_position(env_steps.min(config.total_env_steps));
        }
        None => vec.reset()?,
    }
    while env_steps < config.total_env_steps {
        // 1. Act: uniform before learning starts, then the actors plus Gaussian noise.
        for i in 0..e {
            obs[i * n * o..(i + 1) * n * o].copy_from_slice(&vec.buffers(i).obs);
            state[i * s..(i + 1) * s].copy_from_slice(&vec.buffers(i).state);
        }
        if env_steps < config.learning_starts {
            for x in &mut actions {
                *x = rng.random_range(low..high);
            }
        } else {
            learner.act(&obs, &mut actions)?;
            for x in &mut actions {
                let noise = config.exploration_noise * half * standard_normal(&mut rng);
                *x = (*x + noise).clamp(low, high);
            }
        }
        vec.step(Actions::Continuous(&actions))?;

        // 2. Keep the transitions (a truncated episode's with its final observation).
        for i in 0..e {
            let (b, ended) = match vec.terminal(i) {
                Some(t) => (t, true),
                None => (vec.buffers(i), false),
            };
            buffer.push(&Transition {
                obs: &obs[i * n * o..(i + 1) * n * o],
                state: &state[i * s..(i + 1) * s],
                action: &actions[i * n * dim..(i + 1) * n * dim],
                reward: b.reward,
                terminated: b.terminated,
                next_obs: &b.obs,
                next_state: &b.state,
            })?;
            if ended {
                tally.add(&b.info, true);
            }
        }
        env_steps += e as u64;
        progress.set_position(env_steps.min(config.total_env_steps));

        // 3. Learn.
        if env_steps >= config.learning_starts && buffer.len() >= config.batch_size {
            let t = Instant::now();
            for _ in 0..config.gradient_steps {
                buffer.sample(config.batch_size, &mut rng, &mut batch)?;
                let stats = learner.step(&batch, config, env_steps)?;
                last.critic_loss = stats.critic_loss;
                last.q = stats.q.or(last.q);
                gradient_steps += 1;
            }
            update_seconds += t.elapsed().as_secs_f64();
        }
        let seconds = start.elapsed().as_secs_f64();
        if env_steps >= next_log {
            next_log = eval_after(env_steps, config.log_every_steps);
            if tally.episodes() > 0 {
                let l = line(&tally, "train", env_steps, seconds, Vec::new(), 0.0);
                writeln!(metrics, "{}", serde_json::to_string(&l)?)?;
            }
            tally = EpisodeTally::default();
            progress.set_message(format!(
                "critic loss {:.3}, Q {:.2}",
                last.critic_loss,
                last.q.unwrap_or(f64::NAN)
            ));
        }

        // 4. Greedy evaluation and the checkpoint.
        if env_steps >= next_eval || env_steps >= config.total_env_steps {
            next_eval = eval_after(env_steps, config.eval.every_steps);
            if config.eval.episodes > 0 {
                let eval = evaluate_greedy(&mut learner, &spec, config, make_env)?;
                let l = line(&eval, "eval", env_steps, seconds, Vec::new(), 0.0);
                progress.set_message(format!("greedy return {:.1}", l.return_mean));
                writeln!(metrics, "{}", serde_json::to_string(&l)?)?;
                last_eval = Some(l);
            }
            let run = checkpoint::RunState {
                gradient_steps,
                next_log,
                tally: tally.clone(),
                rng: crate::run_dir::RngState::of(&rng),
                envs: vec.state()?,
                replay_next: buffer.next(),
            };
            checkpoint::save(&learner, &buffer, &ckpt, &spec, config, env_steps, run)
                .with_context(|| format!("saving {}", ckpt.display()))?;
        }
    }
    Ok(MaddpgSummary {
        out: config.out.clone(),
        env_steps,
        seconds: start.elapsed().as_secs_f64(),
        gradient_steps,
        update_seconds,
        eval: last_eval,
    })
}

/// The actors' episodes without exploration noise.
fn evaluate_greedy(
    learner: &mut Learner,
    spec: &madt_envs::EnvSpec,
    config: &MaddpgConfig,
    make_env: EnvFactory<'_>,
) -> anyhow::Result<EpisodeTally> {
    let at = GreedyEpisodes {
        spec,
        envs: config.envs,
        episodes: config.eval.episodes,
        seed: derive_seed(config.seed, 0xE7A1, 0),
    };
    let mut act = |obs: &[f32], _: &[u8], _: &[bool], out: ActionsMut<'_>| match out {
        ActionsMut::Continuous(out) => learner.act(obs, out),
        ActionsMut::Discrete(_) => anyhow::bail!("MADDPG's actions are continuous"),
    };
    greedy_episodes(&at, make_env, &[], &mut act)
}
