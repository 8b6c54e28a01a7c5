//! MADDPG's settings, under the names of the MADDPG paper (Lowe et al., 2017) and CleanRL's
//! DDPG where the paper leaves them open.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::mappo::OnlineEvalSection;

/// MADDPG's settings (CleanRL's DDPG defaults for MuJoCo where they apply).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MaddpgConfig {
    /// Environment id (continuous actions).
    pub env: String,
    /// Run directory: `config.json`, `metrics.jsonl`, `checkpoint/`.
    pub out: PathBuf,
    /// Seed of the weights, the episodes, the exploration and the replay samples.
    #[serde(default)]
    pub seed: u64,
    /// Environment steps to train for (summed over environments).
    pub total_env_steps: u64,
    /// Environments stepped together.
    #[serde(default = "default_envs")]
    pub envs: usize,
    /// Hidden width of the actors' and the critic's MLPs (two hidden layers).
    #[serde(default = "default_hidden")]
    pub hidden: usize,
    /// Transitions the replay buffer keeps (the oldest are overwritten).
    #[serde(default = "default_buffer")]
    pub buffer_size: usize,
    /// Transitions per gradient step.
    #[serde(default = "default_batch")]
    pub batch_size: usize,
    /// Discount `gamma`.
    #[serde(default = "default_gamma")]
    pub gamma: f32,
    /// Target networks' soft-update rate `tau`: `target = tau online + (1 - tau) target`.
    #[serde(default = "default_tau")]
    pub tau: f64,
    /// Actors' learning rate.
    #[serde(default = "default_lr")]
    pub actor_lr: f64,
    /// Critic's learning rate.
    #[serde(default = "default_lr")]
    pub critic_lr: f64,
    /// Exploration noise: the standard deviation of the Gaussian added to each action, in
    /// units of the action box's half-width.
    #[serde(default = "default_noise")]
    pub exploration_noise: f32,
    /// Environment steps of uniformly random actions before learning starts.
    #[serde(default = "default_starts")]
    pub learning_starts: u64,
    /// Critic steps per actor step (and target update): CleanRL's `policy_frequency`.
    #[serde(default = "default_policy_frequency")]
    pub policy_frequency: usize,
    /// Gradient steps per step of the environments (each step adds `envs` transitions).
    #[serde(default = "default_gradient_steps")]
    pub gradient_steps: usize,
    /// Global gradient-norm clip of each network.
    #[serde(default = "default_max_grad_norm")]
    pub max_grad_norm: f64,
    /// Environment steps between the `train` lines of `metrics.jsonl` (the episodes that
    /// ended since the last one).
    #[serde(default = "default_log_every")]
    pub log_every_steps: u64,
    /// Greedy evaluation (the actors without noise) and the checkpoint.
    #[serde(default)]
    pub eval: OnlineEvalSection,
}

fn default_envs() -> usize {
    4
}
fn default_hidden() -> usize {
    64
}
fn default_buffer() -> usize {
    1_000_000
}
fn default_batch() -> usize {
    256
}
fn default_gamma() -> f32 {
    0.99
}
fn default_tau() -> f64 {
    0.005
}
fn default_lr() -> f64 {
    3e-4
}
fn default_noise() -> f32 {
    0.1
}
fn default_starts() -> u64 {
    25_000
}
fn default_policy_frequency() -> usize {
    2
}
fn default_gradient_steps() -> usize {
    1
}
fn default_max_grad_norm() -> f64 {
    10.0
}
fn default_log_every() -> u64 {
    10_000
}

impl MaddpgConfig {
    /// Checks the values a run cannot start with, before it writes anything.
    pub fn validate(&self) -> anyhow::Result<()> {
        anyhow::ensure!(
            self.envs > 0 && self.hidden > 0 && self.batch_size > 0,
            "envs, hidden and batch_size must be > 0"
        );
        anyhow::ensure!(
            self.buffer_size >= self.batch_size,
            "buffer_size = {} is smaller than batch_size = {}",
            self.buffer_size,
            self.batch_size
        );
        anyhow::ensure!(
            self.policy_frequency > 0 && self.gradient_steps > 0 && self.log_every_steps > 0,
            "policy_frequency, gradient_steps and log_every_steps must be > 0"
        );
        let positive = |x: f64| x.is_finite() && x > 0.0;
        anyhow::ensure!(
            positive(self.actor_lr) && positive(self.critic_lr) && positive(self.max_grad_norm),
            "actor_lr, critic_lr and max_grad_norm must be finite and > 0"
        );
        anyhow::ensure!(
            (0.0..=1.0).contains(&self.gamma) && self.tau > 0.0 && self.tau <= 1.0,
            "gamma must be in [0, 1] and tau in (0, 1]"
        );
        anyhow::ensure!(
            self.exploration_noise.is_finite() && self.exploration_noise >= 0.0,
            "exploration_noise must be finite and >= 0"
        );
        Ok(())
    }
}
