//! Reward scaling: each env's rewards divided by the running standard deviation of its
//! discounted return, as Gymnasium's `NormalizeReward` wrapper does (CleanRL's PPO on MuJoCo
//! uses it; its return is cut where an episode terminates, not where it is truncated, so on a
//! task that only truncates it runs on across episodes), so that the critic's targets and the advantages have about unit scale whatever
//! the task's reward scale. The learner trains on the scaled rewards; what a run reports is
//! the environment's own.
//!
//! ```
//! use madt_ppo::RewardScale;
//! let mut scale = RewardScale::new(2, 0.99, 10.0)?;
//! let mut rewards = [100.0f32, -50.0];
//! scale.apply(&mut rewards, &[false, true]);
//! assert!(rewards.iter().all(|r| r.abs() <= 10.0));
//! # Ok::<(), madt_ppo::PpoError>(())
//! ```

use crate::{PpoError, Result, ValueNorm};

/// The running discounted returns of a batch of envs and their variance (serialised for a
/// checkpoint; read back through the checks of [`RewardScale::new`], with finite returns).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(try_from = "RawRewardScale")]
pub struct RewardScale {
    gamma: f64,
    clip: f32,
    returns: Vec<f64>,
    /// The returns as the statistics take them (kept to not allocate every step).
    #[serde(skip)]
    scratch: Vec<f32>,
    stats: ValueNorm,
}

#[derive(serde::Deserialize)]
struct RawRewardScale {
    gamma: f64,
    clip: f32,
    returns: Vec<f64>,
    stats: ValueNorm,
}

impl TryFrom<RawRewardScale> for RewardScale {
    type Error = PpoError;

    fn try_from(r: RawRewardScale) -> Result<Self> {
        let mut scale = Self::new(r.returns.len(), r.gamma as f32, r.clip)?;
        if !r.returns.iter().all(|g| g.is_finite()) {
            return Err(PpoError::Input {
                name: "RewardScale",
                message: "a running return is not finite".into(),
            });
        }
        (scale.gamma, scale.returns, scale.stats) = (r.gamma, r.returns, r.stats);
        Ok(scale)
    }
}

impl RewardScale {
    /// The number of envs it scales for.
    pub fn envs(&self) -> usize {
        self.returns.len()
    }

    /// The discount of its returns.
    pub fn gamma(&self) -> f64 {
        self.gamma
    }

    /// For `envs` envs, discount `gamma` in `[0, 1]`, scaled rewards clipped to `[-clip, clip]`
    /// (`clip > 0`; CleanRL clips at 10).
    pub fn new(envs: usize, gamma: f32, clip: f32) -> Result<Self> {
        if !(0.0..=1.0).contains(&gamma) || clip.is_nan() || clip <= 0.0 {
            return Err(PpoError::Input {
                name: "RewardScale",
                message: format!("gamma {gamma} must be in [0, 1] and clip {clip} above 0"),
            });
        }
        Ok(Self {
            gamma: f64::from(gamma),
            clip,
            returns: vec![0.0; envs],
            scratch: Vec::with_capacity(envs),
            stats: ValueNorm::default(),
        })
    }

    /// Scales one step's rewards of every env in place: the discounted returns take the raw
    /// rewards (`G = G gamma (1 - terminated) + r`, Gymnasium's rule), their statistics take
    /// the returns, and each reward is divided by their standard deviation. `terminated[i]`:
    /// env `i`'s episode terminated at this step. Rewards beyond the first `envs` are scaled
    /// without entering any return.
    pub fn apply(&mut self, rewards: &mut [f32], terminated: &[bool]) {
        for ((ret, r), end) in self.returns.iter_mut().zip(rewards.iter()).zip(terminated) {
            let carried = if *end { 0.0 } else { self.gamma };
            *ret = *ret * carried + f64::from(*r);
        }
        self.scratch.clear();
        self.scratch.extend(self.returns.iter().map(|r| *r as f32));
        self.stats.update(&self.scratch);
        let std = self.stats.std();
        for r in rewards.iter_mut() {
            *r = ((f64::from(*r) / std) as f32).clamp(-self.clip, self.clip);
        }
    }

    /// The standard deviation the rewards are divided by now.
    pub fn std(&self) -> f64 {
        self.stats.std()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_saved_scale_reads_back_and_a_bad_one_is_refused() {
        let mut scale = RewardScale::new(2, 0.99, 10.0).unwrap();
        scale.apply(&mut [3.0, -1.0], &[false, false]);
        let text = serde_json::to_string(&scale).unwrap();
        let back: RewardScale = serde_json::from_str(&text).unwrap();
        assert_eq!((back.envs(), back.gamma()), (2, scale.gamma()));
        let mut a = [1.0f32, 2.0];
        let mut b = a;
        scale.clone().apply(&mut a, &[false, true]);
        back.clone().apply(&mut b, &[false, true]);
        assert_eq!(a, b, "it goes on as the original");
        for (from, to) in [
            ("\"clip\":10.0", "\"clip\":-1.0"),
            ("\"gamma\":", "\"gamma\":2.0,\"x\":"),
            ("\"var\":", "\"var\":-1.0,\"x\":"),
        ] {
            let bad = text.replacen(from, to, 1);
            assert_ne!(bad, text, "{from}");
            assert!(serde_json::from_str::<RewardScale>(&bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn rewards_are_divided_by_the_returns_std() {
        // One env, constant reward 2, gamma 0.5: returns 2, 3, 3.5, then 2 at a terminating
        // step (the carried return dropped before its reward), then 3; each step's reward is
        // divided by the std of the returns seen so far.
        let mut s = RewardScale::new(1, 0.5, 100.0).unwrap();
        let mut seen: Vec<f64> = Vec::new();
        for (t, ret) in [2.0, 3.0, 3.5, 2.0, 3.0].into_iter().enumerate() {
            let mut r = [2.0f32];
            s.apply(&mut r, &[t == 3]);
            seen.push(ret);
            // The statistics start from a prior of mean 0 and variance 1 at weight 1e-4
            // (Gymnasium's `RunningMeanStd`): the variance of the returns and the prior.
            let (w, n) = (1e-4, seen.len() as f64);
            let mean = seen.iter().sum::<f64>() / (n + w);
            let spread = seen.iter().map(|x| (x - mean).powi(2)).sum::<f64>();
            let var = (w * (1.0 + mean * mean) + spread) / (n + w);
            let expected = 2.0 / var.max(1e-8).sqrt();
            assert!(
                (f64::from(r[0]) - expected).abs() < 1e-5 * expected,
                "step {t}: {} against {expected}",
                r[0]
            );
        }
    }

    #[test]
    fn scaled_rewards_are_clipped_and_bad_settings_refused() {
        let mut s = RewardScale::new(1, 0.99, 5.0).unwrap();
        let mut r = [1e6f32];
        s.apply(&mut r, &[false]);
        assert!(r[0] <= 5.0);
        assert!(RewardScale::new(1, 1.5, 5.0).is_err());
        assert!(RewardScale::new(1, 0.9, 0.0).is_err());
        assert!(RewardScale::new(1, 0.9, f32::NAN).is_err());
    }
}
