//! COMA (Foerster et al., 2018), counterfactual multi-agent policy gradients, written top to
//! bottom as pymarl runs it (but for the choices docs/architecture.md names: episodes that
//! end asynchronously in parallel environments, Adam, one layer more in the agents' head):
//! step the `VecEnv` with every agent's action drawn from the recurrent policy they share
//! (`policy`: the softmax over its available actions mixed with a uniform share `epsilon`),
//! and once `batch_size` episodes have ended, update on them (`update`: the centralised
//! critic `Q(s, u^{-a}, .)` (`critic`) one step per time step towards TD(lambda) targets of
//! its target network, then the policy gradient whose advantage is the taken action's value
//! less the policy's average over the agent's own actions, the others' held fixed);
//! evaluate greedily every `eval.every_steps` environment steps and save a checkpoint
//! (`checkpoint`), from which `--resume` goes on exactly as an uninterrupted run.
//!
//! ```no_run
//! use so2_madt::coma::{ComaConfig, train_coma};
//!
//! let text = "env = \"smac:3m\"\nout = \"runs/coma\"\ntotal_env_steps = 100000\n";
//! let config: ComaConfig = so2_madt::config::from_table(toml::from_str(text)?)?;
//! let summary = train_coma(&config, false, &indicatif::ProgressBar::hidden())?;
//! println!("{:?}", summary.eval.map(|e| e.win_rate));
//! # Ok::<(), anyhow::Error>(())
//! ```

mod checkpoint;
mod config;
mod critic;
mod policy;
mod update;

use std::io::Write;
use std::time::Instant;

use anyhow::Context;
use madt_envs::seed::derive_seed;
use madt_envs::{Actions, EnvSpec};
use rand::SeedableRng;
use rand_chacha::ChaCha12Rng;
use serde::{Deserialize, Serialize};

use crate::env_factory::EnvFactory;
use crate::evaluate::EpisodeTally;
use crate::mappo::{OnlineMetrics, eval_after, line};
use crate::qmix::replay::{Episode, EpisodeBatch, EpisodeBuffer, EpisodeDims};
use crate::qmix::{Acting, GreedyAgents, evaluate_greedy, keep_steps, layout_for, next_inputs};
pub(crate) use checkpoint::TRAINER_STATE;
pub use config::ComaConfig;
use critic::CriticLayout;
use update::Learner;
pub use update::TrainedRows;

/// What a run reports.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ComaSummary {
    /// Run directory.
    pub out: std::path::PathBuf,
    /// Environment steps done.
    pub env_steps: u64,
    /// Episodes played in training.
    pub episodes: u64,
    /// Wall time, seconds.
    pub seconds: f64,
    /// Updates (one per `batch_size` episodes ended).
    pub updates: u64,
    /// Critic steps (one per time step of each update's batch).
    pub critic_steps: u64,
    /// Of the wall time, in updates.
    pub update_seconds: f64,
    /// Rows the updates of this invocation put through the networks.
    pub trained_rows: TrainedRows,
    /// The last greedy evaluation.
    pub eval: Option<OnlineMetrics>,
}

/// Trains COMA on the registry's `config.env` (with `resume`, continues the run in
/// `config.out` from its checkpoint).
pub fn train_coma(
    config: &ComaConfig,
    resume: bool,
    progress: &indicatif::ProgressBar,
) -> anyhow::Result<ComaSummary> {
    train_coma_on(
        config,
        resume,
        progress,
        &crate::env_factory::registry(&config.env),
    )
}

/// The critic's inputs for environments of `spec`.
fn critic_layout(spec: &EnvSpec, n_actions: usize) -> CriticLayout {
    CriticLayout {
        n_agents: spec.n_agents(),
        state_dim: spec.state_dim,
        obs_dim: spec.obs_dim(),
        n_actions,
    }
}

/// [`train_coma`] on the environments `make_env` makes (a user's own discrete-action
/// [`MultiAgentEnv`](madt_envs::MultiAgentEnv), deterministic given its seed and actions for
/// `resume`); `config.env` must be their spec's id.
pub fn train_coma_on(
    config: &ComaConfig,
    resume: bool,
    progress: &indicatif::ProgressBar,
    make_env: EnvFactory<'_>,
) -> anyhow::Result<ComaSummary> {
    let start = Instant::now();
    config.validate()?;
    let mut vec = crate::env_factory::vec_env_of(make_env, config.envs, config.seed, &config.env)?;
    let spec = vec.spec().clone();
    let layout = layout_for(&spec, config.obs_last_action, config.obs_agent_id)
        .context("COMA's policy and critic are over discrete actions")?;
    let (n, a) = (layout.n_agents, layout.n_actions);
    let widths = (config.rnn_hidden_dim, config.critic_hidden_dim);
    let critic = critic_layout(&spec, a);
    let mut learner = Learner::fresh(layout, critic, widths, config.grad_norm_clip, config.seed)?;
    let dims = EpisodeDims::of(&layout, &spec)?;

    let ckpt = config.out.join("checkpoint");
    let metrics_path = config.out.join("metrics.jsonl");
    let (saved, mut metrics) = crate::run_dir::open_online_run(&config.out, resume, config, |c| {
        let saved = checkpoint::resume(&mut learner, dims, c, &spec, config)?;
        let env_steps = saved.1;
        Ok((saved, env_steps))
    })?;

    let e = config.envs;
    // The latest `batch_size` episodes: each update's batch, on-policy.
    let mut gathered = EpisodeBuffer::new(dims, config.batch_size);
    let mut batch = EpisodeBatch::default();
    // ChaCha12, whose position a checkpoint can keep.
    let mut rng = ChaCha12Rng::seed_from_u64(derive_seed(config.seed, 0xC0A, 2));
    let mut acting = Acting::new(e, n, config.rnn_hidden_dim);
    let mut running = vec![Episode::default(); e];
    let (mut obs, mut avail, mut soft, mut pi) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut starts = vec![true; e];
    let mut actions = vec![0u32; e * n];
    let (mut env_steps, mut updates, mut update_seconds) = (0u64, 0u64, 0.0);
    let (mut episodes, mut episodes_at_update) = (0u64, 0u64);
    let (mut next_eval, mut next_log) = (config.eval.every_steps, config.log_every_steps);
    let (mut tally, mut last_eval) = (EpisodeTally::default(), None);
    let mut last = update::StepStats::default();
    progress.set_length(config.total_env_steps);
    vec.keep_journal();
    match saved {
        Some((saved_batch, steps, run)) => {
            vec.restore(&run.envs)
                .context("--resume: bringing the environments back to the checkpoint")?;
            gathered = saved_batch;
            rng = run.rng.rng()?;
            env_steps = steps;
            (updates, episodes, episodes_at_update) =
                (run.updates, run.episodes, run.episodes_at_update);
            (next_log, tally) = (run.next_log, run.tally);
            (running, acting.hidden) = (run.running, run.hidden);
            last.entropy = run.last_entropy;
            next_eval = eval_after(env_steps, config.eval.every_steps);
            last_eval = crate::mappo::last_eval_line(&metrics_path)?;
            progress.set_position(env_steps.min(config.total_env_steps));
        }
        None => {
            vec.reset()?;
            for (i, episode) in running.iter_mut().enumerate() {
                episode.observe(vec.buffers(i));
            }
        }
    }
    while env_steps < config.total_env_steps {
        // 1. Act: each agent's action drawn from the shared policy, the recurrent states
        // carried.
        next_inputs(
            &vec,
            &running,
            &mut acting,
            (&mut obs, &mut avail, &mut starts),
        );
        let epsilon = config.epsilon(env_steps);
        let logits = acting.forward(&learner.agent, &layout, &obs, &starts)?;
        policy::policy(logits, &avail, a, epsilon, &mut soft, &mut pi);
        for (act, row) in actions.iter_mut().zip(pi.chunks_exact(a)) {
            *act = policy::sample(row, &mut rng);
        }
        vec.step(Actions::Discrete(&actions))?;

        // 2. Keep the steps; an ended episode joins the batch being gathered.
        episodes += keep_steps(&vec, &mut running, &actions, &mut tally, &mut gathered)?;
        env_steps += e as u64;
        progress.set_position(env_steps.min(config.total_env_steps));

        // 3. Learn from the latest `batch_size` episodes once that many have ended (those
        // that ended beyond, when several environments' episodes ended at once, are left
        // out: pymarl's runner plays exactly a batch).
        let t = Instant::now();
        if episodes - episodes_at_update >= config.batch_size as u64 {
            episodes_at_update = episodes;
            gathered.latest(&mut batch)?;
            last =
                (learner.step(&batch, &config.update(), epsilon, &mut rng)).with_context(|| {
                    format!("after {env_steps} env steps; the last checkpoint is kept")
                })?;
            updates += 1;
        }
        update_seconds += t.elapsed().as_secs_f64();
        let seconds = start.elapsed().as_secs_f64();
        if env_steps >= next_log {
            next_log = eval_after(env_steps, config.log_every_steps);
            if tally.episodes() > 0 {
                let mut l = line(&tally, "train", env_steps, seconds, Vec::new(), 0.0);
                // The last update's policy entropy, the collapse to watch for.
                l.entropy = last.entropy;
                writeln!(metrics, "{}", serde_json::to_string(&l)?)?;
            }
            tally = EpisodeTally::default();
            progress.set_message(format!(
                "epsilon {epsilon:.2}, critic loss {:.3}, Q taken {:.2}, advantage {:.3}, pi max {:.2}",
                last.critic_loss, last.q_taken_mean, last.advantage_mean, last.pi_max
            ));
        }

        // 4. Greedy evaluation and the checkpoint.
        if env_steps >= next_eval || env_steps >= config.total_env_steps {
            next_eval = eval_after(env_steps, config.eval.every_steps);
            if config.eval.episodes > 0 {
                let at = (config.envs, config.eval.episodes, config.seed);
                let eval = evaluate_greedy(&learner.agent, &layout, &spec, at, make_env)?;
                let l = line(&eval, "eval", env_steps, seconds, Vec::new(), 0.0);
                progress.set_message(format!("greedy win rate {:.3}", l.win_rate));
                writeln!(metrics, "{}", serde_json::to_string(&l)?)?;
                last_eval = Some(l);
            }
            let run = checkpoint::RunState {
                updates,
                episodes,
                episodes_at_update,
                next_log,
                tally: tally.clone(),
                rng: crate::run_dir::RngState::of(&rng),
                envs: vec.state()?,
                running: running.clone(),
                hidden: acting.hidden.clone(),
                batch_next: gathered.next(),
                last_entropy: last.entropy,
            };
            checkpoint::save(&learner, &gathered, &ckpt, &spec, config, env_steps, run)
                .with_context(|| format!("saving {}", ckpt.display()))?;
        }
    }
    Ok(ComaSummary {
        out: config.out.clone(),
        env_steps,
        episodes,
        seconds: start.elapsed().as_secs_f64(),
        updates,
        critic_steps: learner.critic_steps,
        update_seconds,
        trained_rows: learner.rows,
        eval: last_eval,
    })
}

/// The policy network of the COMA checkpoint in `dir` for environments of `spec` (their
/// checkpoint's: its config and manifest say so), acting greedily (each agent's most
/// probable available action) in `envs` environments.
pub fn load_policy(
    dir: &std::path::Path,
    spec: &EnvSpec,
    envs: usize,
) -> anyhow::Result<GreedyAgents> {
    crate::run_dir::verify(dir)?;
    crate::run_dir::check_env(dir, spec)?;
    let config = checkpoint::trained_config(dir)?;
    let layout = layout_for(spec, config.obs_last_action, config.obs_agent_id)?;
    let path = checkpoint::agent_file(dir);
    GreedyAgents::load(&path, layout, config.rnn_hidden_dim, envs)
}

/// The env id of the COMA checkpoint in `dir`, if it is one.
pub fn checkpoint_env(dir: &std::path::Path) -> Option<String> {
    checkpoint::trained_config(dir).ok().map(|c| c.env)
}
