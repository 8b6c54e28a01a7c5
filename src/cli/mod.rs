//! The `so2-madt` command line: argument types and the commands behind them, so the binary
//! stays a thin `main` and every command is testable as a function.

mod stg;

use clap::{Parser, Subcommand};

pub use stg::StgArgs;

/// so2-madt: safe offline-to-online multi-agent RL with Decision Transformers.
#[derive(Debug, Parser)]
#[command(name = "so2-madt", version, about, long_about = None)]
pub struct Cli {
    /// The command to run.
    #[command(subcommand)]
    pub command: Command,
}

/// The commands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Safety-To-Go of a recorded trajectory of violations: STG_t = V - sum_{k<t} c_k per kind.
    Stg(StgArgs),
}

/// Runs a parsed command line, writing its report to `out`.
pub fn run(cli: Cli, out: &mut dyn std::io::Write) -> anyhow::Result<()> {
    match cli.command {
        Command::Stg(args) => stg::run(&args, out),
    }
}
