//! One MADDPG gradient step on a sampled batch:
//!
//! 1. the critic toward `y = r + gamma (1 - terminated) Q'(s', mu'_1(o'_1), ..., mu'_N(o'_N))`
//!    (the target networks), a mean squared error;
//! 2. every `policy_frequency` critic steps, each agent's actor up the critic's gradient with
//!    respect to its own action, `grad J_i = E[d Q(s, mu_1(o_1), ..., mu_N(o_N)) / d a_i
//!    d mu_i / d theta_i]`, every agent's action its current actor's (HARL's MADDPG; the
//!    paper's takes the other agents' from the buffer), then the targets' soft updates.

use madt_model::FlatAdamW;

use super::config::MaddpgConfig;
use super::networks::{ActorPass, DeterministicActor, soft_update};
use super::replay::Batch;
use crate::mappo::{Trunk, TrunkTape, gather_agents, scatter_agent_rows};

/// The networks, their targets and optimisers, and the buffers a step reuses.
pub(crate) struct Learner {
    pub actors: Vec<DeterministicActor>,
    pub target_actors: Vec<DeterministicActor>,
    pub critic: Trunk,
    pub target_critic: Trunk,
    pub actor_opts: Vec<FlatAdamW>,
    pub critic_opt: FlatAdamW,
    /// `(agents, obs_dim, act_dim, state_dim)`.
    pub dims: (usize, usize, usize, usize),
    passes: Vec<ActorPass>,
    critic_tape: TrunkTape,
    rows: Vec<f32>,
    joint: Vec<f32>,
    input: Vec<f32>,
    q: Vec<f32>,
    d_q: Vec<f32>,
    d_input: Vec<f32>,
    d_actions: Vec<f32>,
    critic_grads: Vec<f32>,
    actor_grads: Vec<f32>,
    /// Critic steps taken (a checkpoint's run state restores it).
    pub steps: u64,
}

/// What a step measured.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct StepStats {
    /// The critic's mean squared TD error before its step.
    pub critic_loss: f64,
    /// The mean `Q(s, mu(o))`, when the step moved the actors.
    pub q: Option<f64>,
}

impl Learner {
    pub(crate) fn new(
        actors: Vec<DeterministicActor>,
        critic: Trunk,
        adam: &madt_model::AdamWConfig,
        dims: (usize, usize, usize, usize),
    ) -> anyhow::Result<Self> {
        let opt = |n: usize| FlatAdamW::new(n, Vec::new(), adam.clone());
        Ok(Self {
            actor_opts: actors
                .iter()
                .map(|a| opt(a.net.n_params()))
                .collect::<Result<_, _>>()?,
            critic_opt: opt(critic.n_params())?,
            actor_grads: vec![0.0; actors.first().map_or(0, |a| a.net.n_params())],
            critic_grads: vec![0.0; critic.n_params()],
            passes: vec![ActorPass::default(); actors.len()],
            target_actors: actors.clone(),
            target_critic: critic.clone(),
            actors,
            critic,
            dims,
            critic_tape: TrunkTape::default(),
            rows: Vec::new(),
            joint: Vec::new(),
            input: Vec::new(),
            q: Vec::new(),
            d_q: Vec::new(),
            d_input: Vec::new(),
            d_actions: Vec::new(),
            steps: 0,
        })
    }

    /// Every agent's action for `obs` `[B, N * obs_dim]` into `joint` `[B, N * act_dim]`, by
    /// its actor (`target`: its target actor), each one's forward kept in `passes`.
    fn joint_actions(&mut self, obs: &[f32], target: bool) -> anyhow::Result<()> {
        let (n, o, a, _) = self.dims;
        anyhow::ensure!(
            n * o > 0 && obs.len().is_multiple_of(n * o),
            "{} observation values are not rows of {n} agents x {o}",
            obs.len()
        );
        let b = obs.len() / (n * o);
        self.joint.resize(b * n * a, 0.0);
        let actors = if target {
            &self.target_actors
        } else {
            &self.actors
        };
        for (j, (actor, pass)) in actors.iter().zip(&mut self.passes).enumerate() {
            gather_agents(&mut self.rows, obs, 0..b, n, j..j + 1, o);
            actor.forward(&self.rows, pass)?;
            scatter_agent_rows(&pass.actions, n, j, a, &mut self.joint);
        }
        Ok(())
    }

    /// The deterministic joint actions for the environments' observations `[E, N *
    /// obs_dim]`, into `out` `[E, N * act_dim]`.
    pub(crate) fn act(&mut self, obs: &[f32], out: &mut [f32]) -> anyhow::Result<()> {
        self.joint_actions(obs, false)?;
        anyhow::ensure!(
            out.len() == self.joint.len(),
            "{} action values for {} joint actions' values",
            out.len(),
            self.joint.len()
        );
        out.copy_from_slice(&self.joint);
        Ok(())
    }

    /// `q = critic(state ++ joint)` (`target`: the target critic) into `self.q`.
    fn values(&mut self, state: &[f32], target: bool) -> anyhow::Result<()> {
        let (n, _, a, s) = self.dims;
        let b = state.len() / s.max(1);
        self.input.clear();
        for (row, act) in state.chunks_exact(s).zip(self.joint.chunks_exact(n * a)) {
            self.input.extend_from_slice(row);
            self.input.extend_from_slice(act);
        }
        self.q.resize(b, 0.0);
        let critic = if target {
            &self.target_critic
        } else {
            &self.critic
        };
        critic.forward(&self.input, &mut self.critic_tape, None, &mut self.q)?;
        Ok(())
    }

    /// One gradient step on `batch` (see the module's docs).
    pub(crate) fn step(
        &mut self,
        batch: &Batch,
        c: &MaddpgConfig,
        env_steps: u64,
    ) -> anyhow::Result<StepStats> {
        let b = batch.reward.len();
        let mut stats = StepStats::default();
        // 1. The critic.
        self.joint_actions(&batch.next_obs, true)?;
        self.values(&batch.next_state, true)?;
        let targets: Vec<f32> = (0..b)
            .map(|i| {
                let go_on = if batch.terminated[i] { 0.0 } else { c.gamma };
                batch.reward[i] + go_on * self.q[i]
            })
            .collect();
        self.joint.clone_from(&batch.action);
        self.values(&batch.state, false)?;
        self.d_q.clear();
        let mut loss = 0.0;
        for (q, y) in self.q.iter().zip(&targets) {
            loss += f64::from((q - y) * (q - y));
            self.d_q.push(2.0 * (q - y) / b as f32);
        }
        stats.critic_loss = loss / b.max(1) as f64;
        check_finite(stats.critic_loss, "critic's loss", env_steps)?;
        self.critic
            .backward(&mut self.critic_tape, &self.d_q, &mut self.critic_grads)?;
        let parts = self.critic.grad_parts(&self.critic_grads);
        self.critic_opt
            .step_parts(&mut self.critic.params_mut(), &parts, c.critic_lr)?;
        self.steps += 1;
        if !self.steps.is_multiple_of(c.policy_frequency as u64) {
            return Ok(stats);
        }

        // 2. The actors, up Q with every agent's current action.
        let (n, _, a, s) = self.dims;
        self.joint_actions(&batch.obs, false)?;
        self.values(&batch.state, false)?;
        let q = self.q.iter().map(|q| f64::from(*q)).sum::<f64>() / b.max(1) as f64;
        check_finite(q, "critic's value of the actors' actions", env_steps)?;
        stats.q = Some(q);
        self.d_q.clear();
        self.d_q.resize(b, -1.0 / b as f32);
        self.d_input.resize(self.input.len(), 0.0);
        self.critic.backward_input(
            &mut self.critic_tape,
            &self.d_q,
            &mut self.critic_grads,
            &mut self.d_input,
        )?;
        for j in 0..n {
            // Agent j's columns of the critic's action inputs.
            self.d_actions.clear();
            for row in self.d_input.chunks_exact(s + n * a) {
                self.d_actions
                    .extend_from_slice(&row[s + j * a..s + (j + 1) * a]);
            }
            let actor = &mut self.actors[j];
            actor.backward(&mut self.passes[j], &self.d_actions, &mut self.actor_grads)?;
            let parts = actor.net.grad_parts(&self.actor_grads);
            self.actor_opts[j].step_parts(&mut actor.net.params_mut(), &parts, c.actor_lr)?;
        }

        // 3. The targets follow.
        for (target, online) in self.target_actors.iter_mut().zip(&self.actors) {
            soft_update(&mut target.net, &online.net, c.tau);
        }
        soft_update(&mut self.target_critic, &self.critic, c.tau);
        Ok(stats)
    }
}

fn check_finite(x: f64, what: &str, env_steps: u64) -> anyhow::Result<()> {
    anyhow::ensure!(
        x.is_finite(),
        "the {what} is {x} after {env_steps} env steps; the last checkpoint is kept; lower \
         actor_lr / critic_lr"
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The actors' step is the deterministic policy gradient: agent j's parameter gradient
    /// equals central finite differences of `-mean Q(s, mu_1(o_1), mu_2(o_2))` with respect
    /// to its own actor's parameters, through the critic and its squashing.
    #[test]
    fn the_actors_follow_the_critics_action_gradient() {
        let (n, o, a, s): (usize, usize, usize, usize) = (2, 3, 2, 4);
        let actors = (0..n as u64)
            .map(|j| {
                let mut actor = DeterministicActor::new(o, a, (-1.0, 1.0), 8, 10 + j).unwrap();
                actor.net = Trunk::new(o, 8, a, false, 20 + j, 1.0).unwrap();
                actor
            })
            .collect();
        let critic = Trunk::new(s + n * a, 8, 1, false, 7, 1.0).unwrap();
        let mut l = Learner::new(actors, critic, &Default::default(), (n, o, a, s)).unwrap();
        let b = 5;
        let obs: Vec<f32> = (0..b * n * o)
            .map(|i| ((i * 7) % 11) as f32 / 5.0 - 1.0)
            .collect();
        let state: Vec<f32> = (0..b * s)
            .map(|i| ((i * 3) % 7) as f32 / 3.0 - 1.0)
            .collect();
        let objective = |l: &mut Learner| {
            l.joint_actions(&obs, false).unwrap();
            l.values(&state, false).unwrap();
            -l.q.iter().map(|q| f64::from(*q)).sum::<f64>() / b as f64
        };
        objective(&mut l);
        l.d_q = vec![-1.0 / b as f32; b];
        l.d_input.resize(l.input.len(), 0.0);
        let mut scratch = vec![0.0; l.critic.n_params()];
        l.critic
            .backward_input(&mut l.critic_tape, &l.d_q, &mut scratch, &mut l.d_input)
            .unwrap();
        // f32 forwards: with h = 1e-3 the differences' round-off is about 6e-8 |f| / h ~ 1e-4
        // for |f| ~ 1, their truncation h^2 / 6 f''' ~ 1e-7; a larger h lets some of the
        // critic's and the actor's ReLU kinks fall inside the step (at 3e-3 one does here).
        let h = 1e-3f32;
        for j in 0..n {
            let d_actions: Vec<f32> = l
                .d_input
                .chunks_exact(s + n * a)
                .flat_map(|row| row[s + j * a..s + (j + 1) * a].to_vec())
                .collect();
            let mut grads = vec![0.0; l.actors[j].net.n_params()];
            let mut pass = l.passes[j].clone();
            l.actors[j]
                .backward(&mut pass, &d_actions, &mut grads)
                .unwrap();
            for k in (0..grads.len()).step_by(7) {
                let at = |l: &mut Learner, d: f32| {
                    l.actors[j].net.params_mut()[0][k] += d;
                    let f = objective(l);
                    l.actors[j].net.params_mut()[0][k] -= d;
                    f
                };
                let fd = (at(&mut l, h) - at(&mut l, -h)) / (2.0 * f64::from(h));
                let g = f64::from(grads[k]);
                assert!(
                    (fd - g).abs() <= 2e-4 + 1e-3 * g.abs(),
                    "agent {j}, parameter {k}: analytic {g}, finite differences {fd}"
                );
            }
        }
    }
}
