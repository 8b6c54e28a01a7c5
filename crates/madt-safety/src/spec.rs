//! [`SafetySpec`]: the named safety kinds of a task and their limits `V_s`.

use serde::{Deserialize, Serialize};

use crate::{Result, SafetyError};

/// One safety kind: a name (as the environment's `EnvSpec` lists it) and its episode limit `V_s`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SafetyKind {
    /// Name of the kind, e.g. `unit_lost` or `velocity`.
    pub name: String,
    /// Largest allowed episode cost of this kind, `V_s > 0`.
    pub limit: f32,
}

/// The safety kinds of a task, each with its limit `V_s`.
///
/// Validated on construction: at least one kind, unique non-empty names, every limit finite
/// and `> 0`. Deserialising goes through the same checks.
///
/// ```
/// use madt_safety::SafetySpec;
/// let spec = SafetySpec::new([("unit_lost", 2.0), ("dangerous_area", 10.0)])?;
/// assert_eq!(spec.len(), 2);
/// assert_eq!(spec.limits(), &[2.0, 10.0]);
/// assert_eq!(spec.index_of("dangerous_area"), Some(1));
/// assert!(SafetySpec::new([("unit_lost", 0.0)]).is_err());
/// # Ok::<(), madt_safety::SafetyError>(())
/// ```
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SafetySpec {
    kinds: Vec<SafetyKind>,
    #[serde(skip)]
    limits: Vec<f32>,
}

impl SafetySpec {
    /// Builds a spec from `(name, limit)` pairs.
    pub fn new<N: Into<String>>(kinds: impl IntoIterator<Item = (N, f32)>) -> Result<Self> {
        Self::from_kinds(
            kinds
                .into_iter()
                .map(|(name, limit)| SafetyKind {
                    name: name.into(),
                    limit,
                })
                .collect(),
        )
    }

    /// Builds a spec from [`SafetyKind`]s.
    pub fn from_kinds(kinds: Vec<SafetyKind>) -> Result<Self> {
        if kinds.is_empty() {
            return Err(SafetyError::EmptySpec);
        }
        for (index, kind) in kinds.iter().enumerate() {
            if kind.name.is_empty() {
                return Err(SafetyError::EmptyName { index });
            }
            if !(kind.limit.is_finite() && kind.limit > 0.0) {
                return Err(SafetyError::InvalidLimit {
                    kind: kind.name.clone(),
                    limit: kind.limit,
                });
            }
            if kinds[..index].iter().any(|k| k.name == kind.name) {
                return Err(SafetyError::DuplicateKind(kind.name.clone()));
            }
        }
        let limits = kinds.iter().map(|k| k.limit).collect();
        Ok(Self { kinds, limits })
    }

    /// Number of safety kinds `S`.
    pub fn len(&self) -> usize {
        self.kinds.len()
    }

    /// Always `false`: a spec has at least one kind. Present for API symmetry with `len`.
    pub fn is_empty(&self) -> bool {
        self.kinds.is_empty()
    }

    /// The kinds, in order.
    pub fn kinds(&self) -> &[SafetyKind] {
        &self.kinds
    }

    /// The limits `V_s`, in kind order.
    pub fn limits(&self) -> &[f32] {
        &self.limits
    }

    /// Names of the kinds, in order.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.kinds.iter().map(|k| k.name.as_str())
    }

    /// Position of the kind called `name`.
    pub fn index_of(&self, name: &str) -> Option<usize> {
        self.kinds.iter().position(|k| k.name == name)
    }

    /// The same spec with the limit of kind `name` replaced (e.g. to evaluate a checkpoint
    /// under a tighter budget than it was trained with).
    pub fn with_limit(&self, name: &str, limit: f32) -> Result<Self> {
        let index = self
            .index_of(name)
            .ok_or_else(|| SafetyError::UnknownKind(name.to_owned()))?;
        let mut kinds = self.kinds.clone();
        kinds[index].limit = limit;
        Self::from_kinds(kinds)
    }

    /// Checks a violation vector of one step: length `S`, every entry finite and `>= 0`.
    pub fn check_violation(&self, violation: &[f32], step: usize) -> Result<()> {
        if violation.len() != self.len() {
            return Err(SafetyError::WrongLength {
                expected: self.len(),
                kinds: self.len(),
                got: violation.len(),
            });
        }
        match violation.iter().position(|v| !(v.is_finite() && *v >= 0.0)) {
            Some(s) => Err(SafetyError::InvalidViolation {
                kind: self.kinds[s].name.clone(),
                step,
                value: violation[s],
            }),
            None => Ok(()),
        }
    }

    /// `STG / V` per kind: the normalised budget left, 1 at the start of an episode.
    pub fn normalise(&self, stg: &[f32], out: &mut [f32]) {
        for ((o, s), v) in out.iter_mut().zip(stg).zip(&self.limits) {
            *o = s / v;
        }
    }

    /// Inverse of [`normalise`](Self::normalise): `STG = normalised * V` per kind.
    pub fn denormalise(&self, normalised: &[f32], out: &mut [f32]) {
        for ((o, n), v) in out.iter_mut().zip(normalised).zip(&self.limits) {
            *o = n * v;
        }
    }
}

impl<'de> Deserialize<'de> for SafetySpec {
    fn deserialize<D: serde::Deserializer<'de>>(
        deserializer: D,
    ) -> std::result::Result<Self, D::Error> {
        #[derive(Deserialize)]
        struct Raw {
            kinds: Vec<SafetyKind>,
        }
        let raw = Raw::deserialize(deserializer)?;
        Self::from_kinds(raw.kinds).map_err(serde::de::Error::custom)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rejects_bad_specs() {
        let none: [(&str, f32); 0] = [];
        assert!(matches!(SafetySpec::new(none), Err(SafetyError::EmptySpec)));
        for bad in [0.0, -1.0, f32::NAN, f32::INFINITY] {
            assert!(matches!(
                SafetySpec::new([("a", bad)]),
                Err(SafetyError::InvalidLimit { .. })
            ));
        }
        assert!(matches!(
            SafetySpec::new([("a", 1.0), ("a", 2.0)]),
            Err(SafetyError::DuplicateKind(k)) if k == "a"
        ));
        assert!(matches!(
            SafetySpec::new([("", 1.0)]),
            Err(SafetyError::EmptyName { index: 0 })
        ));
    }

    #[test]
    fn checks_violations() {
        let spec = SafetySpec::new([("a", 1.0), ("b", 2.0)]).unwrap();
        assert!(spec.check_violation(&[0.0, 3.0], 0).is_ok());
        assert!(matches!(
            spec.check_violation(&[0.0], 4),
            Err(SafetyError::WrongLength {
                expected: 2,
                got: 1,
                ..
            })
        ));
        for bad in [-0.5, f32::NAN, f32::NEG_INFINITY, f32::INFINITY] {
            match spec.check_violation(&[0.0, bad], 7) {
                Err(SafetyError::InvalidViolation { kind, step, .. }) => {
                    assert_eq!((kind.as_str(), step), ("b", 7));
                }
                other => panic!("expected InvalidViolation, got {other:?}"),
            }
        }
    }

    #[test]
    fn serde_round_trip_validates() {
        let spec = SafetySpec::new([("unit_lost", 2.0)]).unwrap();
        let json = serde_json::to_string(&spec).unwrap();
        let back: SafetySpec = serde_json::from_str(&json).unwrap();
        assert_eq!(back, spec);
        let bad = r#"{"kinds":[{"name":"unit_lost","limit":-1.0}]}"#;
        assert!(serde_json::from_str::<SafetySpec>(bad).is_err());
    }

    #[test]
    fn with_limit_replaces_one_limit() {
        let spec = SafetySpec::new([("a", 1.0), ("b", 2.0)]).unwrap();
        assert_eq!(spec.with_limit("b", 0.5).unwrap().limits(), &[1.0, 0.5]);
        assert!(matches!(spec.with_limit("c", 0.5), Err(SafetyError::UnknownKind(k)) if k == "c"));
        assert!(spec.with_limit("a", 0.0).is_err());
    }
}
