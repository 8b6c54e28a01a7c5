//! Causal multi-head self-attention on a packed `[q | k | v]` projection, forward and
//! backward, with no transposes or copies outside the kernel.
//!
//! The queries may be some of the tokens of each sequence only (every token still serves as
//! a key and a value): the last block of a model whose loss reads a few of its tokens
//! computes just those rows.

use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor, bail};
use rayon::prelude::*;

use super::matmul::{View, gemm_strided};
use super::packed;
use super::simd::{exp, multiversion};
use super::{dot, f32_slice, max, sum};

#[derive(Clone, Copy)]
pub(crate) struct Dims<'q> {
    pub(super) b: usize,
    pub(super) t: usize,
    pub(super) d: usize,
    pub(super) h: usize,
    dh: usize,
    /// Query rows: `queries.len()`, or `t` when every token is a query.
    pub(super) q: usize,
    /// `t` rounded up to whole vectors: the row length of the per-head scratch, so that every
    /// loop over key positions runs in whole vectors (a scalar tail per query row would cost
    /// as much as the vector body for short rows).
    pub(super) tp: usize,
    /// The query tokens' positions, increasing (`None`: every token).
    queries: Option<&'q [usize]>,
}

/// Floats per vector register the padding rounds to (AVX2).
const PAD: usize = 8;

/// Checks that `queries` are positions among `t` tokens as the ops take them: at least one,
/// increasing, each below `t`.
pub(crate) fn check_queries(queries: &[usize], t: usize, op: &str) -> Result<()> {
    let increasing = queries.windows(2).all(|w| w[0] < w[1]);
    if queries.is_empty() || !increasing || queries.last().is_some_and(|&i| i >= t) {
        bail!("{op}: the queries {queries:?} are not increasing positions among {t} tokens");
    }
    Ok(())
}

/// The sizes of `qkv` with `l`'s layout, the tokens at `queries` as queries (all with
/// `None`).
fn dims<'q>(
    l: &Layout,
    n_heads: usize,
    queries: Option<&'q [usize]>,
    op: &str,
) -> Result<Dims<'q>> {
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
    let dm = Dims::new(b, t, d, n_heads);
    match queries {
        Some(at) => {
            check_queries(at, t, op)?;
            Ok(dm.with_queries(at))
        }
        None => Ok(dm),
    }
}

impl Dims<'static> {
    /// `b` rows of `t` tokens of width `d` in `h` heads (`h` divides `d`, checked by callers),
    /// every token a query.
    pub(crate) fn new(b: usize, t: usize, d: usize, h: usize) -> Self {
        Self {
            b,
            t,
            d,
            h,
            dh: d / h,
            q: t,
            tp: t.next_multiple_of(PAD),
            queries: None,
        }
    }
}

impl<'q> Dims<'q> {
    /// The same sizes with the tokens at `queries` as the queries (checked by callers with
    /// [`check_queries`]).
    pub(crate) fn with_queries<'a>(self, queries: &'a [usize]) -> Dims<'a> {
        Dims {
            q: queries.len(),
            queries: Some(queries),
            ..self
        }
    }

    /// The same sizes for `b` sequences.
    pub(crate) fn with_batch(self, b: usize) -> Self {
        Self { b, ..self }
    }

    /// The position of query row `r`.
    #[inline(always)]
    pub(super) fn position(self, r: usize) -> usize {
        self.queries.map_or(r, |at| at[r])
    }
}

/// Per-(batch, head) scratch: the causal probabilities `P` and the backward's score
/// gradients `dS`, `[Q, Tp]` each (`Q` query rows), the head's keys packed as the scores'
/// right operand (`[ceil(T / 16), dh, 16]` panels), and per batch row the query tokens'
/// queries and their gradients, `[Q, d]` each.
///
/// The scores `S = Q K^T` are a loop over the causal keys of each query (see
/// [`probabilities`]); the other products are GEMMs on strided views of `qkv`, `dy` and these
/// buffers: `dP = dY V^T` over every key (a GEMM does the full square faster than a loop does
/// the causal half), `P V`, `dS K`, `dS^T Q` and `P^T dY` over the first `T` columns, `Q` and
/// `dQ` gathered into rows of their own (the query tokens need not be adjacent). The
/// row-wise softmax and score gradients of the query at position `i` run over its first
/// `round_up(i + 1, 8)` columns, in whole vectors; columns past `i` end up exactly 0, so the
/// GEMMs that read them add nothing from above the diagonal.
struct Head {
    p: Vec<f32>,
    ds: Vec<f32>,
    /// The head's keys packed as the right operand of the scores' product.
    kt: Vec<f32>,
    /// The query tokens' queries, every head's.
    qs: Vec<f32>,
    /// Their gradients.
    dq: Vec<f32>,
}

impl Head {
    fn new(dm: Dims) -> Self {
        Self {
            p: vec![0.0; dm.q * dm.tp],
            ds: vec![0.0; dm.q * dm.tp],
            kt: Vec::new(),
            qs: vec![0.0; dm.q * dm.d],
            dq: vec![0.0; dm.q * dm.d],
        }
    }

    /// The query tokens' queries of one batch row of `qkv [T, 3d]` into `qs`.
    fn gather_queries(&mut self, qkv: &[f32], dm: Dims) {
        let d = dm.d;
        for (r, row) in self.qs.chunks_exact_mut(d).enumerate() {
            row.copy_from_slice(&qkv[dm.position(r) * 3 * d..][..d]);
        }
    }
}

/// Query rows per call of the scores' product: the microkernel's tile.
const SCORE_ROWS: usize = 6;

/// Columns query row `i` computes with: its `i + 1` causal ones and padding.
#[inline(always)]
fn span(i: usize) -> usize {
    (i + 1).next_multiple_of(PAD)
}

/// Head `h`'s keys and values (`[T, dh]`) in one batch row of `qkv [T, 3d]`.
fn key_value_views<'a>(qkv: &'a [f32], h: usize, dm: Dims) -> [View<'a>; 2] {
    let (t, d, dh) = (dm.t, dm.d, dm.dh);
    [d, 2 * d].map(|at| View::strided(qkv, at + h * dh, t, dh, 3 * d))
}

/// `p [Q, Tp]` = the causal softmax probabilities of head `h` of one batch row, from the
/// query tokens' queries `qs [Q, d]`. The scores `S = Q K^T` come from the packed products'
/// microkernel on the head's keys packed into `kt`, each tile of queries against the keys its
/// last query sees only (a GEMM of the full square does twice the products, and on a head
/// this small packs as much as it multiplies).
#[inline(always)]
fn probabilities(p: &mut [f32], kt: &mut Vec<f32>, qs: &[f32], qkv: &[f32], h: usize, dm: Dims) {
    let (t, tp, d, dh) = (dm.t, dm.tp, dm.d, dm.dh);
    packed::pack_rows_as_columns(&qkv[d + h * dh..], 3 * d, t, dh, kt);
    for start in (0..dm.q).step_by(SCORE_ROWS) {
        let rows = (dm.q - start).min(SCORE_ROWS);
        // Every key up to the tile's last query (the panels end at `t`: the scores past it
        // are left as they are, and masked below).
        let cols = span(dm.position(start + rows - 1)).min(t);
        let x = &qs[start * d + h * dh..];
        packed::product_rows(x, d, rows, dh, kt, cols, &mut p[start * tp..], tp);
    }
    let scale = 1.0 / (dh as f32).sqrt();
    for (r, row) in p.chunks_exact_mut(tp).enumerate() {
        let i = dm.position(r);
        let (s, rest) = row.split_at_mut(span(i));
        s[i + 1..].fill(f32::NEG_INFINITY);
        let m = max(s);
        s.iter_mut().for_each(|x| *x = exp(scale * (*x - m)));
        let inv = 1.0 / sum(s);
        s.iter_mut().for_each(|x| *x *= inv);
        rest.fill(0.0);
    }
}

multiversion! {
    /// One batch row of the forward: `y [Q, d]` from `qkv [T, 3d]`; the probabilities of
    /// every head go to `saved [H, Q, Tp]` when given (for the backward), else to scratch.
    fn attend(head: &mut Head, y: &mut [f32], qkv: &[f32], saved: Option<&mut [f32]>, dm: Dims) {
        let (t, q, tp, d, dh) = (dm.t, dm.q, dm.tp, dm.d, dm.dh);
        let mut saved = saved;
        head.gather_queries(qkv, dm);
        for h in 0..dm.h {
            let p = match saved.as_deref_mut() {
                Some(all) => &mut all[h * q * tp..(h + 1) * q * tp],
                None => &mut head.p[..],
            };
            probabilities(p, &mut head.kt, &head.qs, qkv, h, dm);
            let [_, v] = key_value_views(qkv, h, dm);
            let p = View::strided(p, 0, q, t, tp);
            gemm_strided(&mut y[h * dh..], d, p, v, false, false);
        }
    }
}

multiversion! {
    /// One batch row of the backward: `dqkv [T, 3d]` from `qkv [T, 3d]` and `dy [Q, d]`,
    /// with the forward's probabilities `saved [H, Q, Tp]` or, without them, recomputed.
    fn attend_backward(
        head: &mut Head,
        dqkv: &mut [f32],
        qkv: &[f32],
        dy: &[f32],
        saved: Option<&[f32]>,
        dm: Dims,
    ) {
        let (t, q, tp, d, dh) = (dm.t, dm.q, dm.tp, dm.d, dm.dh);
        let scale = 1.0 / (dh as f32).sqrt();
        head.gather_queries(qkv, dm);
        for h in 0..dm.h {
            let p: &[f32] = match saved {
                Some(all) => &all[h * q * tp..(h + 1) * q * tp],
                None => {
                    probabilities(&mut head.p, &mut head.kt, &head.qs, qkv, h, dm);
                    &head.p
                }
            };
            let [k, v] = key_value_views(qkv, h, dm);
            let qh = View::strided(&head.qs, h * dh, q, dh, d);
            let dy_h = View::strided(dy, h * dh, q, dh, d);
            // dP = dY V^T; dS_ij = P_ij (dP_ij - sum_j P_ij dP_ij) / sqrt(dh).
            gemm_strided(&mut head.ds, tp, dy_h, v.t(), false, false);
            let rows = head.ds.chunks_exact_mut(tp).zip(p.chunks_exact(tp));
            for (r, (ds, p)) in rows.enumerate() {
                let i = dm.position(r);
                let (ds, rest) = ds.split_at_mut(span(i));
                let p = &p[..span(i)];
                let weighted = dot(p, ds);
                for (s, &pj) in ds.iter_mut().zip(p) {
                    *s = pj * (*s - weighted) * scale;
                }
                rest.fill(0.0);
            }
            // dQ = dS K into this head's columns of the query rows; dK = dS^T Q and
            // dV = P^T dY straight into its columns of `dqkv`.
            let ds = View::strided(&head.ds, 0, q, t, tp);
            let p = View::strided(p, 0, q, t, tp);
            gemm_strided(&mut head.dq[h * dh..], d, ds, k, false, false);
            gemm_strided(&mut dqkv[d + h * dh..], 3 * d, ds.t(), qh, false, false);
            gemm_strided(&mut dqkv[2 * d + h * dh..], 3 * d, p.t(), dy_h, false, false);
        }
        // Tokens that are no query get no query gradient.
        if q < t {
            for row in dqkv.chunks_exact_mut(3 * d) {
                row[..d].fill(0.0);
            }
        }
        for (r, dq) in head.dq.chunks_exact(d).enumerate() {
            dqkv[dm.position(r) * 3 * d..][..d].copy_from_slice(dq);
        }
    }
}

multiversion! {
    /// One batch row of every head's probabilities, `out [H, Q, T]`.
    fn probs_of_row(head: &mut Head, out: &mut [f32], qkv: &[f32], dm: Dims) {
        let (t, q, tp) = (dm.t, dm.q, dm.tp);
        head.gather_queries(qkv, dm);
        for h in 0..dm.h {
            probabilities(&mut head.p, &mut head.kt, &head.qs, qkv, h, dm);
            for (row, p) in out[h * q * t..(h + 1) * q * t]
                .chunks_exact_mut(t)
                .zip(head.p.chunks_exact(tp))
            {
                row.copy_from_slice(&p[..t]);
            }
        }
    }
}

multiversion! {
    /// The newest token's attention over a cache: `y [d]` from its query `q [d]` and the
    /// cached keys and values `k`, `v` (`[tokens, d]` each, the token's own last), the values
    /// of a row of [`forward_into`] (its scores and weighted values summed in other orders);
    /// with `mean_probs` (`[tokens]`) its probabilities averaged over heads. `p` is scratch of
    /// `tokens` floats.
    pub(crate) fn attend_cached(
        q: &[f32],
        k: &[f32],
        v: &[f32],
        heads: usize,
        p: &mut [f32],
        y: &mut [f32],
        mean_probs: Option<&mut [f32]>,
    ) {
        let d = q.len();
        let dh = d / heads;
        let scale = 1.0 / (dh as f32).sqrt();
        let mut mean_probs = mean_probs;
        if let Some(m) = mean_probs.as_deref_mut() {
            m.fill(0.0);
        }
        y.fill(0.0);
        for h in 0..heads {
            let cols = h * dh..(h + 1) * dh;
            let qh = &q[cols.clone()];
            cached_scores(qh, k, d, h * dh, p);
            let m = max(p);
            p.iter_mut().for_each(|x| *x = exp(scale * (*x - m)));
            let inv = 1.0 / sum(p);
            weighted_values(p, inv, v, d, h * dh, &mut y[cols.clone()]);
            if let Some(m) = mean_probs.as_deref_mut() {
                let share = inv / heads as f32;
                m.iter_mut().zip(p.iter()).for_each(|(m, pj)| *m += pj * share);
            }
        }
    }
}

/// `y = sum_j (p_j inv) v_j[col..col + y.len()]` over the cached values `v` (`[tokens, d]`),
/// `y` zero on entry.
#[inline(always)]
fn weighted_values(p: &[f32], inv: f32, v: &[f32], d: usize, col: usize, y: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if y.len().is_multiple_of(8) && y.len() <= 32 && super::simd_tier() != super::SimdTier::Baseline
    {
        // SAFETY: the tier has AVX2 and FMA; the head is one to four whole vectors.
        return unsafe {
            match y.len() / 8 {
                1 => weighted_values_avx2::<1>(p, inv, v, d, col, y),
                2 => weighted_values_avx2::<2>(p, inv, v, d, col, y),
                3 => weighted_values_avx2::<3>(p, inv, v, d, col, y),
                _ => weighted_values_avx2::<4>(p, inv, v, d, col, y),
            }
        };
    }
    for (pj, vj) in p.iter().zip(v.chunks_exact(d)) {
        let w = pj * inv;
        for (o, x) in y.iter_mut().zip(&vj[col..]) {
            *o += w * x;
        }
    }
}

/// [`weighted_values`] for a head of `NV` vectors, in registers: the even keys' and the odd
/// keys' sums apart, so that two chains of fused multiply-adds run side by side (a sum kept
/// in `y` is a chain through memory, one store and reload a key).
///
/// # Safety
/// AVX2 and FMA; `y.len() = 8 NV`, `col + 8 NV <= d`, `v` at least `p.len()` rows of `d`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn weighted_values_avx2<const NV: usize>(
    p: &[f32],
    inv: f32,
    v: &[f32],
    d: usize,
    col: usize,
    y: &mut [f32],
) {
    use std::arch::x86_64::*;
    assert!(
        y.len() == 8 * NV && col + 8 * NV <= d && v.len() >= p.len() * d,
        "weighted_values: values too short"
    );
    let (mut even, mut odd) = ([_mm256_setzero_ps(); NV], [_mm256_setzero_ps(); NV]);
    let add_row = |acc: &mut [__m256; NV], j: usize, pj: f32| {
        let w = _mm256_set1_ps(pj * inv);
        for (c, a) in acc.iter_mut().enumerate() {
            // SAFETY: row `j` of `v`, columns `col + 8c..col + 8c + 8` (asserted above).
            let x = unsafe { _mm256_loadu_ps(v.as_ptr().add(j * d + col + 8 * c)) };
            *a = _mm256_fmadd_ps(w, x, *a);
        }
    };
    let pairs = p.chunks_exact(2);
    let last = pairs.remainder().first().copied();
    for (i, pair) in pairs.enumerate() {
        add_row(&mut even, 2 * i, pair[0]);
        add_row(&mut odd, 2 * i + 1, pair[1]);
    }
    if let Some(pj) = last {
        add_row(&mut even, p.len() - 1, pj);
    }
    for (c, (e, o)) in even.iter().zip(&odd).enumerate() {
        // SAFETY: `8c + 8 <= y.len()`.
        unsafe { _mm256_storeu_ps(y.as_mut_ptr().add(8 * c), _mm256_add_ps(*e, *o)) };
    }
}

/// `p[j] = q . k_j[col..col + q.len()]` for every cached key `j` of `k` (`[tokens, d]`).
#[inline(always)]
fn cached_scores(q: &[f32], k: &[f32], d: usize, col: usize, p: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if q.len().is_multiple_of(8) && super::simd_tier() != super::SimdTier::Baseline {
        // SAFETY: the tier has AVX2 and FMA.
        return unsafe { cached_scores_avx2(q, k, d, col, p) };
    }
    for (pj, kj) in p.iter_mut().zip(k.chunks_exact(d)) {
        *pj = dot(q, &kj[col..col + q.len()]);
    }
}

/// [`cached_scores`] eight keys at a time: each key's products accumulate in a vector of its
/// own, and one transposing reduction (`hadd`) sums the eight vectors into eight scores,
/// rather than a horizontal sum per key.
///
/// # Safety
/// AVX2 and FMA; `q.len()` a multiple of 8.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn cached_scores_avx2(q: &[f32], k: &[f32], d: usize, col: usize, p: &mut [f32]) {
    use std::arch::x86_64::*;
    let dh = q.len();
    let tokens = p.len();
    assert!(
        col + dh <= d && k.len() >= tokens * d,
        "cached_scores: keys too short"
    );
    let dot8 = |j: usize| -> __m256 {
        let kj = &k[j * d + col..][..dh];
        let mut acc = _mm256_setzero_ps();
        for c in (0..dh).step_by(8) {
            // SAFETY: `c + 8 <= dh`, within both slices.
            let (qv, kv) = unsafe {
                (
                    _mm256_loadu_ps(q.as_ptr().add(c)),
                    _mm256_loadu_ps(kj.as_ptr().add(c)),
                )
            };
            acc = _mm256_fmadd_ps(qv, kv, acc);
        }
        acc
    };
    let blocks = tokens / 8;
    for b in 0..blocks {
        let a: [__m256; 8] = std::array::from_fn(|i| dot8(b * 8 + i));
        // Pairwise sums within each 128-bit half, then the halves of pairs of keys.
        let t0 = _mm256_hadd_ps(a[0], a[1]);
        let t1 = _mm256_hadd_ps(a[2], a[3]);
        let t2 = _mm256_hadd_ps(a[4], a[5]);
        let t3 = _mm256_hadd_ps(a[6], a[7]);
        let u0 = _mm256_hadd_ps(t0, t1);
        let u1 = _mm256_hadd_ps(t2, t3);
        // u0 holds keys 0-3 (low half) and their upper-half partial sums; likewise u1, 4-7.
        let lo = _mm256_permute2f128_ps(u0, u1, 0x20);
        let hi = _mm256_permute2f128_ps(u0, u1, 0x31);
        // SAFETY: `b * 8 + 8 <= tokens`.
        unsafe { _mm256_storeu_ps(p.as_mut_ptr().add(b * 8), _mm256_add_ps(lo, hi)) };
    }
    for (j, pj) in p.iter_mut().enumerate().skip(blocks * 8) {
        let mut lanes = [0f32; 8];
        // SAFETY: eight floats.
        unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), dot8(j)) };
        *pj = super::lanes_sum(lanes);
    }
}

/// Floats of the probabilities [`forward_into`] can keep for [`backward_into`].
pub(super) fn saved_len(dm: Dims) -> usize {
    dm.b * dm.h * dm.q * dm.tp
}

/// Causal attention of every batch row of `qkv [B, T, 3d]` into `y [B, Q, d]` (the query
/// tokens' rows), one rayon task per row; with `saved` (`saved_len` floats) it keeps the
/// probabilities.
pub(super) fn forward_into(qkv: &[f32], dm: Dims, y: &mut [f32], saved: Option<&mut [f32]>) {
    let (t, q, d) = (dm.t, dm.q, dm.d);
    let rows = y.par_chunks_mut(q * d).zip(qkv.par_chunks(t * 3 * d));
    match saved {
        Some(saved) => rows
            .zip(saved.par_chunks_mut(dm.h * q * dm.tp))
            .for_each_init(
                || Head::new(dm),
                |head, ((y, qkv), saved)| attend(head, y, qkv, Some(saved), dm),
            ),
        None => rows.for_each_init(
            || Head::new(dm),
            |head, (y, qkv)| attend(head, y, qkv, None, dm),
        ),
    }
}

/// The backward of [`forward_into`]: `dqkv [B, T, 3d]` (overwritten) from `dy [B, Q, d]`,
/// with the probabilities the forward kept or, without them, recomputed.
pub(super) fn backward_into(
    qkv: &[f32],
    dy: &[f32],
    saved: Option<&[f32]>,
    dm: Dims,
    dqkv: &mut [f32],
) {
    let (t, q, d) = (dm.t, dm.q, dm.d);
    let rows = dqkv
        .par_chunks_mut(t * 3 * d)
        .zip(qkv.par_chunks(t * 3 * d).zip(dy.par_chunks(q * d)));
    match saved {
        Some(saved) => rows.zip(saved.par_chunks(dm.h * q * dm.tp)).for_each_init(
            || Head::new(dm),
            |head, ((dqkv, (qkv, dy)), saved)| {
                attend_backward(head, dqkv, qkv, dy, Some(saved), dm)
            },
        ),
        None => rows.for_each_init(
            || Head::new(dm),
            |head, (dqkv, (qkv, dy))| attend_backward(head, dqkv, qkv, dy, None, dm),
        ),
    }
}

#[derive(Clone)]
struct CausalAttention {
    n_heads: usize,
    queries: Option<Arc<[usize]>>,
}

impl CustomOp1 for CausalAttention {
    fn name(&self) -> &'static str {
        "madt-causal-attention"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let qkv = f32_slice(s, l, self.name())?;
        let dm = dims(l, self.n_heads, self.queries.as_deref(), self.name())?;
        let (q, d) = (dm.q, dm.d);
        let mut y = vec![0f32; dm.b * q * d];
        forward_into(qkv, dm, &mut y, None);
        Ok((CpuStorage::F32(y), Shape::from((dm.b, q, d))))
    }

    fn bwd(&self, qkv: &Tensor, _y: &Tensor, dy: &Tensor) -> Result<Option<Tensor>> {
        let grad =
            qkv.apply_op2_no_bwd(&dy.contiguous()?, &CausalAttentionBackward(self.clone()))?;
        Ok(Some(grad))
    }
}

/// `(qkv, dy) -> dqkv`, recomputing the probabilities instead of storing them.
struct CausalAttentionBackward(CausalAttention);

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
        let dm = dims(l1, self.0.n_heads, self.0.queries.as_deref(), self.name())?;
        if dy.len() != dm.b * dm.q * dm.d {
            bail!("{}: dy does not match the queries", self.name());
        }
        let mut dqkv = vec![0f32; qkv.len()];
        backward_into(qkv, dy, None, dm, &mut dqkv);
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
    qkv.contiguous()?.apply_op1(CausalAttention {
        n_heads,
        queries: None,
    })
}

/// [`causal_attention`] for the queries of the tokens at `queries` only (increasing
/// positions), over every token's key and value: those rows of its output, at a fraction of
/// the work.
///
/// # Shapes
/// - `qkv`: `[batch, tokens, 3 * d_model]` f32
/// - output: `[batch, queries.len(), d_model]`
pub fn causal_attention_at(qkv: &Tensor, n_heads: usize, queries: &[usize]) -> Result<Tensor> {
    qkv.contiguous()?.apply_op1(CausalAttention {
        n_heads,
        queries: Some(queries.into()),
    })
}

struct AttentionProbs {
    n_heads: usize,
    queries: Option<Arc<[usize]>>,
}

impl CustomOp1 for AttentionProbs {
    fn name(&self) -> &'static str {
        "madt-attention-probs"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let qkv = f32_slice(s, l, self.name())?;
        let dm = dims(l, self.n_heads, self.queries.as_deref(), self.name())?;
        let (t, q, h) = (dm.t, dm.q, dm.h);
        let mut probs = vec![0f32; dm.b * h * q * t];
        probs
            .par_chunks_mut(h * q * t)
            .zip(qkv.par_chunks(t * 3 * dm.d))
            .for_each_init(
                || Head::new(dm),
                |head, (out, qkv)| probs_of_row(head, out, qkv, dm),
            );
        Ok((CpuStorage::F32(probs), Shape::from((dm.b, h, q, t))))
    }
}

/// The causal attention probabilities of every head (no gradient: the APM reads them).
///
/// # Shapes
/// - `qkv`: `[batch, tokens, 3 * d_model]` f32
/// - output: `[batch, heads, tokens (query), tokens (key)]`, rows summing to 1, zero above
///   the diagonal
pub fn attention_probs(qkv: &Tensor, n_heads: usize) -> Result<Tensor> {
    attention_probs_of(qkv, n_heads, None)
}

/// [`attention_probs`] of the queries of the tokens at `queries` only (increasing positions).
///
/// # Shapes
/// - `qkv`: `[batch, tokens, 3 * d_model]` f32
/// - output: `[batch, heads, queries.len(), tokens (key)]`
pub fn attention_probs_at(qkv: &Tensor, n_heads: usize, queries: &[usize]) -> Result<Tensor> {
    attention_probs_of(qkv, n_heads, Some(queries))
}

/// [`attention_probs_at`] with `queries`, [`attention_probs`] without.
pub(crate) fn attention_probs_of(
    qkv: &Tensor,
    n_heads: usize,
    queries: Option<&[usize]>,
) -> Result<Tensor> {
    qkv.contiguous()?.apply_op1_no_bwd(&AttentionProbs {
        n_heads,
        queries: queries.map(Arc::from),
    })
}

#[cfg(test)]
mod tests {
    /// The newest token's attention over a cache against f64, for heads that take each path
    /// of the weighted values (one to four vectors on AVX2, and widths that are not whole
    /// vectors or wider, row by row), with the bound of the fused attention's checks: each
    /// output within `(2 dh + 5 T + 4) u` of its magnitude, the values' and, through the
    /// probabilities, the scores'.
    #[test]
    fn cached_attention_matches_f64() {
        let value = |i: usize, s: usize| ((i * s % 97) as f32 - 48.0) / 31.0;
        for (heads, dh, tokens) in [
            (2, 16, 62),
            (1, 8, 1),
            (3, 24, 17),
            (1, 32, 70),
            (2, 12, 9),
            (1, 40, 33),
        ] {
            let d = heads * dh;
            let q: Vec<f32> = (0..d).map(|i| value(i, 7)).collect();
            let k: Vec<f32> = (0..tokens * d).map(|i| value(i, 5)).collect();
            let v: Vec<f32> = (0..tokens * d).map(|i| value(i, 3)).collect();
            let (mut p, mut y, mut mean) =
                (vec![0f32; tokens], vec![f32::NAN; d], vec![0f32; tokens]);
            super::attend_cached(&q, &k, &v, heads, &mut p, &mut y, Some(&mut mean));
            let scale = 1.0 / (dh as f64).sqrt();
            let mut mean_ref = vec![0f64; tokens];
            for h in 0..heads {
                let cols = h * dh..(h + 1) * dh;
                let dot = |j: usize, abs: bool| -> f64 {
                    cols.clone()
                        .map(|c| {
                            let t = f64::from(q[c]) * f64::from(k[j * d + c]);
                            if abs { t.abs() } else { t }
                        })
                        .sum::<f64>()
                        * scale
                };
                let s: Vec<f64> = (0..tokens).map(|j| dot(j, false)).collect();
                let m = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let e: Vec<f64> = s.iter().map(|x| (x - m).exp()).collect();
                let total: f64 = e.iter().sum();
                let probs: Vec<f64> = e.iter().map(|x| x / total).collect();
                for (mr, pj) in mean_ref.iter_mut().zip(&probs) {
                    *mr += pj / heads as f64;
                }
                let u = f64::from(f32::EPSILON) / 2.0;
                let n = (2 * dh + 5 * tokens + 4) as f64;
                for c in cols.clone() {
                    let vc = |j: usize| f64::from(v[j * d + c]);
                    let exact: f64 = (0..tokens).map(|j| probs[j] * vc(j)).sum();
                    let vmax = (0..tokens).map(|j| vc(j).abs()).fold(0.0, f64::max);
                    let magnitude: f64 = (0..tokens)
                        .map(|j| probs[j] * (vc(j).abs() + vmax * dot(j, true)))
                        .sum();
                    let err = (f64::from(y[c]) - exact).abs();
                    assert!(
                        err <= n * u * magnitude,
                        "{heads} x {dh}, {tokens} tokens: column {c} off by {err}"
                    );
                }
            }
            for (got, want) in mean.iter().zip(&mean_ref) {
                assert!((f64::from(*got) - want).abs() <= 1e-6, "mean probabilities");
            }
        }
    }
}
