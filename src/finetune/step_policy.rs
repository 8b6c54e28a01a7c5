//! The policy at the training windows' last step, as the actor's loss reads it: a masked
//! categorical over discrete actions or a diagonal Gaussian over continuous ones, with the
//! log-probability of the actions taken, the entropy, the anchor's KL to a reference policy,
//! and the statistics a reference policy is kept as between its pass and the epochs.

use candle_core::{D, DType, Result, Tensor};
use madt_model::{gaussian_entropy, gaussian_kl, gaussian_log_prob};

/// One minibatch's policy at its windows' last step, agents in acting order.
pub(super) enum StepPolicy {
    /// `log_probs` `[B, N, A]` of every action (unavailable ones `-inf`); `taken` `[B, N]` u32.
    Categorical { log_probs: Tensor, taken: Tensor },
    /// `mean`, `log_std` `[B, N, dim]`; `taken` `[B, N, dim]`, the actions as drawn (before
    /// the clamp to the box), which the log-probability recorded while acting scored.
    Gaussian {
        mean: Tensor,
        log_std: Tensor,
        taken: Tensor,
    },
}

impl StepPolicy {
    /// The log-probability of each agent's action, `[B, N]`.
    pub(super) fn log_prob(&self) -> Result<Tensor> {
        match self {
            Self::Categorical { log_probs, taken } => {
                log_probs.gather(&taken.unsqueeze(2)?, 2)?.squeeze(2)
            }
            Self::Gaussian {
                mean,
                log_std,
                taken,
            } => gaussian_log_prob(mean, log_std, taken),
        }
    }

    /// The statistics that stand for this policy as a reference, `[B, N, W]`: the
    /// log-probabilities of every action, or the means and log-stds side by side.
    pub(super) fn reference_stats(&self) -> Result<Tensor> {
        match self {
            Self::Categorical { log_probs, .. } => Ok(log_probs.clone()),
            Self::Gaussian { mean, log_std, .. } => Tensor::cat(&[mean, log_std], D::Minus1),
        }
    }

    /// The mean entropy over windows and agents and, given a reference's
    /// [`reference_stats`](Self::reference_stats), the mean `KL(pi || pi_ref)`; scalars.
    /// Unavailable actions contribute 0 to both.
    pub(super) fn entropy_and_kl(
        &self,
        reference: Option<&Tensor>,
    ) -> Result<(Tensor, Option<Tensor>)> {
        match self {
            Self::Categorical { log_probs, .. } => {
                let finite = log_probs.ge(f32::MIN)?;
                let zero = log_probs.zeros_like()?;
                let safe = finite.where_cond(log_probs, &zero)?;
                let probs = safe.exp()?.broadcast_mul(&finite.to_dtype(DType::F32)?)?;
                let entropy = (&probs * &safe)?.sum(2)?.neg()?.mean_all()?;
                let kl = match reference {
                    Some(r) => {
                        let safe_ref = finite.where_cond(r, &zero)?;
                        Some((&probs * (&safe - &safe_ref)?)?.sum(2)?.mean_all()?)
                    }
                    None => None,
                };
                Ok((entropy, kl))
            }
            Self::Gaussian { mean, log_std, .. } => {
                let entropy = gaussian_entropy(log_std)?.mean_all()?;
                let kl = match reference {
                    Some(r) => {
                        let dim = mean.dim(D::Minus1)?;
                        let (mean_ref, log_std_ref) =
                            (r.narrow(2, 0, dim)?, r.narrow(2, dim, dim)?);
                        Some(gaussian_kl(mean, log_std, &mean_ref, &log_std_ref)?.mean_all()?)
                    }
                    None => None,
                };
                Ok((entropy, kl))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// A Gaussian policy's KL to its own statistics is 0, and its log-probability is the
    /// density of the drawn actions, not of anything clamped.
    #[test]
    fn a_gaussian_step_reads_its_drawn_actions_and_is_at_kl_zero_from_itself() {
        let dev = Device::Cpu;
        let mean = Tensor::new(&[[[0.2f32, -0.1], [0.0, 0.4]]], &dev).unwrap();
        let log_std = Tensor::new(&[[[-0.5f32, 0.0], [0.3, -1.0]]], &dev).unwrap();
        let drawn = Tensor::new(&[[[1.7f32, -0.3], [0.0, -2.5]]], &dev).unwrap();
        let policy = StepPolicy::Gaussian {
            mean: mean.clone(),
            log_std: log_std.clone(),
            taken: drawn.clone(),
        };
        let lp = policy.log_prob().unwrap();
        assert_eq!(lp.dims(), [1, 2]);
        let expected = gaussian_log_prob(&mean, &log_std, &drawn).unwrap();
        assert_eq!(
            lp.to_vec2::<f32>().unwrap(),
            expected.to_vec2::<f32>().unwrap()
        );
        let stats = policy.reference_stats().unwrap();
        assert_eq!(stats.dims(), [1, 2, 4]);
        let (entropy, kl) = policy.entropy_and_kl(Some(&stats)).unwrap();
        assert!(kl.unwrap().to_scalar::<f32>().unwrap().abs() < 1e-7);
        let h = gaussian_entropy(&log_std).unwrap().mean_all().unwrap();
        assert_eq!(
            entropy.to_scalar::<f32>().unwrap(),
            h.to_scalar::<f32>().unwrap()
        );
    }

    /// A categorical policy's masked actions add nothing to the entropy or the KL.
    #[test]
    fn masked_actions_add_nothing_to_entropy_or_kl() {
        let dev = Device::Cpu;
        let (ln_half, inf) = ((0.5f32).ln(), f32::NEG_INFINITY);
        let log_probs = Tensor::new(&[[[ln_half, ln_half, inf]]], &dev).unwrap();
        let reference = Tensor::new(&[[[(0.25f32).ln(), (0.75f32).ln(), inf]]], &dev).unwrap();
        let policy = StepPolicy::Categorical {
            log_probs,
            taken: Tensor::new(&[[1u32]], &dev).unwrap(),
        };
        assert_eq!(
            policy.log_prob().unwrap().to_vec2::<f32>().unwrap(),
            [[ln_half]]
        );
        let (entropy, kl) = policy.entropy_and_kl(Some(&reference)).unwrap();
        let entropy = entropy.to_scalar::<f32>().unwrap();
        assert!((entropy - 2f32.ln()).abs() < 1e-6, "{entropy}");
        // KL = 0.5 ln(0.5 / 0.25) + 0.5 ln(0.5 / 0.75).
        let expected = 0.5 * (2f32.ln() + (2.0f32 / 3.0).ln());
        let kl = kl.unwrap().to_scalar::<f32>().unwrap();
        assert!((kl - expected).abs() < 1e-6, "{kl} {expected}");
    }
}
