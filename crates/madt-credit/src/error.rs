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
    /// A vector with one value per agent has the wrong length.
    #[error("expected {expected} values (one per agent), got {got}")]
    WrongLength {
        /// Agents.
        expected: usize,
        /// Values given.
        got: usize,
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

/// A tensor argument of the wrong shape, or a bad setting.
#[derive(Debug, thiserror::Error)]
pub enum ApmError {
    /// Shapes that do not fit together.
    #[error("`{name}`: {message}")]
    Input {
        /// Argument name.
        name: &'static str,
        /// What is wrong.
        message: String,
    },
    /// An error from candle.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

/// Shorthand for results of this crate.
pub type Result<T> = std::result::Result<T, CreditError>;
