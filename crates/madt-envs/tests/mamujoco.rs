//! Multi-agent MuJoCo: the env checker on every task, determinism by seed, VecEnv, errors.
#![cfg(feature = "mujoco")]

use madt_envs::mamujoco::{MaMujocoEnv, TASKS, Task};
use madt_envs::{Actions, EnvError, MultiAgentEnv, StepBuffers, check_env, make_env, make_vec_env};

#[test]
fn every_task_passes_the_env_checker() {
    for task in TASKS {
        let mut env = MaMujocoEnv::from_id(&task.id()).unwrap();
        assert_eq!(env.spec(), &task.spec());
        let report = check_env(&mut env, 3, 2).unwrap_or_else(|e| panic!("{}: {e}", task.id()));
        assert_eq!(report.episodes, 2);
    }
}

/// `<id>:global` is the task with every agent observing the state (MaMuJoCo codebases'
/// `agent_obsk = None`, the single-agent observation): the same rewards and costs, step for
/// step.
#[test]
fn global_observations_are_the_state_of_the_same_task() {
    for task in TASKS {
        let id = format!("{}:global", task.id());
        let mut env = make_env(&id).unwrap();
        let spec = env.spec().clone();
        assert_eq!(spec.obs_dims, vec![spec.state_dim; spec.n_agents()], "{id}");
        check_env(&mut env, 3, 1).unwrap_or_else(|e| panic!("{id}: {e}"));
        let (plain, global) = (rollout(&task.id(), 5, 50), rollout(&id, 5, 50));
        assert_eq!(plain.len(), global.len(), "{id}");
        for ((_, r, c), (obs, rg, cg)) in plain.iter().zip(&global) {
            assert_eq!((r, c), (rg, cg), "{id}");
            assert_eq!(obs.len(), spec.n_agents() * spec.state_dim, "{id}");
        }
        let mut out = StepBuffers::new(&spec);
        env.reset(5, &mut out).unwrap();
        for row in out.obs.chunks_exact(spec.state_dim) {
            assert_eq!(row, out.state.as_slice(), "{id}");
        }
    }
}

fn rollout(id: &str, seed: u64, steps: usize) -> Vec<(Vec<f32>, f32, f32)> {
    let mut env = make_env(id).unwrap();
    let spec = env.spec().clone();
    let mut out = StepBuffers::new(&spec);
    env.reset(seed, &mut out).unwrap();
    let mut trace = vec![(out.obs.clone(), 0.0, 0.0)];
    for t in 0..steps {
        let actions: Vec<f32> = (0..spec.joint_action_len())
            .map(|i| ((t * 7 + i * 3) as f32 * 0.37).sin())
            .collect();
        env.step(Actions::Continuous(&actions), &mut out).unwrap();
        trace.push((out.obs.clone(), out.reward, out.violations[0]));
        if out.done() {
            break;
        }
    }
    trace
}

#[test]
fn same_seed_same_episode_other_seed_other_start() {
    for id in [
        "mamujoco:HalfCheetah-2x3",
        "mamujoco:Ant-4x2",
        "mamujoco:Hopper-3x1",
    ] {
        assert_eq!(rollout(id, 11, 40), rollout(id, 11, 40), "{id}");
        assert_ne!(
            rollout(id, 11, 0),
            rollout(id, 12, 0),
            "{id}: the reset noise ignores the seed"
        );
    }
}

#[test]
fn walker_falls_and_terminates_before_the_limit() {
    // Full torque on every joint topples the walker within a few hundred steps.
    let mut env = MaMujocoEnv::from_id("mamujoco:Walker2d-2x3").unwrap();
    let spec = env.spec().clone();
    let mut out = StepBuffers::new(&spec);
    env.reset(0, &mut out).unwrap();
    let actions = vec![1.0f32; spec.joint_action_len()];
    let mut steps = 0;
    while !out.done() {
        env.step(Actions::Continuous(&actions), &mut out).unwrap();
        steps += 1;
    }
    assert!(out.terminated && !out.truncated && steps < spec.episode_limit);
    assert_eq!(
        env.step(Actions::Continuous(&actions), &mut out),
        Err(EnvError::NeedsReset)
    );
}

#[test]
fn vec_env_runs_continuous_tasks_and_resets_them() {
    let mut vec = make_vec_env("mamujoco:Hopper-3x1", 3, 5).unwrap();
    vec.reset().unwrap();
    let per_env = vec.spec().joint_action_len();
    let actions = vec![0.8f32; 3 * per_env];
    for _ in 0..200 {
        vec.step(Actions::Continuous(&actions)).unwrap();
    }
    // Hopper falls under constant torque: every env has finished at least one episode.
    assert!((0..3).all(|i| vec.episodes_started(i) > 1));
}

#[test]
fn a_restored_batch_of_physics_goes_on_as_the_original() {
    // MuJoCo's state is not saved: the running episodes are replayed from their actions.
    let make = || {
        let mut v = make_vec_env("mamujoco:Hopper-3x1", 3, 5).unwrap();
        v.keep_journal();
        v
    };
    let per_env = make().spec().joint_action_len();
    let actions = |t: usize| -> Vec<f32> {
        (0..3 * per_env)
            .map(|i| ((t * 7 + i * 3) as f32 * 0.37).sin())
            .collect()
    };
    let mut original = make();
    original.reset().unwrap();
    for t in 0..150 {
        original.step(Actions::Continuous(&actions(t))).unwrap();
    }
    assert!((0..3).any(|i| original.episodes_started(i) > 1));
    let mut restored = make();
    restored.restore(&original.state().unwrap()).unwrap();
    for t in 150..300 {
        original.step(Actions::Continuous(&actions(t))).unwrap();
        restored.step(Actions::Continuous(&actions(t))).unwrap();
        for i in 0..3 {
            let (a, b) = (original.buffers(i), restored.buffers(i));
            assert_eq!(
                (&a.obs, &a.state, a.reward, &a.violations, a.terminated),
                (&b.obs, &b.state, b.reward, &b.violations, b.terminated),
                "env {i} at step {t}"
            );
        }
    }
}

#[test]
fn bad_inputs_are_typed_errors() {
    let mut env = MaMujocoEnv::from_id("mamujoco:HalfCheetah-6x1").unwrap();
    let spec = env.spec().clone();
    let mut out = StepBuffers::new(&spec);
    assert_eq!(
        env.step(Actions::Continuous(&[0.0; 6]), &mut out),
        Err(EnvError::NeedsReset)
    );
    env.reset(0, &mut out).unwrap();
    assert!(matches!(
        env.step(Actions::Continuous(&[0.0; 5]), &mut out),
        Err(EnvError::WrongActionCount { .. })
    ));
    assert!(matches!(
        env.step(Actions::Discrete(&[0; 6]), &mut out),
        Err(EnvError::WrongActionKind { .. })
    ));
    let nan = [0.0, 0.0, f32::NAN, 0.0, 0.0, 0.0];
    assert!(matches!(
        env.step(Actions::Continuous(&nan), &mut out),
        Err(EnvError::InvalidAction { agent: 2, .. })
    ));
    assert!(matches!(
        env.reset_to(&[0.0; 3], &[0.0; 9], &mut out),
        Err(EnvError::InvalidInitialState(_))
    ));
    assert!(matches!(
        make_env("mamujoco:Ant-3x3"),
        Err(EnvError::UnknownEnv { .. })
    ));
    assert_eq!(
        Task::from_id("mamujoco:Ant-8x1").unwrap().spec().n_agents(),
        8
    );
}
