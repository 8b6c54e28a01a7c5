//! Fused kernels against the plain candle composition: attention, layer norm, the linear
//! layer and a whole transformer block forward + backward over sizes, the full training step
//! of `so2-madt bench transformer`, and an online learner's MLP optimiser step.

use std::time::Duration;

use candle_core::{DType, Device, Var};
use criterion::{BenchmarkId, Criterion, Throughput, criterion_group};
use so2_madt::cli::{BenchTransformerArgs, KernelsArg, TrainingStep};
use so2_madt::model::Kernels;
use so2_madt::model::kernels::{self, reference};

fn attention(c: &mut Criterion) {
    let dev = Device::Cpu;
    let mut group = c.benchmark_group("attention_fwd_bwd");
    group
        .sample_size(10)
        .measurement_time(Duration::from_secs(2))
        .warm_up_time(Duration::from_millis(300));
    // B64_T62_D32: a fine-tuning minibatch of `pretrain-2s3z` windows (K 5, 12 tokens a step).
    for (batch, t, d) in [
        (8, 16, 32),
        (8, 60, 64),
        (8, 120, 32),
        (8, 256, 128),
        (8, 512, 256),
        (64, 62, 32),
    ] {
        let heads = 2;
        let qkv = Var::randn(0f32, 1.0, (batch, t, 3 * d), &dev).expect("var");
        group.throughput(Throughput::Elements((batch * t) as u64));
        let id = if batch == 8 {
            format!("T{t}_D{d}")
        } else {
            format!("B{batch}_T{t}_D{d}")
        };
        for (name, fused) in [("fused", true), ("plain", false)] {
            group.bench_with_input(BenchmarkId::new(name, &id), &t, |b, _| {
                b.iter(|| {
                    let y = if fused {
                        kernels::causal_attention(qkv.as_tensor(), heads)
                    } else {
                        reference::causal_attention(qkv.as_tensor(), heads)
                    }
                    .expect("forward");
                    y.sum_all().expect("sum").backward().expect("backward")
                })
            });
        }
    }
    group.finish();
}

fn layer_norm(c: &mut Criterion) {
    let dev = Device::Cpu;
    let mut group = c.benchmark_group("layer_norm_fwd_bwd");
    group
        .sample_size(10)
        .measurement_time(Duration::from_secs(2))
        .warm_up_time(Duration::from_millis(300));
    for (rows, d) in [
        (64 * 16, 32),
        (64 * 60, 64),
        (64 * 120, 128),
        (64 * 512, 256),
    ] {
        let x = Var::randn(0f32, 1.0, (rows, d), &dev).expect("var");
        let w = Var::ones(d, DType::F32, &dev).expect("var");
        let bias = Var::zeros(d, DType::F32, &dev).expect("var");
        group.throughput(Throughput::Elements(rows as u64));
        for (name, fused) in [("fused", true), ("plain", false)] {
            group.bench_with_input(
                BenchmarkId::new(name, format!("N{rows}_D{d}")),
                &d,
                |b, _| {
                    b.iter(|| {
                        let y = if fused {
                            kernels::layer_norm(
                                x.as_tensor(),
                                w.as_tensor(),
                                bias.as_tensor(),
                                1e-5,
                            )
                        } else {
                            reference::layer_norm(
                                x.as_tensor(),
                                w.as_tensor(),
                                bias.as_tensor(),
                                1e-5,
                            )
                        }
                        .expect("forward");
                        y.sum_all().expect("sum").backward().expect("backward")
                    })
                },
            );
        }
    }
    group.finish();
}

fn linear(c: &mut Criterion) {
    let dev = Device::Cpu;
    let mut group = c.benchmark_group("linear_fwd_bwd");
    group
        .sample_size(10)
        .measurement_time(Duration::from_secs(2))
        .warm_up_time(Duration::from_millis(300));
    for (rows, k, n) in [
        (64 * 16, 32, 96),
        (64 * 60, 64, 256),
        (64 * 60, 256, 64),
        (64 * 120, 128, 512),
    ] {
        let x = Var::randn(0f32, 1.0, (rows, k), &dev).expect("var");
        let w = Var::randn(0f32, 0.02, (n, k), &dev).expect("var");
        let bias = Var::zeros(n, DType::F32, &dev).expect("var");
        group.throughput(Throughput::Elements(rows as u64));
        for (name, fused) in [("fused", true), ("plain", false)] {
            group.bench_with_input(
                BenchmarkId::new(name, format!("N{rows}_{k}x{n}")),
                &k,
                |b, _| {
                    b.iter(|| {
                        let (x, w, bias) = (x.as_tensor(), w.as_tensor(), bias.as_tensor());
                        let y = if fused {
                            kernels::linear(x, w, bias)
                        } else {
                            reference::linear(x, w, bias)
                        }
                        .expect("forward");
                        y.sum_all().expect("sum").backward().expect("backward")
                    })
                },
            );
        }
    }
    group.finish();
}

fn block(c: &mut Criterion) {
    let dev = Device::Cpu;
    let mut group = c.benchmark_group("block_fwd_bwd");
    group
        .sample_size(10)
        .measurement_time(Duration::from_secs(2))
        .warm_up_time(Duration::from_millis(300));
    for (batch, t, d) in [
        (8, 16, 32),
        (8, 60, 64),
        (8, 120, 32),
        (8, 256, 128),
        (64, 62, 32),
    ] {
        let varmap = candle_nn::VarMap::new();
        let vb = candle_nn::VarBuilder::from_varmap(&varmap, DType::F32, &dev);
        let net = so2_madt::model::block(d, 2, 4, vb).expect("block");
        let x = Var::randn(0f32, 1.0, (batch, t, d), &dev).expect("var");
        group.throughput(Throughput::Elements((batch * t) as u64));
        let id = if batch == 8 {
            format!("T{t}_D{d}")
        } else {
            format!("B{batch}_T{t}_D{d}")
        };
        for (name, k) in [("fused", Kernels::Fused), ("plain", Kernels::Plain)] {
            group.bench_with_input(BenchmarkId::new(name, &id), &t, |b, _| {
                b.iter(|| {
                    let (y, _) = net.forward(x.as_tensor(), k, false).expect("forward");
                    y.sum_all().expect("sum").backward().expect("backward")
                })
            });
        }
        if (batch, t) == (64, 62) {
            // Fine-tuning's last block: the last step's five observation tokens and the value
            // query after the window (`DecisionTransformer::forward_last_policy`).
            let queries = [50, 52, 54, 56, 58, 61];
            group.bench_with_input(BenchmarkId::new("fused_at6", &id), &t, |b, _| {
                b.iter(|| {
                    let (y, _) = net
                        .forward_at(x.as_tensor(), Kernels::Fused, false, &queries)
                        .expect("forward");
                    y.sum_all().expect("sum").backward().expect("backward")
                })
            });
        }
    }
    group.finish();
}

fn training_step(c: &mut Criterion) {
    let mut group = c.benchmark_group("training_step");
    group
        .sample_size(10)
        .measurement_time(Duration::from_secs(3))
        .warm_up_time(Duration::from_millis(300));
    for (seq, d) in [(60, 64), (120, 32)] {
        for (name, kernels) in [("fused", KernelsArg::Fused), ("plain", KernelsArg::Plain)] {
            let args = BenchTransformerArgs {
                batch: 64,
                seq,
                d_model: d,
                layers: 2,
                heads: 2,
                in_dim: 100,
                classes: 10,
                steps: 1,
                kernels,
                json: false,
            };
            let mut model = TrainingStep::new(&args).expect("model");
            group.bench_function(BenchmarkId::new(name, format!("B64_T{seq}_D{d}")), |b| {
                b.iter(|| model.step().expect("step"))
            });
        }
    }
    group.finish();
}

/// One optimiser step of MAPPO's actor at its 2s3z shape (1,600 steps x 5 agents through
/// `[85, 64, 64, 11]`): the fused MLP kernel and flat AdamW against the same network as
/// candle graph ops (the fused linear op per layer, ReLU, autograd, the tensor AdamW).
/// A GRU layer's forward and backward through time at rMAPPO's training shape with
/// JaxMARL's width 128: a rollout of 8 envs x 5 agents x 200 steps cut into 10-step chunks
/// (160 sequences), and 128 envs x 5 agents in 16-step chunks (5,120 sequences). Throughput
/// in multiply-adds: per step and row `3H (in + H)` forward, twice that backward.
fn gru_step(c: &mut Criterion) {
    use so2_madt::model::kernels::{GruTape, fused_gru};
    let mut group = c.benchmark_group("gru_fwd_bwd");
    group
        .sample_size(10)
        .measurement_time(Duration::from_secs(3))
        .warm_up_time(Duration::from_millis(300));
    let (input, hidden) = (128, 128);
    for (steps, rows) in [(10, 160), (16, 640)] {
        group.throughput(Throughput::Elements(
            (3 * steps * rows * 3 * hidden * (input + hidden)) as u64,
        ));
        let mut gru = fused_gru(input, hidden).expect("gru");
        gru.init(1);
        let x: Vec<f32> = (0..steps * rows * input)
            .map(|i| ((i * 7 % 13) as f32 - 6.0) / 6.0)
            .collect();
        let h0 = vec![0f32; rows * hidden];
        let starts: Vec<bool> = (0..steps * rows).map(|i| i % 97 == 0).collect();
        let dh: Vec<f32> = (0..steps * rows * hidden)
            .map(|i| ((i * 5 % 11) as f32 - 5.0) / 50.0)
            .collect();
        let mut tape = GruTape::default();
        let mut h = vec![0f32; steps * rows * hidden];
        let mut grads = vec![0f32; gru.n_params()];
        let (mut dx, mut dh0) = (vec![0f32; x.len()], vec![0f32; h0.len()]);
        group.bench_function(
            BenchmarkId::new("fused", format!("T{steps}_R{rows}")),
            |b| {
                b.iter(|| {
                    gru.forward(&x, &h0, &starts, &mut tape, &mut h)
                        .expect("forward");
                    gru.backward(&tape, &dh, &mut grads, &mut dx, &mut dh0)
                        .expect("backward")
                })
            },
        );
    }
    group.finish();
}

fn mlp_step(c: &mut Criterion) {
    use so2_madt::model::kernels::{MlpTape, fused_mlp};
    use so2_madt::model::{AdamW, AdamWConfig, FlatAdamW};
    let mut group = c.benchmark_group("mlp_step");
    group
        .sample_size(10)
        .measurement_time(Duration::from_secs(3))
        .warm_up_time(Duration::from_millis(300));
    let dims = [85, 64, 64, 11];
    for rows in [40, 8000] {
        group.throughput(Throughput::Elements(rows as u64));
        let x: Vec<f32> = (0..rows * dims[0])
            .map(|i| ((i * 7 % 13) as f32 - 6.0) / 6.0)
            .collect();
        let dy: Vec<f32> = (0..rows * dims[3])
            .map(|i| ((i * 5 % 11) as f32 - 5.0) / 50.0)
            .collect();
        let mut net = fused_mlp(&dims).expect("mlp");
        net.init(1, |_, fan_in| (2.0 / fan_in as f64).sqrt());
        let mut opt =
            FlatAdamW::new(net.n_params(), Vec::new(), AdamWConfig::default()).expect("opt");
        let (mut tape, mut y, mut g) = (
            MlpTape::default(),
            vec![0f32; rows * dims[3]],
            vec![0f32; net.n_params()],
        );
        group.bench_with_input(BenchmarkId::new("fused", rows), &rows, |b, _| {
            b.iter(|| {
                net.forward(&x, &mut tape, &mut y).expect("forward");
                net.backward(&mut tape, &dy, &mut g).expect("backward");
                opt.step(net.params_mut(), &g, 1e-4).expect("step")
            })
        });
        let dev = Device::Cpu;
        let layers: Vec<(Var, Var)> = dims
            .windows(2)
            .map(|w| {
                (
                    Var::randn(0f32, (2.0 / w[0] as f32).sqrt(), (w[1], w[0]), &dev).expect("w"),
                    Var::zeros(w[1], DType::F32, &dev).expect("b"),
                )
            })
            .collect();
        let params = layers
            .iter()
            .enumerate()
            .flat_map(|(l, (w, b))| {
                [
                    (format!("l{l}.weight"), w.clone(), false),
                    (format!("l{l}.bias"), b.clone(), false),
                ]
            })
            .collect();
        let mut graph_opt = AdamW::new(params, AdamWConfig::default()).expect("opt");
        let xt = candle_core::Tensor::from_slice(&x, (rows, dims[0]), &dev).expect("x");
        let dyt = candle_core::Tensor::from_slice(&dy, (rows, dims[3]), &dev).expect("dy");
        group.bench_with_input(BenchmarkId::new("graph", rows), &rows, |b, _| {
            b.iter(|| {
                let mut h = xt.clone();
                for (l, (w, bias)) in layers.iter().enumerate() {
                    h = kernels::linear(&h, w.as_tensor(), bias.as_tensor()).expect("linear");
                    if l + 1 < layers.len() {
                        h = h.relu().expect("relu");
                    }
                }
                let loss = (h * &dyt).expect("mul").sum_all().expect("sum");
                graph_opt
                    .step(&loss.backward().expect("backward"), 1e-4)
                    .expect("step")
            })
        });
    }
    group.finish();
}

criterion_group!(
    benches,
    attention,
    layer_norm,
    linear,
    block,
    training_step,
    mlp_step,
    gru_step
);
