//! One COMA update on the latest batch of whole episodes (pymarl's `COMALearner.train` with
//! `critic_train_mode = "seq"`):
//!
//! 1. the agents' policy over every step of the batch, from each episode's start;
//! 2. the target critic's value of the joint action taken at every step, and the TD(lambda)
//!    targets `G_t = r_t + gamma (1 - terminated_t) ((1 - lambda) Q'_{t+1} + lambda G_{t+1})`,
//!    `G_L = Q'_L` at an episode's last state (0 where it terminated; where it was
//!    truncated, the value of a joint action drawn there from the policy, as pymarl's
//!    runner draws one);
//! 3. the critic, one Adam step per time step from the last back, each on the squared error
//!    of the taken actions' values against `G_t`, each step's values kept from before its own
//!    step moves the critic;
//! 4. the policy gradient with the counterfactual baseline of Foerster et al. (2018),
//!    `A^a = Q(s, u^{-a}, u^a) - sum_v pi^a(v) Q(s, u^{-a}, v)`, the loss
//!    `-sum mask (A^a log pi^a(u^a) + entropy_coef H(pi^a)) / sum mask` (epymarl's entropy
//!    term; pymarl has none), one Adam step on the agents' network;
//! 5. the target critic copied from the critic every `target_update_interval` critic steps.

use madt_model::FlatAdamW;
use madt_model::kernels::{
    FusedMlp, GruNet, GruNetTape, MlpTape, fused_gru_net, fused_mlp, he_std,
};
use rand::Rng;

use super::critic::CriticLayout;
use super::policy::{add_d_entropy, add_d_log_prob, entropy, policy, sample};
use crate::qmix::networks::InputLayout;
use crate::qmix::replay::EpisodeBatch;

/// The networks, the optimisers and the buffers an update reuses.
pub(crate) struct Learner {
    pub agent: GruNet,
    pub critic: FusedMlp,
    pub target_critic: FusedMlp,
    pub agent_opt: FlatAdamW,
    pub critic_opt: FlatAdamW,
    pub layout: InputLayout,
    pub critic_layout: CriticLayout,
    /// Critic steps taken (pymarl's `critic_training_steps`), and at the last target copy.
    pub critic_steps: u64,
    pub critic_steps_at_target: u64,
    tape: GruNetTape,
    critic_tape: MlpTape,
    target_tape: MlpTape,
    inputs: Vec<f32>,
    logits: Vec<f32>,
    soft: Vec<f32>,
    pi: Vec<f32>,
    joint: Vec<u32>,
    critic_inputs: Vec<f32>,
    target_q: Vec<f32>,
    targets: Vec<f32>,
    q_vals: Vec<f32>,
    d_q: Vec<f32>,
    d_logits: Vec<f32>,
    agent_grads: Vec<f32>,
    critic_grads: Vec<f32>,
    /// Rows through the networks over every update so far: what an update's FLOPs are
    /// counted from.
    pub rows: TrainedRows,
}

/// Rows the updates put through the networks.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct TrainedRows {
    /// Agent-steps through the policy network, trained.
    pub agent: u64,
    /// Agent-steps through the critic, trained (one critic step's rows at a time).
    pub critic: u64,
    /// Agent-steps through the target critic (forward only).
    pub target: u64,
}

/// What an update needs of its learner's config.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Settings {
    pub gamma: f32,
    pub td_lambda: f32,
    pub lr: f64,
    pub critic_lr: f64,
    pub target_update_interval: u64,
    pub entropy_coef: f64,
}

/// What an update measured (pymarl's `critic_loss`, `td_error_abs`, `q_taken_mean`,
/// `target_mean` averaged over its critic steps; `coma_loss`, `advantage_mean`, `pi_max`
/// and the agents' `grad_norm`).
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct StepStats {
    pub critic_loss: f64,
    pub td_error_abs: f64,
    pub q_taken_mean: f64,
    pub target_mean: f64,
    pub coma_loss: f64,
    pub advantage_mean: f64,
    pub pi_max: f64,
    /// The policy's mean entropy over the agent-steps played, nats.
    pub entropy: f64,
    pub grad_norm: f64,
}

/// The TD(lambda) targets of one agent over an episode of `L = rewards.len()` steps into
/// `out` `[L]`: `values` `[L + 1]` are the target critic's values of the actions taken (the
/// last, at the state after the last step, bootstraps unless the episode `terminated`).
pub(crate) fn lambda_returns(
    rewards: &[f32],
    values: &[f32],
    terminated: bool,
    (gamma, lambda): (f32, f32),
    out: &mut [f32],
) {
    let len = rewards.len();
    let mut g = if terminated { 0.0 } else { values[len] };
    for t in (0..len).rev() {
        let next = if t + 1 == len { g } else { values[t + 1] };
        let go_on = if terminated && t + 1 == len {
            0.0
        } else {
            gamma
        };
        g = rewards[t] + go_on * ((1.0 - lambda) * next + lambda * g);
        out[t] = g;
    }
}

/// COMA's counterfactual advantage of action `u`: its value less the policy's expected value
/// over the agent's actions with the others' held fixed, from `q` `[A]` (the critic's
/// `Q(s, u^{-a}, .)`) and `pi` `[A]`.
pub(crate) fn counterfactual_advantage(q: &[f32], pi: &[f32], u: usize) -> f64 {
    let baseline: f64 = q
        .iter()
        .zip(pi)
        .map(|(q, p)| f64::from(*q) * f64::from(*p))
        .sum();
    f64::from(q[u]) - baseline
}

impl Learner {
    /// Fresh networks for agents laid out as `layout` and a critic reading `critic_layout`:
    /// the agents' `rnn_hidden_dim` wide (their output near zero, a near-uniform policy), the
    /// critic's two hidden layers `critic_hidden_dim`, drawn from `seed`; Adam (epymarl's) on
    /// each, clipped at `grad_norm_clip`.
    pub(crate) fn fresh(
        layout: InputLayout,
        critic_layout: CriticLayout,
        (rnn_hidden_dim, critic_hidden_dim): (usize, usize),
        grad_norm_clip: f64,
        seed: u64,
    ) -> anyhow::Result<Self> {
        let mut agent = fused_gru_net(layout.width(), rnn_hidden_dim, layout.n_actions)?;
        agent.init(madt_envs::seed::derive_seed(seed, 0xC0A, 0), 0.01);
        let dims = [
            critic_layout.width(),
            critic_hidden_dim,
            critic_hidden_dim,
            layout.n_actions,
        ];
        let mut critic = fused_mlp(&dims)?;
        let last = critic.n_layers() - 1;
        critic.init(madt_envs::seed::derive_seed(seed, 0xC0A, 1), |l, fan_in| {
            he_std(l == last, fan_in, 1.0)
        });
        let adam = crate::qmix::update::epymarl_adam(grad_norm_clip);
        Ok(Self {
            agent_opt: FlatAdamW::new(agent.n_params(), Vec::new(), adam.clone())?,
            critic_opt: FlatAdamW::new(critic.n_params(), Vec::new(), adam)?,
            agent_grads: vec![0.0; agent.n_params()],
            critic_grads: vec![0.0; critic.n_params()],
            target_critic: critic.clone(),
            agent,
            critic,
            layout,
            critic_layout,
            critic_steps: 0,
            critic_steps_at_target: 0,
            tape: GruNetTape::default(),
            critic_tape: MlpTape::default(),
            target_tape: MlpTape::default(),
            inputs: Vec::new(),
            logits: Vec::new(),
            soft: Vec::new(),
            pi: Vec::new(),
            joint: Vec::new(),
            critic_inputs: Vec::new(),
            target_q: Vec::new(),
            targets: Vec::new(),
            q_vals: Vec::new(),
            d_q: Vec::new(),
            d_logits: Vec::new(),
            rows: TrainedRows::default(),
        })
    }

    /// One update on `batch` with the policy's uniform share `epsilon` (see the module's
    /// docs); `rng` draws the bootstrap actions of truncated episodes.
    pub(crate) fn step(
        &mut self,
        batch: &EpisodeBatch,
        c: &Settings,
        epsilon: f64,
        rng: &mut impl Rng,
    ) -> anyhow::Result<StepStats> {
        let (n, a) = (self.layout.n_agents, self.layout.n_actions);
        let (t_len, b) = (batch.steps, batch.episodes);
        let rows = b * n;
        let cells = (t_len + 1) * rows;
        let lengths: Vec<usize> = (0..b)
            .map(|e| (0..t_len).filter(|&t| batch.mask[t * b + e]).count())
            .collect();
        anyhow::ensure!(
            lengths.iter().all(|&l| l > 0),
            "a COMA batch of an episode without steps"
        );

        // 1. The policy at every step.
        self.layout.batch_inputs(batch, &mut self.inputs);
        let h0 = vec![0f32; rows * self.agent.hidden()];
        let mut starts = vec![false; cells];
        starts[..rows].fill(true);
        self.logits.resize(cells * a, 0.0);
        (self.agent).forward(&self.inputs, &h0, &starts, &mut self.tape, &mut self.logits)?;
        policy(
            &self.logits,
            &batch.avail,
            a,
            epsilon,
            &mut self.soft,
            &mut self.pi,
        );

        // 2. The joint actions (drawn at a truncated episode's last state), the target
        // critic's values of them and the TD(lambda) targets.
        self.joint.clear();
        self.joint.extend_from_slice(&batch.actions);
        self.joint.resize(cells, 0);
        for (e, &len) in lengths.iter().enumerate() {
            if !batch.terminated[(len - 1) * b + e] {
                for j in 0..n {
                    let cell = len * rows + e * n + j;
                    self.joint[cell] = sample(&self.pi[cell * a..][..a], rng);
                }
            }
        }
        let cl = self.critic_layout;
        cl.batch_inputs(batch, &self.joint, &mut self.critic_inputs);
        self.target_q.resize(cells * a, 0.0);
        (self.target_critic).forward(
            &self.critic_inputs,
            &mut self.target_tape,
            &mut self.target_q,
        )?;
        self.targets.clear();
        self.targets.resize(t_len * rows, 0.0);
        let (mut rewards, mut values, mut g) = (Vec::new(), Vec::new(), Vec::new());
        for (e, &len) in lengths.iter().enumerate() {
            rewards.clear();
            rewards.extend((0..len).map(|t| batch.rewards[t * b + e]));
            let terminated = batch.terminated[(len - 1) * b + e];
            for j in 0..n {
                values.clear();
                values.extend((0..=len).map(|t| {
                    let cell = t * rows + e * n + j;
                    self.target_q[cell * a + self.joint[cell] as usize]
                }));
                g.resize(len, 0.0);
                lambda_returns(
                    &rewards,
                    &values,
                    terminated,
                    (c.gamma, c.td_lambda),
                    &mut g,
                );
                for (t, &v) in g.iter().enumerate() {
                    self.targets[t * rows + e * n + j] = v;
                }
            }
        }

        // 3. The critic, a step per time step from the last back.
        let width = cl.width();
        self.q_vals.resize(t_len * rows * a, 0.0);
        self.d_q.resize(rows * a, 0.0);
        let mut stats = StepStats::default();
        let mut critic_steps = 0usize;
        for t in (0..t_len).rev() {
            let played: Vec<usize> = (0..b).filter(|&e| batch.mask[t * b + e]).collect();
            if played.is_empty() {
                continue;
            }
            let count = (played.len() * n) as f64;
            let x = &self.critic_inputs[t * rows * width..(t + 1) * rows * width];
            let q = &mut self.q_vals[t * rows * a..(t + 1) * rows * a];
            self.critic.forward(x, &mut self.critic_tape, q)?;
            self.d_q.fill(0.0);
            let (mut loss, mut td_abs, mut q_sum, mut target_sum) = (0.0, 0.0, 0.0, 0.0);
            for &e in &played {
                for j in 0..n {
                    let r = e * n + j;
                    let k = r * a + self.joint[t * rows + r] as usize;
                    let y = self.targets[t * rows + r];
                    let td = f64::from(q[k]) - f64::from(y);
                    self.d_q[k] = (2.0 * td / count) as f32;
                    loss += td * td;
                    td_abs += td.abs();
                    q_sum += f64::from(q[k]);
                    target_sum += f64::from(y);
                }
            }
            anyhow::ensure!(
                loss.is_finite(),
                "the critic's loss is {loss}: lower critic_lr"
            );
            (self.critic).backward(&mut self.critic_tape, &self.d_q, &mut self.critic_grads)?;
            let mut params = [self.critic.params_mut()];
            (self.critic_opt).step_parts(&mut params, &[&self.critic_grads], c.critic_lr)?;
            self.critic_steps += 1;
            critic_steps += 1;
            stats.critic_loss += loss / count;
            stats.td_error_abs += td_abs / count;
            stats.q_taken_mean += q_sum / count;
            stats.target_mean += target_sum / count;
        }
        let steps = critic_steps.max(1) as f64;
        for x in [
            &mut stats.critic_loss,
            &mut stats.td_error_abs,
            &mut stats.q_taken_mean,
            &mut stats.target_mean,
        ] {
            *x /= steps;
        }
        if self.critic_steps - self.critic_steps_at_target >= c.target_update_interval {
            self.target_critic.clone_from(&self.critic);
            self.critic_steps_at_target = self.critic_steps;
        }

        // 4. The policy gradient with the counterfactual baseline.
        let count = (batch.mask.iter().filter(|m| **m).count() * n).max(1) as f64;
        self.d_logits.clear();
        self.d_logits.resize(cells * a, 0.0);
        let (mut loss, mut adv_sum, mut pi_max, mut h_sum) = (0.0, 0.0, 0.0, 0.0);
        for (k, &played) in batch.mask.iter().enumerate() {
            if !played {
                continue;
            }
            for j in 0..n {
                let cell = k * n + j;
                let u = self.joint[cell] as usize;
                let (q, pi) = (&self.q_vals[cell * a..][..a], &self.pi[cell * a..][..a]);
                if pi[u] <= 0.0 {
                    // An agent with no action available (its 0 taken): no gradient, and no
                    // log-probability to count.
                    continue;
                }
                let adv = counterfactual_advantage(q, pi, u);
                loss -= adv * f64::from(pi[u]).ln();
                adv_sum += adv;
                pi_max += pi.iter().fold(0f32, |m, p| m.max(*p)) as f64;
                h_sum += entropy(pi);
                let soft = &self.soft[cell * a..][..a];
                let d = &mut self.d_logits[cell * a..][..a];
                add_d_log_prob(soft, pi, u, epsilon, -adv / count, d);
                if c.entropy_coef > 0.0 {
                    add_d_entropy(soft, pi, epsilon, -c.entropy_coef / count, d);
                }
            }
        }
        anyhow::ensure!(loss.is_finite(), "COMA's policy loss is {loss}: lower lr");
        (self.agent).backward(&mut self.tape, &self.d_logits, &mut self.agent_grads)?;
        let grads = self.agent.split_grads(&self.agent_grads);
        let step = (self.agent_opt).step_parts(&mut self.agent.parts_mut(), &grads, c.lr)?;
        stats.coma_loss = loss / count - c.entropy_coef * h_sum / count;
        stats.advantage_mean = adv_sum / count;
        stats.pi_max = pi_max / count;
        stats.entropy = h_sum / count;
        stats.grad_norm = step.grad_norm;
        self.rows.agent += cells as u64;
        self.rows.critic += (critic_steps * rows) as u64;
        self.rows.target += cells as u64;
        Ok(stats)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two agents of two actions, hand-computed. Agent 0's policy is (0.25, 0.75) and the
    /// critic's values with agent 1's action fixed are Q(., u^1) = (1, 3): the baseline is
    /// 0.25 + 2.25 = 2.5, so taking action 0 has advantage -1.5 and action 1 +0.5. Agent 1's
    /// policy (0.5, 0.5) against values (4, 0) gives +2 and -2. The team's shared reward
    /// does not tell the agents apart; the counterfactual does.
    #[test]
    fn the_counterfactual_advantage_of_a_two_agent_example() {
        let (q0, pi0) = ([1.0f32, 3.0], [0.25f32, 0.75]);
        assert!((counterfactual_advantage(&q0, &pi0, 0) + 1.5).abs() < 1e-12);
        assert!((counterfactual_advantage(&q0, &pi0, 1) - 0.5).abs() < 1e-12);
        let (q1, pi1) = ([4.0f32, 0.0], [0.5f32, 0.5]);
        assert!((counterfactual_advantage(&q1, &pi1, 0) - 2.0).abs() < 1e-12);
        assert!((counterfactual_advantage(&q1, &pi1, 1) + 2.0).abs() < 1e-12);
        // Under the policy, the advantage averages to zero: the baseline adds no bias.
        let mean: f64 = (0..2)
            .map(|u| f64::from(pi0[u]) * counterfactual_advantage(&q0, &pi0, u))
            .sum();
        assert!(mean.abs() < 1e-12);
    }

    /// Hand-computed with gamma 0.5, lambda 0.5: rewards (1, 2), target values (4, 6, 8).
    /// Truncated: G_1 = 2 + 0.5 * 8 = 6; G_0 = 1 + 0.5 (0.5 * 6 + 0.5 * 6) = 4.
    /// Terminated: G_1 = 2; G_0 = 1 + 0.5 (0.5 * 6 + 0.5 * 2) = 3. At lambda 0 the targets
    /// are one-step, at 1 the Monte Carlo return bootstrapped at the end.
    #[test]
    fn lambda_returns_by_hand() {
        let (r, v) = ([1.0f32, 2.0], [4.0f32, 6.0, 8.0]);
        let mut g = [0f32; 2];
        lambda_returns(&r, &v, false, (0.5, 0.5), &mut g);
        assert_eq!(g, [4.0, 6.0]);
        lambda_returns(&r, &v, true, (0.5, 0.5), &mut g);
        assert_eq!(g, [3.0, 2.0]);
        lambda_returns(&r, &v, false, (0.5, 0.0), &mut g);
        assert_eq!(g, [1.0 + 0.5 * 6.0, 2.0 + 0.5 * 8.0]);
        lambda_returns(&r, &v, false, (0.5, 1.0), &mut g);
        assert_eq!(g, [1.0 + 0.5 * (2.0 + 0.5 * 8.0), 2.0 + 0.5 * 8.0]);
    }
}
