//! Causal multi-head self-attention on a packed `[q | k | v]` projection, forward and
//! backward, with no transposes or copies outside the kernel.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor, bail};
use rayon::prelude::*;

use super::{dot, f32_slice};

#[derive(Clone, Copy)]
struct Dims {
    b: usize,
    t: usize,
    d: usize,
    h: usize,
    dh: usize,
}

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
    Ok(Dims {
        b,
        t,
        d,
        h: n_heads,
        dh: d / n_heads,
    })
}

#[inline]
fn axpy(alpha: f32, x: &[f32], y: &mut [f32]) {
    for (y, x) in y.iter_mut().zip(x) {
        *y += alpha * x;
    }
}

/// Per-(batch, head) scratch: this head's q, k, v as contiguous `[T, dh]` and the `[T, T]`
/// causal probabilities.
struct Head {
    q: Vec<f32>,
    k: Vec<f32>,
    v: Vec<f32>,
    p: Vec<f32>,
}

impl Head {
    fn new(dm: Dims) -> Self {
        Self {
            q: vec![0.0; dm.t * dm.dh],
            k: vec![0.0; dm.t * dm.dh],
            v: vec![0.0; dm.t * dm.dh],
            p: vec![0.0; dm.t * dm.t],
        }
    }

    /// Loads head `h` of one batch row of qkv and computes the causal softmax probabilities.
    fn load(&mut self, qkv: &[f32], h: usize, dm: Dims) {
        let (t, d, dh) = (dm.t, dm.d, dm.dh);
        for i in 0..t {
            let row = &qkv[i * 3 * d..(i + 1) * 3 * d];
            self.q[i * dh..(i + 1) * dh].copy_from_slice(&row[h * dh..(h + 1) * dh]);
            self.k[i * dh..(i + 1) * dh].copy_from_slice(&row[d + h * dh..d + (h + 1) * dh]);
            self.v[i * dh..(i + 1) * dh]
                .copy_from_slice(&row[2 * d + h * dh..2 * d + (h + 1) * dh]);
        }
        let scale = 1.0 / (dh as f32).sqrt();
        for i in 0..t {
            let qi = &self.q[i * dh..(i + 1) * dh];
            let p = &mut self.p[i * t..(i + 1) * t];
            let mut m = f32::NEG_INFINITY;
            for (pj, kj) in p[..=i].iter_mut().zip(self.k.chunks_exact(dh)) {
                *pj = scale * dot(qi, kj);
                m = m.max(*pj);
            }
            let mut sum = 0.0;
            for pj in &mut p[..=i] {
                *pj = (*pj - m).exp();
                sum += *pj;
            }
            let inv = 1.0 / sum;
            p[..=i].iter_mut().for_each(|x| *x *= inv);
            p[i + 1..].fill(0.0);
        }
    }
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
        let (t, d, dh) = (dm.t, dm.d, dm.dh);
        let mut y = vec![0f32; dm.b * t * d];
        y.par_chunks_mut(t * d)
            .zip(qkv.par_chunks(t * 3 * d))
            .for_each_init(
                || Head::new(dm),
                |head, (y, qkv)| {
                    for h in 0..dm.h {
                        head.load(qkv, h, dm);
                        for i in 0..t {
                            let out = &mut y[i * d + h * dh..i * d + (h + 1) * dh];
                            for j in 0..=i {
                                axpy(head.p[i * t + j], &head.v[j * dh..(j + 1) * dh], out);
                            }
                        }
                    }
                },
            );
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
        let (t, d, dh) = (dm.t, dm.d, dm.dh);
        let scale = 1.0 / (dh as f32).sqrt();
        let mut dqkv = vec![0f32; qkv.len()];
        dqkv.par_chunks_mut(t * 3 * d)
            .zip(qkv.par_chunks(t * 3 * d).zip(dy.par_chunks(t * d)))
            .for_each_init(
                || (Head::new(dm), vec![0f32; t], vec![0f32; t * dh]),
                |(head, ds, dk), (dqkv, (qkv, dy))| {
                    for h in 0..dm.h {
                        head.load(qkv, h, dm);
                        dk.fill(0.0);
                        for i in 0..t {
                            let dyi = &dy[i * d + h * dh..i * d + (h + 1) * dh];
                            let p = &head.p[i * t..(i + 1) * t];
                            // dP_ij = dy_i . v_j; dS_ij = P_ij (dP_ij - sum_j P_ij dP_ij).
                            let mut weighted = 0.0;
                            for j in 0..=i {
                                ds[j] = dot(dyi, &head.v[j * dh..(j + 1) * dh]);
                                weighted += p[j] * ds[j];
                            }
                            let dq = &mut dqkv[i * 3 * d + h * dh..i * 3 * d + (h + 1) * dh];
                            for j in 0..=i {
                                let s = p[j] * (ds[j] - weighted) * scale;
                                axpy(s, &head.k[j * dh..(j + 1) * dh], dq);
                                axpy(
                                    s,
                                    &head.q[i * dh..(i + 1) * dh],
                                    &mut dk[j * dh..(j + 1) * dh],
                                );
                            }
                        }
                        // dv_j = sum_{i >= j} P_ij dy_i, and dk into place.
                        for j in 0..t {
                            let row = &mut dqkv[j * 3 * d..(j + 1) * 3 * d];
                            row[d + h * dh..d + (h + 1) * dh]
                                .copy_from_slice(&dk[j * dh..(j + 1) * dh]);
                            let dv = &mut row[2 * d + h * dh..2 * d + (h + 1) * dh];
                            for i in j..t {
                                axpy(
                                    head.p[i * t + j],
                                    &dy[i * d + h * dh..i * d + (h + 1) * dh],
                                    dv,
                                );
                            }
                        }
                    }
                },
            );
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
                |head, (out, qkv)| {
                    for hh in 0..h {
                        head.load(qkv, hh, dm);
                        out[hh * t * t..(hh + 1) * t * t].copy_from_slice(&head.p);
                    }
                },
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
