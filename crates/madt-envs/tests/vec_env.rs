//! VecEnv: auto-reset, seeding, threading independence, error paths.

use madt_envs::{
    ActionSpace, Actions, EnvError, EnvSpec, EpisodeStats, MultiAgentEnv, StepBuffers, VecEnv,
    VecEnvState, check_discrete_actions,
};

/// Each episode's length is drawn from its seed (2..=5 steps); the state carries the seed so
/// tests can see which episode an env is in. Reward = sum of actions; action 2 is masked out
/// on odd steps; violation = number of agents choosing action 1.
struct SeededEnv {
    spec: EnvSpec,
    stats: EpisodeStats,
    t: usize,
    len: usize,
    seed: u64,
    running: bool,
}

impl SeededEnv {
    fn new() -> Self {
        Self {
            spec: EnvSpec {
                id: "seeded".into(),
                obs_dims: vec![2, 2],
                state_dim: 2,
                action_spaces: vec![ActionSpace::Discrete { n: 3 }; 2],
                safety_kinds: vec!["ones".into()],
                episode_limit: 4,
            },
            stats: EpisodeStats::new(1),
            t: 0,
            len: 0,
            seed: 0,
            running: false,
        }
    }

    fn observe(&self, out: &mut StepBuffers) {
        for a in 0..2 {
            out.obs_of_mut(a)
                .copy_from_slice(&[self.t as f32, a as f32]);
            let avail = out.avail_of_mut(a);
            avail.fill(1);
            avail[2] = u8::from(self.t.is_multiple_of(2));
        }
        out.state
            .copy_from_slice(&[self.t as f32, (self.seed % 1000) as f32]);
        self.stats.write(&mut out.info);
    }
}

impl MultiAgentEnv for SeededEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64, out: &mut StepBuffers) -> madt_envs::Result<()> {
        out.check(&self.spec)?;
        self.seed = seed;
        self.len = 2 + (seed % 4) as usize;
        self.t = 0;
        self.running = true;
        self.stats.reset();
        out.reward = 0.0;
        out.violations.fill(0.0);
        out.terminated = false;
        out.truncated = false;
        self.observe(out);
        Ok(())
    }

    fn step(&mut self, actions: Actions<'_>, out: &mut StepBuffers) -> madt_envs::Result<()> {
        if !self.running {
            return Err(EnvError::NeedsReset);
        }
        check_discrete_actions(&self.spec, actions, &out.avail)?;
        let Actions::Discrete(a) = actions else {
            unreachable!()
        };
        self.t += 1;
        out.reward = a.iter().sum::<u32>() as f32;
        out.violations[0] = a.iter().filter(|&&x| x == 1).count() as f32;
        out.terminated = self.t >= self.len && self.len < self.spec.episode_limit;
        out.truncated = !out.terminated && self.t >= self.spec.episode_limit;
        self.running = !(out.terminated || out.truncated);
        self.stats.record(out.reward, &out.violations);
        self.observe(out);
        Ok(())
    }
}

fn run(threads: usize, steps: usize) -> Vec<(Vec<f32>, f32, bool, bool, f64)> {
    let envs = (0..5).map(|_| SeededEnv::new()).collect();
    let mut v = VecEnv::new(envs, 11, threads).unwrap();
    v.reset().unwrap();
    let mut log = Vec::new();
    for _ in 0..steps {
        v.step(Actions::Discrete(&[1; 10])).unwrap();
        for i in 0..v.len() {
            let b = v.buffers(i);
            log.push((
                b.state.clone(),
                b.reward,
                b.terminated,
                b.truncated,
                b.info.episode_return,
            ));
        }
    }
    log
}

#[test]
fn results_do_not_depend_on_threads() {
    assert_eq!(run(1, 40), run(2, 40));
    assert_eq!(run(2, 40), run(3, 40));
}

#[test]
fn auto_reset_keeps_the_outcome_and_the_final_observation() {
    let mut v = VecEnv::new(vec![SeededEnv::new()], 5, 1).unwrap();
    v.reset().unwrap();
    let first_seed_tag = v.buffers(0).state[1];
    let mut steps = 0;
    loop {
        v.step(Actions::Discrete(&[1, 0])).unwrap();
        steps += 1;
        if v.terminal(0).is_some() {
            break;
        }
        assert!(steps < 10, "episodes last at most 4 steps");
    }
    let terminal = v.terminal(0).unwrap();
    let now = v.buffers(0);
    // The outcome of the final step survives the reset ...
    assert!(now.done());
    assert_eq!((now.reward, now.violations[0]), (1.0, 1.0));
    assert_eq!(now.info.episode_step, steps);
    assert_eq!(now.info.episode_cost, vec![steps as f64]);
    assert_eq!(now.info.episode_return, terminal.info.episode_return);
    // ... the final observation is kept aside, and the observation is the next episode's.
    assert_eq!(terminal.state[0], steps as f32);
    assert_eq!(now.state[0], 0.0);
    assert_ne!(now.state[1], first_seed_tag);
    assert_eq!(v.episodes_started(0), 2);
    // The next step is an ordinary step of the new episode.
    v.step(Actions::Discrete(&[0, 0])).unwrap();
    assert!(v.terminal(0).is_none());
    assert_eq!(v.buffers(0).info.episode_step, 1);
}

#[test]
fn bad_actions_and_misuse_are_errors() {
    let mut v = VecEnv::new(vec![SeededEnv::new(), SeededEnv::new()], 0, 2).unwrap();
    assert_eq!(
        v.step(Actions::Discrete(&[0; 4])),
        Err(EnvError::NeedsReset)
    );
    v.reset().unwrap();
    assert!(matches!(
        v.step(Actions::Discrete(&[0; 3])),
        Err(EnvError::WrongActionCount {
            expected: 4,
            got: 3
        })
    ));
    assert!(matches!(
        v.step(Actions::Discrete(&[0, 0, 0, 7])),
        Err(EnvError::InvalidAction { agent: 1, .. })
    ));
    assert!(matches!(
        v.step(Actions::Continuous(&[0.0; 4])),
        Err(EnvError::WrongActionKind { .. })
    ));
    // Nothing moved: step 0 still allows action 2; after one step it is masked out.
    assert_eq!(v.buffers(0).info.episode_step, 0);
    v.step(Actions::Discrete(&[2, 2, 2, 2])).unwrap();
    assert!(matches!(
        v.step(Actions::Discrete(&[2, 0, 0, 0])),
        Err(EnvError::InvalidAction { agent: 0, .. })
    ));
}

#[test]
fn construction_is_validated() {
    assert!(matches!(
        VecEnv::<SeededEnv>::new(vec![], 0, 1),
        Err(EnvError::InvalidVecEnv(_))
    ));
    assert!(matches!(
        VecEnv::new(vec![SeededEnv::new()], 0, 0),
        Err(EnvError::InvalidVecEnv(_))
    ));
    let mut other = SeededEnv::new();
    other.spec.episode_limit = 9;
    assert!(matches!(
        VecEnv::new(vec![SeededEnv::new(), other], 0, 1),
        Err(EnvError::InvalidVecEnv(_))
    ));
}

#[test]
fn buffers_for_another_spec_are_refused() {
    let mut env = SeededEnv::new();
    let mut spec = env.spec().clone();
    spec.state_dim = 3;
    let mut wrong = StepBuffers::new(&spec);
    assert!(matches!(
        env.reset(0, &mut wrong),
        Err(EnvError::BufferShape {
            name: "state",
            expected: 2,
            got: 3
        })
    ));
}

/// The first available action of every agent of every env, rotated by `t` among those
/// available: a fixed, valid, varied joint action.
fn some_actions(v: &VecEnv<Box<dyn MultiAgentEnv>>, t: usize) -> Vec<u32> {
    let (n, a) = (v.spec().n_agents(), v.spec().n_actions().unwrap());
    let mut actions = Vec::with_capacity(v.len() * n);
    for i in 0..v.len() {
        for agent in 0..n {
            let avail = v.buffers(i).avail_of(agent);
            let choices: Vec<u32> = (0..a as u32).filter(|c| avail[*c as usize] == 1).collect();
            actions.push(choices[(t * 7 + agent * 3 + i) % choices.len()]);
        }
    }
    actions
}

#[test]
fn a_restored_batch_goes_on_as_the_original() {
    let make = |threads| {
        let envs = (0..3)
            .map(|_| madt_envs::make_env("smac:3m").unwrap())
            .collect();
        let mut v = VecEnv::new(envs, 5, threads).unwrap();
        v.keep_journal();
        v
    };
    let mut original = make(2);
    original.reset().unwrap();
    for t in 0..70 {
        original
            .step(Actions::Discrete(&some_actions(&original, t)))
            .unwrap();
    }
    assert!(
        (0..3).any(|i| original.episodes_started(i) > 1),
        "an episode ended before the state was taken"
    );
    let state = original.state().unwrap();
    let state: VecEnvState = serde_json::from_str(&serde_json::to_string(&state).unwrap()).unwrap();
    let mut restored = make(1);
    restored.restore(&state).unwrap();
    assert_eq!(restored.state().unwrap(), state);
    for t in 70..200 {
        let actions = some_actions(&original, t);
        original.step(Actions::Discrete(&actions)).unwrap();
        restored.step(Actions::Discrete(&actions)).unwrap();
        for i in 0..3 {
            let (a, b) = (original.buffers(i), restored.buffers(i));
            assert_eq!(
                (&a.obs, &a.state, &a.avail, a.reward, a.terminated, &a.info),
                (&b.obs, &b.state, &b.avail, b.reward, b.terminated, &b.info),
                "env {i} at step {t}"
            );
            assert_eq!(original.episodes_started(i), restored.episodes_started(i));
        }
    }
}

/// A batch of four split into shares of one and three, numbered from where each starts,
/// plays the whole batch's episodes; the shares' states joined are the whole batch's, and a
/// share restored from its slice of that state goes on as the whole batch does.
#[test]
fn shares_numbered_from_their_start_play_the_whole_batch() {
    let make = |envs: usize, first: usize| {
        let envs = (0..envs)
            .map(|_| madt_envs::make_env("smac:3m").unwrap())
            .collect();
        let mut v = VecEnv::new(envs, 5, 1).unwrap().numbered_from(first);
        v.keep_journal();
        v.reset().unwrap();
        v
    };
    let (mut whole, mut shares) = (make(4, 0), [make(1, 0), make(3, 1)]);
    let per_env = whole.spec().joint_action_len();
    let step_all = |whole: &mut VecEnv<_>, shares: &mut [VecEnv<_>], t: usize| {
        let actions = some_actions(whole, t);
        whole.step(Actions::Discrete(&actions)).unwrap();
        shares[0]
            .step(Actions::Discrete(&actions[..per_env]))
            .unwrap();
        shares[1]
            .step(Actions::Discrete(&actions[per_env..]))
            .unwrap();
    };
    let check = |whole: &VecEnv<_>, shares: &[VecEnv<_>], t: usize| {
        for g in 0..4 {
            let (share, i) = if g == 0 {
                (&shares[0], 0)
            } else {
                (&shares[1], g - 1)
            };
            let (a, b) = (whole.buffers(g), share.buffers(i));
            assert_eq!(
                (&a.obs, &a.state, &a.avail, a.reward, a.terminated, &a.info),
                (&b.obs, &b.state, &b.avail, b.reward, b.terminated, &b.info),
                "env {g} at step {t}"
            );
        }
    };
    for t in 0..70 {
        step_all(&mut whole, &mut shares, t);
        check(&whole, &shares, t);
    }
    assert!((0..4).any(|i| whole.episodes_started(i) > 1));
    let state = whole.state().unwrap();
    let parts = [shares[0].state().unwrap(), shares[1].state().unwrap()];
    assert_eq!(VecEnvState::joined(&parts).unwrap(), state);
    let mut restored = [make(1, 0), make(3, 1)];
    restored[0].restore(&state.slice(0..1).unwrap()).unwrap();
    restored[1].restore(&state.slice(1..4).unwrap()).unwrap();
    for t in 70..120 {
        step_all(&mut whole, &mut restored, t);
        check(&whole, &restored, t);
    }
    assert!(state.slice(2..5).is_err());
    let mut other = parts[1].clone();
    other.seed += 1;
    assert!(VecEnvState::joined(&[parts[0].clone(), other]).is_err());
}

#[test]
fn a_state_that_does_not_replay_is_refused() {
    let make = || {
        let envs = (0..2)
            .map(|_| madt_envs::make_env("smac:3m").unwrap())
            .collect();
        VecEnv::new(envs, 5, 1).unwrap()
    };
    let mut v = make();
    v.reset().unwrap();
    assert!(
        matches!(v.state(), Err(EnvError::InvalidVecEnv(_))),
        "no journal kept"
    );
    v.keep_journal();
    v.reset().unwrap();
    for t in 0..5 {
        v.step(Actions::Discrete(&some_actions(&v, t))).unwrap();
    }
    let state = v.state().unwrap();

    let mut tampered = state.clone();
    tampered.fingerprints[1] ^= 1;
    let err = make().restore(&tampered).unwrap_err();
    assert!(
        matches!(&err, EnvError::Replay { env: 1, message } if message.contains("not deterministic")),
        "{err}"
    );
    let mut cut = state.clone();
    cut.journals[0].discrete.pop();
    assert!(matches!(
        make().restore(&cut),
        Err(EnvError::Replay { env: 0, .. })
    ));
    let envs = (0..2)
        .map(|_| madt_envs::make_env("smac:3m").unwrap())
        .collect();
    let mut other_seed = VecEnv::new(envs, 6, 1).unwrap();
    assert!(matches!(
        other_seed.restore(&state),
        Err(EnvError::InvalidVecEnv(_))
    ));
    let mut longer = state.clone();
    longer.journals[0]
        .discrete
        .extend(std::iter::repeat_n(1, 3 * 500));
    assert!(
        matches!(
            make().restore(&longer),
            Err(EnvError::Replay { env: 0, .. })
        ),
        "actions after the episode's end (or unavailable ones) are refused"
    );
}
