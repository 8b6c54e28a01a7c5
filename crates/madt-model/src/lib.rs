#![doc = include_str!("../README.md")]
#![warn(missing_docs)]

mod config;
mod error;
pub mod kernels;
mod layers;
mod transformer;

pub use config::{AgentMode, DtConfig};
pub use error::{ModelError, Result};
pub use layers::{Kernels, LayerNorm, layer_norm, linear};
pub use transformer::{Block, Transformer, block, transformer};
