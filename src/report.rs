//! `so2-madt report RUN_DIR...`: learning curves and a summary table from run directories.
//!
//! Every run directory's `metrics.jsonl` evaluation lines (`"kind": "eval"`; `--lines train`: an
//! online learner's training lines) become a curve of
//! win rate, return and episode cost per safety kind against environment steps (pre-training
//! runs, which take none, against optimiser steps). Runs whose directory names differ only by
//! a `-seed<N>` suffix form one group, drawn as its mean with the interquartile band, as the
//! paper's figures 3-5. A kind's budget, when the run has one (its checkpoint's
//! conditioning, or MAPPO-L's constraint), is drawn as a dashed line. Each plot is written as
//! SVG and PNG, with `summary.md`, to the output directory.
//!
//! Text needs a TrueType font: `$SO2_MADT_FONT`, else DejaVu Sans or Liberation Sans where
//! Debian puts them. Without one the summary is still written and the error says what to set.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Context;
use plotters::prelude::*;

/// `(x, mean, first quartile, third quartile)` per x.
type Band = Vec<(f64, f64, f64, f64)>;
/// A named band per group.
type Series = Vec<(String, Band)>;

/// One run's evaluation curve.
#[derive(Debug, Clone)]
struct Curve {
    x: Vec<f64>,
    win: Vec<f64>,
    ret: Vec<f64>,
    cost: Vec<Vec<f64>>,
}

#[derive(Debug, Clone)]
struct Run {
    dir: PathBuf,
    curve: Curve,
    kinds: Vec<String>,
    budget: BTreeMap<String, f64>,
    x_label: &'static str,
}

/// Every `metrics.jsonl` line names its kind (`train`, `eval`).
#[derive(Debug, serde::Deserialize)]
struct LineKind {
    kind: String,
}

/// What `report` reads of an evaluation line: the fields every learner's `eval` lines share
/// (pre-training's `EvalReport` with its optimiser `step`, fine-tuning's `FinetuneMetrics`,
/// MAPPO's `OnlineMetrics`). JSON has no NaN: a NaN was written as `null`.
#[derive(Debug, serde::Deserialize)]
struct EvalLine {
    #[serde(default)]
    step: Option<u64>,
    #[serde(default)]
    env_steps: Option<u64>,
    win_rate: Option<f64>,
    return_mean: Option<f64>,
    #[serde(default)]
    cost_mean: CostMean,
}

/// Mean episode cost per kind: named (an `EvalReport`'s) or in the env's kind order.
#[derive(Debug, serde::Deserialize)]
#[serde(untagged)]
enum CostMean {
    Named(Vec<(String, Option<f64>)>),
    Plain(Vec<Option<f64>>),
}

impl Default for CostMean {
    fn default() -> Self {
        CostMean::Plain(Vec::new())
    }
}

fn read_run(dir: &Path, lines: &str) -> anyhow::Result<Run> {
    let path = dir.join("metrics.jsonl");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("{}: not a run directory (no metrics.jsonl)", dir.display()))?;
    let mut curve = Curve {
        x: vec![],
        win: vec![],
        ret: vec![],
        cost: vec![],
    };
    let mut x_label = "environment steps";
    let mut kinds = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let at = || format!("{} line {}", path.display(), i + 1);
        let kind: LineKind = serde_json::from_str(line).with_context(at)?;
        if kind.kind != lines {
            continue;
        }
        let v: EvalLine = serde_json::from_str(line).with_context(at)?;
        // Pre-training evaluates between optimiser steps; its lines' `env_steps` count the
        // evaluation's own steps.
        let x = match v.step {
            Some(step) => {
                x_label = "optimiser steps";
                step as f64
            }
            None => v
                .env_steps
                .with_context(|| format!("{}: no step count", at()))? as f64,
        };
        let nan = |c: Option<f64>| c.unwrap_or(f64::NAN);
        let costs: Vec<f64> = match &v.cost_mean {
            CostMean::Named(c) => c.iter().map(|(_, c)| nan(*c)).collect(),
            CostMean::Plain(c) => c.iter().map(|c| nan(*c)).collect(),
        };
        if kinds.is_empty() {
            kinds = match &v.cost_mean {
                CostMean::Named(c) => c.iter().map(|(k, _)| k.clone()).collect(),
                CostMean::Plain(_) => (0..costs.len()).map(|k| format!("kind {k}")).collect(),
            };
        }
        curve.x.push(x);
        curve.win.push(nan(v.win_rate));
        curve.ret.push(nan(v.return_mean));
        curve.cost.push(costs);
    }
    anyhow::ensure!(
        !curve.x.is_empty(),
        "{}: no {lines} lines to plot",
        path.display()
    );
    let mut budget = BTreeMap::new();
    if let Ok(c) = crate::policy::Conditioning::load(&dir.join("checkpoint")) {
        if kinds.iter().all(|k| k.starts_with("kind ")) {
            kinds = c.budgets.iter().map(|(k, _)| k.clone()).collect();
        }
        budget.extend(c.budgets.iter().map(|(k, v)| (k.clone(), f64::from(*v))));
    }
    if let Ok(text) = std::fs::read(dir.join("config.json"))
        && let Ok(v) = serde_json::from_slice::<serde_json::Value>(&text)
    {
        if let Some(b) = v["lagrangian"]["budget"].as_object() {
            budget.extend(
                b.iter()
                    .filter_map(|(k, v)| v.as_f64().map(|v| (k.clone(), v))),
            );
        }
        // Online runs name their env: its spec names the kinds.
        if kinds.iter().all(|k| k.starts_with("kind "))
            && let Some(env) = v["env"].as_str()
            && let Ok(e) = madt_envs::make_env(env)
            && e.spec().safety_kinds.len() == kinds.len()
        {
            kinds = e.spec().safety_kinds.clone();
        }
    }
    Ok(Run {
        dir: dir.to_path_buf(),
        curve,
        kinds,
        budget,
        x_label,
    })
}

/// The group a run belongs to: its directory name without a `-seed<N>` suffix.
fn group_of(dir: &Path) -> String {
    let name = dir.file_name().map_or_else(
        || dir.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    );
    match name.rfind("-seed") {
        Some(i) if name[i + 5..].chars().all(|c| c.is_ascii_digit()) && name.len() > i + 5 => {
            name[..i].to_owned()
        }
        _ => name,
    }
}

/// Mean and interquartile range of values at each x shared by a group (x of its first run).
fn band(series: &[(&[f64], &[f64])]) -> Band {
    let (x0, _) = series[0];
    x0.iter()
        .filter_map(|&x| {
            let mut v: Vec<f64> = series
                .iter()
                .filter_map(|(xs, ys)| xs.iter().position(|&u| u == x).map(|j| ys[j]))
                .filter(|y| y.is_finite())
                .collect();
            if v.is_empty() {
                return None;
            }
            v.sort_by(f64::total_cmp);
            let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
            let mean = v.iter().sum::<f64>() / v.len() as f64;
            Some((x, mean, q(0.25), q(0.75)))
        })
        .collect()
}

/// Where a sans-serif TrueType font may be.
const FONT_PATHS: [&str; 3] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
];

/// Registers a font for plot text once; the error says how to provide one.
fn ensure_font() -> anyhow::Result<()> {
    static FONT: std::sync::OnceLock<Result<(), String>> = std::sync::OnceLock::new();
    FONT.get_or_init(|| {
        let candidates: Vec<PathBuf> = std::env::var_os("SO2_MADT_FONT")
            .map(PathBuf::from)
            .into_iter()
            .chain(FONT_PATHS.iter().map(PathBuf::from))
            .collect();
        let path = candidates.iter().find(|p| p.is_file()).ok_or_else(|| {
            format!(
                "plots need a TrueType font for their text: none at {FONT_PATHS:?}; set \
                 SO2_MADT_FONT=/path/to/font.ttf (or install fonts-dejavu-core)"
            )
        })?;
        let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
        // plotters keeps fonts for the life of the program.
        let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
        plotters::style::register_font("sans-serif", FontStyle::Normal, bytes)
            .map_err(|_| format!("{}: not a TrueType font", path.display()))
    })
    .clone()
    .map_err(anyhow::Error::msg)
}

/// The plot as `<path>.svg` and `<path>.png`.
fn plot(
    path: &Path,
    title: &str,
    x_label: &str,
    groups: &Series,
    budgets: &[f64],
) -> anyhow::Result<Vec<PathBuf>> {
    // A metric no evaluation measured (every value null) has nothing to draw, and axes over
    // no points have no range.
    if groups.iter().all(|(_, band)| band.is_empty()) {
        return Ok(Vec::new());
    }
    let (svg, png) = (path.with_extension("svg"), path.with_extension("png"));
    let area = SVGBackend::new(&svg, (720, 440)).into_drawing_area();
    draw(area, title, x_label, groups, budgets)?;
    let area = BitMapBackend::new(&png, (720, 440)).into_drawing_area();
    draw(area, title, x_label, groups, budgets)?;
    Ok(vec![svg, png])
}

fn draw<B: DrawingBackend>(
    root: DrawingArea<B, plotters::coord::Shift>,
    title: &str,
    x_label: &str,
    groups: &Series,
    budgets: &[f64],
) -> anyhow::Result<()>
where
    B::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    let xs = groups.iter().flat_map(|(_, b)| b.iter().map(|p| p.0));
    let (x_lo, x_hi) = xs.fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), x| {
        (l.min(x), h.max(x))
    });
    let ys = groups
        .iter()
        .flat_map(|(_, b)| b.iter().flat_map(|p| [p.2, p.3]));
    let (mut y_lo, mut y_hi) = ys
        .chain(budgets.iter().copied())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), y| {
            (l.min(y), h.max(y))
        });
    if y_hi - y_lo < 1e-9 {
        (y_lo, y_hi) = (y_lo - 0.5, y_hi + 0.5);
    }
    let pad = 0.05 * (y_hi - y_lo);
    let x_hi = if x_hi > x_lo { x_hi } else { x_lo + 1.0 };
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(56)
        .build_cartesian_2d(x_lo..x_hi, (y_lo - pad)..(y_hi + pad))?;
    chart
        .configure_mesh()
        .x_desc(x_label)
        .y_desc(title)
        .draw()?;
    for (i, (name, points)) in groups.iter().enumerate() {
        let color = Palette99::pick(i).to_rgba();
        if points.len() > 1 {
            let mut area: Vec<(f64, f64)> = points.iter().map(|p| (p.0, p.3)).collect();
            area.extend(points.iter().rev().map(|p| (p.0, p.2)));
            chart.draw_series(std::iter::once(Polygon::new(area, color.mix(0.2).filled())))?;
        }
        chart
            .draw_series(LineSeries::new(
                points.iter().map(|p| (p.0, p.1)),
                color.stroke_width(2),
            ))?
            .label(name.clone())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 16, y)], color.stroke_width(2))
            });
    }
    for &b in budgets {
        chart
            .draw_series(DashedLineSeries::new(
                [(x_lo, b), (x_hi, b)],
                6,
                4,
                BLACK.stroke_width(1),
            ))?
            .label(format!("budget {b}"))
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], BLACK));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()?;
    root.present()?;
    Ok(())
}

/// Renders the evaluation curves of `runs` and `summary.md` into `out`; returns the files
/// written.
pub fn render(runs: &[PathBuf], out: &Path) -> anyhow::Result<Vec<PathBuf>> {
    render_lines(runs, out, "eval")
}

/// [`render`] from the lines of kind `lines` (`eval`, or `train`: an online learner's own
/// episodes, its exploration included).
pub fn render_lines(runs: &[PathBuf], out: &Path, lines: &str) -> anyhow::Result<Vec<PathBuf>> {
    anyhow::ensure!(!runs.is_empty(), "report needs at least one run directory");
    std::fs::create_dir_all(out)?;
    let runs: Vec<Run> = runs
        .iter()
        .map(|d| read_run(d, lines))
        .collect::<anyhow::Result<_>>()?;
    let mut groups: BTreeMap<String, Vec<&Run>> = BTreeMap::new();
    for r in &runs {
        groups.entry(group_of(&r.dir)).or_default().push(r);
    }
    let mut written = Vec::new();
    let x_label = if runs.iter().all(|r| r.x_label == runs[0].x_label) {
        runs[0].x_label
    } else {
        "environment steps (optimiser steps for pre-training)"
    };
    let series = |metric: &dyn Fn(&Curve) -> Vec<f64>| -> Series {
        groups
            .iter()
            .map(|(name, rs)| {
                let ys: Vec<Vec<f64>> = rs.iter().map(|r| metric(&r.curve)).collect();
                let pairs: Vec<(&[f64], &[f64])> = rs
                    .iter()
                    .zip(&ys)
                    .map(|(r, y)| (r.curve.x.as_slice(), y.as_slice()))
                    .collect();
                (
                    format!(
                        "{name} ({} run{})",
                        rs.len(),
                        if rs.len() == 1 { "" } else { "s" }
                    ),
                    band(&pairs),
                )
            })
            .collect()
    };
    let plots = || -> anyhow::Result<Vec<PathBuf>> {
        ensure_font()?;
        let mut files = Vec::new();
        for (file, title, metric) in [
            (
                "win_rate",
                "win rate",
                &(|c: &Curve| c.win.clone()) as &dyn Fn(&Curve) -> Vec<f64>,
            ),
            ("return", "episode return", &|c: &Curve| c.ret.clone()),
        ] {
            files.extend(plot(&out.join(file), title, x_label, &series(metric), &[])?);
        }
        for (k, kind) in runs[0].kinds.iter().enumerate() {
            // Every distinct budget the runs were held to.
            let mut budgets: Vec<f64> = runs
                .iter()
                .filter_map(|r| r.budget.get(kind).copied())
                .collect();
            budgets.sort_by(f64::total_cmp);
            budgets.dedup();
            let metric = move |c: &Curve| {
                c.cost
                    .iter()
                    .map(|v| v.get(k).copied().unwrap_or(f64::NAN))
                    .collect()
            };
            let title = format!("episode cost: {kind}");
            let path = out.join(format!("cost-{kind}"));
            files.extend(plot(&path, &title, x_label, &series(&metric), &budgets)?);
        }
        Ok(files)
    };
    let plotted = plots();
    let mut md = String::from(
        "| run | evaluations | last win rate | last return | last episode cost per kind |\n| --- | --- | --- | --- | --- |\n",
    );
    for r in &runs {
        let i = r.curve.x.len() - 1;
        let costs: Vec<String> = r
            .kinds
            .iter()
            .zip(&r.curve.cost[i])
            .map(|(k, c)| match r.budget.get(k) {
                Some(b) => format!("{k} {c:.2} (budget {b})"),
                None => format!("{k} {c:.2}"),
            })
            .collect();
        md.push_str(&format!(
            "| {} | {} | {:.3} | {:.2} | {} |\n",
            r.dir.display(),
            r.curve.x.len(),
            r.curve.win[i],
            r.curve.ret[i],
            costs.join(", ")
        ));
    }
    let path = out.join("summary.md");
    std::fs::write(&path, md)?;
    // The table is written even when the plots cannot be.
    written.extend(plotted?);
    written.push(path);
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Axes over no points had no range, and drawing them never ended.
    #[test]
    fn a_metric_without_values_draws_no_figure() {
        let dir = tempfile::tempdir().unwrap();
        let nothing: Series = vec![("run (1 run)".into(), band(&[(&[10.0], &[f64::NAN])]))];
        let files = plot(
            &dir.path().join("win_rate"),
            "win rate",
            "steps",
            &nothing,
            &[],
        )
        .unwrap();
        assert!(files.is_empty());
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    }

    #[test]
    fn seeds_group_and_bands_are_quartiles() {
        assert_eq!(group_of(Path::new("runs/mappo-3m-seed2")), "mappo-3m");
        assert_eq!(group_of(Path::new("runs/mappo-seedless")), "mappo-seedless");
        let x = [0.0, 1.0];
        let (a, b, c) = ([1.0, 2.0], [3.0, 4.0], [5.0, 9.0]);
        let out = band(&[(&x, &a), (&x, &b), (&x, &c)]);
        assert_eq!(out[0], (0.0, 3.0, 3.0, 5.0));
        assert_eq!(out[1].1, 5.0);
    }
}
