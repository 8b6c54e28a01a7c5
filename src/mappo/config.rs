//! MAPPO's settings, under the names of the MAPPO paper (Yu et al., 2022).

use std::collections::BTreeMap;
use std::path::PathBuf;

use madt_safety::MultiplierConfig;
use serde::{Deserialize, Serialize};

/// MAPPO's settings (the defaults are the MAPPO paper's SMAC values where CPU allows).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MappoConfig {
    /// Environment id.
    pub env: String,
    /// Run directory: `config.json`, `metrics.jsonl`, `checkpoint/`.
    pub out: PathBuf,
    /// Seed of the weights, the episodes and the sampled actions.
    #[serde(default)]
    pub seed: u64,
    /// Environment steps to train for (summed over environments).
    pub total_env_steps: u64,
    /// Environments rolled out together.
    #[serde(default = "default_envs")]
    pub envs: usize,
    /// Steps per environment per rollout.
    #[serde(default = "default_rollout")]
    pub rollout_steps: usize,
    /// Hidden width of the actor and critic MLPs.
    #[serde(default = "default_hidden")]
    pub hidden: usize,
    /// rMAPPO: the actor and the critics recurrent (`Dense -> ReLU -> GRU -> Dense -> ReLU ->
    /// Dense`, all `hidden` wide), trained on chunks of the rollout. `None`: MLPs.
    #[serde(default)]
    pub recurrent: Option<RecurrentSection>,
    /// One actor for every agent, its input the observation and the agent's one-hot id
    /// (MAPPO's parameter sharing; HARL's `share_param = true`), or one actor per agent
    /// (`false`: heterogeneous agents, as HAPPO and HARL's multi-agent MuJoCo recipes have
    /// them). Actors of their own need MLP networks (no `[recurrent]`).
    #[serde(default = "default_true")]
    pub share_actor: bool,
    /// HAPPO (Kuba et al., 2022, as HARL implements it): the actors are updated one after
    /// another in a random order each iteration, each for `ppo.epochs` epochs on its own
    /// agent's rows, its advantages weighted by the ratio product of the agents updated
    /// before it (`madt_ppo::sequential_weights`); the critics then take their own
    /// `ppo.epochs`. `false`: every actor steps on every minibatch together (MAPPO). Needs
    /// `share_actor = false` and MLP networks.
    #[serde(default)]
    pub sequential_update: bool,
    /// PPO's hyperparameters.
    #[serde(default)]
    pub ppo: PpoSection,
    /// With a cost constraint (MAPPO-L): the episode-cost budget per safety kind `d_k`.
    #[serde(default)]
    pub lagrangian: Option<LagrangianSection>,
    /// Greedy evaluation.
    #[serde(default)]
    pub eval: OnlineEvalSection,
}

fn default_envs() -> usize {
    8
}
fn default_rollout() -> usize {
    100
}
fn default_hidden() -> usize {
    64
}
fn default_true() -> bool {
    true
}

/// PPO's hyperparameters, under the names of the MAPPO paper.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PpoSection {
    /// Discount `gamma`.
    pub gamma: f32,
    /// GAE's `lambda`.
    pub gae_lambda: f32,
    /// Surrogate clip `epsilon`.
    pub clip: f64,
    /// Value clip.
    pub value_clip: f64,
    /// Entropy bonus coefficient (the starting value with `entropy_target`).
    pub entropy_coef: f64,
    /// Keep the policy's entropy from falling below this many nats (mean over the agent-steps
    /// that have more than one available action, so that dead agents do not dilute it) by
    /// raising the entropy coefficient after each rollout ([`madt_ppo::EntropyCoefficient`]:
    /// `coef *= exp(entropy_coef_lr * (target - entropy))` within `[entropy_coef, 1]`).
    /// `None`: the coefficient stays `entropy_coef`.
    pub entropy_target: Option<f64>,
    /// The rate of `entropy_target`'s rule.
    pub entropy_coef_lr: f64,
    /// PPO epochs per rollout.
    pub epochs: usize,
    /// Minibatches per epoch.
    pub minibatches: usize,
    /// Actor learning rate.
    pub actor_lr: f64,
    /// Critic learning rate.
    pub critic_lr: f64,
    /// Global gradient-norm clip of each network.
    pub max_grad_norm: f64,
    /// Stop an update early once the approximate KL, measured on each minibatch before its
    /// step, exceeds this: that minibatch trains the critics but not the actor.
    pub target_kl: Option<f64>,
    /// Train on rewards divided by the running standard deviation of the discounted return
    /// (`madt_ppo::RewardScale`: Gymnasium's `NormalizeReward`, as CleanRL's PPO on MuJoCo
    /// uses it, the return cut at terminations only), clipped to +-10. Returns and costs are
    /// reported unscaled.
    pub reward_scaling: bool,
    /// Feed the actor and the critics normalised inputs: each feature of the agents' joint
    /// observation and of the state shifted by its running mean and divided by its running
    /// standard deviation, clipped to +-10 (`madt_ppo::ObsNorm`: Gymnasium's
    /// `NormalizeObservation`, the other half of CleanRL's PPO recipe for MuJoCo). The
    /// statistics take every rollout step's observations and stay fixed during evaluation;
    /// the checkpoint's trainer state keeps them (the bootstrap's next states are normalised
    /// by them as they stand, without being folded in, as SB3's `VecNormalize` does).
    pub normalise_observations: bool,
}

impl Default for PpoSection {
    fn default() -> Self {
        Self {
            gamma: 0.99,
            gae_lambda: 0.95,
            clip: 0.2,
            value_clip: 0.2,
            entropy_coef: 0.05,
            entropy_target: None,
            entropy_coef_lr: 0.5,
            epochs: 5,
            minibatches: 1,
            actor_lr: 5e-4,
            critic_lr: 5e-4,
            max_grad_norm: 10.0,
            target_kl: None,
            reward_scaling: false,
            normalise_observations: false,
        }
    }
}

/// rMAPPO's recurrence.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RecurrentSection {
    /// Steps per training sequence (MAPPO's `data_chunk_length`): the update cuts the rollout
    /// into sequences this long, each starting from the state recorded while acting, and
    /// backpropagates through each; `ppo.minibatches` splits the sequences. `rollout_steps`
    /// backpropagates through the whole rollout (JaxMARL's choice). Must divide
    /// `rollout_steps`.
    pub chunk_length: usize,
}

impl Default for RecurrentSection {
    fn default() -> Self {
        Self { chunk_length: 10 }
    }
}

/// MAPPO-L's constraint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LagrangianSection {
    /// Episode-cost budget per constrained safety kind (others are unconstrained).
    pub budget: BTreeMap<String, f32>,
    /// Each multiplier follows the gap between the mean episode cost and `bound_scale *
    /// budget`, as fine-tuning's does: at 1 the mean settles at the budget, so about half the
    /// measurements sit above it; below 1 it aims under the budget. Whether an episode counts
    /// as within budget is judged against the budget itself.
    #[serde(default = "default_bound_scale")]
    pub bound_scale: f64,
    /// The multipliers' rule.
    #[serde(default = "default_multiplier")]
    pub multiplier: MultiplierConfig,
}

fn default_bound_scale() -> f64 {
    1.0
}

fn default_multiplier() -> MultiplierConfig {
    MultiplierConfig::gradient_ascent(0.0, 0.05)
}

/// Greedy evaluation during training.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OnlineEvalSection {
    /// Evaluate every this many environment steps (and at the end).
    pub every_steps: u64,
    /// Episodes per evaluation.
    pub episodes: usize,
}

impl Default for OnlineEvalSection {
    fn default() -> Self {
        Self {
            every_steps: 50_000,
            episodes: 32,
        }
    }
}

impl MappoConfig {
    /// Checks the values a run cannot start with, before it writes anything.
    pub fn validate(&self) -> anyhow::Result<()> {
        let p = &self.ppo;
        let unit = |x: f32| (0.0..=1.0).contains(&x);
        anyhow::ensure!(
            self.envs > 0 && self.rollout_steps > 0 && self.hidden > 0,
            "envs, rollout_steps and hidden must be > 0"
        );
        let steps = self
            .envs
            .checked_mul(self.rollout_steps)
            .ok_or_else(|| anyhow::anyhow!("envs * rollout_steps overflows"))?;
        anyhow::ensure!(
            p.epochs > 0 && p.minibatches > 0 && p.minibatches <= steps,
            "ppo.epochs must be > 0 and ppo.minibatches in 1..=envs * rollout_steps ({steps})"
        );
        anyhow::ensure!(
            !(self.sequential_update && self.share_actor),
            "sequential_update (HAPPO) needs share_actor = false: it updates each agent's own \
             actor in turn"
        );
        anyhow::ensure!(
            self.recurrent.is_none() || (self.share_actor && !self.sequential_update),
            "[recurrent] needs share_actor = true and sequential_update = false: actors of \
             their own and HAPPO's sequential update are implemented for MLP networks"
        );
        if let Some(r) = &self.recurrent {
            let l = r.chunk_length;
            anyhow::ensure!(
                l > 0 && self.rollout_steps.is_multiple_of(l),
                "recurrent.chunk_length = {l} must divide rollout_steps = {}",
                self.rollout_steps
            );
            let sequences = steps / l;
            anyhow::ensure!(
                p.minibatches <= sequences,
                "ppo.minibatches = {} with recurrent.chunk_length = {l}: only {sequences} \
                 sequences to split",
                p.minibatches
            );
        }
        let positive = |x: f64| x.is_finite() && x > 0.0;
        anyhow::ensure!(
            positive(p.clip)
                && positive(p.value_clip)
                && positive(p.actor_lr)
                && positive(p.critic_lr),
            "ppo.clip, ppo.value_clip, ppo.actor_lr and ppo.critic_lr must be finite and > 0"
        );
        anyhow::ensure!(
            unit(p.gamma) && unit(p.gae_lambda),
            "ppo.gamma and ppo.gae_lambda must be in [0, 1]"
        );
        anyhow::ensure!(
            positive(p.max_grad_norm) && p.target_kl.is_none_or(positive),
            "ppo.max_grad_norm and ppo.target_kl must be finite and > 0"
        );
        let budgets = self.lagrangian.iter().flat_map(|l| l.budget.iter());
        if let Some((k, v)) = budgets
            .into_iter()
            .find(|(_, v)| !(v.is_finite() && **v >= 0.0))
        {
            anyhow::bail!("lagrangian.budget.{k} = {v}: a budget must be finite and >= 0");
        }
        if let Some(l) = &self.lagrangian {
            anyhow::ensure!(
                positive(l.bound_scale),
                "lagrangian.bound_scale must be finite and > 0, got {}",
                l.bound_scale
            );
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(extra: &str) -> MappoConfig {
        let text = format!("env = \"smac:3m\"\nout = \"unused\"\ntotal_env_steps = 1\n{extra}");
        crate::config::from_table(toml::from_str(&text).unwrap()).unwrap()
    }

    #[test]
    fn actors_of_their_own_and_happo_need_mlps() {
        assert!(config("").share_actor && !config("").sequential_update);
        let happo = "share_actor = false\nsequential_update = true\n";
        for actors in ["share_actor = false\n", happo] {
            assert!(config(actors).validate().is_ok());
            let e = config(&format!("{actors}[recurrent]\n"))
                .validate()
                .unwrap_err();
            assert!(e.to_string().contains("MLP"), "{e}");
        }
        // A shared actor reads its agents' ids off their rows' order: it cannot take one
        // agent's rows alone.
        let e = config("sequential_update = true\n").validate().unwrap_err();
        assert!(e.to_string().contains("share_actor = false"), "{e}");
    }
}
