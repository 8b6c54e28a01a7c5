//! Bias addition over the last dimension whose backward reduces the bias gradient in one
//! parallel pass (candle's broadcast-add backward sums on one thread).

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor, bail};
use rayon::prelude::*;

use super::{f32_slice, rows_per_task};

struct BiasAdd;

impl CustomOp2 for BiasAdd {
    fn name(&self) -> &'static str {
        "madt-bias-add"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, self.name())?;
        let b = f32_slice(s2, l2, self.name())?;
        let d = b.len();
        if d == 0 || l1.dims().last() != Some(&d) {
            bail!("{}: the bias must match the last dimension", self.name());
        }
        let chunk = d * rows_per_task(d);
        let mut y = x.to_vec();
        y.par_chunks_mut(chunk).for_each(|rows| {
            for row in rows.chunks_exact_mut(d) {
                for (v, b) in row.iter_mut().zip(b) {
                    *v += b;
                }
            }
        });
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        _x: &Tensor,
        b: &Tensor,
        _y: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let db = dy.contiguous()?.apply_op1_no_bwd(&ColumnSum {
            cols: b.elem_count(),
        })?;
        Ok((Some(dy.clone()), Some(db)))
    }
}

/// Sums `[rows, cols]` over rows.
struct ColumnSum {
    cols: usize,
}

impl CustomOp1 for ColumnSum {
    fn name(&self) -> &'static str {
        "madt-column-sum"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s, l, self.name())?;
        let d = self.cols;
        let chunk = d * rows_per_task(d);
        let sums = x
            .par_chunks(chunk)
            .map(|rows| {
                let mut acc = vec![0f32; d];
                for row in rows.chunks_exact(d) {
                    for (a, v) in acc.iter_mut().zip(row) {
                        *a += v;
                    }
                }
                acc
            })
            .reduce(
                || vec![0f32; d],
                |mut a, b| {
                    a.iter_mut().zip(b).for_each(|(a, b)| *a += b);
                    a
                },
            );
        Ok((CpuStorage::F32(sums), Shape::from(d)))
    }
}

/// `x + bias` broadcast over all but the last dimension, with a parallel backward.
///
/// # Shapes
/// - `x`: `[..., D]` f32; `bias`: `[D]`
/// - output: `[..., D]`
pub fn bias_add(x: &Tensor, bias: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op2(&bias.contiguous()?, BiasAdd)
}
