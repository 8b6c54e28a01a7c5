//! Matrix products on the `gemm` crate (the kernel under candle's CPU matmul), called on
//! strided views of the kernels' buffers so that no operand is copied or transposed first.

use gemm::Parallelism;

/// A row-major matrix view: `rows x cols` elements of `data`, element `(i, j)` at
/// `i * row_stride + j * col_stride`.
#[derive(Clone, Copy)]
pub(super) struct View<'a> {
    data: &'a [f32],
    rows: usize,
    cols: usize,
    row_stride: usize,
    col_stride: usize,
}

impl<'a> View<'a> {
    /// `data` as a contiguous `rows x cols` matrix.
    pub(super) fn new(data: &'a [f32], rows: usize, cols: usize) -> Self {
        Self {
            data,
            rows,
            cols,
            row_stride: cols,
            col_stride: 1,
        }
    }

    /// The transpose, without copying.
    pub(super) fn t(self) -> Self {
        Self {
            rows: self.cols,
            cols: self.rows,
            row_stride: self.col_stride,
            col_stride: self.row_stride,
            ..self
        }
    }

    /// `rows x cols` elements of `data` from `offset`, rows `row_stride` apart.
    pub(super) fn strided(
        data: &'a [f32],
        offset: usize,
        rows: usize,
        cols: usize,
        row_stride: usize,
    ) -> Self {
        Self {
            data: &data[offset.min(data.len())..],
            rows,
            cols,
            row_stride,
            col_stride: 1,
        }
    }

    /// Whether every element it names lies inside `data`.
    /// Whether every element it names lies inside `data` (checked arithmetic: a wrapped sum
    /// would let the unsafe GEMM call reach outside), and its strides fit in `isize`.
    fn in_bounds(&self) -> bool {
        if self.rows == 0 || self.cols == 0 {
            return true;
        }
        let last = (self.rows - 1)
            .checked_mul(self.row_stride)
            .zip((self.cols - 1).checked_mul(self.col_stride))
            .and_then(|(r, c)| r.checked_add(c));
        last.is_some_and(|last| last < self.data.len())
            && self.row_stride <= isize::MAX as usize
            && self.col_stride <= isize::MAX as usize
    }
}

thread_local! {
    /// Set while this thread runs a task that is itself one of many on the pool.
    static SERIAL: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Runs `f` with every product on the calling thread: for a task that is already one of
/// many on the pool, where splitting its products again only adds hand-offs.
pub(crate) fn serial<R>(f: impl FnOnce() -> R) -> R {
    let before = SERIAL.with(|s| s.replace(true));
    let out = f();
    SERIAL.with(|s| s.set(before));
    out
}

/// Whether this thread runs a task that is one of many on the pool (see [`serial`]).
pub(super) fn is_serial() -> bool {
    SERIAL.with(|s| s.get())
}

/// `dst = (accumulate ? dst : 0) + a b` with `dst` a contiguous `a.rows x b.cols` matrix.
/// Large products use the rayon pool.
pub(super) fn gemm_into(dst: &mut [f32], a: View, b: View, accumulate: bool) {
    let n = b.cols;
    gemm_strided(dst, n, a, b, accumulate, true);
}

/// [`gemm_into`] with `dst`'s rows `dst_row_stride` apart (`a.rows x b.cols` of them used),
/// on the calling thread unless `parallel` (kernels already running one task per batch row
/// pass `false`).
pub(super) fn gemm_strided(
    dst: &mut [f32],
    dst_row_stride: usize,
    a: View,
    b: View,
    accumulate: bool,
    parallel: bool,
) {
    let (m, k, n) = (a.rows, a.cols, b.cols);
    assert!(
        b.rows == k
            && n <= dst_row_stride
            && (m == 0
                || n == 0
                || (m - 1)
                    .checked_mul(dst_row_stride)
                    .and_then(|r| r.checked_add(n))
                    .is_some_and(|end| end <= dst.len()))
            && dst_row_stride <= isize::MAX as usize
            && a.in_bounds()
            && b.in_bounds(),
        "gemm_strided: operand shapes checked by the callers"
    );
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            for row in dst.chunks_mut(dst_row_stride).take(m) {
                row[..n].fill(0.0);
            }
        }
        return;
    }
    let threads = rayon::current_num_threads();
    // Below this many multiply-adds the pool's hand-off costs more than a second core saves
    // (incremental decoding runs these on one row at a time).
    let parallelism =
        if parallel && threads > 1 && m * n * k >= 1 << 15 && !SERIAL.with(|s| s.get()) {
            Parallelism::Rayon(threads)
        } else {
            Parallelism::None
        };
    // SAFETY: the assert above keeps every element the strides name inside its slice and
    // every stride within `isize`; `dst` is exclusively borrowed and does not alias `a` or
    // `b`.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            dst_row_stride as isize,
            accumulate,
            a.data.as_ptr(),
            a.col_stride as isize,
            a.row_stride as isize,
            b.data.as_ptr(),
            b.col_stride as isize,
            b.row_stride as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        );
    }
}
