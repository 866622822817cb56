//! The one error type that means "the user gave us something wrong" (exit code 2).

/// An error in what the user gave us: a flag, a config file, a policy file, a run directory.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct UserError(pub String);
