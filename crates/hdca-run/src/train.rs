//! The training loop shared by every way of evaluating (in process or on the farm) and by fresh
//! and resumed runs: ask the optimizer, evaluate, tell, record, checkpoint. It owns the run
//! directory:
//!
//! - `config.toml`   the resolved configuration;
//! - `metrics.jsonl` one JSON object per iteration (see docs/formats.md, "metrics.jsonl");
//! - `policy.json`   the current policy after the latest iteration (policy file format);
//! - `best.json`     the policy whose fresh evaluation had the highest mean − std so far;
//! - `status.json`   where the run stopped and why;
//! - `checkpoints/`  the last few checkpoints (see [`crate::checkpoint`]).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use hdca_core::{EvalResult, Hdca, IterationReport, Optimizer, Proposal};
use hdca_policy::{Normalizer, PolicyFile, PolicySpec};
use hdca_tasks::{MujocoTask, Runner};
use serde_json::json;

use crate::checkpoint::{self, Checkpoint};
use crate::metrics::MetricsLine;
use crate::settings::Settings;
use crate::{RunDir, write_atomic};

/// Something that evaluates a proposal's requests against base parameters θ^i: in this
/// process, or on a farm of worker processes (which then also has workers to report on).
pub trait Evaluator {
    /// One result per request of `proposal`, in order.
    fn evaluate(
        &mut self,
        proposal: &Proposal,
        params: &[f64],
        norm: Option<&Normalizer>,
    ) -> anyhow::Result<Vec<EvalResult>>;
    /// The farm doing the evaluation, if any.
    fn farm(&self) -> Option<&hdca_farm::Farm> {
        None
    }
    /// The same, to wait for its workers and to watch an iteration's progress.
    fn farm_mut(&mut self) -> Option<&mut hdca_farm::Farm> {
        None
    }
}

/// (worker restarts, jobs re-queued) so far in this session: none in process.
fn fault_counters(ev: &dyn Evaluator) -> (u64, u64) {
    ev.farm().map_or((0, 0), |f| (f.worker_restarts(), f.jobs_requeued()))
}

/// Evaluation in this process, one rollout after another.
pub struct InProcess {
    runner: Runner,
    base: Vec<f64>,
}

/// Set by SIGINT/SIGTERM during in-process training (the farm has iceoryx2's own flag).
static STOP_REQUESTED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

extern "C" fn request_stop(_: nix::libc::c_int) {
    STOP_REQUESTED.store(true, std::sync::atomic::Ordering::Relaxed);
}

impl InProcess {
    /// An evaluator over a loaded task. Ctrl-C or SIGTERM then stops training between two
    /// evaluations, as on the farm: status.json says "interrupted", no file is left half-written,
    /// and the exit code is 130.
    pub fn new(task: MujocoTask, spec: PolicySpec, track_stats: bool) -> Self {
        use nix::sys::signal::{SaFlags, SigAction, SigHandler, SigSet, Signal, sigaction};
        let action = SigAction::new(SigHandler::Handler(request_stop), SaFlags::SA_RESTART, SigSet::empty());
        for sig in [Signal::SIGINT, Signal::SIGTERM] {
            // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
            let _ = unsafe { sigaction(sig, &action) };
        }
        // A signal that came before this handler took over (iceoryx2's held it) still stops.
        if hdca_farm::stop::termination_requested() {
            STOP_REQUESTED.store(true, std::sync::atomic::Ordering::Relaxed);
        }
        Self { base: vec![0.0; spec.num_params()], runner: Runner::new(task, spec, track_stats) }
    }
}

impl Evaluator for InProcess {
    fn evaluate(
        &mut self,
        proposal: &Proposal,
        params: &[f64],
        norm: Option<&Normalizer>,
    ) -> anyhow::Result<Vec<EvalResult>> {
        self.base.copy_from_slice(params);
        let mut results = Vec::with_capacity(proposal.evals.len());
        for req in &proposal.evals {
            if STOP_REQUESTED.load(std::sync::atomic::Ordering::Relaxed) {
                return Err(hdca_farm::FarmError::Interrupted.into());
            }
            results.push(self.runner.evaluate_request(&mut self.base, req.block_in(proposal), req, norm));
        }
        for (req, r) in proposal.evals.iter().zip(&mut results) {
            if let Some(x) = r.returns.iter().find(|x| !x.is_finite()) {
                // A diverged policy: a failed evaluation, exactly as on the farm (where it is
                // first redone on other workers, which compute the same bits).
                tracing::warn!(request = req.index, "a non-finite return ({x}); recorded as a failed evaluation");
                *r = EvalResult::failed();
            }
        }
        Ok(results)
    }
}

/// Evaluation on a farm of worker processes.
pub struct OnFarm(pub hdca_farm::Farm);

impl Evaluator for OnFarm {
    fn evaluate(
        &mut self,
        proposal: &Proposal,
        params: &[f64],
        norm: Option<&Normalizer>,
    ) -> anyhow::Result<Vec<EvalResult>> {
        Ok(self.0.evaluate(proposal, params, norm)?)
    }
    fn farm(&self) -> Option<&hdca_farm::Farm> {
        Some(&self.0)
    }
    fn farm_mut(&mut self) -> Option<&mut hdca_farm::Farm> {
        Some(&mut self.0)
    }
}

/// How a training run ended.
pub struct Summary {
    /// Final iteration counter.
    pub iterations: u64,
    /// The last iteration's record.
    pub last: Option<LastRecord>,
    /// Run directory.
    pub run_dir: PathBuf,
    /// The run had already finished before this session (a `resume` with nothing left to do).
    pub already_finished: bool,
}

/// What the summary says of the last iteration: from its report, or, for a run that finished
/// in an earlier session, from its line in metrics.jsonl.
#[derive(Clone, Debug, PartialEq)]
pub struct LastRecord {
    /// Mean return of the current policy.
    pub mean: f64,
    /// Its standard deviation.
    pub std: f64,
    /// Why the run stopped, if it did.
    pub stop: Option<String>,
    /// [`verified_json`] of the stop.
    pub verified: serde_json::Value,
    /// Env steps spent.
    pub env_steps: u64,
}

impl LastRecord {
    /// The record of an iteration's report.
    pub fn of(r: &IterationReport) -> LastRecord {
        LastRecord {
            mean: r.current.mean,
            std: r.current.std(),
            stop: r.stop.as_ref().map(|s| s.to_string()),
            verified: verified_json(r.stop.as_ref()),
            env_steps: r.env_steps,
        }
    }

    /// The record of a metrics.jsonl line (None if it lacks the fields).
    pub fn of_line(line: &serde_json::Value) -> Option<LastRecord> {
        Some(LastRecord {
            mean: line["mean"].as_f64()?,
            std: line["std"].as_f64()?,
            stop: line["stop"].as_str().map(str::to_string),
            verified: line["verified"].clone(),
            env_steps: line["env_steps"].as_u64()?,
        })
    }
}

/// An optimizer with the bookkeeping that survives a resume.
pub struct Session {
    /// The optimizer.
    pub opt: Hdca,
    /// Best mean − std so far.
    pub best_score: Option<f64>,
    /// Wall time of earlier sessions.
    pub elapsed_before: f64,
    /// Worker restarts of earlier sessions.
    pub restarts_before: u64,
    /// Jobs re-queued in earlier sessions.
    pub requeued_before: u64,
}

/// A fresh run into `run_dir`.
pub fn fresh_session(settings: &Settings, spec: &PolicySpec, run_dir: &Path) -> anyhow::Result<Session> {
    std::fs::create_dir_all(run_dir).with_context(|| format!("creating run directory {}", run_dir.display()))?;
    if !checkpoint::list(run_dir).is_empty() {
        return Err(crate::UserError(format!(
            "{} already holds a run; continue it with `hdca-farm resume {}` or pick another --run-dir",
            run_dir.display(),
            run_dir.display()
        ))
        .into());
    }
    write_atomic(&RunDir::at(run_dir).config(), settings.resolved_toml().as_bytes())?;
    let metrics = RunDir::at(run_dir).metrics();
    std::fs::File::create(&metrics).with_context(|| format!("creating {}", metrics.display()))?;
    let obs_dim = settings.normalize.then_some(spec.obs_dim);
    let opt = Hdca::new(settings.hdca.clone(), spec.initial_params(settings.hdca.seed), obs_dim)
        .map_err(|e| crate::UserError(e.to_string()))?;
    PolicyTask::of(settings).file(spec, opt.params(), None).write(&RunDir::at(run_dir).policy())?;
    Ok(Session { opt, best_score: None, elapsed_before: 0.0, restarts_before: 0, requeued_before: 0 })
}

/// A run's optimizer and bookkeeping restored from its checkpoint, before anything is written:
/// the caller may find that it has nothing left to do ([`Hdca::stopped`]).
pub fn restored_session(ckpt: Checkpoint) -> anyhow::Result<Session> {
    let opt = Hdca::restore(ckpt.optimizer).map_err(|e| crate::UserError(e.to_string()))?;
    Ok(Session {
        opt,
        best_score: ckpt.best_score,
        elapsed_before: ckpt.elapsed_s,
        restarts_before: ckpt.worker_restarts,
        requeued_before: ckpt.jobs_requeued,
    })
}

/// Drop the metrics lines of iterations a restored session's checkpoint predates: they were
/// written after it, by an iteration that is about to run again identically. Only for a session
/// that goes on (a finished run keeps every line). The file is streamed, line by line.
pub fn drop_lines_after(run_dir: &Path, s: &Session) -> anyhow::Result<()> {
    use std::io::BufRead;
    let metrics_path = RunDir::at(run_dir).metrics();
    let file = match std::fs::File::open(&metrics_path) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(e).with_context(|| format!("reading {}", metrics_path.display())),
    };
    let mut kept = Vec::new();
    for line in std::io::BufReader::new(file).lines() {
        let line = line.with_context(|| format!("reading {}", metrics_path.display()))?;
        let iteration = serde_json::from_str::<serde_json::Value>(&line).ok().and_then(|v| v["iteration"].as_u64());
        if iteration.is_some_and(|i| i < s.opt.iteration()) {
            kept.extend_from_slice(line.as_bytes());
            kept.push(b'\n');
        }
    }
    write_atomic(&metrics_path, &kept)
}

/// The last record of metrics.jsonl, streamed (None for an empty or unreadable file).
pub fn last_metrics_line(run_dir: &Path) -> Option<serde_json::Value> {
    use std::io::BufRead;
    let file = std::fs::File::open(RunDir::at(run_dir).metrics()).ok()?;
    std::io::BufReader::new(file)
        .lines()
        .map_while(Result::ok)
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(&l).ok())
        .last()
}

fn write_checkpoint(
    settings: &Settings,
    run_dir: &Path,
    s: &Session,
    elapsed: f64,
    ev: &dyn Evaluator,
) -> anyhow::Result<()> {
    let (r, q) = fault_counters(ev);
    let ckpt = Checkpoint {
        format: checkpoint::CHECKPOINT_FORMAT.into(),
        version: checkpoint::CHECKPOINT_VERSION,
        config: settings.resolved.clone(),
        optimizer: s.opt.state(),
        best_score: s.best_score,
        elapsed_s: elapsed,
        worker_restarts: s.restarts_before + r,
        jobs_requeued: s.requeued_before + q,
    };
    checkpoint::write(run_dir, &ckpt)?;
    Ok(())
}

/// Run iterations until the optimizer stops (or evaluation fails), checkpointing after each.
pub fn run(
    settings: &Settings,
    spec: &PolicySpec,
    run_dir: &Path,
    mut s: Session,
    evaluator: &mut dyn Evaluator,
) -> anyhow::Result<Summary> {
    let task_name = settings.task.to_string();
    let policy_task = PolicyTask::of(settings);
    let started = Instant::now();
    let identity = RunDirIdentity::of(run_dir).context("the run directory's lock file is gone")?;
    let metrics_path = RunDir::at(run_dir).metrics();
    let mut metrics = std::fs::OpenOptions::new()
        .append(true)
        .create(true)
        .open(&metrics_path)
        .with_context(|| format!("opening {}", metrics_path.display()))?;
    write_checkpoint(settings, run_dir, &s, s.elapsed_before, evaluator)?;
    let mut last = None;
    let mut curve = crate::curves::CurveTicker::default();
    let mut scalars = crate::tensorboard::Scalars::open(run_dir, s.opt.iteration());
    let budget = Budget::new(&settings.hdca.termination, s.opt.iteration(), s.opt.state().env_steps);
    let tty = show_progress(evaluator, s.opt.iteration());
    tracing::info!(task = %task_name, algo = %settings.hdca.algorithm, params = spec.num_params(),
                   iteration = s.opt.iteration(), run_dir = %run_dir.display(), "training");
    write_live(run_dir, evaluator);
    if let Some(farm) = evaluator.farm_mut() {
        farm.wait_for_workers()?;
    }

    // Evaluation time and rollouts of the iteration's rounds so far (an iteration may take
    // several ask/tell rounds: confirmation, screening, verification).
    let (mut iter_secs, mut iter_rollouts, mut iter_evals) = (0.0f64, 0usize, 0u64);
    let mut round1: Option<(Vec<f64>, Option<Normalizer>, u64)> = None;
    while let Ok(proposal) = s.opt.ask() {
        let norm = s.opt.obs_stats().map(Normalizer::from_stats);
        let params_before = s.opt.params().to_vec();
        let count_before = s.opt.obs_stats().map_or(0, |st| st.count);
        // θ^i and its normalisation, as of the iteration's first round (they do not change
        // until the iteration ends).
        round1.get_or_insert_with(|| (params_before.clone(), norm.clone(), count_before));
        let t0 = Instant::now();
        let results = match evaluator.evaluate(&proposal, &params_before, norm.as_ref()) {
            Ok(r) => r,
            Err(e) => {
                let interrupted = e
                    .downcast_ref::<hdca_farm::FarmError>()
                    .is_some_and(|f| matches!(f, hdca_farm::FarmError::Interrupted));
                let state = if interrupted { "interrupted" } else { "failed" };
                let note = "stopped during this iteration; `hdca-farm resume` continues from the last checkpoint";
                let elapsed = s.elapsed_before + started.elapsed().as_secs_f64();
                write_stopped(run_dir, (state, s.opt.iteration(), note), &e, elapsed)?;
                curve.tick(run_dir, true);
                return Err(e);
            }
        };
        iter_secs += t0.elapsed().as_secs_f64();
        iter_rollouts += proposal.evals.iter().map(|e| e.seeds.len()).sum::<usize>();
        iter_evals += proposal.evals.len() as u64;
        let report = s.opt.tell(&results).context("optimizer rejected the results")?;
        if report.round_pending {
            // Same iteration, one more round. Nothing is recorded until the iteration ends (a
            // resume re-runs all of its rounds identically).
            continue;
        }
        identity.check(run_dir)?;
        let (params_before, norm, count_before) = round1.take().expect("set in the first round");
        let (eval_secs, rollouts_this) = (std::mem::take(&mut iter_secs), std::mem::take(&mut iter_rollouts) as f64);
        let total_elapsed = s.elapsed_before + started.elapsed().as_secs_f64();
        let score = report.current.mean - report.current.std();
        // θ^i (the policy just measured) is what the score belongs to.
        if s.best_score.is_none_or(|b| score > b) {
            s.best_score = Some(score);
            policy_task
                .file(spec, &params_before, norm.as_ref().map(|n| (n, count_before)))
                .write(&RunDir::at(run_dir).best())?;
        }
        write_policy(&policy_task, spec, &s.opt, run_dir)?;
        let (restarts, requeued) = fault_counters(evaluator);
        let line = MetricsLine {
            rollouts_per_s: rollouts_this / eval_secs.max(1e-9),
            env_steps_per_s: report.iteration_env_steps as f64 / eval_secs.max(1e-9),
            worker_restarts: s.restarts_before + restarts,
            jobs_requeued: s.requeued_before + requeued,
            workers: evaluator.farm().map(hdca_farm::Farm::events),
            ..MetricsLine::of(&report, total_elapsed)
        };
        // Through a JSON value: its keys come out sorted, as every earlier line's did, and the
        // TensorBoard writer reads the same value.
        let line = serde_json::to_value(&line).context("encoding a metrics.jsonl line")?;
        writeln!(metrics, "{line}")
            .and_then(|_| metrics.flush())
            .with_context(|| format!("appending to {}", metrics_path.display()))?;
        scalars.write(&line);
        let evals = std::mem::take(&mut iter_evals);
        if evals > 0 && u64::from(report.failed_evaluations) >= evals {
            // Nothing of this iteration could be simulated, so no later one can learn: an env
            // that raises on every step, a wrong shape, workers that exit. Stop and say so
            // rather than spend the budget and call the run finished. The checkpoint before
            // this iteration stays the newest, so a fixed env resumes from there.
            let e = anyhow::anyhow!(
                "every evaluation of iteration {} failed ({evals} of {evals}): the task cannot be simulated as \
                 configured; {} names each failure",
                report.iteration,
                RunDir::at(run_dir).log().display()
            );
            let note = "every evaluation failed; fix the task or its workers, then `hdca-farm resume`";
            write_stopped(run_dir, ("failed", report.iteration, note), &e, total_elapsed)?;
            curve.tick(run_dir, true);
            return Err(e);
        }
        write_checkpoint(settings, run_dir, &s, total_elapsed, evaluator)?;
        write_live(run_dir, evaluator);
        curve.tick(run_dir, false);
        if tty {
            eprint!("\r\x1b[2K");
        }
        let eta = budget.eta(report.iteration + 1, report.env_steps, started.elapsed().as_secs_f64());
        let _ = writeln!(
            crate::log::Tee,
            "{}",
            iteration_line(&report, rollouts_this / eval_secs.max(1e-9), total_elapsed, eta)
        );
        let stop = report.stop.clone();
        last = Some(report);
        if let Some(reason) = stop {
            tracing::info!(%reason, "run finished");
            break;
        }
    }
    mark_finished(run_dir, &s.opt, s.elapsed_before + started.elapsed().as_secs_f64())?;
    curve.tick(run_dir, true);
    Ok(Summary {
        iterations: s.opt.iteration(),
        last: last.as_ref().map(LastRecord::of),
        run_dir: run_dir.to_path_buf(),
        already_finished: false,
    })
}

/// A live progress bar when a person watches (stderr is a terminal); plain per-iteration lines
/// otherwise. Returns whether the bar is on.
fn show_progress(evaluator: &mut dyn Evaluator, first: u64) -> bool {
    let tty = std::io::IsTerminal::is_terminal(&std::io::stderr());
    if !tty {
        return false;
    }
    let iteration = std::rc::Rc::new(std::cell::Cell::new(first));
    let it = iteration.clone();
    let bar = Box::new(move |done: usize, total: usize| {
        let width = 30;
        let filled = done * width / total.max(1);
        eprint!(
            "\r\x1b[2K  iter {:>4} [{}{}] {done}/{total} evaluations",
            it.get(),
            "#".repeat(filled),
            "-".repeat(width - filled)
        );
        if done == total {
            it.set(it.get() + 1);
        }
    });
    // The farm reports as results arrive; in process the per-iteration lines suffice.
    if let Some(farm) = evaluator.farm_mut() {
        farm.progress = Some(bar);
    }
    true
}

/// status.json of a session that stopped short: its (state, iteration, note), the error, the
/// run's wall time.
fn write_stopped(
    run_dir: &Path,
    (state, iteration, note): (&str, u64, &str),
    e: &anyhow::Error,
    elapsed: f64,
) -> anyhow::Result<()> {
    let status = json!({ "state": state, "iteration": iteration, "note": note, "error": format!("{e:#}"), "elapsed_s": elapsed });
    write_atomic(&RunDir::at(run_dir).status(), format!("{status:#}\n").as_bytes())
}

/// What a run's policy files say of its task: its name, and a native task's changed arguments
/// with the reset rule they give ([`PolicyFile::task_options`]), so that a policy file alone
/// rebuilds the task it was trained on (`hdca_farm.load_policy(...).make_env()`).
struct PolicyTask {
    name: String,
    options: Option<serde_json::Value>,
}

impl PolicyTask {
    fn of(settings: &Settings) -> Self {
        let options = settings
            .task
            .native_task()
            .filter(|t| !t.options.is_default())
            .map(|t| json!({"kwargs": t.options.changed_json(), "reset": t.reset}));
        PolicyTask { name: settings.task.to_string(), options }
    }

    fn file(&self, spec: &PolicySpec, params: &[f64], norm: Option<(&Normalizer, u64)>) -> PolicyFile {
        PolicyFile::from_params(&self.name, spec, params, norm).with_task_options(self.options.clone())
    }
}

/// policy.json: θ after the iteration, with its normalisation.
fn write_policy(task: &PolicyTask, spec: &PolicySpec, opt: &Hdca, run_dir: &Path) -> anyhow::Result<()> {
    let norm = opt.obs_stats().map(Normalizer::from_stats);
    let count = opt.obs_stats().map_or(0, |st| st.count);
    task.file(spec, opt.params(), norm.as_ref().map(|n| (n, count))).write(&RunDir::at(run_dir).policy())?;
    Ok(())
}

/// The per-iteration line of the log and the terminal.
fn iteration_line(report: &IterationReport, rollouts_per_s: f64, total_elapsed: f64, eta: Option<f64>) -> String {
    format!(
        "iter {:>4} | return {:>9.2} ± {:<8.2} | {} | margin {:>8} | {:>6.2}M steps | {:>7.0} rollouts/s | {}{}",
        report.iteration,
        report.current.mean,
        report.current.std(),
        if report.accepted { "accepted" } else { "kept    " },
        // No test ran (nothing to confirm), or every sample had zero variance: no number.
        if report.best_margin.is_finite() { format!("{:+.3}", report.best_margin) } else { "n/a".into() },
        report.env_steps as f64 / 1e6,
        rollouts_per_s,
        hms(total_elapsed),
        eta.map_or(String::new(), |eta| format!(" | budget spent in ≤ {}", hms(eta))),
    )
}

/// The run's budgets (iterations, env steps) as this session found them: what the progress
/// line's time-to-budget is computed from. The run may stop sooner, on its target.
#[derive(Clone, Copy, Debug)]
pub struct Budget {
    max_iterations: Option<u64>,
    max_env_steps: Option<u64>,
    start: f64,
}

impl Budget {
    /// The budgets, and the fraction of them spent when the session started.
    pub fn new(t: &hdca_core::config::Termination, iteration: u64, env_steps: u64) -> Budget {
        let mut b = Budget { max_iterations: t.max_iterations, max_env_steps: t.max_env_steps, start: 0.0 };
        b.start = b.spent(iteration, env_steps).unwrap_or(0.0);
        b
    }

    /// The larger fraction of a budget spent (the one that will end the run first).
    fn spent(&self, iterations_done: u64, env_steps: u64) -> Option<f64> {
        let f = |done: u64, limit: Option<u64>| limit.filter(|&l| l > 0).map(|l| done as f64 / l as f64);
        match (f(iterations_done, self.max_iterations), f(env_steps, self.max_env_steps)) {
            (Some(a), Some(b)) => Some(a.max(b)),
            (a, b) => a.or(b),
        }
    }

    /// Seconds until a budget is spent at this session's pace so far; None without a budget or
    /// before any progress.
    pub fn eta(&self, iterations_done: u64, env_steps: u64, session_secs: f64) -> Option<f64> {
        let now = self.spent(iterations_done, env_steps)?.min(1.0);
        (now > self.start).then(|| session_secs * (1.0 - now) / (now - self.start))
    }
}

/// `status.json` of a run that has stopped for good (its budget, or its target).
pub fn mark_finished(run_dir: &Path, opt: &Hdca, elapsed_s: f64) -> anyhow::Result<()> {
    let status = json!({
        "state": "finished",
        "iteration": opt.iteration(),
        "stop": opt.stopped().map(|r| r.to_string()),
        "verified": verified_json(opt.stopped()),
        "env_steps": opt.state().env_steps,
        "verification_env_steps": opt.verification_env_steps(),
        "elapsed_s": elapsed_s,
    });
    write_atomic(&RunDir::at(run_dir).status(), format!("{status:#}\n").as_bytes())
}

/// `status.json` at the start of a session: "running", until the session records how it ended.
/// A session that never gets to say (SIGKILL, power loss) leaves "running" without a live lock,
/// which `status` reports as unknown, not as the previous session's state.
pub fn mark_running(run_dir: &Path, iteration: u64) -> anyhow::Result<()> {
    let status = json!({"state": "running", "iteration": iteration, "pid": std::process::id()});
    write_atomic(&RunDir::at(run_dir).status(), format!("{status:#}\n").as_bytes())
}

/// Record how a session that failed ended, unless it already did (an evaluation that failed
/// writes its own status, with the iteration). Best effort: the disk may be what failed.
pub fn mark_failed(run_dir: &Path, e: &anyhow::Error) {
    let path = RunDir::at(run_dir).status();
    let current: Option<serde_json::Value> =
        std::fs::read_to_string(&path).ok().and_then(|t| serde_json::from_str(&t).ok());
    if current.as_ref().is_some_and(|c| c["state"] != "running") {
        return;
    }
    let interrupted =
        e.downcast_ref::<hdca_farm::FarmError>().is_some_and(|f| matches!(f, hdca_farm::FarmError::Interrupted));
    let status = json!({
        "state": if interrupted { "interrupted" } else { "failed" },
        "iteration": current.as_ref().map(|c| c["iteration"].clone()),
        "note": "`hdca-farm resume` continues from the last checkpoint",
        "error": format!("{e:#}"),
    });
    if let Err(w) = write_atomic(&path, format!("{status:#}\n").as_bytes()) {
        tracing::error!("cannot record the failure in {}: {w:#}", path.display());
    }
}

/// The identity (device, inode) of a run directory's lock file when the session took it: a
/// directory deleted and recreated under a live run (and maybe locked by a second supervisor)
/// has another one, and this session must stop rather than write into it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RunDirIdentity(u64, u64);

impl RunDirIdentity {
    /// The identity now.
    pub fn of(run_dir: &Path) -> Option<RunDirIdentity> {
        use std::os::unix::fs::MetadataExt;
        std::fs::metadata(RunDir::at(run_dir).lock()).ok().map(|m| RunDirIdentity(m.dev(), m.ino()))
    }

    /// An error unless the directory is still the one this session locked.
    pub fn check(&self, run_dir: &Path) -> anyhow::Result<()> {
        if Self::of(run_dir) != Some(*self) {
            anyhow::bail!(
                "the run directory {} was removed or replaced while this run was live; stopping without \
                 writing into it (this session's last checkpoint went with the old directory)",
                run_dir.display()
            );
        }
        Ok(())
    }
}

/// `live.json`: who runs this directory now (read by `status`).
fn write_live(run_dir: &Path, ev: &dyn Evaluator) {
    let (r, q) = fault_counters(ev);
    let doc = json!({"supervisor_pid": std::process::id(), "run_id": ev.farm().map(hdca_farm::Farm::run_id),
                     "worker_pids": ev.farm().map_or(vec![], hdca_farm::Farm::worker_pids),
                     "worker_restarts_this_session": r, "jobs_requeued_this_session": q});
    let _ = write_atomic(&RunDir::at(run_dir).live(), format!("{doc:#}\n").as_bytes());
}

/// Whether a stop was a verified one: null while not stopped at the target, else `false` (the
/// paper's unverified rule) or the verification (episodes, mean, std, mean − std).
pub fn verified_json(stop: Option<&hdca_core::StopReason>) -> serde_json::Value {
    match stop {
        Some(hdca_core::StopReason::TargetReached { verified: Some(v), .. }) => json!({
            "episodes": v.episodes, "mean": v.mean, "std": v.std, "mean_minus_std": v.mean - v.std,
        }),
        Some(hdca_core::StopReason::TargetReached { verified: None, .. }) => json!(false),
        _ => serde_json::Value::Null,
    }
}

/// `HH:MM:SS`.
pub fn hms(secs: f64) -> String {
    let s = secs as u64;
    format!("{:02}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
}

#[cfg(test)]
mod budget_tests {
    use super::Budget;
    use hdca_core::config::Termination;

    #[test]
    fn time_to_budget_follows_the_budget_that_ends_first() {
        let t = Termination { target: None, max_iterations: Some(100), max_env_steps: Some(1_000_000) };
        // Resumed at iteration 10 with 0.5M steps: env steps are the nearer budget (50% spent).
        let b = Budget::new(&t, 10, 500_000);
        assert_eq!(b.eta(10, 500_000, 5.0), None);
        // 10% more of the env-step budget in 20 s: 40% left, 80 s.
        assert!((b.eta(12, 600_000, 20.0).unwrap() - 80.0).abs() < 1e-9);
        assert_eq!(Budget::new(&Termination::default(), 0, 0).eta(5, 10, 1.0), None);
        assert_eq!(b.eta(20, 1_200_000, 30.0), Some(0.0));
    }
}
