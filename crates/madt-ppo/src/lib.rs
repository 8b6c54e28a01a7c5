#![doc = include_str!("../README.md")]
#![warn(missing_docs)]

pub mod categorical;
mod collective;
mod entropy;
mod error;
mod gae;
pub mod gaussian;
mod loss;
mod moments;
mod obs_norm;
mod policy;
mod reward_scale;
mod rollout;
mod sequential;

pub use collective::{Alone, Collective, share_of};
pub use entropy::EntropyCoefficient;
pub use error::{PpoError, Result};
pub use gae::{Segment, gae, normalise, normalise_across};
pub use loss::{
    approx_kl, approx_kl_of, clipped_surrogate, clipped_surrogate_grad, clipped_value_loss,
    clipped_value_loss_grad,
};
pub use obs_norm::ObsNorm;
pub use policy::{Acted, ActionMode, Actor, Critic, Evaluated, PolicyBatch};
pub use reward_scale::RewardScale;
pub use rollout::{
    Rollout, RolloutDims, Share, SharedMinibatch, ValueNorm, constrained_advantages,
    constrained_advantages_across, lagrangian_advantages,
};
pub use sequential::{sequential_weights, update_order};

/// This crate's version, as checkpoints record it.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");
