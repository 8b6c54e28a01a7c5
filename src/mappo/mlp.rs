//! MAPPO's networks: a parameter-shared MLP actor on each agent's observation plus a one-hot
//! agent id, and a centralised MLP critic on the global state.

use candle_core::{D, DType, Tensor};
use candle_nn::{Linear, VarBuilder};
use madt_model::{linear, masked_logits};
use madt_ppo::{Acted, ActionMode, Actor, Critic, Evaluated, PolicyBatch, PpoError};

/// Linear layers with ReLU between them.
#[derive(Debug, Clone)]
pub struct Mlp {
    layers: Vec<Linear>,
}

/// An MLP through `dims` (`[in, hidden..., out]`); layers `l0`, `l1`, ... under `vb`.
pub fn mlp(dims: &[usize], vb: VarBuilder) -> candle_core::Result<Mlp> {
    let layers = dims
        .windows(2)
        .enumerate()
        .map(|(i, w)| linear(w[0], w[1], vb.pp(format!("l{i}"))))
        .collect::<candle_core::Result<_>>()?;
    Ok(Mlp { layers })
}

/// Seeds every variable of an MLP's `varmap`: He initialisation `N(0, 2 / fan_in)` for the
/// hidden layers, and `N(0, (gain^2) / fan_in)` for the output layer `l{last}` (a small gain,
/// 0.01, starts a policy near uniform; 1 for a critic), zero biases.
pub fn init_mlp(
    varmap: &candle_nn::VarMap,
    seed: u64,
    last: usize,
    gain: f64,
) -> candle_core::Result<()> {
    let out = format!("l{last}.weight");
    madt_model::reinitialise_with(varmap, seed, |name, dims| {
        let fan_in = dims.get(1).copied().unwrap_or(1).max(1) as f64;
        if name.ends_with(&out) {
            gain / fan_in.sqrt()
        } else {
            (2.0 / fan_in).sqrt()
        }
    })
    .map_err(|e| candle_core::Error::Msg(e.to_string()))
}

impl Mlp {
    /// # Shapes
    /// - `x`: `[..., in]`; output `[..., out]`
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let mut h = x.clone();
        for (i, l) in self.layers.iter().enumerate() {
            // One fused op (GEMM from the bias rows, two GEMMs and a column sum back) instead
            // of a transpose, a broadcast matmul and a broadcast add in candle's graph.
            h = madt_model::kernels::linear(&h, l.weight(), l.bias().expect("bias"))?;
            if i + 1 < self.layers.len() {
                h = h.relu()?;
            }
        }
        Ok(h)
    }
}

/// The shared actor: `obs ++ one_hot(agent) -> hidden -> logits` (discrete actions).
#[derive(Debug, Clone)]
pub struct MlpActor {
    net: Mlp,
    n_agents: usize,
}

/// An actor for `n_agents` agents with `obs_dim` observations and `n_actions` actions.
pub fn mlp_actor(
    n_agents: usize,
    obs_dim: usize,
    n_actions: usize,
    hidden: usize,
    vb: VarBuilder,
) -> candle_core::Result<MlpActor> {
    Ok(MlpActor {
        net: mlp(&[obs_dim + n_agents, hidden, hidden, n_actions], vb)?,
        n_agents,
    })
}

impl MlpActor {
    /// Log-probabilities over actions with the mask applied: `[B, N, n]`.
    fn log_probs(&self, batch: &PolicyBatch<'_>) -> madt_ppo::Result<Tensor> {
        let (b, n, _) = batch.obs.dims3()?;
        if n != self.n_agents {
            return Err(PpoError::Input {
                name: "obs",
                message: format!("{n} agents, the actor has {}", self.n_agents),
            });
        }
        let ids = Tensor::eye(n, DType::F32, batch.obs.device())?
            .unsqueeze(0)?
            .broadcast_as((b, n, n))?;
        let x = Tensor::cat(&[batch.obs, &ids], 2)?;
        let mut logits = self.net.forward(&x)?;
        if let Some(avail) = batch.avail {
            logits = masked_logits(&logits, avail).map_err(|e| PpoError::Input {
                name: "avail",
                message: e.to_string(),
            })?;
        }
        Ok(candle_nn::ops::log_softmax(&logits, D::Minus1)?)
    }
}

impl Actor for MlpActor {
    fn act(
        &self,
        batch: &PolicyBatch<'_>,
        mode: ActionMode,
        rng: &mut dyn rand::RngCore,
    ) -> madt_ppo::Result<Acted> {
        let lp = self.log_probs(batch)?;
        let (b, n, a) = lp.dims3()?;
        let rows = lp.flatten_all()?.to_vec1::<f32>()?;
        let mut actions = Vec::with_capacity(b * n);
        let mut chosen_lp = Vec::with_capacity(b * n);
        for row in rows.chunks_exact(a) {
            let pick = match mode {
                ActionMode::Greedy => (0..a)
                    .max_by(|&x, &y| row[x].total_cmp(&row[y]).then(y.cmp(&x)))
                    .expect("an action"),
                ActionMode::Sample => {
                    // Inverse CDF on the probabilities; masked actions have probability 0.
                    let u = (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
                    let mut acc = 0.0;
                    let mut pick = None;
                    for (i, l) in row.iter().enumerate() {
                        let p = f64::from(l.exp());
                        if p > 0.0 {
                            acc += p;
                            pick = Some(i);
                            if u < acc {
                                break;
                            }
                        }
                    }
                    pick.ok_or_else(|| PpoError::Input {
                        name: "avail",
                        message: "an agent has no available action".into(),
                    })?
                }
            };
            actions.push(pick as u32);
            chosen_lp.push(row[pick]);
        }
        let dev = batch.obs.device();
        Ok(Acted {
            actions: Tensor::from_vec(actions, (b, n), dev)?,
            log_probs: Tensor::from_vec(chosen_lp, (b, n), dev)?,
        })
    }

    fn evaluate(&self, batch: &PolicyBatch<'_>, actions: &Tensor) -> madt_ppo::Result<Evaluated> {
        let lp = self.log_probs(batch)?;
        let log_probs = lp.gather(&actions.unsqueeze(2)?, 2)?.squeeze(2)?;
        // p log p with masked actions counted as 0 (their log p is -inf).
        let finite = lp.ge(f32::MIN)?;
        let safe = finite.where_cond(&lp, &lp.zeros_like()?)?;
        let entropy = (safe.exp()? * &safe)?.sum(2)?.neg()?;
        // exp(0) at masked entries is 1, but they are multiplied by safe = 0.
        Ok(Evaluated { log_probs, entropy })
    }
}

/// A centralised critic on the global state.
#[derive(Debug, Clone)]
pub struct MlpCritic {
    net: Mlp,
}

/// A critic on `input_dim` inputs.
pub fn mlp_critic(
    input_dim: usize,
    hidden: usize,
    vb: VarBuilder,
) -> candle_core::Result<MlpCritic> {
    Ok(MlpCritic {
        net: mlp(&[input_dim, hidden, hidden, 1], vb)?,
    })
}

impl Critic for MlpCritic {
    fn values(&self, input: &Tensor) -> madt_ppo::Result<Tensor> {
        Ok(self.net.forward(input)?.squeeze(D::Minus1)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use candle_nn::VarMap;
    use rand::SeedableRng;

    #[test]
    fn unavailable_actions_are_never_sampled_and_have_probability_zero() {
        let dev = Device::Cpu;
        let varmap = VarMap::new();
        let actor = mlp_actor(
            2,
            3,
            4,
            8,
            VarBuilder::from_varmap(&varmap, DType::F32, &dev),
        )
        .unwrap();
        init_mlp(&varmap, 1, 2, 0.01).unwrap();
        let obs = Tensor::randn(0f32, 1.0, (5, 2, 3), &dev).unwrap();
        let mask: Vec<u8> = (0..5 * 2 * 4)
            .map(|i| u8::from(i % 4 != 1 && i % 3 != 0))
            .collect();
        let avail = Tensor::from_vec(mask.clone(), (5, 2, 4), &dev).unwrap();
        let batch = PolicyBatch {
            obs: &obs,
            avail: Some(&avail),
        };
        let mut rng = rand::rngs::StdRng::seed_from_u64(0);
        for _ in 0..50 {
            let acted = actor.act(&batch, ActionMode::Sample, &mut rng).unwrap();
            for (row, a) in acted
                .actions
                .flatten_all()
                .unwrap()
                .to_vec1::<u32>()
                .unwrap()
                .iter()
                .enumerate()
            {
                assert_eq!(
                    mask[row * 4 + *a as usize],
                    1,
                    "row {row} took a masked action"
                );
            }
        }
        let lp = actor
            .log_probs(&batch)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        for (l, m) in lp.iter().zip(&mask) {
            assert_eq!(
                l.exp() == 0.0,
                *m == 0,
                "probability zero exactly when masked"
            );
        }
        let acted = actor.act(&batch, ActionMode::Greedy, &mut rng).unwrap();
        let ev = actor.evaluate(&batch, &acted.actions).unwrap();
        let diff = (ev.log_probs - acted.log_probs)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap();
        assert!(diff.to_scalar::<f32>().unwrap() < 1e-6);
        let ent = ev.entropy.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!(ent.iter().all(|e| e.is_finite() && *e >= 0.0), "{ent:?}");
        // Entropy's gradient exists and is finite despite the masked -inf entries.
        let g = ev.entropy.sum_all().unwrap().backward().unwrap();
        for var in varmap.all_vars() {
            let norm = g
                .get(var.as_tensor())
                .unwrap()
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap();
            assert!(norm.to_scalar::<f32>().unwrap().is_finite());
        }
    }
}

#[cfg(test)]
mod learning {
    use super::*;
    use candle_core::Device;
    use candle_nn::VarMap;

    #[test]
    fn a_positive_advantage_raises_the_actions_probability() {
        let dev = Device::Cpu;
        let varmap = VarMap::new();
        let actor = mlp_actor(
            2,
            3,
            4,
            16,
            VarBuilder::from_varmap(&varmap, DType::F32, &dev),
        )
        .unwrap();
        init_mlp(&varmap, 2, 2, 0.01).unwrap();
        let obs = Tensor::randn(0f32, 1.0, (8, 2, 3), &dev).unwrap();
        let avail = Tensor::ones((8, 2, 4), DType::U8, &dev).unwrap();
        let batch = PolicyBatch {
            obs: &obs,
            avail: Some(&avail),
        };
        let actions = Tensor::full(2u32, (8, 2), &dev).unwrap();
        let before = actor.evaluate(&batch, &actions).unwrap().log_probs;
        let vars: Vec<_> = {
            let d = varmap.data().lock().unwrap();
            d.iter()
                .map(|(n, v)| (n.clone(), v.clone(), false))
                .collect()
        };
        let mut opt = madt_model::AdamW::new(vars, madt_model::AdamWConfig::default()).unwrap();
        let adv = Tensor::ones((8, 2), DType::F32, &dev).unwrap();
        for _ in 0..20 {
            let ev = actor.evaluate(&batch, &actions).unwrap();
            let loss =
                madt_ppo::clipped_surrogate(&ev.log_probs, &before, &adv, 0.2, None).unwrap();
            opt.step(&loss.backward().unwrap(), 1e-3).unwrap();
        }
        let after = actor.evaluate(&batch, &actions).unwrap().log_probs;
        let gain = (after - &before)
            .unwrap()
            .mean_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(gain > 0.05, "log-prob rose by {gain}");
    }
}
