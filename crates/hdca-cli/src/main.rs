//! `hdca-farm`: train control policies with Hypothesis-test Driven Coordinate Ascent.
//!
//! This binary is thin: it parses flags, sets up logging, calls the run library (`hdca-run`:
//! settings, the run directory, training, checkpoints, resume), and maps errors to exit codes in
//! one place (0 ok, 1 runtime failure, 2 bad input: flags, config files, policy files, 130
//! interrupted). The commands that only report (`status`, `eval`) are its own modules; the
//! benchmark harness is a binary of its own (`hdca-bench`).

mod eval;
mod plot;
mod remote;
mod runs;
mod status;
mod summary;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use hdca_core::Algorithm;
use hdca_run::session::{self, ResumeOptions};
use hdca_run::settings::{self, Overrides};
use hdca_run::{RunDir, Shape, UserError};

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
    /// Task: a native one (Gymnasium v5 semantics; see --help for the list), or gym:ID (a
    /// Gymnasium id) or gym:module:Class (Python workers), e.g. gym:LunarLanderContinuous-v3.
    #[arg(long, long_help = env_help())]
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
    /// Method: hdca, abca, or the baselines ars, es, gld, cmaes.
    #[arg(long, value_parser = algo_parser(), ignore_case = true)]
    algo: Option<Algorithm>,
}

/// Which workers a session has (`start` and `resume`).
#[derive(clap::Args, Clone)]
struct WorkerFlags {
    /// Simulator processes to fork: Rust workers, or Python ones for gym: tasks (`resume
    /// --workers 0` with no --external trains in this process).
    #[arg(long, default_value_t = 2)]
    workers: usize,
    /// Slots kept for Python workers that attach themselves: `python -m hdca_farm.worker --run RUN_DIR`.
    #[arg(long, default_value_t = 0)]
    external: usize,
    /// Start the first iteration only once this many workers (spawned + attached + on remote
    /// hosts) are ready.
    #[arg(long, default_value_t = 0)]
    wait_workers: usize,
    /// Serve host agents too, on this endpoint: tcp/ADDR:PORT, or tls/ADDR:PORT with --tls-dir
    /// (agents run `hdca-farm host-agent --connect ...`).
    #[arg(long)]
    listen: Option<String>,
    /// Folder with ca.pem, host.pem and host.key for --listen (mutual TLS; see scripts/certs).
    #[arg(long, requires = "listen")]
    tls_dir: Option<PathBuf>,
    /// With --tls-dir: only these hosts (their certificates' names, comma-separated) may join,
    /// each using only its own keys (Zenoh access control, default deny).
    #[arg(long, requires = "tls_dir", value_delimiter = ',')]
    tls_allow: Vec<String>,
    /// For --listen: a file of user:password lines, the hosts that may connect (Zenoh's
    /// user/password authentication; agents give theirs with `host-agent --auth-file`).
    #[arg(long, requires = "listen")]
    auth_file: Option<PathBuf>,
}

impl WorkerFlags {
    fn shape(self) -> Result<Shape, UserError> {
        let remote = match self.listen {
            Some(listen) => Some(remote::head_hook(listen, self.tls_dir, self.tls_allow, self.auth_file)?),
            None => None,
        };
        Ok(Shape { workers: self.workers, external: self.external, wait_workers: self.wait_workers, remote })
    }
}

#[derive(Subcommand)]
enum Command {
    /// Train on a farm of simulator processes (the main job).
    Start {
        #[command(flatten)]
        run: RunArgs,
        #[command(flatten)]
        workers: WorkerFlags,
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
        /// The task's arguments that differ from Gymnasium's defaults, as JSON.
        #[arg(long)]
        task_options: Option<String>,
        #[arg(long)]
        arch: String,
        #[arg(long)]
        normalize: bool,
    },
    /// Train in this process (no farm): the reference loop, handy for small runs and tests.
    Train(RunArgs),
    /// Print the resolved config that `start` with the same flags would train with (task
    /// defaults <- --config <- flags), as it would write it to RUN/config.toml, and exit.
    Config {
        #[command(flatten)]
        run: RunArgs,
        /// Instead, list every key a config file may set: its type, its value (the declared
        /// default, or the task's with --env or --config) and its meaning, as a Markdown table.
        #[arg(long)]
        explain: bool,
        /// Instead, print the config of an existing run as `resume` reads it: complete, in
        /// today's layout (keys added since it was written at their defaults).
        #[arg(long, value_name = "RUN_DIR", conflicts_with = "explain")]
        of: Option<PathBuf>,
    },
    /// Serve a head on another host with this host's workers (`start --listen` on the head).
    HostAgent(remote::AgentArgs),
    /// Continue a stopped or killed run from its newest checkpoint.
    Resume {
        /// The run directory.
        run_dir: PathBuf,
        #[command(flatten)]
        workers: WorkerFlags,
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
    /// Write a run's current policy (or its best with --best) to a policy file (--out), or as
    /// an ONNX model (--onnx): float64 observations to actions, normalisation and clipping
    /// included.
    Export {
        /// The run directory, or a policy file.
        run_dir: PathBuf,
        /// Output policy file.
        #[arg(long, required_unless_present = "onnx")]
        out: Option<PathBuf>,
        /// Output ONNX model (input `obs` [batch, obs_dim], output `action` [batch, act_dim]).
        #[arg(long)]
        onnx: Option<PathBuf>,
        /// Export best.json instead of policy.json.
        #[arg(long)]
        best: bool,
    },
    /// List the run directories under DIR: task, method, state, iterations, best, env steps, age.
    Runs {
        /// Where to look (run directories may be nested, as studies make them).
        #[arg(default_value = "runs")]
        dir: PathBuf,
        /// One JSON object per run (as `status --json`, plus `age_s`) instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Draw the learning curves of one or more runs into a PNG or SVG file.
    Plot {
        /// Run directories.
        #[arg(required = true)]
        run_dirs: Vec<PathBuf>,
        /// Output file: .png or .svg (default: curves.png here).
        #[arg(short, long, default_value = "curves.png")]
        out: PathBuf,
        /// What the x axis counts.
        #[arg(long, default_value = "iterations", value_parser = clap::builder::PossibleValuesParser::new(hdca_run::curves::XAxis::NAMES))]
        x: String,
        /// Draw runs that differ only by seed as one mean line with a min-max band.
        #[arg(long)]
        group: bool,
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
        /// Episodes to run [default: 10; 1 with --video].
        #[arg(long)]
        episodes: Option<usize>,
        /// Seed of the episodes' initial states.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Print one JSON object on stdout instead of text.
        #[arg(long)]
        json: bool,
        /// Also render the episodes offscreen into this video (.mp4, .webm or .gif), through
        /// Gymnasium's rgb_array rendering in the provisioned Python (MuJoCo: EGL, else OSMesa).
        #[arg(long)]
        video: Option<PathBuf>,
        /// Video frame width in pixels (MuJoCo tasks) [default: 480].
        #[arg(long, requires = "video")]
        width: Option<u32>,
        /// Video frame height in pixels (MuJoCo tasks) [default: 480].
        #[arg(long, requires = "video")]
        height: Option<u32>,
    },
}

/// `--env`'s long help, with the native tasks from the task registry (one list).
fn env_help() -> String {
    format!(
        "Task: a native one, {} (Gymnasium v5 semantics; Gymnasium's constructor arguments in the \
         config's [task] table), or gym:ID (a Gymnasium id) or gym:module:Class (Python workers), \
         e.g. gym:LunarLanderContinuous-v3",
        hdca_tasks::TaskId::names().join(", ")
    )
}

/// `--algo`: the method names from hdca-core (one list), shown in the help and parsed there.
fn algo_parser() -> impl clap::builder::TypedValueParser<Value = Algorithm> {
    use clap::builder::TypedValueParser;
    clap::builder::PossibleValuesParser::new(Algorithm::ALL.map(Algorithm::name))
        .map(|s| s.parse::<Algorithm>().expect("one of the possible values"))
}

fn init_logging(level: &str) -> Result<(), UserError> {
    use tracing_subscriber::EnvFilter;
    let filter = match std::env::var("RUST_LOG") {
        Ok(v) if !v.is_empty() => {
            check_rust_log(&v)?;
            EnvFilter::try_new(&v).map_err(|e| UserError(format!("RUST_LOG={v:?} is not a log filter: {e}")))?
        }
        _ => EnvFilter::try_new(level).map_err(|e| UserError(format!("invalid log level {level:?}: {e}")))?,
    };
    tracing_subscriber::fmt().with_env_filter(filter).with_ansi(false).with_writer(|| hdca_run::log::Tee).init();
    // iceoryx2 logs through its own logger; keep it to warnings and errors.
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Warn);
    Ok(())
}

/// EnvFilter reads any bare word as a target name, so `RUST_LOG=shout` (or `warning`) would
/// silently keep every line out. Each directive must be a level, or name a target (with `=`
/// or a path `::`), as in `hdca_farm=debug,warn`.
fn check_rust_log(v: &str) -> Result<(), UserError> {
    const LEVELS: [&str; 6] = ["off", "error", "warn", "info", "debug", "trace"];
    for d in v.split(',').map(str::trim).filter(|d| !d.is_empty()) {
        let level = d.rsplit_once('=').map_or(d, |(_, l)| l);
        let ok = if d.contains('=') {
            LEVELS.iter().any(|l| l.eq_ignore_ascii_case(level.trim())) || level.trim().parse::<u8>().is_ok()
        } else {
            LEVELS.iter().any(|l| l.eq_ignore_ascii_case(d)) || d.contains("::") || d.contains('[')
        };
        if !ok {
            return Err(UserError(format!(
                "RUST_LOG={v:?}: `{d}` is neither a level ({}) nor target=level",
                LEVELS.join(", ")
            )));
        }
    }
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
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Start { run: args, workers } => {
            if workers.workers + workers.external == 0 && workers.listen.is_none() {
                return Err(UserError(
                    "--workers must be at least 1, or --external at least 1, or --listen for remote hosts (or use `train` for in-process)".into(),
                )
                .into());
            }
            summary::print(&session::start(&args.overrides(), args.run_dir.clone(), workers.shape()?)?);
            Ok(())
        }
        Command::Train(args) => {
            summary::print(&session::start(&args.overrides(), args.run_dir.clone(), Shape::default())?);
            Ok(())
        }
        Command::Config { run, explain, of } => {
            quiet_broken_pipe();
            let text = match (explain, of) {
                (true, _) if run.env.is_none() && run.config.is_none() => settings::explain(None)?,
                (true, _) => settings::explain(Some(&run.overrides()))?,
                (false, Some(dir)) => {
                    if !RunDir::at(&dir).config().is_file() {
                        return Err(
                            UserError(format!("{} is not a run directory (no config.toml)", dir.display())).into()
                        );
                    }
                    let cfg = settings::RunConfig::read(&RunDir::at(&dir).config())?;
                    let task = settings::resolve_task_section(&cfg.task).ok();
                    cfg.to_toml(task.as_ref())
                }
                (false, None) => settings::Settings::resolve(&run.overrides())?.resolved_toml(),
            };
            print!("{text}");
            Ok(())
        }
        Command::Resume { run_dir, workers, max_iterations, max_env_steps, force_config } => {
            let opts = ResumeOptions { max_iterations, max_env_steps, force_config };
            summary::print(&session::resume(&run_dir, workers.shape()?, opts)?);
            Ok(())
        }
        Command::Status { run_dir, json } => {
            quiet_broken_pipe();
            status::run(&run_dir, json)
        }
        Command::Runs { dir, json } => {
            quiet_broken_pipe();
            runs::run(&dir, json)
        }
        Command::Export { run_dir, out, onnx, best } => {
            let src = if run_dir.is_file() {
                if best {
                    return Err(
                        UserError(format!("--best picks a run's best.json; {} is a file", run_dir.display())).into()
                    );
                }
                run_dir.clone()
            } else {
                let dir = RunDir::at(&run_dir);
                if best { dir.best() } else { dir.policy() }
            };
            let doc = hdca_policy::PolicyFile::read(&src).map_err(|e| UserError(e.to_string()))?;
            let which = if best { "best" } else { "current" };
            if let Some(out) = out {
                doc.write(&out)?;
                eprintln!("wrote {} ({which} policy for {})", out.display(), doc.task);
            }
            if let Some(path) = onnx {
                let model = hdca_policy::onnx::to_onnx(&doc);
                hdca_run::write_atomic(&path, &model)?;
                eprintln!(
                    "wrote {} (ONNX, {which} policy for {}: obs [batch, {}] -> action [batch, {}], float64)",
                    path.display(),
                    doc.task,
                    doc.obs_dim,
                    doc.act_dim
                );
            }
            Ok(())
        }
        Command::Plot { run_dirs, out, x, group } => plot::run(&run_dirs, &out, &x, group),
        Command::HostAgent(args) => remote::agent(args),
        Command::Worker { run_id, slot, env, task_options, arch, normalize } => {
            let user = |e: hdca_tasks::TaskError| UserError(e.to_string());
            let id: hdca_tasks::TaskId = env.parse().map_err(user)?;
            let task = match task_options {
                Some(j) => {
                    let doc = serde_json::from_str(&j).map_err(|e| UserError(format!("--task-options: {e}")))?;
                    hdca_tasks::TaskOptions::from_json(id, &doc).map_err(user)?
                }
                None => hdca_tasks::TaskOptions::defaults(id),
            };
            let args = hdca_farm::WorkerArgs {
                run_id,
                slot,
                task,
                arch: hdca_farm::worker::parse_arch(&arch).map_err(UserError)?,
                normalize,
            };
            hdca_farm::worker::run(&args)?;
            Ok(())
        }
        Command::Eval { run_dir, env, policy, episodes, seed, json, video, width, height } => {
            // A report: `eval ... | head -1` ends quietly (any farm it starts is shut down
            // before the first line is printed).
            quiet_broken_pipe();
            let (env, policy) = match (run_dir, env, policy) {
                (Some(dir), env, None) => {
                    // The run's task with its [task] arguments, unless --env names another.
                    let cfg = settings::RunConfig::read(&RunDir::at(&dir).config())?;
                    let task = match env {
                        Some(e) => settings::TaskSection::named(e),
                        None => cfg.task,
                    };
                    (task, RunDir::at(&dir).policy())
                }
                (None, Some(env), Some(policy)) => (settings::TaskSection::named(env), policy),
                _ => {
                    return Err(UserError("give a run directory, or both --env and --policy".into()).into());
                }
            };
            match video {
                Some(out) => {
                    let v = eval::Video { out, width, height };
                    eval::run_video(&env, &policy, episodes.unwrap_or(1), seed, json, &v)
                }
                None => eval::run(&env, &policy, episodes.unwrap_or(10), seed, json),
            }
        }
    }
}

/// For the listing commands: `hdca-farm runs | head` ends quietly, as Unix tools do, instead of
/// panicking on a closed stdout. (Not for training: its end must be recorded whatever stdout is.)
fn quiet_broken_pipe() {
    use nix::sys::signal::{SigHandler, Signal, signal};
    // SAFETY: the default disposition installs no handler code.
    let _ = unsafe { signal(Signal::SIGPIPE, SigHandler::SigDfl) };
}

fn main() -> ExitCode {
    #[cfg(feature = "remote")]
    hdca_remote::init_runtime();
    // Run files (configs, policies, metrics, checkpoints, logs) are the user's own: nobody else
    // on the machine reads them, and workers inherit the same mask.
    nix::sys::stat::umask(nix::sys::stat::Mode::from_bits_truncate(0o077));
    // Before anything else: a signal at any moment from here on ends the command cleanly.
    hdca_farm::stop::install();
    let cli = Cli::parse();
    if let Err(e) = init_logging(&cli.log_level) {
        eprintln!("error: {e}");
        return ExitCode::from(2);
    }
    hdca_tasks::route_mujoco_logs();
    if let Err(e) = hdca_farm::pool::job_deadline_override() {
        eprintln!("error: {e}");
        return ExitCode::from(2);
    }
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            let user = e.downcast_ref::<UserError>().is_some()
                || e.downcast_ref::<hdca_tasks::TaskError>().is_some_and(|t| {
                    use hdca_tasks::TaskError::*;
                    matches!(t, Unknown(_) | UnknownOption { .. } | BadOption { .. } | Fit { .. })
                })
                || e.downcast_ref::<hdca_farm::FarmError>()
                    .is_some_and(|f| matches!(f, hdca_farm::FarmError::SharedMemory { .. }));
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
