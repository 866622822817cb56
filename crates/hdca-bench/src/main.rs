//! `hdca-bench` (run through scripts/bench): the farm against the physical limit measured in the
//! same invocation. The farm's workers are the `hdca-farm` binary next to this one (its hidden
//! `worker` subcommand); the no-IPC loops are this binary's hidden `loop` subcommand.

mod api;
mod bench;
#[cfg(feature = "remote")]
mod remote;
#[cfg(feature = "remote")]
mod scale;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "hdca-bench", version, about = "Benchmark the hdca-farm rollout farm against the no-IPC limit")]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    /// Task: a native one (Hopper, ...) or gym:ID (Python workers against plain Gymnasium loops).
    #[arg(long, default_value = "Hopper")]
    env: String,
    /// Worker counts to measure.
    #[arg(long, value_delimiter = ',', default_value = "1,2")]
    workers: Vec<usize>,
    /// Seconds per side per repetition.
    #[arg(long, default_value_t = 8.0)]
    seconds: f64,
    /// Repetitions (the median ratio is reported).
    #[arg(long, default_value_t = 3)]
    reps: usize,
    /// Also measure a farm of Python workers on the native task's Gymnasium twin.
    #[arg(long)]
    python: bool,
    /// Also measure EnvPool's C++ task: the Python interpreter of a venv with envpool installed
    /// (scripts/bench --envpool provisions one and passes it).
    #[arg(long, value_name = "PYTHON")]
    envpool_python: Option<PathBuf>,
    /// Env counts of the EnvPool side (one pool each, the worker count as its threads).
    #[arg(long, value_delimiter = ',', default_value = "2,32")]
    envpool_envs: Vec<usize>,
}

#[derive(Subcommand)]
enum Command {
    /// One no-IPC stepping loop (started by the benchmark).
    #[command(hide = true)]
    Loop {
        #[arg(long)]
        env: String,
        #[arg(long)]
        seconds: f64,
        #[arg(long, default_value_t = 0)]
        offset: u64,
    },
    /// The Rust side of `scripts/bench --python-api`: `Farm::evaluate` on the jobs of a Python
    /// `hdca_farm.Farm.evaluate` loop (started by python/hdca_farm/bench_api.py).
    #[command(hide = true)]
    ApiJobs {
        #[arg(long)]
        env: String,
        #[arg(long)]
        workers: usize,
        /// MLP hidden units; 0: a linear policy.
        #[arg(long, default_value_t = 0)]
        hidden: usize,
        #[arg(long)]
        thetas: PathBuf,
        #[arg(long)]
        seeds: PathBuf,
        #[arg(long)]
        batches: usize,
    },
    /// Across hosts: latency, jobs/s and scaling of a head and an agent in two namespace hosts
    /// (the `remote` build; needs root).
    #[cfg(feature = "remote")]
    Remote,
    /// The head's side of `remote` (started inside the head's host).
    #[cfg(feature = "remote")]
    #[command(hide = true)]
    RemoteHead {
        #[arg(long)]
        listen: String,
        #[arg(long)]
        seconds: f64,
        #[arg(long)]
        reps: usize,
    },
    /// The head at cluster scale: many agents whose workers sleep a chosen time per rollout,
    /// on Humanoid's policy shape, in two namespace hosts (the `remote` build with
    /// `hdca-cli/fault-injection`; needs root).
    #[cfg(feature = "remote")]
    HeadScale {
        #[command(flatten)]
        scale: ScaleArgs,
    },
    /// The head's side of `head-scale` (started inside the head's host).
    #[cfg(feature = "remote")]
    #[command(hide = true)]
    ScaleHead {
        #[arg(long)]
        listen: String,
        #[command(flatten)]
        scale: ScaleArgs,
    },
}

/// `head-scale`'s shape of the simulated cluster.
#[cfg(feature = "remote")]
#[derive(clap::Args, Clone)]
struct ScaleArgs {
    /// Host agents.
    #[arg(long, default_value_t = 64)]
    agents: usize,
    /// Workers per agent.
    #[arg(long, default_value_t = 4)]
    workers: usize,
    /// Simulated cost of one rollout, in milliseconds (one measurement each).
    #[arg(long, value_delimiter = ',', default_value = "100,20")]
    rollout_ms: Vec<f64>,
    /// Measured iterations per shape and cost.
    #[arg(long, default_value_t = 10)]
    iterations: usize,
}

#[cfg(feature = "remote")]
impl ScaleArgs {
    fn scale(&self) -> anyhow::Result<scale::Scale> {
        anyhow::ensure!(self.agents >= 1 && self.workers >= 1, "--agents and --workers must be at least 1");
        anyhow::ensure!(self.iterations >= 1, "--iterations must be at least 1");
        anyhow::ensure!(
            !self.rollout_ms.is_empty() && self.rollout_ms.iter().all(|c| c.is_finite() && *c > 0.0),
            "--rollout-ms: milliseconds > 0, comma-separated (the ideal iteration time is a multiple of it)"
        );
        Ok(scale::Scale {
            agents: self.agents,
            workers: self.workers,
            rollout_ms: self.rollout_ms.clone(),
            iterations: self.iterations,
        })
    }
}

/// The hdca-farm binary the farm's workers are started from: beside this one.
fn farm_exe() -> anyhow::Result<PathBuf> {
    let exe = std::env::current_exe()?.with_file_name("hdca-farm");
    anyhow::ensure!(exe.is_file(), "{} not found: build it first (scripts/bench does)", exe.display());
    Ok(exe)
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Some(Command::Loop { env, seconds, offset }) => bench::run_loop(env.parse()?, seconds, offset),
        Some(Command::ApiJobs { env, workers, hidden, thetas, seeds, batches }) => {
            api::run(&farm_exe()?, &env, workers, hidden, &thetas, &seeds, batches)
        }
        #[cfg(feature = "remote")]
        Some(Command::Remote) => remote::run(&farm_exe()?, cli.seconds, cli.reps),
        #[cfg(feature = "remote")]
        Some(Command::RemoteHead { listen, seconds, reps }) => remote::head(&farm_exe()?, &listen, seconds, reps),
        #[cfg(feature = "remote")]
        Some(Command::HeadScale { scale }) => scale::run(&scale::check_farm(&farm_exe()?)?, &scale.scale()?),
        #[cfg(feature = "remote")]
        Some(Command::ScaleHead { listen, scale }) => scale::head(&farm_exe()?, &listen, &scale.scale()?),
        None if cli.env.starts_with("gym:") && (cli.python || cli.envpool_python.is_some()) => {
            anyhow::bail!("--python and --envpool compare a native task with its peers; {} is Python-only", cli.env)
        }
        None if cli.env.starts_with("gym:") => {
            let task = hdca_tasks::TaskRef::resolve(&cli.env)?;
            bench::run_python(&task, &cli.workers, cli.seconds, cli.reps)
        }
        None => {
            let peers = bench::Peers { python: cli.python, envpool: cli.envpool_python.map(|p| (p, cli.envpool_envs)) };
            bench::run(&farm_exe()?, cli.env.parse()?, &cli.workers, cli.seconds, cli.reps, &peers)
        }
    }
}

fn main() -> ExitCode {
    // The farm's own Zenoh runtime (one thread), as `hdca-farm` sets it.
    #[cfg(feature = "remote")]
    hdca_remote::init_runtime();
    tracing_subscriber::fmt().with_env_filter("warn").with_ansi(false).with_writer(std::io::stderr).init();
    hdca_tasks::route_mujoco_logs();
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(1)
        }
    }
}
