//! The head at cluster scale, simulated on this machine (`scripts/bench --head-scale`): many
//! host agents whose workers sleep a chosen time per rollout instead of running MuJoCo
//! (`HDCA_FARM_SIMULATE_ROLLOUT_US`, a test-only feature of builds with `fault-injection`),
//! against one head, on Humanoid's policy shape (348 × 17, normalised, so every result carries
//! its 348-dimension observation statistics as a real one does).
//!
//! Two namespace hosts (tests/netns-hosts.sh; root): the head in one, every agent in the other,
//! joined by the hosts' veth bridge. This process sets them up and starts the agents; its
//! `scale-head` subcommand, inside the head's host, is the head (a [`Farm`] with no local
//! workers and a Zenoh head) and measures, per iteration: wall time against the ideal
//! (rollout cost × waves of rollouts over the workers), and the head process's CPU time. Two
//! iteration shapes: ARS's Humanoid (230 directions × 2 sides, one rollout each, as dense-noise
//! seeds) and HDCA's screen-confirm round (64 full-block candidates, each a 5,916-coordinate
//! delta, plus the current policy's 4 rollouts), the heaviest messages HDCA sends; the default
//! chain-confirm's iterations are ARS steps and one confirmation.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use hdca_core::{DenseNoise, EvalRequest, Proposal};
use hdca_farm::{Farm, FarmOptions};
use hdca_policy::Architecture;
use hdca_tasks::{TaskId, TaskOptions, TaskRef, models_dir};
use serde_json::json;

use crate::bench::median;

fn hosts(args: &[&str]) -> Command {
    let mut c = Command::new(Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/netns-hosts.sh"));
    c.args(args).env("HF_NS", format!("hs{}", std::process::id() % 10_000)).env("HF_HOSTS", "head b");
    c
}

/// Hosts torn down when dropped.
struct Up;

impl Drop for Up {
    fn drop(&mut self) {
        let _ = hosts(&["down"]).status();
    }
}

/// What to simulate.
#[derive(Clone, Debug)]
pub struct Scale {
    /// Host agents.
    pub agents: usize,
    /// Workers per agent.
    pub workers: usize,
    /// Simulated rollout costs, in milliseconds: one farm (and set of agents) each.
    pub rollout_ms: Vec<f64>,
    /// Measured iterations per shape and cost (after one warm-up iteration).
    pub iterations: usize,
}

/// CPU seconds (user + system) of process `pid` so far.
fn cpu_seconds(pid: u32) -> f64 {
    let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else { return 0.0 };
    let fields: Vec<&str> = stat.rsplit_once(')').map_or(vec![], |(_, r)| r.split_whitespace().collect());
    let ticks = |i: usize| fields.get(i).and_then(|x| x.parse::<f64>().ok()).unwrap_or(0.0);
    // SAFETY: sysconf has no preconditions.
    (ticks(11) + ticks(12)) / unsafe { nix::libc::sysconf(nix::libc::_SC_CLK_TCK) } as f64
}

/// Every descendant of `pid` (its workers, for an agent), from /proc.
fn descendants(pid: u32) -> Vec<u32> {
    let mut out = Vec::new();
    let mut todo = vec![pid];
    while let Some(p) = todo.pop() {
        let kids = std::fs::read_to_string(format!("/proc/{p}/task/{p}/children")).unwrap_or_default();
        for k in kids.split_whitespace().filter_map(|k| k.parse::<u32>().ok()) {
            out.push(k);
            todo.push(k);
        }
    }
    out
}

/// The orchestrator: hosts up, the head inside one, agents on request in the other.
pub fn run(farm_exe: &Path, s: &Scale) -> anyhow::Result<()> {
    anyhow::ensure!(
        nix::unistd::geteuid().is_root(),
        "the head-scale benchmark makes network namespaces: run it as root"
    );
    anyhow::ensure!(hosts(&["up"]).status()?.success(), "tests/netns-hosts.sh up failed");
    let _up = Up;
    let ip = String::from_utf8(hosts(&["ip", "head"]).output()?.stdout)?.trim().to_string();
    let listen = format!("tcp/{ip}:7447");
    let costs: Vec<String> = s.rollout_ms.iter().map(|c| c.to_string()).collect();
    let mut head = hosts(&["on", "head"])
        .arg(std::env::current_exe()?)
        .args([
            "scale-head",
            "--listen",
            &listen,
            "--agents",
            &s.agents.to_string(),
            "--workers",
            &s.workers.to_string(),
        ])
        .args(["--iterations", &s.iterations.to_string(), "--rollout-ms", &costs.join(",")])
        .stdout(Stdio::piped())
        .spawn()?;
    let mut agents: Vec<Child> = Vec::new();
    let mut agents_cpu = Vec::new();
    let mut report = None;
    // CPU per process of the agents and their workers; a process that came or went between two
    // readings counts only while it was there in both.
    let mut cpu_at_start = std::collections::HashMap::new();
    let agent_cpu = |agents: &[Child]| -> std::collections::HashMap<u32, f64> {
        agents
            .iter()
            .flat_map(|a| std::iter::once(a.id()).chain(descendants(a.id())))
            .map(|p| (p, cpu_seconds(p)))
            .collect()
    };
    let mut measured_since: Option<Instant> = None;
    for line in BufReader::new(head.stdout.take().expect("piped")).lines() {
        let line = line?;
        if let Some(us) = line.strip_prefix("agents ") {
            for _ in 0..s.agents {
                agents.push(
                    hosts(&["on", "b"])
                        .arg(farm_exe)
                        .args(["--log-level", "warn", "host-agent", "--connect", &listen])
                        .args(["--workers", &s.workers.to_string(), "--wait", "120"])
                        .env("HDCA_FARM_SIMULATE_ROLLOUT_US", us.trim())
                        .stdout(Stdio::null())
                        .spawn()?,
                );
            }
        } else if line == "measuring" {
            cpu_at_start = agent_cpu(&agents);
            measured_since = Some(Instant::now());
        } else if line == "measured" {
            let wall = measured_since.take().map_or(0.0, |t| t.elapsed().as_secs_f64());
            let used: f64 = agent_cpu(&agents)
                .iter()
                .filter_map(|(p, end)| cpu_at_start.get(p).map(|start: &f64| (end - start).max(0.0)))
                .sum();
            agents_cpu.push(used / wall.max(1e-9));
        } else if line == "done with agents" {
            // The head's farm is gone: its agents leave by themselves (--rejoin); do not wait long.
            for a in &mut agents {
                let _ = nix::sys::signal::kill(
                    nix::unistd::Pid::from_raw(a.id() as i32),
                    nix::sys::signal::Signal::SIGTERM,
                );
            }
            for mut a in agents.drain(..) {
                let _ = a.wait();
            }
        } else if line.starts_with('{') || report.is_some() {
            report.get_or_insert_with(String::new).push_str(&(line + "\n"));
        }
    }
    let st = head.wait()?;
    for mut a in agents {
        let _ = a.kill();
        let _ = a.wait();
    }
    anyhow::ensure!(st.success(), "the head of the head-scale benchmark failed");
    let mut doc: serde_json::Value = serde_json::from_str(&report.unwrap_or_default())?;
    doc["agents_cpu_cores_while_measuring"] = json!(agents_cpu);
    eprintln!(
        "agents and their workers together used {agents_cpu:.2?} cores while measured (the same 2 cores as the head)"
    );
    println!("{doc:#}");
    Ok(())
}

/// An iteration's shape: its evaluation requests, one rollout each.
fn proposal(shape: &str, iteration: u64, n_params: usize) -> Proposal {
    let one =
        |index: u32, seed: u64| EvalRequest { index, deltas: vec![], seeds: vec![seed], noise: None, block: vec![] };
    let evals: Vec<EvalRequest> = match shape {
        // ARS V2-t on Humanoid: 230 directions, both signs, one rollout per side.
        "ars" => (0..460u32)
            .map(|i| EvalRequest {
                noise: Some(DenseNoise {
                    seed: iteration * 1000 + u64::from(i / 2),
                    scale: if i % 2 == 0 { 0.0075 } else { -0.0075 },
                    ball: false,
                }),
                ..one(i, iteration * 1000 + u64::from(i))
            })
            .collect(),
        // One HDCA screening round on Humanoid's full block: 64 candidates with a delta on every
        // coordinate, then the current policy's 4 rollouts.
        _ => (0..68u32)
            .map(|i| EvalRequest {
                deltas: if i < 64 { vec![1e-3 * (f64::from(i) - 32.0); n_params] } else { vec![] },
                ..one(i, iteration * 1000 + u64::from(i))
            })
            .collect(),
    };
    let block = if shape == "ars" { vec![] } else { (0..n_params as u32).collect() };
    Proposal { iteration, block, evals, confirmation: false }
}

/// The head's side (inside the head's host): every measurement, then the JSON report.
pub fn head(farm_exe: &Path, listen: &str, s: &Scale) -> anyhow::Result<()> {
    let task = TaskId::Humanoid;
    let spec = task.load(&models_dir())?.policy_spec(Architecture::Linear { bias: false });
    let n_params = spec.num_params();
    let params = vec![0.0; n_params];
    let norm = hdca_policy::Normalizer { mean: vec![0.0; spec.obs_dim], std: vec![1.0; spec.obs_dim] };
    let native = TaskRef::native_with(TaskOptions::defaults(task))?;
    let workers = s.agents * s.workers;
    let me = std::process::id();
    let mut rows = Vec::new();
    for &cost_ms in &s.rollout_ms {
        let mut farm = Farm::start(FarmOptions {
            worker_command: vec!["--log-level".into(), "warn".into(), "worker".into()],
            remote_hosts: true,
            min_ready: workers,
            normalize: true,
            ..FarmOptions::new(native.clone(), spec.clone(), 0, farm_exe.to_path_buf())
        })?;
        let link = hdca_remote::Head::listen(hdca_remote::HeadOptions {
            run_id: farm.run_id().to_string(),
            listen: listen.to_string(),
            security: hdca_remote::Security::default(),
            task: native.clone(),
            spec: spec.clone(),
            normalize: true,
            depth: farm.options().depth,
            waker: farm.waker()?,
        })?;
        farm.attach_remote(Box::new(link));
        let joined = Instant::now();
        println!("agents {}", (cost_ms * 1000.0).round() as u64);
        farm.wait_for_workers()?;
        let join_s = joined.elapsed().as_secs_f64();
        eprintln!("{} agents x {} workers joined in {join_s:.1} s (rollout cost {cost_ms} ms)", s.agents, s.workers);
        for shape in ["ars", "hdca"] {
            let rollouts = proposal(shape, 0, n_params).evals.len();
            let waves = rollouts.div_ceil(workers);
            let ideal = waves as f64 * cost_ms / 1000.0;
            farm.evaluate(&proposal(shape, 1, n_params), &params, Some(&norm))?; // warm-up: the policy reaches everyone
            println!("measuring");
            let (mut walls, mut cpus, mut first_starts, mut deliveries) =
                (Vec::new(), Vec::new(), Vec::new(), Vec::new());
            let (cpu0, t0) = (cpu_seconds(me), Instant::now());
            let unix =
                || std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64());
            for k in 0..s.iterations {
                let (c, t, began) = (cpu_seconds(me), Instant::now(), unix());
                let out = farm.evaluate(&proposal(shape, 2 + k as u64, n_params), &params, Some(&norm))?;
                let ended = unix();
                anyhow::ensure!(out.iter().all(|r| !r.failed), "an evaluation failed");
                walls.push(t.elapsed().as_secs_f64());
                cpus.push(cpu_seconds(me) - c);
                // A simulated rollout's return is the time it ended (one clock: every host is a
                // namespace of this machine). The first began `cost` before it ended.
                let ends = out.iter().flat_map(|r| r.returns.iter().copied());
                let (first, last) = ends.fold((f64::INFINITY, 0.0f64), |(lo, hi), x| (lo.min(x), hi.max(x)));
                first_starts.push(first - cost_ms / 1000.0 - began);
                deliveries.push(ended - last);
            }
            let (cpu_total, wall_total) = (cpu_seconds(me) - cpu0, t0.elapsed().as_secs_f64());
            println!("measured");
            let mut sorted = walls.clone();
            sorted.sort_by(|a, b| a.partial_cmp(b).unwrap());
            let q = |p: f64| sorted[((sorted.len() as f64 - 1.0) * p).round() as usize];
            let med = median(&mut walls.clone());
            let head_cores = cpu_total / wall_total;
            let jobs_per_s = (rollouts * s.iterations) as f64 / wall_total;
            let overhead = med / ideal - 1.0;
            let (to_first, delivery) = (median(&mut first_starts.clone()), median(&mut deliveries.clone()));
            eprintln!(
                "{shape}: {rollouts} rollouts/iteration over {workers} workers ({waves} waves of {cost_ms} ms = ideal {:.0} ms): \
                 median {:.0} ms, p90 {:.0} ms, max {:.0} ms; overhead {:+.1}% of the ideal (first rollout began after {:.1} ms, \
                 the head had the last result {:.1} ms after it ended); head {:.2} cores, {:.1} ms CPU per iteration; \
                 {jobs_per_s:.0} jobs/s",
                ideal * 1e3,
                med * 1e3,
                q(0.9) * 1e3,
                q(1.0) * 1e3,
                overhead * 100.0,
                to_first * 1e3,
                delivery * 1e3,
                head_cores,
                median(&mut cpus.clone()) * 1e3,
            );
            rows.push(json!({
                "shape": shape, "rollout_ms": cost_ms, "rollouts_per_iteration": rollouts, "workers": workers,
                "waves": waves, "ideal_s": ideal, "iteration_s": walls, "median_s": med, "p90_s": q(0.9), "max_s": q(1.0),
                "overhead_of_ideal": overhead, "head_cores": head_cores, "head_cpu_s_per_iteration": cpus,
                "first_rollout_began_after_s": first_starts, "last_result_at_head_after_s": deliveries,
                "jobs_per_s": jobs_per_s, "join_s": join_s,
            }));
        }
        drop(farm);
        println!("done with agents");
        std::thread::sleep(Duration::from_millis(500));
    }
    println!(
        "{:#}",
        json!({"task": "Humanoid", "params": n_params, "agents": s.agents, "workers_per_agent": s.workers,
               "iterations": s.iterations, "rows": rows})
    );
    Ok(())
}

/// The hdca-farm binary beside this one must have the simulation (a `fault-injection` build).
pub fn check_farm(farm_exe: &Path) -> anyhow::Result<PathBuf> {
    let out = Command::new(farm_exe)
        .args(["worker", "--run-id", "0", "--slot", "0", "--env", "Swimmer", "--arch", "linear"])
        .env("HDCA_FARM_SIMULATE_ROLLOUT_US", "x")
        .output()?;
    let err = String::from_utf8_lossy(&out.stderr);
    anyhow::ensure!(
        !err.contains("test-only feature"),
        "{} has no simulated rollouts: build it with `--features hdca-cli/fault-injection` (scripts/bench --head-scale does)",
        farm_exe.display()
    );
    Ok(farm_exe.to_path_buf())
}
