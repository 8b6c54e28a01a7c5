//! A saved Decision Transformer as a behaviour policy (`collect --policy checkpoint:DIR`), so
//! datasets can be made from trained policies.

use std::path::Path;

use anyhow::{Context, bail};
use candle_core::Device;
use madt_credit::{AgentOrder, ContributionTracker};
use madt_data::{ActionsMut, BehaviourPolicy};
use madt_envs::seed::SplitMix64;
use madt_envs::{EnvSpec, MultiAgentEnv, StepBuffers};
use madt_model::{ActionInput, ActionKind, DtDecoder, DtTask, load_checkpoint};
use madt_safety::{SafetySpec, Stg};
use serde::{Deserialize, Serialize};

/// Name of the conditioning file in a checkpoint directory.
pub const CONDITIONING: &str = "conditioning.json";

/// How a checkpoint is conditioned when it acts: the return it is asked for and the safety
/// budget its STG counts down from. Training writes it beside the weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Conditioning {
    /// Return-to-go at the start of an episode (unscaled).
    pub target_return: f32,
    /// The scale the model's RTG tokens were trained with.
    pub rtg_scale: f32,
    /// Budget per safety kind `(name, V)`, in the env's safety-kind order: the STG counts
    /// down from these.
    pub budgets: Vec<(String, f32)>,
    /// The STG token is `STG_t / stg_scale` per kind: the reference limits the model was
    /// trained with (equal to the budgets unless asking for another budget).
    pub stg_scale: Vec<f32>,
    /// Order the agents act in by their running APM contributions (as trained), or by id.
    pub apm_order: bool,
    /// Sample actions (true) or take the most likely (false).
    pub sample: bool,
}

impl Conditioning {
    /// Reads `dir/conditioning.json`.
    pub fn load(dir: &Path) -> anyhow::Result<Self> {
        let path = dir.join(CONDITIONING);
        let text = std::fs::read(&path).with_context(|| {
            format!(
                "{}: a checkpoint policy needs its conditioning",
                path.display()
            )
        })?;
        let c: Self =
            serde_json::from_slice(&text).with_context(|| format!("{}", path.display()))?;
        anyhow::ensure!(
            c.stg_scale.len() == c.budgets.len()
                && c.stg_scale.iter().all(|v| v.is_finite() && *v > 0.0)
                && c.target_return.is_finite()
                && c.rtg_scale.is_finite(),
            "{}: stg_scale needs one finite value > 0 per budget, and finite returns",
            path.display()
        );
        Ok(c)
    }

    /// The same conditioning with other budgets (`(name, V)`, names as the env's).
    pub fn with_budgets(&self, budgets: Vec<(String, f32)>) -> anyhow::Result<Self> {
        let names = |b: &[(String, f32)]| b.iter().map(|(n, _)| n.clone()).collect::<Vec<_>>();
        anyhow::ensure!(
            names(&budgets) == names(&self.budgets),
            "budgets {:?} must name the kinds {:?} in order",
            names(&budgets),
            names(&self.budgets)
        );
        Ok(Self {
            budgets,
            ..self.clone()
        })
    }
}

/// The task sizes a model for `spec` must have.
pub fn task_of(spec: &EnvSpec) -> anyhow::Result<DtTask> {
    let action = match spec.n_actions() {
        Some(n) => ActionKind::Discrete { n },
        None => {
            let dims = spec.action_dims();
            anyhow::ensure!(
                dims.iter().all(|d| *d == dims[0]),
                "agents with different action sizes need padding, not supported yet"
            );
            ActionKind::Continuous { dim: dims[0] }
        }
    };
    Ok(DtTask {
        n_agents: spec.n_agents(),
        obs_dim: spec.obs_dim(),
        action,
        n_safety: spec.n_safety(),
    })
}

/// A checkpointed Decision Transformer acting in each environment of a `VecEnv`, with the
/// STG counted down from the observed violations every step and, for a model trained with
/// the APM, the agents acting in the order of their running contributions
/// `c^n = sum_t alpha_t^n (Q_t^n - V_t)` over the episode so far.
pub struct CheckpointPolicy {
    envs: Vec<EnvState>,
    conditioning: Conditioning,
    normalised: Vec<f32>,
    n_actions: usize,
}

/// One environment's episode as the policy sees it.
struct EnvState {
    decoder: DtDecoder,
    stg: Stg,
    rtg: f32,
    t: u32,
    rng: SplitMix64,
    credit: ContributionTracker,
    order: AgentOrder,
    /// Q of each agent's last action (by agent id) and the value of its step.
    last_q: Vec<f32>,
    last_value: f32,
    /// Why the episode's first window could not be padded, reported at the first action.
    pad_error: Option<String>,
}

impl CheckpointPolicy {
    /// Loads the checkpoint in `dir` for environments of `spec`, `envs` of them, conditioned
    /// as its `conditioning.json` says.
    pub fn load(dir: &Path, spec: &EnvSpec, envs: usize, seed: u64) -> anyhow::Result<Self> {
        Self::with_conditioning(dir, Conditioning::load(dir)?, spec, envs, seed)
    }

    /// Loads the checkpoint in `dir` with the given conditioning.
    pub fn with_conditioning(
        dir: &Path,
        conditioning: Conditioning,
        spec: &EnvSpec,
        envs: usize,
        seed: u64,
    ) -> anyhow::Result<Self> {
        let names: Vec<&str> = conditioning
            .budgets
            .iter()
            .map(|(n, _)| n.as_str())
            .collect();
        if names
            != spec
                .safety_kinds
                .iter()
                .map(String::as_str)
                .collect::<Vec<_>>()
        {
            bail!(
                "{}: budgets {names:?} do not match the env's safety kinds {:?}",
                dir.join(CONDITIONING).display(),
                spec.safety_kinds
            );
        }
        let budget = SafetySpec::new(conditioning.budgets.iter().cloned())?;
        let task = task_of(spec)?;
        let (model, _) = load_checkpoint(dir, Some(&task), &Device::Cpu).with_context(|| {
            format!(
                "the checkpoint in {} does not fit {}",
                dir.display(),
                spec.id
            )
        })?;
        let n = spec.n_agents();
        Ok(Self {
            envs: (0..envs)
                .map(|i| EnvState {
                    decoder: model.decoder(&Device::Cpu),
                    stg: Stg::new(&budget),
                    rtg: conditioning.target_return,
                    t: 0,
                    rng: SplitMix64::new(madt_envs::seed::derive_seed(seed, 0xC4, i as u64)),
                    credit: ContributionTracker::new(n),
                    order: AgentOrder::identity(n),
                    last_q: vec![0.0; n],
                    last_value: 0.0,
                    pad_error: None,
                })
                .collect(),
            normalised: vec![0.0; budget.len()],
            n_actions: spec.n_actions().unwrap_or(0),
            conditioning,
        })
    }

    fn act_one(&mut self, i: usize, b: &StepBuffers, out: ActionsMut<'_>) -> anyhow::Result<()> {
        let c = &self.conditioning;
        let e = &mut self.envs[i];
        if let Some(err) = e.pad_error.take() {
            bail!("padding the first window: {err}");
        }
        if e.t > 0 {
            // The buffers hold the outcome of the previous step.
            e.rtg -= b.reward;
            e.stg.update(&b.violations)?;
        }
        for ((n, r), v) in self
            .normalised
            .iter_mut()
            .zip(e.stg.remaining())
            .zip(&c.stg_scale)
        {
            *n = r / v;
        }
        let value = e
            .decoder
            .begin_step(e.rtg * c.rtg_scale, &self.normalised, e.t)?
            .to_scalar::<f32>()?;
        if c.apm_order
            && let Some(alpha) = e.decoder.credit()
        {
            // alpha is in the previous step's acting order; the tracker wants agent ids.
            let mut advantage = vec![0.0; alpha.len()];
            for (pos, &agent) in e.order.as_slice().iter().enumerate() {
                advantage[agent] = alpha[pos] * (e.last_q[agent] - e.last_value);
            }
            e.credit.update(&advantage)?;
            e.order = e.credit.order()?;
        }
        e.last_value = value;
        let n_actions = self.n_actions;
        match out {
            ActionsMut::Discrete(out) => {
                for &a in e.order.as_slice() {
                    let dist = e.decoder.observe(a, b.obs_of(a))?;
                    let mask = &b.avail[a * n_actions..(a + 1) * n_actions];
                    let chosen = if c.sample {
                        dist.sample(Some(mask), &mut e.rng)?
                    } else {
                        dist.greedy(Some(mask))?
                    };
                    out[a] = chosen[0] as u32;
                    let q = e.decoder.act(a, ActionInput::Discrete(out[a]))?.q;
                    e.last_q[a] = q.to_scalar::<f32>()?;
                }
            }
            ActionsMut::Continuous(out) => {
                let dim = out.len() / e.decoder.n_agents().max(1);
                for &a in e.order.as_slice() {
                    let slot = &mut out[a * dim..(a + 1) * dim];
                    let dist = e.decoder.observe(a, b.obs_of(a))?;
                    let chosen = if c.sample {
                        dist.sample(None, &mut e.rng)?
                    } else {
                        dist.greedy(None)?
                    };
                    for (s, v) in slot.iter_mut().zip(&chosen) {
                        *s = v.clamp(-1.0, 1.0);
                    }
                    let q = e.decoder.act(a, ActionInput::Continuous(slot))?.q;
                    e.last_q[a] = q.to_scalar::<f32>()?;
                }
            }
        }
        e.t += 1;
        Ok(())
    }
}

impl<E: MultiAgentEnv> BehaviourPolicy<E> for CheckpointPolicy {
    fn begin_episode(&mut self, i: usize, _env: &E) {
        let e = &mut self.envs[i];
        e.decoder.reset();
        // The window starts left-padded, as in training (a fresh decoder cannot fail this).
        let identity: Vec<usize> = (0..e.last_q.len()).collect();
        e.pad_error = e.decoder.pad(&identity).err().map(|err| err.to_string());
        e.stg.reset();
        e.rtg = self.conditioning.target_return;
        e.t = 0;
        e.credit.reset();
        e.order = AgentOrder::identity(e.last_q.len());
    }

    fn act(
        &mut self,
        i: usize,
        _env: &E,
        buffers: &StepBuffers,
        out: ActionsMut<'_>,
    ) -> madt_data::Result<()> {
        self.act_one(i, buffers, out).map_err(|e| {
            madt_data::DataError::Policy(format!("checkpoint policy in env {i}: {e:#}"))
        })
    }
}
