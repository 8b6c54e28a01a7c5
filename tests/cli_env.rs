//! `so2-madt env info`, `so2-madt bench env` and `so2-madt bench peak` through the binary.

mod common;

use common::so2_madt;

#[test]
fn env_info_json_has_the_spec() -> anyhow::Result<()> {
    let (ok, out, err) = so2_madt(&["env", "info", "smac:2s3z", "--json"], None);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out)?;
    assert_eq!(v["n_agents"], 5);
    assert_eq!(v["n_enemies"], 5);
    assert_eq!(v["obs_dim"], 80);
    assert_eq!(v["state_dim"], 120);
    assert_eq!(v["n_actions"], 11);
    assert_eq!(v["episode_limit"], 120);
    assert_eq!(v["safety_kinds"][2], "dangerous_area");
    let (ok, out, _) = so2_madt(&["env", "list"], None);
    assert!(ok && out.lines().any(|l| l == "smac:corridor"));
    Ok(())
}

#[test]
fn unknown_env_names_the_known_ones() {
    let (ok, _, err) = so2_madt(&["env", "info", "smac:4m"], None);
    assert!(!ok);
    assert!(
        err.contains("unknown environment `smac:4m`") && err.contains("smac:3m"),
        "{err}"
    );
}

#[test]
fn bench_env_prints_one_json_line() -> anyhow::Result<()> {
    let (ok, out, err) = so2_madt(
        &[
            "bench", "env", "--env", "smac:3m", "--envs", "3", "--steps", "200", "--json",
        ],
        None,
    );
    assert!(ok, "{err}");
    assert_eq!(out.lines().count(), 1);
    let v: serde_json::Value = serde_json::from_str(&out)?;
    assert_eq!(v["env_steps"], 600);
    assert!(v["env_steps_per_s"].as_f64().unwrap() > 0.0);
    let (ok, _, err) = so2_madt(&["bench", "env", "--env", "smac:3m", "--envs", "0"], None);
    assert!(!ok && err.contains("at least 1"), "{err}");
    Ok(())
}

#[test]
fn bench_peak_reports_one_and_all_threads() -> anyhow::Result<()> {
    let args = [
        "bench",
        "peak",
        "--rounds",
        "3",
        "--iterations",
        "20000",
        "--json",
    ];
    let (ok, out, err) = so2_madt(&args, None);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out)?;
    let rate = |k: &str| v[k].as_f64().unwrap_or(f64::NAN);
    for k in ["one_thread_gflop_per_s", "all_threads_gflop_per_s"] {
        assert!(rate(k) > 0.0 && rate(k).is_finite(), "{k}: {out}");
    }
    assert!(
        rate("one_thread_median") <= rate("one_thread_gflop_per_s"),
        "{out}"
    );
    assert!(
        v["threads"].as_u64() >= Some(1) && v["simd_tier"].is_string(),
        "{out}"
    );
    let (ok, _, err) = so2_madt(&["bench", "peak", "--rounds", "0"], None);
    assert!(!ok && err.contains("--rounds"), "{err}");
    Ok(())
}

#[test]
#[cfg(not(feature = "mujoco"))]
fn mamujoco_without_the_feature_says_how_to_get_it() {
    let (ok, _, err) = so2_madt(&["env", "info", "mamujoco:HalfCheetah-2x3"], None);
    assert!(
        !ok && err.contains("`mujoco` cargo feature") && err.contains("setup-mujoco.sh"),
        "{err}"
    );
}

#[test]
#[cfg(feature = "mujoco")]
fn mamujoco_info_and_bench() -> anyhow::Result<()> {
    let (ok, out, err) = so2_madt(&["env", "info", "mamujoco:Ant-4x2", "--json"], None);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out)?;
    assert_eq!(v["n_agents"], 4);
    assert_eq!(v["obs_dim"], 42);
    assert_eq!(v["obs_dims"], serde_json::json!([42, 42, 42, 42]));
    assert_eq!(v["state_dim"], 105);
    assert_eq!(v["action_dims"], serde_json::json!([2, 2, 2, 2]));
    assert_eq!(v["episode_limit"], 1000);
    assert_eq!(v["safety_kinds"], serde_json::json!(["velocity"]));
    let (ok, out, _) = so2_madt(&["env", "list"], None);
    assert!(ok && out.lines().filter(|l| l.starts_with("mamujoco:")).count() == 10);
    let args = [
        "bench",
        "env",
        "--env",
        "mamujoco:HalfCheetah-2x3",
        "--envs",
        "2",
        "--steps",
        "300",
        "--json",
    ];
    let (ok, out, err) = so2_madt(&args, None);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out)?;
    assert_eq!(v["env_steps"], 600);
    Ok(())
}

/// `bench train --algo maddpg` on multi-agent MuJoCo: the whole loop's and the gradient
/// steps' figures, learning from the first full batch; `train --algo maddpg --resume`
/// extends a finished run (tests/maddpg.rs checks it goes on exactly).
#[test]
#[cfg(feature = "mujoco")]
fn maddpg_bench_and_resume() -> anyhow::Result<()> {
    let args = [
        "bench",
        "train",
        "--algo",
        "maddpg",
        "--steps",
        "1200",
        "--set",
        "batch_size=64",
        "--json",
    ];
    let (ok, out, err) = so2_madt(&args, None);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out)?;
    assert_eq!(
        (v["algo"].as_str(), v["env_steps"].as_u64()),
        (Some("maddpg"), Some(1200))
    );
    assert!(
        v["update_ms"].as_f64().unwrap() > 0.0 && v["update_gflop_per_s"].as_f64().unwrap() > 0.0
    );
    let short = ["bench", "train", "--algo", "maddpg", "--steps", "256"];
    let (ok, _, err) = so2_madt(&short, None);
    assert!(!ok && err.contains("takes no gradient step"), "{err}");
    let dir = tempfile::tempdir()?;
    let out = format!(
        "out={}",
        toml::Value::String(dir.path().display().to_string())
    );
    let train = |steps: &str, resume: bool| {
        let mut args = vec!["train", "--algo", "maddpg", "--set", &out, "--set", steps];
        args.extend([
            "--set",
            "learning_starts=400",
            "--set",
            "batch_size=64",
            "--set",
            "eval.every_steps=600",
            "--set",
            "eval.episodes=1",
            "--json",
        ]);
        if resume {
            args.push("--resume");
        }
        so2_madt(&args, None)
    };
    let (ok, _, err) = train("total_env_steps=600", false);
    assert!(ok, "{err}");
    let (ok, out, err) = train("total_env_steps=1200", true);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out)?;
    assert_eq!(v["env_steps"], 1200);
    Ok(())
}

/// `train --algo ALGO --env smac:3m` on its embedded config (shortened to a batch of 4
/// episodes), `--resume` to extend it, and `evaluate` of its checkpoint, which finds the env
/// in it and refuses `--sample`; `updates` names the summary's count of updates, which must
/// be positive.
fn trains_resumes_and_evaluates(algo: &str, updates: &str) -> anyhow::Result<()> {
    let dir = tempfile::tempdir()?;
    let out = format!(
        "out={}",
        toml::Value::String(dir.path().display().to_string())
    );
    let train = |steps: &str, resume: bool| {
        let mut args = vec!["train", "--algo", algo, "--env", "smac:3m", "--set", &out];
        args.extend([
            "--set",
            steps,
            "--set",
            "batch_size=4",
            "--set",
            "eval.every_steps=800",
            "--set",
            "eval.episodes=2",
            "--json",
        ]);
        if resume {
            args.push("--resume");
        }
        so2_madt(&args, None)
    };
    let (ok, out_text, err) = train("total_env_steps=800", false);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out_text)?;
    assert!(v[updates].as_u64().unwrap() > 0, "{v}");
    let (ok, out_text, err) = train("total_env_steps=1600", true);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out_text)?;
    assert_eq!(v["env_steps"], 1600);
    let ckpt = dir.path().join("checkpoint");
    let ckpt = ckpt.to_str().unwrap();
    let eval = [
        "evaluate",
        "--checkpoint",
        ckpt,
        "--episodes",
        "3",
        "--json",
    ];
    let (ok, out_text, err) = so2_madt(&eval, None);
    assert!(ok, "{err}");
    let r: serde_json::Value = serde_json::from_str(out_text.lines().last().unwrap())?;
    assert_eq!(
        (r["env"].as_str(), r["episodes"].as_u64()),
        (Some("smac:3m"), Some(3))
    );
    let (ok, _, err) = so2_madt(&["evaluate", "--checkpoint", ckpt, "--sample"], None);
    assert!(!ok && err.contains("greedily"), "{err}");
    Ok(())
}

/// COMA through the binary: [`trains_resumes_and_evaluates`], and `bench train --algo coma`.
#[test]
fn coma_trains_resumes_and_evaluates() -> anyhow::Result<()> {
    trains_resumes_and_evaluates("coma", "updates")?;
    let bench = ["bench", "train", "--algo", "coma", "--env", "smac:3m"];
    let (ok, out_text, err) = so2_madt(&[&bench[..], &["--steps", "800", "--json"]].concat(), None);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out_text)?;
    assert!(v["update_ms"].as_f64().unwrap() > 0.0, "{v}");
    assert!(v["update_gflop_per_s"].as_f64().unwrap() > 0.0, "{v}");
    let (ok, _, err) = so2_madt(&[&bench[..], &["--steps", "16"]].concat(), None);
    assert!(!ok && err.contains("took no update"), "{err}");
    Ok(())
}

/// QMIX through the binary: [`trains_resumes_and_evaluates`], and `bench train --algo qmix`.
#[test]
fn qmix_trains_resumes_and_evaluates() -> anyhow::Result<()> {
    trains_resumes_and_evaluates("qmix", "gradient_steps")?;
    // `bench train` times its gradient steps, and says when there was none to time.
    let bench = [
        "bench",
        "train",
        "--algo",
        "qmix",
        "--env",
        "smac:3m",
        "--set",
        "batch_size=4",
    ];
    let (ok, out_text, err) = so2_madt(&[&bench[..], &["--steps", "800", "--json"]].concat(), None);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out_text)?;
    assert!(v["update_ms"].as_f64().unwrap() > 0.0, "{v}");
    assert!(v["update_gflop_per_s"].as_f64().unwrap() > 0.0, "{v}");
    let (ok, _, err) = so2_madt(&[&bench[..], &["--steps", "16"]].concat(), None);
    assert!(!ok && err.contains("took no gradient step"), "{err}");
    Ok(())
}
