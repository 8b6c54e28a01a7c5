//! The error type of this crate.

/// Everything that can go wrong in `madt-safety`. Bad input is always one of these, never a panic.
#[derive(Debug, thiserror::Error)]
pub enum SafetyError {
    /// A [`SafetySpec`](crate::SafetySpec) needs at least one safety kind.
    #[error("a safety spec needs at least one safety kind")]
    EmptySpec,
    /// Two kinds share a name, so a name would not identify a kind.
    #[error("safety kind `{0}` is listed twice")]
    DuplicateKind(String),
    /// No kind of the spec has this name.
    #[error("no safety kind is called `{0}`")]
    UnknownKind(String),
    /// A kind has an empty name.
    #[error("safety kind {index} has an empty name")]
    EmptyName {
        /// Position of the kind in the spec.
        index: usize,
    },
    /// A limit `V_s` must be finite and strictly positive (it is also the normaliser of STG).
    #[error("the limit of safety kind `{kind}` must be finite and > 0, got {limit}")]
    InvalidLimit {
        /// Name of the kind.
        kind: String,
        /// The rejected limit.
        limit: f32,
    },
    /// A per-step violation must be finite and non-negative.
    #[error(
        "the violation of safety kind `{kind}` at step {step} is {value}; violations must be finite and >= 0"
    )]
    InvalidViolation {
        /// Name of the kind.
        kind: String,
        /// Step of the trajectory (or of the online episode) where it occurred.
        step: usize,
        /// The rejected value.
        value: f32,
    },
    /// A violation vector (or a flat `[T, S]` trajectory) has the wrong length.
    #[error("expected {expected} violation values ({kinds} safety kinds per step), got {got}")]
    WrongLength {
        /// Number of values expected.
        expected: usize,
        /// Number of safety kinds of the spec.
        kinds: usize,
        /// Number of values given.
        got: usize,
    },
    /// A tensor argument of the penalty loss has the wrong shape.
    #[error("penalty input `{name}` has shape {got:?}, expected {expected}")]
    Shape {
        /// Argument name.
        name: &'static str,
        /// Its shape.
        got: Vec<usize>,
        /// What was expected, in words.
        expected: String,
    },
    /// A multiplier setting or a measured cost that makes no sense (negative rate, NaN cost, ...).
    #[error("lagrange multiplier: {0}")]
    InvalidMultiplier(String),
    /// An error from candle while building the penalty.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

/// Shorthand for results of this crate.
pub type Result<T> = std::result::Result<T, SafetyError>;
