//! `x W^T + b` as one op with its own backward.
//!
//! Through candle's graph a `Linear` is four nodes (reshape, transpose, matmul, broadcast
//! add), and its backprop allocates, zero-fills and adds into a gradient buffer for each, and
//! sums the bias gradient on one thread. Here the forward is one GEMM that starts from the bias
//! rows, and the backward is two GEMMs reading the stored operands in place (`dx = dy W`,
//! `dW = dy^T x`, no transposed copies) and one parallel column sum (`db`).

use candle_core::{
    CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor, bail,
};
use rayon::prelude::*;

use super::matmul::{View, gemm_into};
use super::simd::multiversion;
use super::{f32_slice, rows_per_task};

/// Rows of `x` (all leading dimensions) and features, after checking `x: [.., K]`,
/// `w: [N, K]` and (if given) `b: [N]`.
fn dims(op: &str, x: &Layout, w: &Layout, b: Option<&Layout>) -> Result<(usize, usize, usize)> {
    let (&k, lead) = match x.dims().split_last() {
        Some(split) => split,
        None => bail!("{op}: the input needs a feature dimension"),
    };
    let &[n, wk] = w.dims() else {
        bail!("{op}: the weight must be [out, in], got {:?}", w.dims())
    };
    if wk != k {
        bail!("{op}: the input has {k} features, the weight expects {wk}");
    }
    if let Some(b) = b
        && b.dims() != [n]
    {
        bail!("{op}: the bias must be [{n}], got {:?}", b.dims());
    }
    Ok((lead.iter().product(), k, n))
}

/// `y = x W^T + b` for `x [M, K]`, `w [N, K]`, `b [N]`, `y [M, N]` (overwritten).
pub(crate) fn forward_into(x: &[f32], w: &[f32], b: &[f32], y: &mut [f32]) {
    let n = b.len();
    for row in y.chunks_exact_mut(n.max(1)) {
        row.copy_from_slice(b);
    }
    accumulate_into(x, w, n, y);
}

/// `y += x W^T` for `x [M, K]`, `w [N, K]`, `y [M, N]`.
pub(super) fn accumulate_into(x: &[f32], w: &[f32], n: usize, y: &mut [f32]) {
    let k = w.len() / n.max(1);
    let m = y.len() / n.max(1);
    gemm_into(y, View::new(x, m, k), View::new(w, n, k).t(), true);
}

/// `dx = dy W` for `dy [M, N]`, `w [N, K]`, `dx [M, K]` (overwritten).
pub(super) fn input_grad_into(dy: &[f32], w: &[f32], n: usize, dx: &mut [f32]) {
    let k = w.len() / n.max(1);
    let m = dx.len() / k.max(1);
    gemm_into(dx, View::new(dy, m, n), View::new(w, n, k), false);
}

/// `dW (+)= dy^T x` for `dy [M, N]`, `x [M, K]`, `dw [N, K]`.
pub(super) fn weight_grad_into(dy: &[f32], x: &[f32], n: usize, dw: &mut [f32], accumulate: bool) {
    let k = dw.len() / n.max(1);
    let m = x.len() / k.max(1);
    gemm_into(dw, View::new(dy, m, n).t(), View::new(x, m, k), accumulate);
}

/// `out = sum over rows of x [M, out.len()]`, deterministic: partial sums over fixed chunks
/// added in chunk order, the same bits whichever thread ran which chunk (a rayon `reduce`
/// would combine in the order of its splits).
pub(super) fn column_sums_into(x: &[f32], out: &mut [f32]) {
    let d = out.len();
    out.fill(0.0);
    if d == 0 {
        return;
    }
    let chunk = d * rows_per_task(d);
    let partials: Vec<Vec<f32>> = x
        .par_chunks(chunk)
        .map(|rows| {
            let mut acc = vec![0f32; d];
            add_rows(rows, &mut acc);
            acc
        })
        .collect();
    for p in &partials {
        add_rows(p, out);
    }
}

struct LinearOp;

impl CustomOp3 for LinearOp {
    fn name(&self) -> &'static str {
        "madt-linear"
    }

    fn cpu_fwd(
        &self,
        sx: &CpuStorage,
        lx: &Layout,
        sw: &CpuStorage,
        lw: &Layout,
        sb: &CpuStorage,
        lb: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (m, _, n) = dims(self.name(), lx, lw, Some(lb))?;
        let (x, w, b) = (
            f32_slice(sx, lx, self.name())?,
            f32_slice(sw, lw, self.name())?,
            f32_slice(sb, lb, self.name())?,
        );
        let mut y = vec![0f32; m * n];
        forward_into(x, w, b, &mut y);
        let mut shape = lx.dims().to_vec();
        *shape.last_mut().expect("checked by dims") = n;
        Ok((CpuStorage::F32(y), Shape::from(shape)))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _y: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let dy = dy.contiguous()?;
        let dx = dy.apply_op2_no_bwd(w, &InputGrad)?;
        let dw = dy.apply_op2_no_bwd(x, &WeightGrad)?;
        let db = dy.apply_op1_no_bwd(&ColumnSum {
            cols: b.elem_count(),
        })?;
        Ok((Some(dx), Some(dw), Some(db)))
    }
}

/// `dx = dy W`: `[.., N] x [N, K] -> [.., K]`.
struct InputGrad;

impl CustomOp2 for InputGrad {
    fn name(&self) -> &'static str {
        "madt-linear-input-grad"
    }

    fn cpu_fwd(
        &self,
        sdy: &CpuStorage,
        ldy: &Layout,
        sw: &CpuStorage,
        lw: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (Some(&n), &[wn, k]) = (ldy.dims().last(), lw.dims()) else {
            bail!("{}: expected dy [.., N] and w [N, K]", self.name())
        };
        if wn != n {
            bail!("{}: dy has {n} features, the weight {wn} rows", self.name());
        }
        let m = ldy.shape().elem_count() / n.max(1);
        let (dy, w) = (
            f32_slice(sdy, ldy, self.name())?,
            f32_slice(sw, lw, self.name())?,
        );
        let mut dx = vec![0f32; m * k];
        input_grad_into(dy, w, n, &mut dx);
        let mut shape = ldy.dims().to_vec();
        *shape.last_mut().expect("checked above") = k;
        Ok((CpuStorage::F32(dx), Shape::from(shape)))
    }
}

/// `dW = dy^T x`: `[.., N] x [.., K] -> [N, K]`, summed over every leading position.
struct WeightGrad;

impl CustomOp2 for WeightGrad {
    fn name(&self) -> &'static str {
        "madt-linear-weight-grad"
    }

    fn cpu_fwd(
        &self,
        sdy: &CpuStorage,
        ldy: &Layout,
        sx: &CpuStorage,
        lx: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (Some(&n), Some(&k)) = (ldy.dims().last(), lx.dims().last()) else {
            bail!("{}: expected dy [.., N] and x [.., K]", self.name())
        };
        let m = ldy.shape().elem_count() / n.max(1);
        if lx.shape().elem_count() != m * k {
            bail!(
                "{}: dy and x disagree on the leading dimensions",
                self.name()
            );
        }
        let (dy, x) = (
            f32_slice(sdy, ldy, self.name())?,
            f32_slice(sx, lx, self.name())?,
        );
        let mut dw = vec![0f32; n * k];
        weight_grad_into(dy, x, n, &mut dw, false);
        Ok((CpuStorage::F32(dw), Shape::from((n, k))))
    }
}

multiversion! {
    /// Adds every `acc.len()`-wide row of `rows` into `acc`.
    pub(super) fn add_rows(rows: &[f32], acc: &mut [f32]) {
        for row in rows.chunks_exact(acc.len()) {
            for (a, v) in acc.iter_mut().zip(row) {
                *a += v;
            }
        }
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
        let mut sums = vec![0f32; d];
        column_sums_into(x, &mut sums);
        Ok((CpuStorage::F32(sums), Shape::from(d)))
    }
}

/// `x W^T + b` over the last dimension of `x`, one op forward and backward.
///
/// # Shapes
/// - `x`: `[..., K]` f32; `weight`: `[N, K]`; `bias`: `[N]`
/// - output: `[..., N]`
pub fn linear(x: &Tensor, weight: &Tensor, bias: &Tensor) -> Result<Tensor> {
    x.contiguous()?
        .apply_op3(&weight.contiguous()?, &bias.contiguous()?, LinearOp)
}
