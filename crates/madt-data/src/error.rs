//! The error type of this crate.

/// Everything that can be wrong with episode data. Bad data is one of these, never a panic.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DataError {
    /// An array's length does not match the episode's dimensions.
    #[error("episode field `{field}` has {got} values, expected {expected}")]
    Shape {
        /// Field name.
        field: &'static str,
        /// Values expected from the dimensions and step count.
        expected: usize,
        /// Values found.
        got: usize,
    },
    /// A value that must be finite is not (NaN or infinite reward, observation, ...).
    #[error("episode field `{field}` holds a non-finite value at index {index}")]
    NonFinite {
        /// Field name.
        field: &'static str,
        /// Flat index of the first bad value.
        index: usize,
    },
    /// A value outside its domain (an action index >= n_actions, a negative violation, ...).
    #[error("episode field `{field}` at index {index}: {reason}")]
    OutOfRange {
        /// Field name.
        field: &'static str,
        /// Flat index of the first bad value.
        index: usize,
        /// What is wrong.
        reason: String,
    },
    /// An episode must have at least one step and end flags only on its last step.
    #[error("episode structure: {0}")]
    Structure(String),
}

/// Shorthand for results of this crate.
pub type Result<T> = std::result::Result<T, DataError>;
