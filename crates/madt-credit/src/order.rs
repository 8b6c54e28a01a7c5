//! [`AgentOrder`]: the priority order `p1..pN` in which agents act within a step.

use crate::{CreditError, Result};

/// A permutation of the agents `0..N`: position `k` holds the agent that acts `k`-th.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct AgentOrder(Vec<usize>);

impl AgentOrder {
    /// Agents in id order (the fixed order of the no-APM ablation).
    pub fn identity(n: usize) -> Self {
        Self((0..n).collect())
    }

    /// An order from an explicit permutation.
    pub fn from_permutation(order: Vec<usize>) -> Result<Self> {
        let n = order.len();
        let mut seen = vec![false; n];
        for &a in &order {
            if a >= n || std::mem::replace(&mut seen[a], true) {
                return Err(CreditError::NotAPermutation { n, order });
            }
        }
        Ok(Self(order))
    }

    /// The APM ranking: agents by contribution `c^n` descending, ties broken by agent id.
    pub fn by_contribution(contributions: &[f32]) -> Result<Self> {
        if let Some((agent, &value)) = contributions
            .iter()
            .enumerate()
            .find(|(_, c)| !c.is_finite())
        {
            return Err(CreditError::NonFinite { agent, value });
        }
        let mut order: Vec<usize> = (0..contributions.len()).collect();
        // A stable sort keeps equal scores in id order.
        order.sort_by(|&a, &b| contributions[b].total_cmp(&contributions[a]));
        Ok(Self(order))
    }

    /// Number of agents.
    pub fn len(&self) -> usize {
        self.0.len()
    }

    /// Whether there are no agents.
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    /// The agents in acting order.
    pub fn as_slice(&self) -> &[usize] {
        &self.0
    }

    /// Position at which `agent` acts.
    pub fn position_of(&self, agent: usize) -> Option<usize> {
        self.0.iter().position(|&a| a == agent)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn ranks_descending_with_stable_ties() {
        let o = AgentOrder::by_contribution(&[0.5, 2.0, 0.5, -1.0]).unwrap();
        assert_eq!(o.as_slice(), &[1, 0, 2, 3]);
        assert_eq!(o.position_of(3), Some(3));
        assert!(AgentOrder::by_contribution(&[0.0, f32::NAN]).is_err());
    }

    #[test]
    fn rejects_non_permutations() {
        assert!(AgentOrder::from_permutation(vec![0, 0]).is_err());
        assert!(AgentOrder::from_permutation(vec![0, 2]).is_err());
        assert_eq!(
            AgentOrder::from_permutation(vec![1, 0]).unwrap().as_slice(),
            &[1, 0]
        );
    }

    proptest! {
        #[test]
        fn ranking_is_a_permutation_sorted_by_score(scores in prop::collection::vec(-10.0f32..10.0, 0..12)) {
            let o = AgentOrder::by_contribution(&scores).unwrap();
            prop_assert!(AgentOrder::from_permutation(o.as_slice().to_vec()).is_ok());
            for w in o.as_slice().windows(2) {
                let (a, b) = (w[0], w[1]);
                prop_assert!(scores[a] > scores[b] || (scores[a] == scores[b] && a < b));
            }
        }
    }
}
