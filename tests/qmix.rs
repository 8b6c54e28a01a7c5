//! QMIX on the games defined here, through the trainer's env factory: it learns the cue game
//! (a team reward only for the one right joint action) and the recall game (a cue shown once,
//! to be acted on for the rest of the episode: only a recurrent agent can), writes its run
//! directory, resumes exactly, and refuses continuous actions.

use crate::games::{CueGame, MirrorGame, STEPS};
use madt_envs::MultiAgentEnv;
use so2_madt::qmix::{QmixConfig, train_qmix_on};

fn config(env: &str, out: &std::path::Path) -> QmixConfig {
    let text = format!(
        "env = \"{env}\"\nout = \"{}\"\nseed = 1\ntotal_env_steps = 24000\nenvs = 4\n\
         rnn_hidden_dim = 32\nmixing_embed_dim = 8\nhypernet_embed = 16\nbuffer_size = 500\n\
         batch_size = 16\nepisodes_per_update = 1\nepsilon_anneal_time = 8000\n\
         target_update_interval = 50\nlr = 0.001\nlog_every_steps = 4000\n[eval]\n\
         every_steps = 12000\nepisodes = 16\n",
        out.display()
    );
    so2_madt::config::from_table(toml::from_str(&text).unwrap()).unwrap()
}

/// On both games the greedy agents reach 90 % of the optimum of 8 an episode (uniform
/// actions get 8 / 9 on the cue game; a memoryless agent at most 3.3 on the recall game);
/// the run directory holds the metrics and every network, its target and the replay.
#[test]
fn qmix_learns_the_cue_and_recall_games() {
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
        let summary = train_qmix_on(&c, false, &indicatif::ProgressBar::hidden(), &make).unwrap();
        let eval = summary.eval.expect("a final evaluation");
        assert!(
            eval.return_mean >= 0.9 * STEPS as f64,
            "recall {recall}: greedy return {} after {} env steps",
            eval.return_mean,
            summary.env_steps
        );
        assert_eq!(summary.episodes, 24000 / STEPS as u64);
        let ckpt = dir.path().join("checkpoint");
        for file in [
            "agent.safetensors",
            "target-agent.safetensors",
            "mixer.safetensors",
            "target-mixer.safetensors",
            "optimizer.safetensors",
            "replay.safetensors",
            "qmix.json",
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
        let again = train_qmix_on(&c, false, &indicatif::ProgressBar::hidden(), &make);
        assert!(again.is_err());
        // `evaluate` plays the checkpoint's agents greedily on episodes of another seed.
        let report = greedy_episodes(ckpt, &c.env, &make);
        assert!(
            report.return_mean >= 0.9 * STEPS as f64 && report.episodes == 12,
            "recall {recall}: evaluate's greedy return {}",
            report.return_mean
        );
    }
}

/// 12 episodes of seed 77 (no run's) of the agents of the checkpoint `ckpt` on `make`'s
/// environments `env`, through `evaluate`.
pub(crate) fn greedy_episodes(
    ckpt: std::path::PathBuf,
    env: &str,
    make: so2_madt::env_factory::EnvFactory<'_>,
) -> so2_madt::evaluate::EvalReport {
    let eval_config = so2_madt::evaluate::EvalConfig {
        checkpoint: ckpt,
        env: env.to_owned(),
        episodes: 12,
        envs: 3,
        seed: 77,
        target_return: None,
        budgets: None,
        sample: None,
    };
    so2_madt::evaluate::evaluate_on(&eval_config, make, |_, _| {}).unwrap()
}

/// A run stopped at a checkpoint (mid-episode in some environments) and resumed writes what
/// an uninterrupted one does: the same networks, targets, optimiser and replay, byte for
/// byte, and the same metrics but for their wall times; another config is refused.
#[test]
fn a_resumed_qmix_run_goes_on_as_an_uninterrupted_one() {
    let make = || -> anyhow::Result<Box<dyn MultiAgentEnv>> { Ok(Box::new(CueGame::recall())) };
    let bar = indicatif::ProgressBar::hidden();
    let (straight, stopped) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    // 3 environments: 1,002 steps is 334 steps each, not a multiple of the 8-step episodes.
    let run = |out: &std::path::Path, steps: u64| QmixConfig {
        total_env_steps: steps,
        envs: 3,
        eval: so2_madt::mappo::OnlineEvalSection {
            every_steps: 1002,
            episodes: 3,
        },
        log_every_steps: 300,
        ..config("test:recall-game", out)
    };
    train_qmix_on(&run(straight.path(), 2004), false, &bar, &make).unwrap();
    train_qmix_on(&run(stopped.path(), 1002), false, &bar, &make).unwrap();
    let resumed = train_qmix_on(&run(stopped.path(), 2004), true, &bar, &make).unwrap();
    assert_eq!(resumed.env_steps, 2004);
    assert!(resumed.gradient_steps > 100, "{}", resumed.gradient_steps);
    crate::maddpg::same_runs(straight.path(), stopped.path(), "qmix.json");
    let other = QmixConfig {
        double_q: false,
        ..run(stopped.path(), 3006)
    };
    let e = train_qmix_on(&other, true, &bar, &make).unwrap_err();
    assert!(format!("{e:#}").contains("another config"), "{e:#}");
}

/// Continuous actions have no Q value per action: refused before anything is written.
#[test]
fn qmix_refuses_continuous_actions() {
    let dir = tempfile::tempdir().unwrap();
    let make = || -> anyhow::Result<Box<dyn MultiAgentEnv>> { Ok(Box::new(MirrorGame::new())) };
    let c = config("test:mirror-game", &dir.path().join("run"));
    let e = train_qmix_on(&c, false, &indicatif::ProgressBar::hidden(), &make).unwrap_err();
    assert!(format!("{e:#}").contains("discrete"), "{e:#}");
    assert!(!dir.path().join("run").exists());
}
