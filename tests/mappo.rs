//! MAPPO on environments defined here, through the trainer's env factory: it learns a
//! discrete and a continuous game with known optima, PPO's ratio starts at 1 on every update,
//! and the same seed gives the same run on one and on two threads.

use madt_envs::seed::SplitMix64;
use madt_envs::{
    ActionSpace, Actions, EnvSpec, EpisodeStats, MultiAgentEnv, StepBuffers, check_discrete_actions,
};
use so2_madt::mappo::{MappoConfig, train_mappo_on};

/// A cue `c` in `0..3` is drawn every step and shown to both agents (one-hot). The team gets
/// 1 when agent 0 plays `c` and agent 1 plays `c + 1 mod 3`, and 0 otherwise: the optimum is
/// 1 a step, a uniform policy gets 1/9, and the agents must act differently on the same
/// observation (the shared actor tells them apart by their one-hot ids) with a reward only
/// for the joint action. Action 3 is never available. Episodes are truncated after 8 steps.
struct CueGame {
    spec: EnvSpec,
    episode: Episode,
    cue: usize,
}

const STEPS: usize = 8;

/// What both games keep of an episode: its statistics, the cues' stream and the step count.
struct Episode {
    stats: EpisodeStats,
    rng: SplitMix64,
    t: usize,
}

impl Episode {
    fn new() -> Self {
        Self {
            stats: EpisodeStats::new(1),
            rng: SplitMix64::new(0),
            t: 0,
        }
    }

    /// A fresh episode from `seed`, the buffers' step results cleared.
    fn reset(&mut self, seed: u64, out: &mut StepBuffers) {
        self.rng = SplitMix64::new(seed);
        self.t = 0;
        self.stats.reset();
        out.reward = 0.0;
        out.violations.fill(0.0);
        out.terminated = false;
        out.truncated = false;
    }

    /// Records a step's reward and violation; the episode is truncated after `STEPS`.
    fn step(&mut self, reward: f32, violation: f32, out: &mut StepBuffers) {
        self.t += 1;
        out.reward = reward;
        out.violations[0] = violation;
        out.terminated = false;
        out.truncated = self.t >= STEPS;
        self.stats.record(out.reward, &out.violations);
    }
}

impl CueGame {
    fn new() -> Self {
        Self {
            spec: EnvSpec {
                id: "test:cue-game".into(),
                obs_dims: vec![3, 3],
                state_dim: 3,
                action_spaces: vec![ActionSpace::Discrete { n: 4 }; 2],
                safety_kinds: vec!["miss".into()],
                episode_limit: STEPS,
            },
            episode: Episode::new(),
            cue: 0,
        }
    }

    fn observe(&mut self, out: &mut StepBuffers) {
        self.cue = self.episode.rng.below(3);
        for a in 0..2 {
            let obs = out.obs_of_mut(a);
            obs.fill(0.0);
            obs[self.cue] = 1.0;
            let avail = out.avail_of_mut(a);
            avail.fill(1);
            avail[3] = 0;
        }
        out.state.fill(0.0);
        out.state[self.cue] = 1.0;
        self.episode.stats.write(&mut out.info);
    }
}

impl MultiAgentEnv for CueGame {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64, out: &mut StepBuffers) -> madt_envs::Result<()> {
        out.check(&self.spec)?;
        self.episode.reset(seed, out);
        self.observe(out);
        Ok(())
    }

    fn step(&mut self, actions: Actions<'_>, out: &mut StepBuffers) -> madt_envs::Result<()> {
        check_discrete_actions(&self.spec, actions, &out.avail)?;
        let Actions::Discrete(a) = actions else {
            unreachable!("checked above")
        };
        let hit = a[0] as usize == self.cue && a[1] as usize == (self.cue + 1) % 3;
        self.episode
            .step(f32::from(u8::from(hit)), f32::from(u8::from(!hit)), out);
        self.observe(out);
        Ok(())
    }
}

fn config(out: &std::path::Path, extra: &str) -> MappoConfig {
    config_for("test:cue-game", out, extra)
}

fn config_for(env: &str, out: &std::path::Path, extra: &str) -> MappoConfig {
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
        &make,
        &indicatif::ProgressBar::hidden(),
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

/// A continuous game: a cue `c` in `{-0.5, 0.5}` is shown to both agents; agent 0 should
/// play `c` and agent 1 `-c` (one action dimension each, box `[-1, 1]`); the team gets
/// `1 - (a0 - c)^2 - (a1 + c)^2` a step, 1 at the optimum, about -1.6 for the starting
/// policy (means 0, std 1, clipped). Episodes are truncated after 8 steps.
struct MirrorGame {
    spec: EnvSpec,
    episode: Episode,
    cue: f32,
}

impl MirrorGame {
    fn new() -> Self {
        let space = ActionSpace::Continuous {
            dim: 1,
            low: -1.0,
            high: 1.0,
        };
        Self {
            spec: EnvSpec {
                id: "test:mirror-game".into(),
                obs_dims: vec![1, 1],
                state_dim: 1,
                action_spaces: vec![space; 2],
                safety_kinds: vec!["miss".into()],
                episode_limit: STEPS,
            },
            episode: Episode::new(),
            cue: 0.0,
        }
    }

    fn observe(&mut self, out: &mut StepBuffers) {
        self.cue = if self.episode.rng.below(2) == 0 {
            -0.5
        } else {
            0.5
        };
        out.obs.fill(self.cue);
        out.state.fill(self.cue);
        self.episode.stats.write(&mut out.info);
    }
}

impl MultiAgentEnv for MirrorGame {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64, out: &mut StepBuffers) -> madt_envs::Result<()> {
        out.check(&self.spec)?;
        self.episode.reset(seed, out);
        self.observe(out);
        Ok(())
    }

    fn step(&mut self, actions: Actions<'_>, out: &mut StepBuffers) -> madt_envs::Result<()> {
        madt_envs::check_continuous_actions(&self.spec, actions)?;
        let Actions::Continuous(a) = actions else {
            unreachable!("checked above")
        };
        let miss = (a[0] - self.cue).powi(2) + (a[1] + self.cue).powi(2);
        self.episode.step(1.0 - miss, miss, out);
        self.observe(out);
        Ok(())
    }
}

#[test]
fn mappo_learns_a_continuous_game_defined_here() {
    let dir = tempfile::tempdir().unwrap();
    let c = MappoConfig {
        total_env_steps: 25_600,
        ..config_for("test:mirror-game", dir.path(), "")
    };
    let make = || -> anyhow::Result<Box<dyn MultiAgentEnv>> { Ok(Box::new(MirrorGame::new())) };
    let summary = train_mappo_on(&c, &make, &indicatif::ProgressBar::hidden()).unwrap();
    let eval = summary.eval.expect("a final evaluation");
    assert!(
        eval.return_mean >= 0.9 * STEPS as f64,
        "greedy return {} after {} env steps",
        eval.return_mean,
        summary.env_steps
    );
    assert_ratio_one(dir.path());
    // The checkpoint's actor is a Gaussian one: not a categorical actor for `collect`.
    assert!(
        so2_madt::mappo::load_actor(&dir.path().join("checkpoint"), MirrorGame::new().spec())
            .is_err()
    );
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

/// The update's rows span several chunks of the fused MLP (2,048 agent-rows a minibatch), so
/// that the chunks run on both threads.
#[test]
fn the_same_seed_gives_the_same_run_on_one_and_two_threads() {
    let runs: Vec<_> = [1, 2]
        .iter()
        .map(|&threads| {
            let dir = tempfile::tempdir().unwrap();
            let c = config(dir.path(), "[lagrangian]\nbudget = { miss = 2.0 }\n");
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
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| train_mappo_on(&c, &make, &indicatif::ProgressBar::hidden()))
                .unwrap();
            outcome(dir.path())
        })
        .collect();
    assert!(
        !runs[0].0.is_empty() && runs[0].1.len() == 3,
        "the actor and two critics"
    );
    assert_eq!(runs[0].0, runs[1].0, "one thread and two differ");
    assert!(
        runs[0].1 == runs[1].1,
        "the weights of one thread and two differ"
    );
}
