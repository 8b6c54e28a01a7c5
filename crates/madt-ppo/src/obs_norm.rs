//! Observation normalisation: each feature shifted by its running mean and divided by its
//! running standard deviation, then clipped, as Gymnasium's `NormalizeObservation` wrapper
//! and CleanRL's `TransformObservation` clip at 10 do for PPO on MuJoCo. A learner folds each
//! batch of observations into the statistics before normalising it while it trains, and only
//! normalises (the statistics frozen) while it is evaluated; the statistics belong to the
//! policy, and a checkpoint keeps them.
//!
//! ```
//! use madt_ppo::ObsNorm;
//! let mut norm = ObsNorm::new(2, 10.0)?;
//! // Two observations of two features: the first feature is about 100, the second about 0.
//! let mut batch = [100.0f32, 0.5, 102.0, -0.5];
//! norm.update(&batch)?;
//! norm.normalise(&mut batch)?;
//! assert!(batch.iter().all(|x| x.abs() <= 1.01));
//! # Ok::<(), madt_ppo::PpoError>(())
//! ```

use crate::moments::{column_moments_across, pool, pool_moments};
use crate::{PpoError, Result};

/// The running mean and variance of each of `dim` features (parallel Welford from Gymnasium's
/// prior: mean 0, variance 1, count 1e-4) and the clip of the normalised values (serialised
/// for a checkpoint; read back through the checks of [`ObsNorm::new`], with finite statistics).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(try_from = "RawObsNorm")]
pub struct ObsNorm {
    mean: Vec<f64>,
    var: Vec<f64>,
    count: f64,
    clip: f32,
}

#[derive(serde::Deserialize)]
struct RawObsNorm {
    mean: Vec<f64>,
    var: Vec<f64>,
    count: f64,
    clip: f32,
}

impl TryFrom<RawObsNorm> for ObsNorm {
    type Error = PpoError;

    fn try_from(r: RawObsNorm) -> Result<Self> {
        let mut norm = Self::new(r.mean.len(), r.clip)?;
        let finite = r.mean.iter().chain(&r.var).all(|x| x.is_finite()) && r.count.is_finite();
        if !(finite && r.var.len() == r.mean.len() && r.var.iter().all(|v| *v >= 0.0))
            || r.count <= 0.0
        {
            return Err(input(format!(
                "{} means, {} variances and count {} must be finite, as many, the variances \
                 >= 0 and the count > 0",
                r.mean.len(),
                r.var.len(),
                r.count
            )));
        }
        (norm.mean, norm.var, norm.count) = (r.mean, r.var, r.count);
        Ok(norm)
    }
}

fn input(message: String) -> PpoError {
    PpoError::Input {
        name: "ObsNorm",
        message,
    }
}

impl ObsNorm {
    /// Statistics of `dim` features (at least 1), normalised values clipped to
    /// `[-clip, clip]` (`clip > 0`; CleanRL clips at 10).
    pub fn new(dim: usize, clip: f32) -> Result<Self> {
        if dim == 0 || clip.is_nan() || clip <= 0.0 {
            return Err(input(format!(
                "dim {dim} must be at least 1 and clip {clip} above 0"
            )));
        }
        Ok(Self {
            mean: vec![0.0; dim],
            var: vec![1.0; dim],
            count: 1e-4,
            clip,
        })
    }

    /// The features per observation.
    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// Observations folded in so far (the prior's 1e-4 included).
    pub fn count(&self) -> f64 {
        self.count
    }

    fn check(&self, batch: &[f32]) -> Result<()> {
        if batch.len().is_multiple_of(self.dim()) {
            Ok(())
        } else {
            Err(input(format!(
                "a batch of {} values is no whole number of observations of {}",
                batch.len(),
                self.dim()
            )))
        }
    }

    /// Folds `batch`, whole observations one after another (`[B, dim]`), into the statistics.
    /// A batch with a value that is not finite is refused and changes nothing.
    pub fn update(&mut self, batch: &[f32]) -> Result<()> {
        self.check(batch)?;
        if batch.iter().any(|x| !x.is_finite()) {
            return Err(input("an observation is not finite".into()));
        }
        let d = self.dim();
        let rows = batch.len() / d;
        if rows == 0 {
            return Ok(());
        }
        for (j, (mean, var)) in self.mean.iter_mut().zip(&mut self.var).enumerate() {
            let column = batch.iter().skip(j).step_by(d).map(|x| f64::from(*x));
            pool_moments(mean, var, self.count, column);
        }
        self.count += rows as f64;
        Ok(())
    }

    /// [`update`](Self::update) with this process's share of a batch split across processes:
    /// each feature's moments over the whole batch enter the statistics.
    pub fn update_across(&mut self, batch: &[f32], across: &dyn crate::Collective) -> Result<()> {
        if across.size() == 1 {
            return self.update(batch);
        }
        self.check(batch)?;
        if batch.iter().any(|x| !x.is_finite()) {
            return Err(input("an observation is not finite".into()));
        }
        let moments = column_moments_across(batch, self.dim(), across);
        let rows = moments.first().map_or(0.0, |m| m.0);
        for ((mean, var), m) in self.mean.iter_mut().zip(&mut self.var).zip(moments) {
            pool(mean, var, self.count, m);
        }
        self.count += rows;
        Ok(())
    }

    /// Normalises `batch` (`[B, dim]`) in place: `clip((x - mean) / sqrt(var + 1e-8))`, with
    /// Gymnasium's `1e-8`.
    pub fn normalise(&self, batch: &mut [f32]) -> Result<()> {
        self.check(batch)?;
        let scale: Vec<f64> = self.var.iter().map(|v| 1.0 / (v + 1e-8).sqrt()).collect();
        for row in batch.chunks_exact_mut(self.dim()) {
            for ((x, m), s) in row.iter_mut().zip(&self.mean).zip(&scale) {
                *x = (((f64::from(*x) - m) * s) as f32).clamp(-self.clip, self.clip);
            }
        }
        Ok(())
    }

    /// [`update`](Self::update) with `batch`, then [`normalise`](Self::normalise) it.
    pub fn update_and_normalise(&mut self, batch: &mut [f32]) -> Result<()> {
        self.update(batch)?;
        self.normalise(batch)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn statistics_are_the_prior_and_the_data_pooled() {
        // Batches of different sizes give the statistics of all the rows at once, with
        // Gymnasium's prior (mean 0, variance 1, weight 1e-4) pooled in.
        let rows: Vec<[f32; 2]> = (0..50)
            .map(|i| [i as f32 * 0.5 - 3.0, (i % 7) as f32 * 10.0 + 100.0])
            .collect();
        let flat: Vec<f32> = rows.iter().flatten().copied().collect();
        let mut norm = ObsNorm::new(2, 100.0).unwrap();
        for part in [&flat[..6], &flat[6..40], &flat[40..]] {
            norm.update(part).unwrap();
        }
        let w = 1e-4;
        for j in 0..2 {
            let xs: Vec<f64> = rows.iter().map(|r| f64::from(r[j])).collect();
            let n = xs.len() as f64;
            let mean = xs.iter().sum::<f64>() / (n + w);
            let var = (w * (1.0 + mean * mean)
                + xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>())
                / (n + w);
            assert!(
                (norm.mean[j] - mean).abs() < 1e-9 * (1.0 + mean.abs()),
                "mean {j}"
            );
            assert!((norm.var[j] - var).abs() < 1e-9 * var, "variance {j}");
            let mut x = [0f32; 2];
            x[j] = rows[3][j];
            norm.normalise(&mut x).unwrap();
            let expected = (f64::from(rows[3][j]) - mean) / (var + 1e-8).sqrt();
            assert!((f64::from(x[j]) - expected).abs() < 1e-5, "normalised {j}");
        }
        assert!((norm.count() - (50.0 + w)).abs() < 1e-12);
    }

    #[test]
    fn values_are_clipped_and_bad_input_refused_without_a_change() {
        let mut norm = ObsNorm::new(1, 5.0).unwrap();
        norm.update(&[0.0, 0.1, -0.1]).unwrap();
        let mut far = [1e6f32, -1e6];
        norm.normalise(&mut far).unwrap();
        assert_eq!(far, [5.0, -5.0]);
        let before = norm.clone();
        assert!(norm.update(&[1.0, f32::NAN]).is_err());
        assert_eq!(norm, before, "a refused batch changes nothing");
        let mut two = ObsNorm::new(2, 10.0).unwrap();
        assert!(two.update(&[1.0, 2.0, 3.0]).is_err());
        assert!(two.normalise(&mut [1.0]).is_err());
        assert!(ObsNorm::new(0, 10.0).is_err());
        assert!(ObsNorm::new(2, 0.0).is_err());
        assert!(ObsNorm::new(2, f32::NAN).is_err());
    }

    #[test]
    fn a_saved_norm_reads_back_and_a_bad_one_is_refused() {
        let mut norm = ObsNorm::new(2, 10.0).unwrap();
        norm.update(&[3.0, -1.0, 5.0, 2.0]).unwrap();
        let text = serde_json::to_string(&norm).unwrap();
        let back: ObsNorm = serde_json::from_str(&text).unwrap();
        assert_eq!(back, norm);
        for (from, to) in [
            ("\"clip\":10.0", "\"clip\":-1.0"),
            ("\"count\":", "\"count\":-1.0,\"x\":"),
            ("\"var\":[", "\"var\":[-1.0,"),
            ("\"mean\":[", "\"mean\":[0.0,"),
        ] {
            let bad = text.replacen(from, to, 1);
            assert_ne!(bad, text, "{from}");
            assert!(serde_json::from_str::<ObsNorm>(&bad).is_err(), "{bad}");
        }
    }
}
