//! `so2-madt collect` and `so2-madt dataset info` through the binary.

mod common;

use common::so2_madt;

#[test]
fn collect_then_inspect() -> anyhow::Result<()> {
    let dir = std::env::temp_dir().join(format!("so2-madt-cli-data-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let d = dir.to_str().unwrap();
    let (ok, out, err) = so2_madt(
        &[
            "collect",
            "--env",
            "smac:3m",
            "--policy",
            "heuristic",
            "--quality",
            "mixed",
            "--episodes",
            "30",
            "--seed",
            "4",
            "--envs",
            "3",
            "--out",
            d,
        ],
        None,
    );
    assert!(ok, "{err}");
    assert!(out.contains("30 episodes"), "{out}");
    let (ok, out, err) = so2_madt(
        &[
            "dataset",
            "info",
            d,
            "--json",
            "--budget",
            "unit_lost=2",
            "--budget",
            "resource_waste=5",
            "--budget",
            "dangerous_area=5",
            "--budget",
            "exposed_low_health=3",
        ],
        None,
    );
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out)?;
    assert_eq!(v["episodes"], 30);
    assert!(v["steps"].as_u64().unwrap() >= 30);
    assert_eq!(v["policy"], "heuristic");
    assert_eq!(v["quality"], "mixed");
    assert_eq!(v["cost"].as_array().unwrap().len(), 4);
    let within = v["within_budget"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&within));
    let won_within = v["won_within_budget"].as_f64().unwrap();
    assert!(
        won_within <= within.min(v["win_rate"].as_f64().unwrap()),
        "{v}"
    );
    // Under a budget no episode can exceed, every win is a win within it.
    let huge = [
        "unit_lost",
        "resource_waste",
        "dangerous_area",
        "exposed_low_health",
    ]
    .map(|k| format!("{k}=1000000"));
    let mut args = vec!["dataset", "info", d, "--json"];
    for b in &huge {
        args.extend(["--budget", b.as_str()]);
    }
    let (ok, out, err) = so2_madt(&args, None);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out)?;
    assert_eq!(v["within_budget"], 1.0);
    assert_eq!(v["won_within_budget"], v["win_rate"], "{v}");
    // Collecting into the same directory again is refused.
    let (ok, _, err) = so2_madt(
        &["collect", "--env", "smac:3m", "--episodes", "2", "--out", d],
        None,
    );
    assert!(!ok && err.contains("already holds a dataset"), "{err}");
    // A budget that leaves out a kind says which.
    let (ok, _, err) = so2_madt(&["dataset", "info", d, "--budget", "unit_lost=2"], None);
    assert!(!ok && err.contains("`resource_waste` is missing"), "{err}");
    std::fs::remove_dir_all(&dir)?;
    let (ok, _, err) = so2_madt(&["dataset", "info", d], None);
    assert!(!ok && err.contains("manifest.json"), "{err}");
    let (ok, _, err) = so2_madt(
        &[
            "collect", "--env", "smac:3m", "--policy", "greedy", "--out", d,
        ],
        None,
    );
    assert!(!ok && err.contains("unknown policy `greedy`"), "{err}");
    let (ok, _, err) = so2_madt(
        &[
            "collect",
            "--env",
            "smac:3m",
            "--policy",
            "patient",
            "--quality",
            "mixed",
            "--out",
            d,
        ],
        None,
    );
    assert!(
        !ok && err.contains("--quality mixed draws the temper"),
        "{err}"
    );
    Ok(())
}

#[test]
fn export_to_npz_and_import_back() -> anyhow::Result<()> {
    let dir = tempfile::tempdir()?;
    let path = |name: &str| dir.path().join(name).to_str().unwrap().to_owned();
    let (data, archive, back) = (path("data"), path("data.npz"), path("back"));
    let (ok, _, err) = so2_madt(
        &[
            "collect",
            "--env",
            "smac:3m",
            "--quality",
            "medium",
            "--episodes",
            "6",
            "--envs",
            "2",
            "--seed",
            "3",
            "--out",
            &data,
        ],
        None,
    );
    assert!(ok, "{err}");
    let (ok, out, err) = so2_madt(&["dataset", "export", &data, "--out", &archive], None);
    assert!(ok && out.contains("6 episodes"), "{out}{err}");
    let (ok, _, err) = so2_madt(&["dataset", "export", &data, "--out", &archive], None);
    assert!(!ok && err.contains("exists"), "{err}");
    let (ok, out, err) = so2_madt(&["dataset", "import", &archive, "--out", &back], None);
    assert!(ok && out.contains("6 episodes"), "{out}{err}");
    let (a, b) = (
        madt_data::Dataset::open(&data)?,
        madt_data::Dataset::open(&back)?,
    );
    assert_eq!(a.columns(), b.columns());
    assert_eq!(a.episode_ranges(), b.episode_ranges());
    let (ma, mb) = (a.manifest(), b.manifest());
    assert_eq!(
        (
            &ma.env_spec,
            &ma.quality,
            &ma.behaviour,
            ma.seed,
            &ma.measured
        ),
        (
            &mb.env_spec,
            &mb.quality,
            &mb.behaviour,
            mb.seed,
            &mb.measured
        )
    );
    // Nothing is written over: not a dataset, not an archive.
    let (ok, _, err) = so2_madt(&["dataset", "import", &archive, "--out", &back], None);
    assert!(!ok && err.contains("already holds a dataset"), "{err}");
    // The archive's env is checked against the one named.
    let (ok, _, err) = so2_madt(
        &[
            "dataset",
            "import",
            &archive,
            "--env",
            "smac:8m",
            "--out",
            &path("other"),
        ],
        None,
    );
    assert!(!ok && err.contains("smac:8m"), "{err}");
    std::fs::write(path("junk.npz"), b"not a zip")?;
    let (ok, _, err) = so2_madt(
        &[
            "dataset",
            "import",
            &path("junk.npz"),
            "--out",
            &path("junk"),
        ],
        None,
    );
    assert!(
        !ok && err.contains("junk.npz") && err.contains("zip"),
        "{err}"
    );
    Ok(())
}
