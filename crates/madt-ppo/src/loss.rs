//! PPO's losses as differentiable candle ops.

use candle_core::Tensor;

use crate::Result;

/// The clipped surrogate `-mean(min(rho A, clip(rho, 1 - eps, 1 + eps) A))` with
/// `rho = exp(log_prob - old_log_prob)`; `weights` (e.g. the APM's alpha, eq. 5) scale each
/// term when given.
///
/// # Shapes
/// - `log_prob`, `old_log_prob`, `advantage`, `weights`: the same shape (e.g. `[B, N]`)
/// - output: `[]`
pub fn clipped_surrogate(
    log_prob: &Tensor,
    old_log_prob: &Tensor,
    advantage: &Tensor,
    clip: f64,
    weights: Option<&Tensor>,
) -> Result<Tensor> {
    let ratio = (log_prob - old_log_prob.detach())?.exp()?;
    let adv = advantage.detach();
    let unclipped = (&ratio * &adv)?;
    let clipped = (ratio.clamp(1.0 - clip, 1.0 + clip)? * &adv)?;
    let mut objective = unclipped.minimum(&clipped)?;
    if let Some(w) = weights {
        objective = (objective * w.detach())?;
    }
    Ok(objective.mean_all()?.neg()?)
}

/// The clipped value loss `mean(max((V - R)^2, (V_old + clip(V - V_old, -eps, eps) - R)^2)) / 2`.
pub fn clipped_value_loss(
    value: &Tensor,
    old_value: &Tensor,
    target: &Tensor,
    clip: f64,
) -> Result<Tensor> {
    let (old, target) = (old_value.detach(), target.detach());
    let clipped = (&old + (value - &old)?.clamp(-clip, clip)?)?;
    let a = (value - &target)?.sqr()?;
    let b = (clipped - &target)?.sqr()?;
    Ok((a.maximum(&b)?.mean_all()? * 0.5)?)
}

/// The `k3` estimate of `KL(old || new)`, `mean((rho - 1) - log rho)`, for early stopping.
pub fn approx_kl(log_prob: &Tensor, old_log_prob: &Tensor) -> Result<f64> {
    let log_ratio = (log_prob.detach() - old_log_prob.detach())?;
    let kl = ((log_ratio.exp()? - 1.0)? - &log_ratio)?.mean_all()?;
    Ok(kl.to_dtype(candle_core::DType::F64)?.to_scalar::<f64>()?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn grad_of(logp: f32, old: f32, adv: f32) -> (f32, f32) {
        let dev = Device::Cpu;
        let v = Var::new(&[logp], &dev).unwrap();
        let old = Tensor::new(&[old], &dev).unwrap();
        let adv = Tensor::new(&[adv], &dev).unwrap();
        let loss = clipped_surrogate(v.as_tensor(), &old, &adv, 0.2, None).unwrap();
        let g = loss
            .backward()
            .unwrap()
            .get(v.as_tensor())
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()[0];
        (loss.to_scalar::<f32>().unwrap(), g)
    }

    #[test]
    fn surrogate_inside_and_outside_the_clip_range() {
        // ratio 1.1 inside [0.8, 1.2], A = 2: loss -2.2, gradient -rho A.
        let (l, g) = grad_of(1.1f32.ln(), 0.0, 2.0);
        assert!((l + 2.2).abs() < 1e-5 && (g + 2.2).abs() < 1e-5, "{l} {g}");
        // ratio 1.5 above the range with A > 0: clipped at 1.2, no gradient.
        let (l, g) = grad_of(1.5f32.ln(), 0.0, 2.0);
        assert!((l + 2.4).abs() < 1e-5 && g == 0.0, "{l} {g}");
        // ratio 1.5 with A < 0: the unclipped term is the minimum, the gradient flows.
        let (l, g) = grad_of(1.5f32.ln(), 0.0, -1.0);
        assert!((l - 1.5).abs() < 1e-5 && (g - 1.5).abs() < 1e-5, "{l} {g}");
        // ratio 0.5 below the range with A < 0: clipped at 0.8, no gradient.
        let (l, g) = grad_of(0.5f32.ln(), 0.0, -1.0);
        assert!((l - 0.8).abs() < 1e-5 && g == 0.0, "{l} {g}");
    }

    #[test]
    fn value_loss_and_kl() {
        let dev = Device::Cpu;
        let v = Tensor::new(&[3.0f32], &dev).unwrap();
        let old = Tensor::new(&[1.0f32], &dev).unwrap();
        let target = Tensor::new(&[1.0f32], &dev).unwrap();
        // Unclipped (3 - 1)^2 = 4 beats clipped (1.2 - 1)^2: loss 2.
        assert!(
            (clipped_value_loss(&v, &old, &target, 0.2)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
                - 2.0)
                .abs()
                < 1e-6
        );
        let same = Tensor::new(&[0.3f32, -1.0], &dev).unwrap();
        assert!(approx_kl(&same, &same).unwrap().abs() < 1e-12);
        assert!(approx_kl(&(&same + 0.5).unwrap(), &same).unwrap() > 0.0);
    }
}
