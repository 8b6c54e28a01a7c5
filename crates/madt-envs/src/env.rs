//! The [`MultiAgentEnv`] trait: PettingZoo's parallel API with Gymnasium's terminated/truncated split.

use rand::Rng;

use crate::{ActionSpace, EnvError, EnvSpec, Result, StepBuffers};

/// A joint action of all agents, flat.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Actions<'a> {
    /// One action index per agent, `[n_agents]`.
    Discrete(&'a [u32]),
    /// Each agent's action vector concatenated, `[sum(action_dims)]`.
    Continuous(&'a [f32]),
}

impl Actions<'_> {
    /// Number of flat values.
    pub fn len(&self) -> usize {
        match self {
            Actions::Discrete(a) => a.len(),
            Actions::Continuous(a) => a.len(),
        }
    }

    /// Whether there are no values.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// A cooperative multi-agent environment with safety signals.
///
/// Every call writes into caller-owned [`StepBuffers`] built from [`spec`](Self::spec):
/// the hot path allocates nothing. `reset` must be called before the first `step` and after
/// every step that ends an episode; otherwise `step` returns [`EnvError::NeedsReset`].
pub trait MultiAgentEnv: Send {
    /// Shapes and names of this environment.
    fn spec(&self) -> &EnvSpec;

    /// Starts an episode whose randomness is fully determined by `seed`. Writes the first
    /// observations, state and masks; zeroes reward and violations.
    fn reset(&mut self, seed: u64, out: &mut StepBuffers) -> Result<()>;

    /// Applies one joint action. Writes reward and violations of this step, the next
    /// observations, state and masks, the end flags and info.
    fn step(&mut self, actions: Actions<'_>, out: &mut StepBuffers) -> Result<()>;
}

/// Checks a discrete joint action against the spec and the current masks `avail`
/// (`[n_agents, n_actions]`): one action per agent, each in range and available.
pub fn check_discrete_actions(spec: &EnvSpec, actions: Actions<'_>, avail: &[u8]) -> Result<()> {
    let Some(n_actions) = spec.n_actions() else {
        return Err(EnvError::WrongActionKind {
            expected: "continuous",
        });
    };
    let Actions::Discrete(actions) = actions else {
        return Err(EnvError::WrongActionKind {
            expected: "discrete",
        });
    };
    if actions.len() != spec.n_agents() {
        return Err(EnvError::WrongActionCount {
            expected: spec.n_agents(),
            got: actions.len(),
        });
    }
    for (agent, &a) in actions.iter().enumerate() {
        let reason = if a as usize >= n_actions {
            format!("only {n_actions} actions exist")
        } else if avail[agent * n_actions + a as usize] == 0 {
            "it is masked out at this step".to_owned()
        } else {
            continue;
        };
        return Err(EnvError::InvalidAction {
            agent,
            action: a.to_string(),
            reason,
        });
    }
    Ok(())
}

/// Checks a continuous joint action: `sum(action_dims)` finite values. Values outside the box
/// are allowed; environments clip them, as MuJoCo clips controls to their range.
pub fn check_continuous_actions(spec: &EnvSpec, actions: Actions<'_>) -> Result<()> {
    if spec.is_discrete() {
        return Err(EnvError::WrongActionKind {
            expected: "discrete",
        });
    }
    let Actions::Continuous(values) = actions else {
        return Err(EnvError::WrongActionKind {
            expected: "continuous",
        });
    };
    if values.len() != spec.joint_action_len() {
        return Err(EnvError::WrongActionCount {
            expected: spec.joint_action_len(),
            got: values.len(),
        });
    }
    let mut start = 0;
    for (agent, dim) in spec
        .action_spaces
        .iter()
        .map(ActionSpace::flat_len)
        .enumerate()
    {
        if let Some(v) = values[start..start + dim].iter().find(|v| !v.is_finite()) {
            return Err(EnvError::InvalidAction {
                agent,
                action: v.to_string(),
                reason: "continuous actions must be finite".to_owned(),
            });
        }
        start += dim;
    }
    Ok(())
}

/// A uniformly random available action per agent. `avail` is `[n_agents, n_actions]`
/// (any discrete environment); every row must have an available action.
pub fn random_valid_actions<R: Rng + ?Sized>(
    avail: &[u8],
    n_actions: usize,
    rng: &mut R,
    out: &mut [u32],
) {
    for (row, action) in avail.chunks_exact(n_actions).zip(out.iter_mut()) {
        let count = row.iter().filter(|&&x| x != 0).count();
        let mut pick = rng.random_range(0..count.max(1));
        *action = 0;
        for (k, &x) in row.iter().enumerate() {
            if x != 0 {
                if pick == 0 {
                    *action = k as u32;
                    break;
                }
                pick -= 1;
            }
        }
    }
}

/// A uniformly random joint action in each agent's box (any continuous environment); `out`
/// is `[sum(action_dims)]`. Discrete agents' slots are left alone.
pub fn random_box_actions(spec: &EnvSpec, rng: &mut crate::seed::SplitMix64, out: &mut [f32]) {
    let mut at = 0;
    for space in &spec.action_spaces {
        if let ActionSpace::Continuous { dim, low, high } = *space {
            for v in &mut out[at..at + dim] {
                *v = rng.uniform(low, high);
            }
        }
        at += space.flat_len();
    }
}

impl<E: MultiAgentEnv + ?Sized> MultiAgentEnv for Box<E> {
    fn spec(&self) -> &EnvSpec {
        (**self).spec()
    }

    fn reset(&mut self, seed: u64, out: &mut StepBuffers) -> Result<()> {
        (**self).reset(seed, out)
    }

    fn step(&mut self, actions: Actions<'_>, out: &mut StepBuffers) -> Result<()> {
        (**self).step(actions, out)
    }
}
