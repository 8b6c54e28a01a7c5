//! The agents' actors: one [`Policy`] shared by every agent (its input carries the agent's
//! one-hot id: MAPPO's parameter sharing) or one per agent (`share_actor = false`:
//! heterogeneous agents, as HAPPO has them), and the acting step the rollout and the greedy
//! evaluation both take. Agent rows are `[samples, N]` throughout; an actor of its own reads
//! its agent's column of them.

use std::ops::Range;

use anyhow::Context;
use madt_envs::EnvSpec;
use madt_ppo::ActionMode;

use super::{ActorTape, GaussianTape, Policy, Sequences};

/// The agents' actors.
#[derive(Debug, Clone)]
pub(crate) struct Actors {
    policies: Vec<Policy>,
    /// One policy for every agent (else one each, even of a single agent).
    shared: bool,
    n_agents: usize,
    obs_dim: usize,
    n_actions: usize,
}

/// One actor's forward tapes (the kind its policy uses).
#[derive(Debug, Clone, Default)]
pub(crate) struct ActorTapes {
    pub categorical: ActorTape,
    pub gaussian: GaussianTape,
}

/// One agent's rows, gathered for an actor of its own and scattered back.
#[derive(Debug, Default)]
pub(crate) struct AgentRows {
    obs: Vec<f32>,
    avail: Vec<u8>,
    actions: Vec<u32>,
    continuous: Vec<f32>,
    log_probs: Vec<f32>,
}

/// The rows of `agents` of the samples `idx` from `src` `[S, n, width]`, into `out` `[idx,
/// agents.len(), width]`.
pub(crate) fn gather_agents<T: Copy>(
    out: &mut Vec<T>,
    src: &[T],
    idx: impl IntoIterator<Item = usize>,
    n: usize,
    agents: Range<usize>,
    width: usize,
) {
    out.clear();
    for i in idx {
        out.extend_from_slice(&src[(i * n + agents.start) * width..(i * n + agents.end) * width]);
    }
}

/// Agent `j`'s rows `src` `[S, width]` into their places in `dst` `[S, n, width]`.
pub(crate) fn scatter_agent_rows<T: Copy>(
    src: &[T],
    n: usize,
    j: usize,
    width: usize,
    dst: &mut [T],
) {
    if width == 0 {
        return;
    }
    for (row, sample) in src.chunks_exact(width).zip(dst.chunks_exact_mut(n * width)) {
        sample[j * width..(j + 1) * width].copy_from_slice(row);
    }
}

impl Actors {
    /// The actors for `spec` on trunks `hidden` wide: one shared, or (`share = false`) one per
    /// agent, actor `a`'s weights drawn from `seed(a)`.
    pub(crate) fn for_spec(
        spec: &EnvSpec,
        hidden: usize,
        recurrent: bool,
        share: bool,
        seed: impl Fn(u64) -> u64,
    ) -> anyhow::Result<Self> {
        let n = spec.n_agents();
        let policies = if share {
            vec![Policy::for_spec(spec, n, hidden, recurrent, seed(0))?]
        } else {
            anyhow::ensure!(!recurrent, "actors of their own are MLPs");
            (0..n)
                .map(|a| Policy::for_spec(spec, 1, hidden, false, seed(a as u64)))
                .collect::<anyhow::Result<_>>()?
        };
        Ok(Self {
            policies,
            shared: share,
            n_agents: n,
            obs_dim: spec.obs_dim(),
            n_actions: spec.n_actions().unwrap_or(0),
        })
    }

    /// The policies: one, or one per agent.
    pub(crate) fn policies(&self) -> &[Policy] {
        &self.policies
    }

    pub(crate) fn policies_mut(&mut self) -> &mut [Policy] {
        &mut self.policies
    }

    /// The agents they act for.
    pub(crate) fn n_agents(&self) -> usize {
        self.n_agents
    }

    /// Whether one actor acts for every agent.
    pub(crate) fn is_shared(&self) -> bool {
        self.shared
    }

    /// The agents whose rows actor `a` reads.
    pub(crate) fn agents_of(&self, a: usize) -> Range<usize> {
        if self.is_shared() {
            0..self.n_agents
        } else {
            a..a + 1
        }
    }

    /// Whether the actors keep a state from step to step (only a shared one can).
    pub(crate) fn is_recurrent(&self) -> bool {
        self.policies[0].net().is_recurrent()
    }

    /// The recurrent state's width (0 for MLPs).
    pub(crate) fn state_dim(&self) -> usize {
        self.policies[0].net().state_dim()
    }

    /// Continuous action dimensions per agent (0 for discrete).
    pub(crate) fn act_dim(&self) -> usize {
        self.policies[0].act_dim()
    }

    /// Gaussian actions clipped to the action box, for the environment (every actor has the
    /// same box).
    pub(crate) fn clip(&self, actions: &[f32], out: &mut [f32]) {
        if let Policy::Gaussian(actor) = &self.policies[0] {
            actor.clip(actions, out);
        }
    }

    /// The shared recurrent actor's states after the last [`act`](Self::act).
    pub(crate) fn last_state<'t>(&self, tapes: &'t [ActorTapes]) -> &'t [f32] {
        match self.policies[0] {
            Policy::Categorical(_) => tapes[0].categorical.last_state(),
            Policy::Gaussian(_) => tapes[0].gaussian.last_state(),
        }
    }

    /// An action per agent row of `obs` `[B, N, obs_dim]` (masked by `avail` `[B, N,
    /// n_actions]` when discrete): discrete ones into `actions` `[B * N]`, continuous ones
    /// (unclipped) into `continuous` `[B * N, act_dim]`, their log-probabilities into
    /// `log_probs` `[B * N]`. `tapes` holds one per actor; `seq` is a shared recurrent
    /// actor's context.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn act(
        &self,
        obs: &[f32],
        avail: &[u8],
        seq: Option<Sequences<'_>>,
        mode: ActionMode,
        rng: &mut dyn rand::RngCore,
        tapes: &mut [ActorTapes],
        rows: &mut AgentRows,
        actions: &mut [u32],
        continuous: &mut [f32],
        log_probs: &mut [f32],
    ) -> anyhow::Result<()> {
        let (n, o, na, d) = (self.n_agents, self.obs_dim, self.n_actions, self.act_dim());
        if self.is_shared() {
            let out = (actions, continuous, log_probs);
            return act_rows(
                &self.policies[0],
                obs,
                avail,
                seq,
                mode,
                rng,
                &mut tapes[0],
                out,
            );
        }
        let total = log_probs.len();
        anyhow::ensure!(
            seq.is_none()
                && tapes.len() == n
                && total.is_multiple_of(n)
                && [obs.len(), avail.len(), actions.len(), continuous.len()]
                    == [total * o, total * na, total, total * d],
            "actors of their own take no recurrent context, and {} tapes, {} observation values, \
             {} masks, {} + {} action values for {total} rows of {n} agents",
            tapes.len(),
            obs.len(),
            avail.len(),
            actions.len(),
            continuous.len()
        );
        let samples = total / n;
        for (j, (policy, tape)) in self.policies.iter().zip(tapes.iter_mut()).enumerate() {
            gather_agents(&mut rows.obs, obs, 0..samples, n, j..j + 1, o);
            gather_agents(&mut rows.avail, avail, 0..samples, n, j..j + 1, na);
            rows.actions.resize(samples, 0);
            rows.continuous.resize(samples * d, 0.0);
            rows.log_probs.resize(samples, 0.0);
            let out = (
                rows.actions.as_mut_slice(),
                rows.continuous.as_mut_slice(),
                rows.log_probs.as_mut_slice(),
            );
            act_rows(policy, &rows.obs, &rows.avail, None, mode, rng, tape, out)
                .with_context(|| format!("agent {j}'s actor"))?;
            scatter_agent_rows(&rows.actions, n, j, 1, actions);
            scatter_agent_rows(&rows.continuous, n, j, d, continuous);
            scatter_agent_rows(&rows.log_probs, n, j, 1, log_probs);
        }
        Ok(())
    }
}

/// What [`act_rows`] writes: discrete actions, continuous ones, log-probabilities.
type Acted<'a> = (&'a mut [u32], &'a mut [f32], &'a mut [f32]);

/// One policy's actions for its rows.
#[allow(clippy::too_many_arguments)]
fn act_rows(
    policy: &Policy,
    obs: &[f32],
    avail: &[u8],
    seq: Option<Sequences<'_>>,
    mode: ActionMode,
    rng: &mut dyn rand::RngCore,
    tape: &mut ActorTapes,
    (actions, continuous, log_probs): Acted<'_>,
) -> anyhow::Result<()> {
    match policy {
        Policy::Categorical(actor) => {
            actor.forward(obs, Some(avail), seq, &mut tape.categorical)?;
            actor.choose(&tape.categorical, mode, rng, actions, log_probs)?;
        }
        Policy::Gaussian(actor) => {
            actor.forward(obs, seq, &mut tape.gaussian)?;
            actor.choose(&tape.gaussian, mode, rng, continuous, log_probs)?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_agents_rows_go_back_where_they_came_from() {
        // Three samples of two agents, two values each.
        let src: Vec<u32> = (0..12).collect();
        let mut one = Vec::new();
        gather_agents(&mut one, &src, 0..3, 2, 1..2, 2);
        assert_eq!(one, [2, 3, 6, 7, 10, 11]);
        let mut back = vec![0u32; 12];
        scatter_agent_rows(&one, 2, 1, 2, &mut back);
        assert_eq!(back, [0, 0, 2, 3, 0, 0, 6, 7, 0, 0, 10, 11]);
        let mut picked = Vec::new();
        gather_agents(&mut picked, &src, [2, 0], 2, 0..2, 2);
        assert_eq!(picked, [8, 9, 10, 11, 0, 1, 2, 3]);
    }

    /// Actors of their own act for their agents alone: agent 1's actions do not depend on
    /// agent 0's observations, and each agent's log-probabilities are its own actor's.
    #[test]
    fn actors_of_their_own_act_on_their_agents_rows() {
        let spec = madt_envs::make_env("smac:3m").unwrap().spec().clone();
        let actors = Actors::for_spec(&spec, 16, false, false, |a| 10 + a).unwrap();
        assert_eq!(actors.policies().len(), 3);
        let (n, o, na) = (3, spec.obs_dim(), spec.n_actions().unwrap());
        let b = 4;
        let mut obs: Vec<f32> = (0..b * n * o).map(|i| (i % 7) as f32 * 0.1).collect();
        let avail = vec![1u8; b * n * na];
        let run = |obs: &[f32]| {
            let mut tapes = vec![ActorTapes::default(); 3];
            let (mut actions, mut lp) = (vec![0u32; b * n], vec![0f32; b * n]);
            let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(0);
            actors
                .act(
                    obs,
                    &avail,
                    None,
                    ActionMode::Greedy,
                    &mut rng,
                    &mut tapes,
                    &mut AgentRows::default(),
                    &mut actions,
                    &mut [],
                    &mut lp,
                )
                .unwrap();
            lp
        };
        let before = run(&obs);
        for s in 0..b {
            obs[s * n * o..s * n * o + o].fill(3.0);
        }
        let after = run(&obs);
        for s in 0..b {
            assert_ne!(
                before[s * n],
                after[s * n],
                "agent 0 sees its own observation"
            );
            assert_eq!(before[s * n + 1..s * n + 3], after[s * n + 1..s * n + 3]);
        }
    }
}
