//! BCQ-MA: batch-constrained Q-learning (the discrete BCQ of Fujimoto et al., 2019) for many
//! agents, the paper's offline value-based baseline, on QMIX's networks, written top to
//! bottom:
//!
//! 1. The behaviour model `G(a | o)`: BC's shared actor fitted to the dataset's actions
//!    ([`crate::bc`]'s schedule).
//! 2. The dataset's episodes go into QMIX's episode replay. A truncated episode's last step
//!    is left out: the data holds no observation after it to bootstrap from.
//! 3. Gradient steps of QMIX's TD loss (the agents' recurrent Q network, the monotonic mixer,
//!    target copies every `target_update_interval` steps) on batches of episodes, each
//!    agent's action at `t + 1` the best among the *allowed* ones: available, and
//!    `G(a | o) > threshold * max_a' G(a' | o)`. So the targets never bootstrap from actions
//!    the data does not support (threshold 0 is offline QMIX).
//! 4. The checkpoint (the behaviour model, the agents' network, the mixer, `bcq.json`), then
//!    greedy episodes through `evaluate`, whose agents act among the allowed actions too.
//!
//! A run takes minutes, so it has no `--resume`, as BC's.

mod config;

use std::io::Write;
use std::path::Path;

use anyhow::Context;
use madt_data::{ActionsMut, Dataset, EpisodeActions};
use madt_envs::EnvSpec;
use madt_envs::seed::derive_seed;
use rand::SeedableRng;
use rand_chacha::ChaCha12Rng;
use serde::{Deserialize, Serialize};

pub use config::{BcqConfig, BehaviourSection};

use crate::env_factory::EnvFactory;
use crate::evaluate::{EvalReport, check_budget};
use crate::mappo::{ActorTape, Actors, CategoricalActor, Policy};
use crate::qmix::networks::InputLayout;
use crate::qmix::replay::{Episode, EpisodeBatch, EpisodeBuffer, EpisodeDims};
use crate::qmix::update::{Learner, Td};
use crate::qmix::{GreedyAgents, layout_for};

/// The trainer's own file in the checkpoint.
pub(crate) const TRAINER_STATE: &str = "bcq.json";
const BEHAVIOUR: &str = "behaviour.safetensors";
const AGENT: &str = "agent.safetensors";
const MIXER: &str = "mixer.safetensors";

/// What a run did.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct BcqSummary {
    /// The run directory.
    pub out: std::path::PathBuf,
    /// The dataset's environment.
    pub env: String,
    /// Episodes in the replay.
    pub episodes: usize,
    /// The behaviour model's last epoch's mean negative log-likelihood per agent-step.
    pub behaviour_loss: f64,
    /// Gradient steps of the Q networks.
    pub gradient_steps: u64,
    /// The last train line's mean TD loss.
    pub last_loss: f64,
    /// The greedy episodes after training (none with `eval.episodes = 0`).
    pub eval: Option<EvalReport>,
    /// Wall time, seconds.
    pub seconds: f64,
}

/// One line of `metrics.jsonl`: a behaviour-model epoch (`behaviour`), the mean TD loss of
/// the last `log_every_steps` gradient steps (`train`), or the final evaluation (`eval`, the
/// report's fields inline, as BC's).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct BcqMetrics {
    /// `behaviour`, `train` or `eval`.
    pub kind: String,
    /// Behaviour epochs (`behaviour`) or gradient steps (`train`, `eval`) done.
    pub step: u64,
    /// The mean loss (`behaviour`: negative log-likelihood; `train`: TD).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub loss: Option<f64>,
    /// The greedy episodes' report (`eval`).
    #[serde(flatten)]
    pub eval: Option<EvalReport>,
}

/// `bcq.json`.
#[derive(Debug, Serialize, Deserialize)]
struct TrainerState {
    config: BcqConfig,
    env: String,
    gradient_steps: u64,
}

/// Trains BCQ-MA on `config.dataset`, evaluating on the registry's environment of the
/// dataset's id.
pub fn train_bcq(
    config: &BcqConfig,
    progress: &indicatif::ProgressBar,
) -> anyhow::Result<BcqSummary> {
    let data = open(config)?;
    let env = data.manifest().env_id.clone();
    run(config, data, &crate::env_factory::registry(&env), progress)
}

/// [`train_bcq`] evaluating on the environments `make_env` makes (a user's own, whose spec is
/// the dataset's).
pub fn train_bcq_on(
    config: &BcqConfig,
    progress: &indicatif::ProgressBar,
    make_env: EnvFactory<'_>,
) -> anyhow::Result<BcqSummary> {
    let data = open(config)?;
    run(config, data, make_env, progress)
}

fn open(config: &BcqConfig) -> anyhow::Result<Dataset> {
    config.validate()?;
    crate::bc::open_for(&config.dataset, &config.out)
}

/// The shared behaviour actor of `spec` (BC's), its weights drawn from `seed`.
fn behaviour_actors(spec: &EnvSpec, hidden: usize, seed: u64) -> anyhow::Result<Actors> {
    Actors::for_spec(spec, hidden, false, true, |a| derive_seed(seed, 0xAC, a))
}

fn categorical(actors: &Actors) -> anyhow::Result<&CategoricalActor> {
    match &actors.policies()[0] {
        Policy::Categorical(c) => Ok(c),
        Policy::Gaussian(_) => anyhow::bail!("BCQ-MA's actions are discrete"),
    }
}

/// Which actions the filter allows, `[rows, A]`: available (`avail`) and more than
/// `threshold` times as likely under the behaviour model's log-probabilities `log_probs` as
/// the row's likeliest available action.
pub(crate) fn allowed(
    log_probs: &[f32],
    avail: &[u8],
    a: usize,
    threshold: f32,
    out: &mut Vec<u8>,
) {
    out.clear();
    let floor = threshold.ln();
    for (lp, mask) in log_probs.chunks_exact(a).zip(avail.chunks_exact(a)) {
        let best = (lp.iter().zip(mask))
            .filter(|(_, m)| **m != 0)
            .map(|(l, _)| *l)
            .fold(f32::NEG_INFINITY, f32::max);
        out.extend(
            lp.iter()
                .zip(mask)
                .map(|(l, m)| u8::from(*m != 0 && (*l - best > floor || *l == best))),
        );
    }
}

/// The behaviour model's filter over `obs` `[rows / N, N, obs]` and their masks `avail`
/// `[rows, A]` into `out`. Rows with no action available (an episode's padding) allow none.
struct Filter {
    actor: CategoricalActor,
    threshold: f32,
    tape: ActorTape,
    model_avail: Vec<u8>,
}

impl Filter {
    fn apply(&mut self, obs: &[f32], avail: &[u8], out: &mut Vec<u8>) -> anyhow::Result<()> {
        let a = self.actor.dims().2;
        // The model's softmax needs an action per row: padding rows get all of them.
        self.model_avail.clear();
        for mask in avail.chunks_exact(a) {
            if mask.iter().any(|m| *m != 0) {
                self.model_avail.extend_from_slice(mask);
            } else {
                self.model_avail.extend(std::iter::repeat_n(1, a));
            }
        }
        self.actor
            .forward(obs, Some(&self.model_avail), None, &mut self.tape)?;
        allowed(&self.tape.log_probs, avail, a, self.threshold, out);
        Ok(())
    }
}

/// A dataset episode as the replay keeps it, `None` for a truncated episode of one step
/// (nothing left once its last step goes).
fn replay_episode(e: &madt_data::Episode) -> Option<Episode> {
    let d = e.dims;
    let (n, o, s, a) = (d.n_agents, d.obs_dim, d.state_dim, d.action_dim);
    let EpisodeActions::Discrete(actions) = &e.actions else {
        return None;
    };
    let steps = e.len();
    let truncated = e.terminated.last() != Some(&1);
    let kept = if truncated { steps - 1 } else { steps };
    if kept == 0 {
        return None;
    }
    let mut ep = Episode {
        obs: e.obs[..(kept + usize::from(truncated)) * n * o].to_vec(),
        state: e.state[..(kept + usize::from(truncated)) * s].to_vec(),
        avail: e.avail[..(kept + usize::from(truncated)) * n * a].to_vec(),
        actions: actions[..kept * n].to_vec(),
        rewards: e.reward[..kept].to_vec(),
        terminated: !truncated,
    };
    if !truncated {
        // After a terminal step: no observation, never bootstrapped from.
        ep.obs.resize(ep.obs.len() + n * o, 0.0);
        ep.state.resize(ep.state.len() + s, 0.0);
        ep.avail.resize(ep.avail.len() + n * a, 0);
    }
    Some(ep)
}

fn run(
    config: &BcqConfig,
    data: Dataset,
    make_env: EnvFactory<'_>,
    progress: &indicatif::ProgressBar,
) -> anyhow::Result<BcqSummary> {
    let start = std::time::Instant::now();
    let spec = data.manifest().env_spec.clone();
    anyhow::ensure!(
        data.dims().discrete && !data.is_empty(),
        "{}: BCQ-MA learns Q values of discrete actions from episodes: the dataset's actions \
         are continuous, or it holds none",
        config.dataset.display()
    );
    // Everything that can refuse the run before it writes anything.
    let layout = layout_for(&spec, true, true)?;
    let mut actors = behaviour_actors(&spec, config.behaviour.hidden, config.seed)?;
    for (kind, v) in &config.budget {
        check_budget(&spec, kind, *v, &format!("[budget] {kind} = {v}"))?;
    }
    if config.eval.episodes > 0 {
        let env = make_env()?;
        anyhow::ensure!(
            env.spec() == &spec,
            "the evaluation's environments ({}) are not those the dataset was recorded on ({})",
            env.spec().id,
            spec.id
        );
    }
    // The replay of the data's episodes (step 2), built first: a dataset it cannot hold is
    // refused before anything is written.
    let (n, a) = (layout.n_agents, layout.n_actions);
    let mut buffer = EpisodeBuffer::new(EpisodeDims::of(&layout, &spec)?, data.len());
    for i in 0..data.len() {
        if let Some(e) = replay_episode(&data.episode(i)) {
            buffer
                .push(&e)
                .with_context(|| format!("{}: episode {i}", config.dataset.display()))?;
        }
    }
    anyhow::ensure!(
        buffer.len() >= config.batch_size,
        "{}: {} episodes to learn from, fewer than batch_size = {}",
        config.dataset.display(),
        buffer.len(),
        config.batch_size
    );
    std::fs::create_dir_all(&config.out)?;
    crate::run_dir::write_json(&config.out.join("config.json"), config)?;
    let mut metrics =
        std::io::BufWriter::new(std::fs::File::create(config.out.join("metrics.jsonl"))?);
    let mut write = |line: &BcqMetrics| -> anyhow::Result<()> {
        writeln!(metrics, "{}", serde_json::to_string(line)?)?;
        Ok(metrics.flush()?)
    };

    // 1. The behaviour model.
    let b = &config.behaviour;
    let schedule = crate::bc::Schedule {
        seed: config.seed,
        epochs: b.epochs,
        batch_size: b.batch_size,
        lr: b.lr,
        max_grad_norm: b.max_grad_norm,
    };
    let (_, behaviour_loss) =
        crate::bc::fit(&mut actors, &data, &schedule, progress, |epoch, _, loss| {
            write(&BcqMetrics {
                kind: "behaviour".into(),
                step: epoch as u64,
                loss: Some(loss),
                eval: None,
            })
        })?;
    let mut filter = Filter {
        actor: categorical(&actors)?.clone(),
        threshold: config.threshold,
        tape: ActorTape::default(),
        model_avail: Vec::new(),
    };

    // 3. Batch-constrained TD steps.
    let widths = (
        config.rnn_hidden_dim,
        config.mixing_embed_dim,
        config.hypernet_embed,
    );
    let (state_dim, clip) = (spec.state_dim, config.grad_norm_clip);
    let mut learner = Learner::fresh(layout, state_dim, widths, clip, config.seed)?;
    let td = Td {
        gamma: config.gamma,
        double_q: config.double_q,
        lr: config.lr,
    };
    let mut rng = ChaCha12Rng::seed_from_u64(derive_seed(config.seed, 0x5A, 3));
    let mut batch = EpisodeBatch::default();
    let mut mask = Vec::new();
    let (mut loss_sum, mut last_loss, mut since) = (0.0, f64::NAN, 0u64);
    progress.set_length(progress.length().unwrap_or(0) + config.gradient_steps);
    for step in 1..=config.gradient_steps {
        buffer.sample(config.batch_size, &mut rng, &mut batch)?;
        // Steps 1..=T: the targets' actions among the allowed.
        let rows = batch.episodes * n;
        filter.apply(
            &batch.obs[rows * layout.obs_dim..],
            &batch.avail[rows * a..],
            &mut mask,
        )?;
        batch.avail[rows * a..].copy_from_slice(&mask);
        let stats = (learner.step(&batch, &td)).with_context(|| format!("gradient step {step}"))?;
        if step.is_multiple_of(config.target_update_interval) {
            learner.update_targets();
        }
        (loss_sum, since) = (loss_sum + stats.loss, since + 1);
        if step.is_multiple_of(config.log_every_steps) || step == config.gradient_steps {
            last_loss = loss_sum / since as f64;
            write(&BcqMetrics {
                kind: "train".into(),
                step,
                loss: Some(last_loss),
                eval: None,
            })?;
            progress.set_message(format!("TD loss {last_loss:.4}"));
            (loss_sum, since) = (0.0, 0);
        }
        progress.inc(1);
    }

    // 4. The checkpoint, then the greedy episodes.
    let ckpt = config.out.join("checkpoint");
    crate::run_dir::replace_dir(&ckpt, Some(&spec), |tmp| {
        filter.actor.save(&tmp.join(BEHAVIOUR))?;
        crate::qmix::checkpoint::save_net(&learner.agent, &tmp.join(AGENT))?;
        learner.mixer.save(&tmp.join(MIXER))?;
        let state = TrainerState {
            config: config.clone(),
            env: spec.id.clone(),
            gradient_steps: config.gradient_steps,
        };
        crate::run_dir::write_json(&tmp.join(TRAINER_STATE), &state)
    })?;
    let eval = if config.eval.episodes > 0 {
        let report =
            crate::bc::final_evaluation(ckpt, &spec, &config.eval, &config.budget, make_env)?;
        write(&BcqMetrics {
            kind: "eval".into(),
            step: config.gradient_steps,
            loss: None,
            eval: Some(report.clone()),
        })?;
        Some(report)
    } else {
        None
    };
    Ok(BcqSummary {
        out: config.out.clone(),
        env: spec.id,
        episodes: buffer.len(),
        behaviour_loss,
        gradient_steps: config.gradient_steps,
        last_loss,
        eval,
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// A BCQ-MA checkpoint's agents, each greedy among its allowed actions.
pub struct BcqPolicy {
    q: GreedyAgents,
    filter: Filter,
    mask: Vec<u8>,
}

fn trainer_state(dir: &Path) -> anyhow::Result<TrainerState> {
    crate::run_dir::read_trainer_state(dir, TRAINER_STATE, "BCQ-MA", "pretrain --algo bcq-ma")
}

/// The env id of the BCQ-MA checkpoint in `dir`, if it is one.
pub fn checkpoint_env(dir: &Path) -> Option<String> {
    trainer_state(dir).ok().map(|s| s.env)
}

/// The agents of the BCQ-MA checkpoint in `dir` for environments of `spec`, to act in `envs`
/// environments.
pub fn load_policy(dir: &Path, spec: &EnvSpec, envs: usize) -> anyhow::Result<BcqPolicy> {
    crate::run_dir::verify(dir)?;
    crate::run_dir::check_env(dir, spec)?;
    let config = trainer_state(dir)?.config;
    let layout: InputLayout = layout_for(spec, true, true)?;
    let actors = behaviour_actors(spec, config.behaviour.hidden, 0)?;
    let mut actor = categorical(&actors)?.clone();
    actor.load(&dir.join(BEHAVIOUR))?;
    let q = GreedyAgents::load(&dir.join(AGENT), layout, config.rnn_hidden_dim, envs)?;
    Ok(BcqPolicy {
        q,
        filter: Filter {
            actor,
            threshold: config.threshold,
            tape: ActorTape::default(),
            model_avail: Vec::new(),
        },
        mask: Vec::new(),
    })
}

impl<E: madt_envs::MultiAgentEnv> madt_data::BehaviourPolicy<E> for BcqPolicy {
    fn begin_episode(&mut self, i: usize, env: &E) {
        self.q.begin_episode(i, env);
    }

    fn act(
        &mut self,
        i: usize,
        _env: &E,
        b: &madt_envs::StepBuffers,
        out: ActionsMut<'_>,
    ) -> madt_data::Result<()> {
        let fail = |e: anyhow::Error| {
            madt_data::DataError::Policy(format!("BCQ-MA agents in env {i}: {e:#}"))
        };
        let ActionsMut::Discrete(out) = out else {
            return Err(fail(anyhow::anyhow!("BCQ-MA's actions are discrete")));
        };
        self.filter
            .apply(&b.obs, &b.avail, &mut self.mask)
            .map_err(fail)?;
        self.q.act_env(i, &b.obs, &self.mask, out).map_err(fail)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Worked by hand with threshold 0.3: probabilities (0.5, 0.2, 0.3) allow all three
    /// (0.2 / 0.5 = 0.4 > 0.3), threshold 0.45 not the second; (0.8, 0.1, 0.1) only the
    /// first (0.1 / 0.8 < 0.3); an unavailable action never, even the likeliest (the best
    /// available is the reference then); a row of padding allows none.
    #[test]
    fn the_filter_allows_what_the_data_supports() {
        let ln = |p: &[f32]| p.iter().map(|x| x.ln()).collect::<Vec<f32>>();
        let mut lp = ln(&[0.5, 0.2, 0.3]);
        lp.extend(ln(&[0.8, 0.1, 0.1]));
        lp.extend(ln(&[0.8, 0.1, 0.1]));
        lp.extend(ln(&[0.4, 0.3, 0.3]));
        let avail = [1, 1, 1, 1, 1, 1, 0, 1, 1, 0, 0, 0];
        let mut out = Vec::new();
        allowed(&lp, &avail, 3, 0.3, &mut out);
        assert_eq!(out, [1, 1, 1, 1, 0, 0, 0, 1, 1, 0, 0, 0]);
        allowed(&lp, &avail, 3, 0.45, &mut out);
        assert_eq!(out[..3], [1, 0, 1]);
        // Threshold 0: every available action (offline QMIX).
        allowed(&lp, &avail, 3, 0.0, &mut out);
        assert_eq!(out, avail);
    }
}
