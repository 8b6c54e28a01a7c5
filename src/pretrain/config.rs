//! [`PretrainConfig`]: every hyperparameter of the offline stage, under the paper's names where
//! it has them, read from TOML (`configs/*.toml`) with `--set` overrides.

use std::collections::BTreeMap;
use std::path::PathBuf;

use madt_data::{BudgetLabels, ParetoRelabel, SamplerConfig, Weighting};
use madt_model::{AdamWConfig, AgentMode, DtConfig};
use madt_safety::{MultiplierConfig, SafetySpec};
use serde::{Deserialize, Serialize};

/// The offline stage's settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PretrainConfig {
    /// Dataset directory (from `so2-madt collect`).
    pub dataset: PathBuf,
    /// Run directory: `checkpoint/`, `metrics.jsonl`, `config.json`, `eval.json`.
    pub out: PathBuf,
    /// One switch that turns a component off (see [`Ablation`]).
    #[serde(default)]
    pub ablation: Ablation,
    /// The safety limit `V_s` of every safety kind of the dataset's env, by name: the STG
    /// tokens are normalised by it and the penalty punishes predicted cost above it.
    pub budget: BTreeMap<String, f32>,
    /// The model (defaults: the `so2_base` preset).
    #[serde(default)]
    pub model: DtConfig,
    /// How windows are labelled and drawn.
    #[serde(default)]
    pub sampler: SamplerSection,
    /// Optimisation.
    #[serde(default)]
    pub train: TrainSection,
    /// The loss terms.
    #[serde(default)]
    pub loss: LossConfig,
    /// Evaluation in the environment after training (and every `every_epochs`).
    #[serde(default)]
    pub eval: EvalSection,
}

/// Components that can be turned off, one switch each.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Ablation {
    /// The full method.
    #[default]
    None,
    /// No STG token (RTG conditioning only).
    NoStg,
    /// No APM: uniform action-loss weights and agents in id order.
    NoApm,
    /// No safety penalty.
    NoPenalty,
    /// MADT: independent agents, RTG + observation + action tokens, behaviour cloning.
    Madt,
}

/// Window labelling and drawing ([`SamplerConfig`] less the sizes, which come from the model
/// and the batch size).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SamplerSection {
    /// Returns-to-go are multiplied by this before they become tokens.
    pub rtg_scale: f32,
    /// What each episode's STG counts down from.
    pub budget_labels: BudgetLabels,
    /// How windows are drawn by random sampling (epochs visit every window once regardless).
    pub weighting: Weighting,
    /// CDT's Pareto relabelling.
    pub relabel: Option<ParetoRelabel>,
}

impl Default for SamplerSection {
    fn default() -> Self {
        Self {
            rtg_scale: 0.05,
            budget_labels: BudgetLabels::Hindsight,
            weighting: Weighting::Uniform,
            relabel: None,
        }
    }
}

/// Optimisation settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainSection {
    /// Passes over the dataset's windows.
    pub epochs: u64,
    /// Windows per step `B`.
    pub batch_size: usize,
    /// Steps per epoch at most (0: every window once).
    pub max_steps_per_epoch: u64,
    /// Peak learning rate.
    pub lr: f64,
    /// Linear warm-up steps.
    pub warmup_steps: u64,
    /// The cosine decays to this fraction of the peak.
    pub min_lr_ratio: f64,
    /// AdamW (decay on matmul weights only, global gradient-norm clipping).
    pub adamw: AdamWConfig,
    /// Seed of the initial weights and of the window order.
    pub seed: u64,
    /// A metrics line every this many steps.
    pub log_every: u64,
}

impl Default for TrainSection {
    fn default() -> Self {
        Self {
            epochs: 10,
            batch_size: 64,
            max_steps_per_epoch: 0,
            lr: 6e-4,
            warmup_steps: 100,
            min_lr_ratio: 0.1,
            adamw: AdamWConfig::default(),
            seed: 0,
            log_every: 10,
        }
    }
}

/// The offline loss: APM-weighted action loss + head regressions + safety penalty.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LossConfig {
    /// Weight each agent-step's action loss by `clip(exp(A / beta), 0, w_max)`.
    pub apm_weights: bool,
    /// Order each window's agents by their APM contributions (one no-grad pass first).
    pub apm_order: bool,
    /// Temperature `beta` of the APM weights, in scaled-return units.
    pub apm_beta: f64,
    /// Bound `w_max` of the APM weights.
    pub apm_w_max: f64,
    /// Coefficient of the Q-head regression.
    pub q_coef: f64,
    /// Coefficient of the value-head regression.
    pub value_coef: f64,
    /// Coefficient of the cost-head regression (targets: cost-to-go / V).
    pub cost_coef: f64,
    /// The safety penalty's multiplier lambda (eq. 4).
    pub penalty: Penalty,
}

impl Default for LossConfig {
    fn default() -> Self {
        Self {
            apm_weights: true,
            apm_order: true,
            apm_beta: 0.1,
            apm_w_max: 5.0,
            q_coef: 0.5,
            value_coef: 0.5,
            cost_coef: 0.5,
            penalty: Penalty::Fixed { lambda: 0.1 },
        }
    }
}

/// The safety penalty's multiplier.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Penalty {
    /// No penalty.
    None,
    /// A fixed lambda for every kind.
    Fixed {
        /// lambda.
        lambda: f64,
    },
    /// One Lagrange multiplier per kind, updated every step on the gap between the
    /// predicted episode cost and the limit.
    Adaptive {
        /// The multiplier's rule and settings.
        multiplier: MultiplierConfig,
    },
}

/// Evaluation settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EvalSection {
    /// Episodes per evaluation (0: none).
    pub episodes: usize,
    /// Environments stepped together.
    pub envs: usize,
    /// The return asked for (unscaled); `None`: the dataset's best episode return.
    pub target_return: Option<f32>,
    /// Sample actions instead of taking the most likely.
    pub sample: bool,
    /// Evaluate after every this many epochs too (0: only at the end).
    pub every_epochs: u64,
    /// Seed of the evaluation episodes.
    pub seed: u64,
}

impl Default for EvalSection {
    fn default() -> Self {
        Self {
            episodes: 100,
            envs: 8,
            target_return: None,
            sample: false,
            every_epochs: 0,
            seed: 1_000_000,
        }
    }
}

impl PretrainConfig {
    /// The config with its ablation switch applied to the settings it stands for.
    pub fn resolved(&self) -> Self {
        let mut c = self.clone();
        match c.ablation {
            Ablation::None => {}
            Ablation::NoStg => c.model.use_stg = false,
            Ablation::NoApm => {
                c.loss.apm_weights = false;
                c.loss.apm_order = false;
            }
            Ablation::NoPenalty => c.loss.penalty = Penalty::None,
            Ablation::Madt => {
                c.model.agent_mode = AgentMode::Independent;
                c.model.use_stg = false;
                c.loss.apm_weights = false;
                c.loss.apm_order = false;
                c.loss.penalty = Penalty::None;
            }
        }
        c
    }

    /// The budget as a spec in the env's safety-kind order; every kind must be given, and
    /// no other.
    pub fn safety_spec(&self, kinds: &[String]) -> anyhow::Result<SafetySpec> {
        let unknown: Vec<&String> = self.budget.keys().filter(|k| !kinds.contains(k)).collect();
        anyhow::ensure!(
            unknown.is_empty(),
            "budget names unknown safety kinds {unknown:?}; the env's are {kinds:?}"
        );
        let limits = kinds
            .iter()
            .map(|k| {
                self.budget.get(k).map(|v| (k.clone(), *v)).ok_or_else(|| {
                    anyhow::anyhow!(
                        "budget has no limit for safety kind `{k}` (add `budget.{k} = V`)"
                    )
                })
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        Ok(SafetySpec::new(limits)?)
    }

    /// The sampler's settings.
    pub fn sampler_config(&self) -> SamplerConfig {
        SamplerConfig {
            context_len: self.model.context_len,
            batch_size: self.train.batch_size,
            rtg_scale: self.sampler.rtg_scale,
            weighting: self.sampler.weighting.clone(),
            relabel: self.sampler.relabel.clone(),
            budget_labels: self.sampler.budget_labels,
        }
    }

    /// Checks what the sub-configs do not check themselves.
    pub fn validate(&self) -> anyhow::Result<()> {
        self.model.validate()?;
        self.train.adamw.validate()?;
        let t = &self.train;
        anyhow::ensure!(t.epochs > 0, "train.epochs must be > 0");
        anyhow::ensure!(t.batch_size > 0, "train.batch_size must be > 0");
        anyhow::ensure!(t.log_every > 0, "train.log_every must be > 0");
        anyhow::ensure!(
            t.lr.is_finite() && t.lr > 0.0 && (0.0..=1.0).contains(&t.min_lr_ratio),
            "train.lr must be > 0 and train.min_lr_ratio in [0, 1]"
        );
        let l = &self.loss;
        for (name, v) in [
            ("loss.q_coef", l.q_coef),
            ("loss.value_coef", l.value_coef),
            ("loss.cost_coef", l.cost_coef),
        ] {
            anyhow::ensure!(v.is_finite() && v >= 0.0, "{name} must be finite and >= 0");
        }
        anyhow::ensure!(
            l.apm_beta.is_finite()
                && l.apm_beta > 0.0
                && l.apm_w_max.is_finite()
                && l.apm_w_max > 0.0,
            "loss.apm_beta and loss.apm_w_max must be finite and > 0"
        );
        match &l.penalty {
            Penalty::Fixed { lambda } => anyhow::ensure!(
                lambda.is_finite() && *lambda >= 0.0,
                "loss.penalty.lambda must be finite and >= 0"
            ),
            Penalty::Adaptive { multiplier } => multiplier.validate()?,
            Penalty::None => {}
        }
        anyhow::ensure!(
            self.eval.episodes == 0 || self.eval.envs > 0,
            "eval.envs must be > 0"
        );
        Ok(())
    }
}
