//! The supervisor side of the farm: forks workers (fork + exec of this binary's hidden `worker`
//! subcommand, or of the provisioned Python's `hdca_farm.worker` for Python-only tasks; iceoryx2
//! nodes are created only after exec), reserves slots for workers that attach on their own,
//! hands out jobs, collects results.
//!
//! - `mod.rs` (here): the [`Farm`] and its life: start, wait for workers, shut down.
//! - `pool`: the local worker pool: iceoryx2 slots, spawning, liveness, replacement.
//! - `inbound`: messages from workers, and who may send them (attribution by sender).
//! - `dispatch`: one proposal's evaluation: the queue, attempts, request order.
//! - `namespace`: the run's iceoryx2 namespace folder and the description attaching workers read.

mod dispatch;
mod inbound;
mod namespace;
mod pool;

use std::path::PathBuf;
use std::time::{Duration, Instant};

use hdca_policy::PolicySpec;
use hdca_proto::*;
use hdca_tasks::TaskRef;

use crate::{FarmError, send_words};
pub use namespace::sweep_stale_namespaces;
use namespace::{new_run_id, remove_namespace};
use pool::Ports;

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
        }
    }
}

/// A running farm of worker processes.
pub struct Farm {
    opts: FarmOptions,
    run_id: String,
    ports: Option<Ports>,
    next_job: u64,
    /// Jobs sent so far.
    pub jobs_sent: u64,
    /// Policy messages sent so far.
    pub policies_sent: u64,
    /// Worker processes replaced after a crash, hang or bad message.
    pub worker_restarts: u64,
    /// Jobs handed to another worker because theirs failed.
    pub jobs_requeued: u64,
    /// Requests recorded as failed evaluations (poisoned).
    pub failed_evaluations: u64,
    /// Workers that attached to an external slot.
    pub external_attached: u64,
    /// Attached workers that left (exited, were killed, or were retired for a bad message).
    pub external_left: u64,
    /// Workers refused at the handshake (wrong task, sizes or protocol).
    pub refused: u64,
    /// Jobs a worker reported as failed (an exception in its environment) and that went elsewhere.
    pub jobs_failed_on_worker: u64,
    /// Results with a non-finite return (redone elsewhere; see [`MAX_ATTEMPTS`]).
    pub nonfinite_results: u64,
    /// Results accepted from attached workers (external slots), counted by the supervisor: the
    /// proof that an attached worker took part, whatever the worker itself logs.
    pub attached_results: u64,
    /// Messages dropped because they could not be attributed to the worker holding the slot they
    /// name (sent by another process, for a slot that does not exist, or from a former occupant).
    pub unattributed: u64,
    /// Dropped messages since the last warning about them, and when that warning was written:
    /// a flood is reported once per interval, not once per message.
    unattributed_note: (u64, Option<Instant>),
    /// Attempts per request of the current proposal.
    attempts: Vec<u32>,
    /// [`task_code`] of the run's task, checked against every hello.
    task_code: u32,
    /// Iteration of the proposal being evaluated.
    current_iteration: u64,
    /// Called with (results in, requests) as an iteration's results arrive.
    pub progress: Option<Box<dyn FnMut(usize, usize)>>,
}

/// A session's worker events (metrics.jsonl `workers`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub struct WorkerEvents {
    /// Workers that attached to an external slot.
    pub attached: u64,
    /// Attached workers that left (exited, were killed, or were retired).
    pub left: u64,
    /// Workers refused at the handshake.
    pub refused: u64,
    /// Workers ready for jobs now.
    pub ready: usize,
    /// Jobs that failed on a worker (an exception in its environment) and went elsewhere.
    pub jobs_failed_on_worker: u64,
    /// Messages that no worker of the run sent (dropped).
    pub dropped_messages: u64,
    /// Results accepted from attached workers.
    pub attached_results: u64,
}

/// Attempts (workers lost while running it) after which a request is a failed evaluation.
pub const MAX_ATTEMPTS: u32 = 3;
/// Replacements dying before their handshake, in a row, that make a crash loop.
pub const MAX_EARLY_DEATHS: u32 = 3;

impl Farm {
    /// Create the run's services, start the workers and wait for each one's handshake.
    pub fn start(opts: FarmOptions) -> Result<Farm, FarmError> {
        if opts.workers + opts.external == 0 {
            return Err(FarmError::Config("a farm needs --workers or --external slots".into()));
        }
        if opts.workers > 0 && opts.task.native().is_some() {
            // The test-only fault rules the spawned Rust workers will read: refused here, with
            // the message, rather than by every worker at its start (a crash loop).
            crate::faults::from_env(crate::faults::RUST_KINDS, "a Rust worker").map_err(FarmError::Config)?;
        }
        ensure_iox_root().map_err(FarmError::Namespace)?;
        let swept = sweep_stale_namespaces();
        if swept > 0 {
            tracing::info!(swept, "removed iceoryx2 resources of dead earlier runs");
        }
        let run_id = new_run_id();
        let ns = namespace_dir(&run_id);
        std::fs::create_dir(&ns)
            .and_then(|_| std::fs::write(ns.join("owner.pid"), std::process::id().to_string()))
            .map_err(|e| FarmError::Namespace(format!("cannot create {}: {e}", ns.display())))?;
        let code = task_code(&opts.task.name());
        let mut farm = Farm {
            opts,
            run_id,
            ports: None,
            next_job: 0,
            jobs_sent: 0,
            policies_sent: 0,
            worker_restarts: 0,
            jobs_requeued: 0,
            failed_evaluations: 0,
            external_attached: 0,
            external_left: 0,
            refused: 0,
            jobs_failed_on_worker: 0,
            nonfinite_results: 0,
            attached_results: 0,
            unattributed: 0,
            unattributed_note: (0, None),
            attempts: Vec::new(),
            task_code: code,
            current_iteration: 0,
            progress: None,
        };
        farm.write_farm_file()?;
        farm.ports = Some(farm.create_ports()?);
        farm.await_hellos(Duration::from_secs(60))?;
        if farm.opts.min_ready > farm.opts.workers + farm.opts.external {
            return Err(FarmError::Config(format!(
                "waiting for {} workers, but the farm has only {} slots",
                farm.opts.min_ready,
                farm.opts.workers + farm.opts.external
            )));
        }
        if farm.opts.external > 0 {
            tracing::info!(
                slots = farm.opts.external,
                run_id = %farm.run_id,
                "waiting for workers to attach: python -m hdca_farm.worker --run RUN_DIR (or --run {})",
                farm.run_id
            );
        }
        Ok(farm)
    }

    /// Block until [`FarmOptions::min_ready`] workers are ready (call it once the run's files
    /// say where to attach, or nobody can).
    pub fn wait_for_workers(&mut self) -> Result<(), FarmError> {
        let mut last_note = Instant::now();
        while self.ready_workers() < self.opts.min_ready {
            if last_note.elapsed() > Duration::from_secs(10) {
                tracing::info!(ready = self.ready_workers(), want = self.opts.min_ready, "still waiting for workers");
                last_note = Instant::now();
            }
            let requeue = self.check_children(0)?;
            debug_assert!(requeue.is_empty(), "no jobs before the first iteration");
            self.pump(Duration::from_millis(100), &mut |_, _, _| Ok(()))?;
        }
        Ok(())
    }

    /// Slots kept for attaching workers: after the spawned ones.
    fn external_slots(&self) -> std::ops::Range<u32> {
        self.opts.workers as u32..(self.opts.workers + self.opts.external) as u32
    }

    /// This session's worker events, as metrics.jsonl's `workers` records them.
    pub fn events(&self) -> WorkerEvents {
        WorkerEvents {
            attached: self.external_attached,
            left: self.external_left,
            refused: self.refused,
            ready: self.ready_workers(),
            jobs_failed_on_worker: self.jobs_failed_on_worker,
            dropped_messages: self.unattributed,
            attached_results: self.attached_results,
        }
    }

    /// The run's iceoryx2 namespace id.
    pub fn run_id(&self) -> &str {
        &self.run_id
    }

    /// Process ids of the live workers (spawned and attached).
    pub fn worker_pids(&self) -> Vec<u32> {
        self.ports.as_ref().map_or(vec![], |p| p.slots.iter().filter_map(|s| s.pid).collect())
    }

    /// Workers ready for jobs now.
    pub fn ready_workers(&self) -> usize {
        self.ports.as_ref().map_or(0, |p| p.slots.iter().filter(|s| s.ready).count())
    }

    /// Stop the workers and remove every iceoryx2 resource of the run.
    pub fn shutdown(&mut self) {
        let Some(mut ports) = self.ports.take() else {
            // Start failed before the services existed: the namespace folder may still be there.
            remove_namespace(&self.run_id);
            return;
        };
        for s in &ports.slots {
            let h = InHeader { protocol: PROTOCOL_VERSION, kind: MSG_SHUTDOWN, ..Default::default() };
            if send_words(&s.publisher, h, &[]).is_ok() {
                let _ = s.notifier.notify();
            }
        }
        let deadline = Instant::now() + Duration::from_secs(3);
        for child in ports.slots.iter_mut().filter_map(|s| s.child.as_mut()) {
            loop {
                match child.try_wait() {
                    Ok(Some(_)) | Err(_) => break,
                    Ok(None) if Instant::now() > deadline => {
                        let _ = child.kill();
                        let _ = child.wait();
                        break;
                    }
                    Ok(None) => std::thread::sleep(Duration::from_millis(10)),
                }
            }
        }
        let _ = ports.node.try_cleanup_dead_nodes();
        drop(ports);
        remove_namespace(&self.run_id);
    }
}

impl Drop for Farm {
    fn drop(&mut self) {
        self.shutdown();
    }
}
