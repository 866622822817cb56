//! `hdca-farm`: train control policies with Hypothesis-test Driven Coordinate Ascent.
//!
//! This binary is thin: it parses arguments, resolves settings once, sets up logging, calls the
//! library code, and maps errors to exit codes in one place (0 ok, 1 runtime failure, 2 bad
//! input: flags, config files, policy files).

mod bench;
mod checkpoint;
mod eval;
mod settings;
mod status;
mod train;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use hdca_core::Algorithm;
use hdca_policy::Architecture;
use hdca_tasks::{TaskRef, models_dir};

use settings::{Overrides, Settings};

/// An error in what the user gave us (exit code 2).
#[derive(Debug)]
pub struct UserError(pub String);

impl std::fmt::Display for UserError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}
impl std::error::Error for UserError {}

#[derive(Parser)]
#[command(name = "hdca-farm", version, about = "Train control policies with Hypothesis-test Driven Coordinate Ascent")]
struct Cli {
    /// Log level; RUST_LOG takes precedence when set.
    #[arg(long, global = true, default_value = "info",
          value_parser = ["error", "warn", "info", "debug", "trace", "off"], ignore_case = true)]
    log_level: String,
    #[command(subcommand)]
    command: Command,
}

#[derive(clap::Args, Clone)]
struct RunArgs {
    /// Task: Hopper, Swimmer, HalfCheetah or Walker2d (native, Gymnasium v5 semantics), or
    /// gym:ID (a Gymnasium id) or gym:module:Class (Python workers), e.g. gym:LunarLanderContinuous-v3.
    #[arg(long)]
    env: Option<String>,
    /// TOML config file; its values override the task's defaults (configs/TASK.toml).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Directory for config, metrics.jsonl and policies (default runs/TASK-ALGO-seedSEED).
    #[arg(long)]
    run_dir: Option<PathBuf>,
    /// Run seed.
    #[arg(long)]
    seed: Option<u64>,
    /// Stop after this many iterations.
    #[arg(long)]
    max_iterations: Option<u64>,
    /// Stop once this many environment steps are spent.
    #[arg(long)]
    max_env_steps: Option<u64>,
    /// Stop when mean − std of the current policy reaches this (may be negative, e.g. Pendulum).
    #[arg(long, allow_negative_numbers = true)]
    target: Option<f64>,
    /// Candidates per iteration (n).
    #[arg(long)]
    candidates: Option<usize>,
    /// Rollouts per evaluation (M >= 2).
    #[arg(long)]
    rollouts: Option<usize>,
    /// Method: hdca, abca, or the baselines ars, es, gld.
    #[arg(long, value_parser = parse_algo)]
    algo: Option<Algorithm>,
}

#[derive(Subcommand)]
enum Command {
    /// Train on a farm of simulator processes (the main job).
    Start {
        #[command(flatten)]
        run: RunArgs,
        /// Simulator processes to fork (Rust workers; Python workers for gym: tasks).
        #[arg(long, default_value_t = 2)]
        workers: usize,
        /// Slots kept for Python workers that attach themselves: `python -m hdca_farm.worker --run RUN_DIR`.
        #[arg(long, default_value_t = 0)]
        external: usize,
        /// Start the first iteration only once this many workers (spawned + attached) are ready.
        #[arg(long, default_value_t = 0)]
        wait_workers: usize,
    },
    /// Benchmark the farm against the no-IPC limit (run through scripts/bench).
    #[command(hide = true)]
    Bench {
        #[arg(long, default_value = "Hopper")]
        env: String,
        #[arg(long, value_delimiter = ',', default_value = "1,2")]
        workers: Vec<usize>,
        #[arg(long, default_value_t = 8.0)]
        seconds: f64,
        #[arg(long, default_value_t = 3)]
        reps: usize,
    },
    /// One no-IPC stepping loop (used by `bench`).
    #[command(hide = true)]
    BenchLoop {
        #[arg(long)]
        env: String,
        #[arg(long)]
        seconds: f64,
        #[arg(long, default_value_t = 0)]
        offset: u64,
    },
    /// A farm worker (started by the supervisor; not for direct use).
    #[command(hide = true)]
    Worker {
        #[arg(long)]
        run_id: String,
        #[arg(long)]
        slot: u32,
        #[arg(long)]
        env: String,
        #[arg(long)]
        arch: String,
        #[arg(long)]
        normalize: bool,
    },
    /// Train in this process (no farm): the reference loop, handy for small runs and tests.
    Train(RunArgs),
    /// Continue a stopped or killed run from its newest checkpoint.
    Resume {
        /// The run directory.
        run_dir: PathBuf,
        /// Simulator processes to fork (0 with no --external = train in this process).
        #[arg(long, default_value_t = 2)]
        workers: usize,
        /// Slots kept for Python workers that attach themselves.
        #[arg(long, default_value_t = 0)]
        external: usize,
        /// Continue only once this many workers (spawned + attached) are ready.
        #[arg(long, default_value_t = 0)]
        wait_workers: usize,
        /// New iteration limit (counts all iterations of the run).
        #[arg(long)]
        max_iterations: Option<u64>,
        /// New environment-step budget.
        #[arg(long)]
        max_env_steps: Option<u64>,
        /// Resume even though the run directory's config.toml differs from the checkpoint's.
        #[arg(long)]
        force_config: bool,
    },
    /// Show where a run is: iteration, returns, whether a live supervisor owns it.
    Status {
        /// The run directory.
        run_dir: PathBuf,
        /// Print one JSON object instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Write a run's current policy (or its best with --best) to a policy file.
    Export {
        /// The run directory.
        run_dir: PathBuf,
        /// Output file.
        #[arg(long)]
        out: PathBuf,
        /// Export best.json instead of policy.json.
        #[arg(long)]
        best: bool,
    },
    /// Run a policy for some episodes and print mean, std and per-episode returns.
    Eval {
        /// A run directory (uses its policy.json and task); or give --env and --policy.
        run_dir: Option<PathBuf>,
        /// Task the policy is for (default: the run directory's task).
        #[arg(long)]
        env: Option<String>,
        /// Policy file (JSON, see README).
        #[arg(long)]
        policy: Option<PathBuf>,
        /// Episodes to run.
        #[arg(long, default_value_t = 10)]
        episodes: usize,
        /// Seed of the episodes' initial states.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Print one JSON object on stdout instead of text.
        #[arg(long)]
        json: bool,
    },
}

fn parse_algo(s: &str) -> Result<Algorithm, String> {
    match s.to_ascii_lowercase().as_str() {
        "hdca" => Ok(Algorithm::Hdca),
        "abca" => Ok(Algorithm::Abca),
        "ars" => Ok(Algorithm::Ars),
        "es" => Ok(Algorithm::Es),
        "gld" => Ok(Algorithm::Gld),
        _ => Err(format!("unknown algorithm {s:?}; expected hdca, abca, ars, es or gld")),
    }
}

/// The run directory's log file, once a run directory is known.
static RUN_LOG: std::sync::OnceLock<std::sync::Mutex<std::fs::File>> = std::sync::OnceLock::new();

/// Log lines go to stderr and, once set, to the run directory's `run.log`.
struct Tee;

impl std::io::Write for Tee {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let _ = std::io::stderr().write_all(buf);
        if let Some(f) = RUN_LOG.get()
            && let Ok(mut f) = f.lock()
        {
            let _ = f.write_all(buf);
        }
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        std::io::stderr().flush()
    }
}

fn init_logging(level: &str) -> Result<(), UserError> {
    use tracing_subscriber::EnvFilter;
    let filter = match std::env::var("RUST_LOG") {
        Ok(v) if !v.is_empty() => EnvFilter::try_new(v),
        _ => EnvFilter::try_new(level),
    }
    .map_err(|e| UserError(format!("invalid log level {level:?}: {e}")))?;
    tracing_subscriber::fmt().with_env_filter(filter).with_ansi(false).with_writer(|| Tee).init();
    // iceoryx2 logs through its own logger; keep it to warnings and errors.
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Warn);
    Ok(())
}

/// Start copying log lines to `dir/run.log` (appending, so a resumed run keeps its history).
fn log_to_run_dir(dir: &std::path::Path) -> anyhow::Result<()> {
    use anyhow::Context;
    let log = dir.join("run.log");
    let f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log)
        .with_context(|| format!("opening {}", log.display()))?;
    let _ = RUN_LOG.set(std::sync::Mutex::new(f));
    Ok(())
}

impl RunArgs {
    fn overrides(&self) -> Overrides {
        Overrides {
            env: self.env.clone(),
            config: self.config.clone(),
            seed: self.seed,
            algo: self.algo,
            max_iterations: self.max_iterations,
            max_env_steps: self.max_env_steps,
            target: self.target,
            candidates: self.candidates,
            rollouts: self.rollouts,
        }
    }

    fn run_dir(&self, s: &Settings) -> PathBuf {
        self.run_dir.clone().unwrap_or_else(|| {
            // gym:module:Class names carry ':' (and could carry '/'): keep the folder name plain.
            let task = s.task.name().replace([':', '/'], "-");
            PathBuf::from(format!("runs/{task}-{}-seed{}", s.hdca.algorithm, s.hdca.seed))
        })
    }
}

fn arch_arg(a: Architecture) -> String {
    match a {
        Architecture::Linear { bias: false } => "linear".into(),
        Architecture::Linear { bias: true } => "linear-bias".into(),
        Architecture::Mlp { hidden } => format!("mlp:{hidden}"),
    }
}

fn parse_arch(s: &str) -> Result<Architecture, UserError> {
    match s {
        "linear" => Ok(Architecture::Linear { bias: false }),
        "linear-bias" => Ok(Architecture::Linear { bias: true }),
        _ => s
            .strip_prefix("mlp:")
            .and_then(|h| h.parse().ok())
            .map(|hidden| Architecture::Mlp { hidden })
            .ok_or_else(|| UserError(format!("bad --arch {s:?}"))),
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Start { run: args, workers, external, wait_workers } => {
            if workers + external == 0 {
                return Err(UserError(
                    "--workers must be at least 1, or --external at least 1 (or use `train` for in-process)".into(),
                )
                .into());
            }
            fresh_run(&args, Shape { workers, external, wait_workers })
        }
        Command::Train(args) => fresh_run(&args, Shape::default()),
        Command::Resume { run_dir, workers, external, wait_workers, max_iterations, max_env_steps, force_config } => {
            Shape { workers, external, wait_workers }.check()?;
            // Check before locking: the lock file must not create a directory for a typo.
            if !run_dir.join("config.toml").is_file() {
                return Err(UserError(format!("{} is not a run directory (no config.toml)", run_dir.display())).into());
            }
            let _lock = checkpoint::RunLock::acquire(&run_dir)?;
            log_to_run_dir(&run_dir)?;
            let cfg_path = run_dir.join("config.toml");
            let file_cfg = settings::ConfigFile::read(&cfg_path)?;
            let (path, mut ckpt) = checkpoint::newest(&run_dir)?;
            let strip_stop = |c: &settings::ConfigFile| settings::ConfigFile { stop: None, ..c.clone() };
            if strip_stop(&file_cfg) != strip_stop(&ckpt.config) {
                if !force_config {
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
            let cfg = if force_config { file_cfg } else { ckpt.config.clone() };
            let task = settings::resolve_task(cfg.task.as_deref().unwrap_or_default())?;
            let mut settings = Settings::from_complete(task, cfg)?;
            let mut termination = ckpt.optimizer.config.termination.clone();
            if max_iterations.is_some() {
                termination.max_iterations = max_iterations;
            }
            if max_env_steps.is_some() {
                termination.max_env_steps = max_env_steps;
            }
            if max_iterations == Some(0) {
                return Err(UserError("--max-iterations must be at least 1".into()).into());
            }
            if force_config {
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
            tracing::info!(checkpoint = %path.display(), iteration = ckpt.optimizer.iteration, "resuming");
            let mut session = train::resumed_session(&run_dir, ckpt)?;
            session.opt.set_termination(termination);
            run_session(&settings, &spec, &run_dir, session, Shape { workers, external, wait_workers })
        }
        Command::Status { run_dir, json } => status::run(&run_dir, json),
        Command::Export { run_dir, out, best } => {
            let src = run_dir.join(if best { "best.json" } else { "policy.json" });
            let doc = hdca_policy::PolicyFile::read(&src).map_err(|e| UserError(e.to_string()))?;
            doc.write(&out)?;
            eprintln!("wrote {} ({} policy for {})", out.display(), if best { "best" } else { "current" }, doc.task);
            Ok(())
        }
        Command::Bench { env, workers, seconds, reps } => {
            if env.starts_with("gym:") {
                return bench::run_python(&settings::resolve_task(&env)?, &workers, seconds, reps);
            }
            let task = env.parse().map_err(|e: hdca_tasks::TaskError| UserError(e.to_string()))?;
            bench::run(task, &workers, seconds, reps)
        }
        Command::BenchLoop { env, seconds, offset } => {
            let task = env.parse().map_err(|e: hdca_tasks::TaskError| UserError(e.to_string()))?;
            bench::run_loop(task, seconds, offset)
        }
        Command::Worker { run_id, slot, env, arch, normalize } => {
            let task = env.parse().map_err(|e: hdca_tasks::TaskError| UserError(e.to_string()))?;
            let args = hdca_farm::WorkerArgs { run_id, slot, task, arch: parse_arch(&arch)?, normalize };
            hdca_farm::worker::run(&args)?;
            Ok(())
        }
        Command::Eval { run_dir, env, policy, episodes, seed, json } => {
            let (env, policy) = match (run_dir, env, policy) {
                (Some(dir), env, None) => {
                    let cfg = settings::ConfigFile::read(&dir.join("config.toml"))?;
                    (env.or(cfg.task).unwrap_or_default(), dir.join("policy.json"))
                }
                (None, Some(env), Some(policy)) => (env, policy),
                _ => {
                    return Err(UserError("give a run directory, or both --env and --policy".into()).into());
                }
            };
            eval::run(&env, &policy, episodes, seed, json)
        }
    }
}

/// The executable workers are started from: this very binary image. /proc/self/exe stays valid
/// even if the file is replaced or deleted during a long run (a rebuild, an upgrade), so
/// replacement workers always speak the supervisor's protocol.
fn worker_exe() -> PathBuf {
    let proc_exe = PathBuf::from("/proc/self/exe");
    if proc_exe.exists() { proc_exe } else { std::env::current_exe().unwrap_or(proc_exe) }
}

/// A new run (`start`, or `train` with `workers == 0`): settings, lock, log, first state.
/// Which workers a session has: spawned, reserved for attaching, and how many to wait for.
#[derive(Clone, Copy, Default)]
struct Shape {
    workers: usize,
    external: usize,
    wait_workers: usize,
}

/// Worker slots (spawned plus external) a farm may have: each is a process with a MuJoCo model
/// (tens of MB) and a pair of iceoryx2 services, and a 2-core machine is full at 2.
pub const MAX_WORKER_SLOTS: usize = 256;

impl Shape {
    fn check(&self) -> Result<(), UserError> {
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
        if self.wait_workers > self.workers + self.external {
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

    /// In-process training exists only for native tasks.
    fn check_task(&self, task: &TaskRef) -> Result<(), UserError> {
        if self.workers + self.external == 0 && task.native().is_none() {
            return Err(UserError(format!(
                "{task} runs only on Python workers: use `start` (with --workers or --external), not in-process training"
            )));
        }
        Ok(())
    }
}

fn fresh_run(args: &RunArgs, shape: Shape) -> anyhow::Result<()> {
    shape.check()?;
    let settings = Settings::resolve(&args.overrides())?;
    // Before the run directory exists: a refused run must leave nothing behind.
    shape.check_task(&settings.task)?;
    let dir = args.run_dir(&settings);
    let _lock = checkpoint::RunLock::acquire(&dir)?;
    log_to_run_dir(&dir)?;
    let spec = spec_of(&settings)?;
    let session = train::fresh_session(&settings, &spec, &dir)?;
    run_session(&settings, &spec, &dir, session, shape)
}

/// The run's policy shape with the task's action bounds (the MuJoCo model's, or the probed ones).
fn spec_of(settings: &Settings) -> anyhow::Result<hdca_policy::PolicySpec> {
    match &settings.task {
        TaskRef::Native(t) => Ok(train::policy_spec(settings, &t.load(&models_dir())?)),
        TaskRef::Gym(g) => {
            Ok(hdca_policy::PolicySpec::new(settings.arch, g.obs_dim, g.act_dim, g.act_low.clone(), g.act_high.clone()))
        }
    }
}

/// Run a session in process (`workers == 0`) or on a farm, then print the summary.
fn run_session(
    settings: &Settings,
    spec: &hdca_policy::PolicySpec,
    dir: &std::path::Path,
    session: train::Session,
    shape: Shape,
) -> anyhow::Result<()> {
    shape.check_task(&settings.task)?;
    train::mark_running(dir, session.opt.iteration())?;
    let summary =
        farm_or_in_process(settings, spec, dir, session, shape).inspect_err(|e| train::mark_failed(dir, e))?;
    print_summary(&summary);
    Ok(())
}

fn farm_or_in_process(
    settings: &Settings,
    spec: &hdca_policy::PolicySpec,
    dir: &std::path::Path,
    session: train::Session,
    shape: Shape,
) -> anyhow::Result<train::Summary> {
    let Shape { workers, external, wait_workers } = shape;
    let summary = if let (0, 0, Some(task)) = (workers, external, settings.task.native()) {
        let task = task.load(&models_dir())?;
        let mut evaluator = train::InProcess::new(task, spec.clone(), settings.normalize);
        train::run(settings, spec, dir, session, &mut evaluator)?
    } else {
        let mut worker_args = vec!["--arch".to_string(), arch_arg(settings.arch)];
        if settings.normalize {
            worker_args.push("--normalize".into());
        }
        let farm = hdca_farm::Farm::start(hdca_farm::FarmOptions {
            workers,
            external,
            python: hdca_tasks::python_exe(),
            min_ready: wait_workers,
            task: settings.task.clone(),
            spec: spec.clone(),
            normalize: settings.normalize,
            exe: worker_exe(),
            worker_command: vec!["worker".into()],
            worker_args,
            depth: 2,
        })?;
        let mut evaluator = train::OnFarm(farm);
        let summary = train::run(settings, spec, dir, session, &mut evaluator)?;
        evaluator.0.shutdown();
        summary
    };
    Ok(summary)
}

/// One JSON line on stdout: where the run is and how it ended.
fn print_summary(summary: &train::Summary) {
    let last = summary.last.as_ref();
    println!(
        "{}",
        serde_json::json!({
            "run_dir": summary.run_dir.display().to_string(),
            "iterations": summary.iterations,
            "last_mean": last.map(|r| r.current.mean),
            "last_std": last.map(|r| r.current.std()),
            "stop": last.and_then(|r| r.stop.as_ref()).map(|s| s.to_string()),
            "verified": train::verified_json(last.and_then(|r| r.stop.as_ref())),
            "env_steps": last.map(|r| r.env_steps),
        })
    );
}

fn main() -> ExitCode {
    // Run files (configs, policies, metrics, checkpoints, logs) are the user's own: nobody else
    // on the machine reads them, and workers inherit the same mask.
    nix::sys::stat::umask(nix::sys::stat::Mode::from_bits_truncate(0o077));
    let cli = Cli::parse();
    if let Err(e) = init_logging(&cli.log_level) {
        eprintln!("error: {e}");
        return ExitCode::from(2);
    }
    hdca_tasks::route_mujoco_logs();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            let user = e.downcast_ref::<UserError>().is_some()
                || e.downcast_ref::<hdca_tasks::TaskError>()
                    .is_some_and(|t| matches!(t, hdca_tasks::TaskError::Unknown(_)));
            let interrupted = e
                .downcast_ref::<hdca_farm::FarmError>()
                .is_some_and(|f| matches!(f, hdca_farm::FarmError::Interrupted));
            if interrupted {
                eprintln!("interrupted: workers stopped; the run directory's status.json says where");
                return ExitCode::from(130);
            }
            eprintln!("error: {e:#}");
            ExitCode::from(if user { 2 } else { 1 })
        }
    }
}
