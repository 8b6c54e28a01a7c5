//! PPO's epochs over one rollout: per minibatch, the clipped surrogate with the entropy bonus
//! for the actor and the clipped value loss for every critic, each network's gradient from
//! its fused backward and one AdamW step. Recurrent networks train on minibatches of whole
//! sequences, each from the state the rollout recorded at its first step.

use anyhow::bail;
use madt_ppo::{
    Rollout, approx_kl_of, categorical, clipped_surrogate_grad, clipped_value_loss_grad,
};
use rand::RngCore;

use super::{Learner, Memory, Policy, PpoSection, Sequences};

/// What an update measured.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct UpdateStats {
    /// `KL(rollout policy || policy)` at the last minibatch, before its step.
    pub kl: f64,
    /// Mean entropy over the first minibatch's agent-steps, before any step.
    pub entropy: f64,
    /// The same over the agent-steps with more than one available action.
    pub active_entropy: f64,
    /// `max |rho - 1|` on the first minibatch, before any step: 0 to rounding when the
    /// update recomputes the log-probabilities the rollout recorded.
    pub first_ratio_error: f64,
}

/// Minibatch buffers, kept across updates.
#[derive(Debug, Default)]
pub(super) struct Minibatch {
    obs: Vec<f32>,
    avail: Vec<u8>,
    actions: Vec<u32>,
    continuous_actions: Vec<f32>,
    old_log_probs: Vec<f32>,
    advantages: Vec<f32>,
    states: Vec<f32>,
    log_probs: Vec<f32>,
    entropy: Vec<f32>,
    d_log_probs: Vec<f32>,
    d_entropy: Vec<f32>,
    old_values: Vec<f32>,
    targets: Vec<f32>,
    values: Vec<f32>,
    d_values: Vec<f32>,
    actor_h0: Vec<f32>,
    actor_starts: Vec<bool>,
    critic_h0: Vec<f32>,
    critic_starts: Vec<bool>,
}

fn gather<T: Copy>(out: &mut Vec<T>, src: &[T], idx: &[usize], width: usize) {
    out.clear();
    for &i in idx {
        out.extend_from_slice(&src[i * width..(i + 1) * width]);
    }
}

/// `p.epochs` epochs of `p.minibatches` minibatches over `rollout` with the (combined,
/// standardised) `advantages`; `entropy_coef` weighs the entropy bonus. Recurrent networks
/// get `(memory, chunk_length)`: the rollout's states and the length of their sequences.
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
) -> anyhow::Result<UpdateStats> {
    let d = rollout.dims;
    let (n, o, sd, na, k) = (d.n_agents, d.obs_dim, d.critic_dim, d.n_actions, d.n_costs);
    // Critic `c`'s old values and targets, in its normalised units (`c = 0`: the reward's).
    let raw = |c: usize, i: usize| {
        if c == 0 {
            (rollout.values[i], rollout.returns[i])
        } else {
            (
                rollout.cost_values[i * k + c - 1],
                rollout.cost_returns[i * k + c - 1],
            )
        }
    };
    let old_norms = learner.norms.clone();
    for (c, norm) in learner.norms.iter_mut().enumerate() {
        let targets: Vec<f32> = (0..rollout.len()).map(|i| raw(c, i).1).collect();
        norm.update(&targets);
    }
    let mut stats = UpdateStats::default();
    let mut first = true;
    'epochs: for _ in 0..p.epochs {
        let batches = match recurrent {
            Some((_, chunk)) => rollout.sequence_minibatches(chunk, p.minibatches, rng)?,
            None => rollout.minibatches(p.minibatches, rng)?,
        };
        for idx in batches {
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
            gather(&mut mb.obs, &rollout.obs, &idx, n * o);
            gather(&mut mb.avail, &rollout.avail, &idx, n * na);
            let ad = d.act_dim;
            if ad == 0 {
                gather(&mut mb.actions, &rollout.actions, &idx, n);
            } else {
                gather(
                    &mut mb.continuous_actions,
                    &rollout.continuous_actions,
                    &idx,
                    n * ad,
                );
            }
            gather(&mut mb.old_log_probs, &rollout.log_probs, &idx, n);
            gather(&mut mb.states, &rollout.critic_input, &idx, sd);
            mb.advantages.clear();
            mb.advantages.extend(
                idx.iter()
                    .flat_map(|&i| std::iter::repeat_n(advantages[i], n)),
            );

            // Actor.
            mb.log_probs.clear();
            mb.entropy.clear();
            match &learner.policy {
                Policy::Categorical(actor) => {
                    actor.forward(&mb.obs, Some(&mb.avail), actor_seq, &mut learner.actor_tape)?;
                    let lp = &learner.actor_tape.log_probs;
                    for (row, &a) in lp.chunks_exact(na).zip(&mb.actions) {
                        mb.log_probs.push(row[a as usize]);
                        mb.entropy.push(categorical::entropy(row));
                    }
                }
                Policy::Gaussian(actor) => {
                    actor.forward(&mb.obs, actor_seq, &mut learner.gaussian_tape)?;
                    let h = actor.log_probs(
                        &learner.gaussian_tape,
                        &mb.continuous_actions,
                        &mut mb.log_probs,
                    );
                    mb.entropy.resize(mb.log_probs.len(), h);
                }
            }
            if first {
                first = false;
                let rows = mb.entropy.len().max(1) as f64;
                stats.entropy = mb.entropy.iter().map(|h| f64::from(*h)).sum::<f64>() / rows;
                // Continuous actors always have a choice; discrete agents with one available
                // action (the dead) have none.
                stats.active_entropy = if na == 0 {
                    stats.entropy
                } else {
                    let (mut sum, mut count) = (0.0, 0usize);
                    for (h, flags) in mb.entropy.iter().zip(mb.avail.chunks_exact(na)) {
                        if flags.iter().filter(|f| **f != 0).count() > 1 {
                            sum += f64::from(*h);
                            count += 1;
                        }
                    }
                    if count > 0 { sum / count as f64 } else { 0.0 }
                };
                stats.first_ratio_error = mb
                    .log_probs
                    .iter()
                    .zip(&mb.old_log_probs)
                    .map(|(l, o)| (f64::from(l - o).exp() - 1.0).abs())
                    .fold(0.0, f64::max);
            }
            stats.kl = approx_kl_of(&mb.log_probs, &mb.old_log_probs)?;
            // Past the KL target the actor takes no more steps; this minibatch still trains
            // the critics, then the update ends.
            let stop = p.target_kl.is_some_and(|t| stats.kl > t);
            if !stop {
                actor_step(learner, mb, p, entropy_coef, env_steps)?;
            }

            // Critics.
            let critics = learner
                .critics
                .iter_mut()
                .zip(&mut learner.critic_opts)
                .zip(&mut learner.critic_grads)
                .zip(old_norms.iter().zip(&learner.norms));
            for (c, (((critic, opt), grads), (old_norm, norm))) in critics.enumerate() {
                mb.old_values.clear();
                mb.targets.clear();
                for &i in &idx {
                    let (v, t) = raw(c, i);
                    mb.old_values.push(old_norm.normalise(v));
                    mb.targets.push(norm.normalise(t));
                }
                let seq = match recurrent {
                    Some((memory, chunk)) => {
                        let h = memory.hidden;
                        gather(
                            &mut mb.critic_h0,
                            &memory.critic_h0[c],
                            &idx[..m / chunk],
                            h,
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
                check_finite(loss, "critic", env_steps)?;
                critic
                    .net()
                    .backward(&mut learner.critic_tape, &mb.d_values, grads)?;
                let net = critic.net_mut();
                let parts = net.grad_parts(grads);
                opt.step_parts(&mut net.params_mut(), &parts, p.critic_lr)?;
            }
            if stop {
                break 'epochs;
            }
        }
    }
    Ok(stats)
}

/// One actor step on the minibatch `mb` holds (its log-probabilities and entropies already
/// computed by the policy's forward): `loss = surrogate - coef * mean(H)`.
fn actor_step(
    learner: &mut Learner,
    mb: &mut Minibatch,
    p: &PpoSection,
    entropy_coef: f64,
    env_steps: u64,
) -> anyhow::Result<()> {
    let rows = mb.log_probs.len();
    mb.d_log_probs.resize(rows, 0.0);
    let surrogate = clipped_surrogate_grad(
        &mb.log_probs,
        &mb.old_log_probs,
        &mb.advantages,
        p.clip,
        None,
        &mut mb.d_log_probs,
    )?;
    let mean_h = mb.entropy.iter().map(|h| f64::from(*h)).sum::<f64>() / rows.max(1) as f64;
    check_finite(surrogate - entropy_coef * mean_h, "actor", env_steps)?;
    mb.d_entropy.clear();
    mb.d_entropy
        .resize(rows, (-entropy_coef / rows.max(1) as f64) as f32);
    let Learner {
        policy,
        actor_opt,
        actor_tape,
        gaussian_tape,
        actor_grads,
        log_std_grads,
        ..
    } = learner;
    match policy {
        Policy::Categorical(actor) => {
            actor.backward(
                actor_tape,
                &mb.actions,
                &mb.d_log_probs,
                &mb.d_entropy,
                actor_grads,
            )?;
            let net = actor.net_mut();
            let parts = net.grad_parts(actor_grads);
            actor_opt.step_parts(&mut net.params_mut(), &parts, p.actor_lr)?;
        }
        Policy::Gaussian(actor) => {
            actor.backward(
                gaussian_tape,
                &mb.continuous_actions,
                &mb.d_log_probs,
                &mb.d_entropy,
                actor_grads,
                log_std_grads,
            )?;
            let mut parts = actor.net().grad_parts(actor_grads);
            parts.push(log_std_grads);
            actor_opt.step_parts(&mut actor.params_mut(), &parts, p.actor_lr)?;
        }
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
