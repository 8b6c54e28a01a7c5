//! Activation buffers reused from one training step to the next.
//!
//! The block op keeps eight activation-sized buffers from its forward to its backward and
//! needs six more while it runs. Freshly allocated, each costs a zero-fill (and, once the
//! allocator has handed the pages back, page faults) that does no arithmetic: about a tenth
//! of a small model's step. Steps repeat the same sizes, so buffers handed back here are
//! handed out again by exact length.
//!
//! A buffer from [`take`] holds whatever its last user left: only code that writes every
//! element before reading it may take one. Debug builds (the tests) fill it with NaN
//! instead, so that an element a kernel forgets to write shows in its result.

use std::collections::HashMap;
use std::sync::{Mutex, MutexGuard};

/// At most this many floats wait in the pool (256 MiB); a buffer that would exceed it empties
/// the pool first (sizes that keep changing do not pile up).
const MAX_POOLED: usize = 64 << 20;

/// Buffers waiting to be reused, by length (a step takes and gives back hundreds: a lookup
/// by length, not a scan of every buffer waiting).
#[derive(Default)]
struct Pool {
    by_len: HashMap<usize, Vec<Vec<f32>>>,
    floats: usize,
}

static POOL: Mutex<Option<Pool>> = Mutex::new(None);

fn pool() -> MutexGuard<'static, Option<Pool>> {
    // A panic elsewhere cannot leave the pool half-changed: every change is one push or pop
    // and its count.
    POOL.lock().unwrap_or_else(|e| e.into_inner())
}

/// A buffer of `len` floats with unspecified contents (NaN in debug builds).
pub(super) fn take(len: usize) -> Vec<f32> {
    let reused = {
        let mut guard = pool();
        let pool = guard.get_or_insert_with(Pool::default);
        let buf = pool.by_len.get_mut(&len).and_then(Vec::pop);
        if buf.is_some() {
            pool.floats -= len;
        }
        buf
    };
    let mut buf = reused.unwrap_or_else(|| vec![0.0; len]);
    if cfg!(debug_assertions) {
        buf.fill(f32::NAN);
    }
    buf
}

/// Hands `buf` back for a later [`take`] of the same length.
pub(super) fn give(buf: Vec<f32>) {
    let len = buf.len();
    if len == 0 || len > MAX_POOLED {
        return;
    }
    let mut guard = pool();
    let pool = guard.get_or_insert_with(Pool::default);
    if pool.floats + len > MAX_POOLED {
        *pool = Pool::default();
    }
    pool.floats += len;
    pool.by_len.entry(len).or_default().push(buf);
}

#[cfg(test)]
mod tests {
    #[test]
    fn buffers_come_back_by_length() {
        let a = super::take(123_457);
        assert_eq!(a.len(), 123_457);
        let ptr = a.as_ptr();
        super::give(a);
        let b = super::take(123_457);
        assert_eq!(b.as_ptr(), ptr, "the pooled buffer is reused");
        assert_eq!(super::take(123_458).len(), 123_458);
        if cfg!(debug_assertions) {
            assert!(b.iter().all(|x| x.is_nan()));
        }
    }
}
