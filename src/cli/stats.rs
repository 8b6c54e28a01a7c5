//! `so2-madt stats TASK=TABLE...`: rliable's aggregates of held-out scores, per task and over
//! tasks, from the per-run tables `scripts/baseline_figure.py table` writes (one per task, a
//! row per run: `learner`, `report`, then the reports' metrics).

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::Context;
use clap::Args;

use crate::stats::{Bootstrap, Scores, iqm, mean, probability_of_improvement};

/// Arguments of `so2-madt stats`.
#[derive(Debug, Args)]
pub struct StatsArgs {
    /// `TASK=TABLE`: a task's name and its per-run CSV (e.g.
    /// 2s3z=docs/figures/baselines-2s3z.csv); several tasks aggregate over them.
    #[arg(required = true, value_name = "TASK=TABLE")]
    pub tables: Vec<String>,
    /// The column scored (win_rate, return_mean, within_budget).
    #[arg(long, default_value = "win_rate")]
    pub metric: String,
    /// `A,B`: the probability that a run of learner A scores above one of B (repeatable).
    #[arg(long, value_name = "A,B")]
    pub compare: Vec<String>,
    /// Bootstrap resamples.
    #[arg(long, default_value_t = 10_000)]
    pub resamples: usize,
}

/// Each learner's scores per task, in the order the tables name them.
struct Table {
    tasks: Vec<String>,
    learners: Vec<String>,
    /// Learner -> task -> the runs' scores.
    scores: BTreeMap<String, BTreeMap<String, Vec<f64>>>,
}

fn read(args: &StatsArgs) -> anyhow::Result<Table> {
    let mut t = Table {
        tasks: Vec::new(),
        learners: Vec::new(),
        scores: BTreeMap::new(),
    };
    for spec in &args.tables {
        let (task, path) = spec
            .split_once('=')
            .with_context(|| format!("{spec:?}: want TASK=TABLE"))?;
        let path = PathBuf::from(path);
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("reading {}", path.display()))?;
        let mut lines = text.lines();
        let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
        let column = |name: &str| header.iter().position(|h| *h == name);
        let (Some(learner), Some(metric)) = (column("learner"), column(&args.metric)) else {
            anyhow::bail!(
                "{}: no `learner` or `{}` column in its header {header:?}",
                path.display(),
                args.metric
            );
        };
        anyhow::ensure!(
            !t.tasks.iter().any(|x| x == task),
            "task {task} named twice"
        );
        t.tasks.push(task.to_owned());
        for (i, line) in lines.enumerate() {
            let cells: Vec<&str> = line.split(',').collect();
            let (Some(name), Some(value)) = (cells.get(learner), cells.get(metric)) else {
                anyhow::bail!("{} line {}: too few columns", path.display(), i + 2);
            };
            let value: f64 = value.parse().with_context(|| {
                format!(
                    "{} line {}: {} {value:?}",
                    path.display(),
                    i + 2,
                    args.metric
                )
            })?;
            if !t.learners.iter().any(|l| l == name) {
                t.learners.push((*name).to_owned());
            }
            let runs = t.scores.entry((*name).to_owned()).or_default();
            runs.entry(task.to_owned()).or_default().push(value);
        }
    }
    Ok(t)
}

impl Table {
    /// A learner's runs on every task, if it has runs on every task.
    fn of(&self, learner: &str) -> Option<Scores> {
        let per_task = self.scores.get(learner)?;
        self.tasks
            .iter()
            .map(|t| per_task.get(t).cloned())
            .collect()
    }
}

/// `mean [lo, hi]`.
fn cell((p, lo, hi): (f64, f64, f64)) -> String {
    format!("{p:.3} [{lo:.3}, {hi:.3}]")
}

pub(crate) fn run(args: &StatsArgs, out: &mut dyn std::io::Write) -> anyhow::Result<()> {
    anyhow::ensure!(args.resamples > 0, "--resamples must be at least 1");
    let t = read(args)?;
    let boot = Bootstrap {
        resamples: args.resamples,
        ..Bootstrap::default()
    };
    let pooled_mean = |s: &[&Scores]| mean(&s[0].concat());
    let pooled_iqm = |s: &[&Scores]| iqm(&s[0].concat());
    writeln!(
        out,
        "| learner | {} | mean over tasks | IQM over tasks |",
        t.tasks.join(" | ")
    )?;
    writeln!(out, "| --- |{}", " --- |".repeat(t.tasks.len() + 2))?;
    for learner in &t.learners {
        let runs = &t.scores[learner];
        let per_task: Vec<String> = (t.tasks.iter())
            .map(|task| match runs.get(task) {
                Some(xs) => cell(boot.interval(&[&vec![xs.clone()]], pooled_mean)),
                None => "-".into(),
            })
            .collect();
        let (all_mean, all_iqm) = match t.of(learner) {
            Some(s) => (
                cell(boot.interval(&[&s], pooled_mean)),
                cell(boot.interval(&[&s], pooled_iqm)),
            ),
            None => ("-".into(), "-".into()),
        };
        writeln!(
            out,
            "| {learner} | {} | {all_mean} | {all_iqm} |",
            per_task.join(" | ")
        )?;
    }
    for pair in &args.compare {
        let (a, b) = pair
            .split_once(',')
            .with_context(|| format!("--compare {pair:?}: want A,B"))?;
        let (Some(x), Some(y)) = (t.of(a), t.of(b)) else {
            anyhow::bail!(
                "--compare {pair:?}: both need runs on every task ({:?})",
                t.tasks
            );
        };
        let p = boot.interval(&[&x, &y], |s| probability_of_improvement(s[0], s[1]));
        writeln!(out, "\nP({a} > {b}) = {}", cell(p))?;
    }
    writeln!(
        out,
        "\n{} of each run, over {} task(s); 95 % stratified-bootstrap intervals, {} resamples.",
        args.metric,
        t.tasks.len(),
        args.resamples
    )?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(tables: Vec<String>, compare: &[&str]) -> StatsArgs {
        StatsArgs {
            tables,
            metric: "win_rate".into(),
            compare: compare.iter().map(|s| (*s).to_owned()).collect(),
            resamples: 1000,
        }
    }

    /// Two tasks: A's runs are constant, so its intervals have no width; B has runs on one
    /// task only, so it has no aggregate; A always beats C.
    #[test]
    fn per_task_and_pooled_rows_and_the_probability_of_improvement() {
        let dir = tempfile::tempdir().unwrap();
        let write = |name: &str, rows: &str| {
            let p = dir.path().join(name);
            std::fs::write(&p, format!("learner,report,win_rate\n{rows}")).unwrap();
            format!("{}={}", name.trim_end_matches(".csv"), p.display())
        };
        let x = write("x.csv", "A,r0,0.5\nA,r1,0.5\nB,r0,0.1\nC,r0,0.2\n");
        let y = write("y.csv", "A,r0,0.9\nA,r1,0.9\nC,r0,0.0\nC,r1,0.1\n");
        let mut out = Vec::new();
        run(&args(vec![x.clone(), y.clone()], &["A,C"]), &mut out).unwrap();
        let text = String::from_utf8(out).unwrap();
        assert!(
            text.contains(
                "| A | 0.500 [0.500, 0.500] | 0.900 [0.900, 0.900] | 0.700 [0.700, 0.700] |"
            ),
            "{text}"
        );
        assert!(
            text.contains("| B | 0.100 [0.100, 0.100] | - | - | - |"),
            "{text}"
        );
        assert!(text.contains("P(A > C) = 1.000 [1.000, 1.000]"), "{text}");
        // B has no runs on y: no probability of improvement; a missing column is named.
        assert!(run(&args(vec![x.clone(), y.clone()], &["A,B"]), &mut Vec::new()).is_err());
        let bad = StatsArgs {
            metric: "return_mean".into(),
            ..args(vec![x], &[])
        };
        let e = run(&bad, &mut Vec::new()).unwrap_err();
        assert!(format!("{e:#}").contains("return_mean"), "{e:#}");
    }
}
