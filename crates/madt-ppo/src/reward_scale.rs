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
        self.apply_across(rewards, terminated, &crate::Alone);
    }

    /// [`apply`](Self::apply) to this process's share of a batch split across processes:
    /// the statistics take every process's returns, so that each divides by the same
    /// standard deviation.
    pub fn apply_across(
        &mut self,
        rewards: &mut [f32],
        terminated: &[bool],
        across: &dyn crate::Collective,
    ) {
        for ((ret, r), end) in self.returns.iter_mut().zip(rewards.iter()).zip(terminated) {
            let carried = if *end { 0.0 } else { self.gamma };
            *ret = *ret * carried + f64::from(*r);
        }
        self.scratch.clear();
        self.scratch.extend(self.returns.iter().map(|r| *r as f32));
        self.stats.update_across(&self.scratch, across);
        let std = self.stats.std();
        for r in rewards.iter_mut() {
            *r = ((f64::from(*r) / std) as f32).clamp(-self.clip, self.clip);
        }
    }

    /// The scale of environments `envs` alone (their running returns, the same statistics):
    /// what the process holding that share of a batch split across processes goes on from.
    pub fn slice(&self, envs: std::ops::Range<usize>) -> Result<Self> {
        let n = self.returns.len();
        if envs.start > envs.end || envs.end > n {
            return Err(PpoError::Input {
                name: "RewardScale",
                message: format!("environments {envs:?} of a scale of {n}"),
            });
        }
        let mut part = Self::new(envs.len(), self.gamma as f32, self.clip)?;
        (part.gamma, part.stats) = (self.gamma, self.stats.clone());
        part.returns = self.returns[envs].to_vec();
        Ok(part)
    }

    /// The scales of consecutive shares of one batch as the whole batch's, with the first
    /// share's statistics (the shares' agree but for the rounding of their sums).
    pub fn joined(parts: &[Self]) -> Result<Self> {
        let first = parts.first().ok_or_else(|| PpoError::Input {
            name: "RewardScale",
            message: "no shares to join".into(),
        })?;
        let of = |s: &Self| (s.gamma, s.clip, s.stats.moments().2);
        if let Some(p) = parts.iter().find(|p| of(p) != of(first)) {
            return Err(PpoError::Input {
                name: "RewardScale",
                message: format!(
                    "shares with statistics {:?} and {:?} are not one batch's",
                    first.stats, p.stats
                ),
            });
        }
        let mut whole = first.slice(0..0)?;
        whole.returns = parts.iter().flat_map(|p| p.returns.clone()).collect();
        Ok(whole)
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

    /// Shares of a scale, each applied with the other's returns gathered, go on as the whole
    /// scale does; joined, they are the whole one.
    #[test]
    fn shares_of_a_scale_go_on_as_the_whole() {
        use crate::collective::Beside;
        let mut whole = RewardScale::new(3, 0.9, 10.0).unwrap();
        whole.apply(&mut [1.0, 2.0, -1.0], &[false; 3]);
        let (mut first, mut second) = (whole.slice(0..1).unwrap(), whole.slice(1..3).unwrap());
        assert!(whole.slice(2..4).is_err());
        for t in 0..4 {
            let (rewards, ends) = ([0.5f32 * t as f32, 1.0, -2.0], [t == 2, false, t == 1]);
            let mut all = rewards;
            whole.apply(&mut all, &ends);
            let returns = |s: &RewardScale| s.returns.iter().map(|r| *r as f32).collect::<Vec<_>>();
            // Each share's returns after this step, as the whole scale has them.
            let after = returns(&whole);
            let mut a = [rewards[0]];
            let (mine, other) = after.split_at(1);
            first.apply_across(&mut a, &ends[..1], &Beside { mine, other });
            let mut b = [rewards[1], rewards[2]];
            let beside = Beside {
                mine: other,
                other: mine,
            };
            second.apply_across(&mut b, &ends[1..], &beside);
            for (got, want) in [a[0], b[0], b[1]].iter().zip(all) {
                assert!((got - want).abs() < 1e-6, "step {t}: {got} against {want}");
            }
        }
        let joined = RewardScale::joined(&[first, second]).unwrap();
        assert_eq!(joined.returns, whole.returns);
        let (j, w) = (joined.stats.moments(), whole.stats.moments());
        assert_eq!(j.2, w.2);
        assert!(
            (j.0 - w.0).abs() < 1e-9 && (j.1 - w.1).abs() < 1e-9,
            "{j:?} {w:?}"
        );
        let other = RewardScale::new(1, 0.9, 10.0).unwrap();
        assert!(RewardScale::joined(&[whole, other]).is_err());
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
