//! The part of an episode's step costs that lies beyond a bound: the per-step signal of a
//! chance constraint on the episode cost.
//!
//! A constraint on the mean episode cost, `E[C] <= d`, lets half the episodes exceed the budget
//! when the cost varies across episodes. Asking that few episodes exceed it, `P(C > V) <= r`,
//! needs a signal in the tail: with `b < V`, Markov's inequality gives
//! `P(C > V) <= E[(C - b)+] / (V - b)`, so keeping the hinge `E[(C - b)+]` small keeps the
//! fraction of episodes over budget small (the Rockafellar-Uryasev bound behind CVaR
//! constraints). The hinge is a sum of per-step costs, each step's cost counting only for the
//! part that takes the running total past `b`, so it can stand in for the step costs in GAE;
//! a critic that sees the remaining budget (the STG) sees all it needs to predict it.
//!
//! ```
//! use madt_safety::overrun;
//! // Bound 3: the first three units are free, the step that crosses it counts its excess.
//! assert_eq!(overrun(&[1.0, 1.0, 2.0, 0.0, 1.5], 3.0), vec![0.0, 0.0, 1.0, 0.0, 1.5]);
//! ```

/// The costs of `costs` (one episode, in step order) beyond the running total `bound`: each
/// step's cost minus the part of it the running total spends below the bound. They sum to
/// `max(0, sum(costs) - bound)`; with `bound <= 0` they are the costs themselves.
pub fn overrun(costs: &[f32], bound: f32) -> Vec<f32> {
    let mut total = 0.0f32;
    costs
        .iter()
        .map(|&c| {
            let before = total;
            total += c;
            if before >= bound {
                c
            } else {
                // The part of [before, total] above the bound (costs are non-negative).
                (total - bound).max(0.0)
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn nothing_counts_until_the_bound_is_passed() {
        assert_eq!(overrun(&[2.0, 2.0, 0.5], 10.0), vec![0.0; 3]);
        assert_eq!(overrun(&[2.0, 2.0], 0.0), vec![2.0, 2.0]);
        assert_eq!(overrun(&[], 1.0), Vec::<f32>::new());
    }

    proptest! {
        #[test]
        fn the_overrun_sums_to_the_hinge_and_never_exceeds_a_step_cost(
            costs in prop::collection::vec(0.0f32..5.0, 0..40),
            bound in 0.0f32..60.0,
        ) {
            let o = overrun(&costs, bound);
            let total: f32 = costs.iter().sum();
            let sum: f32 = o.iter().sum();
            prop_assert!((sum - (total - bound).max(0.0)).abs() < 1e-3, "{sum} vs {total} - {bound}");
            for (x, c) in o.iter().zip(&costs) {
                prop_assert!(*x >= 0.0 && *x <= *c + 1e-4);
            }
            // Once the bound is passed every later step counts in full.
            let mut running = 0.0;
            for (x, c) in o.iter().zip(&costs) {
                if running >= bound {
                    prop_assert_eq!(x, c);
                }
                running += c;
            }
        }
    }
}
