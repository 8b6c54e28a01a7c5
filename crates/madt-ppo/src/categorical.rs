//! The masked categorical distribution of discrete actors on flat rows of logits: the
//! log-softmax with unavailable actions at probability exactly 0, sampling, the greedy choice,
//! the entropy, and the backward of a loss on the chosen actions' log-probabilities and the
//! entropies to the logits.
//!
//! An actor written on plain buffers (the fused MLP) calls these between its network's
//! forward and backward; candle-graph actors get the same distribution from
//! `masked_logits` and `log_softmax`.
//!
//! ```
//! use madt_ppo::categorical;
//! let mut row = [1.0f32, 2.0, 3.0];
//! categorical::log_softmax(&mut row, Some(&[1, 0, 1]), 3)?;
//! assert_eq!(row[1], f32::NEG_INFINITY);
//! assert_eq!(categorical::greedy(&row), 2);
//! assert_eq!(categorical::sample(&row, 0.0), Some(0));
//! # Ok::<(), madt_ppo::PpoError>(())
//! ```

use crate::{PpoError, Result};

/// Turns every row of `n_actions` logits into log-probabilities in place, unavailable actions
/// (`avail == 0`) at `-inf`. A row with no available action is an error.
///
/// # Shapes
/// - `logits`: `[rows, n_actions]`; `avail`: the same, or `None` (every action available)
pub fn log_softmax(logits: &mut [f32], avail: Option<&[u8]>, n_actions: usize) -> Result<()> {
    if n_actions == 0 || !logits.len().is_multiple_of(n_actions) {
        return Err(PpoError::Input {
            name: "logits",
            message: format!(
                "{} values are not rows of {n_actions} actions",
                logits.len()
            ),
        });
    }
    if let Some(a) = avail
        && a.len() != logits.len()
    {
        return Err(PpoError::Input {
            name: "avail",
            message: format!("{} flags for {} logits", a.len(), logits.len()),
        });
    }
    for (r, row) in logits.chunks_exact_mut(n_actions).enumerate() {
        if let Some(a) = avail {
            for (l, on) in row.iter_mut().zip(&a[r * n_actions..(r + 1) * n_actions]) {
                if *on == 0 {
                    *l = f32::NEG_INFINITY;
                }
            }
        }
        if row.iter().any(|l| l.is_nan() || *l == f32::INFINITY) {
            return Err(PpoError::Input {
                name: "logits",
                message: format!("row {r} has a NaN or infinite logit (a diverged network?)"),
            });
        }
        let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        if max == f32::NEG_INFINITY {
            return Err(PpoError::Input {
                name: "avail",
                message: format!("row {r} has no available action"),
            });
        }
        let sum: f32 = row.iter().map(|l| (l - max).exp()).sum();
        let lse = max + sum.ln();
        for l in row {
            *l -= lse;
        }
    }
    Ok(())
}

/// The action drawn by the inverse CDF at `u` in `[0, 1)`, summed in f64; `None` for a row
/// with no action of positive probability.
pub fn sample(log_probs: &[f32], u: f64) -> Option<usize> {
    let mut acc = 0.0;
    let mut pick = None;
    for (i, l) in log_probs.iter().enumerate() {
        let p = f64::from(l.exp());
        if p > 0.0 {
            acc += p;
            pick = Some(i);
            if u < acc {
                break;
            }
        }
    }
    pick
}

/// The action `mode` picks from one row of log-probabilities: drawn with a uniform from `rng`
/// (53 bits), or the greedy one. A row with no available action is an error.
pub fn choose(
    log_probs: &[f32],
    mode: crate::ActionMode,
    rng: &mut dyn rand::RngCore,
) -> Result<usize> {
    match mode {
        crate::ActionMode::Greedy => Ok(greedy(log_probs)),
        crate::ActionMode::Sample => {
            let u = (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
            sample(log_probs, u).ok_or_else(|| PpoError::Input {
                name: "avail",
                message: "an agent has no available action".into(),
            })
        }
    }
}

/// The most likely action (the lowest index among ties).
pub fn greedy(log_probs: &[f32]) -> usize {
    (0..log_probs.len())
        .max_by(|&x, &y| log_probs[x].total_cmp(&log_probs[y]).then(y.cmp(&x)))
        .unwrap_or(0)
}

/// `-sum p log p` of one row, unavailable actions counting 0.
pub fn entropy(log_probs: &[f32]) -> f32 {
    -log_probs
        .iter()
        .filter(|l| l.is_finite())
        .map(|l| l.exp() * l)
        .sum::<f32>()
}

/// The gradient with respect to the logits of `sum_r d_log_prob[r] log p_r(actions[r]) +
/// d_entropy[r] H_r`, from the log-probabilities [`log_softmax`] left:
/// `d z_j = d_log_prob (1[j = a] - p_j) - d_entropy p_j (log p_j + H)`, and 0 for unavailable
/// actions.
///
/// # Shapes
/// - `log_probs`, `d_logits`: `[rows, n_actions]`; `actions`, `d_log_prob`, `d_entropy`: `[rows]`
pub fn backward(
    log_probs: &[f32],
    actions: &[u32],
    d_log_prob: &[f32],
    d_entropy: &[f32],
    d_logits: &mut [f32],
) -> Result<()> {
    let rows = actions.len();
    if rows == 0 || !log_probs.len().is_multiple_of(rows) {
        if log_probs.is_empty() && d_logits.is_empty() && d_log_prob.is_empty() {
            return Ok(());
        }
        return Err(PpoError::Input {
            name: "log_probs",
            message: format!("{} values for {rows} actions", log_probs.len()),
        });
    }
    let n = log_probs.len() / rows;
    if n == 0 {
        return Err(PpoError::Input {
            name: "log_probs",
            message: format!("no actions for {rows} rows"),
        });
    }
    if d_logits.len() != log_probs.len() || d_log_prob.len() != rows || d_entropy.len() != rows {
        return Err(PpoError::Input {
            name: "d_logits",
            message: format!(
                "{} logit gradients, {} and {} upstream for {rows} rows of {n}",
                d_logits.len(),
                d_log_prob.len(),
                d_entropy.len()
            ),
        });
    }
    for (r, (lp, dz)) in log_probs
        .chunks_exact(n)
        .zip(d_logits.chunks_exact_mut(n))
        .enumerate()
    {
        let a = actions[r] as usize;
        if a >= n || !lp[a].is_finite() {
            return Err(PpoError::Input {
                name: "actions",
                message: format!("row {r}: action {a} is not available among {n}"),
            });
        }
        let h = entropy(lp);
        let (gl, ge) = (d_log_prob[r], d_entropy[r]);
        for (j, (l, d)) in lp.iter().zip(dz.iter_mut()).enumerate() {
            *d = if l.is_finite() {
                let p = l.exp();
                gl * (f32::from(u8::from(j == a)) - p) - ge * p * (l + h)
            } else {
                0.0
            };
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{D, Device, Tensor, Var};

    #[test]
    fn backward_matches_autograd_with_masked_actions() {
        let dev = Device::Cpu;
        let (rows, n) = (6, 5);
        let logits: Vec<f32> = (0..rows * n)
            .map(|i| ((i * 37 % 11) as f32 - 5.0) / 3.0)
            .collect();
        let avail: Vec<u8> = (0..rows * n).map(|i| u8::from(i % 3 != 1)).collect();
        let actions: Vec<u32> = (0..rows)
            .map(|r| {
                (0..n)
                    .find(|j| avail[r * n + (j + r) % n] == 1)
                    .map(|j| (j + r) % n)
                    .unwrap() as u32
            })
            .collect();
        let d_lp: Vec<f32> = (0..rows).map(|r| r as f32 - 2.5).collect();
        let d_h: Vec<f32> = (0..rows).map(|r| 0.3 * r as f32 - 0.7).collect();
        let mut lp = logits.clone();
        log_softmax(&mut lp, Some(&avail), n).unwrap();
        let mut dz = vec![0f32; rows * n];
        backward(&lp, &actions, &d_lp, &d_h, &mut dz).unwrap();

        // Autograd: -inf on the masked logits through a large negative offset that keeps
        // the graph finite, then log_softmax, gather and the entropy.
        let z = Var::from_vec(logits, (rows, n), &dev).unwrap();
        let mask = Tensor::from_vec(avail.clone(), (rows, n), &dev).unwrap();
        let off = ((mask.to_dtype(candle_core::DType::F32).unwrap() - 1.0).unwrap() * 1e4).unwrap();
        let l = candle_nn::ops::log_softmax(&(z.as_tensor() + off).unwrap(), D::Minus1).unwrap();
        let a = Tensor::from_vec(actions.clone(), (rows, 1), &dev).unwrap();
        let chosen = l.gather(&a, 1).unwrap().squeeze(1).unwrap();
        let h = (l.exp().unwrap() * &l)
            .unwrap()
            .sum(1)
            .unwrap()
            .neg()
            .unwrap();
        let loss = ((chosen * Tensor::new(d_lp.as_slice(), &dev).unwrap())
            .unwrap()
            .sum_all()
            .unwrap()
            + (h * Tensor::new(d_h.as_slice(), &dev).unwrap())
                .unwrap()
                .sum_all()
                .unwrap())
        .unwrap();
        let g = loss
            .backward()
            .unwrap()
            .get(z.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        for (i, (x, y)) in dz.iter().zip(&g).enumerate() {
            assert!((x - y).abs() < 1e-5, "logit {i}: {x} vs autograd {y}");
            if avail[i] == 0 {
                assert_eq!(*x, 0.0);
            }
        }
        // The probabilities of each row sum to 1 and masked ones are exactly 0.
        for row in lp.chunks_exact(n) {
            let s: f32 = row.iter().map(|l| l.exp()).sum();
            assert!((s - 1.0).abs() < 1e-6);
        }
    }

    #[test]
    fn bad_rows_are_errors() {
        let mut z = [0.0f32; 6];
        assert!(
            log_softmax(&mut z, Some(&[0, 0, 0, 1, 1, 1]), 3).is_err(),
            "row 0 all masked"
        );
        assert!(
            log_softmax(&mut z, None, 4).is_err(),
            "6 logits in rows of 4"
        );
        assert!(log_softmax(&mut z, Some(&[1; 5]), 3).is_err(), "5 flags");
        let mut nan = [0.0f32, f32::NAN, 1.0];
        assert!(log_softmax(&mut nan, None, 3).is_err(), "a NaN logit");
        assert!(
            backward(&[], &[0], &[1.0], &[0.0], &mut []).is_err(),
            "no actions"
        );
        let lp = [0.0f32, f32::NEG_INFINITY];
        let mut dz = [0.0f32; 2];
        assert!(
            backward(&lp, &[1], &[1.0], &[0.0], &mut dz).is_err(),
            "a masked action"
        );
        assert!(
            backward(&lp, &[2], &[1.0], &[0.0], &mut dz).is_err(),
            "no action 2"
        );
        assert_eq!(sample(&lp, 0.99), Some(0));
        assert_eq!(sample(&[f32::NEG_INFINITY; 2], 0.5), None);
    }
}
