//! Recording episodes from any [`MultiAgentEnv`] and behaviour policy, on a [`VecEnv`].

use madt_envs::{Actions, MultiAgentEnv, StepBuffers, VecEnv};

use crate::{DataError, Episode, EpisodeActions, EpisodeDims, Result};

/// Where a behaviour policy writes one environment's joint action.
#[derive(Debug)]
pub enum ActionsMut<'a> {
    /// `[N]` action indices.
    Discrete(&'a mut [u32]),
    /// `[sum(action_dims)]` values.
    Continuous(&'a mut [f32]),
}

impl<'a> ActionsMut<'a> {
    /// The `n` equal parts of a batch's joint actions, env by env.
    pub fn per_env(self, n: usize) -> Vec<ActionsMut<'a>> {
        let width = |len: usize| (len / n.max(1)).max(1);
        match self {
            ActionsMut::Discrete(all) => {
                let w = width(all.len());
                all.chunks_exact_mut(w)
                    .take(n)
                    .map(ActionsMut::Discrete)
                    .collect()
            }
            ActionsMut::Continuous(all) => {
                let w = width(all.len());
                all.chunks_exact_mut(w)
                    .take(n)
                    .map(ActionsMut::Continuous)
                    .collect()
            }
        }
    }

    /// The action indices, or a [`DataError::Policy`] naming `policy`, which acts only in
    /// discrete action spaces.
    pub fn discrete(self, policy: &str) -> Result<&'a mut [u32]> {
        match self {
            ActionsMut::Discrete(out) => Ok(out),
            ActionsMut::Continuous(_) => Err(DataError::Policy(format!(
                "{policy} chooses discrete actions; this environment's are continuous"
            ))),
        }
    }
}

/// A policy that produces the data: it chooses the joint action of environment `env_index`
/// from what that environment shows.
pub trait BehaviourPolicy<E: MultiAgentEnv> {
    /// Called when environment `env_index` starts an episode (scripted policies reset their
    /// targets, mixtures draw their component).
    fn begin_episode(&mut self, env_index: usize, env: &E);

    /// Writes the joint action for the observation in `buffers` (which also hold the
    /// outcome of the previous step: reward and violations). A policy that cannot act
    /// returns [`DataError::Policy`].
    fn act(
        &mut self,
        env_index: usize,
        env: &E,
        buffers: &StepBuffers,
        out: ActionsMut<'_>,
    ) -> Result<()>;

    /// Writes the joint actions of every environment of `envs` at once into `out` (env `i`'s
    /// in the `i`-th of `envs.len()` equal parts), each env's buffers holding what
    /// [`act`](Self::act)'s do. A policy that serves all environments with one batched
    /// inference overrides this; the default calls `act` for each env in turn.
    fn act_all(&mut self, envs: &VecEnv<E>, out: ActionsMut<'_>) -> Result<()> {
        for (i, out) in out.per_env(envs.len()).into_iter().enumerate() {
            self.act(i, envs.env(i), envs.buffers(i), out)?;
        }
        Ok(())
    }
}

struct Recording {
    obs: Vec<f32>,
    state: Vec<f32>,
    actions_u32: Vec<u32>,
    actions_f32: Vec<f32>,
    avail: Vec<u8>,
    reward: Vec<f32>,
    violations: Vec<f32>,
}

/// Records `episodes` episodes, calling `sink` with each one as it ends.
///
/// Environment `i` of `n` records its own share (episodes `i, i + n, ...`), so the data does
/// not favour short episodes; results are deterministic for a given `VecEnv` seed.
pub fn record<E, P, F>(
    envs: &mut VecEnv<E>,
    policy: &mut P,
    episodes: usize,
    mut sink: F,
) -> Result<()>
where
    E: MultiAgentEnv,
    P: BehaviourPolicy<E>,
    F: FnMut(Episode) -> Result<()>,
{
    let spec = envs.spec().clone();
    let n_envs = envs.len();
    let dims = EpisodeDims::of(&spec);
    let per_env = spec.joint_action_len();
    let mut quota: Vec<usize> = (0..n_envs)
        .map(|i| (episodes + n_envs - 1 - i) / n_envs)
        .collect();
    let mut recordings: Vec<Recording> = (0..n_envs)
        .map(|_| Recording {
            obs: Vec::new(),
            state: Vec::new(),
            actions_u32: Vec::new(),
            actions_f32: Vec::new(),
            avail: Vec::new(),
            reward: Vec::new(),
            violations: Vec::new(),
        })
        .collect();
    let mut discrete = vec![0u32; n_envs * per_env];
    let mut continuous = vec![0.0f32; n_envs * per_env];
    envs.reset()?;
    for i in 0..n_envs {
        policy.begin_episode(i, envs.env(i));
    }
    let mut recorded = 0;
    let mut steps = 0usize;
    while recorded < episodes {
        for (i, rec) in recordings.iter_mut().enumerate() {
            let b = envs.buffers(i);
            rec.obs.extend_from_slice(&b.obs);
            rec.state.extend_from_slice(&b.state);
            rec.avail.extend_from_slice(&b.avail);
        }
        if dims.discrete {
            policy.act_all(envs, ActionsMut::Discrete(&mut discrete))?;
        } else {
            policy.act_all(envs, ActionsMut::Continuous(&mut continuous))?;
        }
        if dims.discrete {
            envs.step(Actions::Discrete(&discrete))?;
        } else {
            envs.step(Actions::Continuous(&continuous))?;
        }
        steps += 1;
        if steps > (episodes / n_envs + 2) * spec.episode_limit.saturating_mul(2) + 10 {
            return Err(DataError::Structure(
                "the environments never end their episodes".into(),
            ));
        }
        for (i, rec) in recordings.iter_mut().enumerate() {
            let b = envs.buffers(i);
            rec.actions_u32
                .extend_from_slice(&discrete[i * per_env..(i + 1) * per_env]);
            rec.actions_f32
                .extend_from_slice(&continuous[i * per_env..(i + 1) * per_env]);
            rec.reward.push(b.reward);
            rec.violations.extend_from_slice(&b.violations);
            if !b.done() {
                continue;
            }
            let t = rec.reward.len();
            let mut flags = vec![0u8; t];
            let terminated = {
                flags[t - 1] = u8::from(b.terminated);
                std::mem::replace(&mut flags, vec![0u8; t])
            };
            flags[t - 1] = u8::from(b.truncated);
            let episode = Episode {
                dims,
                obs: std::mem::take(&mut rec.obs),
                state: std::mem::take(&mut rec.state),
                actions: if dims.discrete {
                    rec.actions_f32.clear();
                    EpisodeActions::Discrete(std::mem::take(&mut rec.actions_u32))
                } else {
                    rec.actions_u32.clear();
                    EpisodeActions::Continuous(std::mem::take(&mut rec.actions_f32))
                },
                avail: std::mem::take(&mut rec.avail),
                reward: std::mem::take(&mut rec.reward),
                violations: std::mem::take(&mut rec.violations),
                terminated,
                truncated: flags,
                won: b.info.battle_won,
            };
            if quota[i] > 0 {
                quota[i] -= 1;
                recorded += 1;
                sink(episode)?;
            }
            policy.begin_episode(i, envs.env(i));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_batch_of_joint_actions_splits_env_by_env() {
        let mut all = [0u32; 6];
        for (i, part) in ActionsMut::Discrete(&mut all)
            .per_env(3)
            .into_iter()
            .enumerate()
        {
            part.discrete("test").unwrap().fill(i as u32);
        }
        assert_eq!(all, [0, 0, 1, 1, 2, 2]);
        let mut values = [0f32; 4];
        let parts = ActionsMut::Continuous(&mut values).per_env(2);
        assert_eq!(parts.len(), 2);
        assert!(
            parts
                .into_iter()
                .all(|p| matches!(p, ActionsMut::Continuous(v) if v.len() == 2))
        );
    }

    #[test]
    fn a_discrete_policy_refuses_continuous_actions_by_name() {
        let mut ints = [0u32; 2];
        assert_eq!(
            ActionsMut::Discrete(&mut ints).discrete("p").unwrap().len(),
            2
        );
        let mut floats = [0f32; 2];
        let err = ActionsMut::Continuous(&mut floats)
            .discrete("the heuristic")
            .unwrap_err();
        assert!(
            matches!(&err, DataError::Policy(m) if m.contains("the heuristic")),
            "{err}"
        );
    }
}
