//! The head's supervisor: the [`Farm`] a training run evaluates its proposals on. It owns the
//! local worker pool ([`crate::pool`]: fork + exec of this binary's hidden `worker` subcommand,
//! or of the provisioned Python's `hdca_farm.worker` for Python-only tasks; iceoryx2 nodes are
//! created only after exec; slots reserved for workers that attach on their own) and runs the
//! dispatcher over it.
//!
//! - `mod.rs` (here): the [`Farm`] and its life: start, wait for workers, shut down.
//! - `dispatch`: one proposal's evaluation: the queue, attempts, request order, credits.
//! - `remote`: the [`Remote`] link to other hosts, and the dispatcher's view of each host.

mod dispatch;
mod remote;

pub use remote::{HostId, MAX_HOST_LOSSES, Remote, RemoteEvent, SendError, remote_job_deadline};

use std::time::{Duration, Instant};

use crate::FarmError;
use crate::options::FarmOptions;
use crate::pool::LocalPool;

/// A running farm of worker processes.
pub struct Farm {
    /// Declared before the pool, so it is dropped first: its threads hold iceoryx2 ports in the
    /// pool's namespace.
    remote: Option<Box<dyn Remote>>,
    hosts: Vec<remote::RemoteHost>,
    pool: LocalPool,
    next_job: u64,
    /// Jobs sent so far.
    pub jobs_sent: u64,
    /// Policy messages sent so far.
    pub policies_sent: u64,
    /// Requests recorded as failed evaluations (poisoned).
    pub failed_evaluations: u64,
    /// Results accepted from attached workers (external slots), counted by the supervisor: the
    /// proof that an attached worker took part, whatever the worker itself logs.
    pub attached_results: u64,
    /// Results that came from remote hosts.
    pub remote_results: u64,
    /// Remote messages dropped as stale: from a host session given up on, or for a job answered
    /// or re-queued since.
    pub stale_results: u64,
    /// Remote host sessions lost (or retired, or given up on past their deadline).
    pub hosts_lost: u64,
    /// Messages on a remote host's keys that the dispatcher dropped as bad (not a valid answer
    /// to the job they name), without blaming the host: over plain TCP anybody on the network
    /// can put on its keys.
    pub remote_dropped: u64,
    /// Bad remote messages since the last warning about them, and when that warning was
    /// written: a flood is reported once per interval, not once per message.
    remote_dropped_note: (u64, Option<Instant>),
    /// Jobs taken back from remote hosts.
    remote_requeued: u64,
    /// Attempts per request of the current proposal.
    attempts: Vec<u32>,
    /// Lost hosts per request of the current proposal (see [`MAX_HOST_LOSSES`]).
    host_losses: Vec<u32>,
    /// The policy the workers were last sent jobs for: iteration, θ's and the normalisation's
    /// bits ([`Farm::policy_version`]).
    policy_key: Option<PolicyKey>,
    /// Its version, counted from 1 (a worker's `None` matches no version).
    policy_version: u64,
    /// Called with (results in, requests) as an iteration's results arrive.
    pub progress: Option<Box<dyn FnMut(usize, usize)>>,
}

/// What identifies a round's policy: iteration, θ's bits, the normalisation's bits.
type PolicyKey = (u64, Vec<u64>, Option<(Vec<u64>, Vec<u64>)>);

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
    /// Messages on remote hosts' keys that were dropped: batches that do not decode, and
    /// messages that are not a valid answer to a job the host holds (docs/remote.md).
    pub remote_dropped: u64,
}

impl Farm {
    /// Create the run's services, start the workers and wait for each one's handshake.
    pub fn start(opts: FarmOptions) -> Result<Farm, FarmError> {
        if opts.min_ready > opts.workers + opts.external && !opts.remote_hosts {
            return Err(FarmError::Config(format!(
                "waiting for {} workers, but the farm has only {} slots",
                opts.min_ready,
                opts.workers + opts.external
            )));
        }
        let pool = LocalPool::start(opts)?;
        let opts = pool.options();
        if opts.external > 0 {
            tracing::info!(
                slots = opts.external,
                run_id = %pool.run_id(),
                "waiting for workers to attach: python -m hdca_farm.worker --run RUN_DIR (or --run {})",
                pool.run_id()
            );
        }
        Ok(Farm {
            remote: None,
            hosts: Vec::new(),
            pool,
            remote_results: 0,
            stale_results: 0,
            hosts_lost: 0,
            remote_dropped: 0,
            remote_dropped_note: (0, None),
            remote_requeued: 0,
            host_losses: Vec::new(),
            next_job: 0,
            jobs_sent: 0,
            policies_sent: 0,
            policy_key: None,
            policy_version: 0,
            failed_evaluations: 0,
            attached_results: 0,
            attempts: Vec::new(),
            progress: None,
        })
    }

    /// Block until [`FarmOptions::min_ready`] workers are ready (call it once the run's files
    /// say where to attach, or nobody can).
    pub fn wait_for_workers(&mut self) -> Result<(), FarmError> {
        let mut last_note = Instant::now();
        let want = self.pool.options().min_ready;
        while self.ready_workers() < want {
            for event in self.remote.as_mut().map_or_else(Vec::new, |r| r.poll()) {
                self.host_event(event);
            }
            if last_note.elapsed() > Duration::from_secs(10) {
                tracing::info!(ready = self.ready_workers(), want, "still waiting for workers");
                last_note = Instant::now();
            }
            let requeue = self.pool.check_children(0)?;
            debug_assert!(requeue.is_empty(), "no jobs before the first iteration");
            self.pool.pump(Duration::from_millis(100), &mut |_, _, _| Ok(()))?;
        }
        Ok(())
    }

    /// This session's worker events, as metrics.jsonl's `workers` records them.
    pub fn events(&self) -> WorkerEvents {
        let s = &self.pool.stats;
        WorkerEvents {
            attached: s.external_attached,
            left: s.external_left,
            refused: s.refused,
            ready: self.ready_workers(),
            jobs_failed_on_worker: s.jobs_failed_on_worker,
            dropped_messages: s.unattributed,
            attached_results: self.attached_results,
            remote_dropped: self.remote_dropped + self.remote.as_ref().map_or(0, |r| r.dropped()),
        }
    }

    /// Worker processes replaced after a crash, hang or bad message.
    pub fn worker_restarts(&self) -> u64 {
        self.pool.stats.worker_restarts
    }

    /// Jobs handed to another worker because theirs failed, or to another host.
    pub fn jobs_requeued(&self) -> u64 {
        self.pool.stats.jobs_requeued + self.remote_requeued
    }

    /// A [`crate::pool::Waker`] for the farm's wait: a [`Remote`] link wakes the dispatcher with it.
    pub fn waker(&mut self) -> Result<crate::pool::Waker, FarmError> {
        self.pool.waker()
    }

    /// The options the farm was built with.
    pub fn options(&self) -> &FarmOptions {
        self.pool.options()
    }

    /// Serve remote hosts too, through `remote` (built for this farm's [`Farm::run_id`]).
    pub fn attach_remote(&mut self, remote: Box<dyn Remote>) {
        self.remote = Some(remote);
    }

    /// The run's iceoryx2 namespace id.
    pub fn run_id(&self) -> &str {
        self.pool.run_id()
    }

    /// Process ids of the live workers (spawned and attached).
    pub fn worker_pids(&self) -> Vec<u32> {
        self.pool.worker_pids()
    }

    /// Workers ready for jobs now, here and on remote hosts.
    pub fn ready_workers(&self) -> usize {
        self.pool.ready_workers() + self.hosts.iter().map(|h| h.workers).sum::<usize>()
    }

    /// Stop the workers and remove every iceoryx2 resource of the run (what dropping the farm
    /// does; this only says so at the call).
    pub fn shutdown(self) {
        drop(self);
    }
}
