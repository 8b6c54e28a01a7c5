//! MADDPG's networks: a deterministic actor per agent, `obs -> hidden -> hidden -> tanh`
//! scaled to the action box, and one centralised critic `Q(state, joint action)` (the agents
//! share the team reward, so one critic serves them all), each with a target copy that
//! follows it by soft updates.

use crate::mappo::{Trunk, TrunkTape};

/// A deterministic actor: `action = mid + half * tanh(MLP(obs))` in the box `[low, high]`.
#[derive(Debug, Clone)]
pub(crate) struct DeterministicActor {
    pub net: Trunk,
    act_dim: usize,
    low: f32,
    high: f32,
}

/// What an actor's forward keeps for its backward.
#[derive(Debug, Clone, Default)]
pub(crate) struct ActorPass {
    pub tape: TrunkTape,
    pre: Vec<f32>,
    /// `tanh` of the network's outputs, `[rows, act_dim]`.
    squashed: Vec<f32>,
    /// The actions, `[rows, act_dim]`.
    pub actions: Vec<f32>,
    d_pre: Vec<f32>,
}

impl DeterministicActor {
    /// An actor `obs_dim -> hidden -> hidden -> act_dim` in `[low, high]`, its weights drawn
    /// from `seed` (output gain 0.01: it starts near the box's middle).
    pub(crate) fn new(
        obs_dim: usize,
        act_dim: usize,
        (low, high): (f32, f32),
        hidden: usize,
        seed: u64,
    ) -> anyhow::Result<Self> {
        anyhow::ensure!(
            low.is_finite() && high.is_finite() && low < high,
            "the action box [{low}, {high}] is empty or unbounded"
        );
        Ok(Self {
            net: Trunk::new(obs_dim, hidden, act_dim, false, seed, 0.01)?,
            act_dim,
            low,
            high,
        })
    }

    fn half(&self) -> f32 {
        0.5 * (self.high - self.low)
    }

    /// The actions for `obs` into `pass.actions`.
    ///
    /// # Shapes
    /// - `obs`: `[rows, obs_dim]`; `pass.actions`: `[rows, act_dim]`
    pub(crate) fn forward(&self, obs: &[f32], pass: &mut ActorPass) -> anyhow::Result<()> {
        let rows = obs.len() / self.net.in_dim().max(1);
        pass.pre.resize(rows * self.act_dim, 0.0);
        self.net.forward(obs, &mut pass.tape, None, &mut pass.pre)?;
        let (mid, half) = (0.5 * (self.low + self.high), self.half());
        pass.squashed.clear();
        pass.squashed.extend(pass.pre.iter().map(|z| z.tanh()));
        pass.actions.clear();
        pass.actions
            .extend(pass.squashed.iter().map(|t| mid + half * t));
        Ok(())
    }

    /// The parameters' gradient of `sum(d_actions * actions)` through the last forward into
    /// `grads` (overwritten).
    pub(crate) fn backward(
        &self,
        pass: &mut ActorPass,
        d_actions: &[f32],
        grads: &mut [f32],
    ) -> anyhow::Result<()> {
        anyhow::ensure!(
            d_actions.len() == pass.squashed.len(),
            "{} action gradients for {} actions",
            d_actions.len(),
            pass.squashed.len()
        );
        let half = self.half();
        pass.d_pre.clear();
        pass.d_pre.extend(
            d_actions
                .iter()
                .zip(&pass.squashed)
                .map(|(d, t)| d * half * (1.0 - t * t)),
        );
        Ok(self.net.backward(&mut pass.tape, &pass.d_pre, grads)?)
    }
}

/// `target = tau * online + (1 - tau) * target`, parameter by parameter (Polyak averaging).
pub(crate) fn soft_update(target: &mut Trunk, online: &Trunk, tau: f64) {
    for (t, o) in target.params_mut().into_iter().zip(online.params()) {
        polyak(t, o, tau);
    }
}

/// [`soft_update`] on one flat buffer.
fn polyak(target: &mut [f32], online: &[f32], tau: f64) {
    for (t, o) in target.iter_mut().zip(online) {
        *t = (tau * f64::from(*o) + (1.0 - tau) * f64::from(*t)) as f32;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Worked by hand: tau 0.1 moves a target at 1 a tenth of the way to an online 3 (1.2),
    /// and a target at -2 toward 0 (-1.8); tau 1 copies.
    #[test]
    fn the_soft_update_moves_a_tau_of_the_way() {
        let mut t = [1.0f32, -2.0];
        polyak(&mut t, &[3.0, 0.0], 0.1);
        assert!(
            (t[0] - 1.2).abs() < 1e-6 && (t[1] + 1.8).abs() < 1e-6,
            "{t:?}"
        );
        polyak(&mut t, &[5.0, 7.0], 1.0);
        assert_eq!(t, [5.0, 7.0]);
        let online = Trunk::new(3, 4, 2, false, 1, 1.0).unwrap();
        let mut target = Trunk::new(3, 4, 2, false, 2, 1.0).unwrap();
        for _ in 0..2000 {
            soft_update(&mut target, &online, 0.01);
        }
        let (online, target) = (online.params()[0], target.params()[0]);
        let gap = target
            .iter()
            .zip(online)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        // (1 - tau)^2000 ~ 2e-9 of the first gap is left, but in f32 a step stalls once
        // tau |online - target| is below half an ulp: within 1 / (2 tau) ulps of the online.
        let scale = online.iter().fold(0.0f32, |m, x| m.max(x.abs()));
        let bound = 1.0 / (2.0 * 0.01) * f32::EPSILON * scale;
        assert!(
            gap <= bound,
            "the target converges to the online network: {gap} > {bound}"
        );
    }

    /// The actor's gradient through the squashing, against central finite differences of
    /// `sum(w * action)` (f32 forward: with h = 1e-3 the differences' round-off is about
    /// 6e-8 |f| / h ~ 1e-4 and their truncation h^2 / 6 f''' ~ 1e-7, inside the tolerance
    /// unless a ReLU's kink falls within h).
    #[test]
    fn the_actor_gradient_matches_finite_differences() {
        let mut actor = DeterministicActor::new(3, 2, (-2.0, 1.0), 8, 4).unwrap();
        // A larger output gain than an actor starts with, so that tanh bends.
        actor.net = Trunk::new(3, 8, 2, false, 4, 1.0).unwrap();
        let obs = [0.3, -0.5, 0.8, 1.0, 0.1, -0.2];
        let w = [0.7f32, -1.3, 0.4, 0.9];
        let mut pass = ActorPass::default();
        actor.forward(&obs, &mut pass).unwrap();
        let mut grads = vec![0.0; actor.net.n_params()];
        actor.backward(&mut pass, &w, &mut grads).unwrap();
        let objective = |actor: &DeterministicActor| {
            let mut p = ActorPass::default();
            actor.forward(&obs, &mut p).unwrap();
            p.actions
                .iter()
                .zip(&w)
                .map(|(a, w)| f64::from(a * w))
                .sum::<f64>()
        };
        let h = 1e-3f32;
        for k in (0..grads.len()).step_by(5) {
            let mut plus = actor.clone();
            plus.net.params_mut()[0][k] += h;
            let mut minus = actor.clone();
            minus.net.params_mut()[0][k] -= h;
            let fd = (objective(&plus) - objective(&minus)) / (2.0 * f64::from(h));
            let g = f64::from(grads[k]);
            assert!(
                (fd - g).abs() <= 2e-4 + 1e-3 * g.abs(),
                "parameter {k}: analytic {g}, finite differences {fd}"
            );
        }
    }
}
