//! [`DatasetStats`]: what `so2-madt dataset info` reports.

use madt_safety::{SafetySpec, Stg};
use serde::Serialize;

use crate::{Dataset, Result};

/// Mean, spread and quantiles of one per-episode quantity.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Summary {
    /// Mean.
    pub mean: f64,
    /// Standard deviation (population).
    pub std: f64,
    /// Minimum.
    pub min: f64,
    /// 10th percentile.
    pub p10: f64,
    /// Median.
    pub p50: f64,
    /// 90th percentile.
    pub p90: f64,
    /// 95th percentile (nearest rank): with a budget per kind at its p95, each kind's is kept
    /// in 95 % of the episodes and all `k` of them in at least `1 - 0.05 k`.
    pub p95: f64,
    /// Maximum.
    pub max: f64,
}

impl Summary {
    /// Summary of `values` (all zero for an empty slice).
    pub fn of(values: &[f64]) -> Self {
        if values.is_empty() {
            return Self {
                mean: 0.0,
                std: 0.0,
                min: 0.0,
                p10: 0.0,
                p50: 0.0,
                p90: 0.0,
                p95: 0.0,
                max: 0.0,
            };
        }
        let n = values.len().max(1) as f64;
        let mean = values.iter().sum::<f64>() / n;
        let std = (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt();
        let mut sorted = values.to_vec();
        sorted.sort_by(f64::total_cmp);
        // Nearest-rank quantiles.
        let q =
            |p: f64| sorted[((p * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len()) - 1];
        Self {
            mean,
            std,
            min: sorted[0],
            p10: q(0.1),
            p50: q(0.5),
            p90: q(0.9),
            p95: q(0.95),
            max: sorted[sorted.len() - 1],
        }
    }
}

/// Statistics of a dataset.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DatasetStats {
    /// Environment id.
    pub env_id: String,
    /// Quality label.
    pub quality: String,
    /// Behaviour policy name.
    pub policy: String,
    /// Episodes.
    pub episodes: usize,
    /// Steps.
    pub steps: usize,
    /// Episode return.
    pub episode_return: Summary,
    /// Episode length.
    pub length: Summary,
    /// Fraction of episodes won.
    pub win_rate: f64,
    /// Episode cost per safety kind, in spec order.
    pub cost: Vec<(String, Summary)>,
    /// Fraction of episodes whose cost stayed within every limit of the given budget.
    pub within_budget: Option<f64>,
    /// Fraction of episodes won within every limit of the given budget: what a policy that
    /// must both win and keep the budget can imitate.
    pub won_within_budget: Option<f64>,
}

impl DatasetStats {
    /// Computes the statistics; with `budget`, also the fraction of episodes within it
    /// (judged by the STG tracker: no kind's cost above its limit).
    pub fn compute(data: &Dataset, budget: Option<&SafetySpec>) -> Result<Self> {
        let m = data.manifest();
        let kinds = &m.env_spec.safety_kinds;
        let s = kinds.len();
        let c = data.columns();
        let (mut returns, mut lengths) = (Vec::new(), Vec::new());
        let mut costs = vec![Vec::new(); s];
        let (mut within, mut won_within) = (0usize, 0usize);
        let mut tracker = budget.map(Stg::new);
        for r in data.episode_ranges() {
            let reward = &c.reward[r.start..r.start + r.len];
            returns.push(reward.iter().map(|x| f64::from(*x)).sum());
            lengths.push(r.len as f64);
            let violations = &c.violations[r.start * s..(r.start + r.len) * s];
            for (k, cost) in costs.iter_mut().enumerate() {
                cost.push(
                    violations
                        .iter()
                        .skip(k)
                        .step_by(s.max(1))
                        .map(|x| f64::from(*x))
                        .sum(),
                );
            }
            if let Some(t) = tracker.as_mut() {
                t.reset();
                for v in violations.chunks_exact(s.max(1)) {
                    t.update(v)?;
                }
                within += usize::from(!t.any_exceeded());
                won_within += usize::from(!t.any_exceeded() && r.won);
            }
        }
        let n = data.len() as f64;
        Ok(Self {
            env_id: m.env_id.clone(),
            quality: m.quality.clone(),
            policy: m.behaviour.policy.clone(),
            episodes: data.len(),
            steps: data.steps(),
            episode_return: Summary::of(&returns),
            length: Summary::of(&lengths),
            win_rate: data.episode_ranges().iter().filter(|r| r.won).count() as f64 / n,
            cost: kinds
                .iter()
                .cloned()
                .zip(costs.iter().map(|c| Summary::of(c)))
                .collect(),
            within_budget: budget.map(|_| within as f64 / n),
            won_within_budget: budget.map(|_| won_within as f64 / n),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::Summary;

    #[test]
    fn quantiles_are_nearest_rank() {
        // Shuffled 1..=20: the p-quantile is the ceil(20 p)-th smallest.
        let values: Vec<f64> = (0..20).map(|i| f64::from((i * 7) % 20 + 1)).collect();
        let s = Summary::of(&values);
        assert_eq!(
            (s.min, s.p10, s.p50, s.p90, s.p95, s.max),
            (1.0, 2.0, 10.0, 18.0, 19.0, 20.0)
        );
        assert_eq!(s.mean, 10.5);
        assert_eq!(Summary::of(&[]).p95, 0.0);
    }
}
