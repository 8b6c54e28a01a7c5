//! [`EnvSpec`] and [`ActionSpace`]: what an environment promises about its shapes.

use serde::{Deserialize, Serialize};

use crate::{EnvError, Result};

/// The action space of one agent.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum ActionSpace {
    /// `n` actions `0..n`, each available or not under a per-step mask.
    Discrete {
        /// Number of actions.
        n: usize,
    },
    /// A box `[low, high]^dim`.
    Continuous {
        /// Number of action dimensions.
        dim: usize,
        /// Lower bound of every dimension.
        low: f32,
        /// Upper bound of every dimension.
        high: f32,
    },
}

impl ActionSpace {
    /// Values one action of this space takes in a flat action slice: 1 for discrete, `dim` for continuous.
    pub fn flat_len(&self) -> usize {
        match self {
            ActionSpace::Discrete { .. } => 1,
            ActionSpace::Continuous { dim, .. } => *dim,
        }
    }

    /// Whether the space is discrete.
    pub fn is_discrete(&self) -> bool {
        matches!(self, ActionSpace::Discrete { .. })
    }
}

/// Shapes and names of a multi-agent environment.
///
/// Observations of agents with smaller observations than [`obs_dim`](Self::obs_dim) are
/// zero-padded to it in step buffers; [`obs_dims`](Self::obs_dims) keeps each agent's own size.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvSpec {
    /// Environment id, e.g. `smac:2s3z`.
    pub id: String,
    /// Observation size of each agent.
    pub obs_dims: Vec<usize>,
    /// Size of the global state.
    pub state_dim: usize,
    /// Action space of each agent.
    pub action_spaces: Vec<ActionSpace>,
    /// Names of the safety kinds, in the order of the per-step violation vector.
    pub safety_kinds: Vec<String>,
    /// Steps after which an episode is truncated.
    pub episode_limit: usize,
}

impl EnvSpec {
    /// Checks that the spec is self-consistent: agents exist, all sizes are positive, every
    /// discrete agent has the same `n` (masks are `[n_agents, n_actions]`), safety names unique.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(EnvError::InvalidSpec(m));
        if self.obs_dims.is_empty() {
            return bad("no agents".into());
        }
        if self.obs_dims.len() != self.action_spaces.len() {
            return bad(format!(
                "{} observation sizes but {} action spaces",
                self.obs_dims.len(),
                self.action_spaces.len()
            ));
        }
        if self.obs_dims.contains(&0) || self.state_dim == 0 || self.episode_limit == 0 {
            return bad("observation, state sizes and the episode limit must be > 0".into());
        }
        let discrete = self.action_spaces[0].is_discrete();
        for (agent, space) in self.action_spaces.iter().enumerate() {
            match space {
                ActionSpace::Discrete { n } if *n == 0 => {
                    return bad(format!("agent {agent} has 0 actions"));
                }
                ActionSpace::Continuous { dim, low, high }
                    if *dim == 0 || !low.is_finite() || !high.is_finite() || low >= high =>
                {
                    return bad(format!("agent {agent} has an empty action box"));
                }
                _ if space.is_discrete() != discrete => {
                    return bad("agents mix discrete and continuous actions".into());
                }
                ActionSpace::Discrete { n } if Some(*n) != self.n_actions() => {
                    return bad("discrete agents must share one action count".into());
                }
                _ => {}
            }
        }
        for (i, name) in self.safety_kinds.iter().enumerate() {
            if name.is_empty() || self.safety_kinds[..i].contains(name) {
                return bad(format!(
                    "safety kind names must be unique and non-empty: {name:?}"
                ));
            }
        }
        Ok(())
    }

    /// Number of agents `N`.
    pub fn n_agents(&self) -> usize {
        self.obs_dims.len()
    }

    /// The largest observation size: the padded per-agent row length of step buffers.
    pub fn obs_dim(&self) -> usize {
        self.obs_dims.iter().copied().max().unwrap_or(0)
    }

    /// Number of discrete actions per agent, `None` for continuous spaces.
    pub fn n_actions(&self) -> Option<usize> {
        match self.action_spaces.first()? {
            ActionSpace::Discrete { n } => Some(*n),
            ActionSpace::Continuous { .. } => None,
        }
    }

    /// Action dimensions of each agent (1 per agent for discrete spaces).
    pub fn action_dims(&self) -> Vec<usize> {
        self.action_spaces
            .iter()
            .map(ActionSpace::flat_len)
            .collect()
    }

    /// Whether actions are discrete.
    pub fn is_discrete(&self) -> bool {
        self.n_actions().is_some()
    }

    /// Length of a flat joint action: `N` for discrete, `sum(action_dims)` for continuous.
    pub fn joint_action_len(&self) -> usize {
        self.action_spaces.iter().map(ActionSpace::flat_len).sum()
    }

    /// Number of safety kinds `S`.
    pub fn n_safety(&self) -> usize {
        self.safety_kinds.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn discrete(n_agents: usize, n: usize) -> EnvSpec {
        EnvSpec {
            id: "test".into(),
            obs_dims: vec![4; n_agents],
            state_dim: 8,
            action_spaces: vec![ActionSpace::Discrete { n }; n_agents],
            safety_kinds: vec!["a".into(), "b".into()],
            episode_limit: 10,
        }
    }

    #[test]
    fn derived_sizes() {
        let s = discrete(3, 9);
        s.validate().unwrap();
        assert_eq!(
            (
                s.n_agents(),
                s.obs_dim(),
                s.n_actions(),
                s.joint_action_len()
            ),
            (3, 4, Some(9), 3)
        );
        let mut c = s.clone();
        c.obs_dims = vec![12, 9];
        c.action_spaces = vec![
            ActionSpace::Continuous {
                dim: 3,
                low: -1.0,
                high: 1.0,
            },
            ActionSpace::Continuous {
                dim: 2,
                low: -1.0,
                high: 1.0,
            },
        ];
        c.validate().unwrap();
        assert_eq!(
            (c.obs_dim(), c.n_actions(), c.joint_action_len()),
            (12, None, 5)
        );
        assert_eq!(c.action_dims(), vec![3, 2]);
    }

    #[test]
    fn rejects_inconsistent_specs() {
        let mut s = discrete(2, 5);
        s.action_spaces[1] = ActionSpace::Discrete { n: 6 };
        assert!(s.validate().is_err());
        let mut s = discrete(2, 5);
        s.action_spaces[1] = ActionSpace::Continuous {
            dim: 1,
            low: -1.0,
            high: 1.0,
        };
        assert!(s.validate().is_err());
        let mut s = discrete(2, 5);
        s.safety_kinds = vec!["a".into(), "a".into()];
        assert!(s.validate().is_err());
        let mut s = discrete(2, 5);
        s.obs_dims.clear();
        s.action_spaces.clear();
        assert!(s.validate().is_err());
        assert!(discrete(2, 0).validate().is_err());
    }

    #[test]
    fn serde_round_trip() {
        let s = discrete(2, 7);
        let json = serde_json::to_string(&s).unwrap();
        assert_eq!(serde_json::from_str::<EnvSpec>(&json).unwrap(), s);
    }
}
