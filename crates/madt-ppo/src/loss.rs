//! PPO's losses: as differentiable candle ops, and on plain slices with their gradients (for
//! networks with a hand-written backward, the fused MLPs). The two forms are checked against
//! each other.

use candle_core::Tensor;

use crate::{PpoError, Result};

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

/// [`clipped_surrogate`] on slices: returns the loss and writes `d loss / d log_prob`,
/// `-w rho A / len` where the unclipped term is the minimum, else 0.
///
/// # Shapes
/// - `log_prob`, `old_log_prob`, `advantage`, `weights`, `d_log_prob`: `[len]`
pub fn clipped_surrogate_grad(
    log_prob: &[f32],
    old_log_prob: &[f32],
    advantage: &[f32],
    clip: f64,
    weights: Option<&[f32]>,
    d_log_prob: &mut [f32],
) -> Result<f64> {
    let n = log_prob.len();
    same_len(
        "clipped_surrogate_grad",
        n,
        &[old_log_prob.len(), advantage.len(), d_log_prob.len()],
    )?;
    if let Some(w) = weights {
        same_len("clipped_surrogate_grad", n, &[w.len()])?;
    }
    check_clip("clipped_surrogate_grad", clip)?;
    let (lo, hi) = ((1.0 - clip) as f32, (1.0 + clip) as f32);
    let scale = 1.0 / n.max(1) as f32;
    let mut total = 0.0f64;
    for i in 0..n {
        let ratio = (log_prob[i] - old_log_prob[i]).exp();
        let a = advantage[i];
        let w = weights.map_or(1.0, |w| w[i]);
        let (unclipped, clipped) = (ratio * a, ratio.clamp(lo, hi) * a);
        total += f64::from(w * unclipped.min(clipped));
        d_log_prob[i] = if unclipped <= clipped {
            -w * unclipped * scale
        } else {
            0.0
        };
    }
    Ok(-total / n.max(1) as f64)
}

/// [`clipped_value_loss`] on slices: returns the loss and writes `d loss / d value`.
///
/// # Shapes
/// - `value`, `old_value`, `target`, `d_value`: `[len]`
pub fn clipped_value_loss_grad(
    value: &[f32],
    old_value: &[f32],
    target: &[f32],
    clip: f64,
    d_value: &mut [f32],
) -> Result<f64> {
    let n = value.len();
    same_len(
        "clipped_value_loss_grad",
        n,
        &[old_value.len(), target.len(), d_value.len()],
    )?;
    check_clip("clipped_value_loss_grad", clip)?;
    let c = clip as f32;
    let scale = 1.0 / n.max(1) as f32;
    let mut total = 0.0f64;
    for i in 0..n {
        let delta = value[i] - old_value[i];
        let clipped = old_value[i] + delta.clamp(-c, c);
        let (a, b) = (value[i] - target[i], clipped - target[i]);
        total += f64::from((a * a).max(b * b));
        d_value[i] = if a * a >= b * b {
            a * scale
        } else if delta.abs() < c {
            b * scale
        } else {
            0.0
        };
    }
    Ok(0.5 * total / n.max(1) as f64)
}

/// [`approx_kl`] on slices.
pub fn approx_kl_of(log_prob: &[f32], old_log_prob: &[f32]) -> Result<f64> {
    same_len("approx_kl_of", log_prob.len(), &[old_log_prob.len()])?;
    let sum: f64 = log_prob
        .iter()
        .zip(old_log_prob)
        .map(|(l, o)| {
            let r = f64::from(l - o);
            r.exp() - 1.0 - r
        })
        .sum();
    Ok(sum / log_prob.len().max(1) as f64)
}

fn check_clip(op: &'static str, clip: f64) -> Result<()> {
    if clip.is_finite() && clip >= 0.0 {
        Ok(())
    } else {
        Err(PpoError::Input {
            name: op,
            message: format!("the clip range must be finite and >= 0, got {clip}"),
        })
    }
}

fn same_len(op: &'static str, n: usize, others: &[usize]) -> Result<()> {
    if others.iter().all(|&m| m == n) {
        Ok(())
    } else {
        Err(PpoError::Input {
            name: op,
            message: format!("every slice needs {n} values, got {others:?}"),
        })
    }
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

    #[test]
    fn slice_losses_match_the_candle_ones() {
        let dev = Device::Cpu;
        let n = 64;
        let f = |k: usize, a: f32, b: f32| -> Vec<f32> {
            (0..n)
                .map(|i| a * (((i * k + 3) % 17) as f32 / 8.0 - 1.0) + b)
                .collect()
        };
        let (lp, old, adv, w) = (
            f(5, 0.4, 0.0),
            f(7, 0.4, 0.0),
            f(3, 2.0, 0.1),
            f(11, 0.5, 1.0),
        );
        let v = Var::new(lp.as_slice(), &dev).unwrap();
        let t = |x: &[f32]| Tensor::new(x, &dev).unwrap();
        let loss = clipped_surrogate(v.as_tensor(), &t(&old), &t(&adv), 0.2, Some(&t(&w))).unwrap();
        let g = loss
            .backward()
            .unwrap()
            .get(v.as_tensor())
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let mut d = vec![0f32; n];
        let l = clipped_surrogate_grad(&lp, &old, &adv, 0.2, Some(&w), &mut d).unwrap();
        assert!((l - f64::from(loss.to_scalar::<f32>().unwrap())).abs() < 1e-6);
        for (a, b) in d.iter().zip(&g) {
            assert!((a - b).abs() < 1e-6, "{a} vs {b}");
        }
        assert!(
            d.iter().filter(|x| **x == 0.0).count() > 0,
            "some terms clipped"
        );

        let (val, old_v, target) = (f(5, 1.0, 0.0), f(7, 1.0, 0.0), f(3, 1.5, 0.2));
        let v = Var::new(val.as_slice(), &dev).unwrap();
        let loss = clipped_value_loss(v.as_tensor(), &t(&old_v), &t(&target), 0.2).unwrap();
        let g = loss
            .backward()
            .unwrap()
            .get(v.as_tensor())
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let l = clipped_value_loss_grad(&val, &old_v, &target, 0.2, &mut d).unwrap();
        assert!((l - f64::from(loss.to_scalar::<f32>().unwrap())).abs() < 1e-6);
        for (a, b) in d.iter().zip(&g) {
            assert!((a - b).abs() < 1e-6, "{a} vs {b}");
        }
        let kl = approx_kl(&t(&lp), &t(&old)).unwrap();
        assert!((approx_kl_of(&lp, &old).unwrap() - kl).abs() < 1e-6);
        assert!(clipped_value_loss_grad(&val, &old_v[..3], &target, 0.2, &mut d).is_err());
        assert!(clipped_value_loss_grad(&val, &old_v, &target, f64::NAN, &mut d).is_err());
        assert!(clipped_surrogate_grad(&lp, &old, &adv, -0.1, None, &mut d).is_err());
    }
}
