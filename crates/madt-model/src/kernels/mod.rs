//! Fused CPU kernels with a backward, as candle custom ops.
//!
//! candle 0.11's fast fused ops (`ops::softmax_last_dim`, `ops::layer_norm`, `LayerNorm` on
//! contiguous input, `ops::sdpa`) have no backward: gradients silently stop there. These
//! kernels are fused *and* differentiable, and a `Linear` is one op rather than four graph
//! nodes. Each forward is one pass over its data on the
//! rayon pool; each backward is one more fused kernel. Every kernel is checked against the
//! plain composition of differentiable candle ops in [`reference`] (values and gradients) and
//! by finite differences.
//!
//! ```
//! use candle_core::{Device, Tensor, Var};
//! use madt_model::kernels;
//! let dev = Device::Cpu;
//! let x = Var::randn(0f32, 1.0, (2, 5, 8), &dev)?;
//! let w = Var::ones(8, candle_core::DType::F32, &dev)?;
//! let b = Var::zeros(8, candle_core::DType::F32, &dev)?;
//! let y = kernels::layer_norm(x.as_tensor(), w.as_tensor(), b.as_tensor(), 1e-5)?;
//! let grads = y.sqr()?.sum_all()?.backward()?;
//! assert!(grads.get(x.as_tensor()).is_some() && grads.get(w.as_tensor()).is_some());
//! # Ok::<(), candle_core::Error>(())
//! ```

mod attention;
mod block;
mod gelu;
mod gru;
mod gru_net;
mod layer_norm;
mod linear;
mod matmul;
mod mlp;
mod packed;
mod peak;
pub mod reference;
mod scratch;
mod simd;
mod softmax;
mod tokens;

pub use attention::{attention_probs, attention_probs_at, causal_attention, causal_attention_at};
pub(crate) use attention::{attention_probs_of, check_queries};
pub use block::{
    BlockWeights, transformer_block, transformer_block_at, transformer_block_with_probs,
};
pub(crate) use block::{FlatBlock, LayerCache, transformer_block_of};
pub use gelu::gelu;
pub use gru::{FusedGru, GRU_CHUNK_ROWS, GruTape, fused_gru};
pub use gru_net::{GruNet, GruNetTape, fused_gru_net};
pub(crate) use layer_norm::forward_into as layer_norm_into;
pub use layer_norm::layer_norm;
pub use linear::linear;
pub(crate) use matmul::serial;
pub use mlp::{CHUNK_ROWS, FusedMlp, MlpTape, fused_mlp, he_std};
pub(crate) use packed::PackedWeight;
pub use peak::{FmaPeak, fma_peak};
pub use simd::{SIMD_TIER_VAR, SimdTier, gemm_tier, simd_tier};
pub use softmax::softmax_last_dim;
pub use tokens::{ActionEmbedding, TokenWeights, joint_tokens};

use candle_core::{CpuStorage, Layout, Result, bail};

/// The contiguous f32 data of a custom op's input.
fn f32_slice<'a>(storage: &'a CpuStorage, layout: &Layout, op: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(data) = storage else {
        bail!("{op}: only f32 tensors are supported")
    };
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => bail!("{op}: the input must be contiguous"),
    }
}

/// `flat` cut into consecutive slices of the given lengths (a fused op's parameters, packed
/// into one tensor so that candle routes each gradient to its variable).
fn split_by<const N: usize>(flat: &[f32], lengths: [usize; N]) -> [&[f32]; N] {
    let mut rest = flat;
    lengths.map(|n| {
        let (head, tail) = rest.split_at(n);
        rest = tail;
        head
    })
}

/// [`split_by`], mutably.
fn split_by_mut<const N: usize>(flat: &mut [f32], lengths: [usize; N]) -> [&mut [f32]; N] {
    let mut rest = flat;
    lengths.map(|n| {
        let (head, tail) = std::mem::take(&mut rest).split_at_mut(n);
        rest = tail;
        head
    })
}

/// Lanes of the reductions below: a single running sum is a serial chain the compiler must
/// keep in order; eight independent partial sums let it use SIMD registers.
const LANES: usize = 8;

/// The sum of a reduction's lanes, pairwise as a vector's horizontal sum is taken: three
/// dependent additions rather than the seven of a fold in order (on rows of a few dozen
/// values, that chain is most of a reduction's time).
#[inline(always)]
fn lanes_sum(a: [f32; LANES]) -> f32 {
    let b: [f32; 4] = std::array::from_fn(|i| a[i] + a[i + 4]);
    (b[0] + b[2]) + (b[1] + b[3])
}

/// `sum_i a_i b_i`, lane-parallel.
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    let mut acc = [0f32; LANES];
    for (x, y) in ca.zip(cb) {
        for i in 0..LANES {
            acc[i] = x[i].mul_add(y[i], acc[i]);
        }
    }
    lanes_sum(acc) + tail
}

/// `sum_i a_i`, lane-parallel.
#[inline(always)]
fn sum(a: &[f32]) -> f32 {
    let chunks = a.chunks_exact(LANES);
    let tail: f32 = chunks.remainder().iter().sum();
    let mut acc = [0f32; LANES];
    for x in chunks {
        for i in 0..LANES {
            acc[i] += x[i];
        }
    }
    lanes_sum(acc) + tail
}

/// `max_i a_i` (`-inf` for none), lane-parallel: `f32::max` folded in order is a serial chain
/// of NaN-aware compares.
#[inline(always)]
fn max(a: &[f32]) -> f32 {
    let chunks = a.chunks_exact(LANES);
    let pick = |m: f32, x: f32| if x > m { x } else { m };
    let tail = chunks
        .remainder()
        .iter()
        .fold(f32::NEG_INFINITY, |m, &x| pick(m, x));
    let mut acc = [f32::NEG_INFINITY; LANES];
    for x in chunks {
        for i in 0..LANES {
            acc[i] = pick(acc[i], x[i]);
        }
    }
    let b: [f32; 4] = std::array::from_fn(|i| pick(acc[i], acc[i + 4]));
    pick(pick(pick(b[0], b[2]), pick(b[1], b[3])), tail)
}

/// `sum_i (a_i - c)^2`, lane-parallel.
#[inline(always)]
fn sum_sq_dev(a: &[f32], c: f32) -> f32 {
    let chunks = a.chunks_exact(LANES);
    let tail: f32 = chunks.remainder().iter().map(|x| (x - c) * (x - c)).sum();
    let mut acc = [0f32; LANES];
    for x in chunks {
        for i in 0..LANES {
            acc[i] += (x[i] - c) * (x[i] - c);
        }
    }
    lanes_sum(acc) + tail
}

/// Rows of at least this many elements per rayon task: smaller tasks cost more to schedule
/// than they save.
const MIN_TASK_ELEMS: usize = 1 << 13;

fn rows_per_task(row_len: usize) -> usize {
    MIN_TASK_ELEMS.div_ceil(row_len.max(1)).max(1)
}
