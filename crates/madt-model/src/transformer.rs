//! A causal pre-LN transformer: `L x [LN, QKV, causal attention, proj, residual, LN, MLP
//! (GELU), residual]` and a final LN, on the fused kernels.
//!
//! ```
//! use candle_core::{DType, Device, Tensor};
//! use candle_nn::{VarBuilder, VarMap};
//! use madt_model::{Kernels, transformer};
//! let varmap = VarMap::new();
//! let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
//! let net = transformer(32, 2, 2, 4, vb.pp("transformer"))?;
//! let x = Tensor::randn(0f32, 1.0, (3, 7, 32), &Device::Cpu)?;
//! let (y, probs) = net.forward(&x, Kernels::Fused, true)?;
//! assert_eq!(y.dims(), &[3, 7, 32]);
//! assert_eq!(probs.unwrap().dims(), &[3, 2, 7, 7]); // last layer, per head
//! # Ok::<(), candle_core::Error>(())
//! ```

use candle_core::{Result, Tensor};
use candle_nn::{Linear, VarBuilder};

use crate::kernels::{self, reference};
use crate::layers::{Kernels, LayerNorm, forward_linear, layer_norm, linear};

/// One pre-LN block. Tensors under `vb`: `ln1`, `qkv`, `proj`, `ln2`, `fc1`, `fc2`.
#[derive(Debug, Clone)]
pub struct Block {
    ln1: LayerNorm,
    qkv: Linear,
    proj: Linear,
    ln2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    n_heads: usize,
}

/// A block of width `d` with `n_heads` heads and an MLP of `mlp_ratio * d`.
pub fn block(d: usize, n_heads: usize, mlp_ratio: usize, vb: VarBuilder) -> Result<Block> {
    Ok(Block {
        ln1: layer_norm(d, vb.pp("ln1"))?,
        qkv: linear(d, 3 * d, vb.pp("qkv"))?,
        proj: linear(d, d, vb.pp("proj"))?,
        ln2: layer_norm(d, vb.pp("ln2"))?,
        fc1: linear(d, mlp_ratio * d, vb.pp("fc1"))?,
        fc2: linear(mlp_ratio * d, d, vb.pp("fc2"))?,
        n_heads,
    })
}

impl Block {
    /// # Shapes
    /// - `x`: `[batch, tokens, d]`
    /// - output: `[batch, tokens, d]`, and with `want_probs` the attention probabilities
    ///   `[batch, heads, tokens, tokens]` (no gradient)
    pub fn forward(
        &self,
        x: &Tensor,
        k: Kernels,
        want_probs: bool,
    ) -> Result<(Tensor, Option<Tensor>)> {
        self.forward_queries(x, k, want_probs, None)
    }

    /// [`forward`](Self::forward)'s outputs for the tokens at `queries` only (increasing
    /// positions): with the fused kernels the attention's queries, the projection and the
    /// MLP run on those rows alone (every token still gives its key and value).
    ///
    /// # Shapes
    /// - `x`: `[batch, tokens, d]`
    /// - output: `[batch, queries.len(), d]`, and with `want_probs` the attention
    ///   probabilities of those queries `[batch, heads, queries.len(), tokens]` (no gradient)
    pub fn forward_at(
        &self,
        x: &Tensor,
        k: Kernels,
        want_probs: bool,
        queries: &[usize],
    ) -> Result<(Tensor, Option<Tensor>)> {
        self.forward_queries(x, k, want_probs, Some(queries))
    }

    /// The outputs at `queries`, or at every token with `None`.
    fn forward_queries(
        &self,
        x: &Tensor,
        k: Kernels,
        want_probs: bool,
        queries: Option<&[usize]>,
    ) -> Result<(Tensor, Option<Tensor>)> {
        // The APM reads the attention probabilities (no gradient): the fused op gives the
        // ones its forward computed, the plain composition recomputes them.
        let (y, probs) = match k {
            Kernels::Fused => {
                let (w, eps) = self.weights()?;
                if want_probs {
                    let (y, p) =
                        kernels::transformer_block_with_probs(x, &w, self.n_heads, eps, queries)?;
                    (y, Some(p))
                } else {
                    let y = kernels::transformer_block_of(x, &w, self.n_heads, eps, queries)?;
                    (y, None)
                }
            }
            // The reference: the whole block, then the query rows.
            Kernels::Plain => {
                let probs = if want_probs {
                    let qkv = forward_linear(&self.qkv, &self.ln1.forward(&x.detach(), k)?, k)?;
                    Some(kernels::attention_probs_of(&qkv, self.n_heads, queries)?)
                } else {
                    None
                };
                let qkv = forward_linear(&self.qkv, &self.ln1.forward(x, k)?, k)?;
                let attended = reference::causal_attention(&qkv, self.n_heads)?;
                let x = (x + forward_linear(&self.proj, &attended, k)?)?;
                let hidden = forward_linear(&self.fc1, &self.ln2.forward(&x, k)?, k)?;
                let hidden = reference::gelu(&hidden)?;
                let y = (&x + forward_linear(&self.fc2, &hidden, k)?)?;
                (rows_at(&y, queries)?, probs)
            }
        };
        Ok((y, probs))
    }
}

/// The rows of `x [batch, tokens, d]` at `queries` (all of them with `None`).
fn rows_at(x: &Tensor, queries: Option<&[usize]>) -> Result<Tensor> {
    let Some(at) = queries else {
        return Ok(x.clone());
    };
    kernels::check_queries(at, x.dim(1)?, "transformer")?;
    let index: Vec<u32> = at.iter().map(|&i| i as u32).collect();
    x.index_select(&Tensor::new(index, x.device())?, 1)
}

impl Block {
    /// The variables as the fused kernels take them, and the layer norms' one epsilon.
    fn weights(&self) -> Result<(kernels::BlockWeights<'_>, f32)> {
        let (ln1, ln2) = (self.ln1.parts(), self.ln2.parts());
        if ln1.2 != ln2.2 {
            candle_core::bail!("the fused block takes one epsilon for both layer norms");
        }
        let w = kernels::BlockWeights {
            ln1: (ln1.0, ln1.1),
            qkv: weight_and_bias(&self.qkv)?,
            proj: weight_and_bias(&self.proj)?,
            ln2: (ln2.0, ln2.1),
            fc1: weight_and_bias(&self.fc1)?,
            fc2: weight_and_bias(&self.fc2)?,
        };
        Ok((w, ln1.2))
    }
}

/// A linear layer's weight and bias (every layer [`linear`] builds has one).
fn weight_and_bias(l: &Linear) -> Result<(&Tensor, &Tensor)> {
    let bias = l
        .bias()
        .ok_or_else(|| candle_core::Error::Msg("a transformer linear layer without bias".into()))?;
    Ok((l.weight(), bias))
}

/// `n_layers` blocks and a final layer norm. Tensors under `vb`: `blocks.{i}`, `ln_f`.
#[derive(Debug, Clone)]
pub struct Transformer {
    blocks: Vec<Block>,
    ln_f: LayerNorm,
}

/// A transformer of `n_layers` blocks of width `d`.
pub fn transformer(
    d: usize,
    n_layers: usize,
    n_heads: usize,
    mlp_ratio: usize,
    vb: VarBuilder,
) -> Result<Transformer> {
    let blocks = (0..n_layers)
        .map(|i| block(d, n_heads, mlp_ratio, vb.pp(format!("blocks.{i}"))))
        .collect::<Result<_>>()?;
    Ok(Transformer {
        blocks,
        ln_f: layer_norm(d, vb.pp("ln_f"))?,
    })
}

impl Transformer {
    /// # Shapes
    /// - `x`: `[batch, tokens, d]` token embeddings
    /// - output: `[batch, tokens, d]`, and with `want_probs` the last layer's attention
    ///   probabilities `[batch, heads, tokens, tokens]`
    pub fn forward(
        &self,
        x: &Tensor,
        k: Kernels,
        want_probs: bool,
    ) -> Result<(Tensor, Option<Tensor>)> {
        self.forward_queries(x, k, want_probs, None)
    }

    /// [`forward`](Self::forward)'s outputs for the tokens at `queries` only (increasing
    /// positions): the last block computes just those rows (see [`Block::forward_at`]), the
    /// others every token, whose keys and values the last one reads.
    ///
    /// # Shapes
    /// - `x`: `[batch, tokens, d]` token embeddings
    /// - output: `[batch, queries.len(), d]`, and with `want_probs` the last layer's
    ///   attention probabilities of those queries `[batch, heads, queries.len(), tokens]`
    pub fn forward_at(
        &self,
        x: &Tensor,
        k: Kernels,
        want_probs: bool,
        queries: &[usize],
    ) -> Result<(Tensor, Option<Tensor>)> {
        self.forward_queries(x, k, want_probs, Some(queries))
    }

    fn forward_queries(
        &self,
        x: &Tensor,
        k: Kernels,
        want_probs: bool,
        queries: Option<&[usize]>,
    ) -> Result<(Tensor, Option<Tensor>)> {
        // Checked before any block runs.
        if let Some(at) = queries {
            kernels::check_queries(at, x.dim(1)?, "transformer")?;
        }
        let mut h = x.clone();
        let mut probs = None;
        let last = self.blocks.len().saturating_sub(1);
        for (i, b) in self.blocks.iter().enumerate() {
            let at = if i == last { queries } else { None };
            let (next, p) = b.forward_queries(&h, k, want_probs && i == last, at)?;
            h = next;
            probs = p.or(probs);
        }
        if self.blocks.is_empty() {
            h = rows_at(&h, queries)?;
        }
        Ok((self.ln_f.forward(&h, k)?, probs))
    }
}

impl Transformer {
    /// Copies of the blocks' variables and of the final layer norm's scale, shift and
    /// epsilon, for decoding on plain buffers.
    pub(crate) fn flat(&self) -> Result<(Vec<kernels::FlatBlock>, [Vec<f32>; 2], f32)> {
        let blocks = self
            .blocks
            .iter()
            .map(|b| {
                let (w, eps) = b.weights()?;
                kernels::FlatBlock::of(&w, b.n_heads, eps)
            })
            .collect::<Result<_>>()?;
        let (w, b, eps) = self.ln_f.parts();
        Ok((blocks, [w.to_vec1()?, b.to_vec1()?], eps))
    }
}
