//! Criterion benches of the workspace: `cargo bench -- <regex>` runs a subset.

mod benchmarks;

criterion::criterion_main!(
    benchmarks::data::benches,
    benchmarks::envs::benches,
    benchmarks::kernels::benches,
    benchmarks::safety::benches
);
