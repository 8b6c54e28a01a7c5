//! The error type of this crate.

/// Everything an environment can refuse. Bad input is one of these, never a panic.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EnvError {
    /// An agent's action is not in its action space or not available under its mask.
    #[error("agent {agent}: action {action} is not allowed ({reason})")]
    InvalidAction {
        /// Agent index.
        agent: usize,
        /// The action, as given (a discrete index, or a continuous value).
        action: String,
        /// Why it is refused.
        reason: String,
    },
    /// The action slice does not hold one action per agent (or `sum(action_dims)` values).
    #[error("expected {expected} action values, got {got}")]
    WrongActionCount {
        /// Values expected.
        expected: usize,
        /// Values given.
        got: usize,
    },
    /// Discrete actions given to a continuous environment, or the other way round.
    #[error("this environment takes {expected} actions")]
    WrongActionKind {
        /// "discrete" or "continuous".
        expected: &'static str,
    },
    /// A caller-owned buffer was built for another spec.
    #[error("buffer `{name}` has length {got}, the spec needs {expected}")]
    BufferShape {
        /// Field name.
        name: &'static str,
        /// Length the spec needs.
        expected: usize,
        /// Length found.
        got: usize,
    },
    /// [`VecEnv::restore`](crate::VecEnv::restore) could not bring environment `env` back to
    /// its recorded state.
    #[error("environment {env} of the batch cannot be restored: {message}")]
    Replay {
        /// The environment's index in the batch.
        env: usize,
        /// What went wrong.
        message: String,
    },
    /// `step` was called before `reset`, or after the episode ended.
    #[error("the episode is over (or was never started): call reset first")]
    NeedsReset,
    /// An environment id this crate does not know.
    #[error("unknown environment `{id}`; known: {known}")]
    UnknownEnv {
        /// The id asked for.
        id: String,
        /// The ids available, comma-separated.
        known: String,
    },
    /// A spec that contradicts itself (no agents, zero-sized spaces, ...).
    #[error("invalid environment spec: {0}")]
    InvalidSpec(String),
    /// Multi-agent MuJoCo is not built in or not installed (the message says how to fix it).
    #[error("multi-agent MuJoCo unavailable: {0}")]
    MujocoUnavailable(String),
    /// An initial state of the wrong size, or not finite.
    #[error("invalid initial state: {0}")]
    InvalidInitialState(String),
    /// MuJoCo refused a model or failed to allocate its data.
    #[error("MuJoCo: {0}")]
    Physics(String),
    /// A `VecEnv` needs at least one environment, all with the same spec.
    #[error("invalid VecEnv: {0}")]
    InvalidVecEnv(String),
}

/// Shorthand for results of this crate.
pub type Result<T> = std::result::Result<T, EnvError>;
