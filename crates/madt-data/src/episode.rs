//! [`Episode`]: one recorded multi-agent trajectory, in the array layout of the dataset format.

use serde::{Deserialize, Serialize};

use crate::{DataError, Result};

/// Sizes shared by every episode of a dataset.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct EpisodeDims {
    /// Agents `N`.
    pub n_agents: usize,
    /// Padded per-agent observation size.
    pub obs_dim: usize,
    /// Global state size.
    pub state_dim: usize,
    /// Discrete: number of actions (masks are stored); continuous: flat joint action length.
    pub action_dim: usize,
    /// Whether actions are discrete indices.
    pub discrete: bool,
    /// Safety kinds `S`.
    pub n_safety: usize,
}

impl EpisodeDims {
    /// The array sizes of episodes of an environment with `spec`.
    pub fn of(spec: &madt_envs::EnvSpec) -> Self {
        Self {
            n_agents: spec.n_agents(),
            obs_dim: spec.obs_dim(),
            state_dim: spec.state_dim,
            action_dim: spec.n_actions().unwrap_or(spec.joint_action_len()),
            discrete: spec.is_discrete(),
            n_safety: spec.n_safety(),
        }
    }
}

/// Joint actions of every step.
#[derive(Debug, Clone, PartialEq)]
pub enum EpisodeActions {
    /// `[T, N]` action indices.
    Discrete(Vec<u32>),
    /// `[T, action_dim]` values (agents' vectors concatenated).
    Continuous(Vec<f32>),
}

/// One trajectory, flat row-major arrays as the dataset shards store them.
///
/// Step `t` holds the observation the agents acted on, their actions, and what followed:
/// reward `r_t`, violations `c_t`, end flags.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    /// Sizes.
    pub dims: EpisodeDims,
    /// `[T, N, obs_dim]`.
    pub obs: Vec<f32>,
    /// `[T, state_dim]`.
    pub state: Vec<f32>,
    /// Actions.
    pub actions: EpisodeActions,
    /// `[T, N, n_actions]` availability masks (discrete only; empty otherwise).
    pub avail: Vec<u8>,
    /// `[T]` team rewards.
    pub reward: Vec<f32>,
    /// `[T, S]` violations, finite and `>= 0`.
    pub violations: Vec<f32>,
    /// `[T]`, set only on the last step, if the episode ended by the task's rules.
    pub terminated: Vec<u8>,
    /// `[T]`, set only on the last step, if the step limit cut the episode off.
    pub truncated: Vec<u8>,
    /// Whether the episode was won (team games; `false` elsewhere).
    pub won: bool,
}

impl Episode {
    /// Number of steps `T`.
    pub fn len(&self) -> usize {
        self.reward.len()
    }

    /// Whether the episode has no step (never valid).
    pub fn is_empty(&self) -> bool {
        self.reward.is_empty()
    }

    /// Sum of rewards.
    pub fn episode_return(&self) -> f64 {
        self.reward.iter().map(|r| f64::from(*r)).sum()
    }

    /// Sum of violations per kind.
    pub fn episode_cost(&self) -> Vec<f64> {
        let s = self.dims.n_safety;
        let mut cost = vec![0.0; s];
        for row in self.violations.chunks_exact(s.max(1)) {
            for (c, v) in cost.iter_mut().zip(row) {
                *c += f64::from(*v);
            }
        }
        cost
    }

    /// Checks shapes, finiteness, action ranges and end flags.
    pub fn validate(&self) -> Result<()> {
        let d = &self.dims;
        let t = self.len();
        if t == 0 {
            return Err(DataError::Structure(
                "an episode needs at least one step".into(),
            ));
        }
        let (actions_len, avail_len) = match (&self.actions, d.discrete) {
            (EpisodeActions::Discrete(a), true) => (a.len(), t * d.n_agents * d.action_dim),
            (EpisodeActions::Continuous(a), false) => (a.len(), 0),
            _ => {
                return Err(DataError::Structure(
                    "action storage does not match dims.discrete".into(),
                ));
            }
        };
        let expected_actions = if d.discrete {
            t * d.n_agents
        } else {
            t * d.action_dim
        };
        let shapes = [
            ("obs", t * d.n_agents * d.obs_dim, self.obs.len()),
            ("state", t * d.state_dim, self.state.len()),
            ("actions", expected_actions, actions_len),
            ("avail", avail_len, self.avail.len()),
            ("violations", t * d.n_safety, self.violations.len()),
            ("terminated", t, self.terminated.len()),
            ("truncated", t, self.truncated.len()),
        ];
        for (field, expected, got) in shapes {
            if expected != got {
                return Err(DataError::Shape {
                    field,
                    expected,
                    got,
                });
            }
        }
        check_finite("obs", &self.obs)?;
        check_finite("state", &self.state)?;
        check_finite("reward", &self.reward)?;
        check_finite("violations", &self.violations)?;
        if let Some(index) = self.violations.iter().position(|v| *v < 0.0) {
            return Err(DataError::OutOfRange {
                field: "violations",
                index,
                reason: "violations must be >= 0".into(),
            });
        }
        match &self.actions {
            EpisodeActions::Discrete(a) => {
                if let Some(index) = a.iter().position(|x| *x as usize >= d.action_dim) {
                    return Err(DataError::OutOfRange {
                        field: "actions",
                        index,
                        reason: format!("action {} >= n_actions {}", a[index], d.action_dim),
                    });
                }
            }
            EpisodeActions::Continuous(a) => check_finite("actions", a)?,
        }
        for (field, flags) in [
            ("terminated", &self.terminated),
            ("truncated", &self.truncated),
        ] {
            if let Some(index) = flags[..t - 1].iter().position(|f| *f != 0) {
                return Err(DataError::OutOfRange {
                    field,
                    index,
                    reason: "end flags may be set only on the last step".into(),
                });
            }
        }
        for (field, flags) in [
            ("terminated", &self.terminated),
            ("truncated", &self.truncated),
            ("avail", &self.avail),
        ] {
            if let Some(index) = flags.iter().position(|f| *f > 1) {
                return Err(DataError::OutOfRange {
                    field,
                    index,
                    reason: "flags and masks must be 0 or 1".into(),
                });
            }
        }
        if self.terminated[t - 1] == 1 && self.truncated[t - 1] == 1 {
            return Err(DataError::Structure(
                "the last step is both terminated and truncated".into(),
            ));
        }
        if let EpisodeActions::Discrete(a) = &self.actions {
            let n = d.action_dim;
            if let Some(index) = a
                .iter()
                .enumerate()
                .position(|(i, &x)| self.avail[i * n + x as usize] == 0)
            {
                return Err(DataError::OutOfRange {
                    field: "actions",
                    index,
                    reason: format!("action {} is masked out at that step", a[index]),
                });
            }
        }
        Ok(())
    }
}

fn check_finite(field: &'static str, values: &[f32]) -> Result<()> {
    match values.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(DataError::NonFinite { field, index }),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn episode() -> Episode {
        let dims = EpisodeDims {
            n_agents: 2,
            obs_dim: 3,
            state_dim: 4,
            action_dim: 5,
            discrete: true,
            n_safety: 1,
        };
        Episode {
            dims,
            obs: vec![0.1; 2 * 2 * 3],
            state: vec![0.0; 2 * 4],
            actions: EpisodeActions::Discrete(vec![1, 4, 0, 2]),
            avail: vec![1; 2 * 2 * 5],
            reward: vec![1.0, 2.5],
            violations: vec![0.0, 1.0],
            terminated: vec![0, 1],
            truncated: vec![0, 0],
            won: true,
        }
    }

    #[test]
    fn valid_episode_and_sums() {
        let e = episode();
        e.validate().unwrap();
        assert_eq!(
            (e.len(), e.episode_return(), e.episode_cost()),
            (2, 3.5, vec![1.0])
        );
    }

    #[test]
    fn each_defect_is_named() {
        let mut e = episode();
        e.reward[1] = f32::NAN;
        assert!(matches!(
            e.validate(),
            Err(DataError::NonFinite {
                field: "reward",
                index: 1
            })
        ));
        let mut e = episode();
        e.state.pop();
        assert!(matches!(
            e.validate(),
            Err(DataError::Shape { field: "state", .. })
        ));
        let mut e = episode();
        e.actions = EpisodeActions::Discrete(vec![1, 5, 0, 2]);
        assert!(matches!(
            e.validate(),
            Err(DataError::OutOfRange {
                field: "actions",
                index: 1,
                ..
            })
        ));
        let mut e = episode();
        e.violations[0] = -1.0;
        assert!(matches!(
            e.validate(),
            Err(DataError::OutOfRange {
                field: "violations",
                ..
            })
        ));
        let mut e = episode();
        e.terminated = vec![1, 1];
        assert!(matches!(
            e.validate(),
            Err(DataError::OutOfRange {
                field: "terminated",
                index: 0,
                ..
            })
        ));
        let mut e = episode();
        e.avail[1] = 0; // agent 0 of step 0 took action 1, now masked
        assert!(matches!(
            e.validate(),
            Err(DataError::OutOfRange {
                field: "actions",
                index: 0,
                ..
            })
        ));
        let mut e = episode();
        e.avail[3] = 2;
        assert!(matches!(
            e.validate(),
            Err(DataError::OutOfRange { field: "avail", .. })
        ));
        let mut e = episode();
        e.truncated[1] = 1;
        assert!(matches!(e.validate(), Err(DataError::Structure(_))));
        let mut e = episode();
        e.actions = EpisodeActions::Continuous(vec![0.0; 4]);
        assert!(matches!(e.validate(), Err(DataError::Structure(_))));
    }
}
