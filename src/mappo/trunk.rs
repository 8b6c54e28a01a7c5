//! The network under MAPPO's actors and critics: a fused MLP `in -> hidden -> hidden -> out`
//! (MAPPO's MLP policy) or the recurrent [`GruNet`] `in -> Dense -> ReLU -> GRU -> Dense ->
//! ReLU -> out` (rMAPPO, MAPPO's own SMAC default, and JaxMARL's network), with the
//! safetensors layout of each.
//!
//! A recurrent trunk reads its rows as `[steps, sequences]` and needs each sequence's initial
//! state and episode starts ([`Sequences`]); an MLP reads the same rows one by one.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor};
use madt_model::kernels::{
    FusedMlp, GruNet, GruNetTape, MlpTape, fused_gru_net, fused_mlp, he_std,
};
use madt_ppo::PpoError;

/// The recurrent rows' context: the initial state of each sequence and where episodes start.
///
/// # Shapes
/// - `h0`: `[sequences, hidden]`; `starts`: `[steps, sequences]`
#[derive(Debug, Clone, Copy)]
pub struct Sequences<'a> {
    /// Each sequence's state before its first step.
    pub h0: &'a [f32],
    /// `[steps, sequences]`: the state is zeroed before a flagged step.
    pub starts: &'a [bool],
}

/// An actor's or critic's network.
#[derive(Debug, Clone, PartialEq)]
pub enum Trunk {
    /// `in -> hidden -> hidden -> out`, ReLU between.
    Mlp(FusedMlp),
    /// `in -> Dense -> ReLU -> GRU -> Dense -> ReLU -> out`.
    Gru(GruNet),
}

/// What a trunk's forward keeps for its backward.
#[derive(Debug, Clone, Default)]
pub struct TrunkTape {
    mlp: MlpTape,
    gru: GruNetTape,
}

impl TrunkTape {
    /// No forward to go back through (for a caller whose own step after the forward failed).
    pub fn forget(&mut self) {
        self.mlp.forget();
        self.gru.forget();
    }

    /// Every sequence's state after the last forward's last step (empty for an MLP).
    pub fn last_state(&self) -> &[f32] {
        self.gru.last_state()
    }
}

pub(super) fn model_error(e: madt_model::ModelError) -> PpoError {
    PpoError::Input {
        name: "network",
        message: e.to_string(),
    }
}

impl Trunk {
    /// A trunk `in_dim -> hidden -> out_dim`, recurrent or not, with He initialisation from
    /// `seed` and the output layer's `gain` (0.01 starts a policy near uniform; 1 for a critic).
    pub fn new(
        in_dim: usize,
        hidden: usize,
        out_dim: usize,
        recurrent: bool,
        seed: u64,
        gain: f64,
    ) -> madt_model::Result<Self> {
        if recurrent {
            let mut net = fused_gru_net(in_dim, hidden, out_dim)?;
            net.init(seed, gain);
            return Ok(Trunk::Gru(net));
        }
        let mut net = fused_mlp(&[in_dim, hidden, hidden, out_dim])?;
        let last = net.n_layers() - 1;
        net.init(seed, |l, fan_in| he_std(l == last, fan_in, gain));
        Ok(Trunk::Mlp(net))
    }

    /// Whether it carries a state from step to step.
    pub fn is_recurrent(&self) -> bool {
        matches!(self, Trunk::Gru(_))
    }

    /// Its state width (0 for an MLP).
    pub fn state_dim(&self) -> usize {
        match self {
            Trunk::Mlp(_) => 0,
            Trunk::Gru(n) => n.hidden(),
        }
    }

    /// Input width.
    pub fn in_dim(&self) -> usize {
        match self {
            Trunk::Mlp(n) => n.in_dim(),
            Trunk::Gru(n) => n.in_dim(),
        }
    }

    /// Output width.
    pub fn out_dim(&self) -> usize {
        match self {
            Trunk::Mlp(n) => n.out_dim(),
            Trunk::Gru(n) => n.out_dim(),
        }
    }

    /// Parameters in all.
    pub fn n_params(&self) -> usize {
        match self {
            Trunk::Mlp(n) => n.n_params(),
            Trunk::Gru(n) => n.n_params(),
        }
    }

    /// The parameters in the parts an optimiser steps (one for an MLP, three for the
    /// recurrent network).
    pub fn params_mut(&mut self) -> Vec<&mut [f32]> {
        match self {
            Trunk::Mlp(n) => vec![n.params_mut()],
            Trunk::Gru(n) => n.parts_mut().into(),
        }
    }

    /// The parameters in the parts [`params_mut`](Self::params_mut) gives.
    pub fn params(&self) -> Vec<&[f32]> {
        match self {
            Trunk::Mlp(n) => vec![n.params()],
            Trunk::Gru(n) => {
                let (encoder, gru, head) = n.parts();
                vec![encoder.params(), gru.params(), head.params()]
            }
        }
    }

    /// `grads` split as [`params_mut`](Self::params_mut) splits the parameters.
    pub fn grad_parts<'a>(&self, grads: &'a [f32]) -> Vec<&'a [f32]> {
        match self {
            Trunk::Mlp(_) => vec![grads],
            Trunk::Gru(n) => n.split_grads(grads).into(),
        }
    }

    /// The input buffer of the next [`forward_tape`](Self::forward_tape).
    pub fn input_mut<'a>(&self, tape: &'a mut TrunkTape) -> &'a mut Vec<f32> {
        match self {
            Trunk::Mlp(_) => tape.mlp.input_mut(),
            Trunk::Gru(_) => tape.gru.input_mut(),
        }
    }

    /// `y [rows, out]` from the rows in [`input_mut`](Self::input_mut); a recurrent trunk
    /// reads them as `[steps, sequences]` of `seq` (which an MLP ignores).
    pub fn forward_tape(
        &self,
        tape: &mut TrunkTape,
        seq: Option<Sequences<'_>>,
        y: &mut [f32],
    ) -> madt_ppo::Result<()> {
        match (self, seq) {
            (Trunk::Mlp(n), _) => n.forward_tape(&mut tape.mlp, y).map_err(model_error),
            (Trunk::Gru(n), Some(s)) => n
                .forward_tape(s.h0, s.starts, &mut tape.gru, y)
                .map_err(model_error),
            (Trunk::Gru(_), None) => Err(PpoError::Input {
                name: "sequences",
                message: "a recurrent network needs its sequences' initial states and starts"
                    .into(),
            }),
        }
    }

    /// [`forward_tape`](Self::forward_tape) on `x`.
    pub fn forward(
        &self,
        x: &[f32],
        tape: &mut TrunkTape,
        seq: Option<Sequences<'_>>,
        y: &mut [f32],
    ) -> madt_ppo::Result<()> {
        let input = self.input_mut(tape);
        input.clear();
        input.extend_from_slice(x);
        self.forward_tape(tape, seq, y)
    }

    /// The parameters' gradient of `sum(dy * y)` through the last forward (overwritten).
    pub fn backward(
        &self,
        tape: &mut TrunkTape,
        dy: &[f32],
        grads: &mut [f32],
    ) -> madt_ppo::Result<()> {
        match self {
            Trunk::Mlp(n) => n.backward(&mut tape.mlp, dy, grads),
            Trunk::Gru(n) => n.backward(&mut tape.gru, dy, grads),
        }
        .map_err(model_error)
    }

    /// [`backward`](Self::backward), and the gradient with respect to the input into `dx`
    /// `[rows, in]` (an MLP's: what a critic's action inputs pass on to the actors).
    pub fn backward_input(
        &self,
        tape: &mut TrunkTape,
        dy: &[f32],
        grads: &mut [f32],
        dx: &mut [f32],
    ) -> madt_ppo::Result<()> {
        match self {
            Trunk::Mlp(n) => n
                .backward_input(&mut tape.mlp, dy, grads, dx)
                .map_err(model_error),
            Trunk::Gru(_) => Err(PpoError::Input {
                name: "network",
                message: "the input gradient is an MLP's (the recurrent network's is not kept)"
                    .into(),
            }),
        }
    }

    /// The weights as named tensors: an MLP's `l{i}.weight` `[out, in]` and `l{i}.bias`; the
    /// recurrent network's `encoder.l0.*`, `gru.{weight_ih, bias_ih, weight_hh, bias_hh}`
    /// (PyTorch's names and shapes, gates r, z, n) and `head.l{i}.*`.
    fn tensors(&self) -> Vec<NamedTensor<'_>> {
        let mut out = Vec::new();
        match self {
            Trunk::Mlp(net) => mlp_tensors("", net, &mut out),
            Trunk::Gru(net) => {
                let (encoder, gru, head) = net.parts();
                mlp_tensors("encoder.", encoder, &mut out);
                let (g, i, h) = (3 * gru.hidden(), gru.in_dim(), gru.hidden());
                let p = gru.params();
                let (w_i, rest) = p.split_at(g * i);
                let (b_i, rest) = rest.split_at(g);
                let (w_h, b_h) = rest.split_at(g * h);
                out.push(("gru.weight_ih".into(), vec![g, i], w_i));
                out.push(("gru.bias_ih".into(), vec![g], b_i));
                out.push(("gru.weight_hh".into(), vec![g, h], w_h));
                out.push(("gru.bias_hh".into(), vec![g], b_h));
                mlp_tensors("head.", head, &mut out);
            }
        }
        out
    }

    /// Writes the weights ([`Trunk::tensors`]'s names) and each of `extras` (a named vector)
    /// beside them.
    pub fn save(&self, extras: &[(&str, &[f32])], path: &Path) -> anyhow::Result<()> {
        save_tensors(self.tensors(), extras, path)
    }

    /// Reads what [`save`](Self::save) wrote into the trunk and `extras` (each sized as it
    /// must be), refusing a missing, extra or mis-shaped tensor.
    pub fn load(&mut self, extras: &mut [(&str, &mut [f32])], path: &Path) -> anyhow::Result<()> {
        let layout = layout_of(&self.tensors());
        load_tensors(&layout, self.params_mut(), extras, path)
    }
}

/// A tensor of a network's weights: its safetensors name, shape and values.
pub(crate) type NamedTensor<'a> = (String, Vec<usize>, &'a [f32]);

/// An MLP's layers as `{prefix}l{i}.weight` `[out, in]` and `{prefix}l{i}.bias`, in the order
/// of its parameters.
pub(crate) fn mlp_tensors<'a>(prefix: &str, net: &'a FusedMlp, out: &mut Vec<NamedTensor<'a>>) {
    let p = net.params();
    for l in 0..net.n_layers() {
        let (w, b) = net.layer_ranges(l);
        let (fan_in, width) = (net.dims()[l], net.dims()[l + 1]);
        out.push((format!("{prefix}l{l}.weight"), vec![width, fan_in], &p[w]));
        out.push((format!("{prefix}l{l}.bias"), vec![width], &p[b]));
    }
}

/// The names, shapes and sizes of `tensors`, for [`load_tensors`].
pub(crate) fn layout_of(tensors: &[NamedTensor<'_>]) -> Vec<(String, Vec<usize>, usize)> {
    tensors
        .iter()
        .map(|(name, shape, values)| (name.clone(), shape.clone(), values.len()))
        .collect()
}

/// Writes `tensors` and each of `extras` (a named vector) to the safetensors file `path`.
pub(crate) fn save_tensors(
    tensors: Vec<NamedTensor<'_>>,
    extras: &[(&str, &[f32])],
    path: &Path,
) -> anyhow::Result<()> {
    let mut named = HashMap::new();
    for (name, values) in extras {
        named.insert(
            (*name).to_owned(),
            Tensor::from_slice(values, values.len(), &Device::Cpu)?,
        );
    }
    for (name, shape, values) in tensors {
        named.insert(name, Tensor::from_slice(values, shape, &Device::Cpu)?);
    }
    candle_core::safetensors::save(&named, path)?;
    Ok(())
}

/// Reads what [`save_tensors`] wrote into `parts` (the parameters of the network whose
/// tensors `layout` lists, in its order) and `extras` (each sized as it must be), refusing a
/// missing, extra or mis-shaped tensor.
pub(crate) fn load_tensors(
    layout: &[(String, Vec<usize>, usize)],
    parts: Vec<&mut [f32]>,
    extras: &mut [(&str, &mut [f32])],
    path: &Path,
) -> anyhow::Result<()> {
    let tensors = candle_core::safetensors::load(path, &Device::Cpu)
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    anyhow::ensure!(
        tensors.len() == layout.len() + extras.len(),
        "{}: {} tensors, the network has {}",
        path.display(),
        tensors.len(),
        layout.len() + extras.len()
    );
    let read = |name: &str, shape: &[usize]| -> anyhow::Result<Vec<f32>> {
        let t = tensors
            .get(name)
            .ok_or_else(|| anyhow::anyhow!("{}: no tensor `{name}`", path.display()))?;
        anyhow::ensure!(
            t.dims() == shape,
            "{}: `{name}` is {:?}, the network needs {shape:?}",
            path.display(),
            t.dims()
        );
        Ok(t.to_dtype(candle_core::DType::F32)?
            .flatten_all()?
            .to_vec1::<f32>()?)
    };
    for (name, slot) in extras.iter_mut() {
        slot.copy_from_slice(&read(name, &[slot.len()])?);
    }
    // The tensors in the order of the parameters, part after part.
    let mut flat = Vec::with_capacity(layout.iter().map(|l| l.2).sum());
    for (name, shape, _) in layout {
        flat.extend(read(name, shape)?);
    }
    anyhow::ensure!(
        flat.len() == parts.iter().map(|p| p.len()).sum::<usize>(),
        "{}: {} values for parameters of {} in all",
        path.display(),
        flat.len(),
        parts.iter().map(|p| p.len()).sum::<usize>()
    );
    let mut rest = flat.as_slice();
    for part in parts {
        let (head, tail) = rest.split_at(part.len());
        part.copy_from_slice(head);
        rest = tail;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recurrent_weights_round_trip_under_their_names_and_a_wrong_network_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("actor.safetensors");
        let net = Trunk::new(5, 8, 3, true, 1, 0.01).unwrap();
        net.save(&[("log_std", &[0.5, -0.5])], &path).unwrap();
        let names: Vec<String> = candle_core::safetensors::load(&path, &Device::Cpu)
            .unwrap()
            .into_keys()
            .collect();
        for name in [
            "encoder.l0.weight",
            "gru.weight_hh",
            "head.l1.bias",
            "log_std",
        ] {
            assert!(names.iter().any(|n| n == name), "{name} not in {names:?}");
        }
        let mut other = Trunk::new(5, 8, 3, true, 2, 0.01).unwrap();
        assert_ne!(other, net);
        let mut log_std = [0f32; 2];
        other.load(&mut [("log_std", &mut log_std)], &path).unwrap();
        assert_eq!(other, net);
        assert_eq!(log_std, [0.5, -0.5]);
        // A feed-forward trunk, or a recurrent one of another width, is not this file's.
        for mut wrong in [
            Trunk::new(5, 8, 3, false, 2, 0.01).unwrap(),
            Trunk::new(5, 16, 3, true, 2, 0.01).unwrap(),
        ] {
            assert!(wrong.load(&mut [("log_std", &mut log_std)], &path).is_err());
        }
    }
}
