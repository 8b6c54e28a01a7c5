//! The error type of this crate.

/// Everything that can go wrong in PPO.
#[derive(Debug, thiserror::Error)]
pub enum PpoError {
    /// A tensor argument of the wrong shape or dtype.
    #[error("`{name}`: {message}")]
    Input {
        /// Argument name.
        name: &'static str,
        /// What is wrong.
        message: String,
    },
    /// An error from candle (inside a policy or the loss).
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

/// Shorthand for results of this crate.
pub type Result<T> = std::result::Result<T, PpoError>;
