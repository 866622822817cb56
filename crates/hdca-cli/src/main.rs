//! `hdca-farm`: train control policies with Hypothesis-test Driven Coordinate Ascent.
//!
//! This binary is thin: it parses arguments, resolves settings once, sets up logging, calls the
//! library code, and maps errors to exit codes in one place (0 ok, 1 runtime failure, 2 bad
//! input: flags, config files, policy files).

mod bench;
mod eval;
mod settings;
mod train;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use hdca_core::Algorithm;
use hdca_policy::Architecture;
use hdca_tasks::models_dir;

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
    /// Log level (error, warn, info, debug, trace); RUST_LOG takes precedence when set.
    #[arg(long, global = true, default_value = "info")]
    log_level: String,
    #[command(subcommand)]
    command: Command,
}

#[derive(clap::Args, Clone)]
struct RunArgs {
    /// Task: Hopper, Swimmer, HalfCheetah or Walker2d (Gymnasium v5 semantics).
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
    /// Stop when mean − std of the current policy reaches this.
    #[arg(long)]
    target: Option<f64>,
    /// Candidates per iteration (n).
    #[arg(long)]
    candidates: Option<usize>,
    /// Rollouts per evaluation (M >= 2).
    #[arg(long)]
    rollouts: Option<usize>,
    /// Update rule.
    #[arg(long, value_parser = parse_algo)]
    algo: Option<Algorithm>,
}

#[derive(Subcommand)]
enum Command {
    /// Train on a farm of simulator processes (the main job).
    Start {
        #[command(flatten)]
        run: RunArgs,
        /// Simulator processes to fork.
        #[arg(long, default_value_t = 2)]
        workers: usize,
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
    /// Run a policy file for some episodes and print mean, std and per-episode returns.
    Eval {
        /// Task the policy is for.
        #[arg(long)]
        env: String,
        /// Policy file (JSON, see README).
        #[arg(long)]
        policy: PathBuf,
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
        _ => Err(format!("unknown algorithm {s:?}; expected hdca or abca")),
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
    std::fs::create_dir_all(dir)?;
    let f = std::fs::OpenOptions::new().create(true).append(true).open(dir.join("run.log"))?;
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
        self.run_dir
            .clone()
            .unwrap_or_else(|| PathBuf::from(format!("runs/{}-{}-seed{}", s.task, s.hdca.algorithm, s.hdca.seed)))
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
        Command::Start { run: args, workers } => {
            let settings = Settings::resolve(&args.overrides())?;
            if workers == 0 {
                return Err(UserError("--workers must be at least 1".into()).into());
            }
            let dir = args.run_dir(&settings);
            log_to_run_dir(&dir)?;
            let task = settings.task.load(&models_dir())?;
            let spec = train::policy_spec(&settings, &task);
            drop(task);
            let exe = std::env::current_exe()?;
            let farm = hdca_farm::Farm::start(hdca_farm::FarmOptions {
                workers,
                task: settings.task,
                spec: spec.clone(),
                normalize: settings.normalize,
                exe,
                worker_command: vec!["worker".into()],
                worker_args: {
                    let mut v = vec!["--arch".to_string(), arch_arg(settings.arch)];
                    if settings.normalize {
                        v.push("--normalize".into());
                    }
                    v
                },
                depth: 2,
            })?;
            let mut evaluator = train::OnFarm(farm);
            let summary = train::train(&settings, &spec, &dir, &mut evaluator)?;
            evaluator.0.shutdown();
            print_summary(&summary);
            Ok(())
        }
        Command::Bench { env, workers, seconds, reps } => {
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
        Command::Train(args) => {
            let settings = Settings::resolve(&args.overrides())?;
            let dir = args.run_dir(&settings);
            log_to_run_dir(&dir)?;
            let task = settings.task.load(&models_dir())?;
            let spec = train::policy_spec(&settings, &task);
            let mut evaluator = train::InProcess::new(task, spec.clone(), settings.normalize);
            let summary = train::train(&settings, &spec, &dir, &mut evaluator)?;
            print_summary(&summary);
            Ok(())
        }
        Command::Eval { env, policy, episodes, seed, json } => eval::run(&env, &policy, episodes, seed, json),
    }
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
        })
    );
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    if let Err(e) = init_logging(&cli.log_level) {
        eprintln!("error: {e}");
        return ExitCode::from(2);
    }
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
