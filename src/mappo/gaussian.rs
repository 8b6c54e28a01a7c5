//! MAPPO's actor on continuous action spaces: the shared [`Trunk`] `obs ++ one_hot(agent) ->
//! mean` (feed-forward or recurrent) and a state-independent log-std per action dimension (MAPPO's and
//! CleanRL's choice), a diagonal Gaussian ([`madt_ppo::gaussian`]). Actions are drawn unbounded
//! and clipped to the box only for the environment, so the update recomputes exactly the
//! log-probabilities recorded while acting.

use std::path::Path;

use madt_ppo::{ActionMode, PpoError, gaussian};

use super::categorical::agent_inputs;
use super::trunk::{Sequences, Trunk, TrunkTape};

/// The continuous actor.
#[derive(Debug, Clone)]
pub struct GaussianActor {
    net: Trunk,
    log_std: Vec<f32>,
    n_agents: usize,
    obs_dim: usize,
    act_dim: usize,
    low: f32,
    high: f32,
}

/// A Gaussian actor for `n_agents` agents with `obs_dim` observations and `act_dim` action
/// dimensions in the box `[low, high]` on a trunk `hidden` wide (recurrent or not), its mean's
/// weights drawn from `seed` (output gain 0.01: the means start near 0), its log-std 0.
pub fn gaussian_actor(
    n_agents: usize,
    obs_dim: usize,
    act_dim: usize,
    (low, high): (f32, f32),
    hidden: usize,
    recurrent: bool,
    seed: u64,
) -> anyhow::Result<GaussianActor> {
    anyhow::ensure!(
        low.is_finite() && high.is_finite() && low < high,
        "the action box [{low}, {high}] is empty or unbounded"
    );
    let net = Trunk::new(obs_dim + n_agents, hidden, act_dim, recurrent, seed, 0.01)?;
    Ok(GaussianActor {
        net,
        log_std: vec![0.0; act_dim],
        n_agents,
        obs_dim,
        act_dim,
        low,
        high,
    })
}

/// What the Gaussian actor's forward keeps for its backward, and its buffers.
#[derive(Debug, Clone, Default)]
pub struct GaussianTape {
    trunk: TrunkTape,
    /// `[rows, act_dim]` means of the last forward.
    pub means: Vec<f32>,
    d_means: Vec<f32>,
}

impl GaussianTape {
    /// Every sequence's state after the last forward (empty for a feed-forward trunk).
    pub fn last_state(&self) -> &[f32] {
        self.trunk.last_state()
    }
}

/// The log-std's name in the actor's safetensors file (beside the trunk's tensors).
const LOG_STD: &str = "log_std";

impl GaussianActor {
    /// The network.
    pub fn net(&self) -> &Trunk {
        &self.net
    }

    /// Parameters in all: the network's and the log-std.
    pub fn n_params(&self) -> usize {
        self.net.n_params() + self.act_dim
    }

    /// Agents, observation width and action dimensions.
    pub fn dims(&self) -> (usize, usize, usize) {
        (self.n_agents, self.obs_dim, self.act_dim)
    }

    /// The log standard deviations.
    pub fn log_std(&self) -> &[f32] {
        &self.log_std
    }

    /// The network's parameters (in its parts) and the log-std last, for the optimiser.
    pub fn params_mut(&mut self) -> Vec<&mut [f32]> {
        let mut parts = self.net.params_mut();
        parts.push(&mut self.log_std);
        parts
    }

    /// Means `[B * N, act_dim]` into `tape.means`; a recurrent trunk reads the `B * N` agent
    /// rows as `[steps, sequences]` of `seq`.
    ///
    /// # Shapes
    /// - `obs`: `[B, N, obs_dim]`
    pub fn forward(
        &self,
        obs: &[f32],
        seq: Option<Sequences<'_>>,
        tape: &mut GaussianTape,
    ) -> madt_ppo::Result<()> {
        let input = self.net.input_mut(&mut tape.trunk);
        let rows = agent_inputs(obs, self.n_agents, self.obs_dim, input)?;
        tape.means.resize(rows * self.act_dim, 0.0);
        self.net
            .forward_tape(&mut tape.trunk, seq, &mut tape.means)?;
        if tape.means.iter().any(|m| !m.is_finite()) {
            tape.trunk.forget();
            return Err(PpoError::Input {
                name: "means",
                message: "a non-finite action mean (a diverged network?)".into(),
            });
        }
        Ok(())
    }

    /// An action per row of the last forward (drawn, or the mean when greedy) into `actions`
    /// `[rows, act_dim]`, with its log-probability.
    pub fn choose(
        &self,
        tape: &GaussianTape,
        mode: ActionMode,
        rng: &mut dyn rand::RngCore,
        actions: &mut [f32],
        log_probs: &mut [f32],
    ) -> madt_ppo::Result<()> {
        let d = self.act_dim;
        let rows = tape.means.len() / d;
        if actions.len() != rows * d || log_probs.len() != rows {
            return Err(PpoError::Input {
                name: "actions",
                message: format!(
                    "{} action values and {} log-probabilities for {rows} rows of {d}",
                    actions.len(),
                    log_probs.len()
                ),
            });
        }
        for ((mean, a), lp) in tape
            .means
            .chunks_exact(d)
            .zip(actions.chunks_exact_mut(d))
            .zip(log_probs.iter_mut())
        {
            *lp = gaussian::choose(mean, &self.log_std, mode, rng, a);
        }
        Ok(())
    }

    /// `actions` clipped to the action box, for the environment.
    pub fn clip(&self, actions: &[f32], out: &mut [f32]) {
        gaussian::clip(actions, self.low, self.high, out);
    }

    /// Log-probabilities of `actions` `[rows, act_dim]` under the last forward, and the
    /// entropy (the same for every row: the log-std does not depend on the state).
    pub fn log_probs(&self, tape: &GaussianTape, actions: &[f32], out: &mut Vec<f32>) -> f32 {
        out.clear();
        out.extend(
            tape.means
                .chunks_exact(self.act_dim)
                .zip(actions.chunks_exact(self.act_dim))
                .map(|(m, a)| gaussian::log_prob(m, &self.log_std, a)),
        );
        gaussian::entropy(&self.log_std)
    }

    /// The gradient of `sum d_log_prob log p(action) + d_entropy H` through the last forward:
    /// the network's into `grads` and the log-std's into `log_std_grads` (both overwritten).
    pub fn backward(
        &self,
        tape: &mut GaussianTape,
        actions: &[f32],
        d_log_prob: &[f32],
        d_entropy: &[f32],
        grads: &mut [f32],
        log_std_grads: &mut [f32],
    ) -> madt_ppo::Result<()> {
        let d = self.act_dim;
        if actions.len() != tape.means.len()
            || d_log_prob.len() * d != tape.means.len()
            || d_entropy.len() != d_log_prob.len()
            || log_std_grads.len() != d
        {
            return Err(PpoError::Input {
                name: "actions",
                message: format!(
                    "{} action values, {} and {} upstream gradients for {} means of {d}",
                    actions.len(),
                    d_log_prob.len(),
                    d_entropy.len(),
                    tape.means.len()
                ),
            });
        }
        tape.d_means.resize(tape.means.len(), 0.0);
        log_std_grads.fill(0.0);
        for (((mean, a), dm), (gl, ge)) in tape
            .means
            .chunks_exact(d)
            .zip(actions.chunks_exact(d))
            .zip(tape.d_means.chunks_exact_mut(d))
            .zip(d_log_prob.iter().zip(d_entropy))
        {
            gaussian::backward(mean, &self.log_std, a, *gl, *ge, dm, log_std_grads);
        }
        self.net.backward(&mut tape.trunk, &tape.d_means, grads)
    }

    /// Writes the weights (the trunk's and `log_std`).
    pub fn save(&self, path: &Path) -> anyhow::Result<()> {
        self.net.save(&[(LOG_STD, &self.log_std)], path)
    }

    /// Reads weights [`save`](Self::save) wrote.
    pub fn load(&mut self, path: &Path) -> anyhow::Result<()> {
        self.net.load(&mut [(LOG_STD, &mut self.log_std)], path)
    }
}
