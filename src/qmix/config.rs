//! QMIX's settings, under pymarl's names (`qmix.yaml` and `default.yaml`), pymarl's values
//! as the defaults but where the engine's parallel episodes change them (named below).

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::mappo::OnlineEvalSection;

/// QMIX's settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct QmixConfig {
    /// Environment id (discrete actions, every agent the same observation width and actions).
    pub env: String,
    /// Run directory: `config.json`, `metrics.jsonl`, `checkpoint/`.
    pub out: PathBuf,
    /// Seed of the weights, the episodes, the exploration and the replay samples.
    #[serde(default)]
    pub seed: u64,
    /// Environment steps to train for (summed over environments): pymarl's `t_max`.
    pub total_env_steps: u64,
    /// Environments stepped together: pymarl's `batch_size_run` (1 in pymarl; epymarl's
    /// parallel runner takes 8 or 10).
    #[serde(default = "default_envs")]
    pub envs: usize,
    /// Width of the agents' network (`in -> Dense -> ReLU -> GRU -> Dense -> ReLU -> Dense`):
    /// pymarl's `rnn_hidden_dim`.
    #[serde(default = "default_hidden")]
    pub rnn_hidden_dim: usize,
    /// Width of the mixer's hidden layer: `mixing_embed_dim`.
    #[serde(default = "default_mixing_embed")]
    pub mixing_embed_dim: usize,
    /// Hidden width of the hypernetworks that make the mixer's weights (`hypernet_layers = 2`):
    /// `hypernet_embed`.
    #[serde(default = "default_hypernet_embed")]
    pub hypernet_embed: usize,
    /// Whole episodes the replay keeps (the oldest are overwritten): `buffer_size`.
    #[serde(default = "default_buffer")]
    pub buffer_size: usize,
    /// Episodes per gradient step: `batch_size`.
    #[serde(default = "default_batch")]
    pub batch_size: usize,
    /// Episodes that end between gradient steps: pymarl steps once per episode its runner
    /// plays (epymarl's parallel runner once per `batch_size_run` of them).
    #[serde(default = "default_episodes_per_update")]
    pub episodes_per_update: usize,
    /// Discount `gamma`.
    #[serde(default = "default_gamma")]
    pub gamma: f32,
    /// Learning rate `lr` of the agents' network and the mixer together (Adam, as epymarl;
    /// pymarl's is RMSprop).
    #[serde(default = "default_lr")]
    pub lr: f64,
    /// Global gradient-norm clip over the agents' network and the mixer: `grad_norm_clip`.
    #[serde(default = "default_grad_norm_clip")]
    pub grad_norm_clip: f64,
    /// The exploration's epsilon at the start, `epsilon_start`...
    #[serde(default = "default_epsilon_start")]
    pub epsilon_start: f64,
    /// ... after `epsilon_anneal_time` environment steps and from then on, `epsilon_finish`.
    #[serde(default = "default_epsilon_finish")]
    pub epsilon_finish: f64,
    /// Environment steps of the linear anneal.
    #[serde(default = "default_epsilon_anneal")]
    pub epsilon_anneal_time: u64,
    /// Episodes between copies of the networks into their targets: `target_update_interval`.
    #[serde(default = "default_target_update")]
    pub target_update_interval: u64,
    /// The target's action is the online network's greedy one (double Q-learning), not the
    /// target network's own: `double_q`.
    #[serde(default = "default_true")]
    pub double_q: bool,
    /// The agent's previous action (one-hot) in its input: `obs_last_action`.
    #[serde(default = "default_true")]
    pub obs_last_action: bool,
    /// The agent's one-hot id in its input (the agents share one network): `obs_agent_id`.
    #[serde(default = "default_true")]
    pub obs_agent_id: bool,
    /// Environment steps between the `train` lines of `metrics.jsonl` (the episodes that
    /// ended since the last one).
    #[serde(default = "default_log_every")]
    pub log_every_steps: u64,
    /// Greedy evaluation (epsilon 0) and the checkpoint.
    #[serde(default)]
    pub eval: OnlineEvalSection,
}

fn default_envs() -> usize {
    8
}
fn default_hidden() -> usize {
    64
}
fn default_mixing_embed() -> usize {
    32
}
fn default_hypernet_embed() -> usize {
    64
}
fn default_buffer() -> usize {
    5000
}
fn default_batch() -> usize {
    32
}
fn default_episodes_per_update() -> usize {
    1
}
fn default_gamma() -> f32 {
    0.99
}
fn default_lr() -> f64 {
    5e-4
}
fn default_grad_norm_clip() -> f64 {
    10.0
}
fn default_epsilon_start() -> f64 {
    1.0
}
fn default_epsilon_finish() -> f64 {
    0.05
}
fn default_epsilon_anneal() -> u64 {
    50_000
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

impl QmixConfig {
    /// Checks the values a run cannot start with, before it writes anything.
    pub fn validate(&self) -> anyhow::Result<()> {
        anyhow::ensure!(
            self.envs > 0
                && self.rnn_hidden_dim > 0
                && self.mixing_embed_dim > 0
                && self.hypernet_embed > 0
                && self.batch_size > 0,
            "envs, rnn_hidden_dim, mixing_embed_dim, hypernet_embed and batch_size must be > 0"
        );
        anyhow::ensure!(
            self.buffer_size >= self.batch_size,
            "buffer_size = {} is smaller than batch_size = {}",
            self.buffer_size,
            self.batch_size
        );
        anyhow::ensure!(
            self.episodes_per_update > 0
                && self.target_update_interval > 0
                && self.log_every_steps > 0,
            "episodes_per_update, target_update_interval and log_every_steps must be > 0"
        );
        let positive = |x: f64| x.is_finite() && x > 0.0;
        anyhow::ensure!(
            positive(self.lr) && positive(self.grad_norm_clip),
            "lr and grad_norm_clip must be finite and > 0"
        );
        anyhow::ensure!((0.0..=1.0).contains(&self.gamma), "gamma must be in [0, 1]");
        let unit = |x: f64| (0.0..=1.0).contains(&x);
        anyhow::ensure!(
            unit(self.epsilon_start) && unit(self.epsilon_finish),
            "epsilon_start and epsilon_finish must be in [0, 1]"
        );
        Ok(())
    }

    /// The TD step's settings.
    pub(crate) fn td(&self) -> crate::qmix::update::Td {
        crate::qmix::update::Td {
            gamma: self.gamma,
            double_q: self.double_q,
            lr: self.lr,
        }
    }

    /// The exploration's epsilon after `env_steps` steps: linear from `epsilon_start` to
    /// `epsilon_finish` over `epsilon_anneal_time` steps, then flat.
    pub fn epsilon(&self, env_steps: u64) -> f64 {
        linear_anneal(
            (self.epsilon_start, self.epsilon_finish),
            self.epsilon_anneal_time,
            env_steps,
        )
    }
}

/// pymarl's `DecayThenFlatSchedule` (linear): `start` to `finish` over `steps` environment
/// steps, then `finish`.
pub(crate) fn linear_anneal((start, finish): (f64, f64), steps: u64, env_steps: u64) -> f64 {
    if steps == 0 {
        return finish;
    }
    let done = (env_steps as f64 / steps as f64).min(1.0);
    start + done * (finish - start)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config() -> QmixConfig {
        crate::config::from_table(
            toml::from_str("env = \"smac:3m\"\nout = \"runs/q\"\ntotal_env_steps = 100\n").unwrap(),
        )
        .unwrap()
    }

    /// pymarl's schedule: 1 at the start, half way at 25,000 of 50,000 steps (0.525), 0.05
    /// from 50,000 on.
    #[test]
    fn epsilon_anneals_linearly_then_stays() {
        let c = config();
        assert_eq!(c.epsilon(0), 1.0);
        assert!((c.epsilon(25_000) - 0.525).abs() < 1e-12);
        assert!((c.epsilon(50_000) - 0.05).abs() < 1e-12);
        assert!((c.epsilon(10_000_000) - 0.05).abs() < 1e-12);
    }

    #[test]
    fn bad_values_are_refused() {
        for bad in [
            QmixConfig {
                buffer_size: 4,
                ..config()
            },
            QmixConfig {
                episodes_per_update: 0,
                ..config()
            },
            QmixConfig {
                lr: f64::NAN,
                ..config()
            },
            QmixConfig {
                epsilon_finish: 1.5,
                ..config()
            },
        ] {
            assert!(bad.validate().is_err(), "{bad:?}");
        }
        config().validate().unwrap();
    }
}
