#![doc = include_str!("../README.md")]
#![warn(missing_docs)]

mod buffers;
mod env;
mod error;
pub mod seed;
mod spec;
mod vec_env;

pub use buffers::{EpisodeStats, StepBuffers, StepInfo};
pub use env::{Actions, MultiAgentEnv, check_continuous_actions, check_discrete_actions};
pub use error::{EnvError, Result};
pub use spec::{ActionSpace, EnvSpec};
pub use vec_env::VecEnv;
