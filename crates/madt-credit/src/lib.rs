#![doc = include_str!("../README.md")]
#![warn(missing_docs)]

mod apm;
mod error;
mod order;

pub use apm::{
    ContributionTracker, JointLayout, advantage, alpha, alpha_last_step, contributions,
    loss_weights,
};
pub use error::{ApmError, CreditError, Result};
pub use order::AgentOrder;

/// This crate's version, as checkpoints record it.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");
