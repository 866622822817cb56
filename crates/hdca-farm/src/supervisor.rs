//! The supervisor side of the farm: forks workers (fork + exec of this binary's hidden `worker`
//! subcommand, or of the provisioned Python's `hdca_farm.worker` for Python-only tasks; iceoryx2
//! nodes are created only after exec), reserves slots for workers that attach on their own,
//! hands out jobs, collects results.

use std::collections::VecDeque;
use std::os::unix::process::CommandExt;
use std::path::PathBuf;
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use hdca_core::{EvalResult, Proposal, RunningStats};
use hdca_policy::{Normalizer, PolicySpec};
use hdca_proto::*;
use hdca_tasks::TaskRef;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::{BackpressureAction, BackpressureInfo};
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;

use crate::{FarmError, send_words};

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
    /// Arguments placed before the worker's own (e.g. `["worker"]`).
    pub worker_command: Vec<String>,
    /// Extra arguments describing the policy shape to the worker.
    pub worker_args: Vec<String>,
    /// Jobs queued per worker at once (2 keeps a worker busy while its last result travels).
    pub depth: usize,
}

type InboxPublisher = Publisher<ipc::Service, [u64], InHeader>;

struct Slot {
    id: u32,
    /// The process, when the supervisor started it; None for a slot kept for attaching workers.
    child: Option<Child>,
    /// Process id of the worker in the slot: the child's, or for an attaching worker the one its
    /// hello claimed, once iceoryx2's record of the sender agreed with it.
    pid: Option<u32>,
    /// That process's start time ([`proc_start_time`]), so a recycled pid is never signalled.
    start_time: Option<u64>,
    publisher: InboxPublisher,
    notifier: Notifier<ipc::Service>,
    version: Option<u64>,
    /// (job id, request index) held by this worker, in dispatch order.
    in_flight: Vec<(u64, usize)>,
    ready: bool,
    /// When this worker last made progress (got work while idle, or answered a job).
    last_progress: Instant,
    /// Replacements of this slot that died before their handshake, in a row.
    early_deaths: u32,
}

impl Slot {
    /// Take back the requests this worker held, in dispatch order, each with whether it was the
    /// one being run (the first) rather than only queued behind it.
    fn take_held(&mut self) -> Vec<(usize, bool)> {
        self.in_flight.drain(..).enumerate().map(|(k, (_, r))| (r, k == 0)).collect()
    }
}

struct Ports {
    node: Node<ipc::Service>,
    results: Subscriber<ipc::Service, [u64], OutHeader>,
    listener: Listener<ipc::Service>,
    slots: Vec<Slot>,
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

/// Attempts (workers lost while running it) after which a request is a failed evaluation.
pub const MAX_ATTEMPTS: u32 = 3;
/// Replacements dying before their handshake, in a row, that make a crash loop.
pub const MAX_EARLY_DEATHS: u32 = 3;

/// How long a worker may go without answering its oldest job: generous, because a stalled
/// machine must not look like a hung worker; a true hang is caught anyway.
/// `HDCA_FARM_JOB_DEADLINE` (seconds) replaces the formula, for tests of hung workers.
fn job_deadline(rollouts: usize) -> Duration {
    if let Some(secs) = std::env::var("HDCA_FARM_JOB_DEADLINE").ok().and_then(|v| v.parse::<f64>().ok()) {
        return Duration::from_secs_f64(secs);
    }
    Duration::from_secs(20) + Duration::from_secs(3) * rollouts as u32
}

/// Why a worker is being replaced.
enum Fault {
    Died(String),
    Hung,
    Bad(String),
}

fn ipc_err(e: impl std::fmt::Debug) -> FarmError {
    FarmError::Ipc(format!("{e:?}"))
}

fn new_run_id() -> String {
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64);
    format!("{:08x}", hdca_core::draws::mix64(nanos ^ ((std::process::id() as u64) << 32)) as u32)
}

/// Whether process `pid` exists and is not a zombie (a dead process nobody reaped yet).
fn pid_alive(pid: i32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Ok(stat) => stat.rsplit_once(')').and_then(|(_, rest)| rest.split_whitespace().next()) != Some("Z"),
        Err(_) => false,
    }
}

/// The start time of process `pid` (field 22 of /proc/PID/stat, in clock ticks since boot): with
/// the pid, it names one process for good, so a recycled pid is never mistaken for the worker.
fn proc_start_time(pid: u32) -> Option<u64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // Fields after the command name (which may hold spaces and parentheses) start at field 3.
    stat.rsplit_once(')')?.1.split_whitespace().nth(19)?.parse().ok()
}

/// The process that sent a sample, as iceoryx2 recorded it (the pid inside the sending node's
/// unique id), not as the message's own header claims.
fn sender_pid(header: &iceoryx2::service::header::publish_subscribe::Header) -> Option<u32> {
    header.node_id().pid::<ipc::Service>().ok().map(|p| p.value() as u32)
}

/// Remove the iceoryx2 resources of earlier runs whose supervisor is gone (crashed or killed).
pub fn sweep_stale_namespaces() -> usize {
    let Ok(root) = ensure_iox_root() else { return 0 };
    let Ok(entries) = std::fs::read_dir(root) else { return 0 };
    let mut removed = 0;
    for e in entries.flatten() {
        let run_id = e.file_name().to_string_lossy().into_owned();
        let owner = std::fs::read_to_string(e.path().join("owner.pid")).ok().and_then(|s| s.trim().parse::<i32>().ok());
        if owner.is_some_and(pid_alive) {
            continue;
        }
        // A folder without an owner yet may belong to a farm starting right now (it creates the
        // folder, then writes owner.pid): leave young ones alone.
        let young = e
            .metadata()
            .and_then(|m| m.modified())
            .ok()
            .and_then(|t| t.elapsed().ok())
            .is_some_and(|age| age < Duration::from_secs(60));
        if owner.is_none() && young {
            continue;
        }
        remove_namespace(&run_id);
        removed += 1;
    }
    removed
}

fn remove_namespace(run_id: &str) {
    let prefix = shm_prefix(run_id);
    if let Ok(entries) = std::fs::read_dir("/dev/shm") {
        for e in entries.flatten() {
            if e.file_name().to_string_lossy().starts_with(&prefix) {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
    let _ = std::fs::remove_dir_all(namespace_dir(run_id));
}

impl Farm {
    /// Create the run's services, start the workers and wait for each one's handshake.
    pub fn start(opts: FarmOptions) -> Result<Farm, FarmError> {
        if opts.workers + opts.external == 0 {
            return Err(FarmError::Config("a farm needs --workers or --external slots".into()));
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

    /// The run description an attaching worker reads ([`FARM_FILE`]).
    fn write_farm_file(&self) -> Result<(), FarmError> {
        let bound = |v: &[f64]| {
            v.iter()
                .map(|&x| if x.is_finite() { serde_json::json!(x) } else { serde_json::Value::Null })
                .collect::<Vec<_>>()
        };
        let spec = &self.opts.spec;
        let doc = serde_json::json!({
            "format": "hdca-farm-farm",
            "protocol": PROTOCOL_VERSION,
            "run_id": self.run_id,
            "task": self.opts.task.name(),
            "env": self.opts.task.gym_id(),
            "obs_dim": spec.obs_dim,
            "act_dim": spec.act_dim,
            "act_low": bound(&spec.act_low),
            "act_high": bound(&spec.act_high),
            "max_steps": self.opts.task.max_steps(),
            "arch": spec.arch,
            "normalize": self.opts.normalize,
            // Python workers compute actions bit for bit like Rust where both may share a run.
            "bitwise": self.opts.task.native().is_some(),
            "supervisor_pid": std::process::id(),
            "external_slots": self.external_slots().collect::<Vec<_>>(),
        });
        let path = namespace_dir(&self.run_id).join(FARM_FILE);
        let tmp = path.with_extension("json.partial");
        std::fs::write(&tmp, format!("{doc:#}\n"))
            .and_then(|_| std::fs::rename(&tmp, &path))
            .map_err(|e| FarmError::Namespace(format!("cannot write {}: {e}", path.display())))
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

    fn create_ports(&self) -> Result<Ports, FarmError> {
        let n = self.opts.workers + self.opts.external;
        let cfg = run_config(&self.run_id);
        let node = NodeBuilder::new()
            .name(&NodeName::new("supervisor").map_err(ipc_err)?)
            .config(&cfg)
            .create::<ipc::Service>()
            .map_err(ipc_err)?;
        let results_name = ServiceName::new(RESULTS_SERVICE).map_err(ipc_err)?;
        // Every in-flight job's result plus each worker's hello fits: no result can be dropped or
        // overwritten (safe overflow off), and no worker ever blocks on a full queue.
        let buffer = n * (self.opts.depth + 2) + 4;
        let results = node
            .service_builder(&results_name)
            .publish_subscribe::<[u64]>()
            .user_header::<OutHeader>()
            // Room for dead workers' ports until they are cleaned up, and for attach/leave churn.
            .max_publishers(n + 4)
            .max_subscribers(1)
            .max_nodes(n + 6)
            .subscriber_max_buffer_size(buffer)
            .subscriber_max_borrowed_samples(2)
            .history_size(0)
            .enable_safe_overflow(false)
            .create()
            .map_err(ipc_err)?;
        let results_ev = node
            .service_builder(&results_name)
            .event()
            .max_notifiers(n + 4)
            .max_listeners(1)
            .max_nodes(n + 6)
            .create()
            .map_err(ipc_err)?;
        let sub = results.subscriber_builder().buffer_size(buffer).create().map_err(ipc_err)?;
        let listener = results_ev.listener_builder().create().map_err(ipc_err)?;
        let mut slots = Vec::with_capacity(n);
        for id in 0..n as u32 {
            slots.push(self.create_slot(&node, id)?);
        }
        Ok(Ports { node, results: sub, listener, slots })
    }

    fn create_slot(&self, node: &Node<ipc::Service>, id: u32) -> Result<Slot, FarmError> {
        let name = ServiceName::new(&inbox_service(id)).map_err(ipc_err)?;
        let inbox = node
            .service_builder(&name)
            .publish_subscribe::<[u64]>()
            .user_header::<InHeader>()
            .max_publishers(1)
            // One subscriber: claiming an external slot is creating its subscriber.
            .max_subscribers(1)
            .max_nodes(4)
            // depth jobs + one policy + one shutdown, with room to spare.
            .subscriber_max_buffer_size(self.opts.depth + 4)
            .subscriber_max_borrowed_samples(2)
            .history_size(0)
            .enable_safe_overflow(false)
            .create()
            .map_err(ipc_err)?;
        let inbox_ev = node
            .service_builder(&name)
            .event()
            .max_notifiers(1)
            .max_listeners(1)
            .max_nodes(4)
            .create()
            .map_err(ipc_err)?;
        let n_words = self.opts.spec.num_params() + 2 * self.opts.spec.obs_dim + 16;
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
            .map_err(ipc_err)?;
        let notifier = inbox_ev.notifier_builder().default_event_id(EVENT_INBOX).create().map_err(ipc_err)?;
        let child = if self.external_slots().contains(&id) { None } else { Some(self.spawn_worker(id)?) };
        Ok(Slot {
            id,
            pid: child.as_ref().map(|c| c.id()),
            start_time: None,
            child,
            publisher,
            notifier,
            version: None,
            in_flight: Vec::new(),
            ready: false,
            last_progress: Instant::now(),
            early_deaths: 0,
        })
    }

    fn spawn_worker(&self, slot: u32) -> Result<Child, FarmError> {
        let mut cmd = match &self.opts.task {
            TaskRef::Native(task) => {
                let mut cmd = Command::new(&self.opts.exe);
                cmd.args(&self.opts.worker_command)
                    .args(["--run-id", &self.run_id, "--slot", &slot.to_string(), "--env", &task.to_string()])
                    .args(&self.opts.worker_args);
                cmd
            }
            // A Python worker reads everything else from the run's farm file.
            TaskRef::Gym(_) => {
                let mut cmd = Command::new(&self.opts.python);
                cmd.args(["-m", "hdca_farm.worker", "--run-id", &self.run_id, "--slot", &slot.to_string()]);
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
        let child = cmd.spawn().map_err(|e| FarmError::Spawn(format!("{:?}: {e}", cmd.get_program())))?;
        tracing::debug!(slot, pid = child.id(), "worker started");
        Ok(child)
    }

    fn await_hellos(&mut self, timeout: Duration) -> Result<(), FarmError> {
        let deadline = Instant::now() + timeout;
        while self.ports.as_ref().expect("ports").slots.iter().any(|s| s.child.is_some() && !s.ready) {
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
    fn check_children(&mut self, rollouts: usize) -> Result<Vec<(usize, bool)>, FarmError> {
        let mut faults = Vec::new();
        for (i, s) in self.ports.as_mut().expect("ports").slots.iter_mut().enumerate() {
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
    fn replace_worker(&mut self, i: usize, fault: Fault) -> Result<Vec<(usize, bool)>, FarmError> {
        let ports = self.ports.as_mut().expect("ports");
        let slot = &mut ports.slots[i];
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
        self.jobs_requeued += held.len() as u64;
        let Some(child) = slot.child.as_mut() else {
            // An attached worker is not ours to restart: tell it why it is retired (a bad
            // message), or kill it if it hangs (it holds the slot and cannot hear us), then
            // leave the slot free for the next one.
            match &fault {
                Fault::Bad(m) => refuse(slot, &format!("retired by the supervisor: you sent a bad message: {m}")),
                Fault::Hung => {
                    // Only the process that iceoryx2 says sent the hello, and only while it is
                    // still that process (same start time): never a pid we merely were told.
                    if let Some(p) = pid
                        && slot.start_time.is_some()
                        && proc_start_time(p) == slot.start_time
                    {
                        let _ = nix::sys::signal::kill(
                            nix::unistd::Pid::from_raw(p as i32),
                            nix::sys::signal::Signal::SIGKILL,
                        );
                    } else {
                        // Not provably the peer: retire the slot and stop talking to it.
                        refuse(slot, "retired by the supervisor: no answer within the job deadline");
                    }
                }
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
            let _ = ports.node.try_cleanup_dead_nodes();
            self.external_left += 1;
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
        let cleaned = ports.node.try_cleanup_dead_nodes();
        tracing::debug!(cleanups = cleaned.cleanups, failed = cleaned.failed_cleanups, "dead iceoryx2 nodes removed");
        let id = slot.id;
        let child = self.spawn_worker(id)?;
        let slot = &mut self.ports.as_mut().expect("ports").slots[i];
        slot.pid = Some(child.id());
        slot.child = Some(child);
        self.worker_restarts += 1;
        Ok(held)
    }

    /// Wait up to `timeout` for messages and handle them; results go to `on_result`.
    fn pump(
        &mut self,
        timeout: Duration,
        on_result: &mut dyn FnMut(&mut Slot, usize, JobResult) -> Result<(), String>,
    ) -> Result<Vec<(usize, bool)>, FarmError> {
        let mut bad: Vec<(usize, String)> = Vec::new();
        let mut requeue: Vec<(usize, bool)> = Vec::new();
        let current_iteration = self.current_iteration;
        let (expected_task, obs_dim, act_dim, n_params) = (
            self.task_code,
            self.opts.spec.obs_dim as u32,
            self.opts.spec.act_dim as u32,
            self.opts.spec.num_params() as u32,
        );
        let ports = self.ports.as_mut().expect("ports");
        {
            let waitset = WaitSetBuilder::new().create::<ipc::Service>().map_err(ipc_err)?;
            let _guard = waitset.attach_notification(&ports.listener).map_err(ipc_err)?;
            let r =
                waitset.wait_and_process_once_with_timeout(|_| CallbackProgression::Stop, timeout).map_err(ipc_err)?;
            // Only a real SIGINT/SIGTERM stops the run. `Interrupt` is any EINTR, e.g. SIGCONT
            // after a Ctrl-Z or `kill -STOP`; a termination signal shows as TerminationRequest
            // on the next wait (iceoryx2 checks its flag first), so just go round again.
            if r == WaitSetRunResult::TerminationRequest {
                return Err(FarmError::Interrupted);
            }
        }
        ports.listener.try_wait(|_| {}).map_err(ipc_err)?;
        let mut dropped: Vec<String> = Vec::new();
        while let Some(sample) = ports.results.receive().map_err(ipc_err)? {
            let h = *sample.user_header();
            let sender = sender_pid(sample.header());
            let words = sample.payload().to_vec();
            drop(sample);
            // Attribution: a message counts only if iceoryx2 says it came from the process that
            // holds the slot it names. Anything else (another process naming a slot, a slot that
            // does not exist, a former occupant) is dropped and counted; it never gets the
            // slot's worker replaced, or anyone signalled.
            let Some(idx) = ports.slots.iter().position(|s| s.id == h.worker) else {
                dropped.push(format!("a message for slot {}, which this run does not have", h.worker));
                continue;
            };
            if bad.iter().any(|(i, _)| *i == idx) {
                continue; // already condemned; its later messages are not trusted either
            }
            let slot = &mut ports.slots[idx];
            let attached = slot.child.is_none();
            let holder = if attached { slot.pid } else { slot.child.as_ref().map(Child::id) };
            if sender.is_none() || (sender != holder && !(attached && h.kind == MSG_HELLO)) {
                dropped.push(format!("a message for slot {} from pid {sender:?}, which does not hold it", slot.id));
                continue;
            }
            if attached && h.kind == MSG_HELLO {
                if sender != Some(h.pid) {
                    // A hello that names another process: whatever that pid is, it is not ours
                    // to trust (or ever to signal).
                    dropped.push(format!("a hello for slot {} claiming pid {} from pid {sender:?}", slot.id, h.pid));
                    continue;
                }
                if let Some(p) = slot.pid
                    && p != h.pid
                    && pid_alive(p as i32)
                {
                    // The slot's worker is alive and still holds it (its inbox admits one
                    // subscriber): a second hello for it is not from its worker.
                    dropped.push(format!("a hello for slot {} from pid {}, while pid {p} holds it", slot.id, h.pid));
                    continue;
                }
            }
            let problem = if h.protocol != PROTOCOL_VERSION {
                Some(format!("protocol version {} (the supervisor speaks {PROTOCOL_VERSION})", h.protocol))
            } else if h.kind == MSG_HELLO
                && (h.task != expected_task || h.obs_dim != obs_dim || h.act_dim != act_dim || h.n_params != n_params)
            {
                Some(format!(
                    "a handshake with task code {:#x}, obs {}, act {}, params {}; the run needs task {:#x} ({}), obs {obs_dim}, act {act_dim}, params {n_params}",
                    h.task,
                    h.obs_dim,
                    h.act_dim,
                    h.n_params,
                    expected_task,
                    self.opts.task.name()
                ))
            } else {
                None
            };
            if let Some(why) = problem {
                if attached && h.kind == MSG_HELLO {
                    // A worker that does not fit this run is turned away; the run goes on.
                    tracing::warn!(slot = slot.id, pid = h.pid, "refused a worker that attached with {why}");
                    refuse(slot, &format!("refused by the supervisor of run {}: {why}", self.run_id));
                    self.refused += 1;
                } else {
                    bad.push((idx, why));
                }
                continue;
            }
            match h.kind {
                MSG_HELLO => {
                    if attached {
                        if slot.pid.is_some_and(|p| p != h.pid) {
                            // The previous occupant died before we noticed, and this worker
                            // claimed its freed slot: the dead one's jobs go back.
                            let held = slot.take_held();
                            self.jobs_requeued += held.len() as u64;
                            self.external_left += 1;
                            tracing::warn!(
                                slot = slot.id,
                                jobs = held.len(),
                                "the slot's previous worker is gone; re-queueing its jobs"
                            );
                            requeue.extend(held);
                        }
                        slot.pid = Some(h.pid);
                        slot.start_time = proc_start_time(h.pid);
                        self.external_attached += 1;
                        tracing::info!(slot = slot.id, pid = h.pid, "worker attached");
                    }
                    slot.ready = true;
                    slot.version = None;
                    slot.last_progress = Instant::now();
                    slot.early_deaths = 0;
                }
                MSG_RESULT => {
                    let Some(pos) = slot.in_flight.iter().position(|&(j, _)| j == h.job_id) else {
                        bad.push((idx, format!("a result for job {} it does not hold", h.job_id)));
                        continue;
                    };
                    let checked = decode_result(&h, &words).map_err(|e| e.0).and_then(|r| {
                        if h.iteration != current_iteration {
                            Err(format!("a result for iteration {} during iteration {current_iteration}", h.iteration))
                        } else {
                            Ok(r)
                        }
                    });
                    let (_, req) = slot.in_flight[pos];
                    if let Ok(r) = &checked
                        && let Some(x) = r.returns.iter().find(|x| !x.is_finite())
                    {
                        // A diverged policy gives non-finite returns on every worker: that is the
                        // policy's fault, not the worker's. The job is redone elsewhere (an
                        // attempt), so a one-off stays harmless, and a request that gives them on
                        // MAX_ATTEMPTS workers is a failed evaluation, as in process.
                        tracing::warn!(
                            slot = slot.id,
                            job = h.job_id,
                            request = req,
                            "a non-finite return ({x}); the job is re-queued (failed evaluation after {MAX_ATTEMPTS} attempts)"
                        );
                        slot.in_flight.remove(pos);
                        slot.last_progress = Instant::now();
                        requeue.push((req, true));
                        self.jobs_requeued += 1;
                        self.nonfinite_results += 1;
                        continue;
                    }
                    match checked.and_then(|r| on_result(slot, req, r)) {
                        Ok(()) => {
                            slot.in_flight.remove(pos);
                            slot.last_progress = Instant::now();
                        }
                        Err(why) => bad.push((idx, why)),
                    }
                }
                MSG_ERROR => {
                    let msg = decode_text(h.n_rollouts, &words);
                    if let Some(pos) = slot.in_flight.iter().position(|&(j, _)| j == h.job_id) {
                        // The worker is sound but this job failed there (e.g. the environment
                        // raised): it goes to another worker, and counts as an attempt.
                        let (_, req) = slot.in_flight.remove(pos);
                        tracing::error!(
                            slot = slot.id,
                            pid = h.pid,
                            job = h.job_id,
                            request = req,
                            "job failed on the worker and is re-queued: {msg}"
                        );
                        requeue.push((req, true));
                        self.jobs_failed_on_worker += 1;
                        self.jobs_requeued += 1;
                        slot.last_progress = Instant::now();
                    } else {
                        tracing::error!(slot = h.worker, "worker reported: {msg}");
                        bad.push((idx, format!("an error: {msg}")));
                    }
                }
                k => bad.push((idx, format!("unknown message kind {k}"))),
            }
        }
        self.note_unattributed(dropped);
        for (idx, why) in bad {
            requeue.extend(self.replace_worker(idx, Fault::Bad(why))?);
        }
        Ok(requeue)
    }

    /// Count dropped messages, and warn about them at most once per 10 s (with the latest reason
    /// and the count since the last warning), so a flood cannot fill the log.
    fn note_unattributed(&mut self, dropped: Vec<String>) {
        let Some(last) = dropped.last() else { return };
        self.unattributed += dropped.len() as u64;
        let (pending, when) = &mut self.unattributed_note;
        *pending += dropped.len() as u64;
        if when.is_none_or(|t| t.elapsed() > Duration::from_secs(10)) {
            tracing::warn!(
                dropped = *pending,
                total = self.unattributed,
                "dropped messages that no worker of this run sent (latest: {last})"
            );
            *pending = 0;
            *when = Some(Instant::now());
        }
    }

    /// Evaluate every request of `proposal` on the farm; results come back in request order.
    pub fn evaluate(
        &mut self,
        proposal: &Proposal,
        params: &[f64],
        norm: Option<&Normalizer>,
    ) -> Result<Vec<EvalResult>, FarmError> {
        let version = proposal.iteration;
        // Encoded only if some worker lacks this version (once per version, not per job).
        let mut policy_words: Option<Vec<u64>> = None;
        let policy_header = InHeader {
            protocol: PROTOCOL_VERSION,
            kind: MSG_POLICY,
            version,
            iteration: proposal.iteration,
            n_params: params.len() as u32,
            obs_dim: norm.map_or(0, |n| n.mean.len() as u32),
            ..Default::default()
        };
        let m = proposal.evals.first().map_or(0, |e| e.seeds.len());
        let obs_dim = self.opts.spec.obs_dim;
        let normalize = self.opts.normalize;
        // 0: a Gymnasium env without a time limit of its own (its worker picks one).
        let max_steps = match self.opts.task.max_steps() {
            0 => u64::MAX,
            m => m as u64,
        };
        self.current_iteration = proposal.iteration;
        self.attempts = vec![0; proposal.evals.len()];
        let mut queue: VecDeque<usize> = (0..proposal.evals.len()).collect();
        let mut results: Vec<Option<EvalResult>> = vec![None; proposal.evals.len()];
        let mut remaining = proposal.evals.len();
        let mut last_check = Instant::now();
        let mut last_wait_note = Instant::now();
        while remaining > 0 {
            // Hand out work in request order: every worker keeps up to `depth` jobs queued so it
            // never waits for the supervisor, except near the end of the queue, where a second
            // queued job would leave another worker idle while this one still has work.
            let ports = self.ports.as_mut().expect("ports");
            let ready = ports.slots.iter().filter(|s| s.ready).count();
            // Workers that could not be reached (an attached one that just left): theirs go back.
            let mut unreachable: Vec<(usize, String)> = Vec::new();
            for (si, slot) in ports.slots.iter_mut().enumerate().filter(|(_, s)| s.ready) {
                let depth = if queue.len() > ready { self.opts.depth } else { 1 };
                let mut sent = false;
                if slot.in_flight.is_empty() && !queue.is_empty() {
                    slot.last_progress = Instant::now();
                }
                while slot.in_flight.len() < depth
                    && let Some(req) = queue.pop_front()
                {
                    if slot.version != Some(version) {
                        let words = policy_words.get_or_insert_with(|| {
                            encode_policy(params, norm.map(|n| (n.mean.as_slice(), n.std.as_slice())))
                        });
                        if let Err(e) = send_words(&slot.publisher, policy_header, words) {
                            queue.push_front(req);
                            unreachable.push((si, e.to_string()));
                            break;
                        }
                        slot.version = Some(version);
                        self.policies_sent += 1;
                    }
                    let e = &proposal.evals[req];
                    let block: &[u32] = e.block_in(proposal);
                    let job_id = self.next_job;
                    self.next_job += 1;
                    let (dense, words) = match &e.noise {
                        Some(n) => {
                            (if n.ball { JOB_BALL } else { JOB_GAUSSIAN }, encode_dense_job(n.seed, n.scale, &e.seeds))
                        }
                        None => (JOB_SPARSE, encode_job(block, &e.deltas, &e.seeds)),
                    };
                    let h = InHeader {
                        protocol: PROTOCOL_VERSION,
                        kind: MSG_JOB,
                        version,
                        job_id,
                        iteration: proposal.iteration,
                        n_params: params.len() as u32,
                        obs_dim: normalize as u32,
                        n_block: if e.noise.is_some() { 0 } else { block.len() as u32 },
                        n_seeds: e.seeds.len() as u32,
                        request: req as u32,
                        dense,
                    };
                    if let Err(e) = send_words(&slot.publisher, h, &words) {
                        queue.push_front(req);
                        unreachable.push((si, e.to_string()));
                        break;
                    }
                    slot.in_flight.push((job_id, req));
                    self.jobs_sent += 1;
                    sent = true;
                }
                // Wake only a worker that got something: a result must not wake the whole farm.
                if sent && let Err(e) = slot.notifier.notify() {
                    unreachable.push((si, format!("{e:?}")));
                }
            }
            if ready == 0 && !queue.is_empty() && last_wait_note.elapsed() > Duration::from_secs(10) {
                tracing::warn!(
                    iteration = proposal.iteration,
                    waiting = queue.len(),
                    run_id = %self.run_id,
                    "no worker is ready; waiting for one to attach (python -m hdca_farm.worker --run RUN_DIR)"
                );
                last_wait_note = Instant::now();
            }
            let mut lost = Vec::new();
            for (si, why) in unreachable {
                lost.extend(self.replace_worker(si, Fault::Died(format!("unreachable: {why}")))?);
            }
            let requeue = self.pump(Duration::from_millis(100), &mut |_slot, req, r| {
                let want = proposal.evals[req].seeds.len();
                if r.returns.len() != want || r.steps.len() != want {
                    return Err(format!("{} rollouts for a job of {want}", r.returns.len()));
                }
                if let Some(s) = r.steps.iter().find(|&&s| s > max_steps) {
                    return Err(format!("an episode of {s} steps (the task's episodes end at {max_steps})"));
                }
                if results[req].is_some() {
                    return Err(format!("a second result for request {req}"));
                }
                let obs_stats = match (normalize, r.stats) {
                    (true, Some((count, mean, m2))) if mean.len() == obs_dim && m2.len() == obs_dim => {
                        Some(RunningStats { count, mean, m2 })
                    }
                    (false, None) => None,
                    _ => return Err("wrong observation statistics".into()),
                };
                results[req] = Some(EvalResult {
                    returns: r.returns,
                    steps: r.steps,
                    obs_stats,
                    sim_warnings: r.sim_warnings,
                    failed: false,
                });
                remaining -= 1;
                Ok(())
            })?;
            if let Some(p) = self.progress.as_mut() {
                p(proposal.evals.len() - remaining, proposal.evals.len());
            }
            // Requeued requests go first, in request order; a result never depends on who ran it.
            let mut again = requeue;
            again.extend(lost);
            if last_check.elapsed() > Duration::from_millis(100) {
                again.extend(self.check_children(m)?);
                last_check = Instant::now();
            }
            again.sort_unstable();
            for (r, was_running) in again.into_iter().rev() {
                if results[r].is_some() {
                    continue;
                }
                if was_running {
                    self.attempts[r] += 1;
                }
                if self.attempts[r] >= MAX_ATTEMPTS {
                    // The documented rule: a request that took down MAX_ATTEMPTS workers is a
                    // failed evaluation; the optimizer never accepts it, and the run goes on.
                    tracing::error!(
                        request = r,
                        attempts = self.attempts[r],
                        iteration = proposal.iteration,
                        "request failed on every worker that ran it; recorded as a failed evaluation"
                    );
                    results[r] = Some(EvalResult::failed());
                    remaining -= 1;
                    self.failed_evaluations += 1;
                } else {
                    queue.push_front(r);
                }
            }
        }
        Ok(results.into_iter().map(|r| r.expect("all filled")).collect())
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

/// Tell the worker in `slot` it is refused or retired, and why (it exits).
fn refuse(slot: &Slot, why: &str) {
    let (len, words) = encode_text(why);
    let h = InHeader { protocol: PROTOCOL_VERSION, kind: MSG_REFUSE, n_seeds: len, ..Default::default() };
    if send_words(&slot.publisher, h, &words).is_ok() {
        let _ = slot.notifier.notify();
    }
}

impl Drop for Farm {
    fn drop(&mut self) {
        self.shutdown();
    }
}
