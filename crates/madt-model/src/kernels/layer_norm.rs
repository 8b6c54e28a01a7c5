//! Layer normalisation over the last dimension, forward and backward.

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor, bail};
use rayon::prelude::*;

use super::simd::multiversion;
use super::{f32_slice, rows_per_task};

struct LayerNorm {
    eps: f32,
}

/// Mean and reciprocal standard deviation of a row.
#[inline(always)]
fn moments(x: &[f32], eps: f32) -> (f32, f32) {
    let n = x.len() as f32;
    let mean = super::sum(x) / n;
    let var = super::sum_sq_dev(x, mean) / n;
    (mean, 1.0 / (var + eps).sqrt())
}

multiversion! {
    /// Normalises the `d`-wide rows of `x` into `y`.
    fn normalise_rows(x: &[f32], y: &mut [f32], w: &[f32], b: &[f32], eps: f32) {
        let d = w.len();
        for (y, x) in y.chunks_exact_mut(d).zip(x.chunks_exact(d)) {
            let (mean, rstd) = moments(x, eps);
            // Zipped rather than indexed: no bounds checks, so the loop vectorises.
            for (((y, &x), &w), &b) in y.iter_mut().zip(x).zip(w).zip(b) {
                *y = (x - mean) * rstd * w + b;
            }
        }
    }
}

/// `(sum_i g_i, sum_i g_i xhat_i)` with `g = dy w`, `xhat = (x - mean) rstd`, and each row's
/// `dw += dy xhat`, `db += dy`: the first pass of the backward, with `LANES` partial sums so
/// that the two reductions vectorise (one running sum is a chain the compiler must keep).
#[inline(always)]
fn backward_sums(
    x: &[f32],
    dy: &[f32],
    w: &[f32],
    mean: f32,
    rstd: f32,
    dw: &mut [f32],
    db: &mut [f32],
) -> (f32, f32) {
    use super::LANES;
    let (mut sg, mut sgx) = ([0f32; LANES], [0f32; LANES]);
    // Whole `LANES`-wide blocks as arrays, so that the inner loop has no bounds checks.
    let (xb, xt) = x.as_chunks::<LANES>();
    let (dyb, dyt) = dy.as_chunks::<LANES>();
    let (wb, wt) = w.as_chunks::<LANES>();
    for ((x, dy), w) in xb.iter().zip(dyb).zip(wb) {
        for l in 0..LANES {
            let g = dy[l] * w[l];
            sg[l] += g;
            sgx[l] += g * ((x[l] - mean) * rstd);
        }
    }
    let (mut tg, mut tgx) = (0f32, 0f32);
    for ((&x, &dy), &w) in xt.iter().zip(dyt).zip(wt) {
        tg += dy * w;
        tgx += dy * w * ((x - mean) * rstd);
    }
    // The parameter gradients in a pass of their own: element-wise, no reduction.
    for (((dw, db), &x), &dy) in dw.iter_mut().zip(db.iter_mut()).zip(x).zip(dy) {
        *dw += dy * ((x - mean) * rstd);
        *db += dy;
    }
    (super::lanes_sum(sg) + tg, super::lanes_sum(sgx) + tgx)
}

multiversion! {
    /// The backward of [`normalise_rows`]: `dx` for these rows, and their contributions to
    /// `dw` and `db` added into `acc = [dw | db]`.
    fn normalise_rows_backward(
        x: &[f32],
        dy: &[f32],
        w: &[f32],
        dx: &mut [f32],
        acc: &mut [f32],
        eps: f32,
    ) {
        let d = w.len();
        let (dw, db) = acc.split_at_mut(d);
        for ((dx, x), dy) in dx
            .chunks_exact_mut(d)
            .zip(x.chunks_exact(d))
            .zip(dy.chunks_exact(d))
        {
            let (mean, rstd) = moments(x, eps);
            let (sum_g, sum_gx) = backward_sums(x, dy, w, mean, rstd, dw, db);
            let (mean_g, mean_gx) = (sum_g / d as f32, sum_gx / d as f32);
            for (((dx, &x), &dy), &w) in dx.iter_mut().zip(x).zip(dy).zip(w) {
                let xhat = (x - mean) * rstd;
                *dx = rstd * (dy * w - mean_g - xhat * mean_gx);
            }
        }
    }
}

/// Layer norm of the `w.len()`-wide rows of `x` into `y`, on the rayon pool.
pub(crate) fn forward_into(x: &[f32], w: &[f32], b: &[f32], eps: f32, y: &mut [f32]) {
    let chunk = w.len() * rows_per_task(w.len());
    y.par_chunks_mut(chunk)
        .zip(x.par_chunks(chunk))
        .for_each(|(y, x)| normalise_rows(x, y, w, b, eps));
}

/// The backward of [`forward_into`]: `dx` (overwritten), and `dw`, `db` added into.
pub(super) fn backward_into(
    x: &[f32],
    w: &[f32],
    dy: &[f32],
    eps: f32,
    dx: &mut [f32],
    dw: &mut [f32],
    db: &mut [f32],
) {
    let d = w.len();
    let chunk = d * rows_per_task(d);
    // Each task returns its partial sums of dw and db; they are added up afterwards, in
    // chunk order, so that the result does not depend on which thread ran what.
    let partials: Vec<Vec<f32>> = dx
        .par_chunks_mut(chunk)
        .zip(x.par_chunks(chunk).zip(dy.par_chunks(chunk)))
        .map(|(dx, (x, dy))| {
            let mut acc = vec![0f32; 2 * d];
            normalise_rows_backward(x, dy, w, dx, &mut acc, eps);
            acc
        })
        .collect();
    for p in partials {
        let (pw, pb) = p.split_at(d);
        dw.iter_mut().zip(pw).for_each(|(t, v)| *t += v);
        db.iter_mut().zip(pb).for_each(|(t, v)| *t += v);
    }
}

impl CustomOp3 for LayerNorm {
    fn name(&self) -> &'static str {
        "madt-layer-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, self.name())?;
        let w = f32_slice(s2, l2, self.name())?;
        let b = f32_slice(s3, l3, self.name())?;
        let d = w.len();
        if d == 0 || b.len() != d || l1.dims().last() != Some(&d) {
            bail!(
                "{}: weight and bias must match the last dimension",
                self.name()
            );
        }
        let mut y = vec![0f32; x.len()];
        forward_into(x, w, b, self.eps, &mut y);
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _y: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let packed =
            x.apply_op3_no_bwd(w, &dy.contiguous()?, &LayerNormBackward { eps: self.eps })?;
        let n = x.elem_count();
        let d = w.elem_count();
        let dx = packed.narrow(0, 0, n)?.reshape(x.shape())?;
        let dw = packed.narrow(0, n, d)?;
        let db = packed.narrow(0, n + d, d)?;
        Ok((Some(dx), Some(dw), Some(db)))
    }
}

/// `(x, w, dy) -> [dx (flat), dw, db]` in one flat tensor.
struct LayerNormBackward {
    eps: f32,
}

impl CustomOp3 for LayerNormBackward {
    fn name(&self) -> &'static str {
        "madt-layer-norm-bwd"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, self.name())?;
        let w = f32_slice(s2, l2, self.name())?;
        let dy = f32_slice(s3, l3, self.name())?;
        let (d, n) = (w.len(), x.len());
        let mut out = vec![0f32; n + 2 * d];
        let (dx, dwb) = out.split_at_mut(n);
        let (dw, db) = dwb.split_at_mut(d);
        backward_into(x, w, dy, self.eps, dx, dw, db);
        Ok((CpuStorage::F32(out), Shape::from(n + 2 * d)))
    }
}

/// Layer normalisation over the last dimension (biased variance, as PyTorch), with a backward
/// for `x`, `weight` and `bias` (unlike `candle_nn::LayerNorm` on contiguous input).
///
/// # Shapes
/// - `x`: `[..., D]` f32
/// - `weight`, `bias`: `[D]`
/// - output: `[..., D]`
pub fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f32) -> Result<Tensor> {
    x.contiguous()?.apply_op3(
        &weight.contiguous()?,
        &bias.contiguous()?,
        LayerNorm { eps },
    )
}
