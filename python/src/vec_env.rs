//! `VecEnv`: a batch of environments stepped on Rust threads, the GIL released meanwhile.

use std::sync::Mutex;

use madt_envs::{EnvSpec, MultiAgentEnv, StepBuffers};
use numpy::{PyArray, PyArrayMethods, ndarray::Dim};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::env_error;
use crate::spec::{joint_actions, spec_dict};

type Batch = madt_envs::VecEnv<Box<dyn MultiAgentEnv>>;

/// `num_envs` environments of one id, reset automatically when their episode ends (Gymnasium's
/// same-step autoreset: the step that ends an episode returns the next episode's first
/// observation and the final one in `infos["final_obs"]`). Episode `k` of environment `i` is
/// reset with `derive_seed(seed, i, k)`, so results do not depend on `threads`.
///
/// Every call returns fresh NumPy arrays, environment-major (`[num_envs, ...]`), written once
/// from the environments' buffers: no copy per agent, nothing shared with the next step.
#[pyclass(module = "so2_madt._core")]
pub struct VecEnv {
    spec: EnvSpec,
    num_envs: usize,
    inner: Mutex<Inner>,
}

struct Inner {
    env_id: String,
    threads: usize,
    batch: Batch,
}

fn batch(env_id: &str, num_envs: usize, seed: u64, threads: usize) -> PyResult<Batch> {
    let envs = (0..num_envs)
        .map(|_| madt_envs::make_env(env_id))
        .collect::<Result<Vec<_>, _>>()
        .map_err(env_error)?;
    madt_envs::VecEnv::new(envs, seed, threads).map_err(env_error)
}

#[pymethods]
impl VecEnv {
    /// `VecEnv(env_id, num_envs, seed=0, threads=None)`; `threads` defaults to the cores
    /// (at most `num_envs`), `1` steps them on the calling thread.
    #[new]
    #[pyo3(signature = (env_id, num_envs, seed = 0, threads = None))]
    fn new(env_id: &str, num_envs: usize, seed: u64, threads: Option<usize>) -> PyResult<Self> {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let threads = threads.unwrap_or_else(|| num_envs.min(cores).max(1));
        let batch = batch(env_id, num_envs, seed, threads)?;
        Ok(Self {
            spec: batch.spec().clone(),
            num_envs,
            inner: Mutex::new(Inner {
                env_id: env_id.to_owned(),
                threads,
                batch,
            }),
        })
    }

    /// The common spec: `{"id", "n_agents", "obs_dims", "obs_dim", "state_dim",
    /// "action_spaces", "safety_kinds", "episode_limit"}`.
    #[getter]
    fn spec<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        spec_dict(py, &self.spec)
    }

    /// The number of environments.
    #[getter]
    fn num_envs(&self) -> usize {
        self.num_envs
    }

    /// Resets every environment; `seed` starts the batch afresh from episode 0 of that seed.
    /// Returns `(obs, infos)`: `obs` is `[num_envs, n_agents, obs_dim]`, `infos` holds
    /// `state` and `action_mask`.
    #[pyo3(signature = (seed = None))]
    fn reset<'py>(
        &self,
        py: Python<'py>,
        seed: Option<u64>,
    ) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyDict>)> {
        let mut inner = self.lock(py)?;
        if let Some(seed) = seed {
            let n = inner.batch.len();
            inner.batch = batch(&inner.env_id, n, seed, inner.threads)?;
        }
        let batch = &mut inner.batch;
        py.detach(|| batch.reset()).map_err(env_error)?;
        let infos = PyDict::new(py);
        let obs = observations(py, batch, &infos)?;
        Ok((obs, infos))
    }

    /// Steps every environment with its row of `actions` (`[num_envs, n_agents]` indices, or
    /// `[num_envs, sum(action_dims)]` values; any array-like of that size). Returns
    /// `(obs, rewards, terminated, truncated, infos)`, `rewards` `[num_envs]` `float32`, the
    /// flags `[num_envs]` `bool`; `infos` holds `state`, `action_mask`, `costs`
    /// (`[num_envs, n_safety]`), `episode_return`, `episode_step`, `episode_cost`, `battle_won`
    /// and, for the environments whose episode ended (`infos["_final_obs"]`, Gymnasium's key), `final_obs` and
    /// `final_state` (zeros elsewhere).
    #[allow(clippy::type_complexity)]
    fn step<'py>(
        &self,
        py: Python<'py>,
        actions: &Bound<'py, PyAny>,
    ) -> PyResult<(
        Bound<'py, PyAny>,
        Bound<'py, PyAny>,
        Bound<'py, PyAny>,
        Bound<'py, PyAny>,
        Bound<'py, PyDict>,
    )> {
        // Converted before locking: the conversion may run Python code.
        let actions = joint_actions(&self.spec, actions)?;
        let mut inner = self.lock(py)?;
        let batch = &mut inner.batch;
        py.detach(|| batch.step(actions.as_actions()))
            .map_err(env_error)?;
        let infos = PyDict::new(py);
        let obs = observations(py, batch, &infos)?;
        let e = batch.len();
        let k = batch.spec().n_safety();
        let each = |i| batch.buffers(i);
        let reward = fill(py, [e], |i, row: &mut [f32]| row[0] = each(i).reward)?;
        let terminated = fill(py, [e], |i, row: &mut [bool]| row[0] = each(i).terminated)?;
        let truncated = fill(py, [e], |i, row: &mut [bool]| row[0] = each(i).truncated)?;
        infos.set_item(
            "costs",
            fill(py, [e, k], |i, row| {
                row.copy_from_slice(&each(i).violations)
            })?,
        )?;
        infos.set_item(
            "episode_return",
            fill(py, [e], |i, row: &mut [f64]| {
                row[0] = each(i).info.episode_return
            })?,
        )?;
        infos.set_item(
            "episode_step",
            fill(py, [e], |i, row: &mut [i64]| {
                row[0] = each(i).info.episode_step as i64
            })?,
        )?;
        infos.set_item(
            "episode_cost",
            fill(py, [e, k], |i, row| {
                row.copy_from_slice(&each(i).info.episode_cost)
            })?,
        )?;
        infos.set_item(
            "battle_won",
            fill(py, [e], |i, row: &mut [bool]| {
                row[0] = each(i).info.battle_won
            })?,
        )?;
        infos.set_item(
            "_final_obs",
            fill(py, [e], |i, row: &mut [bool]| {
                row[0] = batch.terminal(i).is_some()
            })?,
        )?;
        let spec = batch.spec();
        let (n, d, s) = (spec.n_agents(), spec.obs_dim(), spec.state_dim);
        let last = |i| batch.terminal(i);
        infos.set_item(
            "final_obs",
            fill(py, [e, n, d], |i, row| {
                if let Some(b) = last(i) {
                    row.copy_from_slice(&b.obs)
                }
            })?,
        )?;
        infos.set_item(
            "final_state",
            fill(py, [e, s], |i, row| {
                if let Some(b) = last(i) {
                    row.copy_from_slice(&b.state)
                }
            })?,
        )?;
        Ok((obs, reward, terminated, truncated, infos))
    }
}

impl VecEnv {
    fn lock(&self, py: Python<'_>) -> PyResult<std::sync::MutexGuard<'_, Inner>> {
        crate::lock(py, &self.inner)
    }
}

/// The batch's observations, with `state` and `action_mask` put in `infos`.
fn observations<'py>(
    py: Python<'py>,
    batch: &Batch,
    infos: &Bound<'py, PyDict>,
) -> PyResult<Bound<'py, PyAny>> {
    let spec = batch.spec();
    let (e, n, d, s) = (batch.len(), spec.n_agents(), spec.obs_dim(), spec.state_dim);
    let a = spec.n_actions().unwrap_or(0);
    let buffers = |i| -> &StepBuffers { batch.buffers(i) };
    infos.set_item(
        "state",
        fill(py, [e, s], |i, row| row.copy_from_slice(&buffers(i).state))?,
    )?;
    infos.set_item(
        "action_mask",
        fill(py, [e, n, a], |i, row: &mut [i8]| {
            for (m, &v) in row.iter_mut().zip(&buffers(i).avail) {
                *m = v as i8;
            }
        })?,
    )?;
    fill(py, [e, n, d], |i, row| row.copy_from_slice(&buffers(i).obs))
}

/// A fresh zeroed array of `shape` whose rows (one per environment) `write(i, row)` fills.
fn fill<'py, T: numpy::Element + Copy, const D: usize>(
    py: Python<'py>,
    shape: [usize; D],
    mut write: impl FnMut(usize, &mut [T]),
) -> PyResult<Bound<'py, PyAny>>
where
    [usize; D]: numpy::ndarray::IntoDimension<Dim = Dim<[usize; D]>>,
    Dim<[usize; D]>: numpy::ndarray::Dimension,
{
    let array = PyArray::<T, Dim<[usize; D]>>::zeros(py, shape, false);
    {
        let mut rw = array.readwrite();
        let flat = rw.as_slice_mut()?;
        let per_env = flat.len() / shape[0].max(1);
        if per_env > 0 {
            for (i, row) in flat.chunks_exact_mut(per_env).enumerate() {
                write(i, row);
            }
        }
    }
    Ok(array.into_any())
}
