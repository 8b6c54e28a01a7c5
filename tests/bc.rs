//! Behaviour cloning on games defined here: from data a trained MAPPO policy recorded, the
//! cloned actors play as well as it does, discrete and continuous; the checkpoint is one
//! `evaluate` takes, the same seed writes the same actors, and a run directory is never
//! written over.

use crate::games::{CueGame, MirrorGame, STEPS};
use madt_envs::MultiAgentEnv;
use so2_madt::bc::{BcConfig, train_bc_on};
use so2_madt::collect::{CollectConfig, Quality, collect_on};
use so2_madt::evaluate::{EvalConfig, env_of_checkpoint, evaluate_on};
use so2_madt::mappo::{MappoConfig, train_mappo_on};

/// A dataset of `good` episodes from a MAPPO policy trained on `env` in `dir`.
fn recorded(
    dir: &std::path::Path,
    env: &str,
    make: so2_madt::env_factory::EnvFactory<'_>,
) -> std::path::PathBuf {
    let run = dir.join("mappo");
    let config = MappoConfig {
        total_env_steps: 25_600,
        ..crate::mappo::config_for(env, &run, "")
    };
    train_mappo_on(&config, false, &indicatif::ProgressBar::hidden(), make).unwrap();
    let data = dir.join("data");
    let collect = CollectConfig {
        env: env.into(),
        policy: format!("mappo:{}", run.join("checkpoint").display())
            .parse()
            .unwrap(),
        quality: Quality::Good,
        episodes: 64,
        seed: 5,
        envs: 4,
        shard_bytes: 1 << 20,
        out: data.clone(),
    };
    collect_on(&collect, make, |_, _| {}).unwrap();
    data
}

fn bc_config(data: &std::path::Path, out: &std::path::Path) -> BcConfig {
    let text = format!(
        "dataset = \"{}\"\nout = \"{}\"\nhidden = 32\nepochs = 30\nbatch_size = 64\nlr = 0.003\n\
         [eval]\nepisodes = 16\nseed = 9\n",
        data.display(),
        out.display()
    );
    so2_madt::config::from_table(toml::from_str(&text).unwrap()).unwrap()
}

/// The cloned policy's greedy return is within 10 % of the optimum of 8, as the recorded
/// policy's is; returns the BC run directory.
fn clones(
    dir: &std::path::Path,
    env: &str,
    make: so2_madt::env_factory::EnvFactory<'_>,
) -> std::path::PathBuf {
    let data = recorded(dir, env, make);
    let out = dir.join("bc");
    let summary = train_bc_on(
        &bc_config(&data, &out),
        &indicatif::ProgressBar::hidden(),
        make,
    )
    .unwrap();
    let eval = summary.eval.expect("a final evaluation");
    assert!(
        eval.return_mean >= 0.9 * STEPS as f64,
        "{env}: the cloned policy's greedy return {} (loss {})",
        eval.return_mean,
        summary.last_loss
    );
    assert_eq!(summary.rows, 2 * summary_steps(&data));
    out
}

fn summary_steps(data: &std::path::Path) -> usize {
    madt_data::Dataset::open(data).unwrap().steps()
}

#[test]
fn bc_clones_a_discrete_policy() {
    let dir = tempfile::tempdir().unwrap();
    let make = || -> anyhow::Result<Box<dyn MultiAgentEnv>> { Ok(Box::new(CueGame::new())) };
    let out = clones(dir.path(), "test:cue-game", &make);
    // The checkpoint is one evaluate takes, on the env it records.
    let ckpt = out.join("checkpoint");
    assert_eq!(env_of_checkpoint(&ckpt).as_deref(), Some("test:cue-game"));
    let eval = EvalConfig {
        checkpoint: ckpt.clone(),
        env: "test:cue-game".into(),
        episodes: 8,
        envs: 2,
        seed: 11,
        target_return: None,
        budgets: None,
        sample: None,
    };
    let report = evaluate_on(&eval, &make, |_, _| {}).unwrap();
    assert!(
        report.return_mean >= 0.9 * STEPS as f64,
        "{}",
        report.return_mean
    );
    // `report` reads the run's evaluation line (plots need a font this machine may lack).
    let drawn = so2_madt::report::render(std::slice::from_ref(&out), &dir.path().join("report"));
    if let Err(e) = &drawn {
        assert!(format!("{e:#}").contains("font"), "{e:#}");
    }
    let summary = std::fs::read_to_string(dir.path().join("report/summary.md")).unwrap();
    let row = summary
        .lines()
        .find(|l| l.contains("bc"))
        .expect("the BC run's row");
    assert!(!row.contains("NaN"), "{row}");
    // The same seed writes the same actors; a run directory is never written over.
    let again = dir.path().join("bc-again");
    let config = bc_config(&dir.path().join("data"), &again);
    train_bc_on(&config, &indicatif::ProgressBar::hidden(), &make).unwrap();
    let weights =
        |d: &std::path::Path| std::fs::read(d.join("checkpoint/actor.safetensors")).unwrap();
    assert!(
        weights(&out) == weights(&again),
        "the same seed cloned other weights"
    );
    let refused = train_bc_on(&config, &indicatif::ProgressBar::hidden(), &make).unwrap_err();
    assert!(
        format!("{refused:#}").contains("already holds a run"),
        "{refused:#}"
    );
    let bad = BcConfig {
        lr: -1.0,
        ..bc_config(&dir.path().join("data"), &dir.path().join("bad"))
    };
    assert!(train_bc_on(&bad, &indicatif::ProgressBar::hidden(), &make).is_err());
    assert!(
        !dir.path().join("bad").exists(),
        "a refused config wrote its run directory"
    );
}

/// The continuous game's two agents answer one cue with opposite actions: one shared actor
/// tells them apart by their ids, actors of their own learn one answer each. A budget of a
/// kind the game lacks is refused before anything is written.
#[test]
fn bc_clones_a_continuous_policy() {
    let dir = tempfile::tempdir().unwrap();
    let make = || -> anyhow::Result<Box<dyn MultiAgentEnv>> { Ok(Box::new(MirrorGame::new())) };
    clones(dir.path(), "test:mirror-game", &make);
    let data = dir.path().join("data");
    let own = BcConfig {
        share_actor: false,
        ..bc_config(&data, &dir.path().join("own"))
    };
    let summary = train_bc_on(&own, &indicatif::ProgressBar::hidden(), &make).unwrap();
    let eval = summary.eval.expect("a final evaluation");
    assert!(
        eval.return_mean >= 0.9 * STEPS as f64,
        "actors of their own: greedy return {}",
        eval.return_mean
    );
    for a in 0..2 {
        let file = dir
            .path()
            .join(format!("own/checkpoint/actor-{a}.safetensors"));
        assert!(file.is_file(), "{}", file.display());
    }
    let mut typo = bc_config(&data, &dir.path().join("typo"));
    typo.budget.insert("mis".into(), 1.0);
    let e = train_bc_on(&typo, &indicatif::ProgressBar::hidden(), &make).unwrap_err();
    assert!(format!("{e:#}").contains("[budget] mis"), "{e:#}");
    assert!(
        !dir.path().join("typo").exists(),
        "a refused run wrote its directory"
    );
}
