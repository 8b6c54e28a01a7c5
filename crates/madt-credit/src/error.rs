//! The error type of this crate.

/// Everything that can be wrong with credit inputs.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CreditError {
    /// An order must hold every agent `0..N` exactly once.
    #[error("not a permutation of 0..{n}: {order:?}")]
    NotAPermutation {
        /// Number of agents.
        n: usize,
        /// The rejected order.
        order: Vec<usize>,
    },
    /// A contribution score is NaN or infinite.
    #[error("the contribution of agent {agent} is not finite ({value})")]
    NonFinite {
        /// Agent index.
        agent: usize,
        /// The rejected value.
        value: f32,
    },
}

/// Shorthand for results of this crate.
pub type Result<T> = std::result::Result<T, CreditError>;
