//! MAPPO's networks on the fused MLP kernel: a parameter-shared actor on each agent's
//! observation plus a one-hot agent id, and a centralised critic on the global state.
//!
//! The trainer calls the slice methods (`forward_*`, `backward`), which keep their tapes for
//! the backward; the [`Actor`] and [`Critic`] implementations serve everything else that acts
//! through the seams (collection, evaluation).

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor};
use madt_model::kernels::{FusedMlp, MlpTape, fused_mlp, he_std};
use madt_ppo::{Acted, ActionMode, Actor, Critic, Evaluated, PolicyBatch, PpoError, categorical};
use rayon::prelude::*;

/// He initialisation `N(0, 2 / fan_in)` for the hidden layers and `N(0, gain^2 / fan_in)` for
/// the output layer (0.01 starts a policy near uniform; 1 for a critic), zero biases.
pub(super) fn init(net: &mut FusedMlp, seed: u64, gain: f64) {
    let last = net.n_layers() - 1;
    net.init(seed, |l, fan_in| he_std(l == last, fan_in, gain));
}

/// Writes `net`'s parameters as `l{i}.weight` `[out, in]` and `l{i}.bias` `[out]` tensors, and
/// each of `extras` (a named vector) beside them.
pub(super) fn save_net(
    net: &FusedMlp,
    extras: &[(&str, &[f32])],
    path: &Path,
) -> anyhow::Result<()> {
    let mut tensors = HashMap::new();
    for (name, values) in extras {
        tensors.insert(
            (*name).to_owned(),
            Tensor::from_slice(values, values.len(), &Device::Cpu)?,
        );
    }
    for l in 0..net.n_layers() {
        let (w, b) = net.layer_ranges(l);
        let (fan_in, out) = (net.dims()[l], net.dims()[l + 1]);
        let p = net.params();
        tensors.insert(
            format!("l{l}.weight"),
            Tensor::from_slice(&p[w], (out, fan_in), &Device::Cpu)?,
        );
        tensors.insert(
            format!("l{l}.bias"),
            Tensor::from_slice(&p[b], out, &Device::Cpu)?,
        );
    }
    candle_core::safetensors::save(&tensors, path)?;
    Ok(())
}

/// Reads what [`save_net`] wrote into `net` and `extras` (each sized as it must be), refusing
/// a missing, extra or mis-shaped tensor.
pub(super) fn load_net(
    net: &mut FusedMlp,
    extras: &mut [(&str, &mut [f32])],
    path: &Path,
) -> anyhow::Result<()> {
    let tensors = candle_core::safetensors::load(path, &Device::Cpu)
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    anyhow::ensure!(
        tensors.len() == 2 * net.n_layers() + extras.len(),
        "{}: {} tensors, the network has {}",
        path.display(),
        tensors.len(),
        2 * net.n_layers() + extras.len()
    );
    for (name, slot) in extras.iter_mut() {
        let t = tensors
            .get(*name)
            .ok_or_else(|| anyhow::anyhow!("{}: no tensor `{name}`", path.display()))?;
        anyhow::ensure!(
            t.dims() == [slot.len()],
            "{}: `{name}` is {:?}, the network needs [{}]",
            path.display(),
            t.dims(),
            slot.len()
        );
        slot.copy_from_slice(&t.to_dtype(candle_core::DType::F32)?.to_vec1::<f32>()?);
    }
    for l in 0..net.n_layers() {
        let (wr, br) = net.layer_ranges(l);
        let (fan_in, out) = (net.dims()[l], net.dims()[l + 1]);
        for (name, range, shape) in [
            (format!("l{l}.weight"), wr, vec![out, fan_in]),
            (format!("l{l}.bias"), br, vec![out]),
        ] {
            let t = tensors
                .get(&name)
                .ok_or_else(|| anyhow::anyhow!("{}: no tensor `{name}`", path.display()))?;
            anyhow::ensure!(
                t.dims() == shape.as_slice(),
                "{}: `{name}` is {:?}, the network needs {shape:?}",
                path.display(),
                t.dims()
            );
            let values = t
                .to_dtype(candle_core::DType::F32)?
                .flatten_all()?
                .to_vec1::<f32>()?;
            net.params_mut()[range].copy_from_slice(&values);
        }
    }
    Ok(())
}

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

/// The shared actor: `obs ++ one_hot(agent) -> hidden -> hidden -> logits` (discrete actions).
#[derive(Debug, Clone)]
pub struct MlpActor {
    net: FusedMlp,
    n_agents: usize,
    obs_dim: usize,
    n_actions: usize,
}

/// An actor for `n_agents` agents with `obs_dim` observations and `n_actions` actions, its
/// weights drawn from `seed`.
pub fn mlp_actor(
    n_agents: usize,
    obs_dim: usize,
    n_actions: usize,
    hidden: usize,
    seed: u64,
) -> anyhow::Result<MlpActor> {
    let mut net = fused_mlp(&[obs_dim + n_agents, hidden, hidden, n_actions])?;
    init(&mut net, seed, 0.01);
    Ok(MlpActor {
        net,
        n_agents,
        obs_dim,
        n_actions,
    })
}

/// What the actor's forward keeps for its backward, and its buffers.
#[derive(Debug, Clone, Default)]
pub struct ActorTape {
    mlp: MlpTape,
    /// `[rows, n_actions]` log-probabilities of the last forward.
    pub log_probs: Vec<f32>,
    d_logits: Vec<f32>,
}

impl MlpActor {
    /// The network.
    pub fn net(&self) -> &FusedMlp {
        &self.net
    }

    /// The network, for the optimiser.
    pub fn net_mut(&mut self) -> &mut FusedMlp {
        &mut self.net
    }

    /// Agents, observation width and actions.
    pub fn dims(&self) -> (usize, usize, usize) {
        (self.n_agents, self.obs_dim, self.n_actions)
    }

    /// Log-probabilities `[B * N, n_actions]` into `tape.log_probs`, masked by `avail`.
    ///
    /// # Shapes
    /// - `obs`: `[B, N, obs_dim]`; `avail`: `[B, N, n_actions]`
    pub fn forward(
        &self,
        obs: &[f32],
        avail: Option<&[u8]>,
        tape: &mut ActorTape,
    ) -> madt_ppo::Result<()> {
        let (n, o) = (self.n_agents, self.obs_dim);
        let rows = agent_inputs(obs, n, o, tape.mlp.input_mut())?;
        tape.log_probs.resize(rows * self.n_actions, 0.0);
        self.net
            .forward_tape(&mut tape.mlp, &mut tape.log_probs)
            .map_err(model_error)?;
        let softmax = log_softmax_rows(&mut tape.log_probs, avail, self.n_actions);
        if softmax.is_err() {
            // Half-normalised rows are nothing to choose from or go back through.
            tape.mlp.forget();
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
        self.net
            .backward(&mut tape.mlp, &tape.d_logits, grads)
            .map_err(model_error)
    }

    /// Writes the weights (`l{i}.weight`, `l{i}.bias`).
    pub fn save(&self, path: &Path) -> anyhow::Result<()> {
        save_net(&self.net, &[], path)
    }

    /// Reads weights [`save`](Self::save) wrote (or a candle `VarMap` of the same names).
    pub fn load(&mut self, path: &Path) -> anyhow::Result<()> {
        load_net(&mut self.net, &mut [], path)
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

pub(super) fn model_error(e: madt_model::ModelError) -> PpoError {
    PpoError::Input {
        name: "network",
        message: e.to_string(),
    }
}

impl Actor for MlpActor {
    fn act(
        &self,
        batch: &PolicyBatch<'_>,
        mode: ActionMode,
        rng: &mut dyn rand::RngCore,
    ) -> madt_ppo::Result<Acted> {
        let (b, n) = self.check_agents(batch)?;
        let (obs, avail) = Self::slices(batch)?;
        let mut tape = ActorTape::default();
        self.forward(&obs, avail.as_deref(), &mut tape)?;
        let (mut actions, mut log_probs) = (vec![0u32; b * n], vec![0f32; b * n]);
        self.choose(&tape, mode, rng, &mut actions, &mut log_probs)?;
        let dev = batch.obs.device();
        Ok(Acted {
            actions: Tensor::from_vec(actions, (b, n), dev)?,
            log_probs: Tensor::from_vec(log_probs, (b, n), dev)?,
        })
    }

    /// Values only: the fused network is trained through [`MlpActor::backward`], not through
    /// candle's graph.
    fn evaluate(&self, batch: &PolicyBatch<'_>, actions: &Tensor) -> madt_ppo::Result<Evaluated> {
        let (b, n) = self.check_agents(batch)?;
        let (obs, avail) = Self::slices(batch)?;
        let mut tape = ActorTape::default();
        self.forward(&obs, avail.as_deref(), &mut tape)?;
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

/// A centralised critic on the global state.
#[derive(Debug, Clone)]
pub struct MlpCritic {
    net: FusedMlp,
}

/// A critic on `input_dim` inputs, its weights drawn from `seed`.
pub fn mlp_critic(input_dim: usize, hidden: usize, seed: u64) -> anyhow::Result<MlpCritic> {
    let mut net = fused_mlp(&[input_dim, hidden, hidden, 1])?;
    init(&mut net, seed, 1.0);
    Ok(MlpCritic { net })
}

impl MlpCritic {
    /// The network.
    pub fn net(&self) -> &FusedMlp {
        &self.net
    }

    /// The network, for the optimiser.
    pub fn net_mut(&mut self) -> &mut FusedMlp {
        &mut self.net
    }

    /// `[B]` values of `[B, input_dim]` inputs into `values`, keeping `tape` for the backward.
    pub fn forward(
        &self,
        input: &[f32],
        tape: &mut MlpTape,
        values: &mut Vec<f32>,
    ) -> anyhow::Result<()> {
        values.resize(input.len() / self.net.in_dim(), 0.0);
        Ok(self.net.forward(input, tape, values)?)
    }

    /// Writes the weights.
    pub fn save(&self, path: &Path) -> anyhow::Result<()> {
        save_net(&self.net, &[], path)
    }

    /// Reads weights [`save`](Self::save) wrote.
    pub fn load(&mut self, path: &Path) -> anyhow::Result<()> {
        load_net(&mut self.net, &mut [], path)
    }
}

impl Critic for MlpCritic {
    fn values(&self, input: &Tensor) -> madt_ppo::Result<Tensor> {
        let (b, _) = input.dims2()?;
        let x = input.flatten_all()?.to_vec1::<f32>()?;
        let mut values = vec![0f32; b];
        self.net
            .forward(&x, &mut MlpTape::default(), &mut values)
            .map_err(model_error)?;
        Ok(Tensor::from_vec(values, b, input.device())?)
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
        let actor = mlp_actor(2, 3, 4, 8, 1).unwrap();
        let (obs, mask) = batch(5, 2, 3, 4);
        let mut tape = ActorTape::default();
        actor.forward(&obs, Some(&mask), &mut tape).unwrap();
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
        let mut actor = mlp_actor(2, 3, 4, 8, 3).unwrap();
        // A larger output gain than acting uses, so that the entropy term has a gradient.
        init(&mut actor.net, 3, 1.0);
        let (obs, mask) = batch(6, 2, 3, 4);
        let mut tape = ActorTape::default();
        actor.forward(&obs, Some(&mask), &mut tape).unwrap();
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        let (mut acts, mut lps) = (vec![0u32; 12], vec![0f32; 12]);
        actor
            .choose(&tape, ActionMode::Sample, &mut rng, &mut acts, &mut lps)
            .unwrap();
        let (d_lp, d_h) = (vec![1.0f32; 12], vec![0.3f32; 12]);
        let mut grads = vec![0f32; actor.net.n_params()];
        actor
            .backward(&mut tape, &acts, &d_lp, &d_h, &mut grads)
            .unwrap();
        let objective = |actor: &MlpActor| -> f64 {
            let mut t = ActorTape::default();
            actor.forward(&obs, Some(&mask), &mut t).unwrap();
            t.log_probs
                .chunks_exact(4)
                .zip(&acts)
                .map(|(row, &a)| {
                    f64::from(row[a as usize]) + 0.3 * f64::from(categorical::entropy(row))
                })
                .sum()
        };
        let (w, b) = actor.net.layer_ranges(actor.net.n_layers() - 1);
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
            for (p, d) in a.net.params_mut().iter_mut().zip(&dir) {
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
        let actor = mlp_actor(2, 3, 4, 8, 1).unwrap();
        actor.save(&path).unwrap();
        let mut other = mlp_actor(2, 3, 4, 8, 2).unwrap();
        assert_ne!(other.net.params(), actor.net.params());
        other.load(&path).unwrap();
        assert_eq!(other.net.params(), actor.net.params());
        let mut wider = mlp_actor(2, 3, 4, 16, 2).unwrap();
        let err = wider.load(&path).unwrap_err().to_string();
        assert!(
            err.contains("l0.weight") || err.contains("the network needs"),
            "{err}"
        );
    }
}
