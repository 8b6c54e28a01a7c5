//! Generalised advantage estimation, with terminated and truncated episodes told apart.

use crate::{PpoError, Result};

/// One environment's rollout segment, time-major, for [`gae`].
#[derive(Debug, Clone, Copy)]
pub struct Segment<'a> {
    /// `r_t` (team reward, or cost for the cost critic).
    pub rewards: &'a [f32],
    /// `V(s_t)`.
    pub values: &'a [f32],
    /// `V(s_{t+1})`: the value of the next state, or of the final state when step `t`
    /// truncated its episode (bootstrapping), or of the state after the segment.
    pub next_values: &'a [f32],
    /// Step `t` ended its episode by the task's rules: no bootstrap.
    pub terminated: &'a [bool],
    /// Step `t` ended its episode by the step limit: bootstrap from `next_values[t]`.
    pub truncated: &'a [bool],
}

/// `GAE(gamma, lambda)`: writes advantages and returns (`A_t + V(s_t)`, the critic's target).
///
/// `delta_t = r_t + gamma (1 - terminated_t) V(s_{t+1}) - V(s_t)` and
/// `A_t = delta_t + gamma lambda (1 - done_t) A_{t+1}` with `done = terminated or truncated`,
/// so a truncated episode is bootstrapped from its final state and never leaks into the next.
pub fn gae(
    s: &Segment<'_>,
    gamma: f32,
    lambda: f32,
    advantages: &mut [f32],
    returns: &mut [f32],
) -> Result<()> {
    let t = s.rewards.len();
    for (name, len) in [
        ("values", s.values.len()),
        ("next_values", s.next_values.len()),
        ("terminated", s.terminated.len()),
        ("truncated", s.truncated.len()),
        ("advantages", advantages.len()),
        ("returns", returns.len()),
    ] {
        if len != t {
            return Err(PpoError::Input {
                name,
                message: format!("{len} entries, rewards has {t}"),
            });
        }
    }
    if !(0.0..=1.0).contains(&gamma) || !(0.0..=1.0).contains(&lambda) {
        return Err(PpoError::Input {
            name: "gamma",
            message: format!("gamma {gamma} and lambda {lambda} must lie in [0, 1]"),
        });
    }
    let mut next = 0.0f32;
    for i in (0..t).rev() {
        let bootstrap = if s.terminated[i] {
            0.0
        } else {
            s.next_values[i]
        };
        let delta = s.rewards[i] + gamma * bootstrap - s.values[i];
        let carry = if s.terminated[i] || s.truncated[i] {
            0.0
        } else {
            next
        };
        next = delta + gamma * lambda * carry;
        advantages[i] = next;
        returns[i] = next + s.values[i];
    }
    Ok(())
}

/// Normalises advantages to mean 0 and standard deviation 1 (in place).
pub fn normalise(advantages: &mut [f32]) {
    normalise_across(advantages, &crate::Alone);
}

/// [`normalise`] with the mean and standard deviation of the whole batch that `advantages`
/// is this process's share of.
pub fn normalise_across(advantages: &mut [f32], across: &dyn crate::Collective) {
    let mut sums = [
        advantages.len() as f64,
        advantages.iter().map(|a| f64::from(*a)).sum::<f64>(),
    ];
    across.sum(&mut sums);
    let n = sums[0].max(1.0);
    let mean = sums[1] / n;
    let mut squares = [advantages
        .iter()
        .map(|a| (f64::from(*a) - mean).powi(2))
        .sum::<f64>()];
    across.sum(&mut squares);
    let var = squares[0] / n;
    let std = var.sqrt().max(1e-8);
    for a in advantages {
        *a = ((f64::from(*a) - mean) / std) as f32;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_computed_with_truncation_and_termination() {
        // Episode 1: steps 0, 1 (truncated at 1, final state value 5); episode 2: steps 2, 3
        // (terminated at 3).
        let s = Segment {
            rewards: &[1.0, 2.0, 3.0, 4.0],
            values: &[0.5, 1.0, 1.5, 2.0],
            next_values: &[1.0, 5.0, 2.0, 9.0],
            terminated: &[false, false, false, true],
            truncated: &[false, true, false, false],
        };
        let (g, l) = (0.9f32, 0.8f32);
        let (mut a, mut r) = ([0.0; 4], [0.0; 4]);
        gae(&s, g, l, &mut a, &mut r).unwrap();
        let d3 = 4.0 - 2.0; // terminated: no bootstrap
        let d2 = 3.0 + g * 2.0 - 1.5;
        let d1 = 2.0 + g * 5.0 - 1.0; // truncated: bootstrap from the final state
        let d0 = 1.0 + g * 1.0 - 0.5;
        let expected = [d0 + g * l * d1, d1, d2 + g * l * d3, d3];
        for i in 0..4 {
            assert!(
                (a[i] - expected[i]).abs() < 1e-6,
                "step {i}: {} vs {}",
                a[i],
                expected[i]
            );
            assert!((r[i] - (expected[i] + s.values[i])).abs() < 1e-6);
        }
    }

    #[test]
    fn rejects_mismatched_lengths_and_bad_discounts() {
        let s = Segment {
            rewards: &[1.0],
            values: &[],
            next_values: &[0.0],
            terminated: &[false],
            truncated: &[false],
        };
        assert!(gae(&s, 0.9, 0.9, &mut [0.0], &mut [0.0]).is_err());
        let s = Segment {
            rewards: &[1.0],
            values: &[0.0],
            next_values: &[0.0],
            terminated: &[false],
            truncated: &[false],
        };
        assert!(gae(&s, 1.5, 0.9, &mut [0.0], &mut [0.0]).is_err());
    }

    #[test]
    fn normalisation() {
        let mut a = [1.0, 2.0, 3.0, 4.0];
        normalise(&mut a);
        let mean: f32 = a.iter().sum::<f32>() / 4.0;
        let var: f32 = a.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / 4.0;
        assert!(mean.abs() < 1e-6 && (var - 1.0).abs() < 1e-5);
    }
}
