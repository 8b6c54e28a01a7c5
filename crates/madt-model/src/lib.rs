#![doc = include_str!("../README.md")]
#![warn(missing_docs)]

mod checkpoint;
mod config;
mod decode;
mod dt;
mod error;
mod gaussian;
pub mod kernels;
mod layers;
mod optim;
mod transformer;

pub use checkpoint::{load_checkpoint, save_checkpoint};
pub use config::{ActionKind, AgentMode, DtConfig, DtTask};
pub use decode::{ActionHeads, ActionInput, ActionValues, DtDecoder};
pub use dt::{
    DecisionTransformer, DtInput, DtOutput, DtPolicyOutput, decision_transformer, masked_logits,
    reinitialise, reinitialise_with,
};
pub use error::{ModelError, Result};
pub use gaussian::{gaussian_entropy, gaussian_kl, gaussian_log_prob};
pub use layers::{Kernels, LayerNorm, forward_linear, layer_norm, linear};
pub use optim::{AdamW, AdamWConfig, FlatAdamW, LrSchedule, StepStats, named_params};
pub use transformer::{Block, Transformer, block, transformer};

/// This crate's version, as checkpoints record it.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");
