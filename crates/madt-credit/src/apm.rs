//! The Agent Prioritization Module's arithmetic (eqs. 2 and 3 of the paper), as pure tensor
//! functions: attention-derived credit `alpha`, advantages `A = alpha (Q - V)`, per-agent
//! contributions `c^n = sum_t A`, and bounded AWR-style loss weights.
//!
//! `alpha_t^n` is the last layer's attention mass from the value query of step `t+1` (its STG
//! token, the first query that sees every action of step `t` under the causal mask) onto agent
//! `n`'s action token at step `t`, averaged over heads and renormalised over the agents.

use candle_core::{D, Tensor};

use crate::{ApmError, CreditError};

/// Token positions of the joint layout `[cond..., o^p1, a^p1, ..., o^pN, a^pN]` per step,
/// with the next step's conditioning tokens after the last step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct JointLayout {
    /// Conditioning tokens per step (RTG, and STG when used).
    pub cond_tokens: usize,
    /// Agents `N`.
    pub n_agents: usize,
    /// Steps `K` in the window.
    pub steps: usize,
}

impl JointLayout {
    /// Tokens per step.
    pub fn per_step(&self) -> usize {
        self.cond_tokens + 2 * self.n_agents
    }

    /// Tokens of the whole sequence (including the next step's conditioning).
    pub fn tokens(&self) -> usize {
        self.steps * self.per_step() + self.cond_tokens
    }

    /// Position of the action token of the agent acting `k`-th at step `t`.
    pub fn action(&self, t: usize, k: usize) -> usize {
        t * self.per_step() + self.cond_tokens + 2 * k + 1
    }

    /// Position of the value query of step `t` (its last conditioning token); `t = steps` is
    /// the conditioning after the window.
    pub fn value_query(&self, t: usize) -> usize {
        t * self.per_step() + self.cond_tokens - 1
    }
}

/// `alpha [B, K, N]` from the last layer's attention `[B, heads, L, L]`.
pub fn alpha(attention: &Tensor, layout: &JointLayout) -> Result<Tensor, ApmError> {
    let (b, _h, l, l2) = attention.dims4()?;
    if l != layout.tokens() || l2 != l {
        return Err(ApmError::Input {
            name: "attention",
            message: format!(
                "{:?} does not fit {} tokens",
                attention.dims(),
                layout.tokens()
            ),
        });
    }
    let mean = attention.mean(1)?; // [B, L, L]
    let (k, n) = (layout.steps, layout.n_agents);
    let mut rows = Vec::with_capacity(k);
    for t in 0..k {
        let query = mean.narrow(1, layout.value_query(t + 1), 1)?.squeeze(1)?; // [B, L]
        let keys: Vec<Tensor> = (0..n)
            .map(|a| query.narrow(1, layout.action(t, a), 1))
            .collect::<Result<_, _>>()?;
        rows.push(Tensor::cat(&keys, 1)?); // [B, N]
    }
    let raw = Tensor::stack(&rows, 1)?; // [B, K, N]
    let total = (raw.sum_keepdim(D::Minus1)? + 1e-12)?;
    debug_assert_eq!(raw.dims(), &[b, k, n]);
    Ok(raw.broadcast_div(&total)?)
}

/// `alpha [B, N]` of the window's last step alone, from the last layer's attention of some
/// tokens' queries `[B, heads, q, L]` whose last row is the value query after the window (the
/// last token), as a model that computes only a few tokens gives it (the Decision
/// Transformer's `forward_last_step` or `forward_last_policy`): the last step of [`alpha`] on
/// the full attention.
pub fn alpha_last_step(attention: &Tensor, layout: &JointLayout) -> Result<Tensor, ApmError> {
    let (_b, _h, q, l) = attention.dims4()?;
    if l != layout.tokens() || q == 0 || q > l || layout.steps == 0 {
        return Err(ApmError::Input {
            name: "attention",
            message: format!(
                "{:?} does not fit the last queries over {} tokens",
                attention.dims(),
                layout.tokens()
            ),
        });
    }
    let query = attention.narrow(2, q - 1, 1)?.squeeze(2)?.mean(1)?; // [B, L]
    let last = layout.steps - 1;
    let keys: Vec<Tensor> = (0..layout.n_agents)
        .map(|a| query.narrow(1, layout.action(last, a), 1))
        .collect::<Result<_, _>>()?;
    let raw = Tensor::cat(&keys, 1)?; // [B, N]
    let total = (raw.sum_keepdim(D::Minus1)? + 1e-12)?;
    Ok(raw.broadcast_div(&total)?)
}

/// `A = alpha * (Q - V)` with `V [B, K]` broadcast over agents (eq. 2).
pub fn advantage(alpha: &Tensor, q: &Tensor, v: &Tensor) -> Result<Tensor, ApmError> {
    if alpha.dims() != q.dims() || v.dims() != &alpha.dims()[..2] {
        return Err(ApmError::Input {
            name: "q",
            message: format!(
                "alpha {:?}, q {:?}, v {:?} must be [B, K, N], [B, K, N], [B, K]",
                alpha.dims(),
                q.dims(),
                v.dims()
            ),
        });
    }
    Ok((alpha * q.broadcast_sub(&v.unsqueeze(2)?)?)?)
}

/// Per-agent contributions `c^n = sum_t A_t^n` over real steps (`mask [B, K]`, eq. 3): `[B, N]`.
pub fn contributions(advantage: &Tensor, mask: &Tensor) -> Result<Tensor, ApmError> {
    Ok(advantage.broadcast_mul(&mask.unsqueeze(2)?)?.sum(1)?)
}

/// Bounded loss weights `clip(exp(A / beta), 0, w_max)`, without gradient (AWR-style).
pub fn loss_weights(advantage: &Tensor, beta: f64, w_max: f64) -> Result<Tensor, ApmError> {
    if !(beta.is_finite() && beta > 0.0 && w_max.is_finite() && w_max > 0.0) {
        return Err(ApmError::Input {
            name: "beta",
            message: format!("beta {beta} and w_max {w_max} must be finite and > 0"),
        });
    }
    Ok((advantage.detach() / beta)?
        .clamp(f64::MIN, w_max.ln())?
        .exp()?)
}

/// Running contributions over an episode, for ordering agents online.
#[derive(Debug, Clone, PartialEq)]
pub struct ContributionTracker {
    sums: Vec<f32>,
}

impl ContributionTracker {
    /// A tracker for `n` agents at the start of an episode.
    pub fn new(n: usize) -> Self {
        Self { sums: vec![0.0; n] }
    }

    /// Adds one step's advantages (one per agent, in agent-id order).
    pub fn update(&mut self, advantages: &[f32]) -> Result<(), CreditError> {
        if let Some((agent, &value)) = advantages.iter().enumerate().find(|(_, a)| !a.is_finite()) {
            return Err(CreditError::NonFinite { agent, value });
        }
        if advantages.len() != self.sums.len() {
            return Err(CreditError::WrongLength {
                expected: self.sums.len(),
                got: advantages.len(),
            });
        }
        self.sums
            .iter_mut()
            .zip(advantages)
            .for_each(|(s, a)| *s += a);
        Ok(())
    }

    /// The contributions so far.
    pub fn contributions(&self) -> &[f32] {
        &self.sums
    }

    /// The priority order they imply (an error if a sum overflowed to infinity).
    pub fn order(&self) -> Result<crate::AgentOrder, CreditError> {
        crate::AgentOrder::by_contribution(&self.sums)
    }

    /// Back to zero.
    pub fn reset(&mut self) {
        self.sums.fill(0.0);
    }
}
