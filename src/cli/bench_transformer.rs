//! `so2-madt bench transformer`: the training step of a small causal transformer, so anyone
//! can compare against any framework (`shared/tools/pytorch_transformer_step.py` is the
//! PyTorch twin: same model, same arguments).

use std::time::Instant;

use clap::Args;
use madt_model::{Kernels, forward_linear, linear, transformer};
use serde::Serialize;

use candle_core::{DType, Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarBuilder, VarMap};

/// Arguments of `so2-madt bench transformer`.
#[derive(Debug, Args)]
pub struct BenchTransformerArgs {
    /// Batch size B.
    #[arg(long, default_value_t = 64)]
    pub batch: usize,
    /// Tokens per sequence T.
    #[arg(long, default_value_t = 60)]
    pub seq: usize,
    /// Model width D.
    #[arg(long, default_value_t = 64)]
    pub d_model: usize,
    /// Blocks L.
    #[arg(long, default_value_t = 2)]
    pub layers: usize,
    /// Attention heads H.
    #[arg(long, default_value_t = 2)]
    pub heads: usize,
    /// Input features per token.
    #[arg(long, default_value_t = 100)]
    pub in_dim: usize,
    /// Output classes.
    #[arg(long, default_value_t = 10)]
    pub classes: usize,
    /// Timed steps (after 3 warm-up steps); the median is reported.
    #[arg(long, default_value_t = 20)]
    pub steps: usize,
    /// Kernels for the non-matmul ops: fused (with backward) or plain candle composition.
    #[arg(long, value_enum, default_value = "fused")]
    pub kernels: KernelsArg,
    /// One JSON line instead of text.
    #[arg(long)]
    pub json: bool,
}

/// `--kernels`.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum KernelsArg {
    /// madt-model's fused kernels.
    Fused,
    /// Plain differentiable candle ops.
    Plain,
}

/// What the bench measured.
#[derive(Debug, Serialize)]
pub struct TransformerBenchReport {
    /// Implementation.
    #[serde(rename = "impl")]
    pub implementation: String,
    /// Batch.
    pub batch: usize,
    /// Tokens.
    pub seq: usize,
    /// Width.
    pub d_model: usize,
    /// Blocks.
    pub layers: usize,
    /// Heads.
    pub heads: usize,
    /// Median step time, ms.
    pub step_ms: f64,
    /// Tokens per second at the median.
    pub tokens_per_s: f64,
    /// Threads candle's CPU backend used.
    pub threads: usize,
    /// The instruction-set tier the fused kernels ran (`madt_model::kernels::simd_tier`).
    pub simd_tier: String,
    /// The tier gemm's matrix products ran.
    pub gemm_tier: String,
}

/// The benchmarked model and its optimiser: Linear(in -> D) embedding, L pre-LN blocks,
/// final LN, Linear(D -> classes), mean cross-entropy over all B*T tokens, AdamW (lr 1e-4).
pub struct TrainingStep {
    embed: candle_nn::Linear,
    net: madt_model::Transformer,
    head: candle_nn::Linear,
    opt: AdamW,
    x: Tensor,
    y: Tensor,
    kernels: Kernels,
    tokens: usize,
    classes: usize,
}

impl TrainingStep {
    /// The model for `a`'s sizes, on random inputs.
    pub fn new(a: &BenchTransformerArgs) -> anyhow::Result<Self> {
        anyhow::ensure!(
            a.batch > 0 && a.seq > 0 && a.layers > 0 && a.steps > 0,
            "sizes and --steps must be > 0"
        );
        anyhow::ensure!(
            a.heads > 0 && a.d_model.is_multiple_of(a.heads),
            "--heads must divide --d-model"
        );
        let dev = Device::Cpu;
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
        let embed = linear(a.in_dim, a.d_model, vb.pp("embed"))?;
        let net = transformer(a.d_model, a.layers, a.heads, 4, vb.pp("transformer"))?;
        let head = linear(a.d_model, a.classes, vb.pp("head"))?;
        let opt = AdamW::new(
            varmap.all_vars(),
            ParamsAdamW {
                lr: 1e-4,
                ..ParamsAdamW::default()
            },
        )?;
        let x = Tensor::randn(0f32, 1.0, (a.batch, a.seq, a.in_dim), &dev)?;
        let y: Vec<u32> = (0..a.batch * a.seq)
            .map(|i| (i * 7 % a.classes) as u32)
            .collect();
        let y = Tensor::from_vec(y, a.batch * a.seq, &dev)?;
        let kernels = match a.kernels {
            KernelsArg::Fused => Kernels::Fused,
            KernelsArg::Plain => Kernels::Plain,
        };
        Ok(Self {
            embed,
            net,
            head,
            opt,
            x,
            y,
            kernels,
            tokens: a.batch * a.seq,
            classes: a.classes,
        })
    }

    /// One forward, backward and AdamW step.
    pub fn step(&mut self) -> anyhow::Result<()> {
        let h = forward_linear(&self.embed, &self.x, self.kernels)?;
        let (h, _) = self.net.forward(&h, self.kernels, false)?;
        let logits =
            forward_linear(&self.head, &h, self.kernels)?.reshape((self.tokens, self.classes))?;
        let loss = candle_nn::loss::cross_entropy(&logits, &self.y)?;
        self.opt.backward_step(&loss)?;
        Ok(())
    }
}

/// Times `a.steps` training steps after 3 warm-up steps; reports the median.
pub fn bench_transformer(a: &BenchTransformerArgs) -> anyhow::Result<TransformerBenchReport> {
    let mut model = TrainingStep::new(a)?;
    for _ in 0..3 {
        model.step()?;
    }
    let mut times = Vec::with_capacity(a.steps);
    for _ in 0..a.steps {
        let start = Instant::now();
        model.step()?;
        times.push(start.elapsed().as_secs_f64());
    }
    times.sort_by(f64::total_cmp);
    let median = times[times.len() / 2];
    Ok(TransformerBenchReport {
        implementation: format!(
            "so2-madt-{}",
            match model.kernels {
                Kernels::Fused => "fused",
                Kernels::Plain => "plain",
            }
        ),
        batch: a.batch,
        seq: a.seq,
        d_model: a.d_model,
        layers: a.layers,
        heads: a.heads,
        step_ms: median * 1e3,
        tokens_per_s: (a.batch * a.seq) as f64 / median,
        threads: candle_core::utils::get_num_threads(),
        simd_tier: madt_model::kernels::simd_tier().name().into(),
        gemm_tier: madt_model::kernels::gemm_tier().name().into(),
    })
}

pub(crate) fn run(args: &BenchTransformerArgs, out: &mut dyn std::io::Write) -> anyhow::Result<()> {
    let r = bench_transformer(args)?;
    if args.json {
        writeln!(out, "{}", serde_json::to_string(&r)?)?;
    } else {
        writeln!(
            out,
            "{}: {:.1} ms per training step, {:.0} tokens/s (B {} T {} D {} L {} H {}, {} threads, kernels {}, gemm {})",
            r.implementation,
            r.step_ms,
            r.tokens_per_s,
            r.batch,
            r.seq,
            r.d_model,
            r.layers,
            r.heads,
            r.threads,
            r.simd_tier,
            r.gemm_tier
        )?;
    }
    Ok(())
}
