//! MAPPO on environments defined here, through the trainer's env factory: it learns a
//! discrete and a continuous game with known optima, rMAPPO a game only a memory solves, PPO's
//! ratio starts at 1 on every update, and the same seed gives the same run on one and on two
//! threads.

use crate::games::{CueGame, MirrorGame, STEPS};
use madt_envs::MultiAgentEnv;
use so2_madt::collect::{CollectConfig, Quality, collect_on};
use so2_madt::evaluate::{EvalConfig, env_of_checkpoint, evaluate_on};
use so2_madt::mappo::{MappoConfig, train_mappo_on};

fn config(out: &std::path::Path, extra: &str) -> MappoConfig {
    config_for("test:cue-game", out, extra)
}

/// The tests' MAPPO config on `env` (a game of `crate::games`), with `extra` TOML after it.
pub(crate) fn config_for(env: &str, out: &std::path::Path, extra: &str) -> MappoConfig {
    let text = format!(
        "env = \"{env}\"\nout = \"{}\"\nseed = 3\ntotal_env_steps = 12800\nenvs = 8\n\
         rollout_steps = 32\nhidden = 32\n[ppo]\nepochs = 4\nminibatches = 2\n\
         entropy_coef = 0.01\nactor_lr = 0.003\ncritic_lr = 0.003\n\
         [eval]\nevery_steps = 6400\nepisodes = 16\n{extra}",
        out.display()
    );
    so2_madt::config::from_table(toml::from_str(&text).unwrap()).unwrap()
}

fn make() -> anyhow::Result<Box<dyn MultiAgentEnv>> {
    Ok(Box::new(CueGame::new()))
}

#[test]
fn mappo_learns_a_cue_game_defined_here() {
    let dir = tempfile::tempdir().unwrap();
    let summary = train_mappo_on(
        &config(dir.path(), ""),
        false,
        &indicatif::ProgressBar::hidden(),
        &make,
    )
    .unwrap();
    let eval = summary.eval.expect("a final evaluation");
    // Greedy play of the optimum returns 8 an episode; a uniform policy about 0.9.
    assert!(
        eval.return_mean >= 0.9 * STEPS as f64,
        "greedy return {} after {} env steps",
        eval.return_mean,
        summary.env_steps
    );
    let actor =
        so2_madt::mappo::load_actor(&dir.path().join("checkpoint"), CueGame::new().spec()).unwrap();
    assert_eq!(actor.dims(), (2, 3, 4));
    assert_ratio_one(dir.path());
    // A checkpoint of before resumable runs (no run state), sealed as such, is refused a
    // resume, with what it can still be used for.
    let ckpt = dir.path().join("checkpoint");
    edit_trainer_state(&ckpt, "mappo.json", CueGame::new().spec(), |s| {
        s.as_object_mut().unwrap().remove("run");
    });
    let longer = MappoConfig {
        total_env_steps: 25_600,
        ..config(dir.path(), "")
    };
    let e = train_mappo_on(&longer, true, &indicatif::ProgressBar::hidden(), &make).unwrap_err();
    assert!(format!("{e:#}").contains("not resumed"), "{e:#}");
}

/// Every update's first minibatch recomputes the log-probabilities the rollout recorded.
fn assert_ratio_one(run: &std::path::Path) {
    let text = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    let mut updates = 0;
    for line in text.lines() {
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        if v["kind"] == "train" {
            let e = v["first_ratio_error"].as_f64().unwrap();
            assert!(
                e < 1e-5,
                "PPO's ratio is off 1 by {e} at {}",
                v["env_steps"]
            );
            updates += 1;
        }
    }
    assert!(updates > 0);
}

/// Trains MAPPO (or, with a `[recurrent]` section, rMAPPO; `set` may make it HAPPO) on the
/// continuous game: its greedy return reaches 90 % of the optimum and PPO's ratio starts at 1.
/// Returns the run directory.
fn learns_the_continuous_game(recurrent: &str, set: fn(&mut MappoConfig)) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    let mut c = MappoConfig {
        total_env_steps: 25_600,
        ..config_for("test:mirror-game", dir.path(), recurrent)
    };
    set(&mut c);
    let make = || -> anyhow::Result<Box<dyn MultiAgentEnv>> { Ok(Box::new(MirrorGame::new())) };
    let summary = train_mappo_on(&c, false, &indicatif::ProgressBar::hidden(), &make).unwrap();
    let eval = summary.eval.expect("a final evaluation");
    assert!(
        eval.return_mean >= 0.9 * STEPS as f64,
        "greedy return {} after {} env steps",
        eval.return_mean,
        summary.env_steps
    );
    assert_ratio_one(dir.path());
    dir
}

/// MAPPO learns the continuous game as configured, on scaled rewards (what it reports, the
/// greedy return the helper checks against the game's optimum of 8, is the game's own
/// return), and on normalised observations and states (PPO's ratio starting at 1: the update
/// sees the inputs the actor acted on). The same seed with either setting trains other
/// weights than without: neither is ignored.
#[test]
fn mappo_learns_a_continuous_game_defined_here() {
    let plain = learns_the_continuous_game("", |_| {});
    // The checkpoint's actor is a Gaussian one: not a categorical actor for `collect`.
    assert!(
        so2_madt::mappo::load_actor(&plain.path().join("checkpoint"), MirrorGame::new().spec())
            .is_err()
    );
    let scaled = learns_the_continuous_game("", |c| c.ppo.reward_scaling = true);
    assert_ne!(outcome(scaled.path()).1, outcome(plain.path()).1);
    let normalised = learns_the_continuous_game("", |c| c.ppo.normalise_observations = true);
    assert_ne!(outcome(normalised.path()).1, outcome(plain.path()).1);
    // An actor loaded to act on raw observations would not be the one trained.
    let refused = so2_madt::mappo::load_actor(
        &normalised.path().join("checkpoint"),
        MirrorGame::new().spec(),
    )
    .unwrap_err();
    assert!(
        format!("{refused:#}").contains("normalise_observations"),
        "{refused:#}"
    );
    collects_continuous_data(normalised.path());
    collects_data_mixed_by_checkpoint(plain.path(), normalised.path());
    evaluates_the_checkpoint(normalised.path());
    // A trainer state whose config disowns the input statistics it carries (edited, and
    // sealed again) is refused: its actors would act on inputs they were not trained on.
    let ckpt = normalised.path().join("checkpoint");
    edit_trainer_state(&ckpt, "mappo.json", MirrorGame::new().spec(), |s| {
        s["config"]["ppo"]["normalise_observations"] = false.into();
    });
    let e = so2_madt::mappo::load_policy(&ckpt, MirrorGame::new().spec()).unwrap_err();
    assert!(format!("{e:#}").contains("input statistics"), "{e:#}");
}

/// `evaluate` takes a `train` checkpoint: its greedy episodes return 90 % of the optimum (the
/// bar training's final evaluation passed), and the same again; sampled ones return less. Episodes are
/// judged against the budgets given (none: every episode is within), a kind the game lacks is
/// refused, and so is a return target, which these actors do not take.
fn evaluates_the_checkpoint(run: &std::path::Path) {
    let make = || -> anyhow::Result<Box<dyn MultiAgentEnv>> { Ok(Box::new(MirrorGame::new())) };
    let ckpt = run.join("checkpoint");
    assert_eq!(
        env_of_checkpoint(&ckpt).as_deref(),
        Some("test:mirror-game")
    );
    let config = |budgets: Option<&[(&str, f32)]>, sample, target_return| EvalConfig {
        checkpoint: ckpt.clone(),
        env: "test:mirror-game".into(),
        episodes: 16,
        envs: 2,
        seed: 9,
        target_return,
        budgets: budgets.map(|b| b.iter().map(|&(k, v)| (k.to_owned(), v)).collect()),
        sample,
    };
    let run = |c: &EvalConfig| evaluate_on(c, &make, |_, _| {});
    let greedy = run(&config(None, None, None)).unwrap();
    assert_eq!((greedy.episodes, greedy.target_return), (16, None));
    assert!(
        greedy.return_mean >= 0.9 * STEPS as f64 && !greedy.sample,
        "greedy return {}",
        greedy.return_mean
    );
    assert_eq!(greedy.within_budget, 1.0);
    assert_eq!(
        run(&config(None, None, None)).unwrap().return_mean,
        greedy.return_mean
    );
    let sampled = run(&config(None, Some(true), None)).unwrap();
    assert!(
        sampled.sample && sampled.return_mean < greedy.return_mean,
        "sampled {} against greedy {}",
        sampled.return_mean,
        greedy.return_mean
    );
    // Every greedy episode misses the optimum by a little: over a budget of 0, under one of 100.
    let tight = run(&config(Some(&[("miss", 0.0)]), None, None)).unwrap();
    assert_eq!((tight.within_budget, tight.over_budget[0].1), (0.0, 1.0));
    let loose = run(&config(Some(&[("miss", 100.0)]), None, None)).unwrap();
    assert_eq!(loose.within_budget, 1.0);
    let unknown = run(&config(Some(&[("speed", 1.0)]), None, None)).unwrap_err();
    assert!(
        format!("{unknown:#}").contains("not a safety kind"),
        "{unknown:#}"
    );
    let target = run(&config(None, None, Some(4.0))).unwrap_err();
    assert!(
        format!("{target:#}").contains("--target-return"),
        "{target:#}"
    );
}

/// `mappo:DIR,DIR` draws one of the checkpoints per episode: the data is neither checkpoint's
/// alone, and the manifest names both.
fn collects_data_mixed_by_checkpoint(a: &std::path::Path, b: &std::path::Path) {
    let make = || -> anyhow::Result<Box<dyn MultiAgentEnv>> { Ok(Box::new(MirrorGame::new())) };
    let out = tempfile::tempdir().unwrap();
    let collect = |policy: String, name: &str| {
        let config = CollectConfig {
            env: "test:mirror-game".into(),
            policy: policy.parse().unwrap(),
            quality: Quality::Good,
            episodes: 16,
            seed: 5,
            envs: 2,
            shard_bytes: 1 << 20,
            out: out.path().join(name),
        };
        collect_on(&config, &make, |_, _| {}).unwrap();
        madt_data::Dataset::open(out.path().join(name)).unwrap()
    };
    let (a, b) = (a.join("checkpoint"), b.join("checkpoint"));
    let mixed = collect(format!("mappo:{},{}", a.display(), b.display()), "mixed");
    let params = &mixed.manifest().behaviour.params;
    let named: Vec<&str> = (params["checkpoints"].as_array().unwrap().iter())
        .map(|d| d.as_str().unwrap())
        .collect();
    assert_eq!(named, [a.display().to_string(), b.display().to_string()]);
    let rewards = |d: &madt_data::Dataset| -> Vec<Vec<f32>> {
        (0..d.len()).map(|e| d.episode(e).reward).collect()
    };
    let mixed_rewards = rewards(&mixed);
    for single in [a, b] {
        let alone = collect(format!("mappo:{}", single.display()), "alone");
        assert_ne!(rewards(&alone), mixed_rewards, "{}", single.display());
        std::fs::remove_dir_all(out.path().join("alone")).unwrap();
    }
    assert!(
        "mappo:a,,b"
            .parse::<so2_madt::collect::PolicyName>()
            .is_err()
    );
}

/// A continuous checkpoint records datasets (`collect --policy mappo:DIR`) with its input
/// statistics applied: good data (5 % of the agents' actions uniform in the box) returns near
/// the optimum of 8, poor data (70 %) less than half of that.
fn collects_continuous_data(run: &std::path::Path) {
    let make = || -> anyhow::Result<Box<dyn MultiAgentEnv>> { Ok(Box::new(MirrorGame::new())) };
    let policy = format!("mappo:{}", run.join("checkpoint").display());
    let collect = |quality, out: &str| {
        let config = CollectConfig {
            env: "test:mirror-game".into(),
            policy: policy.parse().unwrap(),
            quality,
            episodes: 16,
            seed: 5,
            envs: 2,
            shard_bytes: 1 << 20,
            out: run.join(out),
        };
        collect_on(&config, &make, |_, _| {}).unwrap()
    };
    let (good, poor) = (
        collect(Quality::Good, "good"),
        collect(Quality::Poor, "poor"),
    );
    assert_eq!(
        (good.episodes, good.behaviour.policy.as_str()),
        (16, "mappo")
    );
    let (g, p) = (good.measured.return_mean, poor.measured.return_mean);
    assert!(
        g >= 0.75 * STEPS as f64 && p < 0.5 * g,
        "good {g}, poor {p}"
    );
}

/// HAPPO's actors, one per agent and updated one after another, learn the continuous game,
/// whose two agents must answer the same cue with opposite actions; its checkpoint holds an
/// actor per agent, which the Actor seam's shared actor is not, and which records datasets.
#[test]
fn happo_learns_the_continuous_game() {
    let dir = learns_the_continuous_game("", |c| {
        c.share_actor = false;
        c.sequential_update = true;
    });
    let ckpt = dir.path().join("checkpoint");
    for a in 0..2 {
        assert!(ckpt.join(format!("actor-{a}.safetensors")).is_file());
    }
    let refused = so2_madt::mappo::load_actor(&ckpt, MirrorGame::new().spec()).unwrap_err();
    assert!(
        format!("{refused:#}").contains("share_actor"),
        "{refused:#}"
    );
    collects_continuous_data(dir.path());
    evaluates_the_checkpoint(dir.path());
}

/// rMAPPO's recurrent actor remembers the cue shown at an episode's first step: its greedy
/// return is above what any policy without memory can reach (3.3 of 8), and its PPO ratio
/// starts at 1 (the states recorded while acting are the ones the update's sequences start
/// from). The same run with MLPs stays at the memoryless ceiling.
#[test]
fn rmappo_learns_a_game_only_a_memory_solves() {
    let make = || -> anyhow::Result<Box<dyn MultiAgentEnv>> { Ok(Box::new(CueGame::recall())) };
    let mut returns = Vec::new();
    for recurrent in ["[recurrent]\nchunk_length = 8\n", ""] {
        let dir = tempfile::tempdir().unwrap();
        let c = MappoConfig {
            total_env_steps: 25_600,
            ..config_for("test:recall-game", dir.path(), recurrent)
        };
        let summary = train_mappo_on(&c, false, &indicatif::ProgressBar::hidden(), &make).unwrap();
        returns.push(summary.eval.expect("a final evaluation").return_mean);
        assert_ratio_one(dir.path());
        if !recurrent.is_empty() {
            // A recurrent actor cannot act one stateless step at a time through the seam.
            let e = so2_madt::mappo::load_actor(
                &dir.path().join("checkpoint"),
                CueGame::recall().spec(),
            )
            .unwrap_err();
            assert!(e.to_string().contains("recurrent"), "{e}");
        }
    }
    assert!(
        returns[0] >= 0.9 * STEPS as f64,
        "rMAPPO's greedy return {} of {STEPS}",
        returns[0]
    );
    // 1 + 7/3 in expectation; 16 episodes' mean has a standard deviation of about 0.3.
    assert!(
        returns[1] < 4.5,
        "an MLP without memory returned {} (the ceiling is 3.3): the game leaks its cue",
        returns[1]
    );
}

/// rMAPPO's Gaussian actor learns the continuous game.
#[test]
fn rmappo_learns_the_continuous_game() {
    learns_the_continuous_game("[recurrent]\nchunk_length = 8\n", |_| {});
}

/// Everything a run writes but its wall times and its directory: the metrics lines without
/// `seconds`, and the checkpoint's weights.
fn outcome(dir: &std::path::Path) -> (Vec<serde_json::Value>, Vec<Vec<u8>>) {
    let metrics = std::fs::read_to_string(dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            v.as_object_mut().unwrap().remove("seconds");
            v
        })
        .collect();
    let mut files: Vec<_> = std::fs::read_dir(dir.join("checkpoint"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "safetensors"))
        .collect();
    files.sort();
    (
        metrics,
        files.iter().map(|f| std::fs::read(f).unwrap()).collect(),
    )
}

/// The update's rows span several chunks of the fused MLP (2,048 agent-rows a minibatch), and
/// with `[recurrent]` several chunks of the GRU (256 sequences), so that the chunks run on both
/// threads.
#[test]
fn the_same_seed_gives_the_same_run_on_one_and_two_threads() {
    for network in ["", "[recurrent]\nchunk_length = 8\n"] {
        same_run_on_one_and_two_threads(network);
    }
}

fn same_run_on_one_and_two_threads(network: &str) {
    let runs: Vec<_> = [1, 2]
        .iter()
        .map(|&threads| {
            let dir = tempfile::tempdir().unwrap();
            let extra = format!("{network}[lagrangian]\nbudget = {{ miss = 2.0 }}\n");
            let c = config(dir.path(), &extra);
            let c = MappoConfig {
                total_env_steps: 2048,
                rollout_steps: 128,
                ppo: so2_madt::mappo::PpoSection {
                    minibatches: 1,
                    ..c.ppo.clone()
                },
                ..c
            };
            assert!(c.envs * c.rollout_steps * 2 > 2 * madt_model::kernels::CHUNK_ROWS);
            assert!(c.envs * c.rollout_steps * 2 / 8 > 2 * madt_model::kernels::GRU_CHUNK_ROWS);
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| train_mappo_on(&c, false, &indicatif::ProgressBar::hidden(), &make))
                .unwrap();
            outcome(dir.path())
        })
        .collect();
    assert!(
        !runs[0].0.is_empty() && runs[0].1.len() == 4,
        "the actor, two critics and their optimisers"
    );
    assert_eq!(runs[0].0, runs[1].0, "one thread and two differ");
    assert!(
        runs[0].1 == runs[1].1,
        "the weights of one thread and two differ"
    );
}

/// MAPPO-L's multiplier follows the gap to `bound_scale * budget`: from the same first
/// rollout, gradient ascent moves `lambda` by `lr * (cost / budget - bound_scale)`, so two
/// runs that differ only in the bound differ by `lr * (1 - 0.25)` after it.
/// `evaluate` judges a MAPPO-L checkpoint's episodes against its own budget unless a
/// `--budget` of that kind overrides it.
fn evaluates_against_its_budget(ckpt: &std::path::Path) {
    let config = |budgets: Option<Vec<(String, f32)>>| EvalConfig {
        checkpoint: ckpt.to_path_buf(),
        env: "test:cue-game".into(),
        episodes: 4,
        envs: 2,
        seed: 9,
        target_return: None,
        budgets,
        sample: None,
    };
    let own = evaluate_on(&config(None), &make, |_, _| {}).unwrap();
    assert_eq!(own.budgets, vec![("miss".to_owned(), 2.0)]);
    let given = evaluate_on(&config(Some(vec![("miss".into(), 0.5)])), &make, |_, _| {}).unwrap();
    assert_eq!(given.budgets, vec![("miss".to_owned(), 0.5)]);
    let nan = evaluate_on(
        &config(Some(vec![("miss".into(), f32::NAN)])),
        &make,
        |_, _| {},
    );
    assert!(format!("{:#}", nan.unwrap_err()).contains("finite"));
}

#[test]
fn mappo_l_aims_its_multiplier_at_the_bound() {
    let lambdas: Vec<f64> = ["", "bound_scale = 0.25\n"]
        .iter()
        .map(|bound| {
            let dir = tempfile::tempdir().unwrap();
            let extra = format!(
                "[lagrangian]\nbudget = {{ miss = 2.0 }}\n{bound}multiplier = {{ init = 1.0, \
                 max = 100.0, rule = \"gradient_ascent\", lr = 0.5 }}\n"
            );
            let c = config(dir.path(), &extra);
            let c = MappoConfig {
                total_env_steps: (c.envs * c.rollout_steps) as u64,
                ..c
            };
            train_mappo_on(&c, false, &indicatif::ProgressBar::hidden(), &make).unwrap();
            evaluates_against_its_budget(&dir.path().join("checkpoint"));
            let metrics = std::fs::read_to_string(dir.path().join("metrics.jsonl")).unwrap();
            let first: serde_json::Value = metrics
                .lines()
                .map(|l| serde_json::from_str(l).unwrap())
                .find(|v: &serde_json::Value| v["kind"] == "train")
                .expect("a train line");
            first["lambda"][0].as_f64().unwrap()
        })
        .collect();
    // lambda = 1 + 0.5 (cost / 2 - bound) stays above 0 for any cost >= 0: no clamp.
    assert!(
        (lambdas[1] - lambdas[0] - 0.5 * 0.75).abs() < 1e-6,
        "lambda after the first rollout: {lambdas:?}"
    );
    let dir = tempfile::tempdir().unwrap();
    let c = config(
        dir.path(),
        "[lagrangian]\nbudget = { miss = 2.0 }\nbound_scale = 0.0\n",
    );
    let e = c.validate().unwrap_err().to_string();
    assert!(e.contains("bound_scale"), "{e}");
}

/// Edits the JSON trainer state `file` of the checkpoint `ckpt` (of an env of `spec`) with
/// `edit`, then seals the checkpoint again: a state no command writes, for the refusals that
/// only such a state reaches.
pub(crate) fn edit_trainer_state(
    ckpt: &std::path::Path,
    file: &str,
    spec: &madt_envs::EnvSpec,
    edit: impl FnOnce(&mut serde_json::Value),
) {
    let path = ckpt.join(file);
    let mut state: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    edit(&mut state);
    std::fs::write(&path, serde_json::to_vec(&state).unwrap()).unwrap();
    so2_madt::run_dir::write_manifest(ckpt, Some(spec)).unwrap();
}
