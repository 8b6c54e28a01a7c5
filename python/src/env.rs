//! `Env`: one environment, stepped on the calling thread.

use std::sync::Mutex;

use madt_envs::{EnvSpec, MultiAgentEnv, StepBuffers};
use numpy::{PyArray1, PyArray2, PyArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::env_error;
use crate::spec::{joint_actions, spec_dict};

/// One environment of any id `env_ids()` lists, with SMAC's numbering of episodes:
/// episode `k` after `reset(seed=s)` is reset with `derive_seed(s, 0, k)`, as environment 0
/// of a `VecEnv` seeded `s` and `so2-madt collect --envs 1 --seed s` number theirs.
///
/// Arrays it returns are copies the caller owns.
#[pyclass(module = "so2_madt._core")]
pub struct Env {
    spec: EnvSpec,
    inner: Mutex<Inner>,
}

struct Inner {
    env: Box<dyn MultiAgentEnv>,
    out: StepBuffers,
    seed: u64,
    episodes: u64,
}

impl Env {
    fn with<R>(&self, py: Python<'_>, f: impl FnOnce(&mut Inner) -> PyResult<R>) -> PyResult<R> {
        f(&mut *crate::lock(py, &self.inner)?)
    }
}

#[pymethods]
impl Env {
    /// `Env(env_id, seed=0)`: e.g. `Env("smac:2s3z", seed=1)`.
    #[new]
    #[pyo3(signature = (env_id, seed = 0))]
    fn new(env_id: &str, seed: u64) -> PyResult<Self> {
        let env = madt_envs::make_env(env_id).map_err(env_error)?;
        env.spec().validate().map_err(env_error)?;
        let out = StepBuffers::new(env.spec());
        Ok(Self {
            spec: env.spec().clone(),
            inner: Mutex::new(Inner {
                env,
                out,
                seed,
                episodes: 0,
            }),
        })
    }

    /// The spec (see `VecEnv.spec`).
    #[getter]
    fn spec<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        spec_dict(py, &self.spec)
    }

    /// Starts the next episode; `seed` restarts the numbering from episode 0 of that seed.
    /// `episode_seed` instead resets with exactly that seed, outside the numbering (episode
    /// `k` of environment `i` of a batch seeded `s` is `derive_seed(s, i, k)`). Returns the
    /// seed the episode was reset with.
    #[pyo3(signature = (seed = None, *, episode_seed = None))]
    fn reset(&self, py: Python<'_>, seed: Option<u64>, episode_seed: Option<u64>) -> PyResult<u64> {
        self.with(py, |i| {
            let s = match (seed, episode_seed) {
                (Some(_), Some(_)) => {
                    return Err(pyo3::exceptions::PyValueError::new_err(
                        "reset takes seed or episode_seed, not both",
                    ));
                }
                (_, Some(s)) => s,
                (Some(seed), None) => {
                    i.seed = seed;
                    i.episodes = 0;
                    madt_envs::seed::derive_seed(seed, 0, 0)
                }
                (None, None) => madt_envs::seed::derive_seed(i.seed, 0, i.episodes),
            };
            i.env.reset(s, &mut i.out).map_err(env_error)?;
            if episode_seed.is_none() {
                i.episodes += 1;
            }
            Ok(s)
        })
    }

    /// Applies a joint action: one index per agent (discrete) or every agent's vector
    /// concatenated (continuous). Returns `(reward, terminated, truncated)`.
    fn step(&self, actions: &Bound<'_, PyAny>) -> PyResult<(f32, bool, bool)> {
        let py = actions.py();
        // Converted before locking: the conversion may run Python code.
        let actions = joint_actions(&self.spec, actions)?;
        self.with(py, |i| {
            i.env
                .step(actions.as_actions(), &mut i.out)
                .map_err(env_error)?;
            Ok((i.out.reward, i.out.terminated, i.out.truncated))
        })
    }

    /// Every agent's observation, `[n_agents, obs_dim]` (rows zero-padded past an agent's
    /// own size).
    fn obs<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f32>>> {
        self.with(py, |i| {
            let shape = [i.env.spec().n_agents(), i.env.spec().obs_dim()];
            PyArray1::from_slice(py, &i.out.obs).reshape(shape)
        })
    }

    /// Agent `agent`'s observation, its own size.
    fn obs_agent<'py>(&self, py: Python<'py>, agent: usize) -> PyResult<Bound<'py, PyArray1<f32>>> {
        self.with(py, |i| {
            let dims = &i.env.spec().obs_dims;
            check_agent(agent, dims.len())?;
            Ok(PyArray1::from_slice(
                py,
                &i.out.obs_of(agent)[..dims[agent]],
            ))
        })
    }

    /// The global state, `[state_dim]`.
    fn state<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray1<f32>>> {
        self.with(py, |i| Ok(PyArray1::from_slice(py, &i.out.state)))
    }

    /// Action masks, `[n_agents, n_actions]` as `int8` (1: available), as Gymnasium's masked
    /// `Discrete.sample` takes them; `[n_agents, 0]` for continuous actions.
    fn avail<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<i8>>> {
        self.with(py, |i| {
            let n = i.env.spec().n_agents();
            let masks: Vec<i8> = i.out.avail.iter().map(|&a| a as i8).collect();
            let per_agent = masks.len() / n.max(1);
            PyArray1::from_vec(py, masks).reshape([n, per_agent])
        })
    }

    /// The last step's violations per safety kind, `[n_safety]`.
    fn violations<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray1<f32>>> {
        self.with(py, |i| Ok(PyArray1::from_slice(py, &i.out.violations)))
    }

    /// `{"episode_step", "episode_return", "episode_cost" (per kind), "battle_won",
    /// "dead_allies", "dead_enemies"}` as the last step left them.
    fn info<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        self.with(py, |i| {
            let info = &i.out.info;
            let d = PyDict::new(py);
            d.set_item("episode_step", info.episode_step)?;
            d.set_item("episode_return", info.episode_return)?;
            d.set_item("episode_cost", &info.episode_cost)?;
            d.set_item("battle_won", info.battle_won)?;
            d.set_item("dead_allies", info.dead_allies)?;
            d.set_item("dead_enemies", info.dead_enemies)?;
            Ok(d)
        })
    }

    /// Episodes started since the last seeded reset.
    #[getter]
    fn episodes(&self, py: Python<'_>) -> PyResult<u64> {
        self.with(py, |i| Ok(i.episodes))
    }
}

pub fn check_agent(agent: usize, n: usize) -> PyResult<()> {
    if agent >= n {
        return Err(pyo3::exceptions::PyIndexError::new_err(format!(
            "agent {agent} of {n}"
        )));
    }
    Ok(())
}
