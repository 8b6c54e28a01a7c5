//! One rollout: `rollout_steps` steps of every environment, the actor's sampled actions and
//! log-probabilities, and the reward and cost values of each state and of the state after it
//! (the final state where an episode was truncated, for the bootstrap). Recurrent networks
//! carry their states from step to step and from one rollout to the next ([`Memory`]), which
//! records each step's for the update.

use madt_envs::{Actions, EnvSpec, MultiAgentEnv, VecEnv};
use madt_ppo::{ActionMode, Collective, ObsNorm, Rollout, RolloutDims};

use super::shares::Sharing;
use super::{Learner, Sequences};
use crate::evaluate::EpisodeTally;

/// The constrained safety kinds, in the env's order, with their episode-cost budgets.
pub(super) type Constrained = [(usize, f32)];

/// Whether an episode kept every constrained kind within its budget.
pub(super) fn within(info: &madt_envs::StepInfo, budget: &Constrained) -> bool {
    budget
        .iter()
        .all(|(k, v)| info.episode_cost[*k] <= f64::from(*v))
}

/// The networks' input statistics (`ppo.normalise_observations`): one feature per value of
/// the agents' joint observation, so that each agent's features are normalised on their own,
/// and one per value of the critics' state.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub(super) struct InputNorm {
    obs: ObsNorm,
    state: ObsNorm,
}

impl InputNorm {
    /// Statistics for `spec`'s observations and state, clipped at CleanRL's 10.
    pub(super) fn new(spec: &EnvSpec) -> anyhow::Result<Self> {
        Ok(Self {
            obs: ObsNorm::new(spec.n_agents() * spec.obs_dim(), 10.0)?,
            state: ObsNorm::new(spec.state_dim, 10.0)?,
        })
    }

    /// Whether it normalises `spec`'s observations and state.
    pub(super) fn fits(&self, spec: &EnvSpec) -> bool {
        self.obs.dim() == spec.n_agents() * spec.obs_dim() && self.state.dim() == spec.state_dim
    }

    /// One step's observations `[E, N * obs_dim]` and states `[E, state_dim]` folded into the
    /// statistics (every process's, when the batch is split across processes), then
    /// normalised in place.
    fn train(
        &mut self,
        obs: &mut [f32],
        state: &mut [f32],
        across: &dyn Collective,
    ) -> anyhow::Result<()> {
        if across.size() == 1 {
            self.obs.update_and_normalise(obs)?;
            self.state.update_and_normalise(state)?;
            return Ok(());
        }
        for (norm, local) in [(&mut self.obs, obs), (&mut self.state, state)] {
            norm.update_across(local, across)?;
            norm.normalise(local)?;
        }
        Ok(())
    }

    /// Observations `[E, N * obs_dim]` normalised in place, the statistics as they are.
    pub(super) fn observations(&self, obs: &mut [f32]) -> anyhow::Result<()> {
        Ok(self.obs.normalise(obs)?)
    }

    /// States `[E, state_dim]` normalised in place, the statistics as they are.
    fn states(&self, state: &mut [f32]) -> anyhow::Result<()> {
        Ok(self.state.normalise(state)?)
    }
}

/// The recurrent networks' states: where the envs' episodes are now, and where they were at
/// each step of the last rollout (each update sequence starts from the state recorded at its
/// first step, as MAPPO's recurrent generator does).
#[derive(Debug, Clone)]
pub(super) struct Memory {
    /// The actor's state per agent `[E * N, H]`, before the next step.
    actor: Vec<f32>,
    /// Each critic's state per env `[E, H]`, before the next step.
    critics: Vec<Vec<f32>>,
    /// Scratch for the critics' states after a step.
    after: Vec<Vec<f32>>,
    /// `[E]`: the next step starts an episode (the state is zeroed before it).
    starts: Vec<bool>,
    /// `starts` once per agent, `[E * N]`.
    agent_starts: Vec<bool>,
    /// The actor's state before each step of the rollout, `[T, E, N, H]`.
    pub actor_h0: Vec<f32>,
    /// Each critic's state before each step, `[T, E, H]`.
    pub critic_h0: Vec<Vec<f32>>,
    /// `[T, E]`: the step started an episode.
    pub step_starts: Vec<bool>,
    /// The state width.
    pub hidden: usize,
}

/// What of a [`Memory`] goes on into the next rollout: the running episodes' states.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub(super) struct MemoryState {
    actor: Vec<f32>,
    critics: Vec<Vec<f32>>,
    starts: Vec<bool>,
}

impl MemoryState {
    /// Environments `envs` of the state of `total`.
    pub(super) fn slice(&self, envs: std::ops::Range<usize>, total: usize) -> anyhow::Result<Self> {
        let part = |v: &[f32]| -> anyhow::Result<Vec<f32>> {
            anyhow::ensure!(
                total > 0 && v.len().is_multiple_of(total) && envs.end <= total,
                "recurrent states of {} values for {total} environments (taking {envs:?})",
                v.len()
            );
            let w = v.len() / total;
            Ok(v[envs.start * w..envs.end * w].to_vec())
        };
        anyhow::ensure!(
            self.starts.len() == total,
            "recurrent states for {} environments, not {total}",
            self.starts.len()
        );
        Ok(Self {
            actor: part(&self.actor)?,
            critics: self
                .critics
                .iter()
                .map(|c| part(c))
                .collect::<anyhow::Result<_>>()?,
            starts: self.starts[envs].to_vec(),
        })
    }

    /// Consecutive shares' states as the whole batch's.
    pub(super) fn joined(parts: &[Self]) -> anyhow::Result<Self> {
        let critics = parts.first().map_or(0, |p| p.critics.len());
        anyhow::ensure!(
            parts.iter().all(|p| p.critics.len() == critics),
            "shares of recurrent states with different numbers of critics"
        );
        Ok(Self {
            actor: parts.iter().flat_map(|p| p.actor.clone()).collect(),
            critics: (0..critics)
                .map(|c| parts.iter().flat_map(|p| p.critics[c].clone()).collect())
                .collect(),
            starts: parts.iter().flat_map(|p| p.starts.clone()).collect(),
        })
    }
}

impl Memory {
    /// The running episodes' states, for a checkpoint.
    pub(super) fn state(&self) -> MemoryState {
        MemoryState {
            actor: self.actor.clone(),
            critics: self.critics.clone(),
            starts: self.starts.clone(),
        }
    }

    /// Goes on from `state` (of the same networks and envs).
    pub(super) fn restore(&mut self, state: &MemoryState) -> anyhow::Result<()> {
        let sizes = |m: &MemoryState| {
            (
                m.actor.len(),
                m.critics.iter().map(Vec::len).collect::<Vec<_>>(),
                m.starts.len(),
            )
        };
        let (want, got) = (sizes(&self.state()), sizes(state));
        anyhow::ensure!(
            want == got,
            "the recurrent states saved are {got:?} (actor, critics, envs), the networks need \
             {want:?}"
        );
        self.actor.clone_from(&state.actor);
        self.critics.clone_from(&state.critics);
        self.starts.clone_from(&state.starts);
        Ok(())
    }

    /// Zero states, every env at an episode's start, for `learner`'s recurrent networks.
    pub(super) fn new(learner: &Learner, d: &RolloutDims) -> Self {
        let h = learner.actors.state_dim();
        let (t, e, n) = (d.steps, d.envs, d.n_agents);
        let critics = learner.critics.len();
        Memory {
            actor: vec![0.0; e * n * h],
            critics: vec![vec![0.0; e * h]; critics],
            after: vec![Vec::new(); critics],
            starts: vec![true; e],
            agent_starts: vec![true; e * n],
            actor_h0: vec![0.0; t * e * n * h],
            critic_h0: vec![vec![0.0; t * e * h]; critics],
            step_starts: vec![true; t * e],
            hidden: h,
        }
    }
}

/// Fills `rollout` from `vec` (already reset, left where the rollout ends) and returns the
/// episodes that ended in it (in every process's share of the batch); with recurrent
/// networks, `memory` carries their states.
pub(super) fn collect<E: MultiAgentEnv>(
    vec: &mut VecEnv<E>,
    learner: &mut Learner,
    rollout: &mut Rollout,
    mut memory: Option<&mut Memory>,
    constrained: &Constrained,
    rng: &mut dyn rand::RngCore,
    sharing: &Sharing<'_>,
) -> anyhow::Result<EpisodeTally> {
    let group = sharing.group;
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
    let (mut discard, going_on) = (vec![Vec::new(); learner.critics.len()], vec![false; e]);
    for t in 0..d.steps {
        let base = t * e;
        for i in 0..e {
            let b = vec.buffers(i);
            rollout.obs[(base + i) * n * o..(base + i + 1) * n * o].copy_from_slice(&b.obs);
            rollout.critic_input[(base + i) * sd..(base + i + 1) * sd].copy_from_slice(&b.state);
            rollout.avail[(base + i) * n * na..(base + i + 1) * n * na].copy_from_slice(&b.avail);
        }
        if let Some(norm) = learner.input_norm.as_mut() {
            norm.train(
                &mut rollout.obs[base * n * o..(base + e) * n * o],
                &mut rollout.critic_input[base * sd..(base + e) * sd],
                group,
            )?;
        }
        let agents = base * n..(base + e) * n;
        let ad = d.act_dim;
        if let Some(m) = memory.as_deref_mut() {
            let h = m.hidden;
            m.actor_h0[base * n * h..(base + e) * n * h].copy_from_slice(&m.actor);
            m.step_starts[base..base + e].copy_from_slice(&m.starts);
            for (stored, now) in m.critic_h0.iter_mut().zip(&m.critics) {
                stored[base * h..(base + e) * h].copy_from_slice(now);
            }
            for (i, s) in m.starts.iter().enumerate() {
                m.agent_starts[i * n..(i + 1) * n].fill(*s);
            }
        }
        let seq = memory.as_deref().map(|m| Sequences {
            h0: &m.actor,
            starts: &m.agent_starts,
        });
        let Learner {
            actors,
            actor_tapes,
            agent_rows,
            ..
        } = &mut *learner;
        let rows_per_env = if actors.is_shared() { n } else { 1 };
        let mut draws;
        let rng: &mut dyn rand::RngCore = if sharing.is_whole() {
            &mut *rng
        } else {
            draws = sharing.draws(&mut *rng, rows_per_env, if ad == 0 { 1 } else { 2 * ad });
            &mut draws
        };
        actors.act(
            &rollout.obs[agents.start * o..agents.end * o],
            &rollout.avail[agents.start * na..agents.end * na],
            seq,
            ActionMode::Sample,
            rng,
            actor_tapes,
            agent_rows,
            &mut rollout.actions[agents.clone()],
            &mut rollout.continuous_actions[agents.start * ad..agents.end * ad],
            &mut rollout.log_probs[agents.clone()],
        )?;
        if ad > 0 {
            clipped.resize(e * n * ad, 0.0);
            actors.clip(
                &rollout.continuous_actions[agents.start * ad..agents.end * ad],
                &mut clipped,
            );
        }
        if let Some(m) = memory.as_deref_mut() {
            m.actor
                .copy_from_slice(learner.actors.last_state(&learner.actor_tapes));
        }
        let states = &rollout.critic_input[base * sd..(base + e) * sd];
        match memory.as_deref_mut() {
            Some(m) => {
                learner.values(
                    states,
                    Some((&m.critics, &m.starts, &mut m.after)),
                    &mut values,
                )?;
                std::mem::swap(&mut m.critics, &mut m.after);
            }
            None => learner.values(states, None, &mut values)?,
        }
        if ad == 0 {
            vec.step(Actions::Discrete(&rollout.actions[agents]))?;
        } else {
            vec.step(Actions::Continuous(&clipped))?;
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
            if let Some(m) = memory.as_deref_mut() {
                m.starts[i] = ended;
            }
        }
        if let Some(norm) = learner.input_norm.as_ref() {
            norm.states(&mut next_state)?;
        }
        if let Some(scale) = learner.reward_scale.as_mut() {
            let (rewards, terminated) = (&mut rollout.rewards, &rollout.terminated);
            scale.apply_across(
                &mut rewards[base..base + e],
                &terminated[base..base + e],
                group,
            );
        }
        // The next state's values go on from the states after this step: the same episode,
        // to its final state when this step truncated it.
        let recurrent = memory.as_deref().map(|m| {
            (
                m.critics.as_slice(),
                going_on.as_slice(),
                discard.as_mut_slice(),
            )
        });
        learner.values(&next_state, recurrent, &mut next)?;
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
    finished.sum_across(group, vec.spec().safety_kinds.len());
    Ok(finished)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Shares of the recurrent states join into the whole batch's and slice back; sizes that
    /// do not fit are refused.
    #[test]
    fn recurrent_states_slice_and_join() {
        // Three environments, two values of the actor's state and one of each critic's each.
        let whole = MemoryState {
            actor: (0..6).map(|v| v as f32).collect(),
            critics: vec![vec![10.0, 11.0, 12.0], vec![20.0, 21.0, 22.0]],
            starts: vec![true, false, true],
        };
        let parts = [whole.slice(0..1, 3).unwrap(), whole.slice(1..3, 3).unwrap()];
        assert_eq!(parts[1].actor, [2.0, 3.0, 4.0, 5.0]);
        assert_eq!(parts[1].critics[1], [21.0, 22.0]);
        assert_eq!(MemoryState::joined(&parts).unwrap(), whole);
        assert!(whole.slice(2..4, 3).is_err());
        assert!(whole.slice(0..1, 4).is_err());
        let mut fewer = parts[1].clone();
        fewer.critics.pop();
        assert!(MemoryState::joined(&[parts[0].clone(), fewer]).is_err());
    }

    /// A resumed run's input statistics must be of its environment's sizes: those of another
    /// map (other observation and state widths) do not fit.
    #[test]
    fn input_statistics_fit_only_their_environments_sizes() {
        let spec = |id| madt_envs::make_env(id).unwrap().spec().clone();
        let (three, eight) = (spec("smac:3m"), spec("smac:8m"));
        let norm = InputNorm::new(&three).unwrap();
        assert!(norm.fits(&three));
        assert!(!norm.fits(&eight));
        let text = serde_json::to_string(&norm).unwrap();
        assert_eq!(serde_json::from_str::<InputNorm>(&text).unwrap(), norm);
    }
}
