//! The diagonal Gaussian of the continuous action head as candle graph ops, with gradients:
//! the log-probability of actions, the entropy and the KL divergence between two heads, each
//! summed over the action dimensions (the last one).
//!
//! ```
//! use candle_core::{Device, Tensor};
//! let dev = Device::Cpu;
//! let mean = Tensor::new(&[[0.5f32, -1.0]], &dev)?;
//! let log_std = Tensor::new(&[[0.0f32, -0.5]], &dev)?;
//! // At the mean, the log-density is the normaliser alone.
//! let lp = madt_model::gaussian_log_prob(&mean, &log_std, &mean)?.to_vec1::<f32>()?;
//! let half_ln_2pi = 0.5 * (2.0 * std::f32::consts::PI).ln();
//! assert!((lp[0] - (0.5 - 2.0 * half_ln_2pi)).abs() < 1e-6);
//! // A head is at KL 0 from itself.
//! let kl = madt_model::gaussian_kl(&mean, &log_std, &mean, &log_std)?.to_vec1::<f32>()?;
//! assert_eq!(kl, [0.0]);
//! # Ok::<(), candle_core::Error>(())
//! ```

use candle_core::{D, Result, Tensor};

/// `log N(x; mean, exp(log_std)^2)`, summed over the last dimension.
///
/// # Shapes
/// - `mean`, `log_std`, `x`: `[..., dim]` -> `[...]`
pub fn gaussian_log_prob(mean: &Tensor, log_std: &Tensor, x: &Tensor) -> Result<Tensor> {
    let z = ((x - mean)? / log_std.exp()?)?;
    let per_dim =
        ((z.sqr()? * -0.5)? - log_std)?.affine(1.0, -0.5 * (2.0 * std::f64::consts::PI).ln())?;
    per_dim.sum(D::Minus1)
}

/// The entropy `sum_d log_std_d + dim / 2 * ln(2 pi e)`.
///
/// # Shapes
/// - `log_std`: `[..., dim]` -> `[...]`
pub fn gaussian_entropy(log_std: &Tensor) -> Result<Tensor> {
    let half_ln_2pi_e = 0.5 * (1.0 + (2.0 * std::f64::consts::PI).ln());
    log_std.affine(1.0, half_ln_2pi_e)?.sum(D::Minus1)
}

/// `KL(N(mean, std^2) || N(mean_ref, std_ref^2))`, summed over the last dimension:
/// `log std_ref - log std + (std^2 + (mean - mean_ref)^2) / (2 std_ref^2) - 1/2` per dimension.
///
/// # Shapes
/// - every argument: `[..., dim]` -> `[...]`
pub fn gaussian_kl(
    mean: &Tensor,
    log_std: &Tensor,
    mean_ref: &Tensor,
    log_std_ref: &Tensor,
) -> Result<Tensor> {
    let var = (log_std * 2.0)?.exp()?;
    let var_ref = (log_std_ref * 2.0)?.exp()?;
    let spread = (var + (mean - mean_ref)?.sqr()?)?;
    let per_dim = ((log_std_ref - log_std)? + (spread / (var_ref * 2.0)?)?)?.affine(1.0, -0.5)?;
    per_dim.sum(D::Minus1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};

    fn rows(v: &[[f64; 2]; 1]) -> Tensor {
        Tensor::new(v, &Device::Cpu).unwrap()
    }

    /// Each function in f64 against its formula worked dimension by dimension.
    #[test]
    fn values_match_the_formulas() {
        let (mean, log_std, x) = ([[0.3, -1.2]], [[-0.4, 0.7]], [[1.1, 0.25]]);
        let (mean_ref, log_std_ref) = ([[-0.5, 0.2]], [[0.1, -0.3]]);
        let ln_2pi = (2.0 * std::f64::consts::PI).ln();
        let (mut lp, mut h, mut kl) = (0.0, 0.0, 0.0);
        for d in 0..2 {
            let (m, s, a) = (mean[0][d], f64::exp(log_std[0][d]), x[0][d]);
            let (mr, sr) = (mean_ref[0][d], f64::exp(log_std_ref[0][d]));
            lp += -0.5 * ((a - m) / s).powi(2) - s.ln() - 0.5 * ln_2pi;
            h += s.ln() + 0.5 * (1.0 + ln_2pi);
            kl += (sr / s).ln() + (s * s + (m - mr).powi(2)) / (2.0 * sr * sr) - 0.5;
        }
        let got = |t: Tensor| t.to_vec1::<f64>().unwrap()[0];
        let lp_t = gaussian_log_prob(&rows(&mean), &rows(&log_std), &rows(&x)).unwrap();
        assert!((got(lp_t) - lp).abs() < 1e-12);
        assert!((got(gaussian_entropy(&rows(&log_std)).unwrap()) - h).abs() < 1e-12);
        let kl_t = gaussian_kl(
            &rows(&mean),
            &rows(&log_std),
            &rows(&mean_ref),
            &rows(&log_std_ref),
        )
        .unwrap();
        assert!((got(kl_t) - kl).abs() < 1e-12);
    }

    /// The KL's gradient by the graph against central differences, in f64: the update's anchor
    /// trains through it.
    #[test]
    fn kl_gradients_match_finite_differences() {
        let dev = Device::Cpu;
        let mean = Var::from_tensor(&rows(&[[0.3, -1.2]])).unwrap();
        let log_std = Var::from_tensor(&rows(&[[-0.4, 0.7]])).unwrap();
        let (mean_ref, log_std_ref) = (rows(&[[-0.5, 0.2]]), rows(&[[0.1, -0.3]]));
        let kl = |m: &Tensor, s: &Tensor| {
            gaussian_kl(m, s, &mean_ref, &log_std_ref)
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f64>()
                .unwrap()
        };
        let loss = gaussian_kl(&mean, &log_std, &mean_ref, &log_std_ref)
            .unwrap()
            .sum_all()
            .unwrap();
        let grads = loss.backward().unwrap();
        let h = 1e-6;
        for (var, is_mean) in [(&mean, true), (&log_std, false)] {
            let g = grads.get(var).unwrap().to_vec2::<f64>().unwrap();
            for d in 0..2 {
                let mut bump = [[0.0; 2]];
                bump[0][d] = h;
                let bump = Tensor::new(&bump, &dev)
                    .unwrap()
                    .to_dtype(DType::F64)
                    .unwrap();
                let (plus, minus) = (
                    (var.as_tensor() + &bump).unwrap(),
                    (var.as_tensor() - &bump).unwrap(),
                );
                let numeric = if is_mean {
                    (kl(&plus, &log_std) - kl(&minus, &log_std)) / (2.0 * h)
                } else {
                    (kl(&mean, &plus) - kl(&mean, &minus)) / (2.0 * h)
                };
                // Central differences of a smooth function of values near 1: error ~ h^2.
                assert!((g[0][d] - numeric).abs() < 1e-8, "{g:?} {numeric}");
            }
        }
    }
}
