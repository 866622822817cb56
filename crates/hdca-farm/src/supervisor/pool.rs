//! The local worker pool: one iceoryx2 inbox per slot, the processes in them (spawned, or
//! attached on their own), their liveness, and their replacement. The multi-host agent will
//! share this module with the supervisor.

use std::os::unix::process::CommandExt;
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use hdca_proto::*;
use hdca_tasks::TaskRef;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::{BackpressureAction, BackpressureInfo};
use iceoryx2::prelude::*;

use super::{Farm, MAX_EARLY_DEATHS};
use crate::ipc;
use crate::{FarmError, WorkerArgs, send_words};

/// A job a worker holds: the job's id (unique in the run) and the request it evaluates.
#[derive(Clone, Copy, Debug)]
pub(super) struct InFlight {
    pub(super) job: u64,
    pub(super) request: usize,
}

/// A request taken back from a worker, and whether it was the one running there (that counts
/// as an attempt) rather than only queued behind it. Ordered by request first: re-queued work
/// goes back in request order.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub(super) struct Held {
    pub(super) request: usize,
    pub(super) was_running: bool,
}

pub(super) type InboxPublisher = Publisher<ipc::Service, [u64], InHeader>;

pub(super) struct Slot {
    pub(super) id: u32,
    /// The process, when the supervisor started it; None for a slot kept for attaching workers.
    pub(super) child: Option<Child>,
    /// Process id of the worker in the slot: the child's, or for an attaching worker the one its
    /// hello claimed, once iceoryx2's record of the sender agreed with it.
    pub(super) pid: Option<u32>,
    /// That process's start time ([`proc_start_time`]), so a recycled pid is never signalled.
    pub(super) start_time: Option<u64>,
    pub(super) publisher: InboxPublisher,
    pub(super) notifier: Notifier<ipc::Service>,
    pub(super) version: Option<u64>,
    /// The jobs this worker holds, in dispatch order (the first is the one running).
    pub(super) in_flight: Vec<InFlight>,
    pub(super) ready: bool,
    /// When this worker last made progress (got work while idle, or answered a job).
    pub(super) last_progress: Instant,
    /// Replacements of this slot that died before their handshake, in a row.
    pub(super) early_deaths: u32,
}

impl Slot {
    /// Take back the requests this worker held, in dispatch order, each with whether it was the
    /// one being run (the first) rather than only queued behind it.
    pub(super) fn take_held(&mut self) -> Vec<Held> {
        self.in_flight.drain(..).enumerate().map(|(k, j)| Held { request: j.request, was_running: k == 0 }).collect()
    }
}

pub(super) struct Ports {
    pub(super) node: Node<ipc::Service>,
    pub(super) results: Subscriber<ipc::Service, [u64], OutHeader>,
    pub(super) listener: Listener<ipc::Service>,
    pub(super) slots: Vec<Slot>,
}

/// How long a worker may go without answering its oldest job: generous, because a stalled
/// machine must not look like a hung worker; a true hang is caught anyway.
/// `HDCA_FARM_JOB_DEADLINE` (seconds) replaces the formula, for tests of hung workers.
pub(super) fn job_deadline(rollouts: usize) -> Duration {
    if let Some(secs) = std::env::var("HDCA_FARM_JOB_DEADLINE").ok().and_then(|v| v.parse::<f64>().ok()) {
        return Duration::from_secs_f64(secs);
    }
    Duration::from_secs(20) + Duration::from_secs(3) * rollouts as u32
}

/// Why a worker is being replaced.
pub(super) enum Fault {
    Died(String),
    Hung,
    Bad(String),
}

/// Whether process `pid` exists and is not a zombie (a dead process nobody reaped yet).
pub(super) fn pid_alive(pid: i32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Ok(stat) => stat.rsplit_once(')').and_then(|(_, rest)| rest.split_whitespace().next()) != Some("Z"),
        Err(_) => false,
    }
}

/// The start time of process `pid` (field 22 of /proc/PID/stat, in clock ticks since boot): with
/// the pid, it names one process for good, so a recycled pid is never mistaken for the worker.
pub(super) fn proc_start_time(pid: u32) -> Option<u64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // Fields after the command name (which may hold spaces and parentheses) start at field 3.
    stat.rsplit_once(')')?.1.split_whitespace().nth(19)?.parse().ok()
}

impl Farm {
    pub(super) fn create_ports(&self) -> Result<Ports, FarmError> {
        let n = self.opts.workers + self.opts.external;
        let cfg = run_config(&self.run_id);
        let node = NodeBuilder::new()
            .name(&NodeName::new("supervisor").map_err(ipc("name the supervisor node"))?)
            .config(&cfg)
            .create::<ipc::Service>()
            .map_err(ipc("create the supervisor node"))?;
        let results_name = ServiceName::new(RESULTS_SERVICE).map_err(ipc("name the results service"))?;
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
            .map_err(ipc("create the results service"))?;
        let results_ev = node
            .service_builder(&results_name)
            .event()
            .max_notifiers(n + 4)
            .max_listeners(1)
            .max_nodes(n + 6)
            .create()
            .map_err(ipc("create the results event service"))?;
        let sub = results.subscriber_builder().buffer_size(buffer).create().map_err(ipc("subscribe to results"))?;
        let listener = results_ev.listener_builder().create().map_err(ipc("listen for result events"))?;
        let mut slots = Vec::with_capacity(n);
        for id in 0..n as u32 {
            slots.push(self.create_slot(&node, id)?);
        }
        Ok(Ports { node, results: sub, listener, slots })
    }

    pub(super) fn create_slot(&self, node: &Node<ipc::Service>, id: u32) -> Result<Slot, FarmError> {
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
            .subscriber_max_buffer_size(self.opts.depth + 4)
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
            .map_err(ipc("publish to an inbox"))?;
        let notifier =
            inbox_ev.notifier_builder().default_event_id(EVENT_INBOX).create().map_err(ipc("notify an inbox"))?;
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

    pub(super) fn spawn_worker(&self, slot: u32) -> Result<Child, FarmError> {
        let mut cmd = match &self.opts.task {
            TaskRef::Native(task) => {
                let mut cmd = Command::new(&self.opts.exe);
                let args = WorkerArgs {
                    run_id: self.run_id.clone(),
                    slot,
                    task: *task,
                    arch: self.opts.spec.arch,
                    normalize: self.opts.normalize,
                };
                cmd.args(&self.opts.worker_command).args(args.to_args());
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

    pub(super) fn await_hellos(&mut self, timeout: Duration) -> Result<(), FarmError> {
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
    pub(super) fn check_children(&mut self, rollouts: usize) -> Result<Vec<Held>, FarmError> {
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
    pub(super) fn replace_worker(&mut self, i: usize, fault: Fault) -> Result<Vec<Held>, FarmError> {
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
}

/// Tell the worker in `slot` it is refused or retired, and why (it exits).
pub(super) fn refuse(slot: &Slot, why: &str) {
    let (len, words) = encode_text(why);
    let h = InHeader { protocol: PROTOCOL_VERSION, kind: MSG_REFUSE, n_seeds: len, ..Default::default() };
    if send_words(&slot.publisher, h, &words).is_ok() {
        let _ = slot.notifier.notify();
    }
}
