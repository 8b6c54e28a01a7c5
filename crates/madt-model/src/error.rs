//! The error type of this crate.

/// Everything that can go wrong building, running or loading a model.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// A configuration value out of range, or values that contradict each other.
    #[error("invalid model config: {0}")]
    InvalidConfig(String),
    /// An error from candle.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

/// Shorthand for results of this crate.
pub type Result<T> = std::result::Result<T, ModelError>;
