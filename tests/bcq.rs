//! BCQ-MA on the cue game from episodes of near-uniformly random actions (an untrained MAPPO
//! actor's samples): every action is about as likely in the data, so the filter allows them
//! all and the Q-learning must find the one
//! right joint action (a team reward 1 in 9 of the data's steps); the checkpoint is one
//! `evaluate` takes, and a run directory is never written over.

use crate::games::{CueGame, MirrorGame, STEPS};
use madt_envs::MultiAgentEnv;
use so2_madt::bcq::{BcqConfig, train_bcq_on};
use so2_madt::collect::{CollectConfig, Quality, collect_on};
use so2_madt::evaluate::{EvalConfig, env_of_checkpoint, evaluate_on};
use so2_madt::mappo::{MappoConfig, PpoSection, train_mappo_on};

/// `episodes` episodes (collection seed and environments as given) of a MAPPO actor on
/// `env` that one rollout at a negligible rate left at its near-uniform start, recorded under
/// `dir`; returns the dataset's directory.
fn untrained_episodes(
    dir: &std::path::Path,
    env: &str,
    make: so2_madt::env_factory::EnvFactory<'_>,
    (episodes, seed, envs): (usize, u64, usize),
) -> std::path::PathBuf {
    let run = dir.join("mappo");
    let untrained = MappoConfig {
        total_env_steps: 256,
        ..crate::mappo::config_for(env, &run, "")
    };
    let untrained = MappoConfig {
        ppo: PpoSection {
            actor_lr: 1e-9,
            ..untrained.ppo.clone()
        },
        ..untrained
    };
    train_mappo_on(&untrained, false, &indicatif::ProgressBar::hidden(), make).unwrap();
    let data = dir.join("data");
    let collect = CollectConfig {
        env: env.into(),
        policy: format!("mappo:{}", run.join("checkpoint").display())
            .parse()
            .unwrap(),
        quality: Quality::Good,
        episodes,
        seed,
        envs,
        shard_bytes: 1 << 20,
        out: data.clone(),
    };
    collect_on(&collect, make, |_, _| {}).unwrap();
    data
}

/// Continuous actions have no Q value per action: a dataset of them is refused before
/// anything is written.
#[test]
fn bcq_refuses_a_dataset_of_continuous_actions() {
    let dir = tempfile::tempdir().unwrap();
    let make = || -> anyhow::Result<Box<dyn MultiAgentEnv>> { Ok(Box::new(MirrorGame::new())) };
    // A dataset of continuous actions: an untrained MAPPO actor's (Gaussian) samples.
    let data = untrained_episodes(dir.path(), "test:mirror-game", &make, (4, 1, 2));
    let out = dir.path().join("bcq");
    let text = format!(
        "dataset = \"{}\"\nout = \"{}\"\nbatch_size = 2\n",
        data.display(),
        out.display()
    );
    let config: BcqConfig = so2_madt::config::from_table(toml::from_str(&text).unwrap()).unwrap();
    let e = train_bcq_on(&config, &indicatif::ProgressBar::hidden(), &make).unwrap_err();
    assert!(format!("{e:#}").contains("discrete"), "{e:#}");
    assert!(!out.exists());
}

#[test]
fn bcq_learns_the_optimum_from_random_episodes() {
    let dir = tempfile::tempdir().unwrap();
    let make = || -> anyhow::Result<Box<dyn MultiAgentEnv>> { Ok(Box::new(CueGame::new())) };
    let data = untrained_episodes(dir.path(), "test:cue-game", &make, (200, 3, 4));
    let out = dir.path().join("bcq");
    // The game's future does not depend on the actions (its cues are drawn anew each step,
    // and episodes are truncated, so bootstrapped): a short horizon keeps the values, and
    // their errors, near the one-step payoff whose argmax is the optimum. (At gamma 0.5 the
    // greedy return is about 6.7 of 8 after as many steps: the bootstrapped targets' noise.)
    let text = format!(
        "dataset = \"{}\"\nout = \"{}\"\nseed = 4\nrnn_hidden_dim = 32\nmixing_embed_dim = 8\n\
         hypernet_embed = 16\ngradient_steps = 3000\nbatch_size = 16\nlr = 0.001\ngamma = 0.2\n\
         target_update_interval = 100\n[behaviour]\nhidden = 32\nepochs = 5\nbatch_size = 64\n\
         [eval]\nepisodes = 16\nseed = 9\n",
        data.display(),
        out.display()
    );
    let config: BcqConfig = so2_madt::config::from_table(toml::from_str(&text).unwrap()).unwrap();
    let summary = train_bcq_on(&config, &indicatif::ProgressBar::hidden(), &make).unwrap();
    let eval = summary.eval.expect("a final evaluation");
    assert!(
        eval.return_mean >= 0.9 * STEPS as f64,
        "greedy return {} (the data's is about 8 / 9; TD loss {})",
        eval.return_mean,
        summary.last_loss
    );
    // Truncated episodes lose their last step, not the episode.
    assert_eq!(summary.episodes, 200);
    let ckpt = out.join("checkpoint");
    assert_eq!(env_of_checkpoint(&ckpt).as_deref(), Some("test:cue-game"));
    let again = EvalConfig {
        checkpoint: ckpt,
        env: "test:cue-game".into(),
        episodes: 8,
        envs: 2,
        seed: 11,
        target_return: None,
        budgets: None,
        sample: None,
    };
    let report = evaluate_on(&again, &make, |_, _| {}).unwrap();
    assert!(
        report.return_mean >= 0.9 * STEPS as f64,
        "{}",
        report.return_mean
    );
    let sampled = EvalConfig {
        sample: Some(true),
        ..again
    };
    assert!(evaluate_on(&sampled, &make, |_, _| {}).is_err());
    // A second run into the same directory is refused, not written over.
    assert!(train_bcq_on(&config, &indicatif::ProgressBar::hidden(), &make).is_err());
    // A dataset of fewer episodes than a batch is refused before anything is written.
    let small = BcqConfig {
        batch_size: 500,
        out: dir.path().join("too-few"),
        ..config.clone()
    };
    let e = train_bcq_on(&small, &indicatif::ProgressBar::hidden(), &make).unwrap_err();
    assert!(format!("{e:#}").contains("fewer than batch_size"), "{e:#}");
    assert!(!small.out.exists());
}
