//! The diagonal Gaussian of continuous actors on flat rows: `N(mean, exp(log_std)^2)` per
//! action dimension, the log-std a parameter of its own (state-independent, as in MAPPO's and
//! CleanRL's continuous PPO) or a network output (state-dependent).
//!
//! Actions are drawn unbounded and their log-probability is the unbounded one; the caller
//! clips them to the action box before the environment sees them (CleanRL's convention: the
//! update then recomputes exactly the log-probability recorded while acting). Squashing with
//! `tanh` and its log-det correction is the other choice, not made here.
//!
//! ```
//! use madt_ppo::gaussian;
//! let (mean, log_std) = ([0.5f32, -1.0], [0.0f32, -0.5]);
//! let mut action = [0f32; 2];
//! let lp = gaussian::sample(&mean, &log_std, &mut || 0.0, &mut action);
//! assert_eq!(action, mean);
//! assert!((lp - gaussian::log_prob(&mean, &log_std, &action)).abs() < 1e-6);
//! ```

/// `ln(2 pi) / 2`.
const HALF_LN_TAU: f32 = 0.918_938_5;

/// The log-density of `action` under `N(mean, exp(log_std)^2)`, summed over dimensions.
///
/// # Shapes
/// - `mean`, `log_std`, `action`: `[dim]`
pub fn log_prob(mean: &[f32], log_std: &[f32], action: &[f32]) -> f32 {
    mean.iter()
        .zip(log_std)
        .zip(action)
        .map(|((m, s), a)| {
            let z = (a - m) * (-s).exp();
            -0.5 * z * z - s - HALF_LN_TAU
        })
        .sum()
}

/// The entropy `sum (log_std + ln(2 pi e) / 2)`.
pub fn entropy(log_std: &[f32]) -> f32 {
    log_std.iter().map(|s| s + HALF_LN_TAU + 0.5).sum()
}

/// Draws `action = mean + exp(log_std) * eps` with `eps` from `standard_normal` per dimension
/// and returns its log-probability.
pub fn sample(
    mean: &[f32],
    log_std: &[f32],
    standard_normal: &mut dyn FnMut() -> f32,
    action: &mut [f32],
) -> f32 {
    for ((a, m), s) in action.iter_mut().zip(mean).zip(log_std) {
        *a = m + s.exp() * standard_normal();
    }
    log_prob(mean, log_std, action)
}

/// One standard normal draw from `rng` (Box-Muller from two uniforms in `(0, 1]`).
pub fn standard_normal(rng: &mut dyn rand::RngCore) -> f32 {
    let mut u = || ((rng.next_u64() >> 11) + 1) as f64 / (1u64 << 53) as f64;
    let (u1, u2) = (u(), u());
    ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
}

/// The action `mode` picks into `action`: drawn with `rng`, or the mean; returns its
/// log-probability.
pub fn choose(
    mean: &[f32],
    log_std: &[f32],
    mode: crate::ActionMode,
    rng: &mut dyn rand::RngCore,
    action: &mut [f32],
) -> f32 {
    match mode {
        crate::ActionMode::Sample => sample(mean, log_std, &mut || standard_normal(rng), action),
        crate::ActionMode::Greedy => {
            action.copy_from_slice(mean);
            log_prob(mean, log_std, action)
        }
    }
}

/// The gradients of `d_log_prob * log p(action) + d_entropy * H` with respect to the mean and
/// the log-std (added into `d_log_std`, so that a state-independent log-std sums them over
/// rows): `d mean = d_log_prob (a - mean) / sigma^2`, `d log_std = d_log_prob (z^2 - 1) +
/// d_entropy` with `z = (a - mean) / sigma`.
///
/// # Shapes
/// - `mean`, `log_std`, `action`, `d_mean`, `d_log_std`: `[dim]`
pub fn backward(
    mean: &[f32],
    log_std: &[f32],
    action: &[f32],
    d_log_prob: f32,
    d_entropy: f32,
    d_mean: &mut [f32],
    d_log_std: &mut [f32],
) {
    for i in 0..mean.len() {
        let inv = (-log_std[i]).exp();
        let z = (action[i] - mean[i]) * inv;
        d_mean[i] = d_log_prob * z * inv;
        d_log_std[i] += d_log_prob * (z * z - 1.0) + d_entropy;
    }
}

/// `action` clipped to the box `[low, high]` per dimension, for the environment.
pub fn clip(action: &[f32], low: f32, high: f32, out: &mut [f32]) {
    for (o, a) in out.iter_mut().zip(action) {
        *o = a.clamp(low, high);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Tensor, Var};

    #[test]
    fn backward_matches_autograd() {
        let dev = Device::Cpu;
        let (mean, log_std, action) = (
            [0.3f32, -1.2, 2.0],
            [0.1f32, -0.7, 0.4],
            [1.0f32, -1.0, 0.5],
        );
        let (gl, ge) = (1.7f32, -0.4f32);
        let mut d_mean = [0f32; 3];
        let mut d_std = [0f32; 3];
        backward(&mean, &log_std, &action, gl, ge, &mut d_mean, &mut d_std);

        let m = Var::new(&mean, &dev).unwrap();
        let s = Var::new(&log_std, &dev).unwrap();
        let a = Tensor::new(&action, &dev).unwrap();
        let z =
            ((a - m.as_tensor()).unwrap() * s.as_tensor().neg().unwrap().exp().unwrap()).unwrap();
        let lp = ((z.sqr().unwrap() * -0.5).unwrap() - s.as_tensor())
            .unwrap()
            .sum_all()
            .unwrap();
        let h = s.as_tensor().sum_all().unwrap();
        let loss = ((lp.clone() * f64::from(gl)).unwrap() + (h * f64::from(ge)).unwrap()).unwrap();
        let g = loss.backward().unwrap();
        let gm = g.get(m.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
        let gs = g.get(s.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
        for i in 0..3 {
            assert!(
                (d_mean[i] - gm[i]).abs() < 1e-5,
                "mean {i}: {} vs {}",
                d_mean[i],
                gm[i]
            );
            assert!(
                (d_std[i] - gs[i]).abs() < 1e-5,
                "log_std {i}: {} vs {}",
                d_std[i],
                gs[i]
            );
        }
        // The constant terms are the ones autograd's loss left out.
        let full = log_prob(&mean, &log_std, &action);
        let lp = lp.to_scalar::<f32>().unwrap();
        assert!((full - (lp - 3.0 * HALF_LN_TAU)).abs() < 1e-5);
    }

    #[test]
    fn the_density_integrates_to_one_and_the_entropy_is_its_mean() {
        // One dimension, a fine grid over +-8 sigma.
        let (mean, log_std) = ([0.7f32], [-0.3f32]);
        let sigma = (-0.3f32).exp();
        let n = 20_000;
        let width = 16.0 * sigma / n as f32;
        let (mut mass, mut h) = (0.0f64, 0.0f64);
        for i in 0..n {
            let a = mean[0] - 8.0 * sigma + (i as f32 + 0.5) * width;
            let lp = log_prob(&mean, &log_std, &[a]);
            let p = f64::from(lp.exp()) * f64::from(width);
            mass += p;
            h -= p * f64::from(lp);
        }
        assert!((mass - 1.0).abs() < 1e-4, "{mass}");
        assert!((h - f64::from(entropy(&log_std))).abs() < 1e-3, "{h}");
        let mut out = [0f32; 2];
        clip(&[-3.0, 0.2], -1.0, 1.0, &mut out);
        assert_eq!(out, [-1.0, 0.2]);
    }
}
