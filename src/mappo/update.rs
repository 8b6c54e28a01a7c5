//! PPO's epochs over one rollout, each network's gradient from its fused backward and one
//! AdamW step per minibatch.
//!
//! - MAPPO: per minibatch, the clipped surrogate with the entropy bonus for every actor and
//!   the clipped value loss for every critic. Recurrent networks train on minibatches of
//!   whole sequences, each from the state the rollout recorded at its first step.
//! - HAPPO (`sequential_update`): the actors one after another in a random order, each for
//!   all the epochs on its own agent's rows, its surrogate weighted by the ratio product of
//!   the agents updated before it ([`madt_ppo::sequential_weights`]); then the critics' epochs.

use std::ops::Range;

use anyhow::bail;
use madt_ppo::{
    Alone, Collective, Rollout, SharedMinibatch, ValueNorm, approx_kl_of, categorical,
    clipped_surrogate_grad, clipped_value_loss_grad, sequential_weights, update_order,
};
use rand::RngCore;

use super::actors::{ActorTapes, gather_agents};
use super::shares::Sharing;
use super::{Learner, Memory, Policy, PpoSection, Sequences};

/// What an update measured.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct UpdateStats {
    /// `KL(rollout policy || policy)` at the last minibatch, before its step (HAPPO: the mean
    /// over the agents of each one's at its last minibatch).
    pub kl: f64,
    /// Mean entropy over the first minibatch's agent-steps, before any step (HAPPO: over each
    /// agent's first minibatch, before its steps).
    pub entropy: f64,
    /// The same over the agent-steps with more than one available action.
    pub active_entropy: f64,
    /// `max |rho - 1|` on the first minibatch, before any step (HAPPO: on each agent's first,
    /// before its actor's steps): 0 to rounding when the update recomputes the
    /// log-probabilities the rollout recorded.
    pub first_ratio_error: f64,
}

/// One actor's rows of a minibatch: its inputs (observations, masks, the actions taken), what
/// [`forward_actor`] computes of them, and the loss's gradients [`backward_and_step`] takes.
#[derive(Debug, Default)]
pub(crate) struct ActorBatch {
    pub(crate) obs: Vec<f32>,
    pub(crate) avail: Vec<u8>,
    pub(crate) actions: Vec<u32>,
    pub(crate) continuous_actions: Vec<f32>,
    old_log_probs: Vec<f32>,
    advantages: Vec<f32>,
    /// HAPPO's weights of the surrogate's terms (empty: 1).
    weights: Vec<f32>,
    pub(crate) log_probs: Vec<f32>,
    pub(crate) entropy: Vec<f32>,
    pub(crate) d_log_probs: Vec<f32>,
    pub(crate) d_entropy: Vec<f32>,
}

/// Minibatch buffers, kept across updates.
#[derive(Debug, Default)]
pub(super) struct Minibatch {
    /// One per actor.
    actors: Vec<ActorBatch>,
    states: Vec<f32>,
    old_values: Vec<f32>,
    targets: Vec<f32>,
    values: Vec<f32>,
    d_values: Vec<f32>,
    actor_h0: Vec<f32>,
    actor_starts: Vec<bool>,
    critic_h0: Vec<f32>,
    critic_starts: Vec<bool>,
    /// HAPPO's ratio product per sample.
    sample_weights: Vec<f32>,
}

/// Rows `idx` of `src` `[S, width]`.
fn gather<T: Copy>(out: &mut Vec<T>, src: &[T], idx: &[usize], width: usize) {
    gather_agents(out, src, idx.iter().copied(), 1, 0..1, width);
}

/// Critic `c`'s old value and target of sample `i`, in its units before normalisation
/// (`c = 0`: the reward's).
fn raw(rollout: &Rollout, c: usize, i: usize) -> (f32, f32) {
    let k = rollout.dims.n_costs;
    if c == 0 {
        (rollout.values[i], rollout.returns[i])
    } else {
        (
            rollout.cost_values[i * k + c - 1],
            rollout.cost_returns[i * k + c - 1],
        )
    }
}

/// `p.epochs` epochs of `p.minibatches` minibatches over `rollout` with the (combined,
/// standardised) `advantages`; `entropy_coef` weighs the entropy bonus. Recurrent networks
/// get `(memory, chunk_length)`: the rollout's states and the length of their sequences.
/// `rollout` is this process's share of the whole batch (`sharing`): the minibatches are
/// the whole batch's, and every statistic and gradient is the whole minibatch's.
#[allow(clippy::too_many_arguments)]
pub(super) fn update(
    learner: &mut Learner,
    rollout: &Rollout,
    recurrent: Option<(&Memory, usize)>,
    advantages: &[f32],
    p: &PpoSection,
    entropy_coef: f64,
    rng: &mut dyn RngCore,
    mb: &mut Minibatch,
    env_steps: u64,
    sharing: &Sharing<'_>,
) -> anyhow::Result<UpdateStats> {
    let old_norms = learner.norms.clone();
    for (c, norm) in learner.norms.iter_mut().enumerate() {
        let targets: Vec<f32> = (0..rollout.len()).map(|i| raw(rollout, c, i).1).collect();
        norm.update_across(&targets, sharing.group);
    }
    mb.actors
        .resize_with(learner.actors.policies().len(), ActorBatch::default);
    let step = Step {
        rollout,
        advantages,
        p,
        entropy_coef,
        old_norms: &old_norms,
        env_steps,
        sharing,
    };
    if learner.sequential {
        anyhow::ensure!(recurrent.is_none(), "HAPPO's update is for MLP networks");
        return sequential_update(learner, &step, rng, mb);
    }
    joint_update(learner, &step, recurrent, rng, mb)
}

/// What every step of one update reads.
struct Step<'a> {
    rollout: &'a Rollout,
    advantages: &'a [f32],
    p: &'a PpoSection,
    entropy_coef: f64,
    /// The value norms the rollout's values were recorded under.
    old_norms: &'a [ValueNorm],
    env_steps: u64,
    sharing: &'a Sharing<'a>,
}

impl Step<'_> {
    /// The whole batch's minibatches of this epoch, this process's samples of each.
    fn minibatches(
        &self,
        recurrent: Option<(&Memory, usize)>,
        rng: &mut dyn RngCore,
    ) -> anyhow::Result<Vec<SharedMinibatch>> {
        let (n, share) = (self.p.minibatches, self.sharing.share());
        Ok(match recurrent {
            Some((_, chunk)) => self.rollout.sequence_minibatches_in(chunk, n, share, rng)?,
            None => self.rollout.minibatches_in(n, share, rng)?,
        })
    }
}

/// How this process's gradient of a minibatch's mean loss enters the whole minibatch's: its
/// share of the rows, and the processes to sum over.
#[derive(Clone, Copy)]
pub(crate) struct GradShare<'a> {
    across: &'a dyn Collective,
    /// This process's rows over the whole minibatch's.
    weight: f32,
}

impl<'a> GradShare<'a> {
    /// A process holding the whole minibatch.
    pub(crate) const ALONE: GradShare<'static> = GradShare {
        across: &Alone,
        weight: 1.0,
    };

    fn of(across: &'a dyn Collective, batch: &SharedMinibatch) -> Self {
        Self {
            across,
            weight: batch.samples.len() as f32 / batch.whole.max(1) as f32,
        }
    }

    /// `parts` (gradients of this process's mean) become the whole minibatch's mean's.
    fn reduce(self, parts: &mut [&mut [f32]]) {
        if self.across.size() == 1 {
            return;
        }
        for part in parts.iter_mut() {
            for g in part.iter_mut() {
                *g *= self.weight;
            }
            self.across.sum_f32(part);
        }
    }

    /// A mean of this process's rows (a KL) as the whole minibatch's.
    fn mean(self, local: f64) -> f64 {
        if self.across.size() == 1 {
            return local;
        }
        let mut v = [local * f64::from(self.weight)];
        self.across.sum(&mut v);
        v[0]
    }
}

/// MAPPO's: every actor and critic steps on every minibatch.
fn joint_update(
    learner: &mut Learner,
    s: &Step<'_>,
    recurrent: Option<(&Memory, usize)>,
    rng: &mut dyn RngCore,
    mb: &mut Minibatch,
) -> anyhow::Result<UpdateStats> {
    let (rollout, p) = (s.rollout, s.p);
    let n = rollout.dims.n_agents;
    let actors = mb.actors.len();
    let mut stats = UpdateStats::default();
    let mut first = true;
    let across = s.sharing.group;
    'epochs: for _ in 0..p.epochs {
        for batch in s.minibatches(recurrent, rng)? {
            let share = GradShare::of(across, &batch);
            let idx = batch.samples;
            let m = idx.len();
            // Time-major sequences: the first `idx.len() / chunk` samples are their starts.
            if let Some((memory, chunk)) = recurrent {
                let first = &idx[..m / chunk];
                gather(&mut mb.actor_h0, &memory.actor_h0, first, n * memory.hidden);
                mb.actor_starts.clear();
                mb.critic_starts.clear();
                for &i in &idx {
                    let s = memory.step_starts[i];
                    mb.actor_starts.extend(std::iter::repeat_n(s, n));
                    mb.critic_starts.push(s);
                }
            }
            let actor_seq = recurrent.map(|_| Sequences {
                h0: &mb.actor_h0,
                starts: &mb.actor_starts,
            });
            let mut entropy = EntropySums::default();
            let mut kl = 0.0;
            for (a, batch) in mb.actors.iter_mut().enumerate() {
                actor_forward(learner, a, batch, s, &idx, None, actor_seq)?;
                if first {
                    entropy.add(batch, rollout.dims.n_actions);
                    stats.first_ratio_error = stats.first_ratio_error.max(ratio_error(batch));
                }
                // The actors' rows are as many each: the mean of their means is the mean.
                kl += kl_of(batch)? / actors as f64;
            }
            stats.kl = share.mean(kl);
            if first {
                first = false;
                (stats.entropy, stats.active_entropy) = entropy.means_across(across);
                let mut error = [stats.first_ratio_error];
                across.max(&mut error);
                stats.first_ratio_error = error[0];
            }
            // Past the KL target the actors take no more steps; this minibatch still trains
            // the critics, then the update ends.
            let stop = p.target_kl.is_some_and(|t| stats.kl > t);
            if !stop {
                for (a, batch) in mb.actors.iter_mut().enumerate() {
                    actor_step(learner, a, batch, s, share)?;
                }
            }
            critic_steps(learner, s, &idx, recurrent, mb, share)?;
            if stop {
                break 'epochs;
            }
        }
    }
    Ok(stats)
}

/// HAPPO's: the agents' actors in a random order, each weighted by the ratio product of those
/// before it, then the critics.
fn sequential_update(
    learner: &mut Learner,
    s: &Step<'_>,
    rng: &mut dyn RngCore,
    mb: &mut Minibatch,
) -> anyhow::Result<UpdateStats> {
    let (rollout, p) = (s.rollout, s.p);
    let (n, len) = (rollout.dims.n_agents, rollout.len());
    mb.sample_weights.clear();
    mb.sample_weights.resize(len, 1.0);
    let everything: Vec<usize> = (0..len).collect();
    let mut stats = UpdateStats::default();
    let mut entropy = EntropySums::default();
    anyhow::ensure!(
        !learner.actors.is_shared() || n == 1,
        "HAPPO's sequential update needs an actor per agent"
    );
    let order = update_order(n, rng);
    let across = s.sharing.group;
    for (position, &j) in order.iter().enumerate() {
        let (mut first, mut kl) = (true, 0.0);
        'epochs: for _ in 0..p.epochs {
            for shared in s.minibatches(None, rng)? {
                let share = GradShare::of(across, &shared);
                let batch = &mut mb.actors[j];
                let weights = Some(mb.sample_weights.as_slice());
                actor_forward(learner, j, batch, s, &shared.samples, weights, None)?;
                // Agent j's actor is as the rollout left it until its turn: its first ratio
                // is 1.
                if first {
                    first = false;
                    entropy.add(batch, rollout.dims.n_actions);
                    stats.first_ratio_error = stats.first_ratio_error.max(ratio_error(batch));
                }
                kl = share.mean(kl_of(batch)?);
                if p.target_kl.is_some_and(|t| kl > t) {
                    break 'epochs;
                }
                actor_step(learner, j, batch, s, share)?;
            }
        }
        stats.kl += kl / n as f64;
        // The agents after this one see its ratios on the whole rollout, after its update.
        if position + 1 < n {
            let batch = &mut mb.actors[j];
            actor_forward(learner, j, batch, s, &everything, None, None)?;
            sequential_weights(
                &mut mb.sample_weights,
                &batch.log_probs,
                &batch.old_log_probs,
            )?;
        }
    }
    (stats.entropy, stats.active_entropy) = entropy.means_across(across);
    let mut error = [stats.first_ratio_error];
    across.max(&mut error);
    stats.first_ratio_error = error[0];
    for _ in 0..p.epochs {
        for shared in s.minibatches(None, rng)? {
            let share = GradShare::of(across, &shared);
            critic_steps(learner, s, &shared.samples, None, mb, share)?;
        }
    }
    Ok(stats)
}

/// Actor `a`'s rows of the samples `idx` into `batch` (with HAPPO's `weights` per sample),
/// and their log-probabilities and entropies under it.
#[allow(clippy::too_many_arguments)]
fn actor_forward(
    learner: &mut Learner,
    a: usize,
    batch: &mut ActorBatch,
    s: &Step<'_>,
    idx: &[usize],
    weights: Option<&[f32]>,
    seq: Option<Sequences<'_>>,
) -> anyhow::Result<()> {
    fill_actor_batch(batch, s, idx, learner.actors.agents_of(a), weights);
    let policy = &learner.actors.policies()[a];
    forward_actor(policy, &mut learner.actor_tapes[a], batch, seq)
}

/// `KL(rollout policy || policy)` over a batch's rows (0 without any: a process may hold
/// none of a minibatch of the whole batch).
fn kl_of(batch: &ActorBatch) -> anyhow::Result<f64> {
    if batch.log_probs.is_empty() {
        return Ok(0.0);
    }
    Ok(approx_kl_of(&batch.log_probs, &batch.old_log_probs)?)
}

/// `batch` filled with the rows of `agents` of the samples `idx`, each sample's advantage
/// (and HAPPO's weight) repeated for each of its agents.
fn fill_actor_batch(
    batch: &mut ActorBatch,
    s: &Step<'_>,
    idx: &[usize],
    agents: Range<usize>,
    weights: Option<&[f32]>,
) {
    let r = s.rollout;
    let d = r.dims;
    let (n, per_sample) = (d.n_agents, agents.len());
    let rows = || idx.iter().copied();
    gather_agents(&mut batch.obs, &r.obs, rows(), n, agents.clone(), d.obs_dim);
    gather_agents(
        &mut batch.avail,
        &r.avail,
        rows(),
        n,
        agents.clone(),
        d.n_actions,
    );
    if d.act_dim == 0 {
        gather_agents(&mut batch.actions, &r.actions, rows(), n, agents.clone(), 1);
    } else {
        let (out, src) = (&mut batch.continuous_actions, &r.continuous_actions);
        gather_agents(out, src, rows(), n, agents.clone(), d.act_dim);
    }
    gather_agents(&mut batch.old_log_probs, &r.log_probs, rows(), n, agents, 1);
    let repeat = |out: &mut Vec<f32>, per: &[f32]| {
        out.clear();
        out.extend(rows().flat_map(|i| std::iter::repeat_n(per[i], per_sample)));
    };
    repeat(&mut batch.advantages, s.advantages);
    match weights {
        Some(w) => repeat(&mut batch.weights, w),
        None => batch.weights.clear(),
    }
}

/// The log-probabilities of the batch's actions and the entropies under `policy`.
pub(crate) fn forward_actor(
    policy: &Policy,
    tapes: &mut ActorTapes,
    batch: &mut ActorBatch,
    seq: Option<Sequences<'_>>,
) -> anyhow::Result<()> {
    batch.log_probs.clear();
    batch.entropy.clear();
    if batch.obs.is_empty() {
        return Ok(());
    }
    match policy {
        Policy::Categorical(actor) => {
            let tape = &mut tapes.categorical;
            actor.forward(&batch.obs, Some(&batch.avail), seq, tape)?;
            let na = actor.dims().2;
            for (row, &a) in tape.log_probs.chunks_exact(na).zip(&batch.actions) {
                batch.log_probs.push(row[a as usize]);
                batch.entropy.push(categorical::entropy(row));
            }
        }
        Policy::Gaussian(actor) => {
            actor.forward(&batch.obs, seq, &mut tapes.gaussian)?;
            let h = actor.log_probs(
                &tapes.gaussian,
                &batch.continuous_actions,
                &mut batch.log_probs,
            );
            batch.entropy.resize(batch.log_probs.len(), h);
        }
    }
    Ok(())
}

/// `max |rho - 1|` of a batch's forward.
fn ratio_error(batch: &ActorBatch) -> f64 {
    batch
        .log_probs
        .iter()
        .zip(&batch.old_log_probs)
        .map(|(l, o)| (f64::from(l - o).exp() - 1.0).abs())
        .fold(0.0, f64::max)
}

/// Entropy sums over agent-steps, all of them and those with a choice.
#[derive(Debug, Default)]
struct EntropySums {
    sum: f64,
    rows: usize,
    active: f64,
    active_rows: usize,
}

impl EntropySums {
    fn add(&mut self, batch: &ActorBatch, n_actions: usize) {
        let sum = batch.entropy.iter().map(|h| f64::from(*h)).sum::<f64>();
        self.sum += sum;
        self.rows += batch.entropy.len();
        // Continuous actors always have a choice; discrete agents with one available action
        // (the dead) have none.
        if n_actions == 0 {
            self.active += sum;
            self.active_rows += batch.entropy.len();
            return;
        }
        for (h, flags) in batch
            .entropy
            .iter()
            .zip(batch.avail.chunks_exact(n_actions))
        {
            if flags.iter().filter(|f| **f != 0).count() > 1 {
                self.active += f64::from(*h);
                self.active_rows += 1;
            }
        }
    }

    /// The mean entropy over all the rows and over the active ones (0 without any), over
    /// every process's rows.
    fn means_across(&self, across: &dyn Collective) -> (f64, f64) {
        let mut sums = [
            self.sum,
            self.rows as f64,
            self.active,
            self.active_rows as f64,
        ];
        across.sum(&mut sums);
        let mean = |sum: f64, rows: f64| if rows > 0.0 { sum / rows } else { 0.0 };
        (mean(sums[0], sums[1]), mean(sums[2], sums[3]))
    }
}

/// One step of actor `a` on `batch` (its log-probabilities and entropies already computed by
/// [`forward_actor`]): `loss = surrogate - coef * mean(H)`.
fn actor_step(
    learner: &mut Learner,
    a: usize,
    batch: &mut ActorBatch,
    s: &Step<'_>,
    share: GradShare<'_>,
) -> anyhow::Result<()> {
    let (p, entropy_coef) = (s.p, s.entropy_coef);
    let rows = batch.log_probs.len();
    if rows == 0 {
        return step_without_rows(learner, a, share, p.actor_lr);
    }
    batch.d_log_probs.resize(rows, 0.0);
    let weights = (!batch.weights.is_empty()).then_some(batch.weights.as_slice());
    let surrogate = clipped_surrogate_grad(
        &batch.log_probs,
        &batch.old_log_probs,
        &batch.advantages,
        p.clip,
        weights,
        &mut batch.d_log_probs,
    )?;
    let mean_h = batch.entropy.iter().map(|h| f64::from(*h)).sum::<f64>() / rows.max(1) as f64;
    check_finite(surrogate - entropy_coef * mean_h, "actor", s.env_steps)?;
    batch.d_entropy.clear();
    batch
        .d_entropy
        .resize(rows, (-entropy_coef / rows.max(1) as f64) as f32);
    let Learner {
        actors,
        actor_opts,
        actor_tapes,
        actor_grads,
        log_std_grads,
        ..
    } = learner;
    backward_and_step(
        &mut actors.policies_mut()[a],
        &mut actor_tapes[a],
        batch,
        actor_grads,
        log_std_grads,
        &mut actor_opts[a],
        p.actor_lr,
        share,
    )
}

/// Actor `a`'s step on a minibatch of which this process holds no row: a zero gradient into
/// the whole minibatch's.
fn step_without_rows(
    learner: &mut Learner,
    a: usize,
    share: GradShare<'_>,
    lr: f64,
) -> anyhow::Result<()> {
    let Learner {
        actors,
        actor_opts,
        actor_grads,
        log_std_grads,
        ..
    } = learner;
    actor_grads.fill(0.0);
    log_std_grads.fill(0.0);
    apply_step(
        &mut actors.policies_mut()[a],
        actor_grads,
        log_std_grads,
        &mut actor_opts[a],
        lr,
        share,
    )
}

/// The gradient of `sum d_log_probs log p(action) + sum d_entropy H` through `policy`'s last
/// [`forward_actor`] on `batch`, then one step of `opt` at `lr`: PPO's actor step and
/// behaviour cloning's alike. `actor_grads` and `log_std_grads` are scratch of the network's
/// and the log-std's sizes; `share` makes the gradient the whole minibatch's
/// ([`GradShare::ALONE`] for a process holding all of it).
#[allow(clippy::too_many_arguments)]
pub(crate) fn backward_and_step(
    policy: &mut Policy,
    tapes: &mut ActorTapes,
    batch: &ActorBatch,
    actor_grads: &mut [f32],
    log_std_grads: &mut [f32],
    opt: &mut madt_model::FlatAdamW,
    lr: f64,
    share: GradShare<'_>,
) -> anyhow::Result<()> {
    match policy {
        Policy::Categorical(actor) => actor.backward(
            &mut tapes.categorical,
            &batch.actions,
            &batch.d_log_probs,
            &batch.d_entropy,
            actor_grads,
        )?,
        Policy::Gaussian(actor) => actor.backward(
            &mut tapes.gaussian,
            &batch.continuous_actions,
            &batch.d_log_probs,
            &batch.d_entropy,
            actor_grads,
            log_std_grads,
        )?,
    }
    apply_step(policy, actor_grads, log_std_grads, opt, lr, share)
}

/// One step of `opt` on `policy` with its gradients, made the whole minibatch's by `share`.
fn apply_step(
    policy: &mut Policy,
    actor_grads: &mut [f32],
    log_std_grads: &mut [f32],
    opt: &mut madt_model::FlatAdamW,
    lr: f64,
    share: GradShare<'_>,
) -> anyhow::Result<()> {
    share.reduce(&mut [&mut *actor_grads, &mut *log_std_grads]);
    match policy {
        Policy::Categorical(actor) => {
            let net = actor.net_mut();
            let parts = net.grad_parts(actor_grads);
            opt.step_parts(&mut net.params_mut(), &parts, lr)?;
        }
        Policy::Gaussian(actor) => {
            let mut parts = actor.net().grad_parts(actor_grads);
            parts.push(log_std_grads);
            opt.step_parts(&mut actor.params_mut(), &parts, lr)?;
        }
    }
    Ok(())
}

/// One step of every critic on the samples `idx` (recurrent ones from the states `mb`'s
/// sequence starts hold).
fn critic_steps(
    learner: &mut Learner,
    s: &Step<'_>,
    idx: &[usize],
    recurrent: Option<(&Memory, usize)>,
    mb: &mut Minibatch,
    share: GradShare<'_>,
) -> anyhow::Result<()> {
    let (rollout, p) = (s.rollout, s.p);
    let m = idx.len();
    gather(
        &mut mb.states,
        &rollout.critic_input,
        idx,
        rollout.dims.critic_dim,
    );
    let critics = learner
        .critics
        .iter_mut()
        .zip(&mut learner.critic_opts)
        .zip(&mut learner.critic_grads)
        .zip(s.old_norms.iter().zip(&learner.norms));
    for (c, (((critic, opt), grads), (old_norm, norm))) in critics.enumerate() {
        if m == 0 {
            // None of the minibatch's rows is this process's: a zero gradient into the whole's.
            grads.fill(0.0);
            share.reduce(&mut [&mut grads[..]]);
            let net = critic.net_mut();
            let parts = net.grad_parts(grads);
            opt.step_parts(&mut net.params_mut(), &parts, p.critic_lr)?;
            continue;
        }
        mb.old_values.clear();
        mb.targets.clear();
        for &i in idx {
            let (v, t) = raw(rollout, c, i);
            mb.old_values.push(old_norm.normalise(v));
            mb.targets.push(norm.normalise(t));
        }
        let seq = match recurrent {
            Some((memory, chunk)) => {
                let starts = &idx[..m / chunk];
                gather(
                    &mut mb.critic_h0,
                    &memory.critic_h0[c],
                    starts,
                    memory.hidden,
                );
                Some(Sequences {
                    h0: &mb.critic_h0,
                    starts: &mb.critic_starts,
                })
            }
            None => None,
        };
        critic.forward(&mb.states, seq, &mut learner.critic_tape, &mut mb.values)?;
        mb.d_values.resize(m, 0.0);
        let loss = clipped_value_loss_grad(
            &mb.values,
            &mb.old_values,
            &mb.targets,
            p.value_clip,
            &mut mb.d_values,
        )?;
        check_finite(loss, "critic", s.env_steps)?;
        critic
            .net()
            .backward(&mut learner.critic_tape, &mb.d_values, grads)?;
        share.reduce(&mut [&mut grads[..]]);
        let net = critic.net_mut();
        let parts = net.grad_parts(grads);
        opt.step_parts(&mut net.params_mut(), &parts, p.critic_lr)?;
    }
    Ok(())
}

fn check_finite(loss: f64, what: &str, env_steps: u64) -> anyhow::Result<()> {
    if !loss.is_finite() {
        bail!(
            "the {what} loss is {loss} after {env_steps} env steps; the last checkpoint is kept; \
             lower ppo.actor_lr / ppo.critic_lr"
        );
    }
    Ok(())
}
