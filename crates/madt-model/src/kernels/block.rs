//! A whole pre-LN transformer block as one op, forward and backward.
//!
//! Through candle's graph a block is ten nodes (two layer norms, four linear layers,
//! attention, GELU, two residual additions), and candle's backprop allocates, zero-fills and
//! adds into a gradient buffer for every input of every node: about twenty activation-sized
//! passes per block that do no arithmetic. As one op the block keeps its activations for its
//! own backward and writes each gradient once. The parameters enter as one flat tensor (a
//! concatenation of the block's variables), so that candle still routes each gradient to its
//! variable.
//!
//! A block may compute only some of the tokens of each sequence (every token still gives its
//! key and value): after its attention, the projection, the MLP and their backward run on
//! those rows alone.

use std::sync::{Arc, Mutex};

use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor, bail};
use rayon::prelude::*;

use super::attention::{self, Dims};
use super::matmul::View;
use super::packed::PackedWeight;
use super::{
    MIN_TASK_ELEMS, f32_slice, gelu, layer_norm, linear, matmul, rows_per_task, scratch, split_by,
    split_by_mut,
};

/// The variables of one block, as `transformer::Block` holds them.
#[derive(Debug, Clone, Copy)]
pub struct BlockWeights<'a> {
    /// First layer norm's scale and shift, `[d]` each.
    pub ln1: (&'a Tensor, &'a Tensor),
    /// QKV projection `[3d, d]`, `[3d]`.
    pub qkv: (&'a Tensor, &'a Tensor),
    /// Output projection `[d, d]`, `[d]`.
    pub proj: (&'a Tensor, &'a Tensor),
    /// Second layer norm, `[d]` each.
    pub ln2: (&'a Tensor, &'a Tensor),
    /// MLP input `[h, d]`, `[h]`.
    pub fc1: (&'a Tensor, &'a Tensor),
    /// MLP output `[d, h]`, `[d]`.
    pub fc2: (&'a Tensor, &'a Tensor),
}

/// Where each variable sits in the flat parameter vector, for width `d` and MLP width `h`.
#[derive(Debug, Clone, Copy)]
struct Packing {
    d: usize,
    h: usize,
}

impl Packing {
    /// Shapes in packing order: ln1 w, b; qkv w, b; proj w, b; ln2 w, b; fc1 w, b; fc2 w, b.
    fn shapes(self) -> [Vec<usize>; 12] {
        let (d, h) = (self.d, self.h);
        [
            vec![d],
            vec![d],
            vec![3 * d, d],
            vec![3 * d],
            vec![d, d],
            vec![d],
            vec![d],
            vec![d],
            vec![h, d],
            vec![h],
            vec![d, h],
            vec![d],
        ]
    }

    fn lengths(self) -> [usize; 12] {
        self.shapes().map(|s| s.iter().product())
    }

    fn total(self) -> usize {
        self.lengths().iter().sum()
    }

    /// The twelve slices of `flat`.
    fn split(self, flat: &[f32]) -> [&[f32]; 12] {
        split_by(flat, self.lengths())
    }

    /// The twelve slices of `flat`, mutably.
    fn split_mut(self, flat: &mut [f32]) -> [&mut [f32]; 12] {
        split_by_mut(flat, self.lengths())
    }
}

/// What the forward keeps for the backward, all `[rows, width]` row-major: `h1` and `qkv`
/// over every token, the rest over the query tokens.
struct Saved {
    /// `ln1(x)`.
    h1: Vec<f32>,
    qkv: Vec<f32>,
    /// The attention output, before the projection.
    att: Vec<f32>,
    /// `x + proj(att)`, the residual stream after attention.
    x2: Vec<f32>,
    /// `ln2(x2)`.
    h2: Vec<f32>,
    /// `fc1(h2)`, before GELU; for a backward, GELU's slope there instead (what the
    /// backward multiplies by).
    z: Vec<f32>,
    /// `gelu(z)`.
    g: Vec<f32>,
    /// The attention probabilities, when they take no more memory than the rest (else the
    /// backward recomputes them).
    probs: Option<Vec<f32>>,
}

/// A block's twelve variables (or their gradients) by name, in packing order.
struct Parts<T> {
    ln1_w: T,
    ln1_b: T,
    qkv_w: T,
    qkv_b: T,
    proj_w: T,
    proj_b: T,
    ln2_w: T,
    ln2_b: T,
    fc1_w: T,
    fc1_b: T,
    fc2_w: T,
    fc2_b: T,
}

impl<T> From<[T; 12]> for Parts<T> {
    fn from(a: [T; 12]) -> Self {
        let [
            ln1_w,
            ln1_b,
            qkv_w,
            qkv_b,
            proj_w,
            proj_b,
            ln2_w,
            ln2_b,
            fc1_w,
            fc1_b,
            fc2_w,
            fc2_b,
        ] = a;
        Parts {
            ln1_w,
            ln1_b,
            qkv_w,
            qkv_b,
            proj_w,
            proj_b,
            ln2_w,
            ln2_b,
            fc1_w,
            fc1_b,
            fc2_w,
            fc2_b,
        }
    }
}

impl Drop for Saved {
    fn drop(&mut self) {
        let probs = self.probs.take();
        for buf in [
            &mut self.h1,
            &mut self.qkv,
            &mut self.att,
            &mut self.x2,
            &mut self.h2,
            &mut self.z,
            &mut self.g,
        ] {
            scratch::give(std::mem::take(buf));
        }
        if let Some(probs) = probs {
            scratch::give(probs);
        }
    }
}

impl Saved {
    /// Buffers for windows of `dims` with MLP width `h`; with `keep_probs`, the attention
    /// probabilities too when they take no more memory than the rest (else the backward
    /// recomputes them). Every value read is written first (see `scratch`): `qkv`'s query
    /// columns of the tokens that are no query stay unwritten (see [`forward_into`]).
    fn take(dims: Dims, h: usize, keep_probs: bool) -> Self {
        let (m, mq, d) = (dims.b * dims.t, dims.b * dims.q, dims.d);
        Saved {
            h1: scratch::take(m * d),
            qkv: scratch::take(m * 3 * d),
            att: scratch::take(mq * d),
            x2: scratch::take(mq * d),
            h2: scratch::take(mq * d),
            z: scratch::take(mq * h),
            g: scratch::take(mq * h),
            // Per token `heads x padded tokens` probabilities against `7d + 2h` other floats.
            probs: (keep_probs && dims.h * dims.tp <= 7 * d + 2 * h)
                .then(|| scratch::take(attention::saved_len(dims))),
        }
    }
}

/// The block on whole windows: `y [B, Q, d]` (the query tokens) from `x [B, T, d]`, the
/// activations into `s`, with GELU's slope in `s.z` if `for_backward`; `packed` the four
/// weights of `flat` (see [`pack_weights`]) and, when not every token is a query, `split`
/// the qkv weight's query and key-value rows apart (see [`pack_split`]): the queries are
/// computed for the query tokens alone, and `s.qkv`'s query columns of the other tokens are
/// left unwritten (nothing reads them).
#[allow(clippy::too_many_arguments)]
fn forward_into(
    x: &[f32],
    flat: &[f32],
    packed: &[PackedWeight; 4],
    split: Option<&[PackedWeight; 2]>,
    layout: Packing,
    dims: Dims,
    eps: f32,
    s: &mut Saved,
    y: &mut [f32],
    for_backward: bool,
) {
    // The weights come packed; the norms' and biases' from `flat`.
    let Parts {
        ln1_w,
        ln1_b,
        qkv_b,
        proj_b,
        ln2_w,
        ln2_b,
        fc1_b,
        fc2_b,
        ..
    } = layout.split(flat).into();
    let [qkv, proj, fc1, fc2] = packed;
    layer_norm::forward_into(x, ln1_w, ln1_b, eps, &mut s.h1);
    match split {
        Some([q_w, kv_w]) if dims.q < dims.t => {
            let (m, mq, d) = (dims.b * dims.t, dims.b * dims.q, dims.d);
            kv_w.forward_strided(&s.h1, d, m, &qkv_b[d..], &mut s.qkv[d..], 3 * d);
            let mut rows = scratch::take(mq * d);
            gather_query_rows(dims, &s.h1, d, &mut rows);
            let mut queries = scratch::take(mq * d);
            q_w.forward_into(&rows, &qkv_b[..d], &mut queries);
            scatter_query_rows(dims, &queries, &mut s.qkv, 3 * d, false);
            scratch::give(rows);
            scratch::give(queries);
        }
        _ => qkv.forward_into(&s.h1, qkv_b, &mut s.qkv),
    }
    attention::forward_into(&s.qkv, dims, &mut s.att, s.probs.as_deref_mut());
    if dims.q == dims.t {
        residual_linear_into(x, &s.att, proj, proj_b, &mut s.x2);
    } else {
        let mut rows = scratch::take(dims.b * dims.q * dims.d);
        gather_query_rows(dims, x, dims.d, &mut rows);
        residual_linear_into(&rows, &s.att, proj, proj_b, &mut s.x2);
        scratch::give(rows);
    }
    layer_norm::forward_into(&s.x2, ln2_w, ln2_b, eps, &mut s.h2);
    fc1.forward_into(&s.h2, fc1_b, &mut s.z);
    if for_backward {
        gelu::forward_keeping_slope(&mut s.z, &mut s.g);
    } else {
        gelu::forward_into(&s.z, &mut s.g);
    }
    residual_linear_into(&s.x2, &s.g, fc2, fc2_b, y);
}

/// The four weights of a block's `flat` parameters (qkv, proj, fc1, fc2) packed for the
/// forward's products `x W^T`, once per op for all its groups.
fn pack_weights(flat: &[f32], layout: Packing) -> [PackedWeight; 4] {
    let (d, h) = (layout.d, layout.h);
    let w: Parts<&[f32]> = layout.split(flat).into();
    [(w.qkv_w, 3 * d), (w.proj_w, d), (w.fc1_w, h), (w.fc2_w, d)]
        .map(|(w, n)| PackedWeight::new(w, n))
}

/// The same four weights as the right operands of the backward's input gradients `dy W`.
fn pack_for_input_grads(flat: &[f32], layout: Packing) -> [PackedWeight; 4] {
    let (d, h) = (layout.d, layout.h);
    let w: Parts<&[f32]> = layout.split(flat).into();
    [(w.qkv_w, d), (w.proj_w, d), (w.fc1_w, d), (w.fc2_w, h)]
        .map(|(w, n)| PackedWeight::right(w, n))
}

/// The qkv weight's query rows and its key and value rows, packed apart for the forward's
/// products `x W^T` (`for_input_grads`: as the right operands of the input gradients): a
/// block whose queries are some of the tokens computes the queries of those alone.
fn pack_split(flat: &[f32], layout: Packing, for_input_grads: bool) -> [PackedWeight; 2] {
    let d = layout.d;
    let w: Parts<&[f32]> = layout.split(flat).into();
    let (q, kv) = w.qkv_w.split_at(d * d);
    if for_input_grads {
        [PackedWeight::right(q, d), PackedWeight::right(kv, d)]
    } else {
        [PackedWeight::new(q, d), PackedWeight::new(kv, 2 * d)]
    }
}

/// The block's sizes, epsilon and the activations its forward keeps; the backward op holds a
/// clone (the same `saved`).
#[derive(Clone)]
struct BlockOp {
    /// The sizes, every token a query.
    sizes: Dims<'static>,
    /// The query tokens' positions, when not every token is one.
    queries: Option<Arc<[usize]>>,
    layout: Packing,
    eps: f32,
    /// One per group of sequences (see [`BlockOp::group_rows`]).
    saved: Arc<Mutex<Option<Vec<Saved>>>>,
}

/// Tokens per group of sequences the block runs as one task.
///
/// A block of a small model is a dozen passes over activations of a few thousand tokens;
/// split op by op across the pool, each pass costs a fork and a join, and a thread waits at
/// each. Whole sequences in groups of about this many tokens run through the block one group
/// per task instead, on its own thread, their activations in its cache. The groups depend on
/// the sizes alone, never on the thread count, and the parameters' gradients are added up in
/// group order, so that the result does not depend on the threads.
const GROUP_TOKENS: usize = 256;

impl BlockOp {
    /// The sizes with the query tokens.
    fn dims(&self) -> Dims<'_> {
        match &self.queries {
            Some(at) => self.sizes.with_queries(at),
            None => self.sizes,
        }
    }

    /// Sequences per group (all of them in one group: its passes then run on the pool).
    fn group_rows(&self) -> usize {
        let Dims { b, t, .. } = self.sizes;
        (GROUP_TOKENS / t).max(1).min(b)
    }

    /// Checks that an input of `x_len` values (`[B, T, d]`), a gradient of `dy_len` (`[B, Q,
    /// d]`) and `flat_len` parameters fit this block.
    fn check_sizes(&self, op: &str, x_len: usize, dy_len: usize, flat_len: usize) -> Result<()> {
        let Dims { b, t, q, d, .. } = self.dims();
        if x_len != b * t * d || dy_len != b * q * d || flat_len != self.layout.total() {
            bail!("{op}: inputs do not match the block's sizes");
        }
        Ok(())
    }
}

/// The query tokens' rows `[B, Q, d]` of `x [B, T, ld]` (its first `d` columns) into `rows`.
fn gather_query_rows(dims: Dims, x: &[f32], ld: usize, rows: &mut [f32]) {
    let (t, d) = (dims.t, dims.d);
    for (rows, x) in rows
        .chunks_exact_mut(dims.q * d)
        .zip(x.chunks_exact(t * ld))
    {
        for (r, row) in rows.chunks_exact_mut(d).enumerate() {
            row.copy_from_slice(&x[dims.position(r) * ld..][..d]);
        }
    }
}

/// The query tokens' rows `rows [B, Q, d]` into (with `add`, onto) the first `d` columns of
/// their rows of `dst [B, T, ld]`.
fn scatter_query_rows(dims: Dims, rows: &[f32], dst: &mut [f32], ld: usize, add: bool) {
    let (t, d) = (dims.t, dims.d);
    for (rows, dst) in rows
        .chunks_exact(dims.q * d)
        .zip(dst.chunks_exact_mut(t * ld))
    {
        for (r, row) in rows.chunks_exact(d).enumerate() {
            let out = &mut dst[dims.position(r) * ld..][..d];
            if add {
                out.iter_mut().zip(row).for_each(|(o, v)| *o += v);
            } else {
                out.copy_from_slice(row);
            }
        }
    }
}

/// `dst += src`, on the rayon pool.
fn add_into(dst: &mut [f32], src: &[f32]) {
    dst.par_chunks_mut(MIN_TASK_ELEMS)
        .zip(src.par_chunks(MIN_TASK_ELEMS))
        .for_each(|(d, s)| d.iter_mut().zip(s).for_each(|(d, s)| *d += s));
}

/// `dst = x + bias` row by row, then `dst += a W^T`: a linear layer added onto a residual
/// (the product accumulates onto it, so the addition costs no pass of its own).
fn residual_linear_into(x: &[f32], a: &[f32], w: &PackedWeight, bias: &[f32], dst: &mut [f32]) {
    let n = bias.len();
    let chunk = n * rows_per_task(n);
    dst.par_chunks_mut(chunk)
        .zip(x.par_chunks(chunk))
        .for_each(|(d, x)| {
            for (d, x) in d.chunks_exact_mut(n).zip(x.chunks_exact(n)) {
                for ((d, x), b) in d.iter_mut().zip(x).zip(bias) {
                    *d = x + b;
                }
            }
        });
    w.accumulate_into(a, dst);
}

impl CustomOp2 for BlockOp {
    fn name(&self) -> &'static str {
        "madt-transformer-block"
    }

    fn cpu_fwd(
        &self,
        sx: &CpuStorage,
        lx: &Layout,
        sp: &CpuStorage,
        lp: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(sx, lx, self.name())?;
        let flat = f32_slice(sp, lp, self.name())?;
        let all = self.dims();
        let Dims { b, t, q, d, .. } = all;
        self.check_sizes(self.name(), x.len(), b * q * d, flat.len())?;
        let mut y = vec![0f32; b * q * d];
        let rows = self.group_rows();
        let packed = pack_weights(flat, self.layout);
        let split = (q < t).then(|| pack_split(flat, self.layout, false));
        let saved: Vec<Saved> = if rows >= b {
            let mut s = Saved::take(all, self.layout.h, true);
            forward_into(
                x,
                flat,
                &packed,
                split.as_ref(),
                self.layout,
                all,
                self.eps,
                &mut s,
                &mut y,
                true,
            );
            vec![s]
        } else {
            y.par_chunks_mut(rows * q * d)
                .zip(x.par_chunks(rows * t * d))
                .map(|(y, x)| {
                    let dims = all.with_batch(x.len() / (t * d));
                    let mut s = Saved::take(dims, self.layout.h, true);
                    matmul::serial(|| {
                        forward_into(
                            x,
                            flat,
                            &packed,
                            split.as_ref(),
                            self.layout,
                            dims,
                            self.eps,
                            &mut s,
                            y,
                            true,
                        )
                    });
                    s
                })
                .collect()
        };
        *self.saved.lock().expect("no panic while holding it") = Some(saved);
        Ok((CpuStorage::F32(y), Shape::from((b, q, d))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        params: &Tensor,
        _y: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let packed = x.apply_op3_no_bwd(params, &dy.contiguous()?, &BlockBackward(self.clone()))?;
        let n = x.elem_count();
        let dx = packed.narrow(0, 0, n)?.reshape(x.shape())?;
        let dp = packed.narrow(0, n, params.elem_count())?;
        Ok((Some(dx), Some(dp)))
    }
}

/// `(x, params, dy) -> [dx (flat) | dparams]`.
struct BlockBackward(BlockOp);

impl CustomOp3 for BlockBackward {
    fn name(&self) -> &'static str {
        "madt-transformer-block-bwd"
    }

    fn cpu_fwd(
        &self,
        sx: &CpuStorage,
        lx: &Layout,
        sp: &CpuStorage,
        lp: &Layout,
        sdy: &CpuStorage,
        ldy: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(sx, lx, self.name())?;
        let flat = f32_slice(sp, lp, self.name())?;
        let dy = f32_slice(sdy, ldy, self.name())?;
        let block = &self.0;
        block.check_sizes(self.name(), x.len(), dy.len(), flat.len())?;
        let guard = block.saved.lock().expect("no panic while holding it");
        let Some(saved) = guard.as_ref() else {
            bail!("{}: the forward's activations are missing", self.name())
        };
        let all = block.dims();
        let Dims { b, t, q, d, .. } = all;
        let mut out = vec![0f32; b * t * d + flat.len()];
        let (dx, dp) = out.split_at_mut(b * t * d);
        let (rows, groups) = (block.group_rows(), saved.len());
        let right = pack_for_input_grads(flat, block.layout);
        let split = (q < t).then(|| pack_split(flat, block.layout, true));
        let split = split.as_ref();
        if groups == 1 {
            backward_group(x, flat, &right, split, dy, &saved[0], block, all, dx, dp);
        } else {
            // Each group's parameter gradient apart, added up in group order: the same bits
            // whichever thread ran which group.
            let partials: Vec<Vec<f32>> = dx
                .par_chunks_mut(rows * t * d)
                .zip(x.par_chunks(rows * t * d).zip(dy.par_chunks(rows * q * d)))
                .zip(saved.par_iter())
                .map(|((dx, (x, dy)), s)| {
                    let dims = all.with_batch(x.len() / (t * d));
                    let mut dp = vec![0f32; flat.len()];
                    matmul::serial(|| {
                        backward_group(x, flat, &right, split, dy, s, block, dims, dx, &mut dp)
                    });
                    dp
                })
                .collect();
            for p in &partials {
                dp.iter_mut().zip(p).for_each(|(a, b)| *a += b);
            }
        }
        Ok((CpuStorage::F32(out), Shape::from(b * t * d + flat.len())))
    }
}

/// The backward of one group of `dims.b` sequences: `dx` (overwritten) and the parameters'
/// gradient `dp` (overwritten) from the group's input `x`, output gradient `dy` and the
/// activations its forward kept; `right` the weights packed for the input gradients (see
/// [`pack_for_input_grads`]) and, when not every token is a query, `split` the qkv weight's
/// query and key-value rows apart (see [`pack_split`]): the query's gradients then enter the
/// products for the query tokens alone (the others' are zero).
#[allow(clippy::too_many_arguments)]
fn backward_group(
    x: &[f32],
    flat: &[f32],
    right: &[PackedWeight; 4],
    split: Option<&[PackedWeight; 2]>,
    dy: &[f32],
    s: &Saved,
    block: &BlockOp,
    dims: Dims,
    dx: &mut [f32],
    dp: &mut [f32],
) {
    let Dims { b, t, q, d, .. } = dims;
    // Every token's rows (`m`) and the query tokens' (`mq`).
    let (h, m, mq) = (block.layout.h, b * t, b * q);
    let w: Parts<&[f32]> = block.layout.split(flat).into();
    let (ln1_w, ln2_w) = (w.ln1_w, w.ln2_w);
    let [qkv_w, proj_w, fc1_w, fc2_w] = right;
    let dw: Parts<&mut [f32]> = block.layout.split_mut(dp).into();

    // y = x2 + fc2(gelu(fc1(ln2(x2)))).
    linear::weight_grad_into(dy, &s.g, d, dw.fc2_w, false);
    linear::column_sums_into(dy, dw.fc2_b);
    let mut dg = scratch::take(mq * h);
    fc2_w.product_into(dy, &mut dg);
    gelu::backward_by_slope(&s.z, &mut dg);
    let dz = dg;
    linear::weight_grad_into(&dz, &s.h2, h, dw.fc1_w, false);
    linear::column_sums_into(&dz, dw.fc1_b);
    let mut dh2 = scratch::take(mq * d);
    fc1_w.product_into(&dz, &mut dh2);
    scratch::give(dz);
    let mut dx2 = scratch::take(mq * d);
    layer_norm::backward_into(&s.x2, ln2_w, &dh2, block.eps, &mut dx2, dw.ln2_w, dw.ln2_b);
    scratch::give(dh2);
    add_into(&mut dx2, dy);

    // x2 = x + proj(attention(qkv(ln1(x)))).
    linear::weight_grad_into(&dx2, &s.att, d, dw.proj_w, false);
    linear::column_sums_into(&dx2, dw.proj_b);
    let mut datt = scratch::take(mq * d);
    proj_w.product_into(&dx2, &mut datt);
    let mut dqkv = scratch::take(m * 3 * d);
    attention::backward_into(&s.qkv, &datt, s.probs.as_deref(), dims, &mut dqkv);
    scratch::give(datt);
    linear::column_sums_into(&dqkv, dw.qkv_b);
    let mut dh = scratch::take(m * d);
    match split {
        Some([q_w, kv_w]) if q < t => {
            // The keys' and values' gradients over every token.
            let (dw_q, dw_kv) = dw.qkv_w.split_at_mut(d * d);
            let dkv = View::strided(&dqkv, d, m, 2 * d, 3 * d);
            matmul::gemm_strided(dw_kv, d, dkv.t(), View::new(&s.h1, m, d), false, true);
            kv_w.product_strided(&dqkv[d..], 3 * d, m, &mut dh);
            // The queries' over the query tokens.
            let (mut dq, mut h1q) = (scratch::take(mq * d), scratch::take(mq * d));
            gather_query_rows(dims, &dqkv, 3 * d, &mut dq);
            gather_query_rows(dims, &s.h1, d, &mut h1q);
            linear::weight_grad_into(&dq, &h1q, d, dw_q, false);
            let mut dhq = h1q;
            q_w.product_into(&dq, &mut dhq);
            scatter_query_rows(dims, &dhq, &mut dh, d, true);
            scratch::give(dq);
            scratch::give(dhq);
        }
        _ => {
            linear::weight_grad_into(&dqkv, &s.h1, 3 * d, dw.qkv_w, false);
            qkv_w.product_into(&dqkv, &mut dh);
        }
    }
    scratch::give(dqkv);
    layer_norm::backward_into(x, ln1_w, &dh, block.eps, dx, dw.ln1_w, dw.ln1_b);
    if q == t {
        add_into(dx, &dx2);
    } else {
        // The residual reaches the query tokens only.
        scatter_query_rows(dims, &dx2, dx, d, true);
    }
    scratch::give(dh);
    scratch::give(dx2);
}

/// One pre-LN transformer block `x2 = x + proj(attn(qkv(ln1(x))))`,
/// `y = x2 + fc2(gelu(fc1(ln2(x2))))` as a single op with a backward for `x` and every
/// variable in `w`. Matches the same block composed of the separate kernels.
///
/// # Shapes
/// - `x`: `[batch, tokens, d]` f32
/// - `w`: `ln1`, `ln2` `[d]`; `qkv` `[3d, d]`, `[3d]`; `proj` `[d, d]`, `[d]`;
///   `fc1` `[h, d]`, `[h]`; `fc2` `[d, h]`, `[d]`
/// - output: `[batch, tokens, d]`
pub fn transformer_block(x: &Tensor, w: &BlockWeights, n_heads: usize, eps: f32) -> Result<Tensor> {
    transformer_block_of(x, w, n_heads, eps, None)
}

/// [`transformer_block`]'s output for the tokens at `queries` of each sequence only
/// (increasing positions; those rows of its output), every token still attended to: the
/// attention's queries, the projection and the MLP, forward and backward, run on those rows
/// alone.
///
/// # Shapes
/// - `x`: `[batch, tokens, d]` f32; `w` as for [`transformer_block`]
/// - output: `[batch, queries.len(), d]`
pub fn transformer_block_at(
    x: &Tensor,
    w: &BlockWeights,
    n_heads: usize,
    eps: f32,
    queries: &[usize],
) -> Result<Tensor> {
    transformer_block_of(x, w, n_heads, eps, Some(queries))
}

/// [`transformer_block_at`] with `queries`, [`transformer_block`] without.
pub(crate) fn transformer_block_of(
    x: &Tensor,
    w: &BlockWeights,
    n_heads: usize,
    eps: f32,
    queries: Option<&[usize]>,
) -> Result<Tensor> {
    Ok(block_at(x, w, n_heads, eps, queries, false)?.0)
}

/// [`transformer_block_at`] (with `queries`, else [`transformer_block`]) and its attention
/// probabilities `[batch, heads, queries, tokens]` (no gradient), the ones its forward
/// computed (recomputed only where the op did not keep them).
pub fn transformer_block_with_probs(
    x: &Tensor,
    w: &BlockWeights,
    n_heads: usize,
    eps: f32,
    queries: Option<&[usize]>,
) -> Result<(Tensor, Tensor)> {
    let (y, probs) = block_at(x, w, n_heads, eps, queries, true)?;
    match probs {
        Some(p) => Ok((y, p)),
        None => {
            let h1 = super::layer_norm(&x.detach(), w.ln1.0, w.ln1.1, eps)?;
            let qkv = super::linear(&h1, w.qkv.0, w.qkv.1)?;
            Ok((y, attention::attention_probs_of(&qkv, n_heads, queries)?))
        }
    }
}

/// The block's output at `queries` (every token with `None`) and, with `want_probs`, the
/// probabilities its forward kept.
fn block_at(
    x: &Tensor,
    w: &BlockWeights,
    n_heads: usize,
    eps: f32,
    queries: Option<&[usize]>,
    want_probs: bool,
) -> Result<(Tensor, Option<Tensor>)> {
    let (b, t, d) = x.dims3()?;
    if n_heads == 0 || d == 0 || d % n_heads != 0 || t == 0 {
        bail!("transformer_block: {n_heads} heads for width {d} over {t} tokens");
    }
    if let Some(at) = queries {
        attention::check_queries(at, t, "transformer_block")?;
    }
    let h = w.fc1.0.dim(0)?;
    if h == 0 {
        bail!("transformer_block: an MLP of width 0");
    }
    let layout = Packing { d, h };
    let vars = [
        w.ln1.0, w.ln1.1, w.qkv.0, w.qkv.1, w.proj.0, w.proj.1, w.ln2.0, w.ln2.1, w.fc1.0, w.fc1.1,
        w.fc2.0, w.fc2.1,
    ];
    for (v, shape) in vars.iter().zip(layout.shapes()) {
        if v.dims() != shape.as_slice() {
            bail!(
                "transformer_block: a variable of shape {:?} where {shape:?} was expected",
                v.dims()
            );
        }
    }
    let flat = Tensor::cat(
        &vars
            .iter()
            .map(|v| v.flatten_all())
            .collect::<Result<Vec<_>>>()?,
        0,
    )?;
    let sizes = Dims::new(b, t, d, n_heads);
    let q = queries.map_or(t, <[usize]>::len);
    let saved = Arc::new(Mutex::new(None));
    let y = x.contiguous()?.apply_op2(
        &flat,
        BlockOp {
            sizes,
            queries: queries.map(Arc::from),
            layout,
            eps,
            saved: saved.clone(),
        },
    )?;
    if !want_probs {
        return Ok((y, None));
    }
    // The kept probabilities, `[rows, H, Q, Tp]` per group, without the padding columns.
    let guard = saved.lock().expect("no panic while holding it");
    let groups: &Vec<Saved> = guard.as_ref().expect("the forward ran");
    let mut probs = Vec::with_capacity(b * n_heads * q * t);
    for group in groups {
        let Some(p) = &group.probs else {
            return Ok((y, None));
        };
        for row in p.chunks_exact(sizes.tp) {
            probs.extend_from_slice(&row[..t]);
        }
    }
    let probs = Tensor::from_vec(probs, (b, n_heads, q, t), x.device())?;
    Ok((y, Some(probs)))
}

/// The keys and values one block has seen in one sequence, `[tokens, d]` each (heads as
/// contiguous `d / heads`-column blocks, the layout of the fused attention).
#[derive(Debug, Clone, Default)]
pub(crate) struct LayerCache {
    pub(crate) k: Vec<f32>,
    pub(crate) v: Vec<f32>,
}

/// A block's variables as one flat buffer in the fused op's packing, for decoding on plain
/// buffers: whole windows at once, or one new token per sequence over its cached keys and
/// values. Both run the arithmetic of the fused op's forward.
#[derive(Debug, Clone)]
pub(crate) struct FlatBlock {
    flat: Vec<f32>,
    /// The four weights, packed for products of a few rows: qkv, proj, fc1, fc2.
    packed: [PackedWeight; 4],
    /// The key and value rows of the qkv weight, packed: a cache rebuild's last block.
    kv: PackedWeight,
    layout: Packing,
    heads: usize,
    eps: f32,
}

impl FlatBlock {
    /// A copy of the block's variables (see [`transformer_block`] for their shapes).
    pub(crate) fn of(w: &BlockWeights, heads: usize, eps: f32) -> Result<Self> {
        let (h, d) = w.fc1.0.dims2()?;
        if heads == 0 || d % heads != 0 {
            bail!("a block of width {d} cannot have {heads} heads");
        }
        if h == 0 || d == 0 {
            bail!("a block of width {d} with an MLP of width {h}");
        }
        let layout = Packing { d, h };
        let vars = [
            w.ln1.0, w.ln1.1, w.qkv.0, w.qkv.1, w.proj.0, w.proj.1, w.ln2.0, w.ln2.1, w.fc1.0,
            w.fc1.1, w.fc2.0, w.fc2.1,
        ];
        let mut flat = Vec::with_capacity(layout.total());
        for (v, shape) in vars.iter().zip(layout.shapes()) {
            if v.dims() != shape.as_slice() {
                bail!(
                    "a block variable of shape {:?} where {shape:?} was expected",
                    v.dims()
                );
            }
            flat.extend(v.flatten_all()?.to_vec1::<f32>()?);
        }
        let packed = pack_weights(&flat, layout);
        let qkv_w: &[f32] = Parts::from(layout.split(&flat)).qkv_w;
        let kv = PackedWeight::new(&qkv_w[d * d..], 2 * d);
        Ok(Self {
            flat,
            packed,
            kv,
            layout,
            heads,
            eps,
        })
    }

    /// `y` from whole windows `x` (`[B, T, d]`); window `w`'s keys and values replace the
    /// cache `caches[w]`.
    pub(crate) fn forward_windows(
        &self,
        x: &[f32],
        t: usize,
        caches: &mut [&mut LayerCache],
        y: &mut [f32],
    ) {
        let d = self.layout.d;
        let dims = Dims::new(caches.len(), t, d, self.heads);
        let mut s = Saved::take(dims, self.layout.h, false);
        let packed = &self.packed;
        forward_into(
            x,
            &self.flat,
            packed,
            None,
            self.layout,
            dims,
            self.eps,
            &mut s,
            y,
            false,
        );
        for (window, c) in s.qkv.chunks_exact(t * 3 * d).zip(caches) {
            c.k.clear();
            c.v.clear();
            for row in window.chunks_exact(3 * d) {
                c.k.extend_from_slice(&row[d..2 * d]);
                c.v.extend_from_slice(&row[2 * d..]);
            }
        }
    }

    /// The keys and values of whole windows `x` (`[B, T, d]`) into the caches `caches[w]`,
    /// without the block's outputs: the last block's share of rebuilding the caches, whose
    /// outputs nothing reads.
    pub(crate) fn cache_windows(&self, x: &[f32], t: usize, caches: &mut [&mut LayerCache]) {
        let d = self.layout.d;
        let w: Parts<&[f32]> = self.layout.split(&self.flat).into();
        let rows = x.len() / d;
        let mut h1 = scratch::take(rows * d);
        let mut kv = scratch::take(rows * 2 * d);
        layer_norm::forward_into(x, w.ln1_w, w.ln1_b, self.eps, &mut h1);
        // The key and value rows of the packed `[q | k | v]` projection, rounded as the full
        // product rounds them.
        self.kv.forward_into(&h1, &w.qkv_b[d..], &mut kv);
        for (window, c) in kv.chunks_exact(t * 2 * d).zip(caches) {
            c.k.clear();
            c.v.clear();
            for row in window.chunks_exact(2 * d) {
                c.k.extend_from_slice(&row[..d]);
                c.v.extend_from_slice(&row[d..]);
            }
        }
        scratch::give(h1);
        scratch::give(kv);
    }

    /// `y` from one new token per sequence `x` (`[R, d]`, row `r` of sequence `seqs[r]`,
    /// distinct), which attends to its sequence's cache and is appended to it; with `probs`,
    /// the token's attention over its sequence averaged over heads into `probs[seqs[r]]`.
    pub(crate) fn forward_tokens(
        &self,
        x: &[f32],
        caches: &mut [LayerCache],
        seqs: &[usize],
        probs: Option<&mut [Vec<f32>]>,
        y: &mut [f32],
    ) {
        // One token per sequence is a few rows: handing its products to the pool costs more
        // than the second core gives back.
        matmul::serial(|| self.forward_tokens_here(x, caches, seqs, probs, y));
    }

    fn forward_tokens_here(
        &self,
        x: &[f32],
        caches: &mut [LayerCache],
        seqs: &[usize],
        mut probs: Option<&mut [Vec<f32>]>,
        y: &mut [f32],
    ) {
        let (d, h, r) = (self.layout.d, self.layout.h, seqs.len());
        let w: Parts<&[f32]> = self.layout.split(&self.flat).into();
        let mut h1 = scratch::take(r * d);
        let mut qkv = scratch::take(r * 3 * d);
        layer_norm::forward_into(x, w.ln1_w, w.ln1_b, self.eps, &mut h1);
        let [qkv_w, proj_w, fc1_w, fc2_w] = &self.packed;
        qkv_w.forward_into(&h1, w.qkv_b, &mut qkv);
        let mut att = h1;
        let mut p = Vec::new();
        for ((row, out), &seq) in qkv
            .chunks_exact(3 * d)
            .zip(att.chunks_exact_mut(d))
            .zip(seqs)
        {
            let c = &mut caches[seq];
            c.k.extend_from_slice(&row[d..2 * d]);
            c.v.extend_from_slice(&row[2 * d..]);
            let tokens = c.k.len() / d;
            p.resize(tokens, 0.0);
            let mean = probs.as_deref_mut().map(|all| {
                all[seq].resize(tokens, 0.0);
                all[seq].as_mut_slice()
            });
            attention::attend_cached(&row[..d], &c.k, &c.v, self.heads, &mut p, out, mean);
        }
        scratch::give(qkv);
        let mut x2 = scratch::take(r * d);
        residual_linear_into(x, &att, proj_w, w.proj_b, &mut x2);
        let mut h2 = att;
        layer_norm::forward_into(&x2, w.ln2_w, w.ln2_b, self.eps, &mut h2);
        let mut z = scratch::take(r * h);
        fc1_w.forward_into(&h2, w.fc1_b, &mut z);
        let mut g = scratch::take(r * h);
        gelu::forward_into(&z, &mut g);
        residual_linear_into(&x2, &g, fc2_w, w.fc2_b, y);
        for buf in [h2, x2, z, g] {
            scratch::give(buf);
        }
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{DType, Device, Tensor};

    /// The decoder's copy of a block refuses what the op refuses: an MLP of width 0.
    #[test]
    fn a_flat_block_without_an_mlp_is_an_error() {
        let dev = Device::Cpu;
        let t = |dims: &[usize]| Tensor::zeros(dims, DType::F32, &dev).unwrap();
        let (d, vec_d, qkv, qkv_b, proj) = (4, t(&[4]), t(&[12, 4]), t(&[12]), t(&[4, 4]));
        let (fc1, fc1_b, fc2) = (t(&[0, d]), t(&[0]), t(&[d, 0]));
        let w = super::BlockWeights {
            ln1: (&vec_d, &vec_d),
            qkv: (&qkv, &qkv_b),
            proj: (&proj, &vec_d),
            ln2: (&vec_d, &vec_d),
            fc1: (&fc1, &fc1_b),
            fc2: (&fc2, &vec_d),
        };
        let err = super::FlatBlock::of(&w, 2, 1e-5).expect_err("an MLP of width 0");
        assert!(err.to_string().contains("MLP of width 0"), "{err}");
    }
}
