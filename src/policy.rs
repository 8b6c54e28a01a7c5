//! A saved Decision Transformer as a behaviour policy (`collect --policy checkpoint:DIR`), so
//! datasets can be made from trained policies.

use std::path::Path;

use anyhow::{Context, bail};
use candle_core::Device;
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
    /// Budget per safety kind `(name, V)`, in the env's safety-kind order.
    pub budgets: Vec<(String, f32)>,
    /// Sample actions (true) or take the most likely (false).
    pub sample: bool,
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
/// STG counted down from the observed violations every step.
pub struct CheckpointPolicy {
    decoders: Vec<DtDecoder>,
    stg: Vec<Stg>,
    rtg: Vec<f32>,
    t: Vec<u32>,
    rng: Vec<SplitMix64>,
    conditioning: Conditioning,
    normalised: Vec<f32>,
    n_actions: usize,
}

impl CheckpointPolicy {
    /// Loads the checkpoint in `dir` for environments of `spec`, `envs` of them.
    pub fn load(dir: &Path, spec: &EnvSpec, envs: usize, seed: u64) -> anyhow::Result<Self> {
        let path = dir.join(CONDITIONING);
        let text = std::fs::read(&path).with_context(|| {
            format!(
                "{}: a checkpoint policy needs its conditioning",
                path.display()
            )
        })?;
        let conditioning: Conditioning =
            serde_json::from_slice(&text).with_context(|| format!("{}", path.display()))?;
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
                path.display(),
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
        Ok(Self {
            decoders: (0..envs).map(|_| model.decoder(&Device::Cpu)).collect(),
            stg: (0..envs).map(|_| Stg::new(&budget)).collect(),
            rtg: vec![conditioning.target_return; envs],
            t: vec![0; envs],
            rng: (0..envs)
                .map(|i| SplitMix64::new(madt_envs::seed::derive_seed(seed, 0xC4, i as u64)))
                .collect(),
            normalised: vec![0.0; budget.len()],
            n_actions: spec.n_actions().unwrap_or(0),
            conditioning,
        })
    }

    fn act_one(&mut self, i: usize, b: &StepBuffers, out: ActionsMut<'_>) -> anyhow::Result<()> {
        if self.t[i] > 0 {
            // The buffers hold the outcome of the previous step.
            self.rtg[i] -= b.reward;
            self.stg[i].update(&b.violations)?;
        }
        self.stg[i].normalised_into(&mut self.normalised);
        let scale = self.conditioning.rtg_scale;
        let decoder = &mut self.decoders[i];
        decoder.begin_step(self.rtg[i] * scale, &self.normalised, self.t[i])?;
        let n_actions = self.n_actions;
        match out {
            ActionsMut::Discrete(out) => {
                for (a, action) in out.iter_mut().enumerate() {
                    let dist = decoder.observe(a, b.obs_of(a))?;
                    let mask = &b.avail[a * n_actions..(a + 1) * n_actions];
                    let chosen = if self.conditioning.sample {
                        dist.sample(Some(mask), &mut self.rng[i])?
                    } else {
                        dist.greedy(Some(mask))?
                    };
                    *action = chosen[0] as u32;
                    decoder.act(a, ActionInput::Discrete(*action))?;
                }
            }
            ActionsMut::Continuous(out) => {
                let dim = out.len() / decoder.n_agents().max(1);
                for (a, slot) in out.chunks_exact_mut(dim).enumerate() {
                    let dist = decoder.observe(a, b.obs_of(a))?;
                    let chosen = if self.conditioning.sample {
                        dist.sample(None, &mut self.rng[i])?
                    } else {
                        dist.greedy(None)?
                    };
                    for (s, v) in slot.iter_mut().zip(&chosen) {
                        *s = v.clamp(-1.0, 1.0);
                    }
                    decoder.act(a, ActionInput::Continuous(slot))?;
                }
            }
        }
        self.t[i] += 1;
        Ok(())
    }
}

impl<E: MultiAgentEnv> BehaviourPolicy<E> for CheckpointPolicy {
    fn begin_episode(&mut self, i: usize, _env: &E) {
        self.decoders[i].reset();
        self.stg[i].reset();
        self.rtg[i] = self.conditioning.target_return;
        self.t[i] = 0;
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
