//! Layer normalisation over the last dimension, forward and backward.

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor, bail};
use rayon::prelude::*;

use super::simd::multiversion;
#[cfg(target_arch = "x86_64")]
use super::{SimdTier, simd_tier};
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

/// Rows of `d` values the AVX2 kernels take eight at a time: all but the last `rows % 8`,
/// when the rows are whole vectors and the tier has AVX2 (else none).
fn blocked_rows(rows: usize, d: usize) -> usize {
    #[cfg(target_arch = "x86_64")]
    if d.is_multiple_of(8) && simd_tier() != SimdTier::Baseline {
        return rows / BLOCK * BLOCK;
    }
    let _ = (rows, d);
    0
}

/// [`normalise_rows`] on the rows of one task: eight at a time where [`blocked_rows`] says
/// so, the same arithmetic as row by row (the same bits), the rest row by row.
fn normalise_task(x: &[f32], y: &mut [f32], w: &[f32], b: &[f32], eps: f32) {
    let d = w.len();
    let blocked = blocked_rows(x.len() / d, d) * d;
    #[cfg(target_arch = "x86_64")]
    if blocked > 0 {
        // SAFETY: `blocked_rows` checked AVX2 and FMA, and that the rows are whole vectors.
        unsafe { avx2::normalise_blocks(&x[..blocked], &mut y[..blocked], w, b, eps) };
    }
    normalise_rows(&x[blocked..], &mut y[blocked..], w, b, eps);
}

/// [`normalise_rows_backward`] on the rows of one task, as [`normalise_task`] splits them.
fn backward_task(x: &[f32], dy: &[f32], w: &[f32], dx: &mut [f32], acc: &mut [f32], eps: f32) {
    let d = w.len();
    let blocked = blocked_rows(x.len() / d, d) * d;
    #[cfg(target_arch = "x86_64")]
    if blocked > 0 {
        // SAFETY: as in `normalise_task`.
        unsafe {
            avx2::normalise_blocks_backward(
                &x[..blocked],
                &dy[..blocked],
                w,
                &mut dx[..blocked],
                acc,
                eps,
            )
        };
    }
    normalise_rows_backward(
        &x[blocked..],
        &dy[blocked..],
        w,
        &mut dx[blocked..],
        acc,
        eps,
    );
}

/// Rows per block of the AVX2 kernels.
const BLOCK: usize = 8;

/// Layer norm eight rows at a time. A row of a small model is a few vectors: row by row,
/// each row's two reductions, its square root and divisions are one dependent chain, and
/// the chain is most of the time. Eight rows' chains side by side overlap, and their
/// horizontal sums, square roots and divisions share vectors. Each row's arithmetic is
/// exactly [`normalise_rows`]'s and [`normalise_rows_backward`]'s (the same operations in
/// the same order, the lanes summed as [`super::lanes_sum`] does), so the bits do not depend
/// on which rows went through which path.
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    use super::BLOCK;

    /// The lane sums of eight rows' 8-lane accumulators in [`super::super::lanes_sum`]'s
    /// order: vector `i` holds row `2i`'s sum in its low four lanes and row `2i + 1`'s in
    /// its high four.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn pair_sums(a: [__m256; BLOCK]) -> [__m256; BLOCK / 2] {
        std::array::from_fn(|i| {
            let (r, s) = (a[2 * i], a[2 * i + 1]);
            // b_j = a_j + a_{j + 4}, rows r and s side by side.
            let b = _mm256_add_ps(
                _mm256_permute2f128_ps(r, s, 0x20),
                _mm256_permute2f128_ps(r, s, 0x31),
            );
            // (b_0 + b_2, b_1 + b_3) in each half, then their sum in every lane.
            let e = _mm256_add_ps(b, _mm256_permute_ps(b, 0b01_00_11_10));
            _mm256_add_ps(e, _mm256_permute_ps(e, 0b10_11_00_01))
        })
    }

    /// Row `r`'s value of [`pair_sums`]-shaped vectors, in every lane.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn row_of(v: &[__m256; BLOCK / 2], r: usize) -> __m256 {
        let pair = v[r / 2];
        if r.is_multiple_of(2) {
            _mm256_permute2f128_ps(pair, pair, 0x00)
        } else {
            _mm256_permute2f128_ps(pair, pair, 0x11)
        }
    }

    /// Each row's mean and reciprocal standard deviation, as `super::moments` computes
    /// them, for the eight rows of `d` values at `x`.
    ///
    /// # Safety
    /// `x` holds `8 d` values, `d` a multiple of 8.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn moments(x: &[f32], d: usize, eps: f32) -> ([__m256; 4], [__m256; 4]) {
        let load = |r: usize, c: usize| unsafe { _mm256_loadu_ps(x.as_ptr().add(r * d + c)) };
        let n = _mm256_set1_ps(d as f32);
        let sums = pair_sums(std::array::from_fn(|r| {
            (0..d)
                .step_by(8)
                .fold(_mm256_setzero_ps(), |acc, c| _mm256_add_ps(acc, load(r, c)))
        }));
        let mean = sums.map(|s| _mm256_div_ps(s, n));
        let sq_dev = pair_sums(std::array::from_fn(|r| {
            let m = row_of(&mean, r);
            (0..d).step_by(8).fold(_mm256_setzero_ps(), |acc, c| {
                let t = _mm256_sub_ps(load(r, c), m);
                _mm256_add_ps(acc, _mm256_mul_ps(t, t))
            })
        }));
        let (one, eps) = (_mm256_set1_ps(1.0), _mm256_set1_ps(eps));
        let rstd = sq_dev
            .map(|v| _mm256_div_ps(one, _mm256_sqrt_ps(_mm256_add_ps(_mm256_div_ps(v, n), eps))));
        (mean, rstd)
    }

    /// `super::normalise_rows` on rows in blocks of eight (`x.len()` a multiple of `8 d`).
    ///
    /// # Safety
    /// AVX2 and FMA; `d = w.len() = b.len()` a multiple of 8, `y` as long as `x`.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn normalise_blocks(
        x: &[f32],
        y: &mut [f32],
        w: &[f32],
        b: &[f32],
        eps: f32,
    ) {
        let d = w.len();
        assert!(
            d.is_multiple_of(8)
                && b.len() == d
                && x.len() == y.len()
                && x.len().is_multiple_of(BLOCK * d),
            "normalise_blocks: shapes checked by the callers"
        );
        for (x, y) in x.chunks_exact(BLOCK * d).zip(y.chunks_exact_mut(BLOCK * d)) {
            // SAFETY: eight rows of `d` values.
            let (mean, rstd) = unsafe { moments(x, d, eps) };
            for r in 0..BLOCK {
                let (m, rs) = (row_of(&mean, r), row_of(&rstd, r));
                for c in (0..d).step_by(8) {
                    // SAFETY: `r * d + c + 8 <= 8 d`, `c + 8 <= d`.
                    unsafe {
                        let xv = _mm256_loadu_ps(x.as_ptr().add(r * d + c));
                        let (wv, bv) = (
                            _mm256_loadu_ps(w.as_ptr().add(c)),
                            _mm256_loadu_ps(b.as_ptr().add(c)),
                        );
                        let v = _mm256_mul_ps(_mm256_mul_ps(_mm256_sub_ps(xv, m), rs), wv);
                        _mm256_storeu_ps(y.as_mut_ptr().add(r * d + c), _mm256_add_ps(v, bv));
                    }
                }
            }
        }
    }

    /// `super::normalise_rows_backward` on rows in blocks of eight (`x.len()` a multiple of
    /// `8 d`): `dx`, and the rows' contributions to `acc = [dw | db]`, row after row.
    ///
    /// # Safety
    /// AVX2 and FMA; `d = w.len()` a multiple of 8, `dy` and `dx` as long as `x`, `acc` `2 d`.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn normalise_blocks_backward(
        x: &[f32],
        dy: &[f32],
        w: &[f32],
        dx: &mut [f32],
        acc: &mut [f32],
        eps: f32,
    ) {
        let d = w.len();
        assert!(
            d.is_multiple_of(8)
                && dy.len() == x.len()
                && dx.len() == x.len()
                && acc.len() == 2 * d
                && x.len().is_multiple_of(BLOCK * d),
            "normalise_blocks_backward: shapes checked by the callers"
        );
        let n = _mm256_set1_ps(d as f32);
        let blocks = x.chunks_exact(BLOCK * d).zip(dy.chunks_exact(BLOCK * d));
        for ((x, dy), dx) in blocks.zip(dx.chunks_exact_mut(BLOCK * d)) {
            // SAFETY: eight rows of `d` values.
            let (mean, rstd) = unsafe { moments(x, d, eps) };
            // SAFETY (the loads below): `r * d + c + 8 <= 8 d`, `c + 8 <= d`, `d + c + 8 <= 2 d`.
            let at = |v: &[f32], i: usize| unsafe { _mm256_loadu_ps(v.as_ptr().add(i)) };
            let (mut sg, mut sgx) = ([_mm256_setzero_ps(); BLOCK], [_mm256_setzero_ps(); BLOCK]);
            for r in 0..BLOCK {
                let (m, rs) = (row_of(&mean, r), row_of(&rstd, r));
                for c in (0..d).step_by(8) {
                    let g = _mm256_mul_ps(at(dy, r * d + c), at(w, c));
                    sg[r] = _mm256_add_ps(sg[r], g);
                    let xhat = _mm256_mul_ps(_mm256_sub_ps(at(x, r * d + c), m), rs);
                    sgx[r] = _mm256_add_ps(sgx[r], _mm256_mul_ps(g, xhat));
                }
                // The parameters' gradients, as the row-by-row pass adds them.
                for c in (0..d).step_by(8) {
                    let dyv = at(dy, r * d + c);
                    let xhat = _mm256_mul_ps(_mm256_sub_ps(at(x, r * d + c), m), rs);
                    let dw = _mm256_add_ps(at(acc, c), _mm256_mul_ps(dyv, xhat));
                    let db = _mm256_add_ps(at(acc, d + c), dyv);
                    // SAFETY: within `acc`.
                    unsafe {
                        _mm256_storeu_ps(acc.as_mut_ptr().add(c), dw);
                        _mm256_storeu_ps(acc.as_mut_ptr().add(d + c), db);
                    }
                }
            }
            // The row-by-row sums add their (empty) scalar tails, from +0.
            let zero = _mm256_setzero_ps();
            let mean_g = pair_sums(sg).map(|s| _mm256_div_ps(_mm256_add_ps(s, zero), n));
            let mean_gx = pair_sums(sgx).map(|s| _mm256_div_ps(_mm256_add_ps(s, zero), n));
            for r in 0..BLOCK {
                let (m, rs) = (row_of(&mean, r), row_of(&rstd, r));
                let (mg, mgx) = (row_of(&mean_g, r), row_of(&mean_gx, r));
                for c in (0..d).step_by(8) {
                    let xhat = _mm256_mul_ps(_mm256_sub_ps(at(x, r * d + c), m), rs);
                    let g = _mm256_mul_ps(at(dy, r * d + c), at(w, c));
                    let inner = _mm256_sub_ps(_mm256_sub_ps(g, mg), _mm256_mul_ps(xhat, mgx));
                    // SAFETY: within `dx`.
                    unsafe {
                        _mm256_storeu_ps(dx.as_mut_ptr().add(r * d + c), _mm256_mul_ps(rs, inner))
                    };
                }
            }
        }
    }
}

/// Layer norm of the `w.len()`-wide rows of `x` into `y`, on the rayon pool.
pub(crate) fn forward_into(x: &[f32], w: &[f32], b: &[f32], eps: f32, y: &mut [f32]) {
    let chunk = w.len() * rows_per_task(w.len());
    y.par_chunks_mut(chunk)
        .zip(x.par_chunks(chunk))
        .for_each(|(y, x)| normalise_task(x, y, w, b, eps));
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
            backward_task(x, dy, w, dx, &mut acc, eps);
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

#[cfg(test)]
mod tests {
    /// Rows eight at a time give the bits of rows one at a time, forward and backward, the
    /// parameters' gradients included (on a tier without AVX2 both are the row-by-row path).
    #[test]
    fn blocks_of_rows_give_the_bits_of_single_rows() {
        let value = |i: usize, s: usize| ((i * s % 101) as f32 - 50.0) / 23.0;
        for (rows, d) in [(8, 8), (21, 32), (16, 64), (9, 24), (11, 16)] {
            let x: Vec<f32> = (0..rows * d)
                .map(|i| value(i, 7) * (1 + i % 5) as f32)
                .collect();
            let dy: Vec<f32> = (0..rows * d).map(|i| value(i, 11)).collect();
            let w: Vec<f32> = (0..d).map(|i| value(i, 3)).collect();
            let b: Vec<f32> = (0..d).map(|i| value(i, 13)).collect();
            let (mut blocked, mut single) = (vec![0f32; rows * d], vec![0f32; rows * d]);
            super::normalise_task(&x, &mut blocked, &w, &b, 1e-5);
            super::normalise_rows(&x, &mut single, &w, &b, 1e-5);
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&blocked), bits(&single), "forward, {rows} x {d}");
            let (mut dx_b, mut dx_s) = (vec![0f32; rows * d], vec![0f32; rows * d]);
            let (mut acc_b, mut acc_s) = (vec![0.5f32; 2 * d], vec![0.5f32; 2 * d]);
            super::backward_task(&x, &dy, &w, &mut dx_b, &mut acc_b, 1e-5);
            super::normalise_rows_backward(&x, &dy, &w, &mut dx_s, &mut acc_s, 1e-5);
            assert_eq!(bits(&dx_b), bits(&dx_s), "dx, {rows} x {d}");
            assert_eq!(bits(&acc_b), bits(&acc_s), "dw and db, {rows} x {d}");
        }
    }
}
