//! Safety-To-Go: `STG_t = V - sum_{k<t} c_k`, the budget left *before* acting at step `t`.
//!
//! One tracker, [`Stg`], serves both uses: online, a rollout calls [`Stg::update`] with each
//! step's violations; offline, [`relabel`] runs the very same tracker over a recorded
//! trajectory. The two therefore agree bit for bit (the authors' code computes them one step
//! apart).
//!
//! ```
//! use madt_safety::{relabel, SafetySpec, Stg};
//! let spec = SafetySpec::new([("unit_lost", 2.0)])?;
//! let violations = [0.0, 1.0, 0.0, 2.0]; // [T = 4, S = 1]
//!
//! let offline = relabel(&spec, &violations)?;
//! assert_eq!(offline.stg(), &[2.0, 2.0, 1.0, 1.0]);
//! assert_eq!(offline.episode_cost(), &[3.0]);
//!
//! let mut online = Stg::new(&spec);
//! for (t, c) in violations.chunks(1).enumerate() {
//!     assert_eq!(online.remaining(), offline.at(t));
//!     online.update(c)?;
//! }
//! assert!(online.exceeded(0));
//! # Ok::<(), madt_safety::SafetyError>(())
//! ```

use crate::{Result, SafetySpec};

/// Online STG tracker for one episode: accumulated violation `v_t` and `STG_t = V - v_t` per kind.
///
/// Costs accumulate in `f64` so that long episodes do not drift; [`remaining`](Self::remaining)
/// is the `f32` value models consume. No allocation after construction.
#[derive(Debug, Clone)]
pub struct Stg {
    spec: SafetySpec,
    cumulative: Vec<f64>,
    remaining: Vec<f32>,
    steps: usize,
}

impl Stg {
    /// A tracker at the start of an episode: `STG_0 = V`.
    pub fn new(spec: &SafetySpec) -> Self {
        Self {
            spec: spec.clone(),
            cumulative: vec![0.0; spec.len()],
            remaining: spec.limits().to_vec(),
            steps: 0,
        }
    }

    /// Back to the start of an episode.
    pub fn reset(&mut self) {
        self.cumulative.fill(0.0);
        self.remaining.copy_from_slice(self.spec.limits());
        self.steps = 0;
    }

    /// Records the violations `c_t` of the step just taken (one value per kind, finite, `>= 0`).
    /// On error the tracker is unchanged.
    pub fn update(&mut self, violation: &[f32]) -> Result<()> {
        self.spec.check_violation(violation, self.steps)?;
        for (((cum, rem), c), v) in self
            .cumulative
            .iter_mut()
            .zip(&mut self.remaining)
            .zip(violation)
            .zip(self.spec.limits())
        {
            *cum += f64::from(*c);
            *rem = (f64::from(*v) - *cum) as f32;
        }
        self.steps += 1;
        Ok(())
    }

    /// `STG_t` per kind: the budget left before acting at the current step. Negative once a
    /// limit has been exceeded (the model sees how far over budget it is).
    pub fn remaining(&self) -> &[f32] {
        &self.remaining
    }

    /// `STG_t / V` per kind, written into `out` (length `S`).
    pub fn normalised_into(&self, out: &mut [f32]) {
        self.spec.normalise(&self.remaining, out);
    }

    /// Accumulated violation `v_t = sum_{k<t} c_k` per kind: the episode cost so far.
    pub fn cumulative(&self) -> &[f64] {
        &self.cumulative
    }

    /// Whether the episode cost of kind `s` is over its limit (`v_t > V_s`).
    ///
    /// # Panics
    /// If `s >= S`.
    pub fn exceeded(&self, s: usize) -> bool {
        self.cumulative[s] > f64::from(self.spec.limits()[s])
    }

    /// Whether any kind is over its limit.
    pub fn any_exceeded(&self) -> bool {
        (0..self.spec.len()).any(|s| self.exceeded(s))
    }

    /// Steps recorded since the start of the episode.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// The spec this tracker follows.
    pub fn spec(&self) -> &SafetySpec {
        &self.spec
    }
}

/// The STG sequence of a whole trajectory, as [`relabel`] computes it.
#[derive(Debug, Clone, PartialEq)]
pub struct StgSequence {
    kinds: usize,
    stg: Vec<f32>,
    episode_cost: Vec<f64>,
    exceeded: Vec<bool>,
}

impl StgSequence {
    /// Number of steps `T`.
    pub fn len(&self) -> usize {
        self.stg.len() / self.kinds
    }

    /// Whether the trajectory has no step.
    pub fn is_empty(&self) -> bool {
        self.stg.is_empty()
    }

    /// `STG_t` for every step, flat `[T, S]` row-major.
    pub fn stg(&self) -> &[f32] {
        &self.stg
    }

    /// `STG_t` of step `t` (length `S`).
    ///
    /// # Panics
    /// If `t >= T`.
    pub fn at(&self, t: usize) -> &[f32] {
        &self.stg[t * self.kinds..(t + 1) * self.kinds]
    }

    /// The whole trajectory's cost per kind, `sum_t c_t`.
    pub fn episode_cost(&self) -> &[f64] {
        &self.episode_cost
    }

    /// Whether the trajectory ended over the limit, per kind.
    pub fn exceeded(&self) -> &[bool] {
        &self.exceeded
    }

    /// `STG_t / V` for every step, flat `[T, S]`.
    pub fn normalised(&self, spec: &SafetySpec) -> Vec<f32> {
        let mut out = vec![0.0; self.stg.len()];
        for (o, s) in out
            .chunks_exact_mut(self.kinds)
            .zip(self.stg.chunks_exact(self.kinds))
        {
            spec.normalise(s, o);
        }
        out
    }
}

/// Offline relabelling: the STG of every step of a recorded trajectory.
///
/// `violations` is flat `[T, S]` row-major (`c_t` of step `t` at `t*S..(t+1)*S`). Row `t` of
/// the result is `STG_t = V - sum_{k<t} c_k`, computed by the same [`Stg`] tracker an online
/// rollout uses, so the two agree exactly.
pub fn relabel(spec: &SafetySpec, violations: &[f32]) -> Result<StgSequence> {
    let kinds = spec.len();
    if !violations.len().is_multiple_of(kinds) {
        return Err(crate::SafetyError::WrongLength {
            expected: violations.len().div_ceil(kinds) * kinds,
            kinds,
            got: violations.len(),
        });
    }
    let mut tracker = Stg::new(spec);
    let mut stg = Vec::with_capacity(violations.len());
    for c in violations.chunks_exact(kinds) {
        stg.extend_from_slice(tracker.remaining());
        tracker.update(c)?;
    }
    Ok(StgSequence {
        kinds,
        stg,
        episode_cost: tracker.cumulative().to_vec(),
        exceeded: (0..kinds).map(|s| tracker.exceeded(s)).collect(),
    })
}
