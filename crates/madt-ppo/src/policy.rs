//! [`Actor`] and [`Critic`]: what PPO needs from a policy and a value function.
//!
//! The SO2-MADT Decision Transformer, an MLP MAPPO agent and any user policy implement these;
//! rollout collection and the PPO update are written against them only.

use candle_core::Tensor;

use crate::Result;

/// How an actor picks actions.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ActionMode {
    /// Draw from the policy distribution (exploration during rollouts).
    Sample,
    /// The most likely action (categorical argmax, Gaussian mean): evaluation.
    Greedy,
}

/// The observations of a batch of agent decisions.
#[derive(Debug, Clone, Copy)]
pub struct PolicyBatch<'a> {
    /// `[B, N, obs_dim]` f32 observations.
    pub obs: &'a Tensor,
    /// `[B, N, n_actions]` availability (nonzero = available) for discrete actors; `None` for
    /// continuous ones. Unavailable actions must get probability exactly 0.
    pub avail: Option<&'a Tensor>,
}

/// Actions an actor chose, with their log-probabilities.
#[derive(Debug, Clone)]
pub struct Acted {
    /// `[B, N]` u32 indices (discrete) or `[B, N, act_dim]` f32 (continuous).
    pub actions: Tensor,
    /// `[B, N]` log-probability of each agent's action under the acting policy.
    pub log_probs: Tensor,
}

/// Log-probabilities and entropies of given actions under the current parameters.
#[derive(Debug, Clone)]
pub struct Evaluated {
    /// `[B, N]`, differentiable with respect to the actor's parameters.
    pub log_probs: Tensor,
    /// `[B, N]`, differentiable with respect to the actor's parameters.
    pub entropy: Tensor,
}

/// A stochastic multi-agent policy.
pub trait Actor {
    /// Chooses actions for a batch. `rng` drives every random draw, so the same seed gives
    /// the same actions.
    fn act(
        &self,
        batch: &PolicyBatch<'_>,
        mode: ActionMode,
        rng: &mut dyn rand::RngCore,
    ) -> Result<Acted>;

    /// Log-probabilities and entropies of `actions` (shaped as in [`Acted::actions`]).
    fn evaluate(&self, batch: &PolicyBatch<'_>, actions: &Tensor) -> Result<Evaluated>;
}

/// A (centralised) value function.
pub trait Critic {
    /// `[B]` values of `[B, input_dim]` inputs (for MAPPO the global state; for SO2-MADT the
    /// state with its STG).
    fn values(&self, input: &Tensor) -> Result<Tensor>;
}
