//! # so2-madt
//!
//! Safe offline-to-online multi-agent reinforcement learning with Decision Transformers: the
//! pipelines and the `so2-madt` command line over the workspace's crates, which are re-exported
//! here so one dependency gives the whole toolkit.
//!
//! | crate | what it holds |
//! | --- | --- |
//! | [`envs`] | `MultiAgentEnv`, spaces, the threaded `VecEnv` |
//! | [`data`] | offline episodes and datasets |
//! | [`safety`] | Safety-To-Go, the safety penalty, Lagrange multipliers |
//! | [`model`] | the multi-agent Decision Transformer |
//! | [`credit`] | the Agent Prioritization Module |
//! | [`ppo`] | the online stage's PPO over `Actor`/`Critic` |
//!
//! The trainers split their work into many small parallel ops on the rayon pool. Called from
//! a thread outside the pool, each op is handed to a worker while the caller sleeps; called
//! from a worker, the ops fork and join in place. The `so2-madt` binary runs its command on
//! a worker (`rayon::scope(|_| ...)`), and so should a program that calls the trainers in a
//! loop of its own: the same results either way, the speed of `so2-madt bench train` only on
//! a worker.

pub use madt_credit as credit;
pub use madt_data as data;
pub use madt_envs as envs;
pub use madt_model as model;
pub use madt_ppo as ppo;
pub use madt_safety as safety;

pub mod bc;
pub mod bcq;
pub mod cli;
pub mod collect;
pub mod coma;
pub mod config;
pub mod distributed;
pub mod env_factory;
pub mod evaluate;
pub mod finetune;
pub mod maddpg;
pub mod mappo;
pub mod pipeline;
pub mod policy;
pub mod pretrain;
pub mod qmix;
pub mod report;
pub mod run_dir;
pub mod stats;
