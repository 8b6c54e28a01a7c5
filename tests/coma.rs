//! COMA on the games defined here, through the trainer's env factory: it learns the cue game
//! (a team reward only for the one right joint action) and the recall game (a cue shown once,
//! to be acted on for the rest of the episode: only a recurrent agent can), writes its run
//! directory, resumes exactly, and refuses continuous actions.

use crate::games::{CueGame, MirrorGame, STEPS};
use madt_envs::MultiAgentEnv;
use so2_madt::coma::{ComaConfig, train_coma_on};

fn config(env: &str, out: &std::path::Path) -> ComaConfig {
    let text = format!(
        "env = \"{env}\"\nout = \"{}\"\nseed = 1\ntotal_env_steps = 24000\nenvs = 4\n\
         batch_size = 8\nrnn_hidden_dim = 32\ncritic_hidden_dim = 32\n\
         epsilon_anneal_time = 8000\ntarget_update_interval = 100\nlr = 0.001\n\
         critic_lr = 0.001\nlog_every_steps = 4000\n[eval]\nevery_steps = 12000\n\
         episodes = 16\n",
        out.display()
    );
    so2_madt::config::from_table(toml::from_str(&text).unwrap()).unwrap()
}

/// On both games the greedy agents reach 90 % of the optimum of 8 an episode (uniform
/// actions get 8 / 9 on the cue game; a memoryless agent at most 3.3 on the recall game);
/// the run directory holds the metrics, the policy, the critic and its target, and
/// `evaluate` plays the checkpoint.
#[test]
fn coma_learns_the_cue_and_recall_games() {
    for recall in [false, true] {
        let dir = tempfile::tempdir().unwrap();
        let game = move || {
            if recall {
                CueGame::recall()
            } else {
                CueGame::new()
            }
        };
        let make = move || -> anyhow::Result<Box<dyn MultiAgentEnv>> { Ok(Box::new(game())) };
        let c = config(&game().spec().id, dir.path());
        let summary = train_coma_on(&c, false, &indicatif::ProgressBar::hidden(), &make).unwrap();
        let eval = summary.eval.expect("a final evaluation");
        assert!(
            eval.return_mean >= 0.9 * STEPS as f64,
            "recall {recall}: greedy return {} after {} env steps",
            eval.return_mean,
            summary.env_steps
        );
        let episodes = 24000 / STEPS as u64;
        assert_eq!(summary.episodes, episodes);
        assert_eq!(summary.updates, episodes / 8);
        // One critic step per time step of each batch.
        assert_eq!(summary.critic_steps, summary.updates * STEPS as u64);
        let ckpt = dir.path().join("checkpoint");
        for file in [
            "agent.safetensors",
            "critic.safetensors",
            "target-critic.safetensors",
            "optimizer.safetensors",
            "batch.safetensors",
            "coma.json",
            "manifest.json",
        ] {
            assert!(ckpt.join(file).is_file(), "{file}");
        }
        let again = train_coma_on(&c, false, &indicatif::ProgressBar::hidden(), &make);
        assert!(again.is_err());
        // `report --lines train` reads its six training lines (plots need a font this machine
        // may lack).
        let report = dir.path().join("report");
        let runs = [dir.path().to_path_buf()];
        if let Err(e) = so2_madt::report::render_lines(&runs, &report, "train") {
            assert!(format!("{e:#}").contains("font"), "{e:#}");
        }
        let summary = std::fs::read_to_string(report.join("summary.md")).unwrap();
        assert!(summary.contains(" | 6 | "), "{summary}");
        let report = crate::qmix::greedy_episodes(ckpt, &c.env, &make);
        assert!(
            report.return_mean >= 0.9 * STEPS as f64 && report.episodes == 12,
            "recall {recall}: evaluate's greedy return {}",
            report.return_mean
        );
    }
}

/// A run stopped at a checkpoint (mid-episode in some environments, a batch half gathered)
/// and resumed writes what an uninterrupted one does: the same policy, critic, target,
/// optimisers and gathered episodes, byte for byte, and the same metrics but for their wall
/// times; another config is refused.
#[test]
fn a_resumed_coma_run_goes_on_as_an_uninterrupted_one() {
    let make = || -> anyhow::Result<Box<dyn MultiAgentEnv>> { Ok(Box::new(CueGame::recall())) };
    let bar = indicatif::ProgressBar::hidden();
    let (straight, stopped) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    // 3 environments: 1,002 steps is 334 steps each, not a multiple of the 8-step episodes,
    // and 125 episodes, not a multiple of the batch.
    let run = |out: &std::path::Path, steps: u64| ComaConfig {
        total_env_steps: steps,
        envs: 3,
        eval: so2_madt::mappo::OnlineEvalSection {
            every_steps: 1002,
            episodes: 3,
        },
        log_every_steps: 300,
        target_update_interval: 20,
        ..config("test:recall-game", out)
    };
    train_coma_on(&run(straight.path(), 2004), false, &bar, &make).unwrap();
    train_coma_on(&run(stopped.path(), 1002), false, &bar, &make).unwrap();
    let resumed = train_coma_on(&run(stopped.path(), 2004), true, &bar, &make).unwrap();
    assert_eq!(resumed.env_steps, 2004);
    // 249 episodes end three at a time: an update per nine, the ninth left out.
    assert_eq!(resumed.updates, 27);
    crate::maddpg::same_runs(straight.path(), stopped.path(), "coma.json");
    let other = ComaConfig {
        td_lambda: 0.5,
        ..run(stopped.path(), 3006)
    };
    let e = train_coma_on(&other, true, &bar, &make).unwrap_err();
    assert!(format!("{e:#}").contains("another config"), "{e:#}");
}

/// Continuous actions have no policy over a finite set: refused before anything is written.
#[test]
fn coma_refuses_continuous_actions() {
    let dir = tempfile::tempdir().unwrap();
    let make = || -> anyhow::Result<Box<dyn MultiAgentEnv>> { Ok(Box::new(MirrorGame::new())) };
    let c = config("test:mirror-game", &dir.path().join("run"));
    let e = train_coma_on(&c, false, &indicatif::ProgressBar::hidden(), &make).unwrap_err();
    assert!(format!("{e:#}").contains("discrete"), "{e:#}");
    assert!(!dir.path().join("run").exists());
}
