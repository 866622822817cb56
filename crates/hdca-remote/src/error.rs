//! What can go wrong across hosts, with Zenoh's and the local pool's errors kept as sources
//! (not flattened into strings), so a caller can tell a bad setting from a network failure from
//! a refusal. A message never repeats its source: print the chain (`{:#}` with anyhow) to see
//! both.

use std::time::Duration;

/// An error of the head's listener or of a host agent.
#[derive(Debug, thiserror::Error)]
pub enum RemoteError {
    /// A setting that cannot work (an endpoint, a certificate folder, a host name), found before
    /// anything starts.
    #[error("{0}")]
    Setting(String),
    /// A Zenoh call failed; `what` says which.
    #[error("Zenoh: {what}")]
    Zenoh {
        /// What the farm was doing.
        what: String,
        /// Zenoh's error.
        #[source]
        source: zenoh::Error,
    },
    /// No Zenoh session could be opened to the head's endpoint in time.
    #[error("cannot reach the head at {connect} within {wait:?} (or it refused this host's certificate or password)")]
    Unreachable {
        /// The endpoint.
        connect: String,
        /// How long it was tried.
        wait: Duration,
        /// Zenoh's last error.
        #[source]
        source: zenoh::Error,
    },
    /// No run, or more than one, answers at the endpoint.
    #[error("{0}")]
    NoRun(String),
    /// This host cannot serve the head's run (another protocol, task or simulator build), or
    /// the head refused or retired it; the message gives the reason.
    #[error("{0}")]
    Refused(String),
    /// The other side sent something the protocol does not allow.
    #[error("protocol error: {0}")]
    Protocol(String),
    /// A batch that does not decode.
    #[error("a batch from the head")]
    Decode(#[from] hdca_proto::DecodeError),
    /// The task cannot be named or loaded here.
    #[error("the task")]
    Task(#[from] hdca_tasks::TaskError),
    /// The local worker pool (iceoryx2, worker processes).
    #[error(transparent)]
    Farm(#[from] hdca_farm::FarmError),
    /// A thread could not be started.
    #[error("cannot start the {what} thread")]
    Thread {
        /// Which thread.
        what: &'static str,
        /// The OS's error.
        #[source]
        source: std::io::Error,
    },
}

impl RemoteError {
    /// A failed Zenoh call, named by what it was for.
    pub(crate) fn zenoh(what: impl Into<String>) -> impl FnOnce(zenoh::Error) -> RemoteError {
        let what = what.into();
        move |source| RemoteError::Zenoh { what, source }
    }
}
