//! A recurrent network on the fused kernels: `input -> Dense -> ReLU -> GRU -> Dense -> ReLU
//! -> Dense -> output`, the actor and critic of rMAPPO (MAPPO's SMAC default) and of
//! JaxMARL's MAPPO, forward and backward through time over whole sequences.
//!
//! The encoder and the head are [`FusedMlp`]s over all `steps x rows` at once, the cell a
//! [`FusedGru`] over the rows' sequences, so the arithmetic (and its bits on any number of
//! threads) is theirs.
//!
//! ```
//! use madt_model::kernels::{GruNetTape, fused_gru_net};
//! let mut net = fused_gru_net(3, 8, 2)?;
//! net.init(7, 1.0);
//! let (steps, rows) = (2, 1);
//! let x = [0.5f32, -1.0, 2.0, 0.0, 1.0, 1.0]; // [steps, rows, in]
//! let starts = [true, false]; // the sequence's episode starts at step 0
//! let mut tape = GruNetTape::default();
//! let mut y = vec![0f32; steps * rows * 2];
//! net.forward(&x, &[0.0; 8], &starts, &mut tape, &mut y)?;
//! assert_eq!(tape.last_state().len(), 8); // the state to carry into the next call
//! let mut grads = vec![0f32; net.n_params()];
//! net.backward(&mut tape, &[1.0; 4], &mut grads)?;
//! assert!(grads.iter().any(|g| *g != 0.0));
//! # Ok::<(), madt_model::ModelError>(())
//! ```

use super::gru::{FusedGru, GruTape, fused_gru};
use super::mlp::{FusedMlp, MlpTape, fused_mlp, he_std, relu, relu_mask};
use crate::{ModelError, Result};

/// The recurrent network: an encoder `[in, H]`, a GRU `H -> H` and a head `[H, H, out]`.
#[derive(Debug, Clone, PartialEq)]
pub struct GruNet {
    encoder: FusedMlp,
    gru: FusedGru,
    head: FusedMlp,
}

/// A network of zeros from `in_dim` inputs through `hidden` units to `out_dim` outputs (every
/// width at least 1); set its parameters with [`GruNet::init`] or [`GruNet::parts_mut`].
pub fn fused_gru_net(in_dim: usize, hidden: usize, out_dim: usize) -> Result<GruNet> {
    Ok(GruNet {
        encoder: fused_mlp(&[in_dim, hidden])?,
        gru: fused_gru(hidden, hidden)?,
        head: fused_mlp(&[hidden, hidden, out_dim])?,
    })
}

/// What the forward keeps for the backward, and the backward's buffers.
#[derive(Debug, Clone, Default)]
pub struct GruNetTape {
    encoder: MlpTape,
    /// The encoder's output after the ReLU, `[steps, rows, H]`: the GRU's input.
    encoded: Vec<f32>,
    gru: GruTape,
    /// The GRU's states, `[steps, rows, H]`: the head's input.
    states: Vec<f32>,
    head: MlpTape,
    d_states: Vec<f32>,
    d_encoded: Vec<f32>,
    d_h0: Vec<f32>,
    rows: usize,
}

impl GruNetTape {
    /// The input buffer `[steps, rows, in]`, for a caller to build the next input in place and
    /// run [`GruNet::forward_tape`] on it without a copy (writing it invalidates the last
    /// forward).
    pub fn input_mut(&mut self) -> &mut Vec<f32> {
        self.forget();
        self.encoder.input_mut()
    }

    /// No forward to go back through: [`GruNet::backward`] refuses the tape until the next
    /// forward (for a caller whose own step after the forward failed).
    pub fn forget(&mut self) {
        self.rows = 0;
        self.encoder.forget();
    }

    /// Every row's state after the last forward's last step, `[rows, H]` (what the next
    /// call's `h0` is when the sequences go on).
    pub fn last_state(&self) -> &[f32] {
        let (steps, rows) = self.gru.shape();
        if self.rows == 0 || steps == 0 {
            return &[];
        }
        let h = self.states.len() / (steps * rows);
        &self.states[(steps - 1) * rows * h..]
    }
}

impl GruNet {
    /// Input width.
    pub fn in_dim(&self) -> usize {
        self.encoder.in_dim()
    }

    /// State (and hidden) width.
    pub fn hidden(&self) -> usize {
        self.gru.hidden()
    }

    /// Output width.
    pub fn out_dim(&self) -> usize {
        self.head.out_dim()
    }

    /// Parameters in all.
    pub fn n_params(&self) -> usize {
        self.encoder.n_params() + self.gru.n_params() + self.head.n_params()
    }

    /// The encoder, the cell and the head.
    pub fn parts(&self) -> (&FusedMlp, &FusedGru, &FusedMlp) {
        (&self.encoder, &self.gru, &self.head)
    }

    /// The three parts' parameters (encoder, cell, head), for an optimiser or a checkpoint.
    pub fn parts_mut(&mut self) -> [&mut [f32]; 3] {
        [
            self.encoder.params_mut(),
            self.gru.params_mut(),
            self.head.params_mut(),
        ]
    }

    /// `grads` (laid out as [`backward`](Self::backward) writes them) split the way
    /// [`parts_mut`](Self::parts_mut) splits the parameters.
    pub fn split_grads<'a>(&self, grads: &'a [f32]) -> [&'a [f32]; 3] {
        let (e, rest) = grads.split_at(self.encoder.n_params());
        let (g, h) = rest.split_at(self.gru.n_params());
        [e, g, h]
    }

    /// He initialisation for the encoder and the head's hidden layer, `gain / sqrt(fan_in)`
    /// for the head's output layer (a small gain starts a policy near uniform), the GRU's own
    /// ([`FusedGru::init`]); zero biases. Every matrix's draws depend on `seed` and its place.
    pub fn init(&mut self, seed: u64, gain: f64) {
        self.encoder
            .init(seed, |_, fan_in| he_std(false, fan_in, 1.0));
        self.gru.init(seed);
        // Another stream than the encoder's: their layers have the same names.
        let head_seed = seed ^ 0x6865_6164_0000_0001;
        let last = self.head.n_layers() - 1;
        self.head
            .init(head_seed, |l, fan_in| he_std(l == last, fan_in, gain));
    }

    /// Runs `steps` steps of `rows` sequences: `y [steps, rows, out]` from `x [steps, rows,
    /// in]`, the initial states `h0 [rows, H]` and `starts [steps, rows]` (the state is zeroed
    /// before a step flagged true). Keeps `tape` for the backward.
    pub fn forward(
        &self,
        x: &[f32],
        h0: &[f32],
        starts: &[bool],
        tape: &mut GruNetTape,
        y: &mut [f32],
    ) -> Result<()> {
        let input = tape.input_mut();
        input.clear();
        input.extend_from_slice(x);
        self.forward_tape(h0, starts, tape, y)
    }

    /// [`forward`](Self::forward) on the input already in [`GruNetTape::input_mut`].
    pub fn forward_tape(
        &self,
        h0: &[f32],
        starts: &[bool],
        tape: &mut GruNetTape,
        y: &mut [f32],
    ) -> Result<()> {
        tape.rows = 0;
        let hd = self.hidden();
        let rows = h0.len() / hd;
        let cells = starts.len();
        if h0.len() != rows * hd || rows == 0 || !cells.is_multiple_of(rows) {
            return Err(ModelError::Input {
                name: "h0",
                message: format!(
                    "{} initial-state values and {cells} start flags are not rows of {hd}",
                    h0.len()
                ),
            });
        }
        if tape.encoder.input().len() != cells * self.in_dim() || y.len() != cells * self.out_dim()
        {
            return Err(ModelError::Input {
                name: "x",
                message: format!(
                    "{} inputs and {} outputs for {cells} steps x rows of {} -> {}",
                    tape.encoder.input().len(),
                    y.len(),
                    self.in_dim(),
                    self.out_dim()
                ),
            });
        }
        tape.encoded.resize(cells * hd, 0.0);
        self.encoder
            .forward_tape(&mut tape.encoder, &mut tape.encoded)?;
        relu(&mut tape.encoded);
        tape.states.resize(cells * hd, 0.0);
        self.gru
            .forward(&tape.encoded, h0, starts, &mut tape.gru, &mut tape.states)?;
        self.head.forward(&tape.states, &mut tape.head, y)?;
        tape.rows = rows;
        Ok(())
    }

    /// The backward through time of the last forward: from `dy [steps, rows, out]`, the
    /// parameters' gradient into `grads [n_params]` (overwritten; encoder, cell, head, as
    /// [`split_grads`](Self::split_grads) reads them). The initial states get none: they are
    /// the rollout's, not parameters.
    pub fn backward(&self, tape: &mut GruNetTape, dy: &[f32], grads: &mut [f32]) -> Result<()> {
        if tape.rows == 0 || grads.len() != self.n_params() {
            return Err(ModelError::Input {
                name: "tape",
                message: format!(
                    "{} gradients for {} parameters, and a forward to go back through: {}",
                    grads.len(),
                    self.n_params(),
                    tape.rows > 0
                ),
            });
        }
        let (e, rest) = grads.split_at_mut(self.encoder.n_params());
        let (g, h) = rest.split_at_mut(self.gru.n_params());
        tape.d_states.resize(tape.states.len(), 0.0);
        self.head
            .backward_input(&mut tape.head, dy, h, &mut tape.d_states)?;
        tape.d_encoded.resize(tape.encoded.len(), 0.0);
        tape.d_h0.resize(tape.rows * self.hidden(), 0.0);
        self.gru.backward(
            &tape.gru,
            &tape.d_states,
            g,
            &mut tape.d_encoded,
            &mut tape.d_h0,
        )?;
        relu_mask(&mut tape.d_encoded, &tape.encoded);
        self.encoder.backward(&mut tape.encoder, &tape.d_encoded, e)
    }
}
