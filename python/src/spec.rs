//! What `Env` and `VecEnv` share: the spec as a Python dict and joint actions from Python.

use madt_envs::{ActionSpace, Actions, EnvSpec};
use numpy::{PyArray1, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::exceptions::PyTypeError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

/// The spec as `{"id", "n_agents", "obs_dims", "obs_dim", "state_dim", "action_spaces",
/// "safety_kinds", "episode_limit"}`; an action space is `{"kind": "discrete", "n"}` or
/// `{"kind": "continuous", "dim", "low", "high"}`.
pub fn spec_dict<'py>(py: Python<'py>, spec: &EnvSpec) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("id", &spec.id)?;
    d.set_item("n_agents", spec.n_agents())?;
    d.set_item("obs_dims", &spec.obs_dims)?;
    d.set_item("obs_dim", spec.obs_dim())?;
    d.set_item("state_dim", spec.state_dim)?;
    let spaces = spec
        .action_spaces
        .iter()
        .map(|space| {
            let s = PyDict::new(py);
            match *space {
                ActionSpace::Discrete { n } => {
                    s.set_item("kind", "discrete")?;
                    s.set_item("n", n)?;
                }
                ActionSpace::Continuous { dim, low, high } => {
                    s.set_item("kind", "continuous")?;
                    s.set_item("dim", dim)?;
                    s.set_item("low", low)?;
                    s.set_item("high", high)?;
                }
            }
            Ok(s)
        })
        .collect::<PyResult<Vec<_>>>()?;
    d.set_item("action_spaces", spaces)?;
    d.set_item("safety_kinds", &spec.safety_kinds)?;
    d.set_item("episode_limit", spec.episode_limit)?;
    Ok(d)
}

/// A joint action (or a batch of them) owned on the Rust side, so that stepping can run
/// with the GIL released while Python code changes the caller's array.
pub enum OwnedActions {
    Discrete(Vec<u32>),
    Continuous(Vec<f32>),
}

impl OwnedActions {
    pub fn as_actions(&self) -> Actions<'_> {
        match self {
            OwnedActions::Discrete(a) => Actions::Discrete(a),
            OwnedActions::Continuous(a) => Actions::Continuous(a),
        }
    }
}

/// `actions` (any array-like: a list, a tuple, a NumPy array of any shape, a CPU tensor)
/// flattened, as action indices for a discrete spec or as `float32` values for a continuous
/// one. Counts, ranges and masks are the environment's to check.
pub fn joint_actions(spec: &EnvSpec, actions: &Bound<'_, PyAny>) -> PyResult<OwnedActions> {
    let py = actions.py();
    if spec.is_discrete() {
        // The fast path: what the Python layer passes.
        if let Ok(a) = actions.cast::<PyArray1<u32>>()
            && let Ok(slice) = unsafe { a.as_slice() }
        {
            return Ok(OwnedActions::Discrete(slice.to_vec()));
        }
        let flat = flatten(py, actions)?;
        let kind: String = flat.getattr("dtype")?.getattr("kind")?.extract()?;
        if kind != "i" && kind != "u" {
            return Err(PyTypeError::new_err(format!(
                "{} takes discrete actions: integers, not an array of dtype kind `{kind}`",
                spec.id
            )));
        }
        let wide = flat.call_method1("astype", ("int64",))?;
        let wide = wide.cast::<PyArray1<i64>>()?.readonly();
        let values = (wide.as_slice()?.iter())
            .map(|&a| {
                u32::try_from(a).map_err(|_| {
                    pyo3::exceptions::PyValueError::new_err(format!(
                        "action {a} is not an action index of {}",
                        spec.id
                    ))
                })
            })
            .collect::<PyResult<_>>()?;
        Ok(OwnedActions::Discrete(values))
    } else {
        Ok(OwnedActions::Continuous(flat_vec(actions, "float32")?))
    }
}

/// `x` (any array-like) flattened and converted to NumPy's `dtype`, as a vector.
pub fn flat_vec<T: numpy::Element + Copy>(x: &Bound<'_, PyAny>, dtype: &str) -> PyResult<Vec<T>> {
    let flat = flatten(x.py(), x)?.call_method1("astype", (dtype,))?;
    let flat = flat.cast::<PyArray1<T>>()?.readonly();
    Ok(flat.as_slice()?.to_vec())
}

/// `numpy.asarray(x)` flattened and contiguous, at least one value per agent. A tensor NumPy
/// cannot read (pymarl passes CUDA tensors) is brought to the CPU first, detached from its
/// graph where it has one.
fn flatten<'py>(py: Python<'py>, x: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
    let np = py.import("numpy")?;
    let a = match np.call_method1("asarray", (x,)) {
        Ok(a) => a,
        Err(e) => {
            let method = |name| x.getattr(name).ok().filter(|m| m.is_callable());
            let Some(cpu) = method("cpu") else {
                return Err(e);
            };
            let on_cpu = match method("detach") {
                Some(detach) => detach.call0()?.call_method0("cpu")?,
                None => cpu.call0()?,
            };
            np.call_method1("asarray", (on_cpu,))?
        }
    };
    if a.cast::<numpy::PyUntypedArray>()?.ndim() == 0 {
        return Err(PyTypeError::new_err(
            "actions must be a sequence, one per agent (or per value of a continuous action)",
        ));
    }
    np.call_method1("ascontiguousarray", (a,))?
        .call_method1("reshape", (-1,))
}
