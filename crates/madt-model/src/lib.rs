#![doc = include_str!("../README.md")]
#![warn(missing_docs)]

mod config;
mod error;

pub use config::{AgentMode, DtConfig};
pub use error::{ModelError, Result};
