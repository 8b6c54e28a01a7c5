//! Small games with known optima, defined in the tests and trained through the pipelines' env
//! factories: the seams a user's own environment plugs into.

use madt_envs::seed::SplitMix64;
use madt_envs::{
    ActionSpace, Actions, EnvSpec, EpisodeStats, MultiAgentEnv, StepBuffers, check_discrete_actions,
};

/// A cue `c` in `0..3` is drawn every step and shown to both agents (one-hot). The team gets
/// 1 when agent 0 plays `c` and agent 1 plays `c + 1 mod 3`, and 0 otherwise: the optimum is
/// 1 a step, a uniform policy gets 1/9, and the agents must act differently on the same
/// observation (the shared actor tells them apart by their one-hot ids) with a reward only
/// for the joint action. Action 3 is never available. Episodes are truncated after 8 steps.
///
/// [`CueGame::recall`] is the game of memory: one cue an episode, shown (one-hot, with a flag
/// saying it is shown) at the first step only. A recurrent policy can score 1 a step (8 an
/// episode); one that sees only the current observation can do no better than guessing after
/// the first step: `1 + 7 / 3 = 3.3` an episode.
pub struct CueGame {
    spec: EnvSpec,
    episode: Episode,
    cue: usize,
    recall: bool,
}

pub const STEPS: usize = 8;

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
    pub fn new() -> Self {
        Self::with(false)
    }

    /// The game of memory (`test:recall-game`).
    pub fn recall() -> Self {
        Self::with(true)
    }

    fn with(recall: bool) -> Self {
        let (id, dim) = if recall {
            ("test:recall-game", 4)
        } else {
            ("test:cue-game", 3)
        };
        Self {
            spec: EnvSpec {
                id: id.into(),
                obs_dims: vec![dim, dim],
                state_dim: dim,
                action_spaces: vec![ActionSpace::Discrete { n: 4 }; 2],
                safety_kinds: vec!["miss".into()],
                episode_limit: STEPS,
            },
            episode: Episode::new(),
            cue: 0,
            recall,
        }
    }

    fn observe(&mut self, out: &mut StepBuffers) {
        let shown = !self.recall || self.episode.t == 0;
        if !self.recall {
            self.cue = self.episode.rng.below(3);
        }
        for a in 0..2 {
            let obs = out.obs_of_mut(a);
            obs.fill(0.0);
            if shown {
                obs[self.cue] = 1.0;
            }
            if self.recall {
                obs[3] = f32::from(u8::from(shown));
            }
            let avail = out.avail_of_mut(a);
            avail.fill(1);
            avail[3] = 0;
        }
        // The critic sees the cue throughout: the state is the team's, the memory the actor's.
        out.state.fill(0.0);
        out.state[self.cue] = 1.0;
        if self.recall {
            out.state[3] = f32::from(u8::from(shown));
        }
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
        if self.recall {
            self.cue = self.episode.rng.below(3);
        }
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

/// A continuous game: a cue `c` in `{-0.5, 0.5}` is shown to both agents; agent 0 should
/// play `c` and agent 1 `-c` (one action dimension each, box `[-1, 1]`); the team gets
/// `1 - (a0 - c)^2 - (a1 + c)^2` a step, 1 at the optimum, about -1.6 for the starting
/// policy (means 0, std 1, clipped). Episodes are truncated after 8 steps.
pub struct MirrorGame {
    spec: EnvSpec,
    episode: Episode,
    cue: f32,
}

impl MirrorGame {
    pub fn new() -> Self {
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
