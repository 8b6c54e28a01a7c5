//! A GRU layer over whole sequences, forward and backward through time on flat buffers: the
//! recurrent cell of rMAPPO's actor and critic (and QMIX's agents).
//!
//! The gates follow PyTorch's `GRUCell` (and MAPPO's `nn.GRU`):
//! `r = s(W_ir x + b_ir + W_hr h + b_hr)`, `z = s(W_iz x + b_iz + W_hz h + b_hz)`,
//! `n = tanh(W_in x + b_in + r (W_hn h + b_hn))`, `h' = (1 - z) n + z h`, with `s` the
//! logistic function. A sequence's state is zeroed before every step flagged as an episode
//! start, so one call runs a rollout's steps across episode boundaries and the backward
//! stops there.
//!
//! Sequences (rows) are independent: they run in fixed chunks of [`GRU_CHUNK_ROWS`], one
//! rayon task each, every chunk's input projection one GEMM over all its steps and each step
//! one GEMM `[rows, H] x [H, 3H]`. The chunks' parameter gradients are added in chunk order, so
//! the result has the same bits on any number of threads.
//!
//! ```
//! use madt_model::kernels::{GruTape, fused_gru};
//! let mut gru = fused_gru(3, 4)?;
//! gru.init(7);
//! let (steps, rows) = (2, 1);
//! let x = [0.5f32, -1.0, 2.0, 0.0, 1.0, 1.0]; // [steps, rows, in]
//! let h0 = [0f32; 4];
//! let starts = [true, false]; // the episode starts at step 0
//! let mut tape = GruTape::default();
//! let mut h = vec![0f32; steps * rows * 4];
//! gru.forward(&x, &h0, &starts, &mut tape, &mut h)?;
//! let mut grads = vec![0f32; gru.n_params()];
//! let (mut dx, mut dh0) = (vec![0f32; x.len()], vec![0f32; 4]);
//! gru.backward(&tape, &vec![1.0; h.len()], &mut grads, &mut dx, &mut dh0)?;
//! assert!(grads.iter().any(|g| *g != 0.0));
//! assert_eq!(dh0, [0.0; 4]); // the state was reset at step 0
//! # Ok::<(), madt_model::ModelError>(())
//! ```

use rayon::prelude::*;

use super::linear::add_rows;
use super::matmul::{View, gemm_strided};
use super::simd::{multiversion, sigmoid, tanh};
use crate::{ModelError, Result};

/// Sequences per task: enough rows that each step's GEMM is not all overhead (packing `W_h`
/// costs about a sixteenth of a 16-row step), few enough that the tens of sequences of a
/// backprop-through-the-whole-rollout minibatch (8 envs x 5 agents) give every core work.
pub const GRU_CHUNK_ROWS: usize = 16;

/// A GRU from `in_dim` inputs to a state of `hidden`, its parameters in one buffer:
/// `W_i [3H, in]`, `b_i [3H]`, `W_h [3H, H]`, `b_h [3H]` (gate rows in the order r, z, n).
#[derive(Debug, Clone, PartialEq)]
pub struct FusedGru {
    in_dim: usize,
    hidden: usize,
    params: Vec<f32>,
}

/// A GRU of zeros (both sizes at least 1); set its parameters with [`FusedGru::init`] or
/// [`FusedGru::params_mut`].
pub fn fused_gru(in_dim: usize, hidden: usize) -> Result<FusedGru> {
    if in_dim == 0 || hidden == 0 {
        return Err(ModelError::InvalidConfig(format!(
            "a GRU needs inputs and a state: in {in_dim}, hidden {hidden}"
        )));
    }
    Ok(FusedGru {
        in_dim,
        hidden,
        params: vec![0.0; 3 * hidden * (in_dim + hidden + 2)],
    })
}

/// One chunk's forward: its rows' inputs and what the backward needs, time-major
/// (`[steps, rows, width]`).
#[derive(Debug, Clone, Default)]
struct Chunk {
    rows: usize,
    x: Vec<f32>,
    /// The state each step starts from (zero after a reset).
    h_prev: Vec<f32>,
    /// `r`, `z`, `n` per step, `[steps, rows, 3H]`.
    gates: Vec<f32>,
    /// `W_hn h + b_hn`, `[steps, rows, H]`.
    hn: Vec<f32>,
    /// `[steps, rows]`: the state is zeroed before the step.
    resets: Vec<bool>,
}

/// What the forward keeps for the backward.
#[derive(Debug, Clone, Default)]
pub struct GruTape {
    steps: usize,
    rows: usize,
    sizes: (usize, usize),
    chunks: Vec<Chunk>,
}

impl GruTape {
    /// `(steps, rows)` of the last forward.
    pub fn shape(&self) -> (usize, usize) {
        (self.steps, self.rows)
    }
}

multiversion! {
    /// One step's gates for its rows from their input projections `xi` and state projections
    /// `hh` (`[rows, 3H]` each): `r` and `z` and `n` into `gates`, `W_hn h + b_hn` into `hn`.
    fn gates(xi: &[f32], hh: &[f32], gates: &mut [f32], hn: &mut [f32], hd: usize) {
        let g = 3 * hd;
        for (((xr, hr), gate), hn) in xi
            .chunks_exact(g)
            .zip(hh.chunks_exact(g))
            .zip(gates.chunks_exact_mut(g))
            .zip(hn.chunks_exact_mut(hd))
        {
            let (x_r, rest) = xr.split_at(hd);
            let (x_z, x_n) = rest.split_at(hd);
            let (h_r, rest) = hr.split_at(hd);
            let (h_z, h_n) = rest.split_at(hd);
            let (g_r, rest) = gate.split_at_mut(hd);
            let (g_z, g_n) = rest.split_at_mut(hd);
            for k in 0..hd {
                let r = sigmoid(x_r[k] + h_r[k]);
                g_r[k] = r;
                g_z[k] = sigmoid(x_z[k] + h_z[k]);
                hn[k] = h_n[k];
                g_n[k] = tanh(x_n[k] + r * h_n[k]);
            }
        }
    }
}

fn input(name: &'static str, message: String) -> ModelError {
    ModelError::Input { name, message }
}

impl FusedGru {
    /// Input width.
    pub fn in_dim(&self) -> usize {
        self.in_dim
    }

    /// State width.
    pub fn hidden(&self) -> usize {
        self.hidden
    }

    /// Parameters.
    pub fn n_params(&self) -> usize {
        self.params.len()
    }

    /// The parameters, `[W_i, b_i, W_h, b_h]` flat.
    pub fn params(&self) -> &[f32] {
        &self.params
    }

    /// The parameters, for an optimiser or a checkpoint.
    pub fn params_mut(&mut self) -> &mut [f32] {
        &mut self.params
    }

    /// `(W_i, b_i, W_h, b_h)` of `p` (the parameters or their gradients).
    fn split<'a>(&self, p: &'a [f32]) -> (&'a [f32], &'a [f32], &'a [f32], &'a [f32]) {
        let (g, i) = (3 * self.hidden, self.in_dim);
        let (w_i, rest) = p.split_at(g * i);
        let (b_i, rest) = rest.split_at(g);
        let (w_h, b_h) = rest.split_at(g * self.hidden);
        (w_i, b_i, w_h, b_h)
    }

    /// Draws the weights from `seed` (`N(0, 1 / fan_in)`: `1 / in` for `W_i`, `1 / H` for
    /// `W_h`, each matrix's draws depending on its name and the seed only); zero biases.
    pub fn init(&mut self, seed: u64) {
        let (g, i, h) = (3 * self.hidden, self.in_dim, self.hidden);
        let (w_i, rest) = self.params.split_at_mut(g * i);
        let (b_i, rest) = rest.split_at_mut(g);
        let (w_h, b_h) = rest.split_at_mut(g * h);
        crate::dt::fill_seeded_normal("gru.w_i", seed, (1.0 / i as f64).sqrt(), w_i);
        crate::dt::fill_seeded_normal("gru.w_h", seed, (1.0 / h as f64).sqrt(), w_h);
        b_i.fill(0.0);
        b_h.fill(0.0);
    }

    /// Runs `steps` steps of `rows` sequences: `h [steps, rows, H]` from `x [steps, rows, in]`,
    /// the initial states `h0 [rows, H]` and `starts [steps, rows]` (the state is zeroed before
    /// a step flagged true: an episode starts there). Keeps `tape` for the backward.
    pub fn forward(
        &self,
        x: &[f32],
        h0: &[f32],
        starts: &[bool],
        tape: &mut GruTape,
        h: &mut [f32],
    ) -> Result<()> {
        let (i, hd) = (self.in_dim, self.hidden);
        let rows = h0.len() / hd;
        if h0.len() != rows * hd || rows == 0 {
            return Err(input(
                "h0",
                format!("{} values are not rows of {hd}", h0.len()),
            ));
        }
        let steps = starts.len() / rows;
        if starts.len() != steps * rows
            || x.len() != steps * rows * i
            || h.len() != steps * rows * hd
        {
            return Err(input(
                "x",
                format!(
                    "{} inputs, {} start flags and {} outputs for {rows} rows of {i} -> {hd}",
                    x.len(),
                    starts.len(),
                    h.len()
                ),
            ));
        }
        tape.steps = 0;
        let n_chunks = rows.div_ceil(GRU_CHUNK_ROWS);
        tape.chunks.resize_with(n_chunks, Chunk::default);
        let (w_i, b_i, w_h, b_h) = self.split(&self.params);
        let g = 3 * hd;
        tape.chunks
            .par_iter_mut()
            .enumerate()
            .for_each(|(c, chunk)| {
                let first = c * GRU_CHUNK_ROWS;
                let m = GRU_CHUNK_ROWS.min(rows - first);
                chunk.rows = m;
                chunk.x.clear();
                chunk.resets.clear();
                for t in 0..steps {
                    let at = t * rows + first;
                    chunk.x.extend_from_slice(&x[at * i..(at + m) * i]);
                    chunk.resets.extend_from_slice(&starts[at..at + m]);
                }
                // Every step's input projection at once: [steps * m, 3H].
                let mut xi = vec![0f32; steps * m * g];
                for row in xi.chunks_exact_mut(g) {
                    row.copy_from_slice(b_i);
                }
                gemm_strided(
                    &mut xi,
                    g,
                    View::new(&chunk.x, steps * m, i),
                    View::new(w_i, g, i).t(),
                    true,
                    false,
                );
                chunk.h_prev.resize(steps * m * hd, 0.0);
                chunk.gates.resize(steps * m * g, 0.0);
                chunk.hn.resize(steps * m * hd, 0.0);
                let mut hh = vec![0f32; m * g];
                for t in 0..steps {
                    let (done, now) = chunk.h_prev.split_at_mut(t * m * hd);
                    let hp = &mut now[..m * hd];
                    for j in 0..m {
                        let dst = &mut hp[j * hd..(j + 1) * hd];
                        if chunk.resets[t * m + j] {
                            dst.fill(0.0);
                        } else if t == 0 {
                            dst.copy_from_slice(&h0[(first + j) * hd..(first + j + 1) * hd]);
                        } else {
                            // The previous step's output: its gates and state give it.
                            let prev =
                                &done[(t - 1) * m * hd + j * hd..(t - 1) * m * hd + (j + 1) * hd];
                            let gate =
                                &chunk.gates[((t - 1) * m + j) * g..((t - 1) * m + j + 1) * g];
                            for k in 0..hd {
                                let (z, n) = (gate[hd + k], gate[2 * hd + k]);
                                dst[k] = (1.0 - z) * n + z * prev[k];
                            }
                        }
                    }
                    for row in hh.chunks_exact_mut(g) {
                        row.copy_from_slice(b_h);
                    }
                    gemm_strided(
                        &mut hh,
                        g,
                        View::new(hp, m, hd),
                        View::new(w_h, g, hd).t(),
                        true,
                        false,
                    );
                    gates(
                        &xi[t * m * g..(t + 1) * m * g],
                        &hh[..m * g],
                        &mut chunk.gates[t * m * g..(t + 1) * m * g],
                        &mut chunk.hn[t * m * hd..(t + 1) * m * hd],
                        hd,
                    );
                }
            });
        // Outputs, time-major across the chunks: h_t = (1 - z) n + z h_{t-1}.
        for (c, chunk) in tape.chunks.iter().enumerate() {
            let (first, m) = (c * GRU_CHUNK_ROWS, chunk.rows);
            for t in 0..steps {
                for j in 0..m {
                    let s = t * m + j;
                    let gate = &chunk.gates[s * g..(s + 1) * g];
                    let hp = &chunk.h_prev[s * hd..(s + 1) * hd];
                    let out = &mut h[(t * rows + first + j) * hd..(t * rows + first + j + 1) * hd];
                    for k in 0..hd {
                        let (z, n) = (gate[hd + k], gate[2 * hd + k]);
                        out[k] = (1.0 - z) * n + z * hp[k];
                    }
                }
            }
        }
        tape.steps = steps;
        tape.rows = rows;
        tape.sizes = (i, hd);
        Ok(())
    }

    /// The backward through time of the last [`forward`](Self::forward): from `dh [steps,
    /// rows, H]`, the gradient of a loss with respect to every output, the parameters'
    /// gradient into `grads` and the inputs' into `dx [steps, rows, in]` and `dh0 [rows, H]`
    /// (all overwritten; a state reset at step 0 gets no gradient).
    pub fn backward(
        &self,
        tape: &GruTape,
        dh: &[f32],
        grads: &mut [f32],
        dx: &mut [f32],
        dh0: &mut [f32],
    ) -> Result<()> {
        let (i, hd) = (self.in_dim, self.hidden);
        let (steps, rows) = (tape.steps, tape.rows);
        if tape.sizes != (i, hd) || steps == 0 {
            return Err(input(
                "tape",
                format!(
                    "no forward of this GRU ({i} -> {hd}) of at least one step to go back through"
                ),
            ));
        }
        if dh.len() != steps * rows * hd
            || dx.len() != steps * rows * i
            || dh0.len() != rows * hd
            || grads.len() != self.n_params()
        {
            return Err(input(
                "dh",
                format!(
                    "{} output gradients, {} input gradients, {} initial-state gradients and {} \
                     parameter gradients for {steps} steps of {rows} rows of {i} -> {hd}",
                    dh.len(),
                    dx.len(),
                    dh0.len(),
                    grads.len()
                ),
            ));
        }
        let (w_i, _, w_h, _) = self.split(&self.params);
        let g = 3 * hd;
        let n = self.n_params();
        // Per chunk: its parameter gradients, its rows' dx (time-major) and dh0.
        let per_chunk: Vec<(Vec<f32>, Vec<f32>, Vec<f32>)> = tape
            .chunks
            .par_iter()
            .enumerate()
            .map(|(c, chunk)| {
                let (first, m) = (c * GRU_CHUNK_ROWS, chunk.rows);
                let mut dxi = vec![0f32; steps * m * g];
                let mut dhh = vec![0f32; steps * m * g];
                let mut carry = vec![0f32; m * hd];
                let mut dhp = vec![0f32; m * hd];
                let mut d_h0 = vec![0f32; m * hd];
                for t in (0..steps).rev() {
                    for j in 0..m {
                        let s = t * m + j;
                        let gate = &chunk.gates[s * g..(s + 1) * g];
                        let hp = &chunk.h_prev[s * hd..(s + 1) * hd];
                        let hn = &chunk.hn[s * hd..(s + 1) * hd];
                        let up = &dh[(t * rows + first + j) * hd..(t * rows + first + j + 1) * hd];
                        let (dxr, dhr) =
                            (&mut dxi[s * g..(s + 1) * g], &mut dhh[s * g..(s + 1) * g]);
                        for k in 0..hd {
                            let (r, z, nn) = (gate[k], gate[hd + k], gate[2 * hd + k]);
                            let d = up[k] + carry[j * hd + k];
                            let dz = d * (hp[k] - nn) * z * (1.0 - z);
                            let dn = d * (1.0 - z) * (1.0 - nn * nn);
                            let dr = dn * hn[k] * r * (1.0 - r);
                            dxr[k] = dr;
                            dxr[hd + k] = dz;
                            dxr[2 * hd + k] = dn;
                            dhr[k] = dr;
                            dhr[hd + k] = dz;
                            dhr[2 * hd + k] = dn * r;
                            dhp[j * hd + k] = d * z;
                        }
                    }
                    // dh_prev += dhh W_h.
                    gemm_strided(
                        &mut dhp,
                        hd,
                        View::new(&dhh[t * m * g..(t + 1) * m * g], m, g),
                        View::new(w_h, g, hd),
                        true,
                        false,
                    );
                    for j in 0..m {
                        let (from, to) = (&dhp[j * hd..(j + 1) * hd], j * hd..(j + 1) * hd);
                        if chunk.resets[t * m + j] {
                            carry[to].fill(0.0);
                        } else if t == 0 {
                            d_h0[to].copy_from_slice(from);
                        } else {
                            carry[to].copy_from_slice(from);
                        }
                    }
                }
                let mut gr = vec![0f32; n];
                {
                    let (gw_i, rest) = gr.split_at_mut(g * i);
                    let (gb_i, rest) = rest.split_at_mut(g);
                    let (gw_h, gb_h) = rest.split_at_mut(g * hd);
                    let rows_all = steps * m;
                    gemm_strided(
                        gw_i,
                        i,
                        View::new(&dxi, rows_all, g).t(),
                        View::new(&chunk.x, rows_all, i),
                        false,
                        false,
                    );
                    gemm_strided(
                        gw_h,
                        hd,
                        View::new(&dhh, rows_all, g).t(),
                        View::new(&chunk.h_prev, rows_all, hd),
                        false,
                        false,
                    );
                    add_rows(&dxi, gb_i);
                    add_rows(&dhh, gb_h);
                }
                let mut d_x = vec![0f32; steps * m * i];
                gemm_strided(
                    &mut d_x,
                    i,
                    View::new(&dxi, steps * m, g),
                    View::new(w_i, g, i),
                    false,
                    false,
                );
                (gr, d_x, d_h0)
            })
            .collect();
        grads.fill(0.0);
        for (c, (gr, d_x, d_h0)) in per_chunk.iter().enumerate() {
            for (a, b) in grads.iter_mut().zip(gr) {
                *a += b;
            }
            let (first, m) = (c * GRU_CHUNK_ROWS, tape.chunks[c].rows);
            for t in 0..steps {
                let at = t * rows + first;
                dx[at * i..(at + m) * i].copy_from_slice(&d_x[t * m * i..(t + 1) * m * i]);
            }
            dh0[first * hd..(first + m) * hd].copy_from_slice(d_h0);
        }
        Ok(())
    }
}
