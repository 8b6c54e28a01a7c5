//! The hot path allocates nothing: `step` (and `reset`) of the simulator and of a `VecEnv`
//! with one thread, heuristic and random policies included, counted by a global allocator;
//! with the `mujoco` feature, every multi-agent MuJoCo task too.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use madt_envs::seed::SplitMix64;
use madt_envs::smac::{HeuristicPolicy, MAPS, SmacEnv};
use madt_envs::{Actions, MultiAgentEnv, StepBuffers, VecEnv, random_valid_actions};

struct Counting;

// Per thread: the test harness's own thread allocates while the test runs.
thread_local! {
    static ALLOCATIONS: Cell<usize> = const { Cell::new(0) };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let _ = ALLOCATIONS.try_with(|c| c.set(c.get() + 1));
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn allocations() -> usize {
    ALLOCATIONS.with(Cell::get)
}

// One test function, on one thread (the VecEnv below steps inline).
#[test]
fn stepping_allocates_nothing() {
    let before = allocations();
    let probe = std::hint::black_box(vec![1u8; 64]);
    assert!(allocations() > before, "the counter sees allocations");
    drop(probe);
    for map in MAPS {
        let mut env = SmacEnv::new(map.name).unwrap();
        let spec = env.spec().clone();
        let n_actions = spec.n_actions().unwrap();
        let mut out = StepBuffers::new(&spec);
        let mut heuristic = HeuristicPolicy::new(&env);
        let mut rng = SplitMix64::new(0);
        let mut actions = vec![0u32; spec.n_agents()];
        env.reset(0, &mut out).unwrap();
        let before = allocations();
        for t in 0..2000u64 {
            if out.done() {
                env.reset(t, &mut out).unwrap();
                heuristic.reset();
            }
            if t % 2 == 0 {
                heuristic.actions(&env, &out.avail, &mut actions);
            } else {
                random_valid_actions(&out.avail, n_actions, &mut rng, &mut actions);
            }
            env.step(Actions::Discrete(&actions), &mut out).unwrap();
        }
        assert_eq!(
            allocations() - before,
            0,
            "{}: the hot path allocated",
            map.name
        );
    }

    // Global observations copy into the caller's buffers, allocating nothing either.
    let mut env = madt_envs::GlobalObservation::new(SmacEnv::new("3m").unwrap());
    let mut out = StepBuffers::new(env.spec());
    let (mut actions, mut rng) = (vec![0u32; 3], SplitMix64::new(0));
    env.reset(0, &mut out).unwrap();
    let before = allocations();
    for t in 0..2000u64 {
        if out.done() {
            env.reset(t, &mut out).unwrap();
        }
        random_valid_actions(&out.avail, 9, &mut rng, &mut actions);
        env.step(Actions::Discrete(&actions), &mut out).unwrap();
    }
    assert_eq!(allocations() - before, 0, "GlobalObservation allocated");

    let envs = (0..3).map(|_| SmacEnv::new("2s3z").unwrap()).collect();
    let mut v = VecEnv::new(envs, 0, 1).unwrap();
    v.reset().unwrap();
    let mut rng = SplitMix64::new(0);
    let mut actions = vec![0u32; 15];
    let before = allocations();
    for _ in 0..2000 {
        for i in 0..3 {
            random_valid_actions(
                &v.buffers(i).avail,
                11,
                &mut rng,
                &mut actions[i * 5..(i + 1) * 5],
            );
        }
        v.step(Actions::Discrete(&actions)).unwrap();
    }
    assert_eq!(allocations() - before, 0, "VecEnv::step allocated");

    #[cfg(feature = "mujoco")]
    for task in madt_envs::mamujoco::TASKS {
        let mut env = madt_envs::mamujoco::MaMujocoEnv::from_id(&task.id()).unwrap();
        let spec = env.spec().clone();
        let mut out = StepBuffers::new(&spec);
        let mut actions = vec![0.0f32; spec.joint_action_len()];
        env.reset(0, &mut out).unwrap();
        let before = allocations();
        for t in 0..300u64 {
            if out.done() {
                env.reset(t, &mut out).unwrap();
            }
            madt_envs::random_box_actions(&spec, &mut rng, &mut actions);
            env.step(Actions::Continuous(&actions), &mut out).unwrap();
        }
        assert_eq!(
            allocations() - before,
            0,
            "{}: the hot path allocated",
            task.id()
        );
    }
}
