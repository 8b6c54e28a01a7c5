//! What the multi-agent wrapper costs over bare MuJoCo: one environment step (random actions
//! in the box, auto-reset) against a bare loop of the same model doing the same physics
//! (`frame_skip` x `mj_step`, then `mj_rnePostConstraint`) with random controls. The target
//! is at most 10 % over the bare loop. `cargo bench -p madt-envs --features mujoco`.

use std::hint::black_box;
use std::sync::Arc;
use std::time::Duration;

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use madt_envs::mamujoco::{MaMujocoEnv, Task, assets_dir};
use madt_envs::seed::SplitMix64;
use madt_envs::{Actions, MultiAgentEnv, StepBuffers, random_box_actions};
use mujoco_rs::prelude::{MjData, MjModel};

const TASKS: [&str; 4] = [
    "mamujoco:HalfCheetah-2x3",
    "mamujoco:Walker2d-2x3",
    "mamujoco:Ant-4x2",
    "mamujoco:Hopper-3x1",
];

fn step(c: &mut Criterion) {
    let mut group = c.benchmark_group("mamujoco_step");
    group.throughput(Throughput::Elements(1));
    group
        .sample_size(20)
        .measurement_time(Duration::from_secs(3))
        .warm_up_time(Duration::from_millis(500));
    for id in TASKS {
        let task = Task::from_id(id).expect("known task");
        let model = Arc::new(
            MjModel::from_xml(assets_dir().join(task.robot.xml_file()))
                .expect("setup-mujoco.sh ran"),
        );
        let mut data = MjData::new(model.clone());
        let frame_skip = task.robot.dynamics().frame_skip;
        let mut rng = SplitMix64::new(0);
        let mut steps = 0;
        group.bench_function(BenchmarkId::new("bare_mj_step", id), |b| {
            b.iter(|| {
                // The wrapper's episodes end too (falls, the limit): restart as often here.
                steps += 1;
                if steps % 1000 == 0 || !data.qpos().iter().all(|q| q.is_finite()) {
                    data.reset();
                    data.forward();
                }
                for c in data.ctrl_mut() {
                    *c = f64::from(rng.uniform(-1.0, 1.0));
                }
                for _ in 0..frame_skip {
                    data.step();
                }
                data.rne_post_constraint();
                black_box(data.qpos()[0]);
            })
        });

        let mut env = MaMujocoEnv::from_id(id).expect("setup-mujoco.sh ran");
        let spec = env.spec().clone();
        let mut out = StepBuffers::new(&spec);
        let mut actions = vec![0.0f32; spec.joint_action_len()];
        let mut episode = 0;
        env.reset(episode, &mut out).expect("reset");
        group.bench_function(BenchmarkId::new("multi_agent_env", id), |b| {
            b.iter(|| {
                if out.done() {
                    episode += 1;
                    env.reset(episode, &mut out).expect("reset");
                }
                random_box_actions(&spec, &mut rng, &mut actions);
                env.step(Actions::Continuous(black_box(&actions)), &mut out)
                    .expect("valid step");
            })
        });
    }
    group.finish();
}

criterion_group!(benches, step);
criterion_main!(benches);
