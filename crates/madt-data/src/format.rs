//! The on-disk format: a directory with `manifest.json` and `episodes-NNNNN.safetensors` shards.
//!
//! Each shard holds its episodes' arrays concatenated along time:
//!
//! | tensor | dtype | shape |
//! | --- | --- | --- |
//! | `obs` | f32 | `[T, N, obs_dim]` |
//! | `state` | f32 | `[T, state_dim]` |
//! | `actions` | u32 (discrete) / f32 (continuous) | `[T, N]` / `[T, action_dim]` |
//! | `avail` | u8 | `[T, N, n_actions]` (discrete only) |
//! | `reward` | f32 | `[T]` |
//! | `violations` | f32 | `[T, S]` |
//! | `terminated`, `truncated` | u8 | `[T]` |
//! | `won` | u8 | `[E]` |
//! | `episode_offsets` | u64 | `[E + 1]`, from 0 to `T`, strictly increasing |
//!
//! The manifest names every shard with its episode and step counts and SHA-256; readers check
//! all of it before trusting a byte.

use madt_envs::EnvSpec;
use serde::{Deserialize, Serialize};

use crate::EpisodeDims;

/// Version of this layout; readers refuse any other.
pub const SCHEMA_VERSION: u32 = 1;
/// Name of the manifest file in a dataset directory.
pub const MANIFEST: &str = "manifest.json";

/// File name of shard `index`.
pub fn shard_name(index: usize) -> String {
    format!("episodes-{index:05}.safetensors")
}

/// One shard as the manifest lists it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ShardInfo {
    /// File name inside the dataset directory.
    pub file: String,
    /// Episodes in the shard.
    pub episodes: usize,
    /// Steps in the shard.
    pub steps: usize,
    /// SHA-256 of the whole file, lowercase hex.
    pub sha256: String,
}

/// What the behaviour data measured, so the quality label can be checked against it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct Measured {
    /// Mean episode return.
    pub return_mean: f64,
    /// Fraction of episodes won.
    pub win_rate: f64,
    /// Mean episode length.
    pub length_mean: f64,
    /// Mean episode cost per safety kind, in `EnvSpec::safety_kinds` order.
    pub cost_mean: Vec<f64>,
}

/// Who produced the data: the behaviour policy and its parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Behaviour {
    /// Policy name, e.g. `heuristic`.
    pub policy: String,
    /// Its parameters (epsilon, mixture weights, checkpoint path ...).
    pub params: serde_json::Value,
}

/// `manifest.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// [`SCHEMA_VERSION`] of the writer.
    pub schema_version: u32,
    /// Environment id, e.g. `smac:2s3z`.
    pub env_id: String,
    /// The environment's spec.
    pub env_spec: EnvSpec,
    /// Array sizes.
    pub dims: EpisodeDims,
    /// Quality label: `poor`, `medium`, `good`, `mixed`, or a user's own.
    pub quality: String,
    /// The behaviour policy.
    pub behaviour: Behaviour,
    /// Base seed of the collection.
    pub seed: u64,
    /// Episodes in all shards.
    pub episodes: usize,
    /// Steps in all shards.
    pub steps: usize,
    /// What the data measured.
    pub measured: Measured,
    /// The shards, in order.
    pub shards: Vec<ShardInfo>,
}
