//! A whole MLP, `Linear -> ReLU -> ... -> Linear`, forward and backward on flat buffers:
//! the actor and critic networks of the online learners.
//!
//! The PPO update runs these networks ten times per rollout on a few thousand rows of width
//! 64, where a graph of candle ops spends most of its time allocating gradient buffers and
//! dispatching small ops. Here the parameters live in one buffer, a layer is one GEMM from the
//! bias rows with the ReLU applied while the rows are in cache, and the backward is two GEMMs
//! and a column sum per layer with the ReLU mask taken from the stored activations.
//!
//! Rows are processed in fixed chunks of [`CHUNK_ROWS`], one rayon task each, every GEMM on
//! its task's thread; the chunks' parameter gradients are added in chunk order. The grouping
//! depends on the number of rows only, so the result has the same bits on any number of
//! threads.
//!
//! ```
//! use madt_model::kernels::{MlpTape, fused_mlp};
//! let mut net = fused_mlp(&[3, 8, 2])?;
//! net.init(7, |layer, fan_in| if layer == 1 { 0.01 } else { (2.0 / fan_in as f64).sqrt() });
//! let x = [0.5f32, -1.0, 2.0, 0.0, 1.0, 1.0];
//! let mut tape = MlpTape::default();
//! let mut y = vec![0f32; 4];
//! net.forward(&x, &mut tape, &mut y)?;
//! let mut grads = vec![0f32; net.n_params()];
//! net.backward(&mut tape, &[1.0, 0.0, 0.0, 1.0], &mut grads)?;
//! assert!(grads.iter().any(|g| *g != 0.0));
//! # Ok::<(), madt_model::ModelError>(())
//! ```

use std::ops::Range;

use rayon::prelude::*;

use super::linear::add_rows;
use super::matmul::{View, gemm_strided};
use crate::{ModelError, Result};

/// Rows per task of the forward and backward. Large enough that a chunk's GEMMs run near the
/// core's peak, small enough that a rollout of a few thousand rows gives every core work.
pub const CHUNK_ROWS: usize = 512;

/// An MLP through `dims = [in, hidden..., out]` with its parameters in one buffer: layer `l`'s
/// weight `[dims[l + 1], dims[l]]` (row-major) then its bias `[dims[l + 1]]`.
#[derive(Debug, Clone, PartialEq)]
pub struct FusedMlp {
    dims: Vec<usize>,
    params: Vec<f32>,
}

/// The standard deviation of He initialisation for a ReLU MLP's weights: `sqrt(2 / fan_in)`
/// for a hidden layer, `gain / sqrt(fan_in)` for the output layer (a small gain starts a policy
/// near uniform; 1 for a value function).
pub fn he_std(output_layer: bool, fan_in: usize, gain: f64) -> f64 {
    let f = fan_in.max(1) as f64;
    if output_layer {
        gain / f.sqrt()
    } else {
        (2.0 / f).sqrt()
    }
}

/// An MLP of zeros through `dims` (`[in, hidden..., out]`, every width at least 1, at least
/// one layer); set its parameters with [`FusedMlp::init`] or [`FusedMlp::params_mut`].
pub fn fused_mlp(dims: &[usize]) -> Result<FusedMlp> {
    if dims.len() < 2 || dims.contains(&0) {
        return Err(ModelError::InvalidConfig(format!(
            "an MLP needs at least an input and an output width, none 0: {dims:?}"
        )));
    }
    let n = dims.windows(2).map(|w| w[1] * (w[0] + 1)).sum();
    Ok(FusedMlp {
        dims: dims.to_vec(),
        params: vec![0.0; n],
    })
}

/// What the forward keeps for the backward: the input, and per chunk of rows every hidden
/// layer's output (after the ReLU).
#[derive(Debug, Clone, Default)]
pub struct MlpTape {
    rows: usize,
    dims: Vec<usize>,
    input: Vec<f32>,
    chunks: Vec<Vec<Vec<f32>>>,
    scratch: Vec<Scratch>,
}

/// A backward task: its chunk's index, hidden outputs, buffers and upstream gradient.
type BackwardTask<'a> = (usize, ((&'a Vec<Vec<f32>>, &'a mut Scratch), &'a [f32]));

/// A backward task's buffers, kept between calls: its chunk's parameter gradients and the
/// gradients flowing down through the layers.
#[derive(Debug, Clone, Default)]
struct Scratch {
    grads: Vec<f32>,
    d: Vec<f32>,
    below: Vec<f32>,
}

impl MlpTape {
    /// Rows of the last forward.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// The input buffer, for a caller to build the next input in place and run
    /// [`FusedMlp::forward_tape`] on it without a copy. Writing it invalidates the last
    /// forward: [`FusedMlp::backward`] refuses the tape until the next forward.
    pub fn input_mut(&mut self) -> &mut Vec<f32> {
        self.forget();
        &mut self.input
    }

    /// The input of the last forward (or the one being built in [`input_mut`](Self::input_mut)).
    pub(crate) fn input(&self) -> &[f32] {
        &self.input
    }

    /// Hidden layer `layer`'s outputs (after the ReLU) of the last forward, `[rows, width]`
    /// (empty for a layer the network does not have).
    pub fn hidden(&self, layer: usize) -> Vec<f32> {
        if self.dims.is_empty() {
            return Vec::new();
        }
        self.chunks
            .iter()
            .filter_map(|c| c.get(layer))
            .flatten()
            .copied()
            .collect()
    }

    /// No forward to go back through: [`FusedMlp::backward`] refuses the tape until the next
    /// forward (for a caller whose own step after the forward failed).
    pub fn forget(&mut self) {
        self.rows = 0;
        self.dims.clear();
    }
}

impl FusedMlp {
    /// `[in, hidden..., out]`.
    pub fn dims(&self) -> &[usize] {
        &self.dims
    }

    /// Linear layers.
    pub fn n_layers(&self) -> usize {
        self.dims.len() - 1
    }

    /// Input width.
    pub fn in_dim(&self) -> usize {
        self.dims[0]
    }

    /// Output width.
    pub fn out_dim(&self) -> usize {
        self.dims[self.dims.len() - 1]
    }

    /// Parameters in all.
    pub fn n_params(&self) -> usize {
        self.params.len()
    }

    /// Every parameter, layer by layer (weight, then bias).
    pub fn params(&self) -> &[f32] {
        &self.params
    }

    /// Every parameter, to update in place (an optimiser's step).
    pub fn params_mut(&mut self) -> &mut [f32] {
        &mut self.params
    }

    /// Where layer `l`'s weight and bias lie in [`params`](Self::params).
    ///
    /// # Panics
    /// If `l >= n_layers()`.
    pub fn layer_ranges(&self, l: usize) -> (Range<usize>, Range<usize>) {
        let start: usize = self.dims[..=l].windows(2).map(|w| w[1] * (w[0] + 1)).sum();
        let (fan_in, out) = (self.dims[l], self.dims[l + 1]);
        let w = start..start + out * fan_in;
        (w.clone(), w.end..w.end + out)
    }

    /// Draws every weight from `N(0, std(layer, fan_in)^2)` and zeroes every bias. The draws of
    /// a layer depend on `seed` and on the layer's name `l{layer}.weight` only, the same as
    /// [`reinitialise_with`](crate::reinitialise_with) gives a candle MLP with those names.
    pub fn init(&mut self, seed: u64, std: impl Fn(usize, usize) -> f64) {
        for l in 0..self.n_layers() {
            let (w, b) = self.layer_ranges(l);
            let sd = std(l, self.dims[l]);
            crate::dt::fill_seeded_normal(&format!("l{l}.weight"), seed, sd, &mut self.params[w]);
            self.params[b].fill(0.0);
        }
    }

    fn rows_of(&self, name: &'static str, len: usize, width: usize) -> Result<usize> {
        if !len.is_multiple_of(width) {
            return Err(ModelError::Input {
                name,
                message: format!("{len} values are not rows of {width}"),
            });
        }
        Ok(len / width)
    }

    /// `y = MLP(x)` for every row of `x`, keeping in `tape` what [`backward`](Self::backward)
    /// needs.
    ///
    /// # Shapes
    /// - `x`: `[rows, in]`; `y`: `[rows, out]` (overwritten)
    pub fn forward(&self, x: &[f32], tape: &mut MlpTape, y: &mut [f32]) -> Result<()> {
        let input = tape.input_mut();
        input.clear();
        input.extend_from_slice(x);
        self.forward_tape(tape, y)
    }

    /// [`forward`](Self::forward) on the input already in [`MlpTape::input_mut`].
    pub fn forward_tape(&self, tape: &mut MlpTape, y: &mut [f32]) -> Result<()> {
        // Until this forward has run, the tape holds none to go back through.
        tape.forget();
        let rows = self.rows_of("x", tape.input.len(), self.in_dim())?;
        if y.len() != rows * self.out_dim() {
            return Err(ModelError::Input {
                name: "y",
                message: format!("{} values for {rows} rows of {}", y.len(), self.out_dim()),
            });
        }
        let n_chunks = rows.div_ceil(CHUNK_ROWS);
        tape.chunks.resize_with(n_chunks, Vec::new);
        let (d_in, out) = (self.in_dim(), self.out_dim());
        let x = &tape.input;
        let work = |(c, (acts, y)): (usize, (&mut Vec<Vec<f32>>, &mut [f32]))| {
            let r = y.len() / out;
            self.forward_chunk(&x[c * CHUNK_ROWS * d_in..][..r * d_in], r, acts, y);
        };
        if n_chunks > 1 {
            tape.chunks
                .par_iter_mut()
                .zip(y.par_chunks_mut(CHUNK_ROWS * out))
                .enumerate()
                .for_each(work);
        } else {
            tape.chunks
                .iter_mut()
                .zip(y.chunks_mut(CHUNK_ROWS * out))
                .enumerate()
                .for_each(work);
        }
        tape.rows = rows;
        tape.dims.clone_from(&self.dims);
        Ok(())
    }

    /// One chunk: the hidden layers' outputs into `acts`, the last layer's into `y`.
    fn forward_chunk(&self, x: &[f32], rows: usize, acts: &mut Vec<Vec<f32>>, y: &mut [f32]) {
        let hidden = self.n_layers() - 1;
        acts.resize_with(hidden, Vec::new);
        for (buf, &d) in acts.iter_mut().zip(&self.dims[1..]) {
            buf.resize(rows * d, 0.0);
        }
        for l in 0..self.n_layers() {
            let (wr, br) = self.layer_ranges(l);
            let (fan_in, out) = (self.dims[l], self.dims[l + 1]);
            let (done, rest) = acts.split_at_mut(l);
            let input: &[f32] = if l == 0 { x } else { &done[l - 1] };
            let z: &mut [f32] = if l < hidden { &mut rest[0] } else { &mut *y };
            for row in z.chunks_exact_mut(out) {
                row.copy_from_slice(&self.params[br.clone()]);
            }
            gemm_strided(
                z,
                out,
                View::new(input, rows, fan_in),
                View::new(&self.params[wr], out, fan_in).t(),
                true,
                false,
            );
            if l < hidden {
                relu(z);
            }
        }
    }

    /// `grads = d(sum(dy * y)) / d(params)` for the `y` of the last [`forward`](Self::forward)
    /// into `tape`.
    ///
    /// # Shapes
    /// - `dy`: `[rows, out]`; `grads`: `[n_params]` (overwritten)
    pub fn backward(&self, tape: &mut MlpTape, dy: &[f32], grads: &mut [f32]) -> Result<()> {
        self.backward_impl(tape, dy, grads, None)
    }

    /// [`backward`](Self::backward), and the gradient with respect to the input into `dx`
    /// (for a layer below the MLP, such as a recurrent cell).
    ///
    /// # Shapes
    /// - `dy`: `[rows, out]`; `grads`: `[n_params]`; `dx`: `[rows, in]` (both overwritten)
    pub fn backward_input(
        &self,
        tape: &mut MlpTape,
        dy: &[f32],
        grads: &mut [f32],
        dx: &mut [f32],
    ) -> Result<()> {
        if dx.len() != tape.rows * self.in_dim() {
            return Err(ModelError::Input {
                name: "dx",
                message: format!(
                    "{} values for the {} input rows of {} of the last forward",
                    dx.len(),
                    tape.rows,
                    self.in_dim()
                ),
            });
        }
        self.backward_impl(tape, dy, grads, Some(dx))
    }

    fn backward_impl(
        &self,
        tape: &mut MlpTape,
        dy: &[f32],
        grads: &mut [f32],
        dx: Option<&mut [f32]>,
    ) -> Result<()> {
        if tape.dims != self.dims || tape.input.len() != tape.rows * self.in_dim() {
            return Err(ModelError::Input {
                name: "tape",
                message: format!(
                    "not a forward of this MLP (dims {:?}): recorded by dims {:?}, or its input \
                     was rewritten, or its forward failed",
                    self.dims, tape.dims
                ),
            });
        }
        let rows = self.rows_of("dy", dy.len(), self.out_dim())?;
        if rows != tape.rows || grads.len() != self.n_params() {
            return Err(ModelError::Input {
                name: "dy",
                message: format!(
                    "{rows} rows and {} gradients, the forward had {} rows and the MLP {} \
                     parameters",
                    grads.len(),
                    tape.rows,
                    self.n_params()
                ),
            });
        }
        let (d_in, out) = (self.in_dim(), self.out_dim());
        let n = self.n_params();
        let x = &tape.input;
        tape.scratch
            .resize_with(tape.chunks.len(), Scratch::default);
        let work = |(c, ((acts, scratch), dy)): BackwardTask<'_>, dx: Option<&mut [f32]>| {
            let r = dy.len() / out;
            scratch.grads.resize(n, 0.0);
            let x = &x[c * CHUNK_ROWS * d_in..][..r * d_in];
            self.backward_chunk(x, acts, dy, scratch, dx);
        };
        let tasks = tape.chunks.len();
        match dx {
            Some(dx) if tasks > 1 => tape
                .chunks
                .par_iter()
                .zip(tape.scratch.par_iter_mut())
                .zip(dy.par_chunks(CHUNK_ROWS * out))
                .enumerate()
                .zip(dx.par_chunks_mut(CHUNK_ROWS * d_in))
                .for_each(|(task, dx)| work(task, Some(dx))),
            Some(dx) => tape
                .chunks
                .iter()
                .zip(tape.scratch.iter_mut())
                .zip(dy.chunks(CHUNK_ROWS * out))
                .enumerate()
                .zip(dx.chunks_mut(CHUNK_ROWS * d_in))
                .for_each(|(task, dx)| work(task, Some(dx))),
            None if tasks > 1 => tape
                .chunks
                .par_iter()
                .zip(tape.scratch.par_iter_mut())
                .zip(dy.par_chunks(CHUNK_ROWS * out))
                .enumerate()
                .for_each(|task| work(task, None)),
            None => tape
                .chunks
                .iter()
                .zip(tape.scratch.iter_mut())
                .zip(dy.chunks(CHUNK_ROWS * out))
                .enumerate()
                .for_each(|task| work(task, None)),
        }
        // Added in chunk order: the same bits on any number of threads.
        grads.fill(0.0);
        for s in &tape.scratch[..tape.chunks.len()] {
            add_rows(&s.grads, grads);
        }
        Ok(())
    }

    fn backward_chunk(
        &self,
        x: &[f32],
        acts: &[Vec<f32>],
        dy: &[f32],
        scratch: &mut Scratch,
        dx: Option<&mut [f32]>,
    ) {
        let rows = dy.len() / self.out_dim();
        let Scratch { grads, d, below } = scratch;
        d.clear();
        d.extend_from_slice(dy);
        for l in (0..self.n_layers()).rev() {
            let (wr, br) = self.layer_ranges(l);
            let (fan_in, out) = (self.dims[l], self.dims[l + 1]);
            let input: &[f32] = if l == 0 { x } else { &acts[l - 1] };
            gemm_strided(
                &mut grads[wr.clone()],
                fan_in,
                View::new(d, rows, out).t(),
                View::new(input, rows, fan_in),
                false,
                false,
            );
            grads[br.clone()].fill(0.0);
            add_rows(d, &mut grads[br]);
            if l > 0 {
                below.resize(rows * fan_in, 0.0);
                gemm_strided(
                    below,
                    fan_in,
                    View::new(d, rows, out),
                    View::new(&self.params[wr], out, fan_in),
                    false,
                    false,
                );
                // The ReLU's mask from its output: positive exactly where its input was.
                relu_mask(below, input);
                std::mem::swap(d, below);
            }
        }
        if let Some(dx) = dx {
            let (wr, _) = self.layer_ranges(0);
            gemm_strided(
                dx,
                self.in_dim(),
                View::new(d, rows, self.dims[1]),
                View::new(&self.params[wr], self.dims[1], self.in_dim()),
                false,
                false,
            );
        }
    }
}

/// `max(0, y)` that keeps a NaN (`f32::max` would turn it into 0 and hide a diverged layer).
pub(crate) fn relu(y: &mut [f32]) {
    for v in y {
        *v = if *v < 0.0 { 0.0 } else { *v };
    }
}

/// Zeroes `g` where the ReLU's output `a` is not positive (exactly where its input was not),
/// branch-free so that it vectorises.
pub(crate) fn relu_mask(g: &mut [f32], a: &[f32]) {
    for (g, a) in g.iter_mut().zip(a) {
        *g = if *a > 0.0 { *g } else { 0.0 };
    }
}
