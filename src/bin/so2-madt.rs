//! The `so2-madt` binary.

use clap::Parser;

// candle allocates a fresh buffer for every op; glibc returns large ones to the kernel and
// takes page faults to get them back, which costs a quarter of a small model's training step.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;
use so2_madt::cli::{Cli, run};

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let mut stdout = std::io::stdout().lock();
    match run(cli, &mut stdout) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
