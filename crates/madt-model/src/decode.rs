//! Incremental decoding with a KV cache: choosing the `N` actions of a step one agent after
//! another costs one token's pass each, not a re-run of the window.
//!
//! Per step: [`DtDecoder::begin_step`] (the RTG and STG tokens; returns the step's value),
//! then for each agent in acting order [`DtDecoder::observe`] (returns its action
//! distribution) and [`DtDecoder::act`] (the chosen action; returns its Q and expected cost).
//! When a step would exceed the context `K`, the oldest step leaves the window and the cache
//! is rebuilt from the remaining tokens, so decoding always equals the uncached forward on the
//! last `K` steps.

use candle_core::{Device, Tensor};

use crate::config::AgentMode;
use crate::transformer::KvCache;
use crate::{DecisionTransformer, ModelError, Result};

/// One agent's action as the decoder takes it.
#[derive(Debug, Clone, Copy)]
pub enum ActionInput<'a> {
    /// A discrete action index.
    Discrete(u32),
    /// A continuous action vector.
    Continuous(&'a [f32]),
}

/// The action head's output for one agent.
#[derive(Debug, Clone)]
pub struct ActionDistribution {
    /// `[n]` logits (discrete, unmasked) or `[dim]` Gaussian mean.
    pub action: Tensor,
    /// `[dim]` bounded log standard deviation (continuous only).
    pub log_std: Option<Tensor>,
}

/// What the model says about an action once taken.
#[derive(Debug, Clone)]
pub struct ActionValue {
    /// `[]` Q of the action.
    pub q: Tensor,
    /// `[S]` expected cost from the action on.
    pub cost: Tensor,
}

#[derive(Debug, Clone)]
struct Sequence {
    caches: Vec<KvCache>,
    /// Embedded tokens of the window, `[1, 1, d]` each, to rebuild the cache after a slide.
    tokens: Vec<Tensor>,
}

/// Incremental decoder for one episode (one environment). It holds its own handle on the
/// model (cloning a model shares its weights).
#[derive(Debug, Clone)]
pub struct DtDecoder {
    model: DecisionTransformer,
    seqs: Vec<Sequence>,
    steps: usize,
    timestep: u32,
    device: Device,
}

impl DecisionTransformer {
    /// A decoder at the start of an episode.
    pub fn decoder(&self, device: &Device) -> DtDecoder {
        let n = match self.config().agent_mode {
            AgentMode::Joint => 1,
            AgentMode::Independent => self.task().n_agents,
        };
        DtDecoder {
            model: self.clone(),
            seqs: (0..n)
                .map(|_| Sequence {
                    caches: self.transformer_ref().new_caches(),
                    tokens: Vec::new(),
                })
                .collect(),
            steps: 0,
            timestep: 0,
            device: device.clone(),
        }
    }
}

impl DtDecoder {
    fn tokens_per_step(&self) -> usize {
        self.model
            .config()
            .tokens_per_step(self.model.task().n_agents)
    }

    /// Runs `token` (`[1, 1, d]`, embedded) through sequence `s`; returns its output `[d]`.
    fn push(&mut self, s: usize, token: Tensor) -> Result<Tensor> {
        let t = self.model.embed_norm(&token)?;
        let seq = &mut self.seqs[s];
        seq.tokens.push(t.clone());
        Ok(self
            .model
            .transformer_ref()
            .forward_cached(&t, &mut seq.caches)?
            .flatten_all()?)
    }

    fn sequence_of(&self, agent: usize) -> Result<usize> {
        if agent >= self.model.task().n_agents {
            return Err(ModelError::Input {
                name: "agent",
                message: format!("agent {agent} of {}", self.model.task().n_agents),
            });
        }
        Ok(match self.model.config().agent_mode {
            AgentMode::Joint => 0,
            AgentMode::Independent => agent,
        })
    }

    /// Starts step `timestep` with its scaled return-to-go and normalised STG; returns the
    /// step's value `V(tau_t)` (averaged over agents' sequences in independent mode).
    pub fn begin_step(&mut self, rtg: f32, stg: &[f32], timestep: u32) -> Result<Tensor> {
        if stg.len() != self.model.task().n_safety {
            return Err(ModelError::Input {
                name: "stg",
                message: format!(
                    "{} values, expected {}",
                    stg.len(),
                    self.model.task().n_safety
                ),
            });
        }
        if self.steps == self.model.config().context_len {
            self.slide()?;
        }
        self.timestep = timestep;
        self.steps += 1;
        let cond = self
            .model
            .embed_conditioning(rtg, stg, timestep, &self.device)?;
        let mut values = Vec::with_capacity(self.seqs.len());
        for s in 0..self.seqs.len() {
            let mut last = None;
            for token in &cond {
                last = Some(self.push(s, token.clone())?);
            }
            values.push(self.model.value_of(&last.expect("RTG is always a token"))?);
        }
        Ok(Tensor::stack(&values, 0)?.mean(0)?)
    }

    /// The APM's credit `alpha_{t-1}` of the previous step's actions, in the order they were
    /// taken, right after [`begin_step`](Self::begin_step): the last layer's attention of this
    /// step's value query onto each action token, averaged over heads and renormalised over
    /// the agents. `None` in independent mode (no agent sees another) or when the previous
    /// step is not in the window (the first step, or `K = 1`).
    pub fn credit(&self) -> Option<Vec<f32>> {
        if self.model.config().agent_mode != AgentMode::Joint || self.steps < 2 {
            return None;
        }
        let seq = &self.seqs[0];
        let probs = seq.caches.last()?.last_attention();
        let per_step = self.tokens_per_step();
        let cond = self.model.config().conditioning_tokens();
        // The query is the last token pushed; the previous step starts one step before the
        // current one, which is the last `cond` tokens.
        let prev = seq.tokens.len().checked_sub(cond + per_step)?;
        let raw: Vec<f32> = (0..self.n_agents())
            .map(|k| probs[prev + cond + 2 * k + 1])
            .collect();
        let total: f32 = raw.iter().sum::<f32>() + 1e-12;
        Some(raw.iter().map(|r| r / total).collect())
    }

    /// Agent `agent`'s observation; returns its action distribution.
    pub fn observe(&mut self, agent: usize, obs: &[f32]) -> Result<ActionDistribution> {
        let s = self.sequence_of(agent)?;
        let token = self
            .model
            .embed_observation(agent, obs, self.timestep, &self.device)?;
        let out = self.push(s, token)?;
        self.model.action_of(&out)
    }

    /// The action agent `agent` took; returns its Q and expected cost.
    pub fn act(&mut self, agent: usize, action: ActionInput<'_>) -> Result<ActionValue> {
        let s = self.sequence_of(agent)?;
        let token = self
            .model
            .embed_action(agent, action, self.timestep, &self.device)?;
        let out = self.push(s, token)?;
        self.model.action_value_of(&out)
    }

    /// Fills the window with the `K - 1` padding steps training puts before an episode's
    /// first steps (zero RTG, STG, observations and action 0 or the zero vector, timestep 0,
    /// agents in `order`), so that the first `K - 1` steps are decoded exactly as the training
    /// windows that contain them were seen: the sampler left-pads, and the model's attention
    /// does see padded tokens. Call right after [`reset`](Self::reset).
    pub fn pad(&mut self, order: &[usize]) -> Result<()> {
        let task = *self.model.task();
        if self.steps != 0 || order.len() != task.n_agents {
            return Err(ModelError::Input {
                name: "order",
                message: format!(
                    "pad() needs a fresh episode and an order of {} agents (got {} agents, {} steps in)",
                    task.n_agents,
                    order.len(),
                    self.steps
                ),
            });
        }
        let zeros_obs = vec![0f32; task.obs_dim];
        let zeros_stg = vec![0f32; task.n_safety];
        let zero_action = match task.action {
            crate::ActionKind::Discrete { .. } => Vec::new(),
            crate::ActionKind::Continuous { dim } => vec![0f32; dim],
        };
        for _ in 1..self.model.config().context_len {
            self.begin_step(0.0, &zeros_stg, 0)?;
            for &a in order {
                self.observe(a, &zeros_obs)?;
                let action = if zero_action.is_empty() {
                    ActionInput::Discrete(0)
                } else {
                    ActionInput::Continuous(&zero_action)
                };
                self.act(a, action)?;
            }
        }
        Ok(())
    }

    /// Agents of the model's task.
    pub fn n_agents(&self) -> usize {
        self.model.task().n_agents
    }

    /// Back to the start of an episode (the caches keep their memory).
    pub fn reset(&mut self) {
        for seq in &mut self.seqs {
            seq.tokens.clear();
            seq.caches.iter_mut().for_each(KvCache::clear);
        }
        self.steps = 0;
        self.timestep = 0;
    }

    /// Drops the oldest step from the window and rebuilds the caches.
    fn slide(&mut self) -> Result<()> {
        let per_step = self.tokens_per_step();
        for seq in &mut self.seqs {
            let keep = seq.tokens.split_off(per_step.min(seq.tokens.len()));
            seq.tokens = keep;
            seq.caches.iter_mut().for_each(KvCache::clear);
            if !seq.tokens.is_empty() {
                let all = Tensor::cat(&seq.tokens, 1)?;
                self.model
                    .transformer_ref()
                    .forward_cached(&all, &mut seq.caches)?;
            }
        }
        self.steps -= 1;
        Ok(())
    }
}

impl ActionDistribution {
    /// The most likely action: the available action of highest logit (`avail` is `[n]`,
    /// nonzero = available; `None` means all), or the Gaussian mean.
    pub fn greedy(&self, avail: Option<&[u8]>) -> Result<Vec<f32>> {
        let values = self.action.to_vec1::<f32>()?;
        Ok(match self.log_std {
            None => vec![masked_argmax(&values, avail)? as f32],
            Some(_) => values,
        })
    }

    /// An action drawn with `rng`: from the softmax over available actions, or from the
    /// Gaussian. Unavailable actions have probability exactly 0.
    pub fn sample<R: rand::Rng + ?Sized>(
        &self,
        avail: Option<&[u8]>,
        rng: &mut R,
    ) -> Result<Vec<f32>> {
        let values = self.action.to_vec1::<f32>()?;
        match &self.log_std {
            None => {
                check_avail(&values, avail)?;
                let usable = |i: usize| avail.is_none_or(|m| m[i] != 0);
                let max = (0..values.len())
                    .filter(|&i| usable(i))
                    .map(|i| values[i])
                    .fold(f32::NEG_INFINITY, f32::max);
                let weights: Vec<f64> = (0..values.len())
                    .map(|i| {
                        if usable(i) {
                            f64::from(values[i] - max).exp()
                        } else {
                            0.0
                        }
                    })
                    .collect();
                let mut u = rng.random::<f64>() * weights.iter().sum::<f64>();
                let last = (0..values.len())
                    .rev()
                    .find(|&i| usable(i))
                    .expect("checked: one is available");
                for (i, w) in weights.iter().enumerate() {
                    if *w > 0.0 && u < *w {
                        return Ok(vec![i as f32]);
                    }
                    u -= w;
                }
                Ok(vec![last as f32])
            }
            Some(log_std) => {
                let log_std = log_std.to_vec1::<f32>()?;
                Ok(values
                    .iter()
                    .zip(log_std)
                    .map(|(m, s)| m + s.exp() * crate::dt::standard_normal(rng) as f32)
                    .collect())
            }
        }
    }
}

fn check_avail(values: &[f32], avail: Option<&[u8]>) -> Result<()> {
    match avail {
        Some(m) if m.len() != values.len() || m.iter().all(|&x| x == 0) => Err(ModelError::Input {
            name: "avail",
            message: format!(
                "{} entries for {} actions, at least one available",
                m.len(),
                values.len()
            ),
        }),
        _ => Ok(()),
    }
}

fn masked_argmax(values: &[f32], avail: Option<&[u8]>) -> Result<usize> {
    check_avail(values, avail)?;
    Ok((0..values.len())
        .filter(|&i| avail.is_none_or(|m| m[i] != 0))
        .max_by(|&a, &b| values[a].total_cmp(&values[b]).then(b.cmp(&a)))
        .expect("checked: one is available"))
}
