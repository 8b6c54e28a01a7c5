//! [`VecEnv`]: a batch of environments stepped on a thread pool, with auto-reset, and
//! [`VecEnvState`]: where its episodes stand, for a learner's checkpoint.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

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
    /// The running episode's joint actions so far (with [`VecEnv::keep_journal`]).
    journal: Journal,
}

/// One environment's running episode: the joint actions taken in it, in order.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Journal {
    /// Discrete joint actions, `n_agents` per step.
    pub discrete: Vec<u32>,
    /// Continuous joint actions, `joint_action_len` per step.
    pub continuous: Vec<f32>,
}

impl Journal {
    fn clear(&mut self) {
        self.discrete.clear();
        self.continuous.clear();
    }

    fn record(&mut self, actions: Actions<'_>) {
        match actions {
            Actions::Discrete(a) => self.discrete.extend_from_slice(a),
            Actions::Continuous(a) => self.continuous.extend_from_slice(a),
        }
    }
}

/// Where every environment of a [`VecEnv`] stands: the index of its running episode, the
/// actions taken in it, and a fingerprint of the observations, state and masks they led to.
///
/// Environments are deterministic given their episode seed and actions, so
/// [`VecEnv::restore`] brings a fresh batch of the same environments and seed back to this
/// point by replaying the running episodes: a learner's checkpoint carries environments whose
/// own state it cannot save (a user's [`MultiAgentEnv`], a physics engine) this way. The
/// fingerprint catches an environment that does not replay to where it was.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VecEnvState {
    /// The batch's seed.
    pub seed: u64,
    /// Per environment: the running episode's index (reset with `derive_seed(seed, i, k)`).
    pub episodes: Vec<u64>,
    /// Per environment: the running episode's actions.
    pub journals: Vec<Journal>,
    /// Per environment: [`fingerprint`] of the buffers after the last action.
    pub fingerprints: Vec<u64>,
}

impl VecEnvState {
    /// Environments `envs` of the state: what a batch [`numbered_from`](VecEnv::numbered_from)
    /// `envs.start` restores.
    pub fn slice(&self, envs: std::ops::Range<usize>) -> Result<Self> {
        let n = self.episodes.len();
        if envs.start > envs.end || envs.end > n {
            return Err(EnvError::InvalidVecEnv(format!(
                "environments {envs:?} of a state of {n}"
            )));
        }
        Ok(Self {
            seed: self.seed,
            episodes: self.episodes[envs.clone()].to_vec(),
            journals: self.journals[envs.clone()].to_vec(),
            fingerprints: self.fingerprints[envs].to_vec(),
        })
    }

    /// The states of consecutive shares of one batch (of one seed) as the whole batch's.
    pub fn joined(parts: &[Self]) -> Result<Self> {
        let seed = parts.first().map_or(0, |p| p.seed);
        if let Some(p) = parts.iter().find(|p| p.seed != seed) {
            return Err(EnvError::InvalidVecEnv(format!(
                "shares of seeds {seed} and {} are not one batch",
                p.seed
            )));
        }
        Ok(Self {
            seed,
            episodes: parts.iter().flat_map(|p| p.episodes.clone()).collect(),
            journals: parts.iter().flat_map(|p| p.journals.clone()).collect(),
            fingerprints: parts.iter().flat_map(|p| p.fingerprints.clone()).collect(),
        })
    }
}

/// FNV-1a over the observations, state and masks of `b`: what the next step starts from.
pub fn fingerprint(b: &StepBuffers) -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    let mut eat = |bytes: &[u8]| {
        for byte in bytes {
            h = (h ^ u64::from(*byte)).wrapping_mul(0x0100_0000_01b3);
        }
    };
    for v in b.obs.iter().chain(&b.state) {
        eat(&v.to_bits().to_le_bytes());
    }
    eat(&b.avail);
    h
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
/// depend on the number of threads or on scheduling. A batch split across processes numbers
/// its environments from where its share starts ([`numbered_from`](Self::numbered_from)).
pub struct VecEnv<E: MultiAgentEnv> {
    slots: Vec<Slot<E>>,
    spec: EnvSpec,
    seed: u64,
    /// The number of environment 0 in its seeds.
    first: u64,
    pool: Option<rayon::ThreadPool>,
    started: bool,
    journal: bool,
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
                journal: Journal::default(),
            })
            .collect();
        Ok(Self {
            slots,
            spec,
            seed,
            first: 0,
            pool,
            started: false,
            journal: false,
        })
    }

    /// The batch as environments `first..first + len` of a larger one of the same seed: its
    /// environment `i` plays the episodes of that batch's `first + i` (seeds
    /// `derive_seed(seed, first + i, k)`). A batch split across processes, each with its
    /// share, plays the episodes of the whole one. Set before the first reset.
    pub fn numbered_from(mut self, first: usize) -> Self {
        self.first = first as u64;
        self
    }

    /// Records each running episode's actions from the next reset on (the batch must be reset
    /// before it steps again), so that [`state`](Self::state) can be taken.
    pub fn keep_journal(&mut self) {
        self.journal = true;
        self.started = false;
    }

    /// Where the episodes stand (see [`VecEnvState`]); needs [`keep_journal`](Self::keep_journal)
    /// and a reset since.
    pub fn state(&self) -> Result<VecEnvState> {
        if !(self.journal && self.started) {
            return Err(EnvError::InvalidVecEnv(
                "the state of a batch needs keep_journal() and a reset after it".into(),
            ));
        }
        Ok(VecEnvState {
            seed: self.seed,
            episodes: self.slots.iter().map(|s| s.episodes - 1).collect(),
            journals: self.slots.iter().map(|s| s.journal.clone()).collect(),
            fingerprints: self.slots.iter().map(|s| fingerprint(&s.out)).collect(),
        })
    }

    /// Brings every environment to where `state` says, by resetting it into its running
    /// episode and replaying that episode's actions; keeps the journal from there. The batch
    /// must be the one `state` was taken of (its environments and seed, any thread count).
    /// An environment that refuses a recorded action or ends its episode during the replay,
    /// or whose observations, state or masks differ from the recorded fingerprint
    /// afterwards, is an [`EnvError::Replay`]: the state is not this batch's, or the
    /// environment is not deterministic given its seed and actions.
    pub fn restore(&mut self, state: &VecEnvState) -> Result<()> {
        let e = self.slots.len();
        let lens = [
            state.episodes.len(),
            state.journals.len(),
            state.fingerprints.len(),
        ];
        if state.seed != self.seed || lens != [e; 3] {
            return Err(EnvError::InvalidVecEnv(format!(
                "a state with seed {} and (episodes, journals, fingerprints) for {lens:?} \
                 environments restored into {e} with seed {}",
                state.seed, self.seed
            )));
        }
        let per_step = self.spec.joint_action_len().max(1);
        let discrete = self.spec.n_actions().is_some();
        let (seed, first, spec) = (self.seed, self.first, &self.spec);
        self.started = false;
        let replay = |i: usize, slot: &mut Slot<E>| -> Result<()> {
            let journal = &state.journals[i];
            let fail = |message: String| EnvError::Replay { env: i, message };
            let (kind, values, other) = if discrete {
                ("discrete", journal.discrete.len(), journal.continuous.len())
            } else {
                (
                    "continuous",
                    journal.continuous.len(),
                    journal.discrete.len(),
                )
            };
            if other > 0 || !values.is_multiple_of(per_step) {
                return Err(fail(format!(
                    "the journal does not hold whole joint actions of {per_step} {kind} values"
                )));
            }
            let k = state.episodes[i];
            slot.env
                .reset(derive_seed(seed, first + i as u64, k), &mut slot.out)?;
            slot.episodes = k
                .checked_add(1)
                .ok_or_else(|| fail(format!("episode index {k} is out of range")))?;
            slot.ended = false;
            for t in 0..values / per_step {
                let steps = t * per_step..(t + 1) * per_step;
                let a = if discrete {
                    Actions::Discrete(&journal.discrete[steps])
                } else {
                    Actions::Continuous(&journal.continuous[steps])
                };
                if slot.out.done() {
                    return Err(fail(format!(
                        "the episode ended after {t} of {} steps",
                        values / per_step
                    )));
                }
                // Checked as `step` checks them: a user's env need not.
                let checked = match a {
                    Actions::Discrete(_) => check_discrete_actions(spec, a, &slot.out.avail),
                    Actions::Continuous(_) => check_continuous_actions(spec, a),
                };
                checked
                    .and_then(|()| slot.env.step(a, &mut slot.out))
                    .map_err(|e| fail(format!("step {t} of the replay: {e}")))?;
            }
            if slot.out.done() || fingerprint(&slot.out) != state.fingerprints[i] {
                return Err(fail(
                    "the replayed episode did not come back to the recorded observations, state \
                     and masks: the state is not this batch's, or the environment is not \
                     deterministic given its seed and actions"
                        .into(),
                ));
            }
            slot.journal = journal.clone();
            Ok(())
        };
        for (i, slot) in self.slots.iter_mut().enumerate() {
            replay(i, slot)?;
        }
        self.journal = true;
        self.started = true;
        Ok(())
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
        let (seed, first) = (self.seed, self.first);
        self.run(
            |i, slot, _| {
                slot.ended = false;
                slot.journal.clear();
                let s = derive_seed(seed, first + i as u64, slot.episodes);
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
        let (seed, first, journal) = (self.seed, self.first, self.journal);
        let step_one = move |i: usize, slot: &mut Slot<E>, a: Actions<'_>| -> Result<()> {
            slot.env.step(a, &mut slot.out)?;
            slot.ended = slot.out.done();
            if journal {
                slot.journal.record(a);
            }
            if slot.ended {
                slot.journal.clear();
                std::mem::swap(&mut slot.out, &mut slot.terminal);
                let s = derive_seed(seed, first + i as u64, slot.episodes);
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
