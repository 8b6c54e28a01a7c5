//! The error type of this crate.

use std::path::PathBuf;

/// Everything that can be wrong with episode data. Bad data is one of these, never a panic.
#[derive(Debug, thiserror::Error)]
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
    /// A dataset file is missing, unreadable, malformed or inconsistent.
    #[error("{}: {field}: {reason}", file.display())]
    Corrupt {
        /// The file.
        file: PathBuf,
        /// The field (tensor, manifest key, checksum) at fault.
        field: String,
        /// What is wrong.
        reason: String,
    },
    /// A file-system operation failed.
    #[error("{}: {source}", path.display())]
    Io {
        /// The path.
        path: PathBuf,
        /// The error.
        #[source]
        source: std::io::Error,
    },
    /// A sampler or writer setting that cannot work (zero context, empty dataset, ...).
    #[error("invalid setting: {0}")]
    InvalidConfig(String),
    /// The behaviour policy could not act.
    #[error("behaviour policy: {0}")]
    Policy(String),
    /// An environment error while recording.
    #[error(transparent)]
    Env(#[from] madt_envs::EnvError),
    /// A safety-arithmetic error while relabelling.
    #[error(transparent)]
    Safety(#[from] madt_safety::SafetyError),
}

impl DataError {
    pub(crate) fn corrupt(
        file: &std::path::Path,
        field: impl Into<String>,
        reason: impl Into<String>,
    ) -> Self {
        DataError::Corrupt {
            file: file.to_path_buf(),
            field: field.into(),
            reason: reason.into(),
        }
    }

    pub(crate) fn io(path: &std::path::Path, source: std::io::Error) -> Self {
        DataError::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}

/// Shorthand for results of this crate.
pub type Result<T> = std::result::Result<T, DataError>;
