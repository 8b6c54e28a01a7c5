//! The entropy bonus's coefficient: fixed, or raised whenever the policy's entropy falls
//! below a target.
//!
//! A fixed bonus is either too weak to stop a policy from collapsing onto one action per
//! state early (MAPPO on `smac:3m` lost its entropy within 60,000 steps at `0.05` and froze)
//! or strong enough to keep it from committing later. With a target, the coefficient follows
//! SAC's temperature rule on PPO's bonus, after each rollout:
//! `coef <- clamp(coef * exp(lr * (target - entropy)), floor, 1)`, the floor being the
//! configured coefficient (early on, while the policy is still near uniform, the rule would
//! otherwise shrink it towards zero).
//!
//! ```
//! use madt_ppo::EntropyCoefficient;
//! let mut c = EntropyCoefficient::new(0.05, Some(0.5), 0.5)?;
//! c.update(0.1); // below the target: raised
//! assert!(c.value() > 0.05);
//! c.update(2.0); // far above: back to the floor
//! assert_eq!(c.value(), 0.05);
//! # Ok::<(), madt_ppo::PpoError>(())
//! ```

use crate::{PpoError, Result};

/// The entropy coefficient and its rule (serialised with its current value, for a
/// checkpoint; read back through the same checks as [`EntropyCoefficient::new`]).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(try_from = "RawCoefficient")]
pub struct EntropyCoefficient {
    value: f64,
    floor: f64,
    target: Option<f64>,
    lr: f64,
}

#[derive(serde::Deserialize)]
struct RawCoefficient {
    value: f64,
    floor: f64,
    target: Option<f64>,
    lr: f64,
}

impl TryFrom<RawCoefficient> for EntropyCoefficient {
    type Error = PpoError;

    fn try_from(r: RawCoefficient) -> Result<Self> {
        let mut c = Self::new(r.floor, r.target, r.lr)?;
        if !(r.value.is_finite() && r.value >= c.floor && r.value <= 1.0) {
            return Err(PpoError::Input {
                name: "entropy coefficient",
                message: format!("the value {} is not in [{}, 1]", r.value, c.floor),
            });
        }
        c.value = r.value;
        Ok(c)
    }
}

impl EntropyCoefficient {
    /// Starts at `coef` (also the floor); `target` in nats, `None` for a fixed coefficient;
    /// `lr` the rule's rate.
    pub fn new(coef: f64, target: Option<f64>, lr: f64) -> Result<Self> {
        let bad = |message: String| PpoError::Input {
            name: "entropy coefficient",
            message,
        };
        if !(coef.is_finite() && (0.0..=1.0).contains(&coef)) {
            return Err(bad(format!(
                "the coefficient must be in [0, 1], got {coef}"
            )));
        }
        if target.is_some_and(|t| !(t.is_finite() && t > 0.0)) {
            return Err(bad(format!("the target must be > 0, got {target:?}")));
        }
        if !(lr.is_finite() && lr >= 0.0) {
            return Err(bad(format!("the rate must be >= 0, got {lr}")));
        }
        Ok(Self {
            value: coef,
            floor: coef,
            target,
            lr,
        })
    }

    /// The coefficient for the next update.
    pub fn value(&self) -> f64 {
        self.value
    }

    /// Applies the rule for a measured mean `entropy` (nats); no-op without a target.
    pub fn update(&mut self, entropy: f64) {
        if let Some(target) = self.target
            && entropy.is_finite()
        {
            self.value = (self.value * (self.lr * (target - entropy)).exp()).clamp(self.floor, 1.0);
            // From a floor of 0 the multiplicative rule could never rise.
            if self.value == 0.0 && entropy < target {
                self.value = 1e-4;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_saved_coefficient_reads_back_and_a_bad_one_is_refused() {
        let mut c = EntropyCoefficient::new(0.05, Some(0.5), 0.5).unwrap();
        c.update(0.1);
        let text = serde_json::to_string(&c).unwrap();
        assert_eq!(
            serde_json::from_str::<EntropyCoefficient>(&text).unwrap(),
            c
        );
        let below = text.replace(&format!("\"value\":{}", c.value), "\"value\":0.01");
        assert!(
            serde_json::from_str::<EntropyCoefficient>(&below).is_err(),
            "{below}"
        );
    }

    #[test]
    fn fixed_without_a_target() {
        let mut c = EntropyCoefficient::new(0.05, None, 0.5).unwrap();
        for h in [0.0, 0.1, 3.0] {
            c.update(h);
            assert_eq!(c.value(), 0.05);
        }
    }

    #[test]
    fn rises_below_the_target_and_falls_back_to_the_floor_above() {
        let mut c = EntropyCoefficient::new(0.05, Some(0.5), 0.5).unwrap();
        c.update(0.3);
        assert!((c.value() - 0.05 * (0.1f64).exp()).abs() < 1e-12);
        for _ in 0..200 {
            c.update(0.0);
        }
        assert_eq!(c.value(), 1.0, "capped at 1");
        for _ in 0..200 {
            c.update(1.5);
        }
        assert_eq!(c.value(), 0.05, "never below the configured coefficient");
        c.update(f64::NAN);
        assert_eq!(c.value(), 0.05, "a NaN measurement changes nothing");
    }

    #[test]
    fn a_zero_floor_can_still_rise() {
        let mut c = EntropyCoefficient::new(0.0, Some(0.5), 0.5).unwrap();
        c.update(0.1);
        assert!(c.value() > 0.0);
    }

    #[test]
    fn bad_settings_are_errors() {
        assert!(EntropyCoefficient::new(-0.1, None, 0.5).is_err());
        assert!(EntropyCoefficient::new(0.05, Some(0.0), 0.5).is_err());
        assert!(EntropyCoefficient::new(0.05, Some(f64::NAN), 0.5).is_err());
        assert!(EntropyCoefficient::new(0.05, Some(0.5), -1.0).is_err());
    }
}
