#![doc = include_str!("../README.md")]
#![warn(missing_docs)]

mod buffers;
mod checker;
mod env;
mod error;
mod global_obs;
pub mod mamujoco;
mod registry;
pub mod seed;
pub mod smac;
mod spec;
mod vec_env;

pub use buffers::{EpisodeStats, StepBuffers, StepInfo};
pub use checker::{CheckReport, check_env};
pub use env::{
    Actions, MultiAgentEnv, check_continuous_actions, check_discrete_actions, random_box_actions,
    random_valid_actions,
};
pub use error::{EnvError, Result};
pub use global_obs::{GLOBAL_SUFFIX, GlobalObservation};
pub use registry::{env_ids, make_env, make_vec_env};
pub use spec::{ActionSpace, EnvSpec};
pub use vec_env::{Journal, VecEnv, VecEnvState, fingerprint};

/// This crate's version, as checkpoints record it.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");
