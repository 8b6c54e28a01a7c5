//! The `so2-madt` command line: argument types and the commands behind them, so the binary
//! stays a thin `main` and every command is testable as a function.

mod bench_peak;
mod bench_transformer;
mod data;
mod env;
mod online;
mod stats;
mod stg;
mod train;

use clap::{Parser, Subcommand};

pub use bench_peak::{BenchPeakArgs, PeakReport};
pub use bench_transformer::{
    BenchTransformerArgs, KernelsArg, TrainingStep, TransformerBenchReport, bench_transformer,
};
pub use data::{CollectArgs, DatasetCommand};
pub use env::{BenchEnvArgs, EnvBenchReport, EnvCommand, bench_env};
pub use online::{
    Algo, BenchTrainArgs, LearnerArgs, MAPPO_2S3Z, TrainArgs, TrainBenchReport, bench_train,
    online_config,
};
pub use stg::StgArgs;
pub use train::{EvaluateArgs, FinetuneArgs, PretrainArgs, TrainMappoArgs};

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
    /// Record an offline dataset with a behaviour policy (`collect --env smac:2s3z
    /// --policy heuristic --quality good --episodes 1000 --out data/2s3z-good`).
    Collect(CollectArgs),
    /// Inspect datasets (`dataset info DIR`).
    #[command(subcommand)]
    Dataset(DatasetCommand),
    /// Inspect environments (`env info smac:2s3z`, `env list`).
    #[command(subcommand)]
    Env(EnvCommand),
    /// Measure throughput (`bench env --env smac:2s3z --envs 2 --steps 20000`).
    #[command(subcommand)]
    Bench(BenchCommand),
    /// Pre-train SO2-MADT offline on a dataset (`pretrain --config configs/pretrain-2s3z.toml
    /// [--set train.epochs=3] [--resume]`), or clone its behaviour (`pretrain --algo bc
    /// --config configs/bc-2s3z.toml`).
    Pretrain(PretrainArgs),
    /// Fine-tune a pre-trained SO2-MADT checkpoint online with PPO (`finetune --checkpoint
    /// runs/pretrain-2s3z/checkpoint --config configs/finetune-2s3z.toml`).
    Finetune(FinetuneArgs),
    /// Train an online learner from scratch (`train --algo mappo-l --config
    /// configs/mappo-3m.toml`; without --config the embedded configs/mappo-2s3z.toml).
    Train(TrainArgs),
    /// MAPPO from a config (`train-mappo --config configs/mappo-3m.toml`; with --lagrangian,
    /// MAPPO-L under the config's cost budgets): `train --algo mappo --config FILE`.
    TrainMappo(TrainMappoArgs),
    /// Evaluate a checkpoint (a Decision Transformer's or a `train` run's) in its environment:
    /// win rate, return, episode cost per safety kind, fraction within budget (`evaluate
    /// --checkpoint DIR --budget unit_lost=2`).
    Evaluate(EvaluateArgs),
    /// Learning curves (win rate, return, episode cost per kind with its budget; seeds of a
    /// run grouped as mean and interquartile band) as SVG, and a markdown summary
    /// (`report runs/mappo-3m-seed0 runs/mappo-3m-seed1 --out runs/report`).
    Report(ReportArgs),
    /// Held-out scores aggregated as rliable does: per task and over tasks, the mean and the
    /// interquartile mean with stratified-bootstrap intervals, and the probability of
    /// improvement (`stats 2s3z=docs/figures/baselines-2s3z.csv 3s5z=... --compare A,B`).
    Stats(stats::StatsArgs),
    /// Safety-To-Go of a recorded trajectory of violations: STG_t = V - sum_{k<t} c_k per kind.
    Stg(StgArgs),
}

/// Arguments of `so2-madt report`.
#[derive(Debug, clap::Args)]
pub struct ReportArgs {
    /// Run directories (each with a metrics.jsonl); `NAME-seed<N>` directories are grouped.
    #[arg(required = true)]
    pub runs: Vec<std::path::PathBuf>,
    /// Where the SVG files and summary.md go.
    #[arg(long, default_value = "runs/report")]
    pub out: std::path::PathBuf,
    /// Which lines to draw: `eval` (the greedy or conditioned evaluations) or `train` (an
    /// online learner's own episodes, its exploration included).
    #[arg(long, default_value = "eval", value_parser = ["eval", "train"])]
    pub lines: String,
}

/// `so2-madt bench ...`.
#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Environment steps per second with random valid (or, continuous, uniform) actions and
    /// auto-reset.
    Env(BenchEnvArgs),
    /// Median training-step time of a small causal transformer (fwd + bwd + AdamW).
    Transformer(BenchTransformerArgs),
    /// An online learner's whole training loop, rollouts and updates (`bench train --algo
    /// mappo --env smac:2s3z --steps 32000`).
    Train(BenchTrainArgs),
    /// The machine's fused multiply-add peak, on one thread and on all: what the GFLOP/s of
    /// the other benches are measured against.
    Peak(BenchPeakArgs),
}

/// Runs a parsed command line, writing its report to `out`. In a process group (under
/// `mpirun`) only the commands that run across processes are taken, and rank 0 alone
/// reports.
pub fn run(cli: Cli, out: &mut dyn std::io::Write) -> anyhow::Result<()> {
    let group = crate::distributed::world();
    if group.size() > 1 {
        anyhow::ensure!(
            runs_across_processes(&cli.command),
            "this command runs in one process: of the trainers, `pretrain` (the Decision \
             Transformer's), and `train` and `bench train` with --algo mappo, mappo-l, rmappo \
             or happo (and `train-mappo`) run across the processes of `mpirun` \
             (docs/distributed.md); run the others without it"
        );
        if !group.is_root() {
            return dispatch(cli, &mut std::io::sink());
        }
    }
    dispatch(cli, out)
}

/// Whether `command` runs as one run split across the processes of a group.
fn runs_across_processes(command: &Command) -> bool {
    let family = |algo: Algo| {
        matches!(
            algo,
            Algo::Mappo | Algo::MappoL | Algo::Rmappo | Algo::Happo
        )
    };
    match command {
        Command::Train(args) => family(args.learner.algo),
        Command::Bench(BenchCommand::Train(args)) => family(args.learner.algo),
        Command::TrainMappo(_) => true,
        Command::Pretrain(args) => args.algo == train::PretrainAlgo::So2Madt,
        _ => false,
    }
}

fn dispatch(cli: Cli, out: &mut dyn std::io::Write) -> anyhow::Result<()> {
    match cli.command {
        Command::Collect(args) => data::run_collect(&args, out),
        Command::Dataset(command) => data::run_dataset(&command, out),
        Command::Env(command) => env::run(&command, out),
        Command::Bench(BenchCommand::Env(args)) => env::run_bench(&args, out),
        Command::Bench(BenchCommand::Transformer(args)) => bench_transformer::run(&args, out),
        Command::Pretrain(args) => train::run_pretrain(&args, out),
        Command::Evaluate(args) => train::run_evaluate(&args, out),
        Command::Bench(BenchCommand::Train(args)) => online::run_bench(&args, out),
        Command::Bench(BenchCommand::Peak(args)) => bench_peak::run(&args, out),
        Command::Train(args) => online::run_train(&args, out),
        Command::TrainMappo(args) => train::run_train_mappo(&args, out),
        Command::Finetune(args) => train::run_finetune(&args, out),
        Command::Report(args) => {
            let files = crate::report::render_lines(&args.runs, &args.out, &args.lines)?;
            for f in files {
                writeln!(out, "{}", f.display())?;
            }
            Ok(())
        }
        Command::Stats(args) => stats::run(&args, out),
        Command::Stg(args) => stg::run(&args, out),
    }
}
