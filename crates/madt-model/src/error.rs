//! The error type of this crate.

/// Everything that can go wrong building, running or loading a model.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// A configuration value out of range, or values that contradict each other.
    #[error("invalid model config: {0}")]
    InvalidConfig(String),
    /// A checkpoint that does not fit the model: a missing, extra or mis-shaped tensor, or an
    /// unreadable file.
    #[error("checkpoint {}: {what}", path.display())]
    Checkpoint {
        /// The checkpoint file or directory.
        path: std::path::PathBuf,
        /// What is wrong (names the tensor).
        what: String,
    },
    /// A batch tensor of the wrong shape or dtype.
    #[error("input `{name}`: {message}")]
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
pub type Result<T> = std::result::Result<T, ModelError>;
