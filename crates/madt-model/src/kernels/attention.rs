//! Causal multi-head self-attention on a packed `[q | k | v]` projection, forward and
//! backward, with no transposes or copies outside the kernel.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor, bail};
use rayon::prelude::*;

use super::matmul::{View, gemm_strided};
use super::simd::{exp, multiversion, weighted_rows};
use super::{dot, f32_slice, max, sum};

#[derive(Clone, Copy)]
pub(super) struct Dims {
    pub(super) b: usize,
    pub(super) t: usize,
    pub(super) d: usize,
    h: usize,
    dh: usize,
    /// `t` rounded up to whole vectors: the row length of the per-head scratch, so that every
    /// loop over key positions runs in whole vectors (a scalar tail per query row would cost
    /// as much as the vector body for short rows).
    tp: usize,
}

/// Floats per vector register the padding rounds to (AVX2).
const PAD: usize = 8;

fn dims(l: &Layout, n_heads: usize, op: &str) -> Result<Dims> {
    let &[b, t, d3] = l.dims() else {
        bail!(
            "{op}: qkv must be [batch, tokens, 3 * d_model], got {:?}",
            l.dims()
        )
    };
    if d3 % 3 != 0 || n_heads == 0 || (d3 / 3) % n_heads != 0 {
        bail!("{op}: 3 * d_model = {d3} must split into 3 x {n_heads} heads");
    }
    let d = d3 / 3;
    if t == 0 || d == 0 {
        bail!("{op}: qkv {:?} has no tokens or no features", l.dims());
    }
    Ok(Dims::new(b, t, d, n_heads))
}

impl Dims {
    /// `b` rows of `t` tokens of width `d` in `h` heads (`h` divides `d`, checked by callers).
    pub(super) fn new(b: usize, t: usize, d: usize, h: usize) -> Self {
        Self {
            b,
            t,
            d,
            h,
            dh: d / h,
            tp: t.next_multiple_of(PAD),
        }
    }
}

/// Per-(batch, head) scratch: this head's queries `[T, dh]`, keys and values `[Tp, dh]` and
/// transposed `[dh, Tp]`, and the causal probabilities `[T, Tp]` (rows padded with zeros).
///
/// Each product takes the layout in which it is a vector-matrix product over contiguous
/// rows ([`weighted_rows`]): the scores `q_i K^T` and score gradients `dy_i V^T` of one query
/// row read the transposed keys and values, the sums over keys `p_i V` and `ds_i K` the
/// row-major ones. Query row `i` works on its first `round_up(i + 1, 8)` keys; the padding
/// keys get probability exactly 0, so they add nothing.
struct Head {
    q: Vec<f32>,
    k: Vec<f32>,
    v: Vec<f32>,
    kt: Vec<f32>,
    vt: Vec<f32>,
    p: Vec<f32>,
    /// The backward's score gradients `dS`, laid out as `p`.
    ds: Vec<f32>,
}

impl Head {
    fn new(dm: Dims) -> Self {
        let n = dm.tp * dm.dh;
        Self {
            q: vec![0.0; dm.t * dm.dh],
            k: vec![0.0; n],
            v: vec![0.0; n],
            kt: vec![0.0; n],
            vt: vec![0.0; n],
            p: vec![0.0; dm.t * dm.tp],
            ds: vec![0.0; dm.t * dm.tp],
        }
    }

    /// Keys query row `i` computes with: its `i + 1` causal ones and padding.
    #[inline(always)]
    fn span(i: usize) -> usize {
        (i + 1).next_multiple_of(PAD)
    }

    /// Loads head `h` of one batch row of qkv and computes the causal softmax probabilities.
    #[inline(always)]
    fn load(&mut self, qkv: &[f32], h: usize, dm: Dims) {
        let (t, tp, d, dh) = (dm.t, dm.tp, dm.d, dm.dh);
        for i in 0..t {
            let row = &qkv[i * 3 * d..(i + 1) * 3 * d];
            let (q, k, v) = (
                &row[h * dh..(h + 1) * dh],
                &row[d + h * dh..d + (h + 1) * dh],
                &row[2 * d + h * dh..2 * d + (h + 1) * dh],
            );
            self.q[i * dh..(i + 1) * dh].copy_from_slice(q);
            self.k[i * dh..(i + 1) * dh].copy_from_slice(k);
            self.v[i * dh..(i + 1) * dh].copy_from_slice(v);
            for c in 0..dh {
                self.kt[c * tp + i] = k[c];
                self.vt[c * tp + i] = v[c];
            }
        }
        let scale = 1.0 / (dh as f32).sqrt();
        for i in 0..t {
            let s = &mut self.p[i * tp..i * tp + Self::span(i)];
            weighted_rows(&self.q[i * dh..(i + 1) * dh], &self.kt, tp, s);
            s[i + 1..].fill(f32::NEG_INFINITY);
            let m = max(s);
            s.iter_mut().for_each(|x| *x = exp(scale * (*x - m)));
            let inv = 1.0 / sum(s);
            s.iter_mut().for_each(|x| *x *= inv);
        }
    }
}

multiversion! {
    /// One batch row of the forward: `y [T, d]` from `qkv [T, 3d]`.
    fn attend(head: &mut Head, y: &mut [f32], qkv: &[f32], dm: Dims) {
        let (t, tp, d, dh) = (dm.t, dm.tp, dm.d, dm.dh);
        for h in 0..dm.h {
            head.load(qkv, h, dm);
            let p = View::new(&head.p, t, tp);
            let v = View::new(&head.v, tp, dh);
            gemm_strided(&mut y[h * dh..], d, p, v, false, false);
        }
    }
}

multiversion! {
    /// One batch row of the backward: `dqkv [T, 3d]` from `qkv [T, 3d]` and `dy [T, d]`.
    fn attend_backward(
        head: &mut Head,
        dqkv: &mut [f32],
        qkv: &[f32],
        dy: &[f32],
        dm: Dims,
    ) {
        let (t, tp, d, dh) = (dm.t, dm.tp, dm.d, dm.dh);
        let scale = 1.0 / (dh as f32).sqrt();
        for h in 0..dm.h {
            head.load(qkv, h, dm);
            for i in 0..t {
                let dyi = &dy[i * d + h * dh..i * d + (h + 1) * dh];
                let span = Head::span(i);
                let p = &head.p[i * tp..i * tp + span];
                // dP_ij = dy_i . v_j; dS_ij = P_ij (dP_ij - sum_j P_ij dP_ij).
                let ds = &mut head.ds[i * tp..i * tp + span];
                weighted_rows(dyi, &head.vt, tp, ds);
                let weighted = dot(p, ds);
                for (s, &pj) in ds.iter_mut().zip(p) {
                    *s = pj * (*s - weighted) * scale;
                }
            }
            // dQ = dS K, dK = dS^T Q and dV = P^T dY (dS and P are zero above the diagonal)
            // as GEMMs straight into this head's columns of dqkv.
            let ds_m = View::new(&head.ds, t, tp);
            let k = View::new(&head.k, tp, dh);
            gemm_strided(&mut dqkv[h * dh..], 3 * d, ds_m, k, false, false);
            let p_t = View::new(&head.p, t, tp).t();
            let ds_t = View::new(&head.ds, t, tp).t();
            let (p_t, ds_t) = (p_t.first_rows(t), ds_t.first_rows(t));
            let q = View::new(&head.q, t, dh);
            let dy_h = View::strided(dy, h * dh, t, dh, d);
            gemm_strided(&mut dqkv[d + h * dh..], 3 * d, ds_t, q, false, false);
            gemm_strided(&mut dqkv[2 * d + h * dh..], 3 * d, p_t, dy_h, false, false);
        }
    }
}

multiversion! {
    /// One batch row of every head's probabilities, `out [H, T, T]`.
    fn probs_of_row(head: &mut Head, out: &mut [f32], qkv: &[f32], dm: Dims) {
        let (t, tp) = (dm.t, dm.tp);
        for h in 0..dm.h {
            head.load(qkv, h, dm);
            for i in 0..t {
                let row = &mut out[(h * t + i) * t..(h * t + i + 1) * t];
                row[..=i].copy_from_slice(&head.p[i * tp..i * tp + i + 1]);
                row[i + 1..].fill(0.0);
            }
        }
    }
}

/// Causal attention of every batch row of `qkv [B, T, 3d]` into `y [B, T, d]`, one rayon
/// task per row.
pub(super) fn forward_into(qkv: &[f32], dm: Dims, y: &mut [f32]) {
    let (t, d) = (dm.t, dm.d);
    y.par_chunks_mut(t * d)
        .zip(qkv.par_chunks(t * 3 * d))
        .for_each_init(|| Head::new(dm), |head, (y, qkv)| attend(head, y, qkv, dm));
}

/// The backward of [`forward_into`]: `dqkv [B, T, 3d]` (overwritten) from `dy [B, T, d]`.
pub(super) fn backward_into(qkv: &[f32], dy: &[f32], dm: Dims, dqkv: &mut [f32]) {
    let (t, d) = (dm.t, dm.d);
    dqkv.par_chunks_mut(t * 3 * d)
        .zip(qkv.par_chunks(t * 3 * d).zip(dy.par_chunks(t * d)))
        .for_each_init(
            || Head::new(dm),
            |head, (dqkv, (qkv, dy))| attend_backward(head, dqkv, qkv, dy, dm),
        );
}

struct CausalAttention {
    n_heads: usize,
}

impl CustomOp1 for CausalAttention {
    fn name(&self) -> &'static str {
        "madt-causal-attention"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let qkv = f32_slice(s, l, self.name())?;
        let dm = dims(l, self.n_heads, self.name())?;
        let (t, d) = (dm.t, dm.d);
        let mut y = vec![0f32; dm.b * t * d];
        forward_into(qkv, dm, &mut y);
        Ok((CpuStorage::F32(y), Shape::from((dm.b, t, d))))
    }

    fn bwd(&self, qkv: &Tensor, _y: &Tensor, dy: &Tensor) -> Result<Option<Tensor>> {
        let grad = qkv.apply_op2_no_bwd(
            &dy.contiguous()?,
            &CausalAttentionBackward {
                n_heads: self.n_heads,
            },
        )?;
        Ok(Some(grad))
    }
}

/// `(qkv, dy) -> dqkv`, recomputing the probabilities instead of storing them.
struct CausalAttentionBackward {
    n_heads: usize,
}

impl CustomOp2 for CausalAttentionBackward {
    fn name(&self) -> &'static str {
        "madt-causal-attention-bwd"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let qkv = f32_slice(s1, l1, self.name())?;
        let dy = f32_slice(s2, l2, self.name())?;
        let dm = dims(l1, self.n_heads, self.name())?;
        let mut dqkv = vec![0f32; qkv.len()];
        backward_into(qkv, dy, dm, &mut dqkv);
        Ok((CpuStorage::F32(dqkv), l1.shape().clone()))
    }
}

/// Causal multi-head self-attention `softmax(q k^T / sqrt(dh) + causal) v` on a packed
/// projection, with a backward. Heads are contiguous `dh`-column blocks of each of q, k, v
/// (the layout of one `Linear(D -> 3D)`), so no transposes are needed.
///
/// # Shapes
/// - `qkv`: `[batch, tokens, 3 * d_model]` f32, `[q | k | v]` along the last dimension
/// - output: `[batch, tokens, d_model]`, heads concatenated
pub fn causal_attention(qkv: &Tensor, n_heads: usize) -> Result<Tensor> {
    qkv.contiguous()?.apply_op1(CausalAttention { n_heads })
}

struct AttentionProbs {
    n_heads: usize,
}

impl CustomOp1 for AttentionProbs {
    fn name(&self) -> &'static str {
        "madt-attention-probs"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let qkv = f32_slice(s, l, self.name())?;
        let dm = dims(l, self.n_heads, self.name())?;
        let (t, h) = (dm.t, dm.h);
        let mut probs = vec![0f32; dm.b * h * t * t];
        probs
            .par_chunks_mut(h * t * t)
            .zip(qkv.par_chunks(t * 3 * dm.d))
            .for_each_init(
                || Head::new(dm),
                |head, (out, qkv)| probs_of_row(head, out, qkv, dm),
            );
        Ok((CpuStorage::F32(probs), Shape::from((dm.b, h, t, t))))
    }
}

/// The causal attention probabilities of every head (no gradient: the APM reads them).
///
/// # Shapes
/// - `qkv`: `[batch, tokens, 3 * d_model]` f32
/// - output: `[batch, heads, tokens (query), tokens (key)]`, rows summing to 1, zero above
///   the diagonal
pub fn attention_probs(qkv: &Tensor, n_heads: usize) -> Result<Tensor> {
    qkv.contiguous()?
        .apply_op1_no_bwd(&AttentionProbs { n_heads })
}
