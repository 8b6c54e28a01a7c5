//! Adaptive Lagrange multiplier for a cost constraint `J_c <= d`.
//!
//! Two update rules, chosen in [`MultiplierConfig`]:
//! - [`MultiplierRule::GradientAscent`]: projected gradient ascent on the constraint gap,
//!   `lambda <- max(0, lambda + lr * (J_c - d))` (MAPPO-L, PPO-Lagrangian).
//! - [`MultiplierRule::Pid`]: the PID Lagrangian of Stooke, Achiam & Abbeel (2020),
//!   `I <- max(0, I + e)`, `lambda = max(0, kp * e + ki * I + kd * max(0, J_c - J_c_prev))`
//!   with `e = J_c - d`; the proportional and derivative terms damp the oscillation of plain
//!   gradient ascent.
//!
//! ```
//! use madt_safety::{LagrangeMultiplier, MultiplierConfig};
//! let mut lambda = LagrangeMultiplier::new(MultiplierConfig::gradient_ascent(0.0, 0.5))?;
//! lambda.update(3.0, 1.0)?; // cost 3 over a bound of 1: lambda rises
//! assert_eq!(lambda.value(), 1.0);
//! lambda.update(0.0, 1.0)?; // under the bound: it falls, never below 0
//! lambda.update(0.0, 1.0)?;
//! assert_eq!(lambda.value(), 0.0);
//! # Ok::<(), madt_safety::SafetyError>(())
//! ```

use serde::{Deserialize, Serialize};

use crate::{Result, SafetyError};

/// How the multiplier follows the constraint gap.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "rule", rename_all = "snake_case")]
pub enum MultiplierRule {
    /// `lambda <- max(0, lambda + lr * (J_c - d))`.
    GradientAscent {
        /// Step size of the ascent.
        lr: f64,
    },
    /// PID Lagrangian.
    Pid {
        /// Proportional gain.
        kp: f64,
        /// Integral gain.
        ki: f64,
        /// Derivative gain (on cost increases only).
        kd: f64,
    },
}

/// Settings of a [`LagrangeMultiplier`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct MultiplierConfig {
    /// Value before the first update (`lambda_0`).
    pub init: f64,
    /// Upper bound on lambda, so one bad batch cannot blow the loss up.
    pub max: f64,
    /// The update rule.
    #[serde(flatten)]
    pub rule: MultiplierRule,
}

impl Default for MultiplierConfig {
    /// Gradient ascent from 0 with step 0.05, capped at 100.
    fn default() -> Self {
        Self::gradient_ascent(0.0, 0.05)
    }
}

impl MultiplierConfig {
    /// Projected gradient ascent from `init` with step `lr`, capped at 100.
    pub fn gradient_ascent(init: f64, lr: f64) -> Self {
        Self {
            init,
            max: 100.0,
            rule: MultiplierRule::GradientAscent { lr },
        }
    }

    /// PID Lagrangian from `init`, capped at 100.
    pub fn pid(init: f64, kp: f64, ki: f64, kd: f64) -> Self {
        Self {
            init,
            max: 100.0,
            rule: MultiplierRule::Pid { kp, ki, kd },
        }
    }

    /// Checks every setting is in range.
    pub fn validate(&self) -> Result<()> {
        let bad = |what: &str, v: f64| {
            Err(SafetyError::InvalidMultiplier(format!(
                "{what} must be finite and >= 0, got {v}"
            )))
        };
        if !(self.max.is_finite() && self.max >= 0.0) {
            return bad("max", self.max);
        }
        if !(self.init.is_finite() && (0.0..=self.max).contains(&self.init)) {
            return Err(SafetyError::InvalidMultiplier(format!(
                "init must lie in [0, max = {}], got {}",
                self.max, self.init
            )));
        }
        let gains: &[(&str, f64)] = match &self.rule {
            MultiplierRule::GradientAscent { lr } => &[("lr", *lr)],
            MultiplierRule::Pid { kp, ki, kd } => &[("kp", *kp), ("ki", *ki), ("kd", *kd)],
        };
        for (name, v) in gains {
            if !(v.is_finite() && *v >= 0.0) {
                return bad(name, *v);
            }
        }
        Ok(())
    }
}

/// A non-negative multiplier that rises while the measured cost exceeds its bound.
///
/// Serialisable (it is part of a training checkpoint); deserialising checks the settings and
/// state like [`LagrangeMultiplier::new`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "RawMultiplier")]
pub struct LagrangeMultiplier {
    config: MultiplierConfig,
    value: f64,
    integral: f64,
    previous_cost: Option<f64>,
}

#[derive(Deserialize)]
struct RawMultiplier {
    config: MultiplierConfig,
    value: f64,
    integral: f64,
    previous_cost: Option<f64>,
}

impl TryFrom<RawMultiplier> for LagrangeMultiplier {
    type Error = SafetyError;

    fn try_from(raw: RawMultiplier) -> Result<Self> {
        raw.config.validate()?;
        let finite = |v: f64| v.is_finite() && v >= 0.0;
        if !(finite(raw.value)
            && raw.value <= raw.config.max
            && finite(raw.integral)
            && raw.previous_cost.is_none_or(f64::is_finite))
        {
            return Err(SafetyError::InvalidMultiplier(
                "saved state out of range".into(),
            ));
        }
        Ok(Self {
            config: raw.config,
            value: raw.value,
            integral: raw.integral,
            previous_cost: raw.previous_cost,
        })
    }
}

impl LagrangeMultiplier {
    /// A multiplier at `config.init`.
    pub fn new(config: MultiplierConfig) -> Result<Self> {
        config.validate()?;
        // The PID integral starts where it reproduces `init`, so `init` means the same for both rules.
        let integral = match config.rule {
            MultiplierRule::Pid { ki, .. } if ki > 0.0 => config.init / ki,
            _ => 0.0,
        };
        Ok(Self {
            config,
            value: config.init,
            integral,
            previous_cost: None,
        })
    }

    /// Current lambda.
    pub fn value(&self) -> f64 {
        self.value
    }

    /// The settings.
    pub fn config(&self) -> &MultiplierConfig {
        &self.config
    }

    /// One update from a measured cost `J_c` (e.g. the mean episode cost of the last
    /// iteration) against the bound `d`. Returns the new lambda.
    ///
    /// The learners here pass both in units of the kind's budget ([`in_budget_units`]), so
    /// that one multiplier setting suits kinds whose costs differ by orders of magnitude.
    pub fn update(&mut self, cost: f64, bound: f64) -> Result<f64> {
        if !cost.is_finite() || !bound.is_finite() {
            return Err(SafetyError::InvalidMultiplier(format!(
                "cost and bound must be finite, got cost {cost}, bound {bound}"
            )));
        }
        let gap = cost - bound;
        let raw = match self.config.rule {
            MultiplierRule::GradientAscent { lr } => self.value + lr * gap,
            MultiplierRule::Pid { kp, ki, kd } => {
                self.integral = (self.integral + gap).max(0.0);
                let rise = self
                    .previous_cost
                    .map_or(0.0, |prev| (cost - prev).max(0.0));
                kp * gap + ki * self.integral + kd * rise
            }
        };
        self.previous_cost = Some(cost);
        self.value = raw.clamp(0.0, self.config.max);
        Ok(self.value)
    }
}

/// `cost` in units of `budget` (`cost / budget`; a zero budget: in units of the cost), the
/// scale every constraint's multiplier works in.
pub fn in_budget_units(cost: f64, budget: f64) -> f64 {
    if budget > 0.0 { cost / budget } else { cost }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gradient_ascent_rule_is_exact() {
        let mut m = LagrangeMultiplier::new(MultiplierConfig::gradient_ascent(0.78, 0.1)).unwrap();
        assert_eq!(m.value(), 0.78);
        let v = m.update(1.2, 0.2).unwrap();
        assert!((v - 0.88).abs() < 1e-12);
        let v = m.update(0.0, 0.2).unwrap();
        assert!((v - 0.86).abs() < 1e-12);
    }

    #[test]
    fn rises_over_the_bound_and_returns_to_zero_under_it() {
        for config in [
            MultiplierConfig::gradient_ascent(0.0, 0.1),
            MultiplierConfig::pid(0.0, 0.05, 0.1, 0.02),
        ] {
            let mut m = LagrangeMultiplier::new(config).unwrap();
            let mut last = m.value();
            for _ in 0..20 {
                let v = m.update(2.0, 1.0).unwrap();
                assert!(v >= last, "{config:?}: lambda fell while over budget");
                last = v;
            }
            assert!(last > 0.5, "{config:?}: lambda barely rose ({last})");
            for _ in 0..200 {
                m.update(0.2, 1.0).unwrap();
            }
            assert_eq!(m.value(), 0.0, "{config:?}: lambda did not return to 0");
        }
    }

    #[test]
    fn pid_terms() {
        // kp only: lambda tracks the positive gap.
        let mut p = LagrangeMultiplier::new(MultiplierConfig::pid(0.0, 2.0, 0.0, 0.0)).unwrap();
        assert_eq!(p.update(1.5, 1.0).unwrap(), 1.0);
        assert_eq!(p.update(0.5, 1.0).unwrap(), 0.0);
        // ki only: the projected integral of the gap.
        let mut i = LagrangeMultiplier::new(MultiplierConfig::pid(0.0, 0.0, 0.5, 0.0)).unwrap();
        i.update(3.0, 1.0).unwrap();
        assert_eq!(i.update(2.0, 1.0).unwrap(), 1.5);
        // kd only: reacts to cost increases, not decreases.
        let mut d = LagrangeMultiplier::new(MultiplierConfig::pid(0.0, 0.0, 0.0, 1.0)).unwrap();
        assert_eq!(d.update(1.0, 5.0).unwrap(), 0.0);
        assert_eq!(d.update(3.0, 5.0).unwrap(), 2.0);
        assert_eq!(d.update(2.0, 5.0).unwrap(), 0.0);
    }

    #[test]
    fn pid_init_is_honoured() {
        let m = LagrangeMultiplier::new(MultiplierConfig::pid(0.78, 0.0, 0.1, 0.0)).unwrap();
        assert_eq!(m.value(), 0.78);
        let mut m = m;
        // Zero gap keeps lambda where it started.
        assert!((m.update(1.0, 1.0).unwrap() - 0.78).abs() < 1e-12);
    }

    #[test]
    fn capped_at_max() {
        let mut cfg = MultiplierConfig::gradient_ascent(0.0, 10.0);
        cfg.max = 3.0;
        let mut m = LagrangeMultiplier::new(cfg).unwrap();
        assert_eq!(m.update(100.0, 0.0).unwrap(), 3.0);
    }

    #[test]
    fn rejects_bad_settings_and_costs() {
        assert!(LagrangeMultiplier::new(MultiplierConfig::gradient_ascent(-1.0, 0.1)).is_err());
        assert!(LagrangeMultiplier::new(MultiplierConfig::gradient_ascent(0.0, f64::NAN)).is_err());
        assert!(LagrangeMultiplier::new(MultiplierConfig::pid(0.0, -1.0, 0.0, 0.0)).is_err());
        let mut m = LagrangeMultiplier::new(MultiplierConfig::default()).unwrap();
        assert!(m.update(f64::NAN, 1.0).is_err());
        assert!(m.update(1.0, f64::INFINITY).is_err());
        assert_eq!(m.value(), 0.0);
    }

    #[test]
    fn state_serde_round_trip_is_validated() {
        let mut m = LagrangeMultiplier::new(MultiplierConfig::pid(0.1, 0.2, 0.3, 0.4)).unwrap();
        m.update(2.0, 1.0).unwrap();
        let json = serde_json::to_string(&m).unwrap();
        assert_eq!(
            serde_json::from_str::<LagrangeMultiplier>(&json).unwrap(),
            m
        );
        let bad = json.replace(&format!("\"value\":{}", m.value()), "\"value\":-3.0");
        assert!(
            serde_json::from_str::<LagrangeMultiplier>(&bad).is_err(),
            "{bad}"
        );
    }

    #[test]
    fn config_serde_round_trip() {
        let cfg = MultiplierConfig::pid(0.1, 0.2, 0.3, 0.4);
        let json = serde_json::to_string(&cfg).unwrap();
        assert!(json.contains("\"rule\":\"pid\""), "{json}");
        assert_eq!(
            serde_json::from_str::<MultiplierConfig>(&json).unwrap(),
            cfg
        );
    }
}
