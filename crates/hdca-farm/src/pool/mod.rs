//! The local worker pool: one iceoryx2 inbox per slot, the processes in them (spawned, or
//! attached on their own), their liveness, and their replacement. The head's supervisor
//! ([`crate::Farm`]) and a host agent (hdca-remote) each own one; what runs on the slots is
//! decided by their dispatchers, not here.
//!
//! - `mod.rs` (here): the pool, its slots, spawning, liveness, replacement.
//! - `inbound`: messages from workers, and who may send them (attribution by sender).
//! - `namespace`: the run's iceoryx2 namespace folder and the description attaching workers read.

mod inbound;
mod namespace;

pub use inbound::OnResult;

use std::os::unix::process::CommandExt;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use hdca_proto::*;
use hdca_tasks::TaskRef;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::{BackpressureAction, BackpressureInfo};
use iceoryx2::prelude::*;
use iceoryx2_bb_posix::socket_pair::StreamingSocket;

use namespace::{Namespace, new_run_id};
pub use namespace::{reset_doc, sweep_stale_namespaces};

use crate::ipc;
use crate::options::{FarmOptions, MAX_EARLY_DEATHS};
use crate::{FarmError, WorkerArgs, send_words};

/// A job a worker holds: the job's id (unique in the run) and the request it evaluates.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct InFlight {
    /// The job's id.
    pub job: u64,
    /// The request of the iteration it evaluates.
    pub request: usize,
}

/// A request taken back from a worker, and whether it was the one running there (that counts
/// as an attempt) rather than only queued behind it. Ordered by request first: re-queued work
/// goes back in request order.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub struct Held {
    /// The request.
    pub request: usize,
    /// Whether the worker was running it (an attempt), not only holding it in its queue.
    pub was_running: bool,
    /// The job that carried it.
    pub job: u64,
}

pub(crate) type InboxPublisher = Publisher<ipc::Service, [u64], InHeader>;

pub(crate) struct Slot {
    pub(crate) id: u32,
    /// The process, when the supervisor started it; None for a slot kept for attaching workers.
    pub(crate) child: Option<Child>,
    /// Process id of the worker in the slot: the child's, or for an attaching worker the one its
    /// hello claimed, once iceoryx2's record of the sender agreed with it.
    pub(crate) pid: Option<u32>,
    /// That process's start time ([`proc_start_time`]), so a recycled pid is never signalled.
    pub(crate) start_time: Option<u64>,
    pub(crate) publisher: InboxPublisher,
    /// The inbox service, to ask iceoryx2 which process holds its one subscriber: an external
    /// slot goes to that process, not to whoever says hello for it.
    pub(crate) inbox: iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, [u64], InHeader>,
    pub(crate) notifier: Notifier<ipc::Service>,
    pub(crate) version: Option<u64>,
    /// The jobs this worker holds, in dispatch order (the first is the one running).
    pub(crate) in_flight: Vec<InFlight>,
    pub(crate) ready: bool,
    /// When this worker last made progress (got work while idle, or answered a job).
    pub(crate) last_progress: Instant,
    /// Replacements of this slot that died before their handshake, in a row.
    pub(crate) early_deaths: u32,
}

impl Slot {
    /// Take back the requests this worker held, in dispatch order, each with whether it was the
    /// one being run (the first) rather than only queued behind it.
    pub(crate) fn take_held(&mut self) -> Vec<Held> {
        self.in_flight
            .drain(..)
            .enumerate()
            .map(|(k, j)| Held { request: j.request, was_running: k == 0, job: j.job })
            .collect()
    }
}

/// Counts of what happened to the pool's workers (a session's, from its start).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PoolStats {
    /// Worker processes replaced after a crash, hang or bad message.
    pub worker_restarts: u64,
    /// Jobs taken back from a worker that failed (to be run elsewhere).
    pub jobs_requeued: u64,
    /// Workers that attached to an external slot.
    pub external_attached: u64,
    /// Attached workers that left (exited, were killed, or were retired for a bad message).
    pub external_left: u64,
    /// Workers refused at the handshake (wrong task, sizes or protocol).
    pub refused: u64,
    /// Jobs a worker reported as failed (an exception in its environment) and that went elsewhere.
    pub jobs_failed_on_worker: u64,
    /// Results with a non-finite return (redone elsewhere; see [`crate::MAX_ATTEMPTS`]).
    pub nonfinite_results: u64,
    /// Messages dropped because they could not be attributed to the worker holding the slot they
    /// name (sent by another process, for a slot that does not exist, or from a former occupant).
    pub unattributed: u64,
}

/// The worker processes of one host and their iceoryx2 ports, in the run's own namespace.
///
/// Built whole: the namespace folder, the services and every slot exist before a `LocalPool`
/// does. Dropping it stops the workers, then the ports go, then the namespace folder (fields
/// drop in declaration order, so `namespace` is last).
pub struct LocalPool {
    pub(crate) opts: FarmOptions,
    pub(crate) run_id: String,
    /// [`task_code`] of the run's task, checked against every hello.
    pub(crate) task_code: u32,
    /// The iteration results must belong to (set by the head's dispatcher; None: not checked
    /// here, as on a host agent, whose head checks).
    pub(crate) current_iteration: Option<u64>,
    pub(crate) node: Node<ipc::Service>,
    pub(crate) results: Subscriber<ipc::Service, [u64], OutHeader>,
    pub(crate) listener: Listener<ipc::Service>,
    pub(crate) slots: Vec<Slot>,
    /// What lets other threads wake the pool's wait, once asked for, and the end the wait
    /// watches.
    pub(crate) waker: Option<(Waker, StreamingSocket)>,
    /// What happened to the workers so far.
    pub stats: PoolStats,
    /// Dropped messages since the last warning about them, and when that warning was written:
    /// a flood is reported once per interval, not once per message.
    unattributed_note: (u64, Option<Instant>),
    /// Held for its `Drop`: the folder goes after the ports (declared last, dropped last).
    _namespace: Namespace,
}

/// How long a worker may go without answering its oldest job: generous, because a stalled
/// machine must not look like a hung worker; a true hang is caught anyway.
/// `HDCA_FARM_JOB_DEADLINE` (seconds) replaces the formula, for tests of hung workers.
pub(crate) fn job_deadline(rollouts: usize) -> Duration {
    if let Some(secs) = job_deadline_override().ok().flatten() {
        return secs;
    }
    Duration::from_secs(20) + Duration::from_secs(3).saturating_mul(rollouts.min(u32::MAX as usize) as u32)
}

/// The largest `HDCA_FARM_JOB_DEADLINE`: a year.
pub const MAX_JOB_DEADLINE_S: f64 = 365.0 * 86400.0;

/// `HDCA_FARM_JOB_DEADLINE` when set: a number of seconds in (0, [`MAX_JOB_DEADLINE_S`]], or an
/// error naming the value (the binary checks it before a farm starts).
pub fn job_deadline_override() -> Result<Option<Duration>, String> {
    let Ok(v) = std::env::var("HDCA_FARM_JOB_DEADLINE") else { return Ok(None) };
    match v.trim().parse::<f64>() {
        Ok(s) if s.is_finite() && s > 0.0 && s <= MAX_JOB_DEADLINE_S => Ok(Some(Duration::from_secs_f64(s))),
        _ => Err(format!("HDCA_FARM_JOB_DEADLINE={v:?} is not a number of seconds in (0, {MAX_JOB_DEADLINE_S}]")),
    }
}

/// Why a worker is being replaced.
pub(crate) enum Fault {
    Died(String),
    Hung,
    Bad(String),
}

/// Whether process `pid` exists and is not a zombie (a dead process nobody reaped yet).
pub(crate) fn pid_alive(pid: i32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Ok(stat) => stat.rsplit_once(')').and_then(|(_, rest)| rest.split_whitespace().next()) != Some("Z"),
        Err(_) => false,
    }
}

/// The start time of process `pid` (field 22 of /proc/PID/stat, in clock ticks since boot): with
/// the pid, it names one process for good, so a recycled pid is never mistaken for the worker.
pub(crate) fn proc_start_time(pid: u32) -> Option<u64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // Fields after the command name (which may hold spaces and parentheses) start at field 3.
    stat.rsplit_once(')')?.1.split_whitespace().nth(19)?.parse().ok()
}

impl LocalPool {
    /// Make the run's namespace and its description for attaching workers, create the services
    /// and every slot, start the spawned workers, and wait for each one's handshake.
    pub fn start(opts: FarmOptions) -> Result<LocalPool, FarmError> {
        if opts.workers + opts.external == 0 && !opts.remote_hosts {
            return Err(FarmError::Config(
                "a farm needs --workers, --external slots or remote hosts (--listen)".into(),
            ));
        }
        if opts.workers > 0 && opts.task.native().is_some() {
            // The test-only fault rules the spawned Rust workers will read: refused here, with
            // the message, rather than by every worker at its start (a crash loop).
            crate::faults::from_env(crate::faults::RUST_KINDS, "a Rust worker").map_err(FarmError::Config)?;
        }
        let run_id = new_run_id();
        let namespace = Namespace::create(&run_id, &opts)?;
        let n = opts.workers + opts.external;
        let cfg = run_config(&run_id).map_err(FarmError::Namespace)?;
        let node = NodeBuilder::new()
            .name(&NodeName::new("supervisor").map_err(ipc("name the supervisor node"))?)
            .config(&cfg)
            .create::<ipc::Service>()
            .map_err(ipc("create the supervisor node"))?;
        let results_name = ServiceName::new(RESULTS_SERVICE).map_err(ipc("name the results service"))?;
        // Every in-flight job's result plus each worker's hello fits: no result can be dropped or
        // overwritten (safe overflow off), and no worker ever blocks on a full queue.
        let buffer = n * (opts.depth + 2) + 4;
        let results = node
            .service_builder(&results_name)
            .publish_subscribe::<[u64]>()
            .user_header::<OutHeader>()
            // Room for dead workers' ports until they are cleaned up, and for attach/leave churn.
            .max_publishers(n + 4)
            .max_subscribers(1)
            .max_nodes(n + 8)
            .subscriber_max_buffer_size(buffer)
            .subscriber_max_borrowed_samples(2)
            .history_size(0)
            .enable_safe_overflow(false)
            .create()
            .map_err(ipc("create the results service"))?;
        let results_ev = node
            .service_builder(&results_name)
            .event()
            // One more than the workers' room: a relay thread of remote hosts wakes the
            // dispatcher through this service too.
            .max_notifiers(n + 6)
            .max_listeners(1)
            .max_nodes(n + 8)
            .create()
            .map_err(ipc("create the results event service"))?;
        let sub = results.subscriber_builder().buffer_size(buffer).create().map_err(ipc("subscribe to results"))?;
        let listener = results_ev.listener_builder().create().map_err(ipc("listen for result events"))?;
        let mut slots = Vec::with_capacity(n);
        for id in 0..n as u32 {
            slots.push(create_slot(&opts, &node, id)?);
        }
        // The supervisor's segments (the inboxes, sized for the policy, and the results) exist
        // now, before any worker: they must fit. A segment's pages are backed only when first
        // written, so a /dev/shm too small (a container's 64 MiB default) would kill a process
        // with SIGBUS mid-run. Refused here instead, with nothing started.
        let (reserved, needed) = shm::run_files_bytes(&run_id).map_err(FarmError::Namespace)?;
        let free = shm::free_bytes().map_err(FarmError::Namespace)?;
        tracing::debug!(reserved, needed, free, "the run's shared memory against /dev/shm's free space");
        if needed > free {
            return Err(FarmError::SharedMemory { reserved, needed, free });
        }
        for slot in slots.iter_mut().filter(|s| !external_slots(&opts).contains(&s.id)) {
            let child = spawn_worker(&opts, &run_id, slot.id)?;
            slot.pid = Some(child.id());
            slot.child = Some(child);
        }
        let mut pool = LocalPool {
            task_code: task_code(&opts.task.name()),
            opts,
            run_id,
            current_iteration: None,
            node,
            results: sub,
            listener,
            slots,
            waker: None,
            stats: PoolStats::default(),
            unattributed_note: (0, None),
            _namespace: namespace,
        };
        pool.await_hellos(Duration::from_secs(60))?;
        // Every node, service and spawned worker's port exists now: each of the run's files in
        // /dev/shm must be this user's alone (hdca_proto::shm). A file of someone else's among
        // them means someone learnt the run id and took one of its names; the run is refused.
        let files = shm::check_run_files(&pool.run_id).map_err(FarmError::Namespace)?;
        tracing::debug!(files, "the run's shared-memory files are private");
        Ok(pool)
    }

    /// The run's iceoryx2 namespace id.
    pub fn run_id(&self) -> &str {
        &self.run_id
    }

    /// The options the pool was built with.
    pub fn options(&self) -> &FarmOptions {
        &self.opts
    }

    /// Process ids of the live workers (spawned and attached).
    pub fn worker_pids(&self) -> Vec<u32> {
        self.slots.iter().filter_map(|s| s.pid).collect()
    }

    /// Workers ready for jobs now.
    pub fn ready_workers(&self) -> usize {
        self.slots.iter().filter(|s| s.ready).count()
    }

    /// Jobs the pool's workers hold now.
    pub fn jobs_held(&self) -> usize {
        self.slots.iter().map(|s| s.in_flight.len()).sum()
    }

    /// Set the iteration whose results are accepted (a result for another one retires its
    /// worker); None accepts any.
    pub fn set_iteration(&mut self, iteration: Option<u64>) {
        self.current_iteration = iteration;
    }

    /// Give one encoded job to the ready worker holding the fewest (fewer than the pool's depth),
    /// with `policy` first if that worker lacks the job's version. `Ok(false)`: no worker has
    /// room. A worker that cannot be reached is replaced, and what it held is returned through
    /// `lost` (the job given here is then not placed).
    pub fn submit(
        &mut self,
        job: &InHeader,
        words: &[u64],
        policy: (&InHeader, &[u64]),
        lost: &mut Vec<Held>,
    ) -> Result<bool, FarmError> {
        let depth = self.opts.depth;
        let Some(si) = self
            .slots
            .iter()
            .enumerate()
            .filter(|(_, s)| s.ready && s.in_flight.len() < depth)
            .min_by_key(|(_, s)| s.in_flight.len())
            .map(|(i, _)| i)
        else {
            return Ok(false);
        };
        let slot = &mut self.slots[si];
        if slot.in_flight.is_empty() {
            slot.last_progress = Instant::now();
        }
        let sent = (|| {
            if slot.version != Some(job.version) {
                send_words(&slot.publisher, *policy.0, policy.1)?;
                slot.version = Some(job.version);
            }
            send_words(&slot.publisher, *job, words)?;
            slot.notifier.notify().map_err(ipc("notify an inbox"))?;
            Ok::<(), FarmError>(())
        })();
        match sent {
            Ok(()) => {
                slot.in_flight.push(InFlight { job: job.job_id, request: job.request as usize });
                Ok(true)
            }
            Err(e) => {
                lost.extend(self.replace_worker(si, Fault::Died(format!("unreachable: {e}")))?);
                Ok(false)
            }
        }
    }
}

/// Slots kept for attaching workers: after the spawned ones.
pub(crate) fn external_slots(opts: &FarmOptions) -> std::ops::Range<u32> {
    opts.workers as u32..(opts.workers + opts.external) as u32
}

/// Slot `id`'s services and ports, without its worker (started by the caller).
fn create_slot(opts: &FarmOptions, node: &Node<ipc::Service>, id: u32) -> Result<Slot, FarmError> {
    let name = ServiceName::new(&inbox_service(id)).map_err(ipc("name an inbox service"))?;
    let inbox = node
        .service_builder(&name)
        .publish_subscribe::<[u64]>()
        .user_header::<InHeader>()
        .max_publishers(1)
        // One subscriber: claiming an external slot is creating its subscriber.
        .max_subscribers(1)
        .max_nodes(4)
        // depth jobs + one policy + one shutdown, with room to spare.
        .subscriber_max_buffer_size(opts.depth + 4)
        .subscriber_max_borrowed_samples(2)
        .history_size(0)
        .enable_safe_overflow(false)
        .create()
        .map_err(ipc("create an inbox service"))?;
    let inbox_ev = node
        .service_builder(&name)
        .event()
        .max_notifiers(1)
        .max_listeners(1)
        .max_nodes(4)
        .create()
        .map_err(ipc("create an inbox event service"))?;
    let n_words = opts.spec.num_params() + 2 * opts.spec.obs_dim + 16;
    let publisher = inbox
        .publisher_builder()
        .initial_max_slice_len(n_words)
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        // The inbox is sized so a live worker never makes us wait; a send that cannot be
        // delivered within 5 s means the worker is gone, and must not hang the supervisor.
        .set_backpressure_handler(|i: &BackpressureInfo| {
            if i.elapsed_time > Duration::from_secs(5) {
                BackpressureAction::DiscardDataAndFail
            } else {
                BackpressureAction::Retry
            }
        })
        .create()
        .map_err(ipc("publish to an inbox"))?;
    let notifier =
        inbox_ev.notifier_builder().default_event_id(EVENT_INBOX).create().map_err(ipc("notify an inbox"))?;
    Ok(Slot {
        id,
        pid: None,
        start_time: None,
        child: None,
        publisher,
        inbox,
        notifier,
        version: None,
        in_flight: Vec::new(),
        ready: false,
        last_progress: Instant::now(),
        early_deaths: 0,
    })
}

fn spawn_worker(opts: &FarmOptions, run_id: &str, slot: u32) -> Result<Child, FarmError> {
    let mut cmd = match &opts.task {
        TaskRef::Native(task) => {
            let mut cmd = Command::new(&opts.exe);
            let args = WorkerArgs {
                run_id: run_id.to_string(),
                slot,
                task: task.options.clone(),
                arch: opts.spec.arch,
                normalize: opts.normalize,
            };
            cmd.args(&opts.worker_command).args(args.to_args());
            cmd
        }
        // A Python worker reads everything else from the run's farm file.
        TaskRef::Gym(_) => {
            let mut cmd = Command::new(&opts.python);
            cmd.args(["-m", "hdca_farm.worker", "--run-id", run_id, "--slot", &slot.to_string()]);
            // Unbuffered: an env's print() reaches the log when it is made, not when a buffer
            // fills (or never, if the worker is killed).
            cmd.env("PYTHONUNBUFFERED", "1");
            cmd
        }
    };
    let parent = std::process::id() as i32;
    // SAFETY: between fork and exec we only make async-signal-safe calls (prctl, getppid, _exit).
    unsafe {
        cmd.pre_exec(move || {
            // Die with the supervisor, even if it is SIGKILLed: no orphan survives it.
            nix::sys::prctl::set_pdeathsig(nix::sys::signal::Signal::SIGKILL).map_err(std::io::Error::from)?;
            if nix::unistd::getppid().as_raw() != parent {
                nix::libc::_exit(1);
            }
            Ok(())
        });
    }
    // The worker's stdout (a Gymnasium env's print(), a C library's printf) goes to the log, line
    // by line: the supervisor's own stdout carries only its JSON summary.
    cmd.stdout(Stdio::piped());
    let mut child = cmd.spawn().map_err(|e| FarmError::Spawn(format!("{:?}: {e}", cmd.get_program())))?;
    tracing::debug!(slot, pid = child.id(), "worker started");
    if let Some(out) = child.stdout.take() {
        let pid = child.id();
        let forward = move || forward_output(out, slot, pid);
        if let Err(e) = std::thread::Builder::new().name(format!("worker-{slot}-stdout")).spawn(forward) {
            // Without a reader the pipe would fill and block the worker: better no worker.
            let _ = child.kill();
            let _ = child.wait();
            return Err(FarmError::Spawn(format!("cannot start the thread that logs worker {slot}'s output: {e}")));
        }
    }
    Ok(child)
}

/// The longest stretch of a worker's output logged as one line; a longer line is split.
const MAX_OUTPUT_LINE: usize = 4096;

/// Log what a worker writes to its stdout, one log line per output line (split at
/// [`MAX_OUTPUT_LINE`] bytes), until the worker closes it (it exits).
fn forward_output(out: impl std::io::Read, slot: u32, pid: u32) {
    use std::io::{BufRead, Read};
    let mut r = std::io::BufReader::new(out);
    let mut line = Vec::new();
    loop {
        line.clear();
        match (&mut r).take(MAX_OUTPUT_LINE as u64).read_until(b'\n', &mut line) {
            Ok(0) | Err(_) => return,
            Ok(_) => {
                let text = String::from_utf8_lossy(&line);
                tracing::info!(slot, pid, "worker output: {}", text.trim_end_matches(['\n', '\r']));
            }
        }
    }
}

impl LocalPool {
    fn await_hellos(&mut self, timeout: Duration) -> Result<(), FarmError> {
        let deadline = Instant::now() + timeout;
        while self.slots.iter().any(|s| s.child.is_some() && !s.ready) {
            if Instant::now() > deadline {
                return Err(FarmError::Handshake("workers did not report ready within 60 s".into()));
            }
            self.check_children(0)?;
            self.pump(Duration::from_millis(100), &mut |_, _, _| Ok(()))?;
        }
        tracing::info!(workers = self.opts.workers, run_id = %self.run_id, "farm ready");
        Ok(())
    }

    /// Find dead or hung workers, replace them, and return the requests they held.
    pub fn check_children(&mut self, rollouts: usize) -> Result<Vec<Held>, FarmError> {
        let mut faults = Vec::new();
        for (i, s) in self.slots.iter_mut().enumerate() {
            if let Some(Ok(Some(status))) = s.child.as_mut().map(|c| c.try_wait()) {
                faults.push((i, Fault::Died(status.to_string())));
            } else if s.child.is_none()
                && let Some(pid) = s.pid
                && !pid_alive(pid as i32)
            {
                faults.push((i, Fault::Died("the attached worker exited".into())));
            } else if !s.in_flight.is_empty() && s.last_progress.elapsed() > job_deadline(rollouts) {
                faults.push((i, Fault::Hung));
            }
        }
        let mut requeue = Vec::new();
        for (i, f) in faults {
            requeue.extend(self.replace_worker(i, f)?);
        }
        Ok(requeue)
    }

    /// Kill (if needed) and reap worker `i`, clean its iceoryx2 resources, start a replacement in
    /// the same slot (or free an external slot for the next worker to attach), and return the
    /// requests it held.
    pub(crate) fn replace_worker(&mut self, i: usize, fault: Fault) -> Result<Vec<Held>, FarmError> {
        let slot = &mut self.slots[i];
        let pid = slot.pid;
        let why = match &fault {
            Fault::Died(status) => format!("died ({status})"),
            Fault::Hung => "exceeded its job deadline".to_string(),
            Fault::Bad(m) => format!("sent a bad message: {m}"),
        };
        let held = slot.take_held();
        let was_ready = slot.ready;
        slot.ready = false;
        slot.version = None;
        slot.last_progress = Instant::now();
        self.stats.jobs_requeued += held.len() as u64;
        let Some(child) = slot.child.as_mut() else {
            // An attached worker is not ours to restart, and never ours to signal: the pid we
            // know it by comes from iceoryx2's records, which its sender writes into its own
            // shared memory, so no kernel vouches for it. Tell it why it is retired, and leave
            // the slot free for the next one.
            match &fault {
                Fault::Bad(m) => refuse(slot, &format!("retired by the supervisor: you sent a bad message: {m}")),
                Fault::Hung => refuse(slot, "retired by the supervisor: no answer within the job deadline"),
                Fault::Died(_) => {}
            }
            slot.pid = None;
            slot.start_time = None;
            tracing::warn!(
                slot = slot.id,
                pid,
                jobs = held.len(),
                "attached worker {why}; re-queueing its jobs; the slot is free again"
            );
            let _ = self.node.try_cleanup_dead_nodes();
            self.stats.external_left += 1;
            return Ok(held);
        };
        let _ = child.kill();
        let _ = child.wait(); // reap: an unreaped zombie would keep its node looking alive
        if was_ready {
            slot.early_deaths = 0;
        } else {
            slot.early_deaths += 1;
            if slot.early_deaths >= MAX_EARLY_DEATHS {
                return Err(FarmError::CrashLoop { slot: slot.id, deaths: slot.early_deaths, last: why });
            }
        }
        tracing::warn!(
            slot = slot.id,
            pid,
            jobs = held.len(),
            "worker {why}; re-queueing its jobs and starting a replacement"
        );
        let cleaned = self.node.try_cleanup_dead_nodes();
        tracing::debug!(cleanups = cleaned.cleanups, failed = cleaned.failed_cleanups, "dead iceoryx2 nodes removed");
        let id = slot.id;
        let child = spawn_worker(&self.opts, &self.run_id, id)?;
        let slot = &mut self.slots[i];
        slot.pid = Some(child.id());
        slot.child = Some(child);
        self.stats.worker_restarts += 1;
        Ok(held)
    }
}

/// Tell the worker in `slot` it is refused or retired, and why (it exits).
pub(crate) fn refuse(slot: &Slot, why: &str) {
    let (len, words) = encode_text(why);
    let h = InHeader { protocol: PROTOCOL_VERSION, kind: MSG_REFUSE, n_seeds: len, ..Default::default() };
    if send_words(&slot.publisher, h, &words).is_ok() {
        let _ = slot.notifier.notify();
    }
}

impl LocalPool {
    /// Tell every worker to stop, and kill those that have not exited within 3 s.
    fn stop_workers(&mut self) {
        for s in &self.slots {
            let h = InHeader { protocol: PROTOCOL_VERSION, kind: MSG_SHUTDOWN, ..Default::default() };
            if send_words(&s.publisher, h, &[]).is_ok() {
                let _ = s.notifier.notify();
            }
        }
        let deadline = Instant::now() + Duration::from_secs(3);
        for child in self.slots.iter_mut().filter_map(|s| s.child.as_mut()) {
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
        let _ = self.node.try_cleanup_dead_nodes();
    }
}

impl Drop for LocalPool {
    /// Stop the workers; then the ports drop, and last the namespace folder goes (see the struct).
    fn drop(&mut self) {
        self.stop_workers();
    }
}

/// Wakes a pool's wait ([`LocalPool::pump`]) from any thread, for arrivals the pool does not see
/// itself (remote hosts' messages): a byte down a socket pair whose other end the wait watches
/// beside the results listener. The waking thread writes to the socket itself (an iceoryx2
/// notifier must stay on the thread that made it, which would cost a hand-off to a thread of
/// its own, and a context switch, per message). Wakes coalesce: the pool drains the socket each
/// time it wakes, and a full socket already holds a wake.
#[derive(Clone)]
pub struct Waker {
    tx: std::sync::Arc<std::sync::Mutex<StreamingSocket>>,
}

impl Waker {
    /// Wake the pool's wait (at once if it is waiting, else its next wait returns at once).
    pub fn wake(&self) {
        if let Ok(tx) = self.tx.lock() {
            let _ = tx.try_send(&[1]);
        }
    }
}

impl LocalPool {
    /// A [`Waker`] for this pool (its socket pair is made on the first call).
    pub fn waker(&mut self) -> Result<Waker, FarmError> {
        if let Some((w, _)) = &self.waker {
            return Ok(w.clone());
        }
        let (tx, rx) = StreamingSocket::create_pair().map_err(ipc("create the waker's socket pair"))?;
        let waker = Waker { tx: std::sync::Arc::new(std::sync::Mutex::new(tx)) };
        self.waker = Some((waker.clone(), rx));
        Ok(waker)
    }
}
