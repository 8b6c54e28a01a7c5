//! MADDPG on environments defined here, through the trainer's env factory: it learns the
//! continuous game whose two agents must answer one cue with opposite actions, writes its run
//! directory, and refuses discrete actions.

use crate::games::{CueGame, MirrorGame, STEPS};
use madt_envs::MultiAgentEnv;
use so2_madt::maddpg::{MaddpgConfig, train_maddpg_on};

fn config(env: &str, out: &std::path::Path) -> MaddpgConfig {
    let text = format!(
        "env = \"{env}\"\nout = \"{}\"\nseed = 2\ntotal_env_steps = 16000\nenvs = 4\nhidden = 32\n\
         buffer_size = 20000\nbatch_size = 64\nactor_lr = 0.001\ncritic_lr = 0.001\n\
         learning_starts = 1000\nlog_every_steps = 2000\n[eval]\nevery_steps = 8000\n\
         episodes = 16\n",
        out.display()
    );
    so2_madt::config::from_table(toml::from_str(&text).unwrap()).unwrap()
}

/// The greedy actors reach 90 % of the game's optimum of 8 (the uniform actions it starts
/// from return about -1.3); the run directory holds the metrics and a checkpoint of every
/// network and its target.
#[test]
fn maddpg_learns_the_continuous_game() {
    let dir = tempfile::tempdir().unwrap();
    let make = || -> anyhow::Result<Box<dyn MultiAgentEnv>> { Ok(Box::new(MirrorGame::new())) };
    let c = config("test:mirror-game", dir.path());
    let summary = train_maddpg_on(&c, false, &indicatif::ProgressBar::hidden(), &make).unwrap();
    let eval = summary.eval.expect("a final evaluation");
    assert!(
        eval.return_mean >= 0.9 * STEPS as f64,
        "greedy return {} after {} env steps",
        eval.return_mean,
        summary.env_steps
    );
    assert!(summary.gradient_steps > 3000, "{}", summary.gradient_steps);
    let ckpt = dir.path().join("checkpoint");
    for file in [
        "actor-0.safetensors",
        "actor-1.safetensors",
        "target-actor-1.safetensors",
        "critic.safetensors",
        "target-critic.safetensors",
        "maddpg.json",
        "manifest.json",
    ] {
        assert!(ckpt.join(file).is_file(), "{file}");
    }
    let metrics = std::fs::read_to_string(dir.path().join("metrics.jsonl")).unwrap();
    assert_eq!(
        metrics.lines().filter(|l| l.contains("\"eval\"")).count(),
        2
    );
    // A second run into the same directory is refused, not written over.
    let again = train_maddpg_on(&c, false, &indicatif::ProgressBar::hidden(), &make);
    assert!(again.is_err());
    // `evaluate` refuses its checkpoint with the reason, not a missing file's error.
    let eval = so2_madt::evaluate::EvalConfig {
        checkpoint: ckpt,
        env: c.env.clone(),
        episodes: 2,
        envs: 1,
        seed: 5,
        target_return: None,
        budgets: None,
        sample: None,
    };
    let e = so2_madt::evaluate::evaluate_on(&eval, &make, |_, _| {}).unwrap_err();
    assert!(format!("{e:#}").contains("a MADDPG checkpoint"), "{e:#}");
}

/// A run stopped at a checkpoint and resumed (`--resume`) writes what an uninterrupted one
/// does: the same networks, targets, optimisers and replay buffer, byte for byte, and the
/// same metrics but for their wall times.
#[test]
fn a_resumed_run_goes_on_as_an_uninterrupted_one() {
    let make = || -> anyhow::Result<Box<dyn MultiAgentEnv>> { Ok(Box::new(MirrorGame::new())) };
    let bar = indicatif::ProgressBar::hidden();
    let (straight, stopped) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let run = |out: &std::path::Path, steps: u64| MaddpgConfig {
        total_env_steps: steps,
        learning_starts: 400,
        eval: so2_madt::mappo::OnlineEvalSection {
            every_steps: 1200,
            episodes: 2,
        },
        log_every_steps: 500,
        ..config("test:mirror-game", out)
    };
    train_maddpg_on(&run(straight.path(), 2400), false, &bar, &make).unwrap();
    train_maddpg_on(&run(stopped.path(), 1200), false, &bar, &make).unwrap();
    let resumed = train_maddpg_on(&run(stopped.path(), 2400), true, &bar, &make).unwrap();
    assert_eq!(resumed.env_steps, 2400);
    let names = same_runs(straight.path(), stopped.path(), "maddpg.json");
    assert!(names.iter().any(|n| n == "replay.safetensors"));
    assert!(names.iter().any(|n| n == "optimizers.safetensors"));
    // Another config than the checkpoint's (but for total_env_steps) is refused.
    let other = MaddpgConfig {
        tau: 0.01,
        ..run(stopped.path(), 3600)
    };
    let e = train_maddpg_on(&other, true, &bar, &make).unwrap_err();
    assert!(format!("{e:#}").contains("another config"), "{e:#}");
    // A checkpoint of before resumable runs (no run state: no replay buffer, no optimisers),
    // sealed as such, is refused a resume, with what it can still be used for.
    let ckpt = stopped.path().join("checkpoint");
    crate::mappo::edit_trainer_state(&ckpt, "maddpg.json", MirrorGame::new().spec(), |s| {
        s.as_object_mut().unwrap().remove("run");
    });
    let e = train_maddpg_on(&run(stopped.path(), 3600), true, &bar, &make).unwrap_err();
    assert!(format!("{e:#}").contains("the run not resumed"), "{e:#}");
}

#[test]
fn maddpg_refuses_discrete_actions() {
    let dir = tempfile::tempdir().unwrap();
    let make = || -> anyhow::Result<Box<dyn MultiAgentEnv>> { Ok(Box::new(CueGame::new())) };
    let c = config("test:cue-game", dir.path());
    let e = train_maddpg_on(&c, false, &indicatif::ProgressBar::hidden(), &make).unwrap_err();
    assert!(e.to_string().contains("continuous"), "{e}");
}

/// Asserts that the runs in `a` and `b` wrote the same: every checkpoint file byte for byte
/// but the trainer state `state_file` (the same but for the run directory) and the manifest
/// (whose hash of that file differs with it), and the same metrics but for their wall times.
/// Returns the checkpoint's file names.
pub(crate) fn same_runs(a: &std::path::Path, b: &std::path::Path, state_file: &str) -> Vec<String> {
    let files = |dir: &std::path::Path| -> Vec<(String, Vec<u8>)> {
        let mut files: Vec<(String, Vec<u8>)> = std::fs::read_dir(dir.join("checkpoint"))
            .unwrap()
            .map(|e| e.unwrap())
            .map(|e| {
                (
                    e.file_name().into_string().unwrap(),
                    std::fs::read(e.path()).unwrap(),
                )
            })
            .collect();
        files.sort();
        files
    };
    let (x, y) = (files(a), files(b));
    let names: Vec<String> = x.iter().map(|(n, _)| n.clone()).collect();
    assert_eq!(names, y.iter().map(|(n, _)| n.clone()).collect::<Vec<_>>());
    let state = |bytes: &[u8]| {
        let mut v: serde_json::Value = serde_json::from_slice(bytes).unwrap();
        v["config"].as_object_mut().unwrap().remove("out");
        v
    };
    for ((name, p), (_, q)) in x.iter().zip(&y) {
        match name.as_str() {
            n if n == state_file => assert_eq!(state(p), state(q)),
            "manifest.json" => {}
            _ => assert!(p == q, "{name} differs"),
        }
    }
    let lines = |dir: &std::path::Path| -> Vec<serde_json::Value> {
        let text = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap();
        text.lines()
            .map(|l| {
                let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
                v.as_object_mut().unwrap().remove("seconds");
                v
            })
            .collect()
    };
    assert_eq!(lines(a), lines(b));
    names
}
