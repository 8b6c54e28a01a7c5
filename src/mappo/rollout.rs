//! One rollout: `rollout_steps` steps of every environment, the actor's sampled actions and
//! log-probabilities, and the reward and cost values of each state and of the state after it
//! (the final state where an episode was truncated, for the bootstrap).

use madt_envs::{Actions, MultiAgentEnv, VecEnv};
use madt_ppo::{ActionMode, Rollout};

use super::{Learner, Policy};
use crate::evaluate::EpisodeTally;

/// The constrained safety kinds, in the env's order, with their episode-cost budgets.
pub(super) type Constrained = [(usize, f32)];

/// Whether an episode kept every constrained kind within its budget.
pub(super) fn within(info: &madt_envs::StepInfo, budget: &Constrained) -> bool {
    budget
        .iter()
        .all(|(k, v)| info.episode_cost[*k] <= f64::from(*v))
}

/// Fills `rollout` from `vec` (already reset, left where the rollout ends) and returns the
/// episodes that ended in it.
pub(super) fn collect<E: MultiAgentEnv>(
    vec: &mut VecEnv<E>,
    learner: &mut Learner,
    rollout: &mut Rollout,
    constrained: &Constrained,
    rng: &mut dyn rand::RngCore,
) -> anyhow::Result<EpisodeTally> {
    let d = rollout.dims;
    let (e, n, o, sd, na, k) = (
        d.envs,
        d.n_agents,
        d.obs_dim,
        d.critic_dim,
        d.n_actions,
        d.n_costs,
    );
    let mut finished = EpisodeTally::default();
    let mut next_state = vec![0f32; e * sd];
    let (mut values, mut next, mut clipped) = (Vec::new(), Vec::new(), Vec::new());
    for t in 0..d.steps {
        let base = t * e;
        for i in 0..e {
            let b = vec.buffers(i);
            rollout.obs[(base + i) * n * o..(base + i + 1) * n * o].copy_from_slice(&b.obs);
            rollout.critic_input[(base + i) * sd..(base + i + 1) * sd].copy_from_slice(&b.state);
            rollout.avail[(base + i) * n * na..(base + i + 1) * n * na].copy_from_slice(&b.avail);
        }
        let agents = base * n..(base + e) * n;
        let ad = d.act_dim;
        let Learner {
            policy,
            actor_tape,
            gaussian_tape,
            ..
        } = &mut *learner;
        match policy {
            Policy::Categorical(actor) => {
                actor.forward(
                    &rollout.obs[agents.start * o..agents.end * o],
                    Some(&rollout.avail[agents.start * na..agents.end * na]),
                    actor_tape,
                )?;
                actor.choose(
                    actor_tape,
                    ActionMode::Sample,
                    rng,
                    &mut rollout.actions[agents.clone()],
                    &mut rollout.log_probs[agents.clone()],
                )?;
            }
            Policy::Gaussian(actor) => {
                actor.forward(
                    &rollout.obs[agents.start * o..agents.end * o],
                    gaussian_tape,
                )?;
                actor.choose(
                    gaussian_tape,
                    ActionMode::Sample,
                    rng,
                    &mut rollout.continuous_actions[agents.start * ad..agents.end * ad],
                    &mut rollout.log_probs[agents.clone()],
                )?;
                clipped.resize(e * n * ad, 0.0);
                actor.clip(
                    &rollout.continuous_actions[agents.start * ad..agents.end * ad],
                    &mut clipped,
                );
            }
        }
        learner.values(
            &rollout.critic_input[base * sd..(base + e) * sd],
            &mut values,
        )?;
        match learner.policy {
            Policy::Categorical(_) => vec.step(Actions::Discrete(&rollout.actions[agents]))?,
            Policy::Gaussian(_) => vec.step(Actions::Continuous(&clipped))?,
        }
        // The state after each step: the final state when the episode ended (bootstrap on
        // truncation), else the next one.
        for i in 0..e {
            let (b, ended) = match vec.terminal(i) {
                Some(term) => (term, true),
                None => (vec.buffers(i), false),
            };
            next_state[i * sd..(i + 1) * sd].copy_from_slice(&b.state);
            rollout.rewards[base + i] = b.reward;
            rollout.terminated[base + i] = b.terminated;
            rollout.truncated[base + i] = b.truncated;
            for (j, (kind, _)) in constrained.iter().enumerate() {
                rollout.costs[(base + i) * k + j] = b.violations[*kind];
            }
            if ended {
                finished.add(&b.info, within(&b.info, constrained));
            }
        }
        learner.values(&next_state, &mut next)?;
        // `values[c * e + i]`: critic `c` (0 the reward's, then one per cost) on env `i`.
        for i in 0..e {
            rollout.values[base + i] = values[i];
            rollout.next_values[base + i] = next[i];
            for j in 0..k {
                rollout.cost_values[(base + i) * k + j] = values[(j + 1) * e + i];
                rollout.next_cost_values[(base + i) * k + j] = next[(j + 1) * e + i];
            }
        }
    }
    Ok(finished)
}
