//! The multi-agent Decision Transformer of SO2-MADT.
//!
//! Per timestep the sequence holds `[RTG_t, STG_t, o_t^{p1}, a_t^{p1}, ..., o_t^{pN}, a_t^{pN}]`
//! (agents in their acting order), followed by the conditioning tokens of the step after the
//! window, so that every step has a value query that sees all of its actions. Each token is its
//! modality's embedding plus a learned timestep embedding, plus an agent-identity embedding on
//! agent tokens. One causal mask: agent `p_k`'s action is predicted from its observation token
//! and sees the history, the conditioning and the actions already chosen by `p_1..p_{k-1}`.
//!
//! Heads: action on observation tokens (categorical under the availability mask, or Gaussian),
//! per-agent Q on action tokens, value on each step's STG token (RTG without STG), expected
//! cost per safety kind on action tokens, and (discrete actions) the expected cost of every
//! candidate action on observation tokens, so that `E_{a ~ pi}[C]` is an exact, differentiable
//! sum over the policy's probabilities.
//!
//! In [`AgentMode::Independent`] (MADT) every agent has its own sequence `[RTG, STG, o, a]`
//! per step and sees no other agent.

use candle_core::{D, DType, Module, Result as CResult, Tensor};
use candle_nn::{Embedding, Init, Linear, VarBuilder};

use crate::config::{ActionKind, AgentMode, DtConfig, DtTask};
use crate::kernels;
use crate::layers::{Kernels, LayerNorm, forward_linear, layer_norm, linear};
use crate::transformer::{Transformer, transformer};
use crate::{ModelError, Result};

/// One batch of windows, agents in acting order.
#[derive(Debug, Clone, Copy)]
pub struct DtInput<'a> {
    /// `[B, K, N, obs_dim]` f32.
    pub obs: &'a Tensor,
    /// `[B, K, N]` u32 (discrete) or `[B, K, N, dim]` f32 (continuous).
    pub actions: &'a Tensor,
    /// `[B, K]` f32 scaled return-to-go.
    pub rtg: &'a Tensor,
    /// `[B, K, S]` f32 normalised STG.
    pub stg: &'a Tensor,
    /// `[B, K]` u32 step index in the episode.
    pub timesteps: &'a Tensor,
    /// `[B]` f32 return-to-go of the step after the window.
    pub next_rtg: &'a Tensor,
    /// `[B, S]` f32 STG of the step after the window.
    pub next_stg: &'a Tensor,
    /// `[B, N]` u32 agent id at each acting position (the priority order).
    pub agent_ids: &'a Tensor,
}

/// What the model predicts.
#[derive(Debug, Clone)]
pub struct DtOutput {
    /// `[B, K, N, n]` action logits (discrete) or `[B, K, N, dim]` Gaussian means.
    pub action: Tensor,
    /// `[B, K, N, dim]` Gaussian log standard deviations, bounded (continuous only).
    pub log_std: Option<Tensor>,
    /// `[B, K, N]` Q of each agent's action.
    pub q: Tensor,
    /// `[B, K + 1]` value of each step (and of the step after the window).
    pub value: Tensor,
    /// `[B, K, N, S]` expected cost from each agent's action on.
    pub cost: Tensor,
    /// `[B, K, N, n, S]` expected cost from each agent's step on, for every candidate action
    /// (discrete only).
    pub action_cost: Option<Tensor>,
    /// Last layer's attention probabilities `[B', heads, tokens, tokens]`, when asked
    /// (`B' = B` joint, `B * N` independent).
    pub attention: Option<Tensor>,
}

/// What the policy predicts at the window's last step: the part of [`DtOutput`] that online
/// fine-tuning's actor loss reads.
#[derive(Debug, Clone)]
pub struct DtPolicyOutput {
    /// `[B, 1, N, n]` action logits (discrete) or `[B, 1, N, dim]` Gaussian means.
    pub action: Tensor,
    /// `[B, 1, N, dim]` Gaussian log standard deviations, bounded (continuous only).
    pub log_std: Option<Tensor>,
    /// Last layer's attention probabilities `[B', heads, N' + 1, tokens]`, when asked: the
    /// queries of the last step's observation tokens (`N' = N` joint, `B' = B`; `N' = 1`
    /// independent, `B' = B * N`), then the value query after the window.
    pub attention: Option<Tensor>,
}

/// The model. Tensors under `vb`: `embed.{rtg,stg,obs,action,time,agent}`, `embed_ln`,
/// `transformer`, `head.{action,log_std,q,value,cost,action_cost}`.
#[derive(Debug, Clone)]
pub struct DecisionTransformer {
    config: DtConfig,
    task: DtTask,
    rtg: Linear,
    stg: Option<Linear>,
    obs: Linear,
    action_discrete: Option<Embedding>,
    action_continuous: Option<Linear>,
    time: Embedding,
    agent: Embedding,
    embed_ln: LayerNorm,
    transformer: Transformer,
    action_head: Linear,
    log_std_head: Option<Linear>,
    q_head: Linear,
    value_head: Linear,
    cost_head: Linear,
    action_cost_head: Option<Linear>,
}

fn embedding(n: usize, d: usize, vb: VarBuilder) -> CResult<Embedding> {
    let w = vb.get_with_hints(
        (n, d),
        "weight",
        Init::Randn {
            mean: 0.0,
            stdev: 0.02,
        },
    )?;
    Ok(Embedding::new(w, d))
}

/// Builds the model for `task` with architecture `config`.
pub fn decision_transformer(
    config: &DtConfig,
    task: &DtTask,
    vb: VarBuilder,
) -> Result<DecisionTransformer> {
    config.validate()?;
    task.validate()?;
    let d = config.d_model;
    let e = vb.pp("embed");
    let h = vb.pp("head");
    let (action_discrete, action_continuous, out_dim) = match task.action {
        ActionKind::Discrete { n } => (Some(embedding(n, d, e.pp("action"))?), None, n),
        ActionKind::Continuous { dim } => (None, Some(linear(dim, d, e.pp("action"))?), dim),
    };
    Ok(DecisionTransformer {
        config: config.clone(),
        task: *task,
        rtg: linear(1, d, e.pp("rtg"))?,
        stg: if config.use_stg {
            Some(linear(task.n_safety, d, e.pp("stg"))?)
        } else {
            None
        },
        obs: linear(task.obs_dim, d, e.pp("obs"))?,
        action_discrete,
        action_continuous,
        time: embedding(config.max_timestep, d, e.pp("time"))?,
        agent: embedding(task.n_agents, d, e.pp("agent"))?,
        embed_ln: layer_norm(d, vb.pp("embed_ln"))?,
        transformer: transformer(
            d,
            config.n_layers,
            config.n_heads,
            config.mlp_ratio,
            vb.pp("transformer"),
        )?,
        action_head: linear(d, out_dim, h.pp("action"))?,
        log_std_head: match task.action {
            ActionKind::Continuous { dim } => Some(linear(d, dim, h.pp("log_std"))?),
            ActionKind::Discrete { .. } => None,
        },
        q_head: linear(d, 1, h.pp("q"))?,
        value_head: linear(d, 1, h.pp("value"))?,
        cost_head: linear(d, task.n_safety, h.pp("cost"))?,
        action_cost_head: match task.action {
            ActionKind::Discrete { n } => Some(linear(d, n * task.n_safety, h.pp("action_cost"))?),
            ActionKind::Continuous { .. } => None,
        },
    })
}

fn check(name: &'static str, t: &Tensor, dims: &[usize]) -> Result<()> {
    if t.dims() != dims {
        return Err(ModelError::Input {
            name,
            message: format!("shape {:?}, expected {dims:?}", t.dims()),
        });
    }
    Ok(())
}

impl DecisionTransformer {
    /// The architecture.
    pub fn config(&self) -> &DtConfig {
        &self.config
    }

    /// Whether weight decay applies to the variable at `name` (its `VarBuilder` path): the
    /// matmul weights do; biases, norms and embedding tables do not (GPT-2/DT practice).
    pub fn decays(&self, name: &str, dims: &[usize]) -> bool {
        let table = name.ends_with("embed.time.weight")
            || name.ends_with("embed.agent.weight")
            || (self.action_discrete.is_some() && name.ends_with("embed.action.weight"));
        dims.len() == 2 && !table
    }

    /// Every variable of `varmap` (which must hold this model's) as `(name, var, decays)`,
    /// sorted by name, ready for [`AdamW::new`](crate::AdamW::new).
    pub fn param_groups(
        &self,
        varmap: &candle_nn::VarMap,
    ) -> Vec<(String, candle_core::Var, bool)> {
        crate::named_params(varmap, |name, dims| self.decays(name, dims))
    }

    /// The task sizes.
    pub fn task(&self) -> &DtTask {
        &self.task
    }

    /// Runs the model on a batch of windows.
    ///
    /// # Shapes
    /// See [`DtInput`] and [`DtOutput`]; `K <= config.context_len`.
    pub fn forward(
        &self,
        x: &DtInput<'_>,
        kernels: Kernels,
        want_attention: bool,
    ) -> Result<DtOutput> {
        self.forward_steps(x, kernels, want_attention, false)
    }

    /// [`forward`](Self::forward)'s predictions for the window's last step only (and the
    /// value of the step after it), as online fine-tuning's loss reads them: the last block
    /// computes that step's tokens and the next step's conditioning tokens alone, every
    /// token of the window still attended to. The same values as the last step of
    /// `forward`, for about two thirds of its work on the `pretrain-2s3z` shapes.
    ///
    /// # Shapes
    /// [`DtOutput`] with `K = 1`: `action` `[B, 1, N, n]`, `value` `[B, 2]` (the last step's
    /// and the next), and so on; `attention` `[B', heads, q, L]`, the last `q` tokens'
    /// queries (`q` = one step's tokens and the conditioning tokens) over all `L` tokens.
    pub fn forward_last_step(
        &self,
        x: &DtInput<'_>,
        kernels: Kernels,
        want_attention: bool,
    ) -> Result<DtOutput> {
        self.forward_steps(x, kernels, want_attention, true)
    }

    /// [`forward_last_step`](Self::forward_last_step)'s policy alone: the action head at the
    /// window's last step and, with `want_attention`, the attention the APM's credit of that
    /// step reads (the value query after the window, as `madt_credit::alpha_last_step`
    /// takes it). The last block computes the last step's observation tokens and that value
    /// query alone, every token of the window still attended to: the same values as
    /// `forward_last_step`'s, with 6 of its 14 queries on the `pretrain-2s3z` shapes.
    ///
    /// # Shapes
    /// [`DtPolicyOutput`].
    pub fn forward_last_policy(
        &self,
        x: &DtInput<'_>,
        kernels: Kernels,
        want_attention: bool,
    ) -> Result<DtPolicyOutput> {
        let (seqs, per_step, c) = self.embedded_tokens(x, kernels)?;
        let (b, k, n, _) = x.obs.dims4()?;
        let tokens = seqs.dim(1)?;
        // Observation tokens of the last step: one per agent in the joint sequence, the
        // agent's own in each of the independent ones.
        let agents = match self.config.agent_mode {
            AgentMode::Joint => n,
            AgentMode::Independent => 1,
        };
        let first_obs = (k - 1) * per_step + c;
        let queries: Vec<usize> = (0..agents)
            .map(|a| first_obs + 2 * a)
            .chain([tokens - 1])
            .collect();
        let (h, attention) =
            self.transformer
                .forward_at(&seqs, kernels, want_attention, &queries)?;
        let obs_tokens = h
            .narrow(1, 0, agents)?
            .reshape((b, 1, n, self.config.d_model))?;
        let (action, log_std) = self.policy_heads(&obs_tokens, kernels)?;
        Ok(DtPolicyOutput {
            action,
            log_std,
            attention,
        })
    }

    /// The token sequences (before the embedding layer norm), their tokens per step and
    /// conditioning tokens per step, as one fused op ([`kernels::joint_tokens`]).
    fn joint_tokens(&self, x: &DtInput<'_>) -> Result<(Tensor, usize, usize)> {
        fn part(l: &Linear) -> Result<(&Tensor, &Tensor)> {
            let bias = l.bias().ok_or_else(|| ModelError::Input {
                name: "model",
                message: "an embedding without bias".into(),
            })?;
            Ok((l.weight(), bias))
        }
        let action = match (&self.action_discrete, &self.action_continuous) {
            (Some(e), _) => kernels::ActionEmbedding::Table(e.embeddings()),
            (_, Some(l)) => {
                let (w, b) = part(l)?;
                kernels::ActionEmbedding::Linear(w, b)
            }
            _ => unreachable!("one action embedding exists"),
        };
        let weights = kernels::TokenWeights {
            rtg: part(&self.rtg)?,
            stg: self.stg.as_ref().map(part).transpose()?,
            obs: part(&self.obs)?,
            action,
            time: self.time.embeddings(),
            agent: self.agent.embeddings(),
        };
        let c = 1 + usize::from(self.stg.is_some());
        let seqs = kernels::joint_tokens(x, &weights)?;
        Ok((seqs, c + 2 * self.task.n_agents, c))
    }

    /// [`joint_tokens`](Self::joint_tokens) (and the independent mode's sequences) composed
    /// of candle ops.
    fn composed_tokens(&self, x: &DtInput<'_>, kernels: Kernels) -> Result<(Tensor, usize, usize)> {
        let (b, k, n, _) = x.obs.dims4()?;
        let d = self.config.d_model;
        // Embeddings, each [B, K, *, d].
        // Steps past the table share its last row, as in incremental decoding (`time_of`).
        let last_time = (self.config.max_timestep - 1) as f64;
        let timesteps = x.timesteps.clamp(0f64, last_time)?;
        let time = self.time.forward(&timesteps)?.unsqueeze(2)?; // [B, K, 1, d]
        let next_time = (x.timesteps.narrow(1, k - 1, 1)? + 1.0)?.clamp(0f64, last_time)?;
        let next_time = self.time.forward(&next_time.to_dtype(DType::U32)?)?; // [B, 1, d]
        let agent = self.agent.forward(x.agent_ids)?.unsqueeze(1)?; // [B, 1, N, d]
        let rtg = forward_linear(&self.rtg, &x.rtg.unsqueeze(2)?, kernels)?.unsqueeze(2)?; // [B, K, 1, d]
        let obs = forward_linear(&self.obs, x.obs, kernels)?.broadcast_add(&agent)?;
        let act = match (&self.action_discrete, &self.action_continuous) {
            (Some(e), _) => {
                check("actions", x.actions, &[b, k, n])?;
                e.forward(x.actions)?
            }
            (_, Some(l)) => forward_linear(l, x.actions, kernels)?,
            _ => unreachable!("one action embedding exists"),
        }
        .broadcast_add(&agent)?;
        let mut cond = vec![rtg];
        if let Some(stg) = &self.stg {
            cond.push(forward_linear(stg, x.stg, kernels)?.unsqueeze(2)?);
        }
        let c = cond.len();
        let next_rtg = forward_linear(&self.rtg, &x.next_rtg.reshape((b, 1, 1))?, kernels)?; // [B, 1, d]
        let mut next_cond = vec![next_rtg];
        if let Some(stg) = &self.stg {
            next_cond.push(forward_linear(stg, &x.next_stg.unsqueeze(1)?, kernels)?);
        }
        let next_cond = Tensor::cat(&next_cond, 1)?.broadcast_add(&next_time)?; // [B, c, d]
        let cond = Tensor::cat(&cond, 2)?; // [B, K, c, d]

        // Token sequences and the transformer.
        let (seqs, per_step) = match self.config.agent_mode {
            AgentMode::Joint => {
                let agents = Tensor::stack(&[&obs, &act], 3)?.reshape((b, k, 2 * n, d))?;
                let steps = Tensor::cat(&[&cond, &agents], 2)?.broadcast_add(&time)?; // [B, K, c + 2N, d]
                let p = c + 2 * n;
                (
                    Tensor::cat(&[&steps.reshape((b, k * p, d))?, &next_cond], 1)?,
                    p,
                )
            }
            AgentMode::Independent => {
                // [B, K, N, c + 2, d] -> [B * N, K * (c + 2), d]
                let cond_n = cond.unsqueeze(2)?.broadcast_as((b, k, n, c, d))?;
                let own = Tensor::stack(&[&obs, &act], 3)?; // [B, K, N, 2, d]
                let steps = Tensor::cat(&[&cond_n, &own], 3)?.broadcast_add(&time.unsqueeze(3)?)?;
                let p = c + 2;
                let steps = steps.permute((0, 2, 1, 3, 4))?.reshape((b * n, k * p, d))?;
                let next_n = next_cond
                    .unsqueeze(1)?
                    .broadcast_as((b, n, c, d))?
                    .reshape((b * n, c, d))?;
                (Tensor::cat(&[&steps, &next_n], 1)?, p)
            }
        };
        Ok((seqs, per_step, c))
    }

    /// The checked input's token sequences after the embedding layer norm, their tokens per
    /// step and conditioning tokens per step.
    fn embedded_tokens(&self, x: &DtInput<'_>, kernels: Kernels) -> Result<(Tensor, usize, usize)> {
        let (b, k, n, o) = x.obs.dims4()?;
        let t = &self.task;
        let s = t.n_safety;
        if n != t.n_agents || o != t.obs_dim || k > self.config.context_len || k == 0 {
            return Err(ModelError::Input {
                name: "obs",
                message: format!(
                    "shape {:?}, expected [B, K <= {}, {}, {}]",
                    x.obs.dims(),
                    self.config.context_len,
                    t.n_agents,
                    t.obs_dim
                ),
            });
        }
        check("rtg", x.rtg, &[b, k])?;
        check("stg", x.stg, &[b, k, s])?;
        check("timesteps", x.timesteps, &[b, k])?;
        check("next_rtg", x.next_rtg, &[b])?;
        check("next_stg", x.next_stg, &[b, s])?;
        check("agent_ids", x.agent_ids, &[b, n])?;
        let (seqs, per_step, c) = match (kernels, self.config.agent_mode) {
            (Kernels::Fused, AgentMode::Joint) => self.joint_tokens(x)?,
            _ => self.composed_tokens(x, kernels)?,
        };
        let seqs = self.embed_ln.forward(&seqs.contiguous()?, kernels)?;
        Ok((seqs, per_step, c))
    }

    /// The action head's outputs (and the bounded log-std's) on observation tokens
    /// `[B, K, N, d]`.
    fn policy_heads(
        &self,
        obs_tokens: &Tensor,
        kernels: Kernels,
    ) -> Result<(Tensor, Option<Tensor>)> {
        let obs_tokens = obs_tokens.contiguous()?;
        let action = forward_linear(&self.action_head, &obs_tokens, kernels)?;
        let log_std = match &self.log_std_head {
            Some(head) => {
                // tanh into [log_std_min, log_std_max] (ODT's bounded log-std).
                let (lo, hi) = (
                    f64::from(self.config.log_std_min),
                    f64::from(self.config.log_std_max),
                );
                let raw = forward_linear(head, &obs_tokens, kernels)?.tanh()?;
                Some(((raw + 1.0)? * (0.5 * (hi - lo)))?.affine(1.0, lo)?)
            }
            None => None,
        };
        Ok((action, log_std))
    }

    fn forward_steps(
        &self,
        x: &DtInput<'_>,
        kernels: Kernels,
        want_attention: bool,
        last_only: bool,
    ) -> Result<DtOutput> {
        let (seqs, per_step, c) = self.embedded_tokens(x, kernels)?;
        let (b, k, n, _) = x.obs.dims4()?;
        let t = &self.task;
        let s = t.n_safety;
        let d = self.config.d_model;
        // The steps whose predictions come out.
        let (k, h, attention) = if last_only {
            let tokens = seqs.dim(1)?;
            let queries: Vec<usize> = (tokens - (per_step + c)..tokens).collect();
            let (h, attention) =
                self.transformer
                    .forward_at(&seqs, kernels, want_attention, &queries)?;
            (1, h, attention)
        } else {
            let (h, attention) = self.transformer.forward(&seqs, kernels, want_attention)?;
            (k, h, attention)
        };

        // Token outputs back to [B, K, N, 2, d] (observation, action) and the value tokens.
        let (agents_out, value_tokens) = match self.config.agent_mode {
            AgentMode::Joint => {
                let steps = h.narrow(1, 0, k * per_step)?.reshape((b, k, per_step, d))?;
                let agents = steps.narrow(2, c, 2 * n)?.reshape((b, k, n, 2, d))?;
                let values = steps.narrow(2, c - 1, 1)?.squeeze(2)?; // [B, K, d]
                let last = h.narrow(1, k * per_step + c - 1, 1)?; // [B, 1, d]
                (agents, Tensor::cat(&[&values, &last], 1)?)
            }
            AgentMode::Independent => {
                let steps = h
                    .narrow(1, 0, k * per_step)?
                    .reshape((b, n, k, per_step, d))?;
                let agents = steps.narrow(3, c, 2)?.permute((0, 2, 1, 3, 4))?; // [B, K, N, 2, d]
                // Every agent's sequence has its own value query: average them per step.
                let values = steps.narrow(3, c - 1, 1)?.squeeze(3)?.mean(1)?; // [B, K, d]
                let last = h
                    .narrow(1, k * per_step + c - 1, 1)?
                    .reshape((b, n, 1, d))?
                    .mean(1)?;
                (agents, Tensor::cat(&[&values, &last], 1)?)
            }
        };
        let obs_tokens = agents_out.narrow(3, 0, 1)?.squeeze(3)?.contiguous()?;
        let act_tokens = agents_out.narrow(3, 1, 1)?.squeeze(3)?.contiguous()?;
        let (action, log_std) = self.policy_heads(&obs_tokens, kernels)?;
        Ok(DtOutput {
            action,
            log_std,
            q: forward_linear(&self.q_head, &act_tokens, kernels)?.squeeze(D::Minus1)?,
            value: forward_linear(&self.value_head, &value_tokens.contiguous()?, kernels)?
                .squeeze(D::Minus1)?,
            cost: forward_linear(&self.cost_head, &act_tokens, kernels)?,
            action_cost: match (&self.action_cost_head, t.action) {
                (Some(head), ActionKind::Discrete { n: actions }) => Some(
                    forward_linear(head, &obs_tokens, kernels)?.reshape((b, k, n, actions, s))?,
                ),
                _ => None,
            },
            attention,
        })
    }
}

/// Logits with unavailable actions at `-inf`, so their probability is exactly 0. Rows with no
/// available action at all (padding) are left unmasked, so they stay finite.
///
/// # Shapes
/// - `logits`: `[..., n]` f32; `avail`: `[..., n]` u8 (nonzero = available)
pub fn masked_logits(logits: &Tensor, avail: &Tensor) -> Result<Tensor> {
    let avail = avail.to_dtype(DType::U8)?;
    let any = avail
        .to_dtype(DType::F32)?
        .sum_keepdim(D::Minus1)?
        .gt(0.0)?;
    let keep = avail.broadcast_maximum(&any.eq(0.0)?.to_dtype(DType::U8)?)?;
    let neg = Tensor::full(f32::NEG_INFINITY, logits.shape(), logits.device())?;
    Ok(keep.where_cond(logits, &neg)?)
}

/// Sets every variable of `varmap` from `seed` alone, by the model's initialisation rule:
/// `N(0, 0.02)` matrices and embedding tables, zero biases, unit norm scales.
///
/// candle draws initial weights from an unseeded generator on the CPU; training calls this
/// right after building a model so that the same seed gives the same run. Each variable's
/// draws depend only on the seed and its name, not on what else the model holds.
pub fn reinitialise(varmap: &candle_nn::VarMap, seed: u64) -> Result<()> {
    reinitialise_with(varmap, seed, |_, _| 0.02)
}

/// [`reinitialise`] with the standard deviation of every matrix chosen by `std(name, dims)`
/// (e.g. He initialisation `sqrt(2 / fan_in)` for ReLU networks).
pub fn reinitialise_with(
    varmap: &candle_nn::VarMap,
    seed: u64,
    std: impl Fn(&str, &[usize]) -> f64,
) -> Result<()> {
    let data = varmap.data().lock().unwrap_or_else(|e| e.into_inner());
    for (name, var) in data.iter() {
        let t = var.as_tensor();
        let n = t.elem_count();
        let values: Vec<f32> = match t.rank() {
            1 if name.ends_with("weight") => vec![1.0; n],
            1 => vec![0.0; n],
            _ => {
                let mut values = vec![0f32; n];
                fill_seeded_normal(name, seed, std(name, t.dims()), &mut values);
                values
            }
        };
        let fresh = Tensor::from_vec(values, t.shape(), t.device())?.to_dtype(t.dtype())?;
        var.set(&fresh)?;
    }
    Ok(())
}

/// Fills `out` with `N(0, sd^2)` draws from a stream that depends on `seed` and on the
/// parameter's `name` only (so that adding a parameter does not change the others' draws).
pub(crate) fn fill_seeded_normal(name: &str, seed: u64, sd: f64, out: &mut [f32]) {
    use rand::SeedableRng;
    // FNV-1a of the name, mixed with the seed.
    let h = name.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
    });
    let mut rng = rand::rngs::StdRng::seed_from_u64(h ^ seed.rotate_left(17));
    for v in out {
        *v = (sd * standard_normal(&mut rng)) as f32;
    }
}

/// One standard normal draw from two uniforms (Box-Muller).
pub(crate) fn standard_normal<R: rand::Rng + ?Sized>(rng: &mut R) -> f64 {
    let (u1, u2) = (1.0 - rng.random::<f64>(), rng.random::<f64>());
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// The weights as plain buffers, for the incremental decoder.
impl DecisionTransformer {
    pub(crate) fn decoder_weights(&self) -> Result<crate::decode::Weights> {
        use crate::decode::Dense;
        let table = |e: &Embedding| -> Result<Vec<f32>> {
            Ok(e.embeddings().flatten_all()?.to_vec1::<f32>()?)
        };
        let (ln_w, ln_b, ln_eps) = self.embed_ln.parts();
        let (blocks, ln_f, ln_f_eps) = self.transformer.flat()?;
        Ok(crate::decode::Weights {
            rtg: Dense::of(&self.rtg)?,
            stg: self.stg.as_ref().map(Dense::of).transpose()?,
            obs: Dense::of(&self.obs)?,
            action_table: self.action_discrete.as_ref().map(table).transpose()?,
            action_linear: self.action_continuous.as_ref().map(Dense::of).transpose()?,
            time: table(&self.time)?,
            agent: table(&self.agent)?,
            embed_ln: [ln_w.to_vec1()?, ln_b.to_vec1()?],
            embed_ln_eps: ln_eps,
            blocks,
            ln_f,
            ln_f_eps,
            action_head: Dense::of(&self.action_head)?,
            log_std_head: self.log_std_head.as_ref().map(Dense::of).transpose()?,
            q_head: Dense::of(&self.q_head)?,
            value_head: Dense::of(&self.value_head)?,
            cost_head: Dense::of(&self.cost_head)?,
        })
    }
}
