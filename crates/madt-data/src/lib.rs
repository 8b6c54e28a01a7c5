#![doc = include_str!("../README.md")]
#![warn(missing_docs)]

mod episode;
mod error;

pub use episode::{Episode, EpisodeActions, EpisodeDims};
pub use error::{DataError, Result};
