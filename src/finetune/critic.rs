//! Fine-tuning's critics `V(s, STG)` and `V_c(s, STG)`: MLPs in candle's graph, so that the
//! reward and cost critics train as one loss with one optimiser (whose state the checkpoint
//! keeps). MAPPO's critic is the fused network of `mappo::mlp`; these stay in the graph, their
//! step running beside the actor's on each minibatch (`finetune`), in the time the actor's
//! serial parts leave a core idle.

use candle_core::{D, Tensor};
use candle_nn::{Linear, VarBuilder};
use madt_model::linear;
use madt_ppo::Critic;

/// `input -> hidden -> hidden -> 1` with ReLUs, layers `l0`, `l1`, `l2` under its `VarBuilder`.
#[derive(Debug, Clone)]
pub struct ValueMlp {
    layers: Vec<Linear>,
}

/// A value MLP on `input_dim` inputs.
pub fn value_mlp(input_dim: usize, hidden: usize, vb: VarBuilder) -> candle_core::Result<ValueMlp> {
    let dims = [input_dim, hidden, hidden, 1];
    let layers = dims
        .windows(2)
        .enumerate()
        .map(|(i, w)| linear(w[0], w[1], vb.pp(format!("l{i}"))))
        .collect::<candle_core::Result<_>>()?;
    Ok(ValueMlp { layers })
}

/// Seeds every variable of `varmap`'s value MLPs: He initialisation `N(0, 2 / fan_in)` for the
/// hidden layers, `N(0, 1 / fan_in)` for the output layer `l2`, zero biases.
pub fn init_value_mlps(varmap: &candle_nn::VarMap, seed: u64) -> candle_core::Result<()> {
    madt_model::reinitialise_with(varmap, seed, |name, dims| {
        let fan_in = dims.get(1).copied().unwrap_or(1);
        madt_model::kernels::he_std(name.ends_with("l2.weight"), fan_in, 1.0)
    })
    .map_err(|e| candle_core::Error::Msg(e.to_string()))
}

impl Critic for ValueMlp {
    fn values(&self, input: &Tensor) -> madt_ppo::Result<Tensor> {
        let mut h = input.clone();
        for (i, l) in self.layers.iter().enumerate() {
            // One fused op instead of a transpose, a broadcast matmul and a broadcast add.
            h = madt_model::kernels::linear(&h, l.weight(), l.bias().expect("bias"))?;
            if i + 1 < self.layers.len() {
                h = h.relu()?;
            }
        }
        Ok(h.squeeze(D::Minus1)?)
    }
}
