//! MAPPO's centralised critic: a [`Trunk`] from the global state to one value.

use std::path::Path;

use candle_core::Tensor;
use madt_ppo::Critic;

use super::trunk::{Sequences, Trunk, TrunkTape};

/// A centralised critic on the global state.
#[derive(Debug, Clone)]
pub struct StateCritic {
    net: Trunk,
}

/// A critic on `input_dim` inputs through a trunk `hidden` wide (recurrent or not), its
/// weights drawn from `seed`.
pub fn state_critic(
    input_dim: usize,
    hidden: usize,
    recurrent: bool,
    seed: u64,
) -> anyhow::Result<StateCritic> {
    Ok(StateCritic {
        net: Trunk::new(input_dim, hidden, 1, recurrent, seed, 1.0)?,
    })
}

impl StateCritic {
    /// The network.
    pub fn net(&self) -> &Trunk {
        &self.net
    }

    /// The network, for the optimiser.
    pub fn net_mut(&mut self) -> &mut Trunk {
        &mut self.net
    }

    /// `[B]` values of `[B, input_dim]` inputs into `values`, keeping `tape` for the backward
    /// (a recurrent trunk reads the rows as `[steps, sequences]` of `seq`).
    pub fn forward(
        &self,
        input: &[f32],
        seq: Option<Sequences<'_>>,
        tape: &mut TrunkTape,
        values: &mut Vec<f32>,
    ) -> anyhow::Result<()> {
        values.resize(input.len() / self.net.in_dim(), 0.0);
        Ok(self.net.forward(input, tape, seq, values)?)
    }

    /// Writes the weights.
    pub fn save(&self, path: &Path) -> anyhow::Result<()> {
        self.net.save(&[], path)
    }

    /// Reads weights [`save`](Self::save) wrote.
    pub fn load(&mut self, path: &Path) -> anyhow::Result<()> {
        self.net.load(&mut [], path)
    }
}

/// Stateless, like [`CategoricalActor`](super::CategoricalActor)'s [`madt_ppo::Actor`]: a
/// recurrent trunk refuses it.
impl Critic for StateCritic {
    fn values(&self, input: &Tensor) -> madt_ppo::Result<Tensor> {
        let (b, _) = input.dims2()?;
        let x = input.flatten_all()?.to_vec1::<f32>()?;
        let mut values = vec![0f32; b];
        self.net
            .forward(&x, &mut TrunkTape::default(), None, &mut values)?;
        Ok(Tensor::from_vec(values, b, input.device())?)
    }
}
