//! MAPPO's actor on discrete action spaces: the parameter-shared [`Trunk`] on each agent's
//! observation plus a one-hot agent id, a masked categorical over its logits.
//!
//! The trainer calls the slice methods (`forward`, `choose`, `backward`), which keep their
//! tapes for the backward; the [`Actor`] implementation serves what acts through the seams
//! (collection) with a feed-forward trunk.

use std::path::Path;

use candle_core::Tensor;
use madt_ppo::{Acted, ActionMode, Actor, Evaluated, PolicyBatch, PpoError, categorical};
use rayon::prelude::*;

use super::trunk::{Sequences, Trunk, TrunkTape};

/// Rows per task of the categorical's row-wise work (log-softmax, its backward).
const ROW_BLOCK: usize = 1024;

/// [`categorical::log_softmax`] over blocks of rows on the rayon pool.
fn log_softmax_rows(
    logits: &mut [f32],
    avail: Option<&[u8]>,
    n_actions: usize,
) -> madt_ppo::Result<()> {
    if n_actions == 0 || avail.is_some_and(|m| m.len() != logits.len()) {
        // The serial call reports the shape error.
        return categorical::log_softmax(logits, avail, n_actions);
    }
    let block = ROW_BLOCK * n_actions;
    // A row's error names it within its block: say where the block starts.
    let located = |b: usize, e: PpoError| match e {
        PpoError::Input { name, message } => PpoError::Input {
            name,
            message: format!("{message} (of the rows from {})", b * ROW_BLOCK),
        },
        other => other,
    };
    match avail {
        Some(m) => logits
            .par_chunks_mut(block)
            .zip(m.par_chunks(block))
            .enumerate()
            .try_for_each(|(b, (z, m))| {
                categorical::log_softmax(z, Some(m), n_actions).map_err(|e| located(b, e))
            }),
        None => logits
            .par_chunks_mut(block)
            .enumerate()
            .try_for_each(|(b, z)| {
                categorical::log_softmax(z, None, n_actions).map_err(|e| located(b, e))
            }),
    }
}

/// The shared actors' input rows, each agent's observation then its one-hot id, from `obs`
/// `[B, N, obs_dim]`; returns the rows (`B N`).
pub(super) fn agent_inputs(
    obs: &[f32],
    n: usize,
    o: usize,
    inputs: &mut Vec<f32>,
) -> madt_ppo::Result<usize> {
    if n * o == 0 || !obs.len().is_multiple_of(n * o) {
        return Err(PpoError::Input {
            name: "obs",
            message: format!("{} values are not rows of {n} agents x {o}", obs.len()),
        });
    }
    let rows = obs.len() / o;
    inputs.clear();
    inputs.reserve(rows * (o + n));
    for (r, row) in obs.chunks_exact(o).enumerate() {
        inputs.extend_from_slice(row);
        inputs.extend((0..n).map(|j| f32::from(u8::from(j == r % n))));
    }
    Ok(rows)
}

/// The shared actor: `obs ++ one_hot(agent) -> trunk -> logits` (discrete actions).
#[derive(Debug, Clone)]
pub struct CategoricalActor {
    net: Trunk,
    n_agents: usize,
    obs_dim: usize,
    n_actions: usize,
}

/// An actor for `n_agents` agents with `obs_dim` observations and `n_actions` actions on a
/// trunk `hidden` wide (recurrent or not), its weights drawn from `seed` (output gain 0.01:
/// the policy starts near uniform).
pub fn categorical_actor(
    n_agents: usize,
    obs_dim: usize,
    n_actions: usize,
    hidden: usize,
    recurrent: bool,
    seed: u64,
) -> anyhow::Result<CategoricalActor> {
    let net = Trunk::new(obs_dim + n_agents, hidden, n_actions, recurrent, seed, 0.01)?;
    Ok(CategoricalActor {
        net,
        n_agents,
        obs_dim,
        n_actions,
    })
}

/// What the actor's forward keeps for its backward, and its buffers.
#[derive(Debug, Clone, Default)]
pub struct ActorTape {
    trunk: TrunkTape,
    /// `[rows, n_actions]` log-probabilities of the last forward.
    pub log_probs: Vec<f32>,
    d_logits: Vec<f32>,
}

impl ActorTape {
    /// Every sequence's state after the last forward (empty for a feed-forward trunk).
    pub fn last_state(&self) -> &[f32] {
        self.trunk.last_state()
    }
}

impl CategoricalActor {
    /// The network.
    pub fn net(&self) -> &Trunk {
        &self.net
    }

    /// The network, for the optimiser.
    pub fn net_mut(&mut self) -> &mut Trunk {
        &mut self.net
    }

    /// Agents, observation width and actions.
    pub fn dims(&self) -> (usize, usize, usize) {
        (self.n_agents, self.obs_dim, self.n_actions)
    }

    /// Log-probabilities `[B * N, n_actions]` into `tape.log_probs`, masked by `avail`; a
    /// recurrent trunk reads the `B * N` agent rows as `[steps, sequences]` of `seq`.
    ///
    /// # Shapes
    /// - `obs`: `[B, N, obs_dim]`; `avail`: `[B, N, n_actions]`
    pub fn forward(
        &self,
        obs: &[f32],
        avail: Option<&[u8]>,
        seq: Option<Sequences<'_>>,
        tape: &mut ActorTape,
    ) -> madt_ppo::Result<()> {
        let (n, o) = (self.n_agents, self.obs_dim);
        let rows = agent_inputs(obs, n, o, self.net.input_mut(&mut tape.trunk))?;
        tape.log_probs.resize(rows * self.n_actions, 0.0);
        self.net
            .forward_tape(&mut tape.trunk, seq, &mut tape.log_probs)?;
        let softmax = log_softmax_rows(&mut tape.log_probs, avail, self.n_actions);
        if softmax.is_err() {
            // Half-normalised rows are nothing to choose from or go back through.
            tape.trunk.forget();
            tape.log_probs.clear();
        }
        softmax
    }

    /// Chooses an action per row of the last [`forward`](Self::forward), writing the actions
    /// and their log-probabilities.
    pub fn choose(
        &self,
        tape: &ActorTape,
        mode: ActionMode,
        rng: &mut dyn rand::RngCore,
        actions: &mut [u32],
        log_probs: &mut [f32],
    ) -> madt_ppo::Result<()> {
        let rows = tape.log_probs.len() / self.n_actions;
        if actions.len() != rows || log_probs.len() != rows {
            return Err(PpoError::Input {
                name: "actions",
                message: format!(
                    "{} actions and {} log-probabilities for {rows} rows",
                    actions.len(),
                    log_probs.len()
                ),
            });
        }
        for ((row, a), lp) in tape
            .log_probs
            .chunks_exact(self.n_actions)
            .zip(actions.iter_mut())
            .zip(log_probs.iter_mut())
        {
            let pick = categorical::choose(row, mode, rng)?;
            *a = pick as u32;
            *lp = row[pick];
        }
        Ok(())
    }

    /// The gradient of `sum d_log_prob log p(action) + d_entropy H` through the last
    /// [`forward`](Self::forward) into `grads` (overwritten).
    pub fn backward(
        &self,
        tape: &mut ActorTape,
        actions: &[u32],
        d_log_prob: &[f32],
        d_entropy: &[f32],
        grads: &mut [f32],
    ) -> madt_ppo::Result<()> {
        tape.d_logits.resize(tape.log_probs.len(), 0.0);
        // Rows are independent: blocks of them on the pool give the same bits on any number
        // of threads.
        let a = self.n_actions;
        if actions.len() * a != tape.log_probs.len()
            || d_log_prob.len() != actions.len()
            || d_entropy.len() != actions.len()
        {
            return Err(PpoError::Input {
                name: "actions",
                message: format!(
                    "{} actions, {} and {} upstream gradients for {} rows",
                    actions.len(),
                    d_log_prob.len(),
                    d_entropy.len(),
                    tape.log_probs.len() / a
                ),
            });
        }
        tape.log_probs
            .par_chunks(ROW_BLOCK * a)
            .zip(tape.d_logits.par_chunks_mut(ROW_BLOCK * a))
            .zip(actions.par_chunks(ROW_BLOCK))
            .zip(
                d_log_prob
                    .par_chunks(ROW_BLOCK)
                    .zip(d_entropy.par_chunks(ROW_BLOCK)),
            )
            .try_for_each(|(((lp, dz), acts), (dl, de))| {
                categorical::backward(lp, acts, dl, de, dz)
            })?;
        self.net.backward(&mut tape.trunk, &tape.d_logits, grads)
    }

    /// Writes the weights (`l{i}.weight`, `l{i}.bias`).
    pub fn save(&self, path: &Path) -> anyhow::Result<()> {
        self.net.save(&[], path)
    }

    /// Reads weights [`save`](Self::save) wrote (or a candle `VarMap` of the same names).
    pub fn load(&mut self, path: &Path) -> anyhow::Result<()> {
        self.net.load(&mut [], path)
    }

    fn slices(batch: &PolicyBatch<'_>) -> madt_ppo::Result<(Vec<f32>, Option<Vec<u8>>)> {
        let obs = batch.obs.flatten_all()?.to_vec1::<f32>()?;
        let avail = match batch.avail {
            Some(a) => Some(
                a.to_dtype(candle_core::DType::U8)?
                    .flatten_all()?
                    .to_vec1()?,
            ),
            None => None,
        };
        Ok((obs, avail))
    }

    fn check_agents(&self, batch: &PolicyBatch<'_>) -> madt_ppo::Result<(usize, usize)> {
        let (b, n, _) = batch.obs.dims3()?;
        if n != self.n_agents {
            return Err(PpoError::Input {
                name: "obs",
                message: format!("{n} agents, the actor has {}", self.n_agents),
            });
        }
        Ok((b, n))
    }
}

/// Acting through the seam is stateless: an actor on a recurrent trunk refuses it (its state
/// lives in the trainer's rollout).
impl Actor for CategoricalActor {
    fn act(
        &self,
        batch: &PolicyBatch<'_>,
        mode: ActionMode,
        rng: &mut dyn rand::RngCore,
    ) -> madt_ppo::Result<Acted> {
        let (b, n) = self.check_agents(batch)?;
        let (obs, avail) = Self::slices(batch)?;
        let mut tape = ActorTape::default();
        self.forward(&obs, avail.as_deref(), None, &mut tape)?;
        let (mut actions, mut log_probs) = (vec![0u32; b * n], vec![0f32; b * n]);
        self.choose(&tape, mode, rng, &mut actions, &mut log_probs)?;
        let dev = batch.obs.device();
        Ok(Acted {
            actions: Tensor::from_vec(actions, (b, n), dev)?,
            log_probs: Tensor::from_vec(log_probs, (b, n), dev)?,
        })
    }

    /// Values only: the fused network is trained through [`CategoricalActor::backward`], not through
    /// candle's graph.
    fn evaluate(&self, batch: &PolicyBatch<'_>, actions: &Tensor) -> madt_ppo::Result<Evaluated> {
        let (b, n) = self.check_agents(batch)?;
        let (obs, avail) = Self::slices(batch)?;
        let mut tape = ActorTape::default();
        self.forward(&obs, avail.as_deref(), None, &mut tape)?;
        let actions = actions.flatten_all()?.to_vec1::<u32>()?;
        let a = self.n_actions;
        let mut log_probs = Vec::with_capacity(b * n);
        let mut entropy = Vec::with_capacity(b * n);
        for (row, &act) in tape.log_probs.chunks_exact(a).zip(&actions) {
            log_probs.push(*row.get(act as usize).ok_or_else(|| PpoError::Input {
                name: "actions",
                message: format!("action {act} of {a}"),
            })?);
            entropy.push(categorical::entropy(row));
        }
        let dev = batch.obs.device();
        Ok(Evaluated {
            log_probs: Tensor::from_vec(log_probs, (b, n), dev)?,
            entropy: Tensor::from_vec(entropy, (b, n), dev)?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn batch(b: usize, n: usize, o: usize, a: usize) -> (Vec<f32>, Vec<u8>) {
        let obs = (0..b * n * o)
            .map(|i| ((i * 7 % 13) as f32 - 6.0) / 4.0)
            .collect();
        let mask = (0..b * n * a)
            .map(|i| u8::from(i % a == 0 || (i % 4 != 1 && i % 3 != 0)))
            .collect();
        (obs, mask)
    }

    #[test]
    fn unavailable_actions_are_never_sampled_and_have_probability_zero() {
        let actor = categorical_actor(2, 3, 4, 8, false, 1).unwrap();
        let (obs, mask) = batch(5, 2, 3, 4);
        let mut tape = ActorTape::default();
        actor.forward(&obs, Some(&mask), None, &mut tape).unwrap();
        for (l, m) in tape.log_probs.iter().zip(&mask) {
            assert_eq!(
                l.exp() == 0.0,
                *m == 0,
                "probability zero exactly when masked"
            );
        }
        let mut rng = rand::rngs::StdRng::seed_from_u64(0);
        let (mut acts, mut lps) = (vec![0u32; 10], vec![0f32; 10]);
        for _ in 0..50 {
            actor
                .choose(&tape, ActionMode::Sample, &mut rng, &mut acts, &mut lps)
                .unwrap();
            for (row, a) in acts.iter().enumerate() {
                assert_eq!(
                    mask[row * 4 + *a as usize],
                    1,
                    "row {row} took a masked action"
                );
            }
        }
    }

    /// The fused actor's gradient of `sum log p(a) + c H` against finite differences of the
    /// same function, masked actions included, along the output layer's parameters: the
    /// function is smooth there (no ReLU after them), so that the difference is exact to
    /// second order; the hidden layers' gradients are the fused MLP's, checked in madt-model.
    #[test]
    fn actor_backward_matches_finite_differences() {
        let mut actor = categorical_actor(2, 3, 4, 8, false, 3).unwrap();
        // A larger output gain than acting uses, so that the entropy term has a gradient.
        actor.net = Trunk::new(5, 8, 4, false, 3, 1.0).unwrap();
        let (obs, mask) = batch(6, 2, 3, 4);
        let mut tape = ActorTape::default();
        actor.forward(&obs, Some(&mask), None, &mut tape).unwrap();
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        let (mut acts, mut lps) = (vec![0u32; 12], vec![0f32; 12]);
        actor
            .choose(&tape, ActionMode::Sample, &mut rng, &mut acts, &mut lps)
            .unwrap();
        let (d_lp, d_h) = (vec![1.0f32; 12], vec![0.3f32; 12]);
        let mut grads = vec![0f32; actor.net.n_params()];
        let Trunk::Mlp(mlp) = actor.net.clone() else {
            unreachable!("a feed-forward trunk")
        };
        actor
            .backward(&mut tape, &acts, &d_lp, &d_h, &mut grads)
            .unwrap();
        let objective = |actor: &CategoricalActor| -> f64 {
            let mut t = ActorTape::default();
            actor.forward(&obs, Some(&mask), None, &mut t).unwrap();
            t.log_probs
                .chunks_exact(4)
                .zip(&acts)
                .map(|(row, &a)| {
                    f64::from(row[a as usize]) + 0.3 * f64::from(categorical::entropy(row))
                })
                .sum()
        };
        let (w, b) = mlp.layer_ranges(mlp.n_layers() - 1);
        let dir: Vec<f32> = (0..grads.len())
            .map(|i| {
                if w.contains(&i) || b.contains(&i) {
                    ((i * 31 % 17) as f32 - 8.0) / 8.0
                } else {
                    0.0
                }
            })
            .collect();
        let h = 1e-2f32;
        let shifted = |sign: f32| {
            let mut a = actor.clone();
            for (p, d) in a.net.params_mut()[0].iter_mut().zip(&dir) {
                *p += sign * h * d;
            }
            objective(&a)
        };
        let numeric = (shifted(1.0) - shifted(-1.0)) / (2.0 * f64::from(h));
        let analytic: f64 = grads.iter().zip(&dir).map(|(g, d)| f64::from(g * d)).sum();
        assert!(
            (numeric - analytic).abs() < 1e-3 * analytic.abs().max(1.0),
            "finite differences {numeric} vs backward {analytic}"
        );
    }

    #[test]
    fn weights_round_trip_and_a_wrong_shape_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("actor.safetensors");
        let actor = categorical_actor(2, 3, 4, 8, false, 1).unwrap();
        actor.save(&path).unwrap();
        let mut other = categorical_actor(2, 3, 4, 8, false, 2).unwrap();
        assert_ne!(other.net, actor.net);
        other.load(&path).unwrap();
        assert_eq!(other.net, actor.net);
        let mut wider = categorical_actor(2, 3, 4, 16, false, 2).unwrap();
        let err = wider.load(&path).unwrap_err().to_string();
        assert!(
            err.contains("l0.weight") || err.contains("the network needs"),
            "{err}"
        );
    }
}
