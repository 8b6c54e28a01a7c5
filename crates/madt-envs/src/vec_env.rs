//! [`VecEnv`]: a batch of environments stepped on a thread pool, with auto-reset.

use rayon::prelude::*;

use crate::seed::derive_seed;
use crate::{
    Actions, EnvError, EnvSpec, MultiAgentEnv, Result, StepBuffers, check_continuous_actions,
    check_discrete_actions,
};

struct Slot<E> {
    env: E,
    out: StepBuffers,
    terminal: StepBuffers,
    ended: bool,
    episodes: u64,
}

/// A batch of environments of one spec, stepped in parallel, each reset automatically when
/// its episode ends.
///
/// Auto-reset follows Gymnasium's *same-step* convention: after a step that ends an episode,
/// [`buffers`](Self::buffers) holds that step's reward, violations, end flags and info, but
/// the first observation, state and masks of the next episode; the final observation and state
/// (needed to bootstrap truncated episodes) are in [`terminal`](Self::terminal).
///
/// Episode `k` of environment `i` is reset with `derive_seed(seed, i, k)`: results do not
/// depend on the number of threads or on scheduling.
pub struct VecEnv<E: MultiAgentEnv> {
    slots: Vec<Slot<E>>,
    spec: EnvSpec,
    seed: u64,
    pool: Option<rayon::ThreadPool>,
    started: bool,
}

impl<E: MultiAgentEnv> VecEnv<E> {
    /// A batch stepped on as many threads as there are environments or cores, whichever is
    /// fewer.
    pub fn on_cores(envs: Vec<E>, seed: u64) -> Result<Self> {
        let threads = envs
            .len()
            .min(std::thread::available_parallelism().map_or(1, |n| n.get()))
            .max(1);
        Self::new(envs, seed, threads)
    }

    /// A batch stepped on `threads` threads (`1`: inline on the calling thread, no pool).
    pub fn new(envs: Vec<E>, seed: u64, threads: usize) -> Result<Self> {
        let spec = envs
            .first()
            .ok_or_else(|| EnvError::InvalidVecEnv("no environments".into()))?
            .spec()
            .clone();
        spec.validate()?;
        if let Some(i) = envs.iter().position(|e| e.spec() != &spec) {
            return Err(EnvError::InvalidVecEnv(format!(
                "environment {i} has another spec than environment 0"
            )));
        }
        if threads == 0 {
            return Err(EnvError::InvalidVecEnv("threads must be >= 1".into()));
        }
        let pool = (threads > 1)
            .then(|| {
                rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .map_err(|e| EnvError::InvalidVecEnv(format!("cannot start threads: {e}")))
            })
            .transpose()?;
        let slots = envs
            .into_iter()
            .map(|env| Slot {
                env,
                out: StepBuffers::new(&spec),
                terminal: StepBuffers::new(&spec),
                ended: false,
                episodes: 0,
            })
            .collect();
        Ok(Self {
            slots,
            spec,
            seed,
            pool,
            started: false,
        })
    }

    /// The common spec.
    pub fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    /// Number of environments.
    pub fn len(&self) -> usize {
        self.slots.len()
    }

    /// Always `false`: a `VecEnv` holds at least one environment.
    pub fn is_empty(&self) -> bool {
        self.slots.is_empty()
    }

    /// Resets every environment to a fresh episode.
    pub fn reset(&mut self) -> Result<()> {
        let seed = self.seed;
        self.run(
            |i, slot, _| {
                slot.ended = false;
                let s = derive_seed(seed, i as u64, slot.episodes);
                slot.episodes += 1;
                slot.env.reset(s, &mut slot.out)
            },
            &[] as &[u8],
        )?;
        self.started = true;
        Ok(())
    }

    /// Steps every environment with its slice of `actions` (environment-major: environment
    /// `i` takes values `i * joint_action_len ..`), resetting the ones whose episode ends.
    /// Actions are checked (count, range, masks) for all environments first: on such an
    /// error no environment has moved. An error an environment raises later (in its own
    /// step or reset) leaves the others stepped: reset the batch before using it again.
    pub fn step(&mut self, actions: Actions<'_>) -> Result<()> {
        if !self.started {
            return Err(EnvError::NeedsReset);
        }
        let per_env = self.spec.joint_action_len();
        if actions.len() != per_env * self.slots.len() {
            return Err(EnvError::WrongActionCount {
                expected: per_env * self.slots.len(),
                got: actions.len(),
            });
        }
        // Validate every slice before stepping any env, so a bad action leaves the whole
        // batch untouched instead of half-stepped.
        for (i, slot) in self.slots.iter().enumerate() {
            let range = i * per_env..(i + 1) * per_env;
            match actions {
                Actions::Discrete(a) => check_discrete_actions(
                    &self.spec,
                    Actions::Discrete(&a[range]),
                    &slot.out.avail,
                ),
                Actions::Continuous(a) => {
                    check_continuous_actions(&self.spec, Actions::Continuous(&a[range]))
                }
            }?;
        }
        let seed = self.seed;
        let step_one = move |i: usize, slot: &mut Slot<E>, a: Actions<'_>| -> Result<()> {
            slot.env.step(a, &mut slot.out)?;
            slot.ended = slot.out.done();
            if slot.ended {
                std::mem::swap(&mut slot.out, &mut slot.terminal);
                let s = derive_seed(seed, i as u64, slot.episodes);
                slot.episodes += 1;
                slot.env.reset(s, &mut slot.out)?;
                slot.out.copy_outcome_from(&slot.terminal);
            }
            Ok(())
        };
        match actions {
            Actions::Discrete(a) => {
                self.run(move |i, s, a| step_one(i, s, Actions::Discrete(a)), a)
            }
            Actions::Continuous(a) => {
                self.run(move |i, s, a| step_one(i, s, Actions::Continuous(a)), a)
            }
        }
    }

    /// Output of environment `i` (see the type's docs for what it holds after an episode end).
    ///
    /// # Panics
    /// If `i >= len()`.
    pub fn buffers(&self, i: usize) -> &StepBuffers {
        &self.slots[i].out
    }

    /// If the last step ended environment `i`'s episode: the buffers as that step left them,
    /// with the final observation and state.
    ///
    /// # Panics
    /// If `i >= len()`.
    pub fn terminal(&self, i: usize) -> Option<&StepBuffers> {
        let slot = &self.slots[i];
        slot.ended.then_some(&slot.terminal)
    }

    /// Environment `i` itself (read-only: scripted policies look at its internal state).
    ///
    /// # Panics
    /// If `i >= len()`.
    pub fn env(&self, i: usize) -> &E {
        &self.slots[i].env
    }

    /// Episodes started so far by environment `i` (including the running one).
    pub fn episodes_started(&self, i: usize) -> u64 {
        self.slots[i].episodes
    }

    /// Runs `f(i, slot, actions_of_i)` for every slot, on the pool if there is one; the first
    /// error met is returned.
    fn run<T, F>(&mut self, f: F, actions: &[T]) -> Result<()>
    where
        T: Sync,
        F: Fn(usize, &mut Slot<E>, &[T]) -> Result<()> + Sync,
    {
        let per_env = if actions.is_empty() {
            0
        } else {
            actions.len() / self.slots.len()
        };
        let chunk = |i: usize| &actions[i * per_env..(i + 1) * per_env];
        match &self.pool {
            None => self
                .slots
                .iter_mut()
                .enumerate()
                .try_for_each(|(i, s)| f(i, s, chunk(i))),
            Some(pool) => {
                // One contiguous run of environments per thread: a step of one env takes
                // microseconds, so finer splitting would cost more than it balances.
                let per_thread = self.slots.len().div_ceil(pool.current_num_threads());
                let slots = &mut self.slots;
                pool.install(|| {
                    slots
                        .par_iter_mut()
                        .with_min_len(per_thread)
                        .enumerate()
                        .try_for_each(|(i, s)| f(i, s, chunk(i)))
                })
            }
        }
    }
}
