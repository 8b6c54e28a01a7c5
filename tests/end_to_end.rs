//! The root package's end-to-end tests of the library and the binary, one module per file
//! beside this one, built as one test binary: each file was its own, and each of those linked
//! the whole crate graph and compiled the trainers' generic code again (about 150 s of CPU on
//! the project's 2-core machine, for nothing the tests need). The `cli_*` files, which only
//! run the binary, stay binaries of their own (`cli_env` is rebuilt with the `mujoco`
//! feature). Cargo.toml lists the targets (`autotests = false`).

mod common;
mod games;

mod bc;
mod bcq;
mod checkpoint_policy;
mod coma;
mod configs;
mod crash_resume;
mod custom_env;
mod fuzz_regressions;
mod maddpg;
mod mappo;
mod online;
mod pipeline;
mod pretrain;
mod qmix;
