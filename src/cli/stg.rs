//! `so2-madt stg`: relabel a trajectory of violations with Safety-To-Go.

use std::path::PathBuf;

use anyhow::{Context, bail};
use clap::Args;
use madt_safety::{SafetySpec, relabel};

/// Arguments of `so2-madt stg`.
#[derive(Debug, Args)]
pub struct StgArgs {
    /// A safety kind and its episode limit, `NAME=V` (repeat for several kinds, in the order
    /// of the violation vectors).
    #[arg(long = "limit", value_name = "NAME=V", required = true)]
    pub limits: Vec<String>,
    /// JSON file with one violation vector per step, e.g. `[[0, 1], [1, 0]]`; `-` reads stdin.
    #[arg(long, value_name = "FILE")]
    pub violations: PathBuf,
    /// Print STG / V instead of STG.
    #[arg(long)]
    pub normalised: bool,
}

pub(crate) fn run(args: &StgArgs, out: &mut dyn std::io::Write) -> anyhow::Result<()> {
    let mut kinds = Vec::with_capacity(args.limits.len());
    for item in &args.limits {
        let Some((name, value)) = item.split_once('=') else {
            bail!("--limit `{item}` is not NAME=V (for example --limit unit_lost=2)");
        };
        let limit: f32 = value
            .parse()
            .with_context(|| format!("--limit `{item}`: `{value}` is not a number"))?;
        kinds.push((name.to_owned(), limit));
    }
    let spec = SafetySpec::new(kinds)?;
    let text = if args.violations.as_os_str() == "-" {
        std::io::read_to_string(std::io::stdin()).context("reading violations from stdin")?
    } else {
        std::fs::read_to_string(&args.violations)
            .with_context(|| format!("reading violations from {}", args.violations.display()))?
    };
    let steps: Vec<Vec<f32>> = serde_json::from_str(&text).with_context(|| {
        format!(
            "{}: expected a JSON array of violation vectors, e.g. [[0, 1], [1, 0]]",
            args.violations.display()
        )
    })?;
    if let Some(t) = steps.iter().position(|row| row.len() != spec.len()) {
        bail!(
            "step {t} has {} violation values but {} safety kinds were given with --limit",
            steps[t].len(),
            spec.len()
        );
    }
    let flat: Vec<f32> = steps.into_iter().flatten().collect();
    let labels = relabel(&spec, &flat)?;
    let values = if args.normalised {
        labels.normalised(&spec)
    } else {
        labels.stg().to_vec()
    };
    let rows: Vec<&[f32]> = values.chunks(spec.len()).collect();
    let report = serde_json::json!({
        "kinds": spec.names().collect::<Vec<_>>(),
        "limits": spec.limits(),
        "normalised": args.normalised,
        "stg": rows,
        "episode_cost": labels.episode_cost(),
        "exceeded": labels.exceeded(),
    });
    writeln!(out, "{report}")?;
    Ok(())
}
