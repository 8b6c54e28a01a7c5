//! Behaviour cloning's config: the dataset, the actors' shape and the supervised schedule.

use std::collections::BTreeMap;
use std::path::PathBuf;

use serde::{Deserialize, Serialize};

/// `so2-madt pretrain --algo bc --config FILE` (configs/bc-2s3z.toml).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BcConfig {
    /// Dataset directory (from `so2-madt collect`).
    pub dataset: PathBuf,
    /// Run directory: `config.json`, `metrics.jsonl`, `checkpoint/`.
    pub out: PathBuf,
    /// Seeds the actors' weights and the minibatches' order.
    #[serde(default)]
    pub seed: u64,
    /// Width of the actors' MLP trunks (MAPPO's actor network).
    #[serde(default = "default_hidden")]
    pub hidden: usize,
    /// One actor for every agent (its one-hot id in the input), or one per agent.
    #[serde(default = "default_true")]
    pub share_actor: bool,
    /// Passes over the dataset.
    #[serde(default = "default_epochs")]
    pub epochs: usize,
    /// Steps of the dataset per minibatch (each step gives a row per agent).
    #[serde(default = "default_batch")]
    pub batch_size: usize,
    /// AdamW's learning rate.
    #[serde(default = "default_lr")]
    pub lr: f64,
    /// Global gradient norm clip.
    #[serde(default = "default_grad_norm")]
    pub max_grad_norm: f64,
    /// Greedy evaluation after training.
    #[serde(default)]
    pub eval: BcEvalSection,
    /// Episode-cost budgets the evaluation judges episodes against, per safety kind (the
    /// cloned actors are conditioned on none; kinds left out have no budget).
    #[serde(default)]
    pub budget: BTreeMap<String, f32>,
}

/// The greedy episodes a cloned policy is judged by after training.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BcEvalSection {
    /// Episodes (0: none).
    pub episodes: usize,
    /// Seed of the episodes.
    pub seed: u64,
}

impl Default for BcEvalSection {
    fn default() -> Self {
        Self {
            episodes: 100,
            seed: 1_000_000,
        }
    }
}

fn default_hidden() -> usize {
    64
}
fn default_true() -> bool {
    true
}
fn default_epochs() -> usize {
    10
}
fn default_batch() -> usize {
    256
}
fn default_lr() -> f64 {
    1e-3
}
fn default_grad_norm() -> f64 {
    1.0
}

impl BcConfig {
    /// Checks the values a run cannot start with, before it writes anything.
    pub fn validate(&self) -> anyhow::Result<()> {
        anyhow::ensure!(
            self.hidden > 0 && self.epochs > 0 && self.batch_size > 0,
            "hidden, epochs and batch_size must be > 0"
        );
        anyhow::ensure!(
            self.lr > 0.0 && self.lr.is_finite(),
            "lr must be > 0, got {}",
            self.lr
        );
        anyhow::ensure!(
            self.max_grad_norm > 0.0 && self.max_grad_norm.is_finite(),
            "max_grad_norm must be > 0, got {}",
            self.max_grad_norm
        );
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_defaults_need_only_the_dataset_and_the_run_directory() {
        let c: BcConfig =
            crate::config::from_table(toml::from_str("dataset = \"d\"\nout = \"o\"").unwrap())
                .unwrap();
        assert_eq!((c.hidden, c.epochs, c.batch_size), (64, 10, 256));
        c.validate().unwrap();
        for bad in [
            BcConfig {
                lr: 0.0,
                ..c.clone()
            },
            BcConfig {
                batch_size: 0,
                ..c.clone()
            },
            BcConfig {
                max_grad_norm: f64::NAN,
                ..c.clone()
            },
        ] {
            assert!(bad.validate().is_err(), "{bad:?}");
        }
    }
}
