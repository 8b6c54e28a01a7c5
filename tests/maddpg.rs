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
    let summary = train_maddpg_on(&c, &indicatif::ProgressBar::hidden(), &make).unwrap();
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
    let again = train_maddpg_on(&c, &indicatif::ProgressBar::hidden(), &make);
    assert!(again.is_err());
}

#[test]
fn maddpg_refuses_discrete_actions() {
    let dir = tempfile::tempdir().unwrap();
    let make = || -> anyhow::Result<Box<dyn MultiAgentEnv>> { Ok(Box::new(CueGame::new())) };
    let c = config("test:cue-game", dir.path());
    let e = train_maddpg_on(&c, &indicatif::ProgressBar::hidden(), &make).unwrap_err();
    assert!(e.to_string().contains("continuous"), "{e}");
}
