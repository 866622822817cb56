//! The rollout farm: a supervisor process that forks long-lived simulator processes, streams
//! them the base policy (once per version) and sparse candidate perturbations, and collects
//! their returns over iceoryx2 zero-copy shared memory. The HDCA update itself stays in the
//! supervisor (hdca-core); workers only run rollouts.
//!
//! ```text
//!  supervisor ── hdca/w0/in (policy, jobs) ──▶ worker 0 (MuJoCo model, kept)
//!      │     └── hdca/w1/in ─────────────────▶ worker 1
//!      ◀──────── hdca/results (returns, steps, obs stats) ── all workers
//! ```
//!
//! Results are placed by request index, never by arrival order, so the policies a run produces
//! do not depend on the number of workers or on scheduling.

pub mod faults;
pub mod options;
pub mod pool;
pub mod stop;
pub mod supervisor;
pub mod worker;

pub use options::{FarmOptions, MAX_ATTEMPTS, MAX_EARLY_DEATHS};
pub use pool::{Held, InFlight, LocalPool, PoolStats, sweep_stale_namespaces};
pub use supervisor::{Farm, HostId, MAX_HOST_LOSSES, Remote, RemoteEvent, SendError, WorkerEvents};
pub use worker::WorkerArgs;

use iceoryx2::prelude::*;

/// Farm failures.
#[derive(Debug, thiserror::Error)]
pub enum FarmError {
    /// Bad farm settings.
    #[error("{0}")]
    Config(String),
    /// iceoryx2 refused something (its own error is the source).
    #[error("iceoryx2: {0}")]
    Ipc(#[from] IpcError),
    /// A message was sent but no subscriber was there to get it.
    #[error("iceoryx2: a message reached no subscriber")]
    Undelivered,
    /// The run's namespace folder could not be made or is not safe to use (see
    /// [`hdca_proto::ensure_iox_root`]).
    #[error("{0}")]
    Namespace(String),
    /// /dev/shm has less room than the run's shared memory needs.
    #[error(
        "/dev/shm is too small for this run: its shared memory needs {needed} more (of {reserved} reserved), and /dev/shm has {free} free. \
         Give it more room (Docker or Podman: run with --shm-size, e.g. --shm-size=1g; Kubernetes: mount an emptyDir with \
         medium: Memory at /dev/shm), or run fewer workers or a smaller policy",
        needed = mib(*.needed), reserved = mib(*.reserved), free = mib(*.free)
    )]
    SharedMemory {
        /// Bytes the run's segments reserve.
        reserved: u64,
        /// Bytes of them not backed yet, which /dev/shm must still give.
        needed: u64,
        /// Bytes free in /dev/shm.
        free: u64,
    },
    /// A worker could not be started.
    #[error("cannot start worker: {0}")]
    Spawn(String),
    /// A worker's handshake did not match the run.
    #[error("worker handshake refused: {0}")]
    Handshake(String),
    /// A malformed message to a worker.
    #[error("protocol error: {0}")]
    Protocol(String),
    /// The task could not be loaded.
    #[error("{0}")]
    Task(String),
    /// Replacement workers keep dying before their handshake.
    #[error(
        "worker slot {slot} is in a crash loop: {deaths} replacements in a row died before reporting ready (last: {last})"
    )]
    CrashLoop {
        /// The slot.
        slot: u32,
        /// Deaths in a row.
        deaths: u32,
        /// The last failure.
        last: String,
    },
    /// SIGINT/SIGTERM.
    #[error("interrupted")]
    Interrupted,
}

/// An iceoryx2 call that failed: what the farm was doing, with iceoryx2's error as the source
/// (kept typed, so a caller can walk `source()` instead of parsing a string).
#[derive(Debug, thiserror::Error)]
#[error("{op}: {source}")]
pub struct IpcError {
    /// What the farm was doing.
    pub op: &'static str,
    /// iceoryx2's error.
    #[source]
    pub source: Box<dyn std::error::Error + Send + Sync + 'static>,
}

/// `map_err` adapter: an iceoryx2 error, with what was being done, as a [`FarmError::Ipc`].
pub(crate) fn ipc<E: std::error::Error + Send + Sync + 'static>(op: &'static str) -> impl FnOnce(E) -> FarmError {
    move |e| FarmError::Ipc(IpcError { op, source: Box::new(e) })
}

/// Loan a slice, fill it with `words`, send. Shared by worker and supervisor.
pub(crate) fn send_words<H: std::fmt::Debug + ZeroCopySend + Default + Copy>(
    publisher: &iceoryx2::port::publisher::Publisher<ipc::Service, [u64], H>,
    header: H,
    words: &[u64],
) -> Result<(), FarmError> {
    let mut sample = publisher.loan_slice_uninit(words.len()).map_err(ipc("loan a sample"))?;
    *sample.user_header_mut() = header;
    let sample = sample.write_from_slice(words);
    let delivered = sample.send().map_err(ipc("send a sample"))?;
    if delivered == 0 {
        return Err(FarmError::Undelivered);
    }
    Ok(())
}

/// Bytes as MiB for messages.
fn mib(bytes: u64) -> String {
    format!("{:.1} MiB", bytes as f64 / (1 << 20) as f64)
}
