//! `Policy`: a saved Decision Transformer (a `pretrain` or `finetune` checkpoint) acting from
//! Python, through the same acting loop `evaluate` and `collect --policy checkpoint:DIR` use.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Mutex;

use madt_envs::{EnvSpec, StepBuffers};
use numpy::{PyArray1, PyArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use so2_madt::policy::{CheckpointPolicy, Conditioning};

use crate::spec::flat_vec;
use crate::{CheckpointError, env_error};

fn checkpoint_error(e: anyhow::Error) -> PyErr {
    CheckpointError::new_err(format!("{e:#}"))
}

/// A checkpointed Decision Transformer playing `num_envs` episodes side by side (rows), each
/// row conditioned on the target return and budgets of its checkpoint (or the ones given),
/// its safety-to-go counted down from the costs it is told. Call `begin_episode(row)` when a
/// row's episode starts, then `act` (one row) or `act_batch` (several, one decoder pass) every
/// step with what the environment returned: the observations and masks to act on and the
/// previous step's reward and costs.
///
/// Seeded as `so2-madt collect --policy checkpoint:DIR --seed s` seeds its policy: with
/// `seed=s`, rows fed `VecEnv(..., seed=s)`'s environments act as that command's do.
#[pyclass(module = "so2_madt._core")]
pub struct Policy {
    spec: EnvSpec,
    num_envs: usize,
    inner: Mutex<Inner>,
}

struct Inner {
    policy: CheckpointPolicy,
    conditioning: Conditioning,
    buffers: Vec<StepBuffers>,
}

impl Policy {
    fn lock(&self, py: Python<'_>) -> PyResult<std::sync::MutexGuard<'_, Inner>> {
        crate::lock(py, &self.inner)
    }
}

#[pymethods]
impl Policy {
    /// `Policy.load(checkpoint, env_id=None, num_envs=1, seed=0, sample=None,
    /// target_return=None, budgets=None)`: `env_id` defaults to the checkpoint's; `sample`
    /// (draw actions, or take the most likely), `target_return` and `budgets` (`{kind: V}`, the
    /// kinds not named keep theirs) default to the checkpoint's conditioning.
    #[staticmethod]
    #[allow(clippy::too_many_arguments)] // Python's keyword arguments
    #[pyo3(signature = (checkpoint, env_id = None, num_envs = 1, seed = 0, sample = None, target_return = None, budgets = None))]
    fn load(
        py: Python<'_>,
        checkpoint: PathBuf,
        env_id: Option<String>,
        num_envs: usize,
        seed: u64,
        sample: Option<bool>,
        target_return: Option<f32>,
        budgets: Option<HashMap<String, f32>>,
    ) -> PyResult<Self> {
        let env_id = match env_id {
            Some(id) => id,
            None => so2_madt::evaluate::env_of_checkpoint(&checkpoint).ok_or_else(|| {
                CheckpointError::new_err(format!(
                    "{}: no env recorded in the checkpoint; pass env_id",
                    checkpoint.display()
                ))
            })?,
        };
        let spec = madt_envs::make_env(&env_id)
            .map_err(env_error)?
            .spec()
            .clone();
        let budgets: Option<Vec<(String, f32)>> = budgets.map(|b| b.into_iter().collect());
        let (policy, conditioning) = py
            .detach(|| -> anyhow::Result<_> {
                anyhow::ensure!(num_envs > 0, "a policy needs at least one row (num_envs)");
                so2_madt::run_dir::verify(&checkpoint)?;
                let conditioning = Conditioning::load(&checkpoint)?.overridden(
                    target_return,
                    budgets.as_deref(),
                    sample,
                )?;
                let policy = CheckpointPolicy::with_conditioning(
                    &checkpoint,
                    conditioning.clone(),
                    &spec,
                    num_envs,
                    seed,
                )?;
                Ok((policy, conditioning))
            })
            .map_err(checkpoint_error)?;
        Ok(Self {
            inner: Mutex::new(Inner {
                policy,
                buffers: vec![StepBuffers::new(&spec); num_envs],
                conditioning,
            }),
            spec,
            num_envs,
        })
    }

    /// The environment id the policy acts in.
    #[getter]
    fn env_id(&self) -> String {
        self.spec.id.clone()
    }

    /// The rows (episodes played side by side).
    #[getter]
    fn num_envs(&self) -> usize {
        self.num_envs
    }

    /// `{"target_return", "budgets" ({kind: V}), "sample", "apm_order"}`.
    #[getter]
    fn conditioning<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let inner = self.lock(py)?;
        let c = &inner.conditioning;
        let d = PyDict::new(py);
        d.set_item("target_return", c.target_return)?;
        let budgets = PyDict::new(py);
        for (name, v) in &c.budgets {
            budgets.set_item(name, v)?;
        }
        d.set_item("budgets", budgets)?;
        d.set_item("sample", c.sample)?;
        d.set_item("apm_order", c.apm_order)?;
        Ok(d)
    }

    /// Starts row `row`'s episode: its return and safety budgets to go start afresh.
    #[pyo3(signature = (row = 0))]
    fn begin_episode(&self, py: Python<'_>, row: usize) -> PyResult<()> {
        self.lock(py)?
            .policy
            .actor_mut()
            .begin_episode(row)
            .map_err(checkpoint_error)
    }

    /// Row `row`'s joint action for `obs` (`[n_agents, obs_dim]`) and `action_mask`
    /// (`[n_agents, n_actions]`, discrete only), after a step that returned `reward` and
    /// `costs` (`[n_safety]`: needed after an episode's first step, where there is none).
    /// Returns one index per agent (`uint32`) or every agent's values concatenated
    /// (`float32`, clipped to `[-1, 1]`).
    #[pyo3(signature = (obs, action_mask = None, reward = None, costs = None, row = 0))]
    fn act<'py>(
        &self,
        py: Python<'py>,
        obs: &Bound<'py, PyAny>,
        action_mask: Option<&Bound<'py, PyAny>>,
        reward: Option<f32>,
        costs: Option<&Bound<'py, PyAny>>,
        row: usize,
    ) -> PyResult<Bound<'py, PyAny>> {
        let rewards = reward.map(|r| PyArray1::from_slice(py, &[r]).into_any());
        let out = self.act_batch(
            py,
            obs,
            action_mask,
            rewards.as_ref(),
            costs,
            Some(vec![row]),
        )?;
        out.call_method1("reshape", (-1,))
    }

    /// `act` for several rows at once (default: all, in order), one decoder pass: `obs`
    /// `[R, n_agents, obs_dim]`, `action_mask` `[R, n_agents, n_actions]`, `rewards` `[R]`,
    /// `costs` `[R, n_safety]`, as `VecEnv.step` returns them. Returns `[R, n_agents]` indices
    /// or `[R, sum(action_dims)]` values.
    #[pyo3(signature = (obs, action_mask = None, rewards = None, costs = None, rows = None))]
    fn act_batch<'py>(
        &self,
        py: Python<'py>,
        obs: &Bound<'py, PyAny>,
        action_mask: Option<&Bound<'py, PyAny>>,
        rewards: Option<&Bound<'py, PyAny>>,
        costs: Option<&Bound<'py, PyAny>>,
        rows: Option<Vec<usize>>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let (spec, total) = (&self.spec, self.num_envs);
        let rows = rows.unwrap_or_else(|| (0..total).collect());
        let r = rows.len();
        let (n, d, k) = (spec.n_agents(), spec.obs_dim(), spec.n_safety());
        let a = spec.n_actions().unwrap_or(0);
        let shape_error = |name: &str, got: usize, per_row: usize| {
            pyo3::exceptions::PyValueError::new_err(format!(
                "{name}: {got} values for {r} rows of {per_row}"
            ))
        };
        // Converted before locking: the conversions may run Python code.
        let obs: Vec<f32> = flat_vec(obs, "float32")?;
        if obs.len() != r * n * d {
            return Err(shape_error("obs", obs.len(), n * d));
        }
        let masks: Vec<u8> = match (action_mask, a) {
            (_, 0) => Vec::new(),
            (Some(m), _) => flat_vec(m, "uint8")?,
            (None, _) => {
                return Err(pyo3::exceptions::PyValueError::new_err(
                    "discrete actions need action_mask",
                ));
            }
        };
        if masks.len() != r * n * a {
            return Err(shape_error("action_mask", masks.len(), n * a));
        }
        let rewards: Option<Vec<f32>> = rewards.map(|x| flat_vec(x, "float32")).transpose()?;
        if let Some(v) = &rewards
            && v.len() != r
        {
            return Err(shape_error("rewards", v.len(), 1));
        }
        let costs: Option<Vec<f32>> = costs.map(|x| flat_vec(x, "float32")).transpose()?;
        if let Some(v) = &costs
            && v.len() != r * k
        {
            return Err(shape_error("costs", v.len(), k));
        }
        let mut guard = self.lock(py)?;
        let inner = &mut *guard;
        for &row in &rows {
            let started = inner
                .policy
                .actor_mut()
                .episode_step(row)
                .map_err(|e| pyo3::exceptions::PyIndexError::new_err(format!("{e:#}")))?
                > 0;
            if started && (rewards.is_none() || (k > 0 && costs.is_none())) {
                return Err(pyo3::exceptions::PyValueError::new_err(format!(
                    "row {row} is past its episode's first step: give the reward and costs the \
                     last step returned (the return and safety budgets to go count them down)"
                )));
            }
        }
        let rewards = rewards.unwrap_or_else(|| vec![0.0; r]);
        let costs = costs.unwrap_or_else(|| vec![0.0; r * k]);
        for (i, &row) in rows.iter().enumerate() {
            let b = &mut inner.buffers[row];
            b.obs.copy_from_slice(&obs[i * n * d..(i + 1) * n * d]);
            b.avail.copy_from_slice(&masks[i * n * a..(i + 1) * n * a]);
            b.reward = rewards[i];
            b.violations.copy_from_slice(&costs[i * k..(i + 1) * k]);
        }
        let (policy, buffers) = (&mut inner.policy, &inner.buffers);
        let views: Vec<&StepBuffers> = rows.iter().map(|&row| &buffers[row]).collect();
        let step = py
            .detach(|| policy.actor_mut().act(&rows, &views).cloned())
            .map_err(checkpoint_error)?;
        if a > 0 {
            PyArray1::from_vec(py, step.actions)
                .reshape([r, n])
                .map(Bound::into_any)
        } else {
            let per_row = step.continuous.len() / r.max(1);
            PyArray1::from_vec(py, step.continuous)
                .reshape([r, per_row])
                .map(Bound::into_any)
        }
    }
}
