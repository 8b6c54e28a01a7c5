//! A trained checkpoint's actors acting outside the trainer, one environment step at a time
//! (dataset collection): every actor's weights and the input statistics they were trained
//! with, which it applies to the raw observations it is given.

use madt_envs::Actions;
use madt_ppo::ActionMode;

use super::actors::{ActorTapes, Actors, AgentRows};
use super::rollout::InputNorm;

/// The actors of a `train` checkpoint ([`load_policy`](super::load_policy)).
#[derive(Debug)]
pub struct TrainedPolicy {
    actors: Actors,
    input_norm: Option<InputNorm>,
    tapes: Vec<ActorTapes>,
    rows: AgentRows,
    obs: Vec<f32>,
    discrete: Vec<u32>,
    continuous: Vec<f32>,
    clipped: Vec<f32>,
    log_probs: Vec<f32>,
}

impl TrainedPolicy {
    pub(super) fn new(actors: Actors, input_norm: Option<InputNorm>) -> Self {
        Self {
            tapes: vec![ActorTapes::default(); actors.policies().len()],
            actors,
            input_norm,
            rows: AgentRows::default(),
            obs: Vec::new(),
            discrete: Vec::new(),
            continuous: Vec::new(),
            clipped: Vec::new(),
            log_probs: Vec::new(),
        }
    }

    /// Continuous action dimensions per agent (0 for discrete actions).
    pub fn act_dim(&self) -> usize {
        self.actors.act_dim()
    }

    /// Whether it normalises the observations it is given by the statistics it was trained
    /// with.
    pub fn normalises_observations(&self) -> bool {
        self.input_norm.is_some()
    }

    /// The joint action of `n_agents` agents for the raw observations `obs` (`avail`: the
    /// discrete actions' masks, empty for continuous ones), drawn (`Sample`) or the most
    /// likely (`Greedy`); continuous actions are clipped to the action box, as the
    /// environment takes them.
    ///
    /// # Shapes
    /// - `obs`: `[n_agents, obs_dim]`; `avail`: `[n_agents, n_actions]`
    pub fn act(
        &mut self,
        obs: &[f32],
        avail: &[u8],
        n_agents: usize,
        mode: ActionMode,
        rng: &mut dyn rand::RngCore,
    ) -> anyhow::Result<Actions<'_>> {
        let d = self.act_dim();
        self.obs.clear();
        self.obs.extend_from_slice(obs);
        if let Some(norm) = &self.input_norm {
            norm.observations(&mut self.obs)?;
        }
        self.discrete.resize(n_agents, 0);
        self.continuous.resize(n_agents * d, 0.0);
        self.log_probs.resize(n_agents, 0.0);
        self.actors.act(
            &self.obs,
            avail,
            None,
            mode,
            rng,
            &mut self.tapes,
            &mut self.rows,
            &mut self.discrete,
            &mut self.continuous,
            &mut self.log_probs,
        )?;
        if d == 0 {
            return Ok(Actions::Discrete(&self.discrete));
        }
        self.clipped.resize(self.continuous.len(), 0.0);
        self.actors.clip(&self.continuous, &mut self.clipped);
        Ok(Actions::Continuous(&self.clipped))
    }
}
