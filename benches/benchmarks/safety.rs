//! STG relabelling of a 1000-step episode, and the penalty's forward + backward on a
//! training-sized batch.

use std::hint::black_box;
use std::time::Duration;

use candle_core::{Device, Tensor, Var};
use criterion::{Criterion, Throughput, criterion_group};
use so2_madt::safety::{SafetyPenalty, SafetySpec, relabel};

fn spec() -> SafetySpec {
    SafetySpec::new([
        ("unit_lost", 2.0),
        ("resource_waste", 10.0),
        ("dangerous_area", 10.0),
        ("exposed_low_health", 5.0),
    ])
    .expect("valid spec")
}

fn relabel_episode(c: &mut Criterion) {
    let spec = spec();
    let steps = 1000;
    let violations: Vec<f32> = (0..steps * spec.len())
        .map(|i| (i % 7) as f32 * 0.01)
        .collect();
    let mut group = c.benchmark_group("stg_relabel");
    group.throughput(Throughput::Elements(steps as u64));
    group
        .sample_size(20)
        .measurement_time(Duration::from_secs(2));
    group.bench_function("T1000_S4", |b| {
        b.iter(|| relabel(&spec, black_box(&violations)).expect("valid"))
    });
    group.finish();
}

fn penalty_step(c: &mut Criterion) {
    let spec = spec();
    let dev = Device::Cpu;
    let penalty = SafetyPenalty::new(&spec, &dev).expect("penalty");
    let (b, t, s) = (64, 10, spec.len());
    let prior = Tensor::rand(0f32, 10.0, (b, t, s), &dev).expect("tensor");
    let expected = Var::rand(0f32, 2.0, (b, t, s), &dev).expect("var");
    let mask = Tensor::ones((b, t), candle_core::DType::F32, &dev).expect("mask");
    let lambda = [1.0, 0.5, 0.5, 1.0];
    let mut group = c.benchmark_group("safety_penalty");
    group.throughput(Throughput::Elements((b * t) as u64));
    group
        .sample_size(20)
        .measurement_time(Duration::from_secs(2));
    group.bench_function("fwd_bwd_B64_T10_S4", |bench| {
        bench.iter(|| {
            let loss = penalty
                .forward(&prior, expected.as_tensor(), &mask, &lambda)
                .expect("forward");
            black_box(loss.backward().expect("backward"))
        })
    });
    group.finish();
}

criterion_group!(benches, relabel_episode, penalty_step);
