//! Global observations: every agent observes the environment's global state instead of its
//! own partial view, the convention of MaMuJoCo codebases' `agent_obsk = None` (MAPPO's,
//! HARL's and MACPO's: each agent gets the single-agent observation, which is this crate's
//! MaMuJoCo state) and of MAT-style learners. Actions, masks, rewards, costs and ends are the
//! wrapped environment's.
//!
//! The registry builds it for any id with the suffix [`GLOBAL_SUFFIX`]:
//!
//! ```
//! let env = madt_envs::make_env("smac:3m:global")?;
//! let spec = env.spec();
//! assert_eq!(spec.id, "smac:3m:global");
//! assert!(spec.obs_dims.iter().all(|&d| d == spec.state_dim));
//! # Ok::<(), madt_envs::EnvError>(())
//! ```

use crate::{Actions, EnvSpec, MultiAgentEnv, Result, StepBuffers};

/// The id suffix that gives an environment global observations (`mamujoco:Ant-4x2:global`).
pub const GLOBAL_SUFFIX: &str = ":global";

/// `E` with every agent observing the global state.
pub struct GlobalObservation<E> {
    inner: E,
    spec: EnvSpec,
    /// The wrapped environment's own buffers, copied out after each call.
    buffers: StepBuffers,
}

impl<E: MultiAgentEnv> GlobalObservation<E> {
    /// Wraps `inner`; the id gains [`GLOBAL_SUFFIX`].
    pub fn new(inner: E) -> Self {
        let own = inner.spec();
        let spec = EnvSpec {
            id: format!("{}{GLOBAL_SUFFIX}", own.id),
            obs_dims: vec![own.state_dim; own.n_agents()],
            ..own.clone()
        };
        let buffers = StepBuffers::new(own);
        Self {
            inner,
            spec,
            buffers,
        }
    }

    /// The wrapped environment.
    pub fn inner(&self) -> &E {
        &self.inner
    }

    /// Everything but the observations as the wrapped env wrote it; each agent's observation
    /// the state. Allocates nothing.
    fn copy_out(&self, out: &mut StepBuffers) {
        let b = &self.buffers;
        let d = self.spec.state_dim;
        for row in out.obs.chunks_exact_mut(d) {
            row.copy_from_slice(&b.state);
        }
        out.state.copy_from_slice(&b.state);
        out.avail.copy_from_slice(&b.avail);
        out.copy_outcome_from(b);
    }
}

impl<E: MultiAgentEnv> MultiAgentEnv for GlobalObservation<E> {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64, out: &mut StepBuffers) -> Result<()> {
        out.check(&self.spec)?;
        self.inner.reset(seed, &mut self.buffers)?;
        self.copy_out(out);
        Ok(())
    }

    fn step(&mut self, actions: Actions<'_>, out: &mut StepBuffers) -> Result<()> {
        out.check(&self.spec)?;
        self.inner.step(actions, &mut self.buffers)?;
        self.copy_out(out);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::smac::SmacEnv;

    /// The wrapper is the wrapped env with the state for every observation: same state,
    /// masks, rewards, costs and ends, step for step, and `check_env` holds.
    #[test]
    fn it_is_the_wrapped_env_seen_through_the_state() {
        let mut plain = SmacEnv::from_id("smac:3m").unwrap();
        let mut global = GlobalObservation::new(SmacEnv::from_id("smac:3m").unwrap());
        let mut checked = GlobalObservation::new(SmacEnv::from_id("smac:3m").unwrap());
        crate::check_env(&mut checked, 3, 7).unwrap();
        let (mut a, mut b) = (
            StepBuffers::new(plain.spec()),
            StepBuffers::new(global.spec()),
        );
        plain.reset(11, &mut a).unwrap();
        global.reset(11, &mut b).unwrap();
        let mut rng = crate::seed::SplitMix64::new(3);
        let mut actions = vec![0u32; 3];
        for _ in 0..200 {
            for row in b.obs.chunks_exact(global.spec().state_dim) {
                assert_eq!(row, a.state.as_slice());
            }
            assert_eq!(
                (&a.state, &a.avail, a.reward, &a.violations, &a.info),
                (&b.state, &b.avail, b.reward, &b.violations, &b.info)
            );
            assert_eq!((a.terminated, a.truncated), (b.terminated, b.truncated));
            if a.done() {
                break;
            }
            crate::random_valid_actions(&a.avail, 9, &mut rng, &mut actions);
            plain.step(Actions::Discrete(&actions), &mut a).unwrap();
            global.step(Actions::Discrete(&actions), &mut b).unwrap();
        }
        // Buffers of the wrapped env's shapes are refused.
        assert!(global.reset(0, &mut a).is_err());
    }
}
