//! QMIX (Rashid et al., 2018), the value-based baseline every SMAC user compares with first,
//! written top to bottom as pymarl runs it (but for the choices docs/architecture.md names:
//! parallel environments, Adam, one layer more in the agents' head): step the `VecEnv` with every agent's
//! epsilon-greedy action from the recurrent Q network they share (`networks`), keep whole
//! episodes in a replay (`replay`), and once `episodes_per_update` episodes have ended, take
//! a gradient step on `batch_size` of them (`update`: the TD loss of the monotonic mixer's
//! team value against its target networks'), copying the networks into their targets every
//! `target_update_interval` episodes; evaluate greedily every `eval.every_steps` environment
//! steps and save a checkpoint (`checkpoint`), from which `--resume` goes on exactly as an
//! uninterrupted run.
//!
//! ```no_run
//! use so2_madt::qmix::{QmixConfig, train_qmix};
//!
//! let text = "env = \"smac:3m\"\nout = \"runs/qmix\"\ntotal_env_steps = 100000\n";
//! let config: QmixConfig = so2_madt::config::from_table(toml::from_str(text)?)?;
//! let summary = train_qmix(&config, false, &indicatif::ProgressBar::hidden())?;
//! println!("{:?}", summary.eval.map(|e| e.win_rate));
//! # Ok::<(), anyhow::Error>(())
//! ```

pub(crate) mod checkpoint;
mod config;
pub(crate) mod networks;
pub(crate) mod replay;
pub(crate) mod update;

pub use update::TrainedRows;

use std::io::Write;
use std::time::Instant;

use anyhow::Context;
use madt_data::ActionsMut;
use madt_envs::seed::derive_seed;
use madt_envs::{Actions, EnvSpec, MultiAgentEnv, VecEnv};
use madt_model::kernels::{GruNet, GruNetTape, fused_gru_net};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha12Rng;
use serde::{Deserialize, Serialize};

use crate::env_factory::EnvFactory;
use crate::evaluate::EpisodeTally;
use crate::mappo::{GreedyEpisodes, OnlineMetrics, eval_after, greedy_episodes, line};
pub(crate) use checkpoint::TRAINER_STATE;
pub use config::QmixConfig;
pub(crate) use config::linear_anneal;
use networks::{InputLayout, greedy};
use replay::{Episode, EpisodeBatch, EpisodeBuffer, EpisodeDims};
use update::Learner;

/// What a run reports.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct QmixSummary {
    /// Run directory.
    pub out: std::path::PathBuf,
    /// Environment steps done.
    pub env_steps: u64,
    /// Episodes played in training.
    pub episodes: u64,
    /// Wall time, seconds.
    pub seconds: f64,
    /// Gradient steps taken.
    pub gradient_steps: u64,
    /// Of the wall time, in gradient steps (sampling the replay included).
    pub update_seconds: f64,
    /// Rows the gradient steps of this invocation put through the networks.
    pub trained_rows: update::TrainedRows,
    /// The last greedy evaluation.
    pub eval: Option<OnlineMetrics>,
}

/// Trains QMIX on the registry's `config.env` (with `resume`, continues the run in
/// `config.out` from its checkpoint).
pub fn train_qmix(
    config: &QmixConfig,
    resume: bool,
    progress: &indicatif::ProgressBar,
) -> anyhow::Result<QmixSummary> {
    train_qmix_on(
        config,
        resume,
        progress,
        &crate::env_factory::registry(&config.env),
    )
}

/// The agents' input layout for `spec`, which must have one discrete action space for all.
pub(crate) fn layout_of(spec: &EnvSpec, config: &QmixConfig) -> anyhow::Result<InputLayout> {
    layout_for(spec, config.obs_last_action, config.obs_agent_id)
}

/// The agents' input layout for `spec` with the last action and the id in or not.
pub(crate) fn layout_for(
    spec: &EnvSpec,
    last_action: bool,
    agent_id: bool,
) -> anyhow::Result<InputLayout> {
    let a = spec.n_actions().context(
        "the agents' network outputs one value per discrete action: the env's are continuous",
    )?;
    anyhow::ensure!(
        spec.action_spaces
            .iter()
            .all(|s| *s == spec.action_spaces[0]),
        "the agents share one network: {}'s agents have different action spaces",
        spec.id
    );
    Ok(InputLayout {
        n_agents: spec.n_agents(),
        obs_dim: spec.obs_dim(),
        n_actions: a,
        last_action,
        agent_id,
    })
}

/// [`train_qmix`] on the environments `make_env` makes (a user's own discrete-action
/// [`MultiAgentEnv`](madt_envs::MultiAgentEnv), deterministic given its seed and actions for
/// `resume`); `config.env` must be their spec's id.
pub fn train_qmix_on(
    config: &QmixConfig,
    resume: bool,
    progress: &indicatif::ProgressBar,
    make_env: EnvFactory<'_>,
) -> anyhow::Result<QmixSummary> {
    let start = Instant::now();
    config.validate()?;
    let mut vec = crate::env_factory::vec_env_of(make_env, config.envs, config.seed, &config.env)?;
    let spec = vec.spec().clone();
    let layout = layout_of(&spec, config)?;
    let (n, a) = (layout.n_agents, layout.n_actions);
    let widths = (
        config.rnn_hidden_dim,
        config.mixing_embed_dim,
        config.hypernet_embed,
    );
    let (state_dim, clip) = (spec.state_dim, config.grad_norm_clip);
    let mut learner = Learner::fresh(layout, state_dim, widths, clip, config.seed)?;
    let dims = EpisodeDims::of(&layout, &spec)?;

    let ckpt = config.out.join("checkpoint");
    let metrics_path = config.out.join("metrics.jsonl");
    let (saved, mut metrics) = crate::run_dir::open_online_run(&config.out, resume, config, |c| {
        let saved = checkpoint::resume(&mut learner, dims, c, &spec, config)?;
        let env_steps = saved.1;
        Ok((saved, env_steps))
    })?;

    let e = config.envs;
    let mut buffer = EpisodeBuffer::new(dims, config.buffer_size);
    let mut batch = EpisodeBatch::default();
    // ChaCha12, whose position a checkpoint can keep.
    let mut rng = ChaCha12Rng::seed_from_u64(derive_seed(config.seed, 0x5A, 2));
    let mut acting = Acting::new(e, n, config.rnn_hidden_dim);
    let mut running = vec![Episode::default(); e];
    let (mut obs, mut avail) = (Vec::new(), Vec::new());
    let mut starts = vec![true; e];
    let mut actions = vec![0u32; e * n];
    let (mut env_steps, mut gradient_steps, mut update_seconds) = (0u64, 0u64, 0.0);
    let (mut episodes, mut episodes_at_update, mut episodes_at_target) = (0u64, 0u64, 0u64);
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
            env_steps = steps;
            (gradient_steps, episodes) = (run.gradient_steps, run.episodes);
            (episodes_at_update, episodes_at_target) =
                (run.episodes_at_update, run.episodes_at_target);
            (next_log, tally) = (run.next_log, run.tally);
            (running, acting.hidden) = (run.running, run.hidden);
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
        // 1. Act: epsilon-greedy on the shared network's values, the recurrent states carried.
        next_inputs(
            &vec,
            &running,
            &mut acting,
            (&mut obs, &mut avail, &mut starts),
        );
        let epsilon = config.epsilon(env_steps);
        acting.act(&learner.agent, &layout, &obs, &avail, &starts, &mut actions)?;
        // (`acting.last` holds the greedy actions now; the next step reads the executed ones
        // back from the running episodes above.)
        explore(&mut actions, &avail, a, epsilon, &mut rng);
        vec.step(Actions::Discrete(&actions))?;

        // 2. Keep the steps; an ended episode goes into the replay, its env's next begins.
        episodes += keep_steps(&vec, &mut running, &actions, &mut tally, &mut buffer)?;
        env_steps += e as u64;
        progress.set_position(env_steps.min(config.total_env_steps));

        // 3. Learn: a gradient step per `episodes_per_update` episodes ended (several when
        // several environments' episodes ended at once), from a replay of at least a batch.
        let per_update = config.episodes_per_update as u64;
        if buffer.len() < config.batch_size {
            episodes_at_update = episodes;
        }
        let t = Instant::now();
        while episodes - episodes_at_update >= per_update {
            episodes_at_update += per_update;
            buffer.sample(config.batch_size, &mut rng, &mut batch)?;
            last = (learner.step(&batch, &config.td())).with_context(|| {
                format!("after {env_steps} env steps; the last checkpoint is kept")
            })?;
            gradient_steps += 1;
            if episodes - episodes_at_target >= config.target_update_interval {
                learner.update_targets();
                episodes_at_target = episodes;
            }
        }
        update_seconds += t.elapsed().as_secs_f64();
        let seconds = start.elapsed().as_secs_f64();
        if env_steps >= next_log {
            next_log = eval_after(env_steps, config.log_every_steps);
            if tally.episodes() > 0 {
                let l = line(&tally, "train", env_steps, seconds, Vec::new(), 0.0);
                writeln!(metrics, "{}", serde_json::to_string(&l)?)?;
            }
            tally = EpisodeTally::default();
            progress.set_message(format!(
                "epsilon {epsilon:.2}, TD loss {:.3}, Q_tot {:.2}, target {:.2}, grad norm {:.2}",
                last.loss, last.q_taken_mean, last.target_mean, last.grad_norm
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
                gradient_steps,
                episodes,
                episodes_at_update,
                episodes_at_target,
                next_log,
                tally: tally.clone(),
                rng: crate::run_dir::RngState::of(&rng),
                envs: vec.state()?,
                running: running.clone(),
                hidden: acting.hidden.clone(),
                replay_next: buffer.next(),
            };
            checkpoint::save(&learner, &buffer, &ckpt, &spec, config, env_steps, run)
                .with_context(|| format!("saving {}", ckpt.display()))?;
        }
    }
    Ok(QmixSummary {
        out: config.out.clone(),
        env_steps,
        episodes,
        seconds: start.elapsed().as_secs_f64(),
        gradient_steps,
        update_seconds,
        trained_rows: learner.rows,
        eval: last_eval,
    })
}

/// What the agents see at the next step of every env into `obs` `[E, N, obs]`, `avail`
/// `[E, N, A]` and `starts` `[E]` (the env's episode begins), and each agent's previous
/// action, the one its running episode executed, into `acting.last`.
pub(crate) fn next_inputs(
    vec: &VecEnv<Box<dyn MultiAgentEnv>>,
    running: &[Episode],
    acting: &mut Acting,
    (obs, avail, starts): (&mut Vec<f32>, &mut Vec<u8>, &mut [bool]),
) {
    let n = acting.n;
    obs.clear();
    avail.clear();
    for (i, episode) in running.iter().enumerate() {
        obs.extend_from_slice(&vec.buffers(i).obs);
        avail.extend_from_slice(&vec.buffers(i).avail);
        starts[i] = episode.steps() == 0;
        if let Some(tail) = episode.actions.len().checked_sub(n) {
            acting.last[i * n..(i + 1) * n].copy_from_slice(&episode.actions[tail..]);
        }
    }
}

/// Keeps the step `vec` just took with `actions` `[E, N]` in each env's running episode; an
/// ended one is tallied and goes into `buffer`, and its env's next begins. Returns how many
/// ended.
pub(crate) fn keep_steps(
    vec: &VecEnv<Box<dyn MultiAgentEnv>>,
    running: &mut [Episode],
    actions: &[u32],
    tally: &mut EpisodeTally,
    buffer: &mut EpisodeBuffer,
) -> anyhow::Result<u64> {
    let n = actions.len() / running.len().max(1);
    let mut ended_here = 0;
    for (i, episode) in running.iter_mut().enumerate() {
        let (b, ended) = match vec.terminal(i) {
            Some(t) => (t, true),
            None => (vec.buffers(i), false),
        };
        episode
            .actions
            .extend_from_slice(&actions[i * n..(i + 1) * n]);
        episode.rewards.push(b.reward);
        episode.terminated = b.terminated;
        episode.observe(b);
        if ended {
            tally.add(&b.info, true);
            buffer.push(episode)?;
            ended_here += 1;
            *episode = Episode::default();
            episode.observe(vec.buffers(i));
        }
    }
    Ok(ended_here)
}

/// The agents' actions step by step: their inputs (with each one's previous action), the
/// shared network on every agent's row at once, and the recurrent states it carries (QMIX's
/// Q values and COMA's policy logits alike).
pub(crate) struct Acting {
    /// `[E, N, H]`, zeroed where an episode starts.
    pub hidden: Vec<f32>,
    /// Each agent's previous action, `[E, N]` (read where no episode starts).
    pub last: Vec<u32>,
    inputs: Vec<f32>,
    q: Vec<f32>,
    row_starts: Vec<bool>,
    tape: GruNetTape,
    n: usize,
}

impl Acting {
    pub(crate) fn new(envs: usize, n: usize, hidden: usize) -> Self {
        Self {
            hidden: vec![0.0; envs * n * hidden],
            last: vec![0; envs * n],
            inputs: Vec::new(),
            q: Vec::new(),
            row_starts: Vec::new(),
            tape: GruNetTape::default(),
            n,
        }
    }

    /// The greedy available action of every agent of every env into `out` `[E, N]`, from
    /// `obs` `[E, N, obs]`, `avail` `[E, N, A]` and which envs start an episode `[E]`; each
    /// action becomes its agent's previous one for the next step.
    fn act(
        &mut self,
        agent: &GruNet,
        layout: &InputLayout,
        obs: &[f32],
        avail: &[u8],
        starts: &[bool],
        out: &mut [u32],
    ) -> anyhow::Result<()> {
        let a = layout.n_actions;
        self.forward(agent, layout, obs, starts)?;
        let mut picked = Vec::with_capacity(out.len());
        greedy(&self.q, avail, a, &mut picked);
        anyhow::ensure!(
            picked.len() == out.len(),
            "{} actions for {} agents' rows",
            out.len(),
            picked.len()
        );
        out.copy_from_slice(&picked);
        self.last.copy_from_slice(&picked);
        Ok(())
    }

    /// The network's outputs `[E, N, A]` for `obs` `[E, N, obs]` (each env's episode starting
    /// or not as `starts` `[E]` says), the recurrent states carried on.
    pub(crate) fn forward(
        &mut self,
        agent: &GruNet,
        layout: &InputLayout,
        obs: &[f32],
        starts: &[bool],
    ) -> anyhow::Result<&[f32]> {
        let (n, o, a) = (self.n, layout.obs_dim, layout.n_actions);
        self.inputs.clear();
        self.row_starts.clear();
        for (i, &start) in starts.iter().enumerate() {
            let last = (!start).then(|| &self.last[i * n..(i + 1) * n]);
            layout.push(&obs[i * n * o..(i + 1) * n * o], last, &mut self.inputs);
            self.row_starts.extend(std::iter::repeat_n(start, n));
        }
        self.q.resize(starts.len() * n * a, 0.0);
        agent.forward(
            &self.inputs,
            &self.hidden,
            &self.row_starts,
            &mut self.tape,
            &mut self.q,
        )?;
        self.hidden.copy_from_slice(self.tape.last_state());
        Ok(&self.q)
    }
}

/// With probability `epsilon` per agent, a uniformly drawn available action in place of the
/// greedy one (pymarl's `EpsilonGreedyActionSelector`; an agent with none available keeps
/// its action 0).
fn explore(actions: &mut [u32], avail: &[u8], a: usize, epsilon: f64, rng: &mut impl Rng) {
    for (act, mask) in actions.iter_mut().zip(avail.chunks_exact(a)) {
        if rng.random::<f64>() >= epsilon {
            continue;
        }
        let open = mask.iter().filter(|m| **m != 0).count();
        if open == 0 {
            continue;
        }
        let mut k = rng.random_range(0..open);
        for (x, &m) in mask.iter().enumerate() {
            if m != 0 {
                if k == 0 {
                    *act = x as u32;
                    break;
                }
                k -= 1;
            }
        }
    }
}

/// The shared recurrent network of a QMIX, BCQ-MA or COMA checkpoint acting greedily for
/// `evaluate` (each agent's available action of the highest output: Q value, or COMA's
/// policy logit), each env's recurrent states and previous actions its own.
pub struct GreedyAgents {
    agent: GruNet,
    layout: InputLayout,
    /// Per env, its agents' acting and whether its episode starts at the next step.
    acting: Vec<(Acting, bool)>,
}

/// The agents' network of the QMIX checkpoint in `dir` for environments of `spec` (their
/// checkpoint's: its config and manifest say so), to act in `envs` environments.
pub fn load_policy(
    dir: &std::path::Path,
    spec: &EnvSpec,
    envs: usize,
) -> anyhow::Result<GreedyAgents> {
    crate::run_dir::verify(dir)?;
    crate::run_dir::check_env(dir, spec)?;
    let config = checkpoint::trained_config(dir)?;
    let layout = layout_of(spec, &config)?;
    let path = checkpoint::agent_file(dir);
    GreedyAgents::load(&path, layout, config.rnn_hidden_dim, envs)
}

impl GreedyAgents {
    /// The shared network saved at `path`, `hidden` wide, for agents laid out as `layout`,
    /// to act in `envs` environments.
    pub(crate) fn load(
        path: &std::path::Path,
        layout: InputLayout,
        hidden: usize,
        envs: usize,
    ) -> anyhow::Result<Self> {
        let mut agent = fused_gru_net(layout.width(), hidden, layout.n_actions)?;
        checkpoint::load_net(&mut agent, path)?;
        Ok(Self::new(agent, layout, envs))
    }

    /// The greedy agents of `agent` (inputs laid out as `layout`) for `envs` environments.
    pub(crate) fn new(agent: GruNet, layout: InputLayout, envs: usize) -> Self {
        let hidden = agent.hidden();
        let acting = (0..envs)
            .map(|_| (Acting::new(1, layout.n_agents, hidden), true))
            .collect();
        Self {
            agent,
            layout,
            acting,
        }
    }

    /// Env `i`'s joint action for its agents' observations `obs` `[N, obs]`, each agent's
    /// greedy action among those `allowed` `[N, A]` (its available ones, or fewer).
    pub(crate) fn act_env(
        &mut self,
        i: usize,
        obs: &[f32],
        allowed: &[u8],
        out: &mut [u32],
    ) -> anyhow::Result<()> {
        let (acting, start) =
            (self.acting.get_mut(i)).context("more environments than the policy was loaded for")?;
        acting.act(&self.agent, &self.layout, obs, allowed, &[*start], out)?;
        *start = false;
        Ok(())
    }
}

/// The env id of the QMIX checkpoint in `dir`, if it is one.
pub fn checkpoint_env(dir: &std::path::Path) -> Option<String> {
    checkpoint::trained_config(dir).ok().map(|c| c.env)
}

impl<E: madt_envs::MultiAgentEnv> madt_data::BehaviourPolicy<E> for GreedyAgents {
    fn begin_episode(&mut self, i: usize, _env: &E) {
        if let Some((_, start)) = self.acting.get_mut(i) {
            *start = true;
        }
    }

    fn act(
        &mut self,
        i: usize,
        _env: &E,
        b: &madt_envs::StepBuffers,
        out: ActionsMut<'_>,
    ) -> madt_data::Result<()> {
        let fail = |e: String| madt_data::DataError::Policy(format!("agents in env {i}: {e}"));
        let ActionsMut::Discrete(out) = out else {
            return Err(fail("the agents' actions are discrete".into()));
        };
        (self.act_env(i, &b.obs, &b.avail, out)).map_err(|e| fail(format!("{e:#}")))
    }
}

/// The agents' greedy episodes (epsilon 0): `episodes` of them on `envs` environments of
/// the run seeded `seed`.
pub(crate) fn evaluate_greedy(
    agent: &GruNet,
    layout: &InputLayout,
    spec: &EnvSpec,
    (envs, episodes, seed): (usize, usize, u64),
    make_env: EnvFactory<'_>,
) -> anyhow::Result<EpisodeTally> {
    let at = GreedyEpisodes {
        spec,
        envs,
        episodes,
        seed: derive_seed(seed, 0xE7A1, 0),
    };
    let mut acting = Acting::new(at.envs_used(), layout.n_agents, agent.hidden());
    let mut act = |obs: &[f32], avail: &[u8], starts: &[bool], out: ActionsMut<'_>| match out {
        ActionsMut::Discrete(out) => acting.act(agent, layout, obs, avail, starts, out),
        ActionsMut::Continuous(_) => anyhow::bail!("the agents' actions are discrete"),
    };
    greedy_episodes(&at, make_env, &[], &mut act)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Epsilon 0 keeps the greedy actions; epsilon 1 draws every available action about as
    /// often and never an unavailable one.
    #[test]
    fn exploration_draws_only_available_actions() {
        let mut rng = ChaCha12Rng::seed_from_u64(3);
        let avail = [0u8, 1, 1, 0, 1];
        let mut kept = [4u32];
        explore(&mut kept, &avail, 5, 0.0, &mut rng);
        assert_eq!(kept, [4]);
        let mut counts = [0usize; 5];
        for _ in 0..3000 {
            let mut x = [0u32];
            explore(&mut x, &avail, 5, 1.0, &mut rng);
            counts[x[0] as usize] += 1;
        }
        assert_eq!((counts[0], counts[3]), (0, 0));
        // 1,000 expected each; 5 standard deviations (~26) either way.
        for k in [1, 2, 4] {
            assert!((870..=1130).contains(&counts[k]), "{counts:?}");
        }
    }
}
