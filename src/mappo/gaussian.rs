//! MAPPO's actor on continuous action spaces: the shared fused MLP `obs ++ one_hot(agent) ->
//! hidden -> hidden -> mean` and a state-independent log-std per action dimension (MAPPO's and
//! CleanRL's choice), a diagonal Gaussian ([`madt_ppo::gaussian`]). Actions are drawn unbounded
//! and clipped to the box only for the environment, so the update recomputes exactly the
//! log-probabilities recorded while acting.

use std::path::Path;

use madt_model::kernels::{FusedMlp, MlpTape, fused_mlp};
use madt_ppo::{ActionMode, PpoError, gaussian};

use super::mlp::{agent_inputs, init, load_net, model_error, save_net};

/// The continuous actor.
#[derive(Debug, Clone)]
pub struct GaussianActor {
    net: FusedMlp,
    log_std: Vec<f32>,
    n_agents: usize,
    obs_dim: usize,
    act_dim: usize,
    low: f32,
    high: f32,
}

/// A Gaussian actor for `n_agents` agents with `obs_dim` observations and `act_dim` action
/// dimensions in the box `[low, high]`, its mean's weights drawn from `seed` (output gain 0.01:
/// the means start near 0), its log-std 0.
pub fn gaussian_actor(
    n_agents: usize,
    obs_dim: usize,
    act_dim: usize,
    (low, high): (f32, f32),
    hidden: usize,
    seed: u64,
) -> anyhow::Result<GaussianActor> {
    anyhow::ensure!(
        low.is_finite() && high.is_finite() && low < high,
        "the action box [{low}, {high}] is empty or unbounded"
    );
    let mut net = fused_mlp(&[obs_dim + n_agents, hidden, hidden, act_dim])?;
    init(&mut net, seed, 0.01);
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
    mlp: MlpTape,
    /// `[rows, act_dim]` means of the last forward.
    pub means: Vec<f32>,
    d_means: Vec<f32>,
}

/// The log-std's name in the actor's safetensors file (beside the network's `l{i}.*`).
const LOG_STD: &str = "log_std";

impl GaussianActor {
    /// The network.
    pub fn net(&self) -> &FusedMlp {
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

    /// The network's parameters and the log-std, for the optimiser.
    pub fn params_mut(&mut self) -> [&mut [f32]; 2] {
        [self.net.params_mut(), &mut self.log_std]
    }

    /// Means `[B * N, act_dim]` into `tape.means`.
    ///
    /// # Shapes
    /// - `obs`: `[B, N, obs_dim]`
    pub fn forward(&self, obs: &[f32], tape: &mut GaussianTape) -> madt_ppo::Result<()> {
        let rows = agent_inputs(obs, self.n_agents, self.obs_dim, tape.mlp.input_mut())?;
        tape.means.resize(rows * self.act_dim, 0.0);
        self.net
            .forward_tape(&mut tape.mlp, &mut tape.means)
            .map_err(model_error)?;
        if tape.means.iter().any(|m| !m.is_finite()) {
            tape.mlp.forget();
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
        self.net
            .backward(&mut tape.mlp, &tape.d_means, grads)
            .map_err(model_error)
    }

    /// Writes the weights (`l{i}.weight`, `l{i}.bias`, `log_std`).
    pub fn save(&self, path: &Path) -> anyhow::Result<()> {
        save_net(&self.net, &[(LOG_STD, &self.log_std)], path)
    }

    /// Reads weights [`save`](Self::save) wrote.
    pub fn load(&mut self, path: &Path) -> anyhow::Result<()> {
        load_net(&mut self.net, &mut [(LOG_STD, &mut self.log_std)], path)
    }
}
