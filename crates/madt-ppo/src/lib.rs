#![doc = include_str!("../README.md")]
#![warn(missing_docs)]

mod entropy;
mod error;
mod gae;
mod loss;
mod policy;
mod rollout;

pub use entropy::EntropyCoefficient;
pub use error::{PpoError, Result};
pub use gae::{Segment, gae, normalise};
pub use loss::{approx_kl, clipped_surrogate, clipped_value_loss};
pub use policy::{Acted, ActionMode, Actor, Critic, Evaluated, PolicyBatch};
pub use rollout::{Rollout, RolloutDims, ValueNorm, lagrangian_advantages};
