//! The offline loss of SO2-MADT (Algorithm 1 with eq. 4):
//!
//! `L = L_action(APM-weighted) + c_q L_Q + c_v L_V + c_c L_cost + P_safety`
//!
//! - `L_action`: cross-entropy over the available actions (discrete) or Gaussian NLL
//!   (continuous) of the data's actions, each agent-step weighted by the APM's bounded
//!   `w = clip(exp(A / beta), 0, w_max)` with `A = alpha (Q - V)` (eq. 2), the weights
//!   normalised to mean 1 over the batch's real agent-steps so that the weighting shifts the
//!   emphasis between agent-steps without changing the loss scale;
//! - `L_Q`, `L_V`: regression of the Q head (each agent's action token) and the value head
//!   (each step's value query) onto the scaled return-to-go;
//! - `L_cost`: regression of the cost heads onto the cost-to-go divided by `V`: the cost head
//!   on each agent's action token, and (discrete) the per-action cost head at the taken action;
//! - `P_safety` (madt-safety): `lambda . mean_t sum_s max(0, v_{t-1} + E_{a~pi}[C] - V)`. For
//!   discrete actions the expectation is exact: `E[C] = mean_n sum_a pi(a | tau, o^n) C(a)`
//!   with the per-action cost head, so its gradient moves each agent's probability toward the
//!   actions predicted to cost less, and stops once the prediction is within budget. For
//!   continuous actions it is the score-function estimate on the data's actions, with the
//!   mean over agents as baseline: `E[C]` enters as `C + (C^n - mean C) (pi / sg(pi) - 1)`.
//!   The cost heads learn only from `L_cost`, not from the penalty (they could otherwise
//!   lower the penalty by predicting less cost).

use candle_core::{D, DType, Device, Tensor};
use madt_credit::{AgentOrder, JointLayout, advantage, alpha, contributions, loss_weights};
use madt_data::{Batch, EpisodeDims};
use madt_model::{
    AgentMode, DecisionTransformer, DtInput, DtOutput, Kernels, gaussian_log_prob, masked_logits,
};
use madt_ppo::{Alone, Collective};
use madt_safety::SafetyPenalty;

use super::config::LossConfig;

/// One batch on the device, agents permuted into each window's acting order.
#[derive(Debug)]
pub struct BatchTensors {
    /// `[B, K, N, obs]`.
    pub obs: Tensor,
    /// `[B, K, N]` u32 or `[B, K, N, dim]` f32.
    pub actions: Tensor,
    /// `[B, K, N, n]` u8 (discrete only).
    pub avail: Option<Tensor>,
    /// `[B, K]`.
    pub rtg: Tensor,
    /// `[B, K, S]`.
    pub stg: Tensor,
    /// `[B, K, S]` cost accumulated before each step.
    pub prior_cost: Tensor,
    /// `[B, K, S]` cost-to-go divided by `V`.
    pub cost_to_go: Tensor,
    /// `[B, K]` u32.
    pub timesteps: Tensor,
    /// `[B, K]`.
    pub mask: Tensor,
    /// `[B]`.
    pub next_rtg: Tensor,
    /// `[B, S]`.
    pub next_stg: Tensor,
    /// `[B, N]` u32 agent id at each acting position.
    pub agent_ids: Tensor,
}

impl BatchTensors {
    /// The batch with window `b`'s agents in `orders[b]` (acting position -> agent id).
    pub fn new(
        batch: &Batch,
        dims: &EpisodeDims,
        limits: &[f32],
        orders: &[AgentOrder],
        device: &Device,
    ) -> candle_core::Result<Self> {
        let (b, k, n, s) = (
            batch.batch_size,
            batch.context_len,
            dims.n_agents,
            dims.n_safety,
        );
        let o = dims.obs_dim;
        let permute = |src: &[f32], width: usize| -> Vec<f32> {
            let mut out = vec![0f32; src.len()];
            for (w, order) in orders.iter().enumerate().take(b) {
                let order = order.as_slice();
                for t in 0..k {
                    let row = (w * k + t) * n;
                    for (pos, &agent) in order.iter().enumerate() {
                        out[(row + pos) * width..(row + pos + 1) * width].copy_from_slice(
                            &src[(row + agent) * width..(row + agent + 1) * width],
                        );
                    }
                }
            }
            out
        };
        let obs = Tensor::from_vec(permute(&batch.obs, o), (b, k, n, o), device)?;
        let (actions, avail) = if dims.discrete {
            let a: Vec<f32> = batch.actions.iter().map(|&x| x as f32).collect();
            let a: Vec<u32> = permute(&a, 1).iter().map(|&x| x as u32).collect();
            let na = dims.action_dim;
            let m: Vec<f32> = batch.avail.iter().map(|&x| f32::from(x)).collect();
            let m: Vec<u8> = permute(&m, na).iter().map(|&x| x as u8).collect();
            (
                Tensor::from_vec(a, (b, k, n), device)?,
                Some(Tensor::from_vec(m, (b, k, n, na), device)?),
            )
        } else {
            let dim = dims.action_dim / n;
            (
                Tensor::from_vec(permute(&batch.actions_f32, dim), (b, k, n, dim), device)?,
                None,
            )
        };
        let ctg: Vec<f32> = batch
            .cost_to_go
            .iter()
            .enumerate()
            .map(|(i, c)| c / limits[i % s])
            .collect();
        let ids: Vec<u32> = orders
            .iter()
            .flat_map(|o| o.as_slice().iter().map(|&a| a as u32))
            .collect();
        Ok(Self {
            obs,
            actions,
            avail,
            rtg: Tensor::from_slice(&batch.rtg, (b, k), device)?,
            stg: Tensor::from_slice(&batch.stg, (b, k, s), device)?,
            prior_cost: Tensor::from_slice(&batch.prior_cost, (b, k, s), device)?,
            cost_to_go: Tensor::from_vec(ctg, (b, k, s), device)?,
            timesteps: Tensor::from_slice(&batch.timesteps, (b, k), device)?,
            mask: Tensor::from_slice(&batch.mask, (b, k), device)?,
            next_rtg: Tensor::from_slice(&batch.next_rtg, b, device)?,
            next_stg: Tensor::from_slice(&batch.next_stg, (b, s), device)?,
            agent_ids: Tensor::from_vec(ids, (b, n), device)?,
        })
    }

    /// The model's view of the batch.
    pub fn input(&self) -> DtInput<'_> {
        DtInput {
            obs: &self.obs,
            actions: &self.actions,
            rtg: &self.rtg,
            stg: &self.stg,
            timesteps: &self.timesteps,
            next_rtg: &self.next_rtg,
            next_stg: &self.next_stg,
            agent_ids: &self.agent_ids,
        }
    }
}

/// The loss and its terms.
#[derive(Debug)]
pub struct OfflineLoss {
    /// The scalar to differentiate (this process's share of it, in a batch split across
    /// processes).
    pub total: Tensor,
    /// Its value over the whole batch (every process's share added).
    pub total_value: f32,
    /// Terms (unweighted, except that the action term carries the APM weights).
    pub action: f32,
    /// Q-head regression.
    pub q: f32,
    /// Value-head regression.
    pub value: f32,
    /// Cost-head regression.
    pub cost: f32,
    /// The safety penalty (with its lambda).
    pub penalty: f32,
    /// Mean predicted episode cost `v_{t-1} + E[C]` per kind over real steps (what an
    /// adaptive multiplier compares with `V`).
    pub predicted_cost: Vec<f64>,
    /// Largest APM weight in the batch (1 without weighting).
    pub max_weight: f32,
}

fn scalar(t: &Tensor) -> candle_core::Result<f32> {
    t.to_dtype(DType::F32)?.to_scalar::<f32>()
}

/// `sum(x * mask) / max(1, count)`, `mask` broadcast to `x`: the mean over the real entries
/// of a batch that holds `count` of them, over every process's share.
fn masked_mean_of(x: &Tensor, mask: &Tensor, count: f64) -> candle_core::Result<Tensor> {
    let m = mask.broadcast_as(x.shape())?;
    (x * m)?.sum_all()? / count.max(1.0)
}

/// The real entries of `mask` broadcast to `shape`, summed over every process's share.
fn count_across(
    mask: &Tensor,
    shape: &candle_core::Shape,
    across: &dyn Collective,
) -> candle_core::Result<f64> {
    let mut count = [f64::from(
        mask.broadcast_as(shape)?.sum_all()?.to_scalar::<f32>()?,
    )];
    across.sum(&mut count);
    Ok(count[0])
}

/// `alpha [B, K, N]`: the APM's credit, or uniform where agents do not attend to each other.
fn credit(model: &DecisionTransformer, out: &DtOutput) -> anyhow::Result<Tensor> {
    let (b, k, n) = out.q.dims3()?;
    match (model.config().agent_mode, &out.attention) {
        (AgentMode::Joint, Some(att)) => {
            let layout = JointLayout {
                cond_tokens: model.config().conditioning_tokens(),
                n_agents: n,
                steps: k,
            };
            Ok(alpha(att, &layout)?)
        }
        _ => Ok(Tensor::full(1.0 / n as f32, (b, k, n), out.q.device())?),
    }
}

/// Each window's acting order from a no-grad pass with agents in id order: agents by
/// descending contribution `c^n = sum_t A_t^n` over the window's real steps.
pub fn window_orders(
    model: &DecisionTransformer,
    batch: &Batch,
    dims: &EpisodeDims,
    limits: &[f32],
    device: &Device,
) -> anyhow::Result<Vec<AgentOrder>> {
    let identity = vec![AgentOrder::identity(dims.n_agents); batch.batch_size];
    if model.config().agent_mode == AgentMode::Independent {
        return Ok(identity);
    }
    let x = BatchTensors::new(batch, dims, limits, &identity, device)?;
    let out = model.forward(&x.input(), Kernels::Fused, true)?;
    let k = batch.context_len;
    let a = advantage(&credit(model, &out)?, &out.q, &out.value.narrow(1, 0, k)?)?;
    let c = contributions(&a, &x.mask)?.to_vec2::<f32>()?;
    Ok(c.iter()
        .map(|row| AgentOrder::by_contribution(row))
        .collect::<Result<_, _>>()?)
}

/// The loss on one batch.
///
/// `lambda` is the penalty's multiplier per kind (all 0 or `penalty = None` skips it).
pub fn offline_loss(
    model: &DecisionTransformer,
    x: &BatchTensors,
    config: &LossConfig,
    penalty: Option<(&SafetyPenalty, &[f32])>,
    limits: &Tensor,
) -> anyhow::Result<OfflineLoss> {
    offline_loss_across(model, x, config, penalty, limits, &Alone)
}

/// [`offline_loss`] of this process's share of a batch split across processes: every mean
/// is over the whole batch's real entries and the APM weights are normalised by the whole
/// batch's mean, so that the processes' losses (and their gradients) add up to the whole
/// batch's; the terms it reports are the whole batch's.
pub fn offline_loss_across(
    model: &DecisionTransformer,
    x: &BatchTensors,
    config: &LossConfig,
    penalty: Option<(&SafetyPenalty, &[f32])>,
    limits: &Tensor,
    across: &dyn Collective,
) -> anyhow::Result<OfflineLoss> {
    let (b, k, n, _) = x.obs.dims4()?;
    let joint = model.config().agent_mode == AgentMode::Joint;
    let out = model.forward(&x.input(), Kernels::Fused, config.apm_weights && joint)?;
    let mask = &x.mask; // [B, K]
    let mask_n = mask.unsqueeze(2)?.broadcast_as((b, k, n))?.contiguous()?;
    let agent_steps = count_across(&mask_n, mask_n.shape(), across)?;
    let masked_mean = |x: &Tensor, m: &Tensor| masked_mean_of(x, m, agent_steps);

    // Log-likelihood of the data's actions, [B, K, N].
    let mut log_prob_all = None; // [B, K, N, A], discrete
    let log_prob = match (&x.avail, &out.log_std) {
        (Some(avail), None) => {
            let logits = masked_logits(&out.action, avail)?;
            let lp = candle_nn::ops::log_softmax(&logits, D::Minus1)?;
            let taken = lp.gather(&x.actions.unsqueeze(3)?, 3)?.squeeze(3)?;
            log_prob_all = Some(lp);
            taken
        }
        (None, Some(log_std)) => gaussian_log_prob(&out.action, log_std, &x.actions)?,
        _ => anyhow::bail!("the batch's actions do not fit the model's action head"),
    };

    // APM weights from this pass's credit, Q and V (no gradient through them).
    let (weights, max_weight) = if config.apm_weights {
        let v = out.value.narrow(1, 0, k)?;
        let a = advantage(&credit(model, &out)?, &out.q.detach(), &v.detach())?;
        let w = loss_weights(&a, config.apm_beta, config.apm_w_max)?;
        let mean = if across.size() == 1 {
            scalar(&masked_mean(&w, &mask_n)?)?
        } else {
            let mut sum = [f64::from(scalar(&(&w * &mask_n)?.sum_all()?)?)];
            across.sum(&mut sum);
            (sum[0] / agent_steps.max(1.0)) as f32
        }
        .max(1e-6);
        let w = (w / f64::from(mean))?;
        let mut max = [f64::from(scalar(&(&w * &mask_n)?.max_all()?)?)];
        across.max(&mut max);
        (w, max[0] as f32)
    } else {
        (Tensor::ones((b, k, n), DType::F32, x.obs.device())?, 1.0)
    };
    let action = masked_mean(&(log_prob.neg()? * &weights)?, &mask_n)?;

    // Head regressions.
    let q = masked_mean(&out.q.broadcast_sub(&x.rtg.unsqueeze(2)?)?.sqr()?, &mask_n)?;
    let value_target = Tensor::cat(&[&x.rtg, &x.next_rtg.unsqueeze(1)?], 1)?;
    let value_mask = Tensor::cat(&[mask, &mask.narrow(1, k - 1, 1)?], 1)?;
    let value_steps = count_across(&value_mask, value_mask.shape(), across)?;
    let value = masked_mean_of(
        &(&out.value - value_target)?.sqr()?,
        &value_mask,
        value_steps,
    )?;
    let target = x.cost_to_go.unsqueeze(2)?; // [B, K, 1, S]
    let mut cost_err = out.cost.broadcast_sub(&target)?.sqr()?.mean(3)?; // [B, K, N]
    if let Some(per_action) = &out.action_cost {
        let s = per_action.dim(4)?;
        let index = x
            .actions
            .unsqueeze(3)?
            .unsqueeze(4)?
            .repeat((1, 1, 1, 1, s))?;
        let taken = per_action.gather(&index.contiguous()?, 3)?.squeeze(3)?; // [B, K, N, S]
        cost_err = (cost_err + taken.broadcast_sub(&target)?.sqr()?.mean(3)?)?;
    }
    let cost = masked_mean(&cost_err, &mask_n)?;

    // The safety penalty on E_{a ~ pi}[C] (cost units), [B, K, S].
    let predicted = out.cost.detach().broadcast_mul(limits)?; // [B, K, N, S]
    let expected = match &out.action_cost {
        Some(per_action) => {
            let probs = log_prob_all.as_ref().expect("discrete").exp()?; // [B, K, N, A]
            per_action
                .detach()
                .broadcast_mul(&probs.unsqueeze(4)?)?
                .sum(3)?
                .broadcast_mul(limits)?
                .mean(2)?
        }
        None => {
            let ratio = ((&log_prob - log_prob.detach())?.exp()? - 1.0)?; // value 0
            let mean = predicted.mean_keepdim(2)?;
            let centred = predicted.broadcast_sub(&mean)?;
            (mean.squeeze(2)? + centred.broadcast_mul(&ratio.unsqueeze(3)?)?.mean(2)?)?
        }
    };
    let predicted_episode = (&x.prior_cost + predicted.mean(2)?)?; // [B, K, S]
    let steps = count_across(mask, mask.shape(), across)?;
    let cost_sums = predicted_episode
        .broadcast_mul(&mask.unsqueeze(2)?)?
        .sum((0, 1))?;
    let predicted_cost = if across.size() == 1 {
        (cost_sums / steps.max(1.0))?
            .to_dtype(DType::F64)?
            .to_vec1::<f64>()?
    } else {
        let mut sums = cost_sums.to_dtype(DType::F64)?.to_vec1::<f64>()?;
        across.sum(&mut sums);
        sums.iter().map(|s| s / steps.max(1.0)).collect()
    };
    let penalty_term = match penalty {
        Some((p, lambda)) if lambda.iter().any(|l| *l > 0.0) => {
            let over = (across.size() > 1).then_some(steps);
            Some(p.forward_over(&x.prior_cost, &expected, mask, lambda, over)?)
        }
        _ => None,
    };

    let mut total = ((&action + (&q * config.q_coef)?)? + (&value * config.value_coef)?)?;
    total = (total + (&cost * config.cost_coef)?)?;
    let mut penalty_value = 0.0;
    if let Some(p) = &penalty_term {
        total = (total + p)?;
        penalty_value = scalar(p)?;
    }
    // Each process's terms are its share of the whole batch's sums: theirs added up.
    let mut values = [
        scalar(&total)?,
        scalar(&action)?,
        scalar(&q)?,
        scalar(&value)?,
        scalar(&cost)?,
        penalty_value,
    ]
    .map(f64::from);
    across.sum(&mut values);
    Ok(OfflineLoss {
        total_value: values[0] as f32,
        action: values[1] as f32,
        q: values[2] as f32,
        value: values[3] as f32,
        cost: values[4] as f32,
        penalty: values[5] as f32,
        predicted_cost,
        max_weight,
        total,
    })
}
