//! The example's pipeline at a tiny budget: every stage runs and the report's files and
//! numbers exist and are finite.

use so2_madt::pipeline::{BehaviourSource, PipelineConfig, run};

#[test]
fn the_whole_pipeline_writes_a_finite_report() {
    let out = std::env::temp_dir().join(format!("so2-madt-pipeline-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let mut config = PipelineConfig::smac_2s3z(&out);
    config.episodes = 24;
    config.pretrain_sets.extend(
        [
            "train.epochs=1",
            "train.max_steps_per_epoch=4",
            "train.batch_size=16",
            "model.d_model=16",
            "model.n_layers=1",
            "eval.episodes=4",
            "eval.envs=2",
        ]
        .map(String::from),
    );
    config.finetune_sets.extend(
        [
            "iterations=2",
            "envs=2",
            "episodes_per_env=1",
            "eval.episodes=2",
            "ppo.critic_warmup_iterations=1",
        ]
        .map(String::from),
    );
    let mut stages = Vec::new();
    let report = run(
        &config,
        |s| stages.push(s.to_owned()),
        &indicatif::ProgressBar::hidden(),
    )
    .unwrap();
    assert_eq!(stages.len(), 5, "{stages:?}");
    for r in [&report.pretrained, &report.finetuned] {
        assert_eq!(r.episodes, 4);
        assert!((0.0..=1.0).contains(&r.win_rate) && r.return_mean.is_finite());
        assert!(r.cost_mean.iter().all(|(_, c)| c.is_finite() && *c >= 0.0));
    }
    for file in [
        "report.json",
        "pipeline.json",
        "summary.md",
        "win_rate.svg",
        "win_rate.png",
        "return.svg",
        "cost-unit_lost.svg",
        "cost-unit_lost.png",
        "pretrain/metrics.jsonl",
        "finetune/metrics.jsonl",
        "finetune/checkpoint/model.safetensors",
    ] {
        let path = out.join(file);
        assert!(
            std::fs::metadata(&path)
                .map(|m| m.len() > 0)
                .unwrap_or(false),
            "{file}"
        );
    }
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    assert!(json["finetuned"]["win_rate"].as_f64().is_some());
    std::fs::remove_dir_all(&out).unwrap();
}

/// With a trained behaviour (as the HalfCheetah example's), the pipeline trains MAPPO first
/// and collects from its checkpoint; here on `smac:3m` at a tiny budget.
#[test]
fn the_pipeline_trains_its_behaviour_policy_first() {
    let out = std::env::temp_dir().join(format!("so2-madt-pipeline-mappo-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let mut config = PipelineConfig::smac_2s3z(&out);
    config.env = "smac:3m".into();
    config.behaviour = BehaviourSource::Mappo {
        sets: [
            "total_env_steps=800",
            "envs=2",
            "rollout_steps=200",
            "eval.episodes=1",
        ]
        .map(String::from)
        .to_vec(),
    };
    config.episodes = 6;
    config.pretrain_sets.extend(
        [
            "train.epochs=1",
            "train.max_steps_per_epoch=2",
            "train.batch_size=8",
            "model.d_model=16",
            "model.n_layers=1",
            "eval.episodes=2",
            "eval.envs=2",
        ]
        .map(String::from),
    );
    config.finetune_sets.extend(
        [
            "iterations=1",
            "envs=2",
            "episodes_per_env=1",
            "eval.episodes=2",
        ]
        .map(String::from),
    );
    let mut stages = Vec::new();
    let report = run(
        &config,
        |s| stages.push(s.to_owned()),
        &indicatif::ProgressBar::hidden(),
    )
    .unwrap();
    assert_eq!(stages.len(), config.stages());
    assert_eq!(stages[0], "training the behaviour policy (MAPPO)");
    assert_eq!(report.env, "smac:3m");
    assert!(report.seconds.behaviour > 0.0);
    assert!(out.join("behaviour/checkpoint/manifest.json").exists());
    let data = madt_data::Dataset::open(out.join("data")).unwrap();
    assert_eq!(data.manifest().behaviour.policy, "mappo");
    assert_eq!(data.len(), 6);
    assert!(report.table().contains("fine-tuned"));
    std::fs::remove_dir_all(&out).unwrap();
}

/// A behaviour the pipeline cannot collect with is a clear error: an unknown policy, and SMAC's
/// scripted policies on an env seen through global observations (they play the simulator
/// itself).
#[test]
fn behaviours_it_cannot_collect_with_are_refused() {
    let out = std::env::temp_dir().join(format!("so2-madt-pipeline-bad-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let bar = indicatif::ProgressBar::hidden();
    let mut config = PipelineConfig::smac_2s3z(&out);
    config.behaviour = BehaviourSource::Named {
        policy: "bogus".into(),
    };
    let err = format!("{:#}", run(&config, |_| {}, &bar).unwrap_err());
    assert!(
        err.contains("behaviour policy") && err.contains("bogus"),
        "{err}"
    );
    let mut config = PipelineConfig::smac_2s3z(&out);
    config.env = "smac:3m:global".into();
    let err = format!("{:#}", run(&config, |_| {}, &bar).unwrap_err());
    assert!(err.contains("scripted policies play"), "{err}");
    assert!(!out.join("data").exists(), "nothing was collected");
    std::fs::remove_dir_all(&out).unwrap();
}

#[test]
fn the_pipeline_writes_only_into_its_own_directory() {
    let root = std::env::temp_dir().join(format!("so2-madt-pipeline-own-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    // A directory that holds something else is refused, and left as it was.
    let theirs = root.join("theirs");
    std::fs::create_dir_all(theirs.join("data")).unwrap();
    std::fs::write(theirs.join("data/keep.txt"), b"mine").unwrap();
    let err = run(
        &PipelineConfig::smac_2s3z(&theirs),
        |_| {},
        &indicatif::ProgressBar::hidden(),
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("not made by the pipeline"), "{err}");
    assert_eq!(
        std::fs::read(theirs.join("data/keep.txt")).unwrap(),
        b"mine"
    );
    // A stage pointed outside the report directory at a run is not removed: the stage
    // refuses it.
    let elsewhere = root.join("elsewhere");
    std::fs::create_dir_all(elsewhere.join("checkpoint")).unwrap();
    let mut config = PipelineConfig::smac_2s3z(root.join("ours"));
    config.episodes = 4;
    config.pretrain_sets.push(format!(
        "out={}",
        toml::Value::String(elsewhere.display().to_string())
    ));
    let err = format!(
        "{:#}",
        run(&config, |_| {}, &indicatif::ProgressBar::hidden()).unwrap_err()
    );
    assert!(err.contains("already holds a run"), "{err}");
    assert!(elsewhere.join("checkpoint").exists());
    std::fs::remove_dir_all(&root).unwrap();
}
