//! The worker process: loads its MuJoCo model once, then serves jobs from its inbox until told
//! to stop (or until the supervisor dies: the parent-death signal kills it).

use std::time::Duration;

use hdca_core::DenseNoise;
use hdca_core::EvalRequest;
use hdca_policy::{Architecture, Normalizer};
use hdca_proto::*;
use hdca_tasks::{Runner, TaskOptions, models_dir};
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;

use crate::{FarmError, ipc, send_words};

/// What a worker is started with (from the hidden `worker` subcommand's flags).
#[derive(Clone, Debug)]
pub struct WorkerArgs {
    /// The run's iceoryx2 namespace id.
    pub run_id: String,
    /// This worker's slot.
    pub slot: u32,
    /// Task to load, with its arguments (the run's `[task]` table).
    pub task: TaskOptions,
    /// Policy shape.
    pub arch: Architecture,
    /// Whether jobs gather observation statistics.
    pub normalize: bool,
}

impl WorkerArgs {
    /// The flags of the hidden `worker` subcommand that carry these arguments; [`parse_arch`]
    /// reads `--arch` back. One codec, in the crate that owns both halves.
    pub fn to_args(&self) -> Vec<String> {
        let mut a = vec![
            "--run-id".into(),
            self.run_id.clone(),
            "--slot".into(),
            self.slot.to_string(),
            "--env".into(),
            self.task.task().to_string(),
            "--arch".into(),
            arch_arg(self.arch),
        ];
        if !self.task.is_default() {
            // Only the arguments that differ from Gymnasium's defaults (TaskOptions::from_json).
            a.extend(["--task-options".into(), self.task.changed_json().to_string()]);
        }
        if self.normalize {
            a.push("--normalize".into());
        }
        a
    }
}

/// The `--arch` value for `a` (what [`parse_arch`] reads back).
pub fn arch_arg(a: Architecture) -> String {
    match a {
        Architecture::Linear { bias: false } => "linear".into(),
        Architecture::Linear { bias: true } => "linear-bias".into(),
        Architecture::Mlp { hidden } => format!("mlp:{hidden}"),
    }
}

/// The `--arch` value of the hidden `worker` subcommand, as [`WorkerArgs::to_args`] writes it.
pub fn parse_arch(s: &str) -> Result<Architecture, String> {
    match s {
        "linear" => Ok(Architecture::Linear { bias: false }),
        "linear-bias" => Ok(Architecture::Linear { bias: true }),
        _ => s
            .strip_prefix("mlp:")
            .and_then(|h| h.parse().ok())
            .map(|hidden| Architecture::Mlp { hidden })
            .ok_or_else(|| format!("bad --arch {s:?}")),
    }
}

/// Carry out a crash, abort, kill, hang or exit rule (the other kinds alter the result instead).
/// Without the `fault-injection` feature no rule ever reaches it ([`crate::faults::from_env`]
/// refuses them), and it does nothing.
#[cfg(not(feature = "fault-injection"))]
fn inject(_kind: &str) {}

/// Carry out a crash, abort, kill, hang or exit rule (the other kinds alter the result instead).
#[cfg(feature = "fault-injection")]
fn inject(kind: &str) {
    tracing::warn!(kind, "fault injector firing");
    match kind {
        "segv" => {
            // Rust's runtime handles SIGSEGV (stack-overflow detection) and a raised one would
            // return; restore the default action so this dies the way a crash inside MuJoCo does.
            // SAFETY: setting a signal to its default disposition has no preconditions.
            unsafe {
                let _ =
                    nix::sys::signal::signal(nix::sys::signal::Signal::SIGSEGV, nix::sys::signal::SigHandler::SigDfl);
            }
            let _ = nix::sys::signal::raise(nix::sys::signal::Signal::SIGSEGV);
        }
        "abort" => std::process::abort(),
        "kill" => {
            let _ = nix::sys::signal::raise(nix::sys::signal::Signal::SIGKILL);
        }
        "hang" => loop {
            std::thread::sleep(Duration::from_secs(3600));
        },
        "exit" => std::process::exit(3),
        _ => {}
    }
}

fn open_retry<T, E: std::error::Error + Send + Sync + 'static>(
    what: &'static str,
    mut f: impl FnMut() -> Result<T, E>,
) -> Result<T, FarmError> {
    // The supervisor creates every service before it starts us, so this only rides out races.
    let mut tries = 0;
    loop {
        match f() {
            Ok(v) => return Ok(v),
            Err(e) if tries == 199 => return Err(ipc(what)(e)),
            Err(_) => tries += 1,
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Serve jobs until shutdown. Returns Ok on an orderly stop.
pub fn run(args: &WorkerArgs) -> Result<(), FarmError> {
    // Test-only faults (crate::faults); a rule this worker cannot carry out stops it here.
    let faults = crate::faults::from_env(crate::faults::RUST_KINDS, "a Rust worker").map_err(FarmError::Config)?;
    let mut nth = 0u64;
    if let Some(f) = faults.iter().find(|f| f.selector == crate::faults::Selector::Start) {
        inject(&f.kind);
    }
    let simulate = crate::faults::simulated_rollout().map_err(FarmError::Config)?;
    let task = args.task.task().load_with(&models_dir(), &args.task).map_err(|e| FarmError::Task(e.to_string()))?;
    let info = task.info();
    let (obs_dim, act_dim) = (task.obs_dim(), task.act_dim());
    let spec = task.policy_spec(args.arch);
    let n_params = spec.num_params();
    let mut runner = Runner::new(task, spec, args.normalize);

    let cfg = run_config(&args.run_id).map_err(FarmError::Namespace)?;
    // The supervisor made the run's global management segment owner-only before starting us;
    // were it missing, iceoryx2 would create it here open to everybody (hdca_proto::shm).
    shm::check_global_segment(&args.run_id).map_err(FarmError::Namespace)?;
    let node = NodeBuilder::new()
        .name(&NodeName::new(&format!("worker-{}", args.slot)).map_err(ipc("name the worker node"))?)
        .config(&cfg)
        .create::<ipc::Service>()
        .map_err(ipc("create the worker node"))?;
    let inbox_name = ServiceName::new(&inbox_service(args.slot)).map_err(ipc("name the inbox service"))?;
    let results_name = ServiceName::new(RESULTS_SERVICE).map_err(ipc("name the results service"))?;
    let inbox = open_retry("open the inbox", || {
        node.service_builder(&inbox_name).publish_subscribe::<[u64]>().user_header::<InHeader>().open()
    })?;
    let inbox_ev = open_retry("open the inbox event", || node.service_builder(&inbox_name).event().open())?;
    let results = open_retry("open the results service", || {
        node.service_builder(&results_name).publish_subscribe::<[u64]>().user_header::<OutHeader>().open()
    })?;
    let results_ev = open_retry("open the results event", || node.service_builder(&results_name).event().open())?;
    let sub = inbox.subscriber_builder().create().map_err(ipc("subscribe to the inbox"))?;
    let listener = inbox_ev.listener_builder().create().map_err(ipc("listen for inbox events"))?;
    let publisher = results
        .publisher_builder()
        .initial_max_slice_len(64)
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .create()
        .map_err(ipc("publish results"))?;
    let notifier =
        results_ev.notifier_builder().default_event_id(EVENT_RESULT).create().map_err(ipc("notify result events"))?;
    // Before the hello: every file of the run this worker maps must be this user's (a connection
    // another user created first would be shared with them; hdca_proto::shm).
    shm::check_mapped_files(&args.run_id).map_err(FarmError::Namespace)?;

    let send = |h: OutHeader, words: &[u64]| -> Result<(), FarmError> {
        send_words(&publisher, h, words)?;
        notifier.notify().map_err(ipc("notify the supervisor"))?;
        Ok(())
    };
    let base_header = OutHeader {
        protocol: PROTOCOL_VERSION,
        worker: args.slot,
        obs_dim: obs_dim as u32,
        act_dim: act_dim as u32,
        n_params: n_params as u32,
        task: task_code(info.name),
        pid: std::process::id(),
        ..Default::default()
    };
    // Subscriber and listener exist now, so nothing the supervisor sends after our hello is lost.
    send(OutHeader { kind: MSG_HELLO, ..base_header }, &[])?;
    tracing::debug!(slot = args.slot, task = info.name, "worker ready");

    let mut params: Vec<f64> = vec![0.0; n_params];
    let mut norm: Option<Normalizer> = None;
    let mut version: Option<u64> = None;
    let mut stop = false;
    let mut failure: Option<FarmError> = None;

    let waitset = WaitSetBuilder::new().create::<ipc::Service>().map_err(ipc("create the worker's waitset"))?;
    let guard = waitset.attach_notification(&listener).map_err(ipc("attach the inbox listener"))?;
    let mut handle = || -> Result<bool, FarmError> {
        // Level-triggered: drain the listener, then every waiting message.
        listener.try_wait(|_| {}).map_err(ipc("drain inbox events"))?;
        loop {
            let Some(sample) = sub.receive().map_err(ipc("receive a job"))? else { return Ok(false) };
            let h = *sample.user_header();
            if h.protocol != PROTOCOL_VERSION {
                let (len, w) = encode_text(&format!(
                    "protocol mismatch: worker speaks {PROTOCOL_VERSION}, message has {}",
                    h.protocol
                ));
                send(OutHeader { kind: MSG_ERROR, n_rollouts: len, job_id: h.job_id, ..base_header }, &w)?;
                continue;
            }
            match h.kind {
                MSG_POLICY => {
                    let (p, n) = decode_policy(&h, sample.payload()).map_err(|e| FarmError::Protocol(e.0))?;
                    drop(sample);
                    if p.len() != n_params {
                        return Err(FarmError::Protocol(format!(
                            "policy of {} parameters, expected {n_params}",
                            p.len()
                        )));
                    }
                    params = p;
                    norm = n.map(|(mean, std)| Normalizer { mean, std });
                    version = Some(h.version);
                }
                MSG_JOB => {
                    let job = decode_job(&h, sample.payload(), n_params).map_err(|e| FarmError::Protocol(e.0))?;
                    drop(sample);
                    if version != Some(h.version) {
                        return Err(FarmError::Protocol(format!(
                            "job {} needs policy version {} but the worker holds {version:?}",
                            h.job_id, h.version
                        )));
                    }
                    let fault = faults.iter().find(|f| f.fires(h.job_id, nth, h.iteration, h.request));
                    nth += 1;
                    if let Some(f) = fault {
                        inject(&f.kind);
                    }
                    let noise = job.dense.map(|(seed, scale, ball)| DenseNoise { seed, scale, ball });
                    let req = EvalRequest { index: 0, deltas: job.deltas, seeds: job.seeds, noise, block: vec![] };
                    let evaluated = match simulate {
                        Some(cost) => {
                            Ok(simulated(&params, &job.block, &req, cost, obs_dim, args.normalize, info.max_steps))
                        }
                        None => runner.try_evaluate_request(&mut params, &job.block, &req, norm.as_ref()),
                    };
                    let mut r = match evaluated {
                        Ok(r) => r,
                        Err(why) => {
                            // A refused observation (non-finite or beyond Runner::OBS_LIMIT): the
                            // job failed here, as when a Python env raises; the supervisor logs it
                            // and redoes it elsewhere (a failed evaluation after MAX_ATTEMPTS).
                            let text =
                                format!("job {} (iteration {}, request {}): {why}", h.job_id, h.iteration, h.request);
                            let (len, w) = encode_text(&text);
                            send(OutHeader { kind: MSG_ERROR, n_rollouts: len, job_id: h.job_id, ..base_header }, &w)?;
                            continue;
                        }
                    };
                    let mut job_id = h.job_id;
                    let mut protocol = PROTOCOL_VERSION;
                    match fault.map(|f| f.kind.as_str()) {
                        Some("nan") if !r.returns.is_empty() => r.returns[0] = f64::NAN,
                        Some("wrongjob") => job_id += 1_000_000,
                        Some("short") => {
                            r.returns.pop();
                            r.steps.pop();
                        }
                        Some("protocol") => protocol = PROTOCOL_VERSION + 1,
                        _ => {}
                    }
                    let stats = r.obs_stats.as_ref().map(|s| (s.count, s.mean.as_slice(), s.m2.as_slice()));
                    let words = encode_result(&r.returns, &r.steps, stats);
                    let out = OutHeader {
                        kind: MSG_RESULT,
                        protocol,
                        n_rollouts: r.returns.len() as u32,
                        job_id,
                        iteration: h.iteration,
                        version: h.version,
                        obs_dim: if stats.is_some() { obs_dim as u32 } else { 0 },
                        sim_warnings: r.sim_warnings.min(u32::MAX as u64) as u32,
                        ..base_header
                    };
                    send(out, &words)?;
                }
                MSG_SHUTDOWN => return Ok(true),
                MSG_REFUSE => return Err(FarmError::Handshake(decode_text(h.n_seeds, sample.payload()))),
                other => return Err(FarmError::Protocol(format!("unknown message kind {other}"))),
            }
        }
    };
    loop {
        let r = waitset.wait_and_process_once_with_timeout(
            |id| {
                if id.has_event_from(&guard) {
                    match handle() {
                        Ok(true) => stop = true,
                        Ok(false) => {}
                        Err(e) => failure = Some(e),
                    }
                }
                if stop || failure.is_some() { CallbackProgression::Stop } else { CallbackProgression::Continue }
            },
            Duration::from_secs(1),
        );
        if let Some(e) = failure.take() {
            return Err(e);
        }
        match r {
            Ok(WaitSetRunResult::TerminationRequest) => return Ok(()),
            Ok(_) if stop => return Ok(()),
            Ok(_) => {}
            Err(e) => return Err(ipc("wait for jobs")(e)),
        }
    }
}

/// A job as a simulated worker answers it (`HDCA_FARM_SIMULATE_ROLLOUT_US`, test builds only):
/// `cost` of sleep per rollout and no physics. The perturbation is still applied (a dense one
/// drawn, as a real worker does), each rollout runs the task's full step limit, and its
/// "return" is the wall-clock time it ended (seconds since the Unix epoch), which the head-scale
/// benchmark reads to tell the head's latency from the workers' time. Unit-variance zero-mean
/// observation statistics go with it when the run normalises: the messages have the sizes of
/// real ones.
fn simulated(
    base: &[f64],
    block: &[u32],
    req: &EvalRequest,
    cost: Duration,
    obs_dim: usize,
    normalize: bool,
    max_steps: u32,
) -> hdca_core::EvalResult {
    let mut params = base.to_vec();
    for (&b, &d) in block.iter().zip(&req.deltas) {
        params[b as usize] += d;
    }
    if let Some(n) = &req.noise {
        for (p, d) in params.iter_mut().zip(hdca_core::dense_noise(n, base.len())) {
            *p += d;
        }
    }
    std::hint::black_box(&params);
    let n = req.seeds.len();
    let returns = (0..n)
        .map(|_| {
            std::thread::sleep(cost);
            std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64())
        })
        .collect();
    let steps = u64::from(max_steps);
    let obs_stats = normalize.then(|| hdca_core::RunningStats {
        count: steps * n as u64,
        mean: vec![0.0; obs_dim],
        m2: vec![(steps * n as u64) as f64; obs_dim],
    });
    hdca_core::EvalResult { returns, steps: vec![steps; n], obs_stats, failed: false, sim_warnings: 0 }
}
