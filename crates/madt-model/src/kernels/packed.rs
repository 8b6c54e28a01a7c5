//! `y (+)= x W^T` with the weight packed once for many products.
//!
//! The decoder multiplies a few rows at a time (one token per episode) by weights that stay
//! fixed for a whole rollout. gemm packs both operands on every call, which on a few rows
//! costs more than the product: here `W^T` is laid out once in 16-column panels that the
//! microkernel streams, and the rows of `x` are read in place (each element broadcast).
//! On the `avx2` and `avx512` tiers the microkernel holds a 6 x 16 tile of `y` in twelve AVX2
//! registers, one fused multiply-add per element of `x` and panel vector; on the baseline tier
//! the product falls back to gemm on the unpacked weight.

use rayon::prelude::*;

use super::matmul::{View, gemm_strided, is_serial};
use super::simd::{SimdTier, simd_tier};

/// Columns of a panel: two AVX2 vectors.
const PANEL: usize = 16;
/// Rows of `y` a tile holds (twelve accumulators, two panel vectors and a broadcast: fifteen
/// of the sixteen AVX2 registers).
const TILE_ROWS: usize = 6;

/// The right operand `B [k, n]` of products `x B` in panels of [`PANEL`] columns,
/// `[ceil(n / 16), k, 16]` (the last panel zero-padded), beside `B` itself (row-major) for
/// the baseline tier.
#[derive(Debug, Clone)]
pub(crate) struct PackedWeight {
    n: usize,
    k: usize,
    panels: Vec<f32>,
    b: Vec<f32>,
}

/// What a tile of `y` starts from.
#[derive(Clone, Copy)]
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
enum Start<'a> {
    /// The bias row `[n]` (from the tile's first column on).
    Bias(&'a [f32]),
    /// `y`'s own values (the product is added to them).
    Output,
    /// Zero.
    Zero,
}

impl PackedWeight {
    /// `W^T` of a linear layer's weight `w [n, k]` (row-major): the products are `x W^T`.
    ///
    /// # Panics
    /// If `w.len()` is not a multiple of `n` (a shape the callers checked).
    pub(crate) fn new(w: &[f32], n: usize) -> Self {
        assert!(
            n > 0 && w.len().is_multiple_of(n),
            "PackedWeight: {} values for {n} rows",
            w.len()
        );
        let k = w.len() / n;
        let mut b = vec![0f32; k * n];
        for (col, row) in w.chunks_exact(k).enumerate() {
            for (kk, &v) in row.iter().enumerate() {
                b[kk * n + col] = v;
            }
        }
        Self::of_right(b, n)
    }

    /// `w [k, n]` itself (row-major) as the right operand: the products are `x W`, a linear
    /// layer's input gradient `dy W`.
    pub(crate) fn right(w: &[f32], n: usize) -> Self {
        assert!(
            n > 0 && w.len().is_multiple_of(n),
            "PackedWeight: {} values for {n} columns",
            w.len()
        );
        Self::of_right(w.to_vec(), n)
    }

    fn of_right(b: Vec<f32>, n: usize) -> Self {
        let k = b.len() / n;
        let mut panels = vec![0f32; n.div_ceil(PANEL) * k * PANEL];
        for (kk, row) in b.chunks_exact(n).enumerate() {
            for (col, &v) in row.iter().enumerate() {
                let (p, j) = (col / PANEL, col % PANEL);
                panels[(p * k + kk) * PANEL + j] = v;
            }
        }
        Self { n, k, panels, b }
    }

    /// Checks the shapes of a product over `x [m, k]` into `y [m, n]`; returns `m`.
    fn rows(&self, x: &[f32], y: &[f32]) -> usize {
        let m = y.len() / self.n;
        assert!(
            y.len() == m * self.n && x.len() == m * self.k,
            "PackedWeight: x of {} and y of {} values for [{m}, {}] x [{}, {}]^T",
            x.len(),
            y.len(),
            self.k,
            self.n,
            self.k
        );
        m
    }

    /// Checks that `m` rows of `x` (`ldx` apart) and of `y` (`ldy` apart) fit their slices.
    fn check_strided(&self, x: &[f32], ldx: usize, m: usize, y: &[f32], ldy: usize) {
        // Checked arithmetic: a wrapped length would let the tiles read outside.
        let need = |ld: usize, width: usize| {
            m.checked_sub(1)
                .map_or(Some(0), |last| last.checked_mul(ld)?.checked_add(width))
        };
        assert!(
            self.k <= ldx
                && self.n <= ldy
                && need(ldx, self.k).is_some_and(|n| x.len() >= n)
                && need(ldy, self.n).is_some_and(|n| y.len() >= n),
            "PackedWeight: {m} rows {ldx} and {ldy} apart do not fit x of {} and y of {} \
             values for [{}, {}]",
            x.len(),
            y.len(),
            self.k,
            self.n
        );
    }

    /// The product on gemm, from `y`'s values if `accumulate`.
    fn fallback(
        &self,
        x: &[f32],
        ldx: usize,
        m: usize,
        y: &mut [f32],
        ldy: usize,
        accumulate: bool,
    ) {
        let a = View::strided(x, 0, m, self.k, ldx);
        let b = View::new(&self.b, self.k, self.n);
        gemm_strided(y, ldy, a, b, accumulate, true);
    }

    /// `y = x B + bias` for `x [m, k]`, `bias [n]`, `y [m, n]` (overwritten).
    pub(crate) fn forward_into(&self, x: &[f32], b: &[f32], y: &mut [f32]) {
        assert_eq!(
            b.len(),
            self.n,
            "PackedWeight: the bias has {} values",
            b.len()
        );
        self.run(x, y, Start::Bias(b));
    }

    /// `y += x B` for `x [m, k]`, `y [m, n]`.
    pub(crate) fn accumulate_into(&self, x: &[f32], y: &mut [f32]) {
        self.run(x, y, Start::Output);
    }

    /// `y = x B` for `x [m, k]`, `y [m, n]` (overwritten).
    pub(crate) fn product_into(&self, x: &[f32], y: &mut [f32]) {
        self.run(x, y, Start::Zero);
    }

    /// [`forward_into`](Self::forward_into) on `m` rows of `x` `ldx` apart into rows of `y`
    /// `ldy` apart (columns `0..n` of each; the rest of a row is left as it is): a product
    /// into some columns of a wider buffer.
    pub(crate) fn forward_strided(
        &self,
        x: &[f32],
        ldx: usize,
        m: usize,
        b: &[f32],
        y: &mut [f32],
        ldy: usize,
    ) {
        assert_eq!(
            b.len(),
            self.n,
            "PackedWeight: the bias has {} values",
            b.len()
        );
        self.check_strided(x, ldx, m, y, ldy);
        self.run_strided(x, ldx, m, y, ldy, Start::Bias(b));
    }

    /// [`product_into`](Self::product_into) on `m` rows of `x` `ldx` apart (the columns
    /// `0..k` of each) into a contiguous `y [m, n]`: a product from some columns of a wider
    /// buffer.
    pub(crate) fn product_strided(&self, x: &[f32], ldx: usize, m: usize, y: &mut [f32]) {
        let n = self.n;
        self.check_strided(x, ldx, m, y, n);
        self.run_strided(x, ldx, m, y, n, Start::Zero);
    }

    /// The product from `start` on the tier's kernel: the tile, or gemm on the baseline tier.
    fn run(&self, x: &[f32], y: &mut [f32], start: Start<'_>) {
        let m = self.rows(x, y);
        self.run_strided(x, self.k, m, y, self.n, start);
    }

    /// [`run`](Self::run) on rows `ldx` and `ldy` apart (checked by the callers).
    fn run_strided(
        &self,
        x: &[f32],
        ldx: usize,
        m: usize,
        y: &mut [f32],
        ldy: usize,
        start: Start<'_>,
    ) {
        #[cfg(target_arch = "x86_64")]
        if simd_tier() != SimdTier::Baseline {
            // SAFETY: the tier guarantees AVX2 and FMA; the callers checked the shapes.
            return unsafe { self.product(x, ldx, m, y, ldy, start) };
        }
        let accumulate = match start {
            Start::Bias(b) => {
                for row in y.chunks_mut(ldy).take(m) {
                    row[..self.n].copy_from_slice(b);
                }
                true
            }
            Start::Output => true,
            Start::Zero => false,
        };
        self.fallback(x, ldx, m, y, ldy, accumulate);
    }

    /// The product over `m` rows, split by rows across the pool when it is large and this
    /// thread is not already one task of many (every row's arithmetic is the same however the
    /// rows are split: the bits do not depend on the threads).
    ///
    /// # Safety
    /// AVX2 and FMA must be available; `x` holds `m` rows `ldx` apart of `k` values, `y` `m`
    /// rows `ldy` apart of `n`, a bias `n`.
    #[cfg(target_arch = "x86_64")]
    unsafe fn product(
        &self,
        x: &[f32],
        ldx: usize,
        m: usize,
        y: &mut [f32],
        ldy: usize,
        start: Start<'_>,
    ) {
        let threads = rayon::current_num_threads();
        if threads == 1 || is_serial() || m * self.n * self.k < 1 << 16 {
            // SAFETY: the caller's.
            return unsafe { self.product_here(x, ldx, m, y, ldy, start) };
        }
        let rows = m.div_ceil(threads).div_ceil(TILE_ROWS) * TILE_ROWS;
        y.par_chunks_mut(rows * ldy)
            .zip(x.par_chunks(rows * ldx))
            .enumerate()
            .for_each(|(i, (y, x))| {
                let m = rows.min(m.saturating_sub(i * rows));
                // SAFETY: the caller's, for these rows: the chunks start at row `i * rows`
                // of both, and the last one holds what its rows need.
                unsafe { self.product_here(x, ldx, m, y, ldy, start) }
            });
    }

    /// [`product`](Self::product) on the calling thread.
    ///
    /// # Safety
    /// As for [`product`](Self::product).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn product_here(
        &self,
        x: &[f32],
        ldx: usize,
        m: usize,
        y: &mut [f32],
        ldy: usize,
        start: Start<'_>,
    ) {
        // SAFETY: the caller's.
        unsafe { tiles(x, ldx, m, self.k, &self.panels, self.n, y, ldy, start) }
    }
}

/// Packs `B = M^T` for the `n` rows of a strided `M` (row `j` is `src[j * ld..][..k]`) into
/// `panels` in [`PackedWeight`]'s layout: an attention head's keys, for its scores `q K^T`.
pub(super) fn pack_rows_as_columns(
    src: &[f32],
    ld: usize,
    n: usize,
    k: usize,
    panels: &mut Vec<f32>,
) {
    panels.clear();
    panels.resize(n.div_ceil(PANEL) * k * PANEL, 0.0);
    for j in 0..n {
        let (p, jj) = (j / PANEL, j % PANEL);
        for (c, &v) in src[j * ld..][..k].iter().enumerate() {
            panels[(p * k + c) * PANEL + jj] = v;
        }
    }
}

/// `y[r][..cols] = x_r B` for `rows` rows of `x` (`ldx` apart, `k` values each) and `B`
/// packed by [`pack_rows_as_columns`] (at least `cols` columns), rows of `y` `ldy` apart, on
/// the calling thread.
///
/// # Panics
/// If an operand is too short for these sizes (the callers size them).
#[allow(clippy::too_many_arguments)]
pub(super) fn product_rows(
    x: &[f32],
    ldx: usize,
    rows: usize,
    k: usize,
    panels: &[f32],
    cols: usize,
    y: &mut [f32],
    ldy: usize,
) {
    if rows == 0 || cols == 0 {
        return;
    }
    // Checked arithmetic: a wrapped length would let the tiles read outside.
    let need = |ld: usize, width: usize| (rows - 1).checked_mul(ld)?.checked_add(width);
    let panel_floats = cols
        .div_ceil(PANEL)
        .checked_mul(k)
        .and_then(|v| v.checked_mul(PANEL));
    assert!(
        k <= ldx
            && cols <= ldy
            && need(ldx, k).is_some_and(|n| x.len() >= n)
            && need(ldy, cols).is_some_and(|n| y.len() >= n)
            && panel_floats.is_some_and(|n| panels.len() >= n),
        "product_rows: operands too short for {rows} x {k} x {cols}"
    );
    match simd_tier() {
        #[cfg(target_arch = "x86_64")]
        SimdTier::Avx2Fma | SimdTier::Avx512 => {
            // SAFETY: the tier has AVX2 and FMA; the assert keeps every access in bounds.
            unsafe { tiles(x, ldx, rows, k, panels, cols, y, ldy, Start::Zero) }
        }
        _ => {
            for r in 0..rows {
                let (x, y) = (&x[r * ldx..][..k], &mut y[r * ldy..][..cols]);
                for (j, out) in y.iter_mut().enumerate() {
                    let (p, jj) = (j / PANEL, j % PANEL);
                    *out = (x.iter().enumerate())
                        .map(|(c, &v)| v * panels[(p * k + c) * PANEL + jj])
                        .sum();
                }
            }
        }
    }
}

/// `y (+)= x B` over `rows` rows of `x` (`ldx` apart, `k` values each) and the first `cols`
/// columns of `B`'s panels, rows of `y` `ldy` apart: panel by panel, tiles of [`TILE_ROWS`]
/// rows.
///
/// # Safety
/// AVX2 and FMA; `x` readable for `(rows - 1) ldx + k` floats, `y` (and a bias) writable for
/// `(rows - 1) ldy + cols`, the panels for `ceil(cols / 16) k 16`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn tiles(
    x: &[f32],
    ldx: usize,
    rows: usize,
    k: usize,
    panels: &[f32],
    cols: usize,
    y: &mut [f32],
    ldy: usize,
    start: Start<'_>,
) {
    for p in 0..cols.div_ceil(PANEL) {
        let panel = unsafe { panels.as_ptr().add(p * k * PANEL) };
        let width = (cols - p * PANEL).min(PANEL);
        let start = match start {
            Start::Bias(b) => Start::Bias(&b[p * PANEL..]),
            other => other,
        };
        let mut i = 0;
        while i < rows {
            let r = (rows - i).min(TILE_ROWS);
            // SAFETY: rows `i..i + r` of `x` and `y`, columns `p * 16..p * 16 + width`.
            unsafe {
                let (xt, yt) = (
                    x.as_ptr().add(i * ldx),
                    y.as_mut_ptr().add(i * ldy + p * PANEL),
                );
                match r {
                    6 => tile::<6>(xt, ldx, k, panel, yt, ldy, width, start),
                    5 => tile::<5>(xt, ldx, k, panel, yt, ldy, width, start),
                    4 => tile::<4>(xt, ldx, k, panel, yt, ldy, width, start),
                    3 => tile::<3>(xt, ldx, k, panel, yt, ldy, width, start),
                    2 => tile::<2>(xt, ldx, k, panel, yt, ldy, width, start),
                    _ => tile::<1>(xt, ldx, k, panel, yt, ldy, width, start),
                }
            }
            i += r;
        }
    }
}

/// One tile: rows `0..R` of `y` (rows `ldy` apart), the first `cols` columns of a panel, from
/// `R` rows of `x` (`ldx` apart, `k` values each) and the panel `[k, 16]`.
///
/// # Safety
/// AVX2 and FMA; `x` readable for `R` rows of `k`, `y` (and a bias) for `R` rows of `cols`,
/// the panel for all `k x 16` floats (a partial panel is zero-padded, and read whole).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn tile<const R: usize>(
    x: *const f32,
    ldx: usize,
    k: usize,
    panel: *const f32,
    y: *mut f32,
    ldy: usize,
    cols: usize,
    start: Start<'_>,
) {
    use std::arch::x86_64::*;
    // The start values, a padded copy of a partial panel's columns.
    let load = |p: *const f32| -> [__m256; 2] {
        if cols == PANEL {
            unsafe { [_mm256_loadu_ps(p), _mm256_loadu_ps(p.add(8))] }
        } else {
            let mut buf = [0f32; PANEL];
            unsafe { std::ptr::copy_nonoverlapping(p, buf.as_mut_ptr(), cols) };
            unsafe {
                [
                    _mm256_loadu_ps(buf.as_ptr()),
                    _mm256_loadu_ps(buf.as_ptr().add(8)),
                ]
            }
        }
    };
    let mut acc = [[_mm256_setzero_ps(); 2]; R];
    match start {
        Start::Bias(b) => {
            let row = load(b.as_ptr());
            acc.iter_mut().for_each(|a| *a = row);
        }
        Start::Output => {
            for (r, a) in acc.iter_mut().enumerate() {
                *a = load(unsafe { y.add(r * ldy) });
            }
        }
        Start::Zero => {}
    }
    for kk in 0..k {
        let (b0, b1) = unsafe {
            let b = panel.add(kk * PANEL);
            (_mm256_loadu_ps(b), _mm256_loadu_ps(b.add(8)))
        };
        for (r, a) in acc.iter_mut().enumerate() {
            let xv = _mm256_set1_ps(unsafe { *x.add(r * ldx + kk) });
            a[0] = _mm256_fmadd_ps(xv, b0, a[0]);
            a[1] = _mm256_fmadd_ps(xv, b1, a[1]);
        }
    }
    for (r, a) in acc.iter().enumerate() {
        let out = unsafe { y.add(r * ldy) };
        if cols == PANEL {
            unsafe {
                _mm256_storeu_ps(out, a[0]);
                _mm256_storeu_ps(out.add(8), a[1]);
            }
        } else {
            let mut buf = [0f32; PANEL];
            unsafe {
                _mm256_storeu_ps(buf.as_mut_ptr(), a[0]);
                _mm256_storeu_ps(buf.as_mut_ptr().add(8), a[1]);
                std::ptr::copy_nonoverlapping(buf.as_ptr(), out, cols);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::PackedWeight;

    /// `x W^T (+ b)` in f64.
    fn reference(x: &[f32], w: &[f32], n: usize, start: &[f32]) -> Vec<f64> {
        let k = w.len() / n;
        let m = x.len() / k;
        (0..m * n)
            .map(|i| {
                let (r, c) = (i / n, i % n);
                let dot: f64 = (0..k)
                    .map(|j| f64::from(x[r * k + j]) * f64::from(w[c * k + j]))
                    .sum();
                f64::from(start[i]) + dot
            })
            .collect()
    }

    /// Every tile height, full and partial panels, against f64: each output is a sum of `k + 1`
    /// terms, so it is within `(k + 1) u sum |terms|` of the exact value (`u` = 2^-24).
    #[test]
    fn products_match_f64_on_every_shape() {
        let value = |i: usize, s: usize| ((i * s % 97) as f32 - 48.0) / 17.0;
        for (m, k, n) in [
            (1, 1, 1),
            (7, 3, 5),
            (13, 32, 16),
            (6, 32, 96),
            (11, 17, 33),
            (25, 128, 32),
        ] {
            let x: Vec<f32> = (0..m * k).map(|i| value(i, 7)).collect();
            let w: Vec<f32> = (0..n * k).map(|i| value(i, 5)).collect();
            let b: Vec<f32> = (0..n).map(|i| value(i, 3)).collect();
            let packed = PackedWeight::new(&w, n);
            let mut y = vec![f32::NAN; m * n];
            packed.forward_into(&x, &b, &mut y);
            let start: Vec<f32> = (0..m * n).map(|i| b[i % n]).collect();
            let mut acc: Vec<f32> = (0..m * n).map(|i| value(i, 11)).collect();
            let before = acc.clone();
            packed.accumulate_into(&x, &mut acc);
            // The same products from `W^T` given as the right operand itself.
            let mut wt = vec![0f32; k * n];
            for (c, row) in w.chunks_exact(k).enumerate() {
                for (j, &v) in row.iter().enumerate() {
                    wt[j * n + c] = v;
                }
            }
            let mut plain = vec![f32::NAN; m * n];
            PackedWeight::right(&wt, n).product_into(&x, &mut plain);
            // And on rows of wider buffers: `x` 2 columns wider, `y` 3, its extra columns
            // left as they were.
            let (ldx, ldy) = (k + 2, n + 3);
            let wide_x: Vec<f32> = (0..m * ldx)
                .map(|i| {
                    if i % ldx < k {
                        x[i / ldx * k + i % ldx]
                    } else {
                        f32::NAN
                    }
                })
                .collect();
            let mut wide_y = vec![-7f32; m * ldy];
            packed.forward_strided(&wide_x, ldx, m, &b, &mut wide_y, ldy);
            assert!(
                wide_y
                    .iter()
                    .enumerate()
                    .all(|(i, &v)| i % ldy < n || v == -7.0)
            );
            let strided: Vec<f32> = (0..m * n).map(|i| wide_y[i / n * ldy + i % n]).collect();
            let mut from_wide = vec![f32::NAN; m * n];
            PackedWeight::right(&wt, n).product_strided(&wide_x, ldx, m, &mut from_wide);
            let zeros = vec![0f32; m * n];
            for (got, start) in [
                (&y, &start),
                (&acc, &before),
                (&plain, &zeros),
                (&strided, &start),
                (&from_wide, &zeros),
            ] {
                let exact = reference(&x, &w, n, start);
                let bound = reference(
                    &x.iter().map(|v| v.abs()).collect::<Vec<_>>(),
                    &w.iter().map(|v| v.abs()).collect::<Vec<_>>(),
                    n,
                    &start.iter().map(|v| v.abs()).collect::<Vec<_>>(),
                );
                let u = f64::from(f32::EPSILON) / 2.0;
                for i in 0..m * n {
                    let err = (f64::from(got[i]) - exact[i]).abs();
                    assert!(
                        err <= (k + 1) as f64 * u * bound[i] * 1.01,
                        "[{m}, {k}] x [{n}]: element {i} off by {err}"
                    );
                }
            }
        }
    }

    /// The products split across two threads, into and from the key-value columns of a
    /// `[q | k | v]` buffer (`&mut buf[d..]`, rows `3d` apart: its last chunk shorter than
    /// the others), give the bits of one thread, and leave the query columns alone.
    #[test]
    fn strided_products_across_threads_give_the_bits_of_one() {
        let value = |i: usize, s: usize| ((i * s % 89) as f32 - 44.0) / 13.0;
        let (m, d) = (203, 32);
        let x: Vec<f32> = (0..m * d).map(|i| value(i, 7)).collect();
        let w: Vec<f32> = (0..2 * d * d).map(|i| value(i, 5)).collect();
        let b: Vec<f32> = (0..2 * d).map(|i| value(i, 3)).collect();
        let (kv, right) = (PackedWeight::new(&w, 2 * d), PackedWeight::right(&w, d));
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                let mut buf = vec![-7f32; m * 3 * d];
                kv.forward_strided(&x, d, m, &b, &mut buf[d..], 3 * d);
                let mut back = vec![f32::NAN; m * d];
                right.product_strided(&buf[d..], 3 * d, m, &mut back);
                (buf, back)
            })
        };
        let (one, two) = (run(1), run(2));
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&one.0), bits(&two.0), "forward");
        assert_eq!(bits(&one.1), bits(&two.1), "product");
        assert!(
            one.0
                .chunks_exact(3 * d)
                .all(|row| row[..d].iter().all(|&v| v == -7.0))
        );
        // And against the contiguous product.
        let mut plain = vec![0f32; m * 2 * d];
        kv.forward_into(&x, &b, &mut plain);
        let strided: Vec<f32> = one
            .0
            .chunks_exact(3 * d)
            .flat_map(|r| r[d..].to_vec())
            .collect();
        assert_eq!(bits(&strided), bits(&plain), "strided against contiguous");
    }

    /// [`super::product_rows`] on strided rows (as the attention's queries sit in `qkv`),
    /// every tile height and partial panels, against f64 with the same bound.
    #[test]
    fn strided_rows_against_packed_columns_match_f64() {
        let value = |i: usize, s: usize| ((i * s % 89) as f32 - 44.0) / 13.0;
        for (rows, k, cols, ldx, n) in [(1, 16, 8, 48, 8), (7, 16, 40, 96, 62), (13, 5, 33, 9, 33)]
        {
            let x: Vec<f32> = (0..(rows - 1) * ldx + k).map(|i| value(i, 7)).collect();
            // `n` keys of `k` values, rows 3k apart, from offset k (a head's keys in qkv).
            let keys: Vec<f32> = (0..n * 3 * k + k).map(|i| value(i, 5)).collect();
            let mut panels = Vec::new();
            super::pack_rows_as_columns(&keys[k..], 3 * k, n, k, &mut panels);
            let ldy = cols + 3;
            let mut y = vec![f32::NAN; rows * ldy];
            super::product_rows(&x, ldx, rows, k, &panels, cols, &mut y, ldy);
            let u = f64::from(f32::EPSILON) / 2.0;
            for r in 0..rows {
                for j in 0..cols {
                    let terms: Vec<f64> = (0..k)
                        .map(|c| f64::from(x[r * ldx + c]) * f64::from(keys[k + j * 3 * k + c]))
                        .collect();
                    let exact: f64 = terms.iter().sum();
                    let bound: f64 = terms.iter().map(|t| t.abs()).sum();
                    let got = f64::from(y[r * ldy + j]);
                    assert!(
                        (got - exact).abs() <= k as f64 * u * bound * 1.01,
                        "row {r}, column {j}: {got} against {exact}"
                    );
                }
            }
        }
    }
}
