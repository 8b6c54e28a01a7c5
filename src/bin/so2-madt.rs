//! The `so2-madt` binary.

use clap::Parser;

// candle allocates a fresh buffer for every op; glibc returns large ones to the kernel and
// takes page faults to get them back, which costs a quarter of a small model's training step.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;
use so2_madt::cli::{Cli, run};

fn main() -> std::process::ExitCode {
    // candle 0.11 runs its element-wise ops on a pool of its own whose workers spin after
    // each op, beside the rayon pool that the fused kernels and GEMMs use: on few cores the
    // spinning takes their time (`bench transformer`'s step at T 120, D 32 ran 15-25 % faster
    // without it, the same at T 60, D 64). Unless the user chose, candle's pool gets no
    // extra worker.
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        // SAFETY: the first statement of main, before any other thread exists.
        unsafe { std::env::set_var("CANDLE_NUM_THREADS", "1") };
    }
    let cli = Cli::parse();
    // Under `mpirun`, join the job before anything else (MPI ends when `world` drops).
    let world = match so2_madt::distributed::init() {
        Ok(world) => world,
        Err(e) => {
            eprintln!("error: {e:#}");
            return std::process::ExitCode::FAILURE;
        }
    };
    let result = rayon::scope(|_| run(cli, &mut std::io::stdout().lock()));
    match result {
        Ok(()) => {
            drop(world);
            std::process::ExitCode::SUCCESS
        }
        Err(e) => {
            let group = so2_madt::distributed::world();
            if group.size() > 1 {
                // The other ranks wait in a collective for this one: end them all.
                eprintln!("error (rank {} of {}): {e:#}", group.rank(), group.size());
                group.abort(1);
            }
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
