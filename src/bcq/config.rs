//! BCQ-MA's config: the dataset, the behaviour model (BC's actor and schedule), the filter's
//! threshold and QMIX's networks and TD step, under the names of Fujimoto et al.'s discrete
//! BCQ (`threshold`) and pymarl (the rest).

use std::collections::BTreeMap;
use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::bc::BcEvalSection;

/// `so2-madt pretrain --algo bcq-ma --config FILE` (configs/bcq-2s3z.toml).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BcqConfig {
    /// Dataset directory (from `so2-madt collect`).
    pub dataset: PathBuf,
    /// Run directory: `config.json`, `metrics.jsonl`, `checkpoint/`.
    pub out: PathBuf,
    /// Seeds the networks' weights, the behaviour model's minibatches and the replay's.
    #[serde(default)]
    pub seed: u64,
    /// The generative model of the data's actions: BC's shared MLP actor.
    #[serde(default)]
    pub behaviour: BehaviourSection,
    /// An action is allowed where the behaviour model's probability of it is more than
    /// `threshold` times that of the agent's likeliest action (discrete BCQ's `tau`).
    #[serde(default = "default_threshold")]
    pub threshold: f32,
    /// Width of the agents' recurrent Q network.
    #[serde(default = "default_hidden")]
    pub rnn_hidden_dim: usize,
    /// Width of the mixer's hidden layer.
    #[serde(default = "default_mixing_embed")]
    pub mixing_embed_dim: usize,
    /// Hidden width of the mixer's hypernetworks.
    #[serde(default = "default_hypernet_embed")]
    pub hypernet_embed: usize,
    /// Gradient steps of the Q networks.
    #[serde(default = "default_gradient_steps")]
    pub gradient_steps: u64,
    /// Episodes per gradient step.
    #[serde(default = "default_batch")]
    pub batch_size: usize,
    /// Discount.
    #[serde(default = "default_gamma")]
    pub gamma: f32,
    /// Adam's rate for the agents' network and the mixer.
    #[serde(default = "default_lr")]
    pub lr: f64,
    /// Global gradient-norm clip.
    #[serde(default = "default_grad_norm_clip")]
    pub grad_norm_clip: f64,
    /// Gradient steps between copies of the networks into their targets.
    #[serde(default = "default_target_update")]
    pub target_update_interval: u64,
    /// The target's action is the online network's greedy allowed one.
    #[serde(default = "default_true")]
    pub double_q: bool,
    /// Gradient steps between the `train` lines of `metrics.jsonl`.
    #[serde(default = "default_log_every")]
    pub log_every_steps: u64,
    /// Greedy evaluation after training.
    #[serde(default)]
    pub eval: BcEvalSection,
    /// Episode-cost budgets the evaluation judges episodes against, per safety kind.
    #[serde(default)]
    pub budget: BTreeMap<String, f32>,
}

/// The behaviour model: BC's actor and schedule (`so2-madt pretrain --algo bc`'s keys).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BehaviourSection {
    /// Width of the actor's MLP.
    pub hidden: usize,
    /// Passes over the dataset.
    pub epochs: usize,
    /// Dataset steps per minibatch.
    pub batch_size: usize,
    /// AdamW's rate.
    pub lr: f64,
    /// Global gradient-norm clip.
    pub max_grad_norm: f64,
}

impl Default for BehaviourSection {
    fn default() -> Self {
        Self {
            hidden: 64,
            epochs: 10,
            batch_size: 256,
            lr: 1e-3,
            max_grad_norm: 1.0,
        }
    }
}

fn default_threshold() -> f32 {
    0.3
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
fn default_gradient_steps() -> u64 {
    2000
}
fn default_batch() -> usize {
    32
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
fn default_target_update() -> u64 {
    200
}
fn default_true() -> bool {
    true
}
fn default_log_every() -> u64 {
    100
}

impl BcqConfig {
    /// Checks the values a run cannot start with, before it writes anything.
    pub fn validate(&self) -> anyhow::Result<()> {
        let b = &self.behaviour;
        anyhow::ensure!(
            b.hidden > 0 && b.epochs > 0 && b.batch_size > 0 && self.gradient_steps > 0,
            "behaviour.hidden, behaviour.epochs, behaviour.batch_size and gradient_steps must be \
             > 0"
        );
        anyhow::ensure!(
            self.rnn_hidden_dim > 0
                && self.mixing_embed_dim > 0
                && self.hypernet_embed > 0
                && self.batch_size > 0
                && self.target_update_interval > 0
                && self.log_every_steps > 0,
            "rnn_hidden_dim, mixing_embed_dim, hypernet_embed, batch_size, \
             target_update_interval and log_every_steps must be > 0"
        );
        let positive = |x: f64| x.is_finite() && x > 0.0;
        anyhow::ensure!(
            positive(self.lr)
                && positive(self.grad_norm_clip)
                && positive(b.lr)
                && positive(b.max_grad_norm),
            "lr, grad_norm_clip, behaviour.lr and behaviour.max_grad_norm must be finite and > 0"
        );
        anyhow::ensure!(
            (0.0..1.0).contains(&self.threshold),
            "threshold must be in [0, 1): at 1 or more only the likeliest action would be allowed \
             (behaviour cloning, not Q-learning)"
        );
        anyhow::ensure!((0.0..=1.0).contains(&self.gamma), "gamma must be in [0, 1]");
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config() -> BcqConfig {
        crate::config::from_table(toml::from_str("dataset = \"d\"\nout = \"o\"\n").unwrap())
            .unwrap()
    }

    #[test]
    fn bad_values_are_refused() {
        config().validate().unwrap();
        let behaviour = BehaviourSection {
            max_grad_norm: f64::NAN,
            ..BehaviourSection::default()
        };
        for bad in [
            BcqConfig {
                threshold: 1.0,
                ..config()
            },
            BcqConfig {
                gradient_steps: 0,
                ..config()
            },
            BcqConfig {
                behaviour,
                ..config()
            },
            BcqConfig {
                gamma: 1.5,
                ..config()
            },
        ] {
            assert!(bad.validate().is_err(), "{bad:?}");
        }
    }
}
