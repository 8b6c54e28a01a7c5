//! GELU, the exact erf form (PyTorch's default), forward and backward.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::simd::{exp_lanes, multiversion};
use super::{MIN_TASK_ELEMS, f32_slice};

const FRAC_1_SQRT_2: f32 = std::f32::consts::FRAC_1_SQRT_2;
/// 1 / sqrt(2 pi).
const INV_SQRT_2PI: f32 = 0.398_942_3;

/// `erf` of `L` values as a rational function on `[-4, 4]` (erf is +-1 in f32 beyond): the
/// odd/even minimax polynomials Eigen and XLA use, a few ulp from libm's `erff` and, unlike a
/// call into libm, branch-free, so that it vectorises. Stage by stage over the lanes, as
/// [`exp_lanes`], each Horner step a fused multiply-add.
#[inline(always)]
fn erf_lanes<const L: usize>(x: [f32; L]) -> [f32; L] {
    const P: [f32; 7] = [
        -2.726_142_3e-10,
        2.770_681_4e-8,
        -2.101_024e-6,
        -5.692_506_4e-5,
        -7.349_906_3e-4,
        -2.954_6e-3,
        -1.609_603_3e-2,
    ];
    const Q: [f32; 5] = [
        -1.456_607_2e-5,
        -2.133_740_6e-4,
        -1.682_827e-3,
        -7.373_329e-3,
        -1.426_474e-2,
    ];
    let z = x.map(|x| x.clamp(-4.0, 4.0));
    let z2 = z.map(|z| z * z);
    let (mut p, mut q) = ([P[0]; L], [Q[0]; L]);
    for j in 1..P.len() {
        for i in 0..L {
            p[i] = p[i].mul_add(z2[i], P[j]);
        }
        if j < Q.len() {
            for i in 0..L {
                q[i] = q[i].mul_add(z2[i], Q[j]);
            }
        }
    }
    std::array::from_fn(|i| z[i] * p[i] / q[i])
}

/// `Phi(x)`, the standard normal CDF (GELU is `x Phi(x)`), of `L` values.
#[inline(always)]
fn cdf_lanes<const L: usize>(x: &[f32; L]) -> [f32; L] {
    erf_lanes(x.map(|x| x * FRAC_1_SQRT_2)).map(|e| 0.5 * (1.0 + e))
}

/// `gelu'(x) = Phi(x) + x phi(x)` of `L` values, from their `Phi(x)`.
#[inline(always)]
fn slope_lanes<const L: usize>(x: &[f32; L], cdf: &[f32; L]) -> [f32; L] {
    let mut a = [0f32; L];
    for i in 0..L {
        a[i] = -0.5 * x[i] * x[i];
    }
    let e = exp_lanes(a);
    let mut out = [0f32; L];
    for i in 0..L {
        out[i] = x[i].mul_add(INV_SQRT_2PI * e[i], cdf[i]);
    }
    out
}

/// Elements per step of the loops below: two AVX2 vectors (or one AVX-512 vector) side by
/// side, as many as the sixteen vector registers hold without spilling.
const LANES: usize = 16;

/// `f` on each block of [`LANES`] elements of `x` and its place in `out`, a short tail
/// through a padded block.
#[inline(always)]
fn by_blocks(
    x: &[f32],
    out: &mut [f32],
    mut f: impl FnMut(&[f32; LANES], &mut [f32; LANES], std::ops::Range<usize>),
) {
    let (xs, x_tail) = x.as_chunks::<LANES>();
    let (os, o_tail) = out.as_chunks_mut::<LANES>();
    for (b, (x, o)) in xs.iter().zip(os.iter_mut()).enumerate() {
        f(x, o, b * LANES..(b + 1) * LANES);
    }
    if !x_tail.is_empty() {
        let (mut x, mut o) = ([0f32; LANES], [0f32; LANES]);
        let (n, at) = (x_tail.len(), xs.len() * LANES);
        x[..n].copy_from_slice(x_tail);
        f(&x, &mut o, at..at + n);
        o_tail.copy_from_slice(&o[..n]);
    }
}

multiversion! {
    fn gelu_chunk(x: &[f32], y: &mut [f32]) {
        by_blocks(x, y, |x, y, _| {
            let c = cdf_lanes(x);
            *y = std::array::from_fn(|i| x[i] * c[i]);
        });
    }
}

multiversion! {
    fn gelu_backward_chunk(x: &[f32], dy: &[f32], dx: &mut [f32]) {
        by_blocks(x, dx, |x, dx, at| {
            let s = slope_lanes(x, &cdf_lanes(x));
            for (i, g) in dy[at].iter().enumerate() {
                dx[i] = g * s[i];
            }
        });
    }
}

multiversion! {
    fn gelu_and_slope_chunk(x: &mut [f32], y: &mut [f32]) {
        let (xs, x_tail) = x.as_chunks_mut::<LANES>();
        let (ys, y_tail) = y.as_chunks_mut::<LANES>();
        let block = |x: &mut [f32; LANES], y: &mut [f32; LANES]| {
            let c = cdf_lanes(x);
            let s = slope_lanes(x, &c);
            *y = std::array::from_fn(|i| x[i] * c[i]);
            *x = s;
        };
        for (x, y) in xs.iter_mut().zip(ys.iter_mut()) {
            block(x, y);
        }
        if !x_tail.is_empty() {
            let (mut x, mut y) = ([0f32; LANES], [0f32; LANES]);
            let n = x_tail.len();
            x[..n].copy_from_slice(x_tail);
            block(&mut x, &mut y);
            x_tail.copy_from_slice(&x[..n]);
            y_tail[..n].copy_from_slice(&y[..n]);
        }
    }
}

multiversion! {
    fn scale_chunk(slope: &[f32], dy: &mut [f32]) {
        for (g, &s) in dy.iter_mut().zip(slope) {
            *g *= s;
        }
    }
}

/// `y = gelu(x)` on the rayon pool.
pub(super) fn forward_into(x: &[f32], y: &mut [f32]) {
    y.par_chunks_mut(MIN_TASK_ELEMS)
        .zip(x.par_chunks(MIN_TASK_ELEMS))
        .for_each(|(y, x)| gelu_chunk(x, y));
}

/// `y = gelu(x)`, with `x` overwritten by `gelu'(x)`, on the rayon pool: a forward whose
/// backward is [`backward_by_slope`]. The forward, which has the `erf` at hand, pays the
/// `exp`; the backward is one product per element. The slope is the expression
/// [`backward_into`] evaluates, so the gradients keep their bits.
pub(super) fn forward_keeping_slope(x: &mut [f32], y: &mut [f32]) {
    y.par_chunks_mut(MIN_TASK_ELEMS)
        .zip(x.par_chunks_mut(MIN_TASK_ELEMS))
        .for_each(|(y, x)| gelu_and_slope_chunk(x, y));
}

/// `dy *= slope` (`slope` from [`forward_keeping_slope`]): `dy` becomes the input's gradient.
pub(super) fn backward_by_slope(slope: &[f32], dy: &mut [f32]) {
    dy.par_chunks_mut(MIN_TASK_ELEMS)
        .zip(slope.par_chunks(MIN_TASK_ELEMS))
        .for_each(|(dy, s)| scale_chunk(s, dy));
}

/// `dx = dy * gelu'(x)` on the rayon pool.
pub(super) fn backward_into(x: &[f32], dy: &[f32], dx: &mut [f32]) {
    dx.par_chunks_mut(MIN_TASK_ELEMS)
        .zip(
            x.par_chunks(MIN_TASK_ELEMS)
                .zip(dy.par_chunks(MIN_TASK_ELEMS)),
        )
        .for_each(|(dx, (x, dy))| gelu_backward_chunk(x, dy, dx));
}

struct Gelu;

impl CustomOp1 for Gelu {
    fn name(&self) -> &'static str {
        "madt-gelu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s, l, self.name())?;
        let mut y = vec![0f32; x.len()];
        forward_into(x, &mut y);
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, _y: &Tensor, dy: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(x.apply_op2_no_bwd(&dy.contiguous()?, &GeluBackward)?))
    }
}

/// `dx = dy * (Phi(x) + x phi(x))`.
struct GeluBackward;

impl CustomOp2 for GeluBackward {
    fn name(&self) -> &'static str {
        "madt-gelu-bwd"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, self.name())?;
        let dy = f32_slice(s2, l2, self.name())?;
        let mut dx = vec![0f32; x.len()];
        backward_into(x, dy, &mut dx);
        Ok((CpuStorage::F32(dx), l1.shape().clone()))
    }
}

/// GELU (erf form), with a backward.
///
/// # Shapes
/// - `x`: any shape, f32
/// - output: same shape
pub fn gelu(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Gelu)
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_kept_slope_gives_the_bits_of_the_backward() {
        let x: Vec<f32> = (-3000..3000).map(|i| i as f32 * 2.1e-3).collect();
        let dy: Vec<f32> = x.iter().map(|v| (v * 7.0).sin()).collect();
        let (mut y, mut y_kept) = (vec![0.0; x.len()], vec![0.0; x.len()]);
        super::forward_into(&x, &mut y);
        let mut slope = x.clone();
        super::forward_keeping_slope(&mut slope, &mut y_kept);
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&y), bits(&y_kept));
        let mut dx = vec![0.0; x.len()];
        super::backward_into(&x, &dy, &mut dx);
        let mut dx_kept = dy.clone();
        super::backward_by_slope(&slope, &mut dx_kept);
        assert_eq!(bits(&dx), bits(&dx_kept));
    }

    #[test]
    fn erf_matches_libm() {
        let mut worst = 0f32;
        for i in -100_000..=100_000 {
            let x = i as f32 * 6e-5;
            worst = worst.max((super::erf_lanes([x])[0] - libm::erff(x)).abs());
        }
        assert!(worst < 5e-7, "max |erf - erff| = {worst}");
        let erf = |x| super::erf_lanes([x])[0];
        assert!((erf(10.0) - 1.0).abs() < 2e-7 && (erf(-10.0) + 1.0).abs() < 2e-7);
    }
}
