//! Small layers with GPT-style initialisation, on the fused kernels.

use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, Linear, VarBuilder};

use crate::kernels::{self, reference};

/// Which implementation of the transformer's non-matmul ops to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Kernels {
    /// The fused kernels of [`kernels`] (with a backward).
    #[default]
    Fused,
    /// The plain composition of differentiable candle ops ([`reference`]), for checks and benches.
    Plain,
}

/// `Linear(in -> out)` with weights `N(0, 0.02)` and zero bias (GPT-2/DT initialisation);
/// tensors `weight` `[out, in]` and `bias` `[out]` under `vb`.
pub fn linear(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Linear> {
    let w = vb.get_with_hints(
        (out_dim, in_dim),
        "weight",
        Init::Randn {
            mean: 0.0,
            stdev: 0.02,
        },
    )?;
    let b = vb.get_with_hints(out_dim, "bias", Init::Const(0.0))?;
    Ok(Linear::new(w, Some(b)))
}

/// Layer normalisation with a learned scale and shift, differentiable end to end.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f32,
}

/// A [`LayerNorm`] over `dim` features; tensors `weight` (ones) and `bias` (zeros) under `vb`.
pub fn layer_norm(dim: usize, vb: VarBuilder) -> Result<LayerNorm> {
    Ok(LayerNorm {
        weight: vb.get_with_hints(dim, "weight", Init::Const(1.0))?,
        bias: vb.get_with_hints(dim, "bias", Init::Const(0.0))?,
        eps: 1e-5,
    })
}

impl LayerNorm {
    /// Scale, shift and epsilon.
    pub(crate) fn parts(&self) -> (&Tensor, &Tensor, f32) {
        (&self.weight, &self.bias, self.eps)
    }

    /// # Shapes
    /// - `x`: `[..., dim]`; output: same
    pub fn forward(&self, x: &Tensor, k: Kernels) -> Result<Tensor> {
        match k {
            Kernels::Fused => kernels::layer_norm(x, &self.weight, &self.bias, self.eps),
            Kernels::Plain => {
                reference::layer_norm(x, &self.weight, &self.bias, f64::from(self.eps))
            }
        }
    }
}

/// Applies a `Linear` over the last dimension: with the fused kernels one op forward and
/// backward ([`kernels::linear`]), otherwise candle's own `Linear`.
pub fn forward_linear(l: &Linear, x: &Tensor, k: Kernels) -> Result<Tensor> {
    match (k, l.bias()) {
        (Kernels::Fused, Some(bias)) => kernels::linear(x, l.weight(), bias),
        _ => l.forward(x),
    }
}
