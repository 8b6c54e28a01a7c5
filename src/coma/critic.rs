//! COMA's centralised critic (pymarl's `COMACritic`): for agent `a` at step `t`, the values
//! `Q(s_t, u_t^{-a}, .)` of each of its actions with the others' fixed, an MLP of
//!
//! `[state, agent a's observation, every other agent's action (one-hot, agent a's zeros),
//!   every agent's previous action (one-hot, zeros at the first step), a's one-hot id]`
//!
//! so one forward gives the counterfactual values the baseline sums over.

use std::path::Path;

use madt_model::kernels::FusedMlp;

use crate::mappo::{layout_of, load_tensors, mlp_tensors, save_tensors};
use crate::qmix::replay::EpisodeBatch;

/// What the critic reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct CriticLayout {
    pub n_agents: usize,
    pub state_dim: usize,
    pub obs_dim: usize,
    pub n_actions: usize,
}

impl CriticLayout {
    /// Input width.
    pub(crate) fn width(&self) -> usize {
        let (n, a) = (self.n_agents, self.n_actions);
        self.state_dim + self.obs_dim + 2 * n * a + n
    }

    /// Appends every agent's input row for one step to `out`: `state` `[state]`, `obs`
    /// `[N, obs]`, the joint action `actions` `[N]` and the one before it `last` (`None` at
    /// an episode's first step).
    pub(crate) fn push(
        &self,
        state: &[f32],
        obs: &[f32],
        actions: &[u32],
        last: Option<&[u32]>,
        out: &mut Vec<f32>,
    ) {
        let (n, a, o) = (self.n_agents, self.n_actions, self.obs_dim);
        for j in 0..n {
            out.extend_from_slice(state);
            out.extend_from_slice(&obs[j * o..(j + 1) * o]);
            let at = out.len();
            out.resize(at + 2 * n * a + n, 0.0);
            let row = &mut out[at..];
            for (i, &u) in actions.iter().enumerate() {
                if i != j {
                    row[i * a + u as usize] = 1.0;
                }
            }
            for (i, &u) in last.into_iter().flatten().enumerate() {
                row[n * a + i * a + u as usize] = 1.0;
            }
            row[2 * n * a + j] = 1.0;
        }
    }

    /// The critic's inputs over `batch` with the joint actions `joint` `[T + 1, B, N]` (the
    /// batch's, and at a truncated episode's last state the ones its bootstrap takes) into
    /// `out`, `[T + 1, B * N, width]`; zeros past each episode's last state.
    pub(crate) fn batch_inputs(&self, batch: &EpisodeBatch, joint: &[u32], out: &mut Vec<f32>) {
        let (n, o, s, b) = (self.n_agents, self.obs_dim, self.state_dim, batch.episodes);
        out.clear();
        for t in 0..=batch.steps {
            for e in 0..b {
                if t > 0 && !batch.mask[(t - 1) * b + e] {
                    out.resize(out.len() + n * self.width(), 0.0);
                    continue;
                }
                let cell = t * b + e;
                let last = (t > 0).then(|| &joint[(cell - b) * n..][..n]);
                self.push(
                    &batch.state[cell * s..][..s],
                    &batch.obs[cell * n * o..][..n * o],
                    &joint[cell * n..][..n],
                    last,
                    out,
                );
            }
        }
    }
}

/// Writes the critic's layers (`l{i}.weight`, `l{i}.bias`) to the safetensors file `path`.
pub(crate) fn save(net: &FusedMlp, path: &Path) -> anyhow::Result<()> {
    let mut tensors = Vec::new();
    mlp_tensors("", net, &mut tensors);
    save_tensors(tensors, &[], path)
}

/// Reads what [`save`] wrote into `net`, refusing another network's.
pub(crate) fn load(net: &mut FusedMlp, path: &Path) -> anyhow::Result<()> {
    let mut tensors = Vec::new();
    mlp_tensors("", net, &mut tensors);
    let layout = layout_of(&tensors);
    load_tensors(&layout, vec![net.params_mut()], &mut [], path)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two agents of three actions: agent 0's row holds agent 1's action only, agent 1's
    /// agent 0's; both hold the previous joint action and their own id.
    #[test]
    fn each_row_holds_the_others_actions_and_the_previous_joint_action() {
        let l = CriticLayout {
            n_agents: 2,
            state_dim: 1,
            obs_dim: 1,
            n_actions: 3,
        };
        let mut out = Vec::new();
        l.push(&[9.0], &[0.5, 0.7], &[2, 1], Some(&[0, 2]), &mut out);
        #[rustfmt::skip]
        let want = [
            9.0, 0.5, /* others */ 0.0, 0.0, 0.0, 0.0, 1.0, 0.0,
            /* last */ 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, /* id */ 1.0, 0.0,
            9.0, 0.7, /* others */ 0.0, 0.0, 1.0, 0.0, 0.0, 0.0,
            /* last */ 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, /* id */ 0.0, 1.0,
        ];
        assert_eq!(l.width(), 16);
        assert_eq!(out, want);
        out.clear();
        l.push(&[9.0], &[0.5, 0.7], &[2, 1], None, &mut out);
        assert!(out[8..14].iter().all(|x| *x == 0.0));
    }
}
