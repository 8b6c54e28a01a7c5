#![doc = include_str!("../README.md")]
#![warn(missing_docs)]

mod error;
mod multiplier;
mod overrun;
mod penalty;
mod spec;
mod stg;

pub use error::{Result, SafetyError};
pub use multiplier::{LagrangeMultiplier, MultiplierConfig, MultiplierRule, in_budget_units};
pub use overrun::overrun;
pub use penalty::SafetyPenalty;
pub use spec::{SafetyKind, SafetySpec};
pub use stg::{Stg, StgSequence, relabel};

/// This crate's version, as checkpoints record it.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");
