//! The statistics of a batch split across processes (data-parallel training): what a
//! learner's batch-wide quantities need from the others, as MPI's collectives give it. A
//! process alone is [`Alone`]; the `so2-madt` package's `distributed::Group` is the MPI one.
//!
//! Every process calls the same collectives in the same order with the same sizes (a
//! collective is a meeting): the learners keep to that by taking every decision that ends a
//! loop (a KL stop, a minibatch count) from values all of them share.
//!
//! ```
//! use madt_ppo::{Alone, Collective, normalise_across};
//!
//! let mut a = vec![1.0, 2.0, 3.0];
//! normalise_across(&mut a, &Alone);
//! assert!((a.iter().sum::<f32>()).abs() < 1e-6);
//! let mut s = [2.0, 3.0];
//! Alone.sum(&mut s);
//! assert_eq!(s, [2.0, 3.0]);
//! ```

use std::ops::Range;

/// The processes a batch is split across.
pub trait Collective {
    /// This process's index among them.
    fn rank(&self) -> usize;
    /// How many there are.
    fn size(&self) -> usize;
    /// Each entry replaced by its sum over the processes.
    fn sum(&self, values: &mut [f64]);
    /// Each entry replaced by its sum over the processes (gradients).
    fn sum_f32(&self, values: &mut [f32]);
    /// Each entry replaced by its largest value over the processes.
    fn max(&self, values: &mut [f64]);
}

/// One process holding the whole batch: every collective is the identity.
#[derive(Debug, Clone, Copy, Default)]
pub struct Alone;

impl Collective for Alone {
    fn rank(&self) -> usize {
        0
    }

    fn size(&self) -> usize {
        1
    }

    fn sum(&self, _: &mut [f64]) {}

    fn sum_f32(&self, _: &mut [f32]) {}

    fn max(&self, _: &mut [f64]) {}
}

/// A stand-in for the other process of two, for the statistics of one column of values.
#[cfg(test)]
pub(crate) struct Beside<'a> {
    /// This process's values.
    pub mine: &'a [f32],
    /// The other's.
    pub other: &'a [f32],
}

#[cfg(test)]
impl Collective for Beside<'_> {
    fn rank(&self) -> usize {
        0
    }

    fn size(&self) -> usize {
        2
    }

    /// The other's share of the two sums the statistics take: `[count, sum]`, then the
    /// squared distances to the whole mean.
    fn sum(&self, v: &mut [f64]) {
        let sum = |x: &[f32]| x.iter().map(|a| f64::from(*a)).sum::<f64>();
        if v.len() == 2 {
            v[0] += self.other.len() as f64;
            v[1] += sum(self.other);
        } else {
            let n = (self.mine.len() + self.other.len()) as f64;
            let mean = (sum(self.mine) + sum(self.other)) / n;
            v[0] += self
                .other
                .iter()
                .map(|a| (f64::from(*a) - mean).powi(2))
                .sum::<f64>();
        }
    }

    fn sum_f32(&self, _: &mut [f32]) {}

    fn max(&self, _: &mut [f64]) {}
}

/// The environments of a batch of `total` that one of `processes` processes holds: the
/// batch cut into consecutive shares of `total / processes`, in rank order.
///
/// # Errors
/// When `total` is not a multiple of `processes` (every share is the same size, so that
/// every process runs the same steps).
pub fn share_of(total: usize, rank: usize, processes: usize) -> crate::Result<Range<usize>> {
    if processes == 0 || rank >= processes || !total.is_multiple_of(processes) {
        return Err(crate::PpoError::Input {
            name: "envs",
            message: format!(
                "{total} environments do not split into {processes} equal shares (process \
                 {rank}): make envs a multiple of the number of processes"
            ),
        });
    }
    let per = total / processes;
    Ok(rank * per..(rank + 1) * per)
}
