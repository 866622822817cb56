//! How a farm is built ([`FarmOptions`]) and the rules its parts share (attempts per request,
//! early deaths per slot): below both the supervisor and the worker pool, so that neither has
//! to import the other for them.

use std::path::PathBuf;

use hdca_policy::PolicySpec;
use hdca_tasks::TaskRef;

/// How to build a farm.
#[derive(Clone, Debug)]
pub struct FarmOptions {
    /// Worker processes the supervisor starts (Rust for native tasks, Python for `gym:` ones).
    pub workers: usize,
    /// Slots kept for workers that attach on their own (`python -m hdca_farm.worker --run ...`).
    pub external: usize,
    /// Task every worker loads.
    pub task: TaskRef,
    /// The Python interpreter that runs Python workers.
    pub python: PathBuf,
    /// Workers (spawned plus attached) that must be ready before `start` returns.
    pub min_ready: usize,
    /// Policy shape (with the task's action bounds).
    pub spec: PolicySpec,
    /// Whether results carry observation statistics.
    pub normalize: bool,
    /// The executable to start workers from (normally this binary).
    pub exe: PathBuf,
    /// Arguments placed before the worker's own (`["worker"]`: the binary's hidden subcommand).
    /// The worker's own arguments are built from the other options ([`crate::WorkerArgs`]).
    pub worker_command: Vec<String>,
    /// Jobs queued per worker at once (2 keeps a worker busy while its last result travels).
    pub depth: usize,
    /// Remote hosts will serve this farm too ([`crate::Farm::attach_remote`]): it may have no local
    /// slot, and may wait for more workers than it has slots.
    pub remote_hosts: bool,
}

impl FarmOptions {
    /// A farm of `workers` processes for `task`, started from `exe` (the hdca-farm binary, whose
    /// hidden `worker` subcommand serves a slot), for policies of shape `spec`: no slots for
    /// attaching workers, no observation statistics, 2 jobs queued per worker. Set the other
    /// fields with struct update syntax.
    pub fn new(task: TaskRef, spec: PolicySpec, workers: usize, exe: PathBuf) -> Self {
        FarmOptions {
            workers,
            external: 0,
            task,
            python: hdca_tasks::python_exe(),
            min_ready: 0,
            spec,
            normalize: false,
            exe,
            worker_command: vec!["worker".into()],
            depth: 2,
            remote_hosts: false,
        }
    }
}

/// Attempts (workers lost while running it) after which a request is a failed evaluation.
pub const MAX_ATTEMPTS: u32 = 3;
/// Replacements dying before their handshake, in a row, that make a crash loop.
pub const MAX_EARLY_DEATHS: u32 = 3;
