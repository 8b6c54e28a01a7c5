//! Aggregate scores over runs and tasks as rliable does (Agarwal et al., 2021, "Deep RL at the
//! edge of the statistical precipice"): the mean and the interquartile mean (IQM) of every
//! run's score pooled over tasks, the probability that one algorithm's run beats another's,
//! and 95 % intervals for each by the stratified bootstrap (each task's runs resampled with
//! replacement on their own, the percentile interval of the statistic).
//!
//! ```
//! use so2_madt::stats::{Bootstrap, iqm, probability_of_improvement};
//! // Two tasks, five runs each.
//! let a = vec![vec![0.9, 0.7, 0.5, 0.9, 0.5], vec![0.3, 0.2, 0.3, 0.3, 0.3]];
//! let b = vec![vec![1.0, 0.9, 0.9, 0.9, 0.9], vec![0.3, 0.3, 0.3, 0.4, 0.3]];
//! let boot = Bootstrap::default();
//! let (point, lo, hi) = boot.interval(&[&a], |s| iqm(&s[0].concat()));
//! assert!(lo <= point && point <= hi);
//! let (p, _, _) = boot.interval(&[&a, &b], |s| probability_of_improvement(s[0], s[1]));
//! assert!(p < 0.5);
//! ```

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha12Rng;

/// One algorithm's scores: per task, one score per run.
pub type Scores = Vec<Vec<f64>>;

/// The mean of `xs` (NaN for none).
pub fn mean(xs: &[f64]) -> f64 {
    xs.iter().sum::<f64>() / xs.len() as f64
}

/// The interquartile mean: the mean of `xs` sorted with a quarter cut from each end (the
/// count cut rounded down), as scipy's `trim_mean(xs, 0.25)` and rliable's IQM.
pub fn iqm(xs: &[f64]) -> f64 {
    let mut sorted = xs.to_vec();
    sorted.sort_by(f64::total_cmp);
    let cut = sorted.len() / 4;
    mean(&sorted[cut..sorted.len() - cut])
}

/// The probability that a run of `x` scores above a run of `y` on the same task (a tie
/// counts a half), averaged over the tasks: rliable's probability of improvement, the
/// Mann-Whitney statistic over `N x M` per task.
pub fn probability_of_improvement(x: &Scores, y: &Scores) -> f64 {
    let per_task: Vec<f64> = x
        .iter()
        .zip(y)
        .map(|(xs, ys)| {
            let wins: f64 = xs
                .iter()
                .flat_map(|a| ys.iter().map(move |b| (a, b)))
                .map(|(a, b)| match a.total_cmp(b) {
                    std::cmp::Ordering::Greater => 1.0,
                    std::cmp::Ordering::Equal => 0.5,
                    std::cmp::Ordering::Less => 0.0,
                })
                .sum();
            wins / (xs.len() * ys.len()) as f64
        })
        .collect();
    mean(&per_task)
}

/// The stratified bootstrap's settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bootstrap {
    /// Resamples.
    pub resamples: usize,
    /// The interval's coverage.
    pub confidence: f64,
    /// Seed of the resampling.
    pub seed: u64,
}

impl Default for Bootstrap {
    /// 10,000 resamples (as `scripts/bootstrap_ci.py`), 95 %, seed 0.
    fn default() -> Self {
        Self {
            resamples: 10_000,
            confidence: 0.95,
            seed: 0,
        }
    }
}

impl Bootstrap {
    /// `statistic` of `scores` (one [`Scores`] per algorithm, each task's runs in it) and its
    /// percentile interval over resamples that draw each task's runs of each algorithm with
    /// replacement, `(point, lo, hi)`.
    pub fn interval(
        &self,
        scores: &[&Scores],
        statistic: impl Fn(&[&Scores]) -> f64,
    ) -> (f64, f64, f64) {
        let point = statistic(scores);
        let mut rng = ChaCha12Rng::seed_from_u64(self.seed);
        let mut drawn: Vec<Scores> = scores.iter().map(|s| (*s).clone()).collect();
        let mut values: Vec<f64> = (0..self.resamples.max(1))
            .map(|_| {
                for (out, s) in drawn.iter_mut().zip(scores) {
                    for (row, task) in out.iter_mut().zip(s.iter()) {
                        for x in row.iter_mut() {
                            *x = task[rng.random_range(0..task.len())];
                        }
                    }
                }
                let refs: Vec<&Scores> = drawn.iter().collect();
                statistic(&refs)
            })
            .collect();
        values.sort_by(f64::total_cmp);
        // The same order statistics as `scripts/bootstrap_ci.py` (250th and 9,750th of 10,000).
        let n = values.len();
        let k = (((1.0 - self.confidence) / 2.0 * n as f64).round() as usize).min((n - 1) / 2);
        (point, values[k], values[n - 1 - k])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// scipy's `trim_mean(range(1, 9), 0.25)` is 4.5 (3, 4, 5, 6); of five values the one at
    /// each end goes (`int(1.25)`); of three none.
    #[test]
    fn the_iqm_trims_a_quarter_from_each_end() {
        let xs: Vec<f64> = (1..=8).map(f64::from).collect();
        assert_eq!(iqm(&xs), 4.5);
        assert_eq!(iqm(&[10.0, 0.0, 1.0, 2.0, 3.0]), 2.0);
        assert_eq!(iqm(&[1.0, 2.0, 6.0]), 3.0);
    }

    /// By hand: x = (1, 2), y = (1, 0): 1 ties 1 (a half), beats 0, and 2 beats both, 3.5 of
    /// 4; a second task where y always wins gives 0, so the mean over tasks is 0.4375.
    #[test]
    fn the_probability_of_improvement_by_hand() {
        let x = vec![vec![1.0, 2.0]];
        let y = vec![vec![1.0, 0.0]];
        assert_eq!(probability_of_improvement(&x, &y), 0.875);
        assert_eq!(probability_of_improvement(&y, &x), 0.125);
        let x2 = vec![vec![1.0, 2.0], vec![0.0]];
        let y2 = vec![vec![1.0, 0.0], vec![1.0]];
        assert_eq!(probability_of_improvement(&x2, &y2), 0.4375);
    }

    /// Constant runs have a zero-width interval; spread runs an interval that holds the point
    /// estimate and the same bits for the same seed; with one task, the mean's interval is
    /// `scripts/bootstrap_ci.py`'s kind (a percentile interval of resampled means).
    #[test]
    fn the_stratified_bootstrap_interval() {
        let boot = Bootstrap::default();
        let flat = vec![vec![0.3; 5], vec![0.7; 3]];
        let pooled = |s: &[&Scores]| mean(&s[0].concat());
        // Pooled, five runs of 0.3 and three of 0.7: 0.45.
        let (p, lo, hi) = boot.interval(&[&flat], pooled);
        assert!(
            (p - 0.45).abs() < 1e-12 && lo == p && hi == p,
            "{lo} {p} {hi}"
        );
        let spread = vec![vec![0.1, 0.9, 0.4, 0.6, 0.5], vec![0.0, 1.0, 0.2]];
        let (p, lo, hi) = boot.interval(&[&spread], pooled);
        assert!(lo < p && p < hi && hi - lo < 0.6, "{lo} {p} {hi}");
        assert_eq!(boot.interval(&[&spread], pooled), (p, lo, hi));
        // Strata keep each task's run count: the pooled mean weighs the tasks as the data do.
        let other = Bootstrap { seed: 1, ..boot };
        let (_, lo1, hi1) = other.interval(&[&spread], pooled);
        assert!((lo1 - lo).abs() < 0.05 && (hi1 - hi).abs() < 0.05);
    }
}
