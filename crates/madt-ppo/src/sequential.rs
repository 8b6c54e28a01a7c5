//! HAPPO's sequential update (Kuba et al., 2022, "Trust Region Policy Optimisation in
//! Multi-Agent Reinforcement Learning"; HARL's `happo`): the agents' policies are updated one
//! after another in a random order each iteration, and agent `i_m`'s clipped surrogate weighs
//! the joint advantage by the ratio product of the agents updated before it,
//!
//! `M^{i_{1:m-1}}(s, a) = prod_{j < m} pi_new^{i_j}(a^{i_j} | o^{i_j}) / pi_old^{i_j}(a^{i_j} | o^{i_j})`,
//!
//! measured on the rollout's own actions after each of those agents' update and held fixed
//! (no gradient flows through it): `M * min(r A, clip(r) A)`, the per-term weights of
//! [`clipped_surrogate_grad`](crate::clipped_surrogate_grad).
//!
//! ```
//! use madt_ppo::{sequential_weights, update_order};
//! use rand::SeedableRng;
//!
//! let mut rng = rand::rngs::StdRng::seed_from_u64(0);
//! let order = update_order(3, &mut rng);
//! assert_eq!({ let mut o = order.clone(); o.sort(); o }, [0, 1, 2]);
//! // Two samples; the first agent's update doubled its first action's probability.
//! let mut weights = vec![1.0; 2];
//! sequential_weights(&mut weights, &[0.0, -1.0], &[-(2f32.ln()), -1.0]).unwrap();
//! assert!((weights[0] - 2.0).abs() < 1e-6 && (weights[1] - 1.0).abs() < 1e-6);
//! ```

use rand::seq::SliceRandom;

use crate::{PpoError, Result};

/// A uniformly random order of `n_agents` agents (HARL draws a fresh one each iteration).
pub fn update_order(n_agents: usize, rng: &mut dyn rand::RngCore) -> Vec<usize> {
    let mut order: Vec<usize> = (0..n_agents).collect();
    order.shuffle(rng);
    order
}

/// Folds one agent's update into the running weights: `weights[s] *= exp(new[s] - old[s])`,
/// `new` and `old` its log-probabilities of sample `s`'s action after and before its update
/// (the joint log-probability over a continuous action's dimensions: HARL's `prod`
/// aggregation). Computed in f64 so that a long product loses no more than one rounding per
/// factor.
///
/// # Shapes
/// - `weights`, `new_log_probs`, `old_log_probs`: `[samples]`
pub fn sequential_weights(
    weights: &mut [f32],
    new_log_probs: &[f32],
    old_log_probs: &[f32],
) -> Result<()> {
    if new_log_probs.len() != weights.len() || old_log_probs.len() != weights.len() {
        return Err(PpoError::Input {
            name: "sequential_weights",
            message: format!(
                "{} weights, {} new and {} old log-probabilities",
                weights.len(),
                new_log_probs.len(),
                old_log_probs.len()
            ),
        });
    }
    for ((w, new), old) in weights.iter_mut().zip(new_log_probs).zip(old_log_probs) {
        let product = (f64::from(*w) * (f64::from(*new) - f64::from(*old)).exp()) as f32;
        if !product.is_finite() {
            return Err(PpoError::Input {
                name: "sequential_weights",
                message: format!(
                    "the ratio product overflows ({} x exp({new} - {old})): a diverged update?",
                    *w
                ),
            });
        }
        *w = product;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;

    use super::*;

    /// Three agents' updates, worked by hand: agent 2 first (its ratio 1.5 on sample 0 and
    /// 0.5 on sample 1), then agent 0 (ratios 2 and 1), then agent 1, whose weights are
    /// `M = 1.5 * 2 = 3` and `0.5 * 1 = 0.5`.
    #[test]
    fn the_weights_are_the_ratio_products_of_the_agents_before() {
        let old = [-1.0f32, -2.0];
        let ratio_logs = |r: [f32; 2]| [old[0] + r[0].ln(), old[1] + r[1].ln()];
        let mut w = vec![1.0f32; 2];
        sequential_weights(&mut w, &ratio_logs([1.5, 0.5]), &old).unwrap();
        assert!(
            (w[0] - 1.5).abs() < 1e-6 && (w[1] - 0.5).abs() < 1e-6,
            "{w:?}"
        );
        sequential_weights(&mut w, &ratio_logs([2.0, 1.0]), &old).unwrap();
        assert!(
            (w[0] - 3.0).abs() < 1e-5 && (w[1] - 0.5).abs() < 1e-6,
            "{w:?}"
        );
    }

    #[test]
    fn mismatched_lengths_and_overflow_are_errors() {
        let mut w = vec![1.0f32; 2];
        assert!(sequential_weights(&mut w, &[0.0], &[0.0, 0.0]).is_err());
        let mut w = vec![f32::MAX; 1];
        assert!(sequential_weights(&mut w, &[10.0], &[0.0]).is_err());
    }

    #[test]
    fn every_order_is_drawn_and_the_draw_is_seeded() {
        let mut seen = std::collections::BTreeSet::new();
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        for _ in 0..200 {
            seen.insert(update_order(3, &mut rng));
        }
        assert_eq!(seen.len(), 6, "all 3! orders");
        let draw = |s| update_order(5, &mut rand::rngs::StdRng::seed_from_u64(s));
        assert_eq!(draw(7), draw(7));
    }
}
