//! SMAC-compatible simulator: one env step (random valid actions) per map, on one thread.

use std::hint::black_box;
use std::time::Duration;

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group};
use so2_madt::envs::seed::SplitMix64;
use so2_madt::envs::smac::SmacEnv;
use so2_madt::envs::{Actions, MultiAgentEnv, StepBuffers, random_valid_actions};

fn env_step(c: &mut Criterion) {
    let mut group = c.benchmark_group("smac_step");
    group.throughput(Throughput::Elements(1));
    group
        .sample_size(20)
        .measurement_time(Duration::from_secs(2))
        .warm_up_time(Duration::from_millis(500));
    for map in ["3m", "2s3z", "3s5z", "MMM2", "corridor", "2c_vs_64zg"] {
        let mut env = SmacEnv::new(map).expect("known map");
        let spec = env.spec().clone();
        let n_actions = spec.n_actions().expect("discrete");
        let mut out = StepBuffers::new(&spec);
        let mut rng = SplitMix64::new(0);
        let mut actions = vec![0u32; spec.n_agents()];
        let mut episode = 0;
        env.reset(episode, &mut out).expect("reset");
        group.bench_function(BenchmarkId::from_parameter(map), |b| {
            b.iter(|| {
                if out.done() {
                    episode += 1;
                    env.reset(episode, &mut out).expect("reset");
                }
                random_valid_actions(&out.avail, n_actions, &mut rng, &mut actions);
                env.step(Actions::Discrete(black_box(&actions)), &mut out)
                    .expect("valid step");
            })
        });
    }
    group.finish();
}

criterion_group!(benches, env_step);
