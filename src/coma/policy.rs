//! COMA's stochastic policy over the available actions (pymarl's `BasicMAC` with
//! `agent_output_type = "pi_logits"` and `mask_before_softmax`): the softmax of the agent's
//! logits over its available actions, mixed with the uniform distribution over them,
//!
//! `pi(u) = (1 - epsilon) softmax(logits | avail)(u) + epsilon / |avail|`,
//!
//! the same in acting and in the policy gradient, and the gradients with respect to the
//! logits of `log pi(u)`, `(1 - epsilon) p(u) / pi(u) (1[u = k] - p(k))` with `p` the softmax
//! alone, and of the entropy `H(pi)`, `-(1 - epsilon) p(k) (log pi(k) - sum_j p(j) log pi(j))`.

use rand::Rng;

/// Each row's softmax over its available actions into `soft` and the policy into `pi`, from
/// `logits` `[rows, A]` and `avail` `[rows, A]` (0 on unavailable actions, and on every action
/// of a row with none available).
pub(crate) fn policy(
    logits: &[f32],
    avail: &[u8],
    a: usize,
    epsilon: f64,
    soft: &mut Vec<f32>,
    pi: &mut Vec<f32>,
) {
    soft.clear();
    pi.clear();
    for (row, mask) in logits.chunks_exact(a).zip(avail.chunks_exact(a)) {
        let open = mask.iter().filter(|m| **m != 0).count();
        let max = (row.iter().zip(mask))
            .filter(|(_, m)| **m != 0)
            .map(|(l, _)| *l)
            .fold(f32::NEG_INFINITY, f32::max);
        let at = soft.len();
        let mut sum = 0f64;
        for (&l, &m) in row.iter().zip(mask) {
            let e = if m != 0 {
                f64::from(l - max).exp()
            } else {
                0.0
            };
            sum += e;
            soft.push(e as f32);
        }
        let uniform = if open > 0 { epsilon / open as f64 } else { 0.0 };
        for (s, &m) in soft[at..].iter_mut().zip(mask) {
            let p = if sum > 0.0 { f64::from(*s) / sum } else { 0.0 };
            *s = p as f32;
            pi.push(if m != 0 {
                ((1.0 - epsilon) * p + uniform) as f32
            } else {
                0.0
            });
        }
    }
}

/// An action drawn from the distribution `pi` `[A]` (action 0 where it is all zeros: an
/// agent with no action available).
pub(crate) fn sample(pi: &[f32], rng: &mut impl Rng) -> u32 {
    let total: f64 = pi.iter().map(|p| f64::from(*p)).sum();
    if total <= 0.0 {
        return 0;
    }
    let mut u = rng.random::<f64>() * total;
    let mut last = 0;
    for (k, &p) in pi.iter().enumerate() {
        if p > 0.0 {
            last = k;
            u -= f64::from(p);
            if u < 0.0 {
                return k as u32;
            }
        }
    }
    // Round-off left `u` a hair above 0: the last action of any probability.
    last as u32
}

/// Adds `scale * d log pi(u) / d logits` of one row to `d_logits` `[A]`, from the row's
/// softmax `soft` and policy `pi` ([`policy`]'s).
pub(crate) fn add_d_log_prob(
    soft: &[f32],
    pi: &[f32],
    u: usize,
    epsilon: f64,
    scale: f64,
    d_logits: &mut [f32],
) {
    if pi[u] <= 0.0 {
        return;
    }
    let c = scale * (1.0 - epsilon) * f64::from(soft[u]) / f64::from(pi[u]);
    for (k, (d, &p)) in d_logits.iter_mut().zip(soft).enumerate() {
        let indicator = if k == u { 1.0 } else { 0.0 };
        *d += (c * (indicator - f64::from(p))) as f32;
    }
}

/// The entropy of one row's policy `pi`, nats.
pub(crate) fn entropy(pi: &[f32]) -> f64 {
    -(pi.iter().filter(|p| **p > 0.0))
        .map(|p| f64::from(*p) * f64::from(*p).ln())
        .sum::<f64>()
}

/// Adds `scale * d H(pi) / d logits` of one row to `d_logits` `[A]`, from the row's softmax
/// `soft` and policy `pi` ([`policy`]'s).
pub(crate) fn add_d_entropy(
    soft: &[f32],
    pi: &[f32],
    epsilon: f64,
    scale: f64,
    d_logits: &mut [f32],
) {
    let log_pi = |k: usize| {
        if pi[k] > 0.0 {
            f64::from(pi[k]).ln()
        } else {
            0.0
        }
    };
    let mean: f64 = (0..pi.len()).map(|k| f64::from(soft[k]) * log_pi(k)).sum();
    for (k, d) in d_logits.iter_mut().enumerate() {
        *d -= (scale * (1.0 - epsilon) * f64::from(soft[k]) * (log_pi(k) - mean)) as f32;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// Hand-computed: logits (0, ln 3, -, 0) with action 2 unavailable give the softmax
    /// (1/5, 3/5, 0, 1/5); with epsilon 0.3, pi = 0.7 p + 0.1 = (0.24, 0.52, 0, 0.24).
    #[test]
    fn the_policy_is_the_masked_softmax_mixed_with_the_uniform() {
        let logits = [0.0, 3f32.ln(), 9.0, 0.0];
        let (mut soft, mut pi) = (Vec::new(), Vec::new());
        policy(&logits, &[1, 1, 0, 1], 4, 0.3, &mut soft, &mut pi);
        for (got, want) in soft.iter().zip([0.2, 0.6, 0.0, 0.2]) {
            assert!((got - want).abs() < 1e-6, "{soft:?}");
        }
        for (got, want) in pi.iter().zip([0.24, 0.52, 0.0, 0.24]) {
            assert!((got - want).abs() < 1e-6, "{pi:?}");
        }
        policy(&logits, &[0, 0, 0, 0], 4, 0.3, &mut soft, &mut pi);
        assert_eq!(pi, [0.0; 4]);
        let mut rng = rand_chacha::ChaCha12Rng::seed_from_u64(1);
        assert_eq!(sample(&pi, &mut rng), 0);
    }

    /// The draws follow `pi`: 0.24, 0.52, 0, 0.24 of 10,000 within 5 standard deviations.
    #[test]
    fn draws_follow_the_policy_and_never_pick_an_unavailable_action() {
        let pi = [0.24f32, 0.52, 0.0, 0.24];
        let mut rng = rand_chacha::ChaCha12Rng::seed_from_u64(7);
        let mut counts = [0usize; 4];
        for _ in 0..10_000 {
            counts[sample(&pi, &mut rng) as usize] += 1;
        }
        assert_eq!(counts[2], 0);
        for (k, p) in [(0, 0.24f64), (1, 0.52), (3, 0.24)] {
            let sd = (10_000.0 * p * (1.0 - p)).sqrt();
            let off = (counts[k] as f64 - 10_000.0 * p).abs();
            assert!(off < 5.0 * sd, "{counts:?}");
        }
    }

    /// The entropy's gradient against central differences of the entropy computed in f64 (the
    /// same bound as the log-probability's below).
    #[test]
    fn the_entropy_gradient_matches_finite_differences() {
        let logits = [0.3f32, -1.2, 0.8, 2.0, -0.4];
        let avail = [1u8, 0, 1, 1, 1];
        let eps = 0.3;
        let h = |l: &[f64]| {
            let open: Vec<usize> = (0..5).filter(|&k| avail[k] != 0).collect();
            let z: f64 = open.iter().map(|&k| l[k].exp()).sum();
            let pi = |k: usize| (1.0 - eps) * l[k].exp() / z + eps / open.len() as f64;
            -open.iter().map(|&k| pi(k) * pi(k).ln()).sum::<f64>()
        };
        let (mut soft, mut pi) = (Vec::new(), Vec::new());
        policy(&logits, &avail, 5, eps, &mut soft, &mut pi);
        let l64: Vec<f64> = logits.iter().map(|x| f64::from(*x)).collect();
        assert!((entropy(&pi) - h(&l64)).abs() < 1e-6);
        let mut d = vec![0f32; 5];
        add_d_entropy(&soft, &pi, eps, 1.0, &mut d);
        assert_eq!(d[1], 0.0);
        for k in 0..5 {
            let step = 1e-3;
            let mut l = l64.clone();
            l[k] += step;
            let up = h(&l);
            l[k] -= 2.0 * step;
            let fd = (up - h(&l)) / (2.0 * step);
            assert!((f64::from(d[k]) - fd).abs() < 1e-4, "k {k}: {d:?} vs {fd}");
        }
    }

    /// The gradient of `log pi(u)` against central differences of the policy computed in f64
    /// (the f32 policy's round-off, ~1e-7, over a step of 1e-3 bounds the difference by ~1e-4).
    #[test]
    fn the_log_prob_gradient_matches_finite_differences() {
        let logits = [0.3f32, -1.2, 0.8, 2.0, -0.4];
        let avail = [1u8, 1, 0, 1, 1];
        let eps = 0.2;
        let log_pi = |l: &[f64], u: usize| {
            let open: Vec<usize> = (0..5).filter(|&k| avail[k] != 0).collect();
            let z: f64 = open.iter().map(|&k| l[k].exp()).sum();
            ((1.0 - eps) * l[u].exp() / z + eps / open.len() as f64).ln()
        };
        let (mut soft, mut pi) = (Vec::new(), Vec::new());
        policy(&logits, &avail, 5, eps, &mut soft, &mut pi);
        for u in [0, 3, 4] {
            let mut d = vec![0f32; 5];
            add_d_log_prob(&soft, &pi, u, eps, 1.0, &mut d);
            assert_eq!(d[2], 0.0);
            for k in 0..5 {
                let h = 1e-3;
                let mut l: Vec<f64> = logits.iter().map(|x| f64::from(*x)).collect();
                l[k] += h;
                let up = log_pi(&l, u);
                l[k] -= 2.0 * h;
                let fd = (up - log_pi(&l, u)) / (2.0 * h);
                assert!(
                    (f64::from(d[k]) - fd).abs() < 1e-4,
                    "u {u} k {k}: {d:?} vs {fd}"
                );
            }
        }
    }
}
