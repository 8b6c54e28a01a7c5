//! Caller-owned step buffers, so that stepping an environment allocates nothing.

use serde::{Deserialize, Serialize};

use crate::{EnvError, EnvSpec, Result};

/// What the environment reports besides observations, reward and violations.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct StepInfo {
    /// Steps taken in the current episode.
    pub episode_step: usize,
    /// Team reward accumulated over the episode so far.
    pub episode_return: f64,
    /// Violations accumulated over the episode so far, per safety kind.
    pub episode_cost: Vec<f64>,
    /// Whether the episode ended in a win (team games; always `false` elsewhere).
    pub battle_won: bool,
    /// Allies dead at this step (team games).
    pub dead_allies: usize,
    /// Enemies dead at this step (team games).
    pub dead_enemies: usize,
}

/// The output of `reset` and `step` of one environment.
///
/// Build it once per environment with [`StepBuffers::new`]; environments overwrite it in place.
#[derive(Debug, Clone, PartialEq)]
pub struct StepBuffers {
    /// Per-agent observations, `[n_agents, obs_dim]` row-major, rows zero-padded past each agent's own size.
    pub obs: Vec<f32>,
    /// Global state, `[state_dim]`.
    pub state: Vec<f32>,
    /// Action availability, `[n_agents, n_actions]` (1 = available) for discrete spaces; empty otherwise.
    pub avail: Vec<u8>,
    /// Team reward of the step just taken (0 after reset).
    pub reward: f32,
    /// Safety violations of the step just taken, `[n_safety]` (0 after reset).
    pub violations: Vec<f32>,
    /// The episode ended by the task's rules (win, loss, fall).
    pub terminated: bool,
    /// The episode was cut off by the step limit.
    pub truncated: bool,
    /// Episode statistics and team-game facts.
    pub info: StepInfo,
    obs_dim: usize,
    n_actions: usize,
}

impl StepBuffers {
    /// Buffers sized for `spec`.
    pub fn new(spec: &EnvSpec) -> Self {
        let n_actions = spec.n_actions().unwrap_or(0);
        Self {
            obs: vec![0.0; spec.n_agents() * spec.obs_dim()],
            state: vec![0.0; spec.state_dim],
            avail: vec![0; spec.n_agents() * n_actions],
            reward: 0.0,
            violations: vec![0.0; spec.n_safety()],
            terminated: false,
            truncated: false,
            info: StepInfo {
                episode_cost: vec![0.0; spec.n_safety()],
                ..StepInfo::default()
            },
            obs_dim: spec.obs_dim(),
            n_actions,
        }
    }

    /// Errors unless every buffer has the length `spec` needs (it was built for another env).
    pub fn check(&self, spec: &EnvSpec) -> Result<()> {
        let n = spec.n_agents();
        let checks = [
            ("obs", n * spec.obs_dim(), self.obs.len()),
            ("state", spec.state_dim, self.state.len()),
            ("avail", n * spec.n_actions().unwrap_or(0), self.avail.len()),
            ("violations", spec.n_safety(), self.violations.len()),
            (
                "info.episode_cost",
                spec.n_safety(),
                self.info.episode_cost.len(),
            ),
        ];
        for (name, expected, got) in checks {
            if expected != got {
                return Err(EnvError::BufferShape {
                    name,
                    expected,
                    got,
                });
            }
        }
        Ok(())
    }

    /// Observation row of `agent` (padded to `obs_dim`).
    pub fn obs_of(&self, agent: usize) -> &[f32] {
        &self.obs[agent * self.obs_dim..(agent + 1) * self.obs_dim]
    }

    /// Mutable observation row of `agent`.
    pub fn obs_of_mut(&mut self, agent: usize) -> &mut [f32] {
        &mut self.obs[agent * self.obs_dim..(agent + 1) * self.obs_dim]
    }

    /// Availability row of `agent` (empty for continuous spaces).
    pub fn avail_of(&self, agent: usize) -> &[u8] {
        &self.avail[agent * self.n_actions..(agent + 1) * self.n_actions]
    }

    /// Mutable availability row of `agent`.
    pub fn avail_of_mut(&mut self, agent: usize) -> &mut [u8] {
        &mut self.avail[agent * self.n_actions..(agent + 1) * self.n_actions]
    }

    /// Whether the episode is over (terminated or truncated).
    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }

    /// Copies the per-step outcome (reward, violations, flags, info) of `other` into `self`,
    /// leaving observations, state and masks alone. Allocation-free for same-spec buffers.
    pub fn copy_outcome_from(&mut self, other: &StepBuffers) {
        self.reward = other.reward;
        self.violations.copy_from_slice(&other.violations);
        self.terminated = other.terminated;
        self.truncated = other.truncated;
        self.info.episode_step = other.info.episode_step;
        self.info.episode_return = other.info.episode_return;
        self.info
            .episode_cost
            .copy_from_slice(&other.info.episode_cost);
        self.info.battle_won = other.info.battle_won;
        self.info.dead_allies = other.info.dead_allies;
        self.info.dead_enemies = other.info.dead_enemies;
    }
}

/// Running episode statistics an environment keeps for its [`StepInfo`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct EpisodeStats {
    steps: usize,
    episode_return: f64,
    cost: Vec<f64>,
}

impl EpisodeStats {
    /// Statistics for `n_safety` safety kinds, at the start of an episode.
    pub fn new(n_safety: usize) -> Self {
        Self {
            steps: 0,
            episode_return: 0.0,
            cost: vec![0.0; n_safety],
        }
    }

    /// Back to the start of an episode.
    pub fn reset(&mut self) {
        self.steps = 0;
        self.episode_return = 0.0;
        self.cost.fill(0.0);
    }

    /// Records one step's reward and violations.
    pub fn record(&mut self, reward: f32, violations: &[f32]) {
        self.steps += 1;
        self.episode_return += f64::from(reward);
        for (c, v) in self.cost.iter_mut().zip(violations) {
            *c += f64::from(*v);
        }
    }

    /// Steps recorded in this episode.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// Writes step count, return and cost into `info`.
    pub fn write(&self, info: &mut StepInfo) {
        info.episode_step = self.steps;
        info.episode_return = self.episode_return;
        info.episode_cost.copy_from_slice(&self.cost);
    }
}
