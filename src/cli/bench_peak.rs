//! `so2-madt bench peak`: the machine's fused multiply-add peak
//! ([`madt_model::kernels::fma_peak`]), so that a kernel's GFLOP/s is read against this
//! machine's limit measured the same minutes, not against a figure from another day.

use clap::Args;
use serde::Serialize;

/// Arguments of `so2-madt bench peak`.
#[derive(Debug, Args)]
pub struct BenchPeakArgs {
    /// Timed rounds; the best and the median are reported (a noisy machine is never faster
    /// than its peak, so the best round is the estimate of the peak).
    #[arg(long, default_value_t = 7)]
    pub rounds: usize,
    /// FMA steps of each of the loop's chains per round.
    #[arg(long, default_value_t = 20_000_000)]
    pub iterations: u64,
    /// One JSON line instead of text.
    #[arg(long)]
    pub json: bool,
}

/// What `bench peak` measured, in GFLOP/s (an FMA counted as two FLOPs).
#[derive(Debug, Serialize)]
pub struct PeakReport {
    /// The best round on one thread.
    pub one_thread_gflop_per_s: f64,
    /// The median round on one thread.
    pub one_thread_median: f64,
    /// The best round on every thread of the pool at once.
    pub all_threads_gflop_per_s: f64,
    /// The median round on every thread.
    pub all_threads_median: f64,
    /// Threads of the pool (`RAYON_NUM_THREADS`).
    pub threads: usize,
    /// The instruction-set tier the loop ran.
    pub simd_tier: &'static str,
}

/// Runs the bench and writes its report.
pub fn run(args: &BenchPeakArgs, out: &mut dyn std::io::Write) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.rounds > 0 && args.iterations > 0,
        "--rounds and --iterations must be at least 1"
    );
    let runs: Vec<_> = (0..args.rounds)
        .map(|_| madt_model::kernels::fma_peak(args.iterations))
        .collect();
    let best_and_median = |rate: fn(&madt_model::kernels::FmaPeak) -> f64| {
        let mut v: Vec<f64> = runs.iter().map(rate).collect();
        v.sort_by(f64::total_cmp);
        (v[v.len() - 1], v[v.len() / 2])
    };
    let (one, one_median) = best_and_median(|p| p.per_thread);
    let (all, all_median) = best_and_median(|p| p.all_threads);
    let report = PeakReport {
        one_thread_gflop_per_s: one,
        one_thread_median: one_median,
        all_threads_gflop_per_s: all,
        all_threads_median: all_median,
        threads: runs[0].threads,
        simd_tier: runs[0].tier.name(),
    };
    if args.json {
        writeln!(out, "{}", serde_json::to_string(&report)?)?;
    } else {
        writeln!(
            out,
            "FMA peak ({} tier): one thread {:.1} GFLOP/s (median {:.1}), {} threads {:.1} \
             (median {:.1})",
            report.simd_tier, one, one_median, report.threads, all, all_median
        )?;
    }
    Ok(())
}
