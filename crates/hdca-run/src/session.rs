//! A session of a run, fresh or resumed: the resume policy (which checkpoint, which config,
//! what may change), the choice of evaluator (in process or a farm of worker processes), and
//! the status it leaves behind.

use std::path::{Path, PathBuf};

use hdca_tasks::{TaskRef, models_dir};

use crate::log::log_to_run_dir;
use crate::settings::{self, Overrides, Settings};
use crate::train::{self, Summary};
use crate::{RunDir, UserError, checkpoint};

/// Worker slots (spawned plus external) a farm may have: each is a process with a MuJoCo model
/// (tens of MB) and a pair of iceoryx2 services, and a 2-core machine is full at 2.
pub const MAX_WORKER_SLOTS: usize = 256;

/// A new run (`start`, or `train` with `workers == 0`): settings, lock, log, first state.
/// Which workers a session has: spawned, reserved for attaching, and how many to wait for.
#[derive(Clone, Default)]
pub struct Shape {
    /// Worker processes to start.
    pub workers: usize,
    /// Slots kept for workers that attach on their own.
    pub external: usize,
    /// Workers (spawned plus attached, plus those of remote hosts) to wait for before the first
    /// iteration.
    pub wait_workers: usize,
    /// Remote hosts serve the run too, through the link this builds once the farm exists.
    pub remote: Option<RemoteHook>,
}

/// Builds the link to remote hosts for a farm (hdca-cli's `--listen`, in builds with remote
/// hosts: hdca-remote's Zenoh head). This crate knows only the farm's [`hdca_farm::Remote`].
pub type RemoteHook = std::sync::Arc<dyn Fn(&mut hdca_farm::Farm) -> anyhow::Result<Box<dyn hdca_farm::Remote>>>;

impl Shape {
    /// The documented limits, and a wait that the slots can satisfy.
    pub fn check(&self) -> Result<(), UserError> {
        for (flag, n) in [("--workers", self.workers), ("--external", self.external)] {
            if n > MAX_WORKER_SLOTS {
                return Err(UserError(format!("{flag} {n} is above the limit of {MAX_WORKER_SLOTS} worker slots")));
            }
        }
        if self.workers + self.external > MAX_WORKER_SLOTS {
            return Err(UserError(format!(
                "--workers {} + --external {} is above the limit of {MAX_WORKER_SLOTS} worker slots",
                self.workers, self.external
            )));
        }
        if self.wait_workers > self.workers + self.external && self.remote.is_none() {
            return Err(UserError(format!(
                "--wait-workers {} exceeds the {} worker slots (--workers {} + --external {})",
                self.wait_workers,
                self.workers + self.external,
                self.workers,
                self.external
            )));
        }
        Ok(())
    }

    /// In-process training exists only for native tasks (a head with remote hosts and no
    /// workers of its own trains on theirs).
    pub fn check_task(&self, task: &TaskRef) -> Result<(), UserError> {
        if self.workers + self.external == 0 && self.remote.is_none() && task.native().is_none() {
            return Err(UserError(format!(
                "{task} runs only on Python workers: use `start` (with --workers or --external), not in-process training"
            )));
        }
        Ok(())
    }
}

/// The default run directory: `runs/<task>-<algo>-seed<seed>`.
pub fn default_run_dir(s: &Settings) -> PathBuf {
    // gym:module:Class names carry ':' (and could carry '/'): keep the folder name plain.
    let task = s.task.name().replace([':', '/'], "-");
    PathBuf::from(format!("runs/{task}-{}-seed{}", s.hdca.algorithm, s.hdca.seed))
}

/// A new run (`start`, or `train` with no workers): settings, lock, log, first state, then the
/// session.
pub fn start(overrides: &Overrides, run_dir: Option<PathBuf>, shape: Shape) -> anyhow::Result<Summary> {
    shape.check()?;
    let settings = Settings::resolve(overrides)?;
    // Before the run directory exists: a refused run must leave nothing behind.
    shape.check_task(&settings.task)?;
    let dir = run_dir.unwrap_or_else(|| default_run_dir(&settings));
    if !checkpoint::list(&dir).is_empty() {
        return Err(UserError(format!(
            "{} already holds a run; continue it with `hdca-farm resume {}` or pick another --run-dir",
            dir.display(),
            dir.display()
        ))
        .into());
    }
    if let Some(why) = RunDir::at(&dir).refusal_for_new_run() {
        return Err(UserError(why).into());
    }
    let _lock = checkpoint::RunLock::acquire(&dir)?;
    log_to_run_dir(&dir)?;
    let spec = spec_of(&settings)?;
    let session = train::fresh_session(&settings, &spec, &dir)?;
    run_session(&settings, &spec, &dir, session, shape)
}

/// What `resume` may change.
#[derive(Clone, Copy, Debug, Default)]
pub struct ResumeOptions {
    /// New iteration limit (counts all iterations of the run).
    pub max_iterations: Option<u64>,
    /// New environment-step budget.
    pub max_env_steps: Option<u64>,
    /// Continue with an edited config.toml.
    pub force_config: bool,
}

/// Continue a stopped or killed run from its newest checkpoint. The config it continues with is
/// the checkpoint's, unless `force_config` takes the edited file (the seed never changes); the
/// limits may be raised.
pub fn resume(run_dir: &Path, shape: Shape, opts: ResumeOptions) -> anyhow::Result<Summary> {
    shape.check()?;
    // Check before locking: the lock file must not create a directory for a typo.
    if !RunDir::at(run_dir).config().is_file() {
        return Err(UserError(format!("{} is not a run directory (no config.toml)", run_dir.display())).into());
    }
    let _lock = checkpoint::RunLock::acquire(run_dir)?;
    log_to_run_dir(run_dir)?;
    let cfg_path = RunDir::at(run_dir).config();
    let file_cfg = settings::RunConfig::read(&cfg_path)?;
    let (path, mut ckpt) = checkpoint::newest(run_dir)?;
    if file_cfg.without_stop() != ckpt.config.without_stop() {
        if !opts.force_config {
            return Err(UserError(format!(
                "{} differs from the configuration checkpoint {} was written with; \
                 restore it, or pass --force-config to continue with the edited file",
                cfg_path.display(),
                path.display()
            ))
            .into());
        }
        tracing::warn!("continuing with the edited {}", cfg_path.display());
    }
    let cfg = if opts.force_config { file_cfg } else { ckpt.config.clone() };
    let task = settings::resolve_task_section(&cfg.task)?;
    let mut settings = Settings::from_run_config(task, cfg)?;
    let mut termination = ckpt.optimizer.config.termination.clone();
    if opts.max_iterations.is_some() {
        termination.max_iterations = opts.max_iterations;
    }
    if opts.max_env_steps.is_some() {
        termination.max_env_steps = opts.max_env_steps;
    }
    if opts.max_iterations == Some(0) {
        return Err(UserError("--max-iterations must be at least 1".into()).into());
    }
    if opts.force_config {
        // The edited hyperparameters take over; the seed and counters continue. A new
        // seed would silently be ignored (every draw so far came from the old one).
        if settings.hdca.seed != ckpt.optimizer.config.seed {
            return Err(UserError(format!(
                "{} sets seed {}, but the run's checkpoints were drawn with seed {}: a run keeps its seed \
                 (start a new run for another one)",
                cfg_path.display(),
                settings.hdca.seed,
                ckpt.optimizer.config.seed
            ))
            .into());
        }
        let mut c = settings.hdca.clone();
        c.seed = ckpt.optimizer.config.seed;
        ckpt.optimizer.config = c;
    }
    settings.hdca.termination = termination.clone();
    let spec = spec_of(&settings)?;
    if ckpt.optimizer.params.len() != spec.num_params() {
        return Err(UserError(format!(
            "checkpoint {} holds {} parameters, the configured policy has {}",
            path.display(),
            ckpt.optimizer.params.len(),
            spec.num_params()
        ))
        .into());
    }
    let mut session = train::restored_session(ckpt)?;
    session.opt.set_termination(termination);
    if let Some(reason) = session.opt.stopped() {
        // Nothing left to do: say so, and touch no record. Only a session killed after its last
        // checkpoint and before it wrote how it ended left status.json saying otherwise.
        let last = train::last_metrics_line(run_dir);
        let status: Option<serde_json::Value> =
            std::fs::read_to_string(RunDir::at(run_dir).status()).ok().and_then(|t| serde_json::from_str(&t).ok());
        if status.as_ref().is_none_or(|s| s["state"] != "finished") {
            train::mark_finished(run_dir, &session.opt, session.elapsed_before)?;
        }
        eprintln!(
            "{} already finished at iteration {}: {reason}; nothing to resume{}",
            run_dir.display(),
            session.opt.iteration(),
            match reason {
                hdca_core::StopReason::TargetReached { .. } => String::new(),
                _ => " (raise --max-iterations or --max-env-steps to continue it)".into(),
            }
        );
        return Ok(train::Summary {
            iterations: session.opt.iteration(),
            last: last.as_ref().and_then(train::LastRecord::of_line),
            run_dir: run_dir.to_path_buf(),
            already_finished: true,
        });
    }
    tracing::info!(checkpoint = %path.display(), iteration = session.opt.iteration(), "resuming");
    train::drop_lines_after(run_dir, &session)?;
    run_session(&settings, &spec, run_dir, session, shape)
}

/// The run's policy shape with the task's action bounds (the MuJoCo model's, or the probed ones).
pub fn spec_of(settings: &Settings) -> anyhow::Result<hdca_policy::PolicySpec> {
    match &settings.task {
        TaskRef::Native(t) => Ok(t.load()?.policy_spec(settings.arch)),
        TaskRef::Gym(g) => Ok(g.policy_spec(settings.arch)),
    }
}

/// Run a session in process (`workers == 0`) or on a farm, then print the summary.
pub fn run_session(
    settings: &Settings,
    spec: &hdca_policy::PolicySpec,
    dir: &std::path::Path,
    session: train::Session,
    shape: Shape,
) -> anyhow::Result<Summary> {
    shape.check_task(&settings.task)?;
    train::mark_running(dir, session.opt.iteration())?;
    farm_or_in_process(settings, spec, dir, session, shape).inspect_err(|e| train::mark_failed(dir, e))
}

fn farm_or_in_process(
    settings: &Settings,
    spec: &hdca_policy::PolicySpec,
    dir: &std::path::Path,
    session: train::Session,
    shape: Shape,
) -> anyhow::Result<train::Summary> {
    let Shape { workers, external, wait_workers, remote } = shape;
    let summary = if let (0, 0, Some(task), None) = (workers, external, settings.task.native(), &remote) {
        let task = task.load(&models_dir())?;
        let mut evaluator = train::InProcess::new(task, spec.clone(), settings.normalize);
        train::run(settings, spec, dir, session, &mut evaluator)?
    } else {
        let farm = hdca_farm::Farm::start(hdca_farm::FarmOptions {
            external,
            min_ready: wait_workers,
            normalize: settings.normalize,
            remote_hosts: remote.is_some(),
            ..hdca_farm::FarmOptions::new(settings.task.clone(), spec.clone(), workers, worker_exe())
        })?;
        let mut farm = farm;
        if let Some(make) = remote {
            let link = make(&mut farm)?;
            farm.attach_remote(link);
        }
        let mut evaluator = train::OnFarm(farm);
        let summary = train::run(settings, spec, dir, session, &mut evaluator)?;
        evaluator.0.shutdown();
        summary
    };
    Ok(summary)
}

/// The executable workers are started from: this very binary image. /proc/self/exe stays valid
/// even if the file is replaced or deleted during a long run (a rebuild, an upgrade), so
/// replacement workers always speak the supervisor's protocol.
pub fn worker_exe() -> PathBuf {
    let proc_exe = PathBuf::from("/proc/self/exe");
    if proc_exe.exists() { proc_exe } else { std::env::current_exe().unwrap_or(proc_exe) }
}
