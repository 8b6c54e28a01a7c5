//! Window sampling: one batch (B 64, K 10) from a 2s3z dataset of 200 heuristic episodes.

use std::time::Duration;

use criterion::{Criterion, Throughput, criterion_group};
use so2_madt::collect::{CollectConfig, PolicyName, Quality, collect};
use so2_madt::data::{Batch, Dataset, SamplerConfig, WindowSampler};
use so2_madt::envs::seed::SplitMix64;
use so2_madt::safety::SafetySpec;

fn sample_batch(c: &mut Criterion) {
    let dir = std::env::temp_dir().join(format!("so2-madt-bench-data-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let config = CollectConfig {
        env: "smac:2s3z".into(),
        policy: PolicyName::Heuristic,
        quality: Quality::Mixed,
        episodes: 200,
        seed: 0,
        envs: 4,
        shard_bytes: 64 << 20,
        out: dir.clone(),
    };
    collect(&config, |_, _| {}).expect("collect");
    let data = Dataset::open(&dir).expect("open");
    let spec = SafetySpec::new([
        ("unit_lost", 3.0),
        ("resource_waste", 3.0),
        ("dangerous_area", 20.0),
        ("exposed_low_health", 8.0),
    ])
    .expect("spec");
    let sampler = WindowSampler::new(&data, &spec, SamplerConfig::default()).expect("sampler");
    let mut rng = SplitMix64::new(0);
    let mut batch = Batch::default();
    let mut group = c.benchmark_group("window_sampler");
    group.throughput(Throughput::Elements(64 * 10));
    group
        .sample_size(20)
        .measurement_time(Duration::from_secs(2));
    group.bench_function("2s3z_B64_K10", |b| {
        b.iter(|| sampler.sample(&mut rng, &mut batch))
    });
    group.finish();
    let _ = std::fs::remove_dir_all(&dir);
}

criterion_group!(benches, sample_batch);
