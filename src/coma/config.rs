//! COMA's settings, under pymarl's names (`coma.yaml` and `default.yaml`), pymarl's values as
//! the defaults but where the engine's parallel episodes and Adam change them (named below).
//! The policy is pymarl's with `mask_before_softmax = true` (its `coma.yaml` has false): the
//! softmax and the uniform share are over the available actions only.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::mappo::OnlineEvalSection;

/// COMA's settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ComaConfig {
    /// Environment id (discrete actions, every agent the same observation width and actions).
    pub env: String,
    /// Run directory: `config.json`, `metrics.jsonl`, `checkpoint/`.
    pub out: PathBuf,
    /// Seed of the weights, the episodes and the actions drawn.
    #[serde(default)]
    pub seed: u64,
    /// Environment steps to train for (summed over environments): pymarl's `t_max`.
    pub total_env_steps: u64,
    /// Environments stepped together: pymarl's `batch_size_run`.
    #[serde(default = "default_envs")]
    pub envs: usize,
    /// The latest episodes of each update, on-policy: `batch_size` (= `buffer_size`).
    #[serde(default = "default_batch")]
    pub batch_size: usize,
    /// Width of the agents' policy network (`in -> Dense -> ReLU -> GRU -> Dense -> ReLU ->
    /// Dense`): `rnn_hidden_dim`.
    #[serde(default = "default_hidden")]
    pub rnn_hidden_dim: usize,
    /// Width of the critic's two hidden layers (pymarl's `COMACritic` has 128).
    #[serde(default = "default_critic_hidden")]
    pub critic_hidden_dim: usize,
    /// Discount `gamma`.
    #[serde(default = "default_gamma")]
    pub gamma: f32,
    /// The critic's TD(lambda) targets' `td_lambda`.
    #[serde(default = "default_td_lambda")]
    pub td_lambda: f32,
    /// The policy's learning rate `lr` (Adam, as epymarl; pymarl's is RMSprop).
    #[serde(default = "default_lr")]
    pub lr: f64,
    /// The critic's learning rate `critic_lr` (Adam).
    #[serde(default = "default_lr")]
    pub critic_lr: f64,
    /// Weight of the policy's entropy in its loss: epymarl's `entropy_coef` (pymarl has no
    /// such term: 0).
    #[serde(default)]
    pub entropy_coef: f64,
    /// Gradient-norm clip of each network's step: `grad_norm_clip`.
    #[serde(default = "default_grad_norm_clip")]
    pub grad_norm_clip: f64,
    /// The share of the uniform distribution over available actions mixed into the policy,
    /// in acting and in its gradient, at the start, `epsilon_start`...
    #[serde(default = "default_epsilon_start")]
    pub epsilon_start: f64,
    /// ... after `epsilon_anneal_time` environment steps and from then on, `epsilon_finish`.
    #[serde(default = "default_epsilon_finish")]
    pub epsilon_finish: f64,
    /// Environment steps of the linear anneal.
    #[serde(default = "default_epsilon_anneal")]
    pub epsilon_anneal_time: u64,
    /// Critic steps (one per time step of each batch, pymarl's sequential mode) between
    /// copies of the critic into its target: `target_update_interval`.
    #[serde(default = "default_target_update")]
    pub target_update_interval: u64,
    /// The agent's previous action (one-hot) in its input: `obs_last_action`.
    #[serde(default = "default_true")]
    pub obs_last_action: bool,
    /// The agent's one-hot id in its input (the agents share one network): `obs_agent_id`.
    #[serde(default = "default_true")]
    pub obs_agent_id: bool,
    /// Environment steps between the `train` lines of `metrics.jsonl`.
    #[serde(default = "default_log_every")]
    pub log_every_steps: u64,
    /// Greedy evaluation (each agent's most probable available action) and the checkpoint.
    #[serde(default)]
    pub eval: OnlineEvalSection,
}

fn default_envs() -> usize {
    8
}
fn default_batch() -> usize {
    8
}
fn default_hidden() -> usize {
    64
}
fn default_critic_hidden() -> usize {
    128
}
fn default_gamma() -> f32 {
    0.99
}
fn default_td_lambda() -> f32 {
    0.8
}
fn default_lr() -> f64 {
    5e-4
}
fn default_grad_norm_clip() -> f64 {
    10.0
}
fn default_epsilon_start() -> f64 {
    0.5
}
fn default_epsilon_finish() -> f64 {
    0.01
}
fn default_epsilon_anneal() -> u64 {
    100_000
}
fn default_target_update() -> u64 {
    200
}
fn default_true() -> bool {
    true
}
fn default_log_every() -> u64 {
    10_000
}

impl ComaConfig {
    /// Checks the values a run cannot start with, before it writes anything.
    pub fn validate(&self) -> anyhow::Result<()> {
        anyhow::ensure!(
            self.envs > 0
                && self.batch_size > 0
                && self.rnn_hidden_dim > 0
                && self.critic_hidden_dim > 0,
            "envs, batch_size, rnn_hidden_dim and critic_hidden_dim must be > 0"
        );
        anyhow::ensure!(
            self.target_update_interval > 0 && self.log_every_steps > 0,
            "target_update_interval and log_every_steps must be > 0"
        );
        let positive = |x: f64| x.is_finite() && x > 0.0;
        anyhow::ensure!(
            positive(self.lr) && positive(self.critic_lr) && positive(self.grad_norm_clip),
            "lr, critic_lr and grad_norm_clip must be finite and > 0"
        );
        anyhow::ensure!(
            self.entropy_coef.is_finite() && self.entropy_coef >= 0.0,
            "entropy_coef must be finite and >= 0"
        );
        let unit = |x: f64| (0.0..=1.0).contains(&x);
        anyhow::ensure!(
            unit(f64::from(self.gamma)) && unit(f64::from(self.td_lambda)),
            "gamma and td_lambda must be in [0, 1]"
        );
        // At 1 the policy is uniform whatever its logits, and its gradient 0.
        anyhow::ensure!(
            (0.0..1.0).contains(&self.epsilon_start) && (0.0..1.0).contains(&self.epsilon_finish),
            "epsilon_start and epsilon_finish must be in [0, 1)"
        );
        Ok(())
    }

    /// The uniform share after `env_steps` steps: linear from `epsilon_start` to
    /// `epsilon_finish` over `epsilon_anneal_time` steps, then flat.
    pub fn epsilon(&self, env_steps: u64) -> f64 {
        crate::qmix::linear_anneal(
            (self.epsilon_start, self.epsilon_finish),
            self.epsilon_anneal_time,
            env_steps,
        )
    }

    /// The update's settings.
    pub(crate) fn update(&self) -> crate::coma::update::Settings {
        crate::coma::update::Settings {
            gamma: self.gamma,
            td_lambda: self.td_lambda,
            lr: self.lr,
            critic_lr: self.critic_lr,
            target_update_interval: self.target_update_interval,
            entropy_coef: self.entropy_coef,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config() -> ComaConfig {
        crate::config::from_table(
            toml::from_str("env = \"smac:3m\"\nout = \"runs/c\"\ntotal_env_steps = 100\n").unwrap(),
        )
        .unwrap()
    }

    /// pymarl's COMA schedule: 0.5 at the start, 0.255 half way, 0.01 from 100,000 steps on.
    #[test]
    fn epsilon_anneals_from_pymarls_start_to_its_finish() {
        let c = config();
        assert_eq!(c.epsilon(0), 0.5);
        assert!((c.epsilon(50_000) - 0.255).abs() < 1e-12);
        assert!((c.epsilon(100_000) - 0.01).abs() < 1e-12);
        assert!((c.epsilon(u64::MAX) - 0.01).abs() < 1e-12);
    }

    /// The shipped config spells out the defaults, pymarl's values, but for the policy's
    /// learning rate (chosen on a tuning seed).
    #[test]
    fn the_shipped_config_is_the_defaults() {
        let text = include_str!("../../configs/coma-3m.toml");
        let shipped: ComaConfig = crate::config::parse_table(text, "configs/coma-3m.toml")
            .and_then(crate::config::from_table)
            .unwrap();
        let defaults = ComaConfig {
            out: "runs/coma-3m".into(),
            total_env_steps: 1_000_000,
            lr: 1e-4,
            ..config()
        };
        assert_eq!(shipped, defaults);
    }

    #[test]
    fn bad_values_are_refused() {
        for bad in [
            ComaConfig {
                batch_size: 0,
                ..config()
            },
            ComaConfig {
                td_lambda: 1.5,
                ..config()
            },
            ComaConfig {
                critic_lr: f64::INFINITY,
                ..config()
            },
            ComaConfig {
                epsilon_start: 1.0,
                ..config()
            },
            ComaConfig {
                target_update_interval: 0,
                ..config()
            },
        ] {
            assert!(bad.validate().is_err(), "{bad:?}");
        }
        config().validate().unwrap();
    }
}
