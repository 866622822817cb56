//! Errors of the optimizer core.

use crate::report::StopReason;

/// Errors of the optimizer core.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum CoreError {
    /// A hyperparameter is out of range.
    #[error("invalid hyperparameter `{key}`: {why}")]
    Config {
        /// The offending key (as in the config file).
        key: &'static str,
        /// What is wrong with it.
        why: String,
    },
    /// `tell` got results that do not answer the pending proposal.
    #[error("bad results for iteration {iteration}: {why}")]
    BadResults {
        /// Iteration whose proposal was being answered.
        iteration: u64,
        /// What is wrong.
        why: String,
    },
    /// `tell` was called with no proposal outstanding.
    #[error("tell() called with no outstanding proposal (call ask() first)")]
    NoProposal,
    /// The run has met its termination rule.
    #[error("the optimizer has stopped: {0}")]
    Stopped(StopReason),
    /// A restored state does not fit.
    #[error("incompatible optimizer state: {0}")]
    State(String),
}
