//! The benchmark: the farm's throughput against the physical limit measured in the same
//! invocation, job round-trip latency and peak memory.
//!
//! The limit: K single-process loops, started side by side as separate processes, each stepping
//! the same Rust task with the same fixed linear policy through the same rollout code, with no
//! IPC at all. The farm: K workers doing exactly that work, fed by the supervisor over iceoryx2.
//! Both count environment steps per wall-clock second over the same duration; repetitions
//! alternate the two and the median ratio is reported.
//!
//! Peers of a native task, on the same policy in the same invocation (each opt-in, since each
//! adds a side to every repetition):
//! - `--python`: a farm of K Python workers on the task's Gymnasium twin (`gym:<id>`), the path
//!   the task took before it was native; the ratio is native farm / Python farm.
//! - `--envpool`: EnvPool's C++ task with K threads (`python -m hdca_farm.bench_envpool` in a venv
//!   with envpool installed), for each env count asked, run for the env steps the farm did in that
//!   repetition; the ratio is farm / EnvPool.
//!
//! For a Python-only task (`--env gym:ID`) the same comparison is made with Python: K plain
//! single-process Gymnasium loops (`python -m hdca_farm.bench_loop`, the worker's own episode
//! loop and forward pass) against a farm of K Python workers.
//!
//! Jobs per batch: a batch ends at a barrier, like an iteration, so it should last well beyond one
//! job. Each worker gets enough jobs for about half a second of its loop's rate (measured by the
//! first no-IPC loop), at least 2 and at most 32: Hopper's short falls keep the 32 they always
//! had, while a 4-episode Ant or Humanoid job of ~4,000 steps is about 2 per worker.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Instant;

use hdca_core::draws::{Stream, derive, kind};
use hdca_core::{EvalRequest, Proposal};
use hdca_farm::{Farm, FarmOptions};
use hdca_policy::{Architecture, PolicySpec};
use hdca_tasks::{Runner, TaskId, TaskOptions, TaskRef, models_dir, python_exe};

/// Seconds of a worker's loop rate that one batch's jobs should take (module doc).
const BATCH_SECONDS: f64 = 0.5;
use serde_json::json;

const ROLLOUTS_PER_JOB: usize = 4;

/// Jobs per worker in each batch of the Python benchmark. A batch ends at a barrier (like an
/// iteration), where a worker that drew short episodes waits for one still running long ones;
/// LunarLander episodes vary from ~60 to 1000 steps, so small batches measure that straggler
/// tail rather than the IPC. 64 per worker is still far below a paper iteration (5000 candidates).
const PY_JOBS_PER_WORKER: usize = 64;

pub(crate) fn fixed_linear_params(spec: &PolicySpec) -> Vec<f64> {
    // A fixed, mildly active policy: Hopper episodes of varied length, not all instant falls.
    let mut rng = Stream::new(12345, &[kind::INIT]);
    (0..spec.num_params()).map(|_| rng.uniform(-0.1, 0.1)).collect()
}

/// One no-IPC loop for `seconds`; prints `{"steps": N, "secs": T}`.
pub fn run_loop(task_id: TaskId, seconds: f64, offset: u64) -> anyhow::Result<()> {
    let task = task_id.load(&models_dir())?;
    let spec = task.policy_spec(Architecture::Linear { bias: false });
    let mut params = fixed_linear_params(&spec);
    let mut runner = Runner::new(task, spec, false);
    let (mut steps, mut job) = (0u64, 0u64);
    let start = Instant::now();
    while start.elapsed().as_secs_f64() < seconds {
        let seeds = (0..ROLLOUTS_PER_JOB as u64).map(|m| derive(offset, &[kind::ROLLOUT, job, m])).collect();
        let r = runner.evaluate_request(
            &mut params,
            &[],
            &EvalRequest { index: 0, deltas: vec![], seeds, noise: None, block: vec![] },
            None,
        );
        steps += r.steps.iter().sum::<u64>();
        job += 1;
    }
    println!("{}", json!({"steps": steps, "jobs": job, "secs": start.elapsed().as_secs_f64()}));
    Ok(())
}

fn limit_steps_per_s(exe: &Path, task: TaskId, k: usize, seconds: f64) -> anyhow::Result<f64> {
    sum_of_loops("the no-IPC loop", k, |i| {
        let mut c = Command::new(exe);
        c.args(["loop", "--env", &task.to_string(), "--seconds", &seconds.to_string()])
            .args(["--offset", &i.to_string()]);
        c
    })
}

/// Start K baseline loops side by side (`loop_k` builds the k-th command; each prints
/// `{"steps", "secs"}`) and sum their steps per second.
fn sum_of_loops(what: &str, k: usize, loop_k: impl Fn(usize) -> Command) -> anyhow::Result<f64> {
    let children: Vec<_> = (0..k).map(|i| loop_k(i).stdout(Stdio::piped()).spawn()).collect::<Result<_, _>>()?;
    let mut total = 0.0;
    for c in children {
        let out = c.wait_with_output()?;
        anyhow::ensure!(out.status.success(), "{what} failed");
        let v: serde_json::Value = serde_json::from_slice(&out.stdout)?;
        let (steps, secs) = (v["steps"].as_f64(), v["secs"].as_f64());
        let (Some(steps), Some(secs)) = (steps, secs) else { anyhow::bail!("{what} printed no steps and secs: {v}") };
        total += steps / secs;
    }
    Ok(total)
}

fn farm_options(exe: &Path, task: TaskId, spec: PolicySpec, workers: usize) -> anyhow::Result<FarmOptions> {
    Ok(FarmOptions {
        worker_command: vec!["--log-level".into(), "warn".into(), "worker".into()],
        ..FarmOptions::new(TaskRef::native_with(TaskOptions::defaults(task))?, spec, workers, exe.to_path_buf())
    })
}

pub(crate) fn farm_steps_per_s(
    farm: &mut Farm,
    params: &[f64],
    seconds: f64,
    jobs_per_batch: usize,
) -> anyhow::Result<f64> {
    let (mut steps, mut iteration) = (0u64, 0u64);
    let start = Instant::now();
    while start.elapsed().as_secs_f64() < seconds {
        let evals = (0..jobs_per_batch as u64)
            .map(|j| EvalRequest {
                index: j as u32,
                deltas: vec![],
                seeds: (0..ROLLOUTS_PER_JOB as u64).map(|m| derive(99, &[kind::ROLLOUT, iteration, j, m])).collect(),
                noise: None,
                block: vec![],
            })
            .collect();
        let p = Proposal { iteration, block: vec![], evals, confirmation: false };
        for r in farm.evaluate(&p, params, None)? {
            steps += r.steps.iter().sum::<u64>();
        }
        iteration += 1;
    }
    Ok(steps as f64 / start.elapsed().as_secs_f64())
}

pub(crate) fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let n = v.len();
    if n % 2 == 1 { v[n / 2] } else { 0.5 * (v[n / 2 - 1] + v[n / 2]) }
}

fn vm_hwm_kib(pid: u32) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    s.lines().find(|l| l.starts_with("VmHWM:"))?.split_whitespace().nth(1)?.parse().ok()
}

/// Round-trip latency of a job that runs no rollout, so only IPC and bookkeeping are timed.
fn latency(exe: &Path, hidden: usize, jobs: usize) -> anyhow::Result<serde_json::Value> {
    let task = TaskId::Hopper.load(&models_dir())?;
    let arch = Architecture::Mlp { hidden };
    let spec = task.policy_spec(arch);
    let n_params = spec.num_params();
    let params = vec![0.001; n_params];
    let mut farm = Farm::start(farm_options(exe, TaskId::Hopper, spec, 1)?)?;
    let block: Vec<u32> = (0..10).collect();
    let one = |iteration: u64| Proposal {
        iteration,
        block: block.clone(),
        evals: vec![EvalRequest { index: 1, deltas: vec![0.01; 10], seeds: vec![], noise: None, block: vec![] }],
        confirmation: false,
    };
    // The first job of a version carries the base policy to the worker once.
    let t = Instant::now();
    farm.evaluate(&one(0), &params, None)?;
    let first = t.elapsed().as_secs_f64() * 1e6;
    let mut lat: Vec<f64> = (0..jobs)
        .map(|_| {
            let t = Instant::now();
            farm.evaluate(&one(0), &params, None).map(|_| t.elapsed().as_secs_f64() * 1e6)
        })
        .collect::<Result<_, _>>()?;
    lat.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let p = |q: f64| lat[((lat.len() as f64 - 1.0) * q).round() as usize];
    let worker_hwm = farm.worker_pids().first().and_then(|&pid| vm_hwm_kib(pid));
    Ok(json!({"params": n_params, "jobs": jobs, "p50_us": p(0.5), "p99_us": p(0.99),
              "first_job_with_policy_us": first, "worker_peak_rss_kib": worker_hwm,
              "policies_sent": farm.policies_sent, "jobs_sent": farm.jobs_sent}))
}

/// What a native benchmark measures beside the no-IPC limit (module doc).
#[derive(Clone, Debug, Default)]
pub struct Peers {
    /// A farm of Python workers on the task's Gymnasium twin.
    pub python: bool,
    /// EnvPool: the interpreter of a venv with envpool installed, and the env counts to run.
    pub envpool: Option<(PathBuf, Vec<usize>)>,
}

/// Jobs per worker in a batch: about [`BATCH_SECONDS`] of one no-IPC loop's job rate, in 2..=32.
fn jobs_per_worker(loop_exe: &Path, task: TaskId) -> anyhow::Result<usize> {
    let out = Command::new(loop_exe)
        .args(["loop", "--env", &task.to_string(), "--seconds", "1"])
        .stderr(Stdio::inherit())
        .output()?;
    anyhow::ensure!(out.status.success(), "the no-IPC loop failed");
    let v: serde_json::Value = serde_json::from_slice(&out.stdout)?;
    let (Some(jobs), Some(secs)) = (v["jobs"].as_f64(), v["secs"].as_f64()) else {
        anyhow::bail!("the no-IPC loop printed no jobs and secs: {v}")
    };
    Ok(((BATCH_SECONDS * jobs / secs).round() as usize).clamp(2, 32))
}

/// `--envpool`'s loop: EnvPool's `gym_id` task with `threads` threads and `envs` envs, stepping
/// the policy in `policy` for `steps` env steps; its steps per second.
fn envpool_steps_per_s(
    python: &Path,
    gym_id: &str,
    policy: &Path,
    threads: usize,
    envs: usize,
    steps: u64,
) -> anyhow::Result<f64> {
    let what = format!("EnvPool's {gym_id} ({envs} envs)");
    sum_of_loops(&what, 1, |_| {
        let mut c = Command::new(python);
        c.args(["-m", "hdca_farm.bench_envpool", "--env", gym_id, "--policy"])
            .arg(policy)
            .args(["--threads", &threads.to_string(), "--envs", &envs.to_string(), "--steps", &steps.to_string()])
            .env("PYTHONPATH", hdca_farm_python_dir());
        c
    })
}

/// The folder holding the `hdca_farm` package, for a venv that does not have it installed.
fn hdca_farm_python_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../python")
}

/// The whole benchmark; a human table on stderr, one JSON document on stdout.
pub fn run(
    farm_exe: &Path,
    task: TaskId,
    workers: &[usize],
    seconds: f64,
    reps: usize,
    peers: &Peers,
) -> anyhow::Result<()> {
    let exe = farm_exe.to_path_buf();
    let loop_exe = std::env::current_exe()?;
    let t = task.load(&models_dir())?;
    let spec = t.policy_spec(Architecture::Linear { bias: false });
    let params = fixed_linear_params(&spec);
    drop(t);
    let gym_id = task.info().gym_id;
    let per_worker = jobs_per_worker(&loop_exe, task)?;
    eprintln!("{task}: {per_worker} jobs of {ROLLOUTS_PER_JOB} episodes per worker in each batch");
    let dir = std::env::temp_dir().join(format!("hdca-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let policy_path = dir.join("policy.json");
    hdca_policy::PolicyFile::from_params(&task.to_string(), &spec, &params, None).write(&policy_path)?;
    let mut throughput = Vec::new();
    for &k in workers {
        let mut farm = Farm::start(farm_options(&exe, task, spec.clone(), k)?)?;
        let mut python = match peers.python {
            true => {
                let twin = TaskRef::resolve(&format!("gym:{gym_id}"))?;
                Some(Farm::start(FarmOptions::new(twin, spec.clone(), k, exe.clone()))?)
            }
            false => None,
        };
        let jobs = per_worker * k;
        let mut baselines: Vec<Baseline> =
            vec![Baseline::new("limit", "limit", Some(0.95), |_| limit_steps_per_s(&loop_exe, task, k, seconds))];
        if let Some(py) = python.as_mut() {
            let name = format!("Python workers (gym:{gym_id})");
            let p = &params;
            baselines
                .push(Baseline::new(&name, "python_workers", None, move |_| farm_steps_per_s(py, p, seconds, jobs)));
        }
        for &envs in peers.envpool.iter().flat_map(|(_, e)| e) {
            let py = &peers.envpool.as_ref().expect("envpool given").0;
            let (name, key) = (format!("EnvPool ({k} threads, {envs} envs)"), format!("envpool_{envs}_envs"));
            let policy = policy_path.clone();
            baselines.push(Baseline::new(&name, &key, Some(1.0), move |steps| {
                envpool_steps_per_s(py, gym_id, &policy, k, envs, steps)
            }));
        }
        let side = Side { task: task.to_string(), k, seconds, reps };
        let mut r = compare(&side, || farm_steps_per_s(&mut farm, &params, seconds, jobs), baselines)?;
        let worker_hwm = farm.worker_pids().first().and_then(|&pid| vm_hwm_kib(pid));
        drop(farm);
        drop(python);
        r["worker_peak_rss_kib"] = json!(worker_hwm);
        r["jobs_per_batch"] = json!(jobs);
        throughput.push(r);
    }
    let _ = std::fs::remove_dir_all(&dir);
    let lat_small = latency(&exe, 66, 2000)?;
    eprintln!(
        "latency, {} params: p50 {:.0} us, p99 {:.0} us",
        lat_small["params"],
        lat_small["p50_us"].as_f64().unwrap_or(f64::NAN),
        lat_small["p99_us"].as_f64().unwrap_or(f64::NAN)
    );
    let lat_big = latency(&exe, 6667, 2000)?;
    eprintln!(
        "latency, {} params: p50 {:.0} us, p99 {:.0} us",
        lat_big["params"],
        lat_big["p50_us"].as_f64().unwrap_or(f64::NAN),
        lat_big["p99_us"].as_f64().unwrap_or(f64::NAN)
    );
    let sup_hwm = vm_hwm_kib(std::process::id());
    eprintln!("peak RSS: supervisor (bench process) {} KiB", sup_hwm.unwrap_or(0));
    println!(
        "{:#}",
        json!({"task": task.to_string(), "throughput": throughput, "latency": [lat_small, lat_big],
               "supervisor_peak_rss_kib": sup_hwm, "nproc": std::thread::available_parallelism().map_or(0, |n| n.get())})
    );
    Ok(())
}

/// K plain Gymnasium loops side by side (no IPC), summed steps per second.
fn python_limit_steps_per_s(env: &str, policy: &Path, k: usize, seconds: f64) -> anyhow::Result<f64> {
    sum_of_loops("hdca_farm.bench_loop", k, |i| {
        let mut c = Command::new(python_exe());
        c.args(["-m", "hdca_farm.bench_loop", "--env", env, "--seconds", &seconds.to_string()])
            .arg("--policy")
            .arg(policy);
        c.args(["--offset", &i.to_string()]);
        c
    })
}

/// The Python-worker benchmark: a farm of K Python workers against K plain Gymnasium loops,
/// with the paper's LunarLander policy shape (MLP, 100 tanh units) at fixed random weights.
pub fn run_python(task: &TaskRef, workers: &[usize], seconds: f64, reps: usize) -> anyhow::Result<()> {
    let TaskRef::Gym(g) = task else { anyhow::bail!("run_python needs a gym: task") };
    let spec = g.policy_spec(Architecture::Mlp { hidden: 100 });
    let mut rng = Stream::new(12345, &[kind::INIT]);
    let params: Vec<f64> = (0..spec.num_params()).map(|_| rng.uniform(-0.3, 0.3)).collect();
    let dir = std::env::temp_dir().join(format!("hdca-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let policy_path = dir.join("policy.json");
    hdca_policy::PolicyFile::from_params(&task.name(), &spec, &params, None).write(&policy_path)?;
    let mut throughput = Vec::new();
    for &k in workers {
        // Python workers only (a gym: task): `exe` is not started.
        let opts = FarmOptions::new(task.clone(), spec.clone(), k, std::env::current_exe()?);
        let mut farm = Farm::start(opts)?;
        let plain = Baseline::new("plain loops", "plain_loops", Some(0.9), |_| {
            python_limit_steps_per_s(&g.env, &policy_path, k, seconds)
        });
        let side = Side { task: task.name(), k, seconds, reps };
        let mut r =
            compare(&side, || farm_steps_per_s(&mut farm, &params, seconds, PY_JOBS_PER_WORKER * k), vec![plain])?;
        let worker_hwm = farm.worker_pids().first().and_then(|&pid| vm_hwm_kib(pid));
        drop(farm);
        r["worker_peak_rss_kib"] = json!(worker_hwm);
        throughput.push(r);
    }
    let _ = std::fs::remove_dir_all(&dir);
    println!(
        "{:#}",
        json!({"task": task.name(), "policy": "mlp:100 (fixed random weights)", "throughput": throughput})
    );
    Ok(())
}

/// What one side-by-side comparison is about (for its printout).
struct Side {
    task: String,
    k: usize,
    seconds: f64,
    reps: usize,
}

/// One thing the farm is compared with: its name, its JSON key, the target of farm / it (if
/// any), and how to measure its steps per second (given the env steps the farm did in its latest
/// measurement, for a baseline that runs a fixed number of steps).
struct Baseline<'a> {
    name: String,
    key: String,
    target: Option<f64>,
    measure: Box<dyn FnMut(u64) -> anyhow::Result<f64> + 'a>,
}

impl<'a> Baseline<'a> {
    fn new(name: &str, key: &str, target: Option<f64>, measure: impl FnMut(u64) -> anyhow::Result<f64> + 'a) -> Self {
        Baseline { name: name.into(), key: key.into(), target, measure: Box::new(measure) }
    }
}

/// Measure the farm and each baseline `reps` times, the farm first in even repetitions and last
/// in odd ones (so slow drift of the shared machine hits every side alike), print each
/// repetition, and return the medians as a JSON row. The first baseline's ratio is also the row's
/// `ratio_median` and `ratios` (the keys of earlier reports).
fn compare(
    side: &Side,
    mut farm: impl FnMut() -> anyhow::Result<f64>,
    mut baselines: Vec<Baseline<'_>>,
) -> anyhow::Result<serde_json::Value> {
    let Side { task, k, seconds, reps } = side;
    let mut farms = Vec::new();
    let mut rates: Vec<Vec<f64>> = vec![Vec::new(); baselines.len()];
    let mut farm_steps = 0u64;
    for rep in 0..*reps {
        let mut f = None;
        let mut measure_farm = |f: &mut Option<f64>, steps: &mut u64| -> anyhow::Result<()> {
            let r = farm()?;
            *steps = (r * seconds).round() as u64;
            *f = Some(r);
            Ok(())
        };
        if rep % 2 == 0 {
            measure_farm(&mut f, &mut farm_steps)?;
        }
        let mut order: Vec<usize> = (0..baselines.len()).collect();
        if rep % 2 == 1 {
            order.reverse();
        }
        let mut this = vec![0.0; baselines.len()];
        for i in order {
            this[i] = (baselines[i].measure)(farm_steps)?;
        }
        if rep % 2 == 1 {
            measure_farm(&mut f, &mut farm_steps)?;
        }
        let f = f.expect("the farm was measured");
        let line: Vec<String> =
            baselines.iter().zip(&this).map(|(b, l)| format!("{} {l:.0} (ratio {:.3})", b.name, f / l)).collect();
        eprintln!("  {task} workers={k} rep {rep}: farm {f:.0} steps/s; {}", line.join("; "));
        farms.push(f);
        for (v, l) in rates.iter_mut().zip(this) {
            v.push(l);
        }
    }
    let fm = median(&mut farms.clone());
    let mut row = json!({"workers": k, "seconds_per_side": seconds, "reps": reps, "farm_steps_per_s_median": fm});
    for (i, (b, v)) in baselines.iter().zip(&rates).enumerate() {
        let mut ratios: Vec<f64> = farms.iter().zip(v).map(|(f, l)| f / l).collect();
        let (lm, rm) = (median(&mut v.clone()), median(&mut ratios.clone()));
        let target = b.target.map_or(String::new(), |t| format!(" (target >= {t})"));
        eprintln!("{task} workers={k}: median farm {fm:.0} steps/s, {} {lm:.0} steps/s, ratio {rm:.3}{target}", b.name);
        row[format!("{}_steps_per_s_median", b.key)] = json!(lm);
        row[format!("ratio_vs_{}_median", b.key)] = json!(rm);
        row[format!("ratios_vs_{}", b.key)] = json!(ratios);
        if i == 0 {
            row["ratio_median"] = json!(rm);
            row["ratios"] = json!(std::mem::take(&mut ratios));
        }
    }
    Ok(row)
}
