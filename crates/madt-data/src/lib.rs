#![doc = include_str!("../README.md")]
#![warn(missing_docs)]

mod episode;
mod error;
pub mod format;
pub mod npz;
mod reader;
mod record;
mod sampler;
mod stats;
mod writer;

pub use episode::{Episode, EpisodeActions, EpisodeDims};
pub use error::{DataError, Result};
pub use format::{Behaviour, Manifest, Measured, ShardInfo};
pub use reader::{Columns, Dataset, EpisodeRange, read_manifest};
pub use record::{ActionsMut, BehaviourPolicy, record};
pub use sampler::{
    Batch, BudgetLabels, ParetoRelabel, Relabelled, SamplerConfig, Weighting, WindowSampler,
};
pub use stats::{DatasetStats, Summary};
pub use writer::{DatasetHeader, DatasetWriter, write_atomically};

/// This crate's version, as checkpoints record it.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");
