//! The farm with real worker processes and real iceoryx2 messages.

use std::path::PathBuf;
use std::process::Stdio;
use std::time::{Duration, Instant};

use crate::common::*;

fn shm_files_with_prefix(prefix: &str) -> Vec<String> {
    std::fs::read_dir("/dev/shm")
        .map(|d| {
            d.flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.starts_with(prefix))
                .collect()
        })
        .unwrap_or_default()
}

#[test]
fn policies_are_identical_for_one_two_and_three_workers() {
    let mut bytes = Vec::new();
    for workers in ["1", "2", "3"] {
        let dir = tmp!(&format!("det{workers}"));
        let o = bin()
            .args(["--log-level", "warn", "start", "--env", "Hopper", "--workers", workers, "--max-iterations", "3"])
            .args(["--candidates", "6"])
            .arg("--run-dir")
            .arg(&dir)
            .output()
            .unwrap();
        assert!(o.status.success(), "workers={workers}: {}", String::from_utf8_lossy(&o.stderr));
        bytes.push((std::fs::read(dir.join("policy.json")).unwrap(), std::fs::read(dir.join("best.json")).unwrap()));
        assert_eq!(metrics_lines(&dir), 3);
    }
    // The in-process trainer is the reference the farm must reproduce.
    let dir = tmp!("det-inproc");
    let o = bin()
        .args(["--log-level", "warn", "train", "--env", "Hopper", "--max-iterations", "3", "--candidates", "6"])
        .arg("--run-dir")
        .arg(&dir)
        .output()
        .unwrap();
    assert!(o.status.success());
    bytes.push((std::fs::read(dir.join("policy.json")).unwrap(), std::fs::read(dir.join("best.json")).unwrap()));
    for b in &bytes[1..] {
        assert!(b == &bytes[0], "policy bytes differ between worker counts");
    }
}

#[test]
fn sigterm_stops_the_run_removes_workers_and_shared_memory() {
    let dir = tmp!("sigterm");
    let mut child = bin()
        .args(["start", "--env", "HalfCheetah", "--workers", "2", "--max-iterations", "1000"])
        .arg("--run-dir")
        .arg(&dir)
        .stderr(Stdio::piped())
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    // Wait (bounded) for the first iteration to be recorded, so the farm is mid-run.
    let deadline = Instant::now() + Duration::from_secs(120);
    while metrics_lines(&dir) == 0 {
        assert!(Instant::now() < deadline, "no iteration recorded within 120 s");
        assert!(child.try_wait().unwrap().is_none(), "supervisor exited early");
        std::thread::sleep(Duration::from_millis(50));
    }
    let workers = worker_pids(child.id());
    assert_eq!(workers.len(), 2, "expected 2 worker processes, found {workers:?}");
    let run_id = run_id(&dir); // from live.json, where the supervisor records it
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(child.id() as i32), nix::sys::signal::Signal::SIGTERM).unwrap();
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(130), "{stderr}");
    for pid in workers {
        assert!(!std::path::Path::new(&format!("/proc/{pid}")).exists(), "worker {pid} survived");
    }
    assert!(shm_files_with_prefix(&format!("hf{run_id}_")).is_empty(), "shared memory left behind");
    let status = json(&dir.join("status.json"));
    assert_eq!(status["state"], "interrupted");
    assert!(status["iteration"].as_u64().unwrap() >= 1);
}

/// Children of `pid` (from /proc).
fn worker_pids(pid: u32) -> Vec<u32> {
    std::fs::read_to_string(format!("/proc/{pid}/task/{pid}/children"))
        .unwrap_or_default()
        .split_whitespace()
        .filter_map(|p| p.parse().ok())
        .collect()
}

#[test]
fn an_idle_farm_uses_no_cpu() {
    // A farm whose workers have nothing to do must block in iceoryx2 waits, not spin. This
    // measures CPU time, not wall time: a spinning process burns ~1 CPU-second per second.
    let spec = hdca_policy::PolicySpec::new(
        hdca_policy::Architecture::Linear { bias: false },
        8,
        2,
        vec![-1.0; 2],
        vec![1.0; 2],
    );
    let task =
        hdca_tasks::TaskRef::native_with(hdca_tasks::TaskOptions::defaults(hdca_tasks::TaskId::Swimmer)).unwrap();
    let exe = PathBuf::from(env!("CARGO_BIN_EXE_hdca-farm"));
    let farm = hdca_farm::Farm::start(hdca_farm::FarmOptions::new(task, spec, 2, exe)).unwrap();
    let pids = farm.worker_pids();
    let before: Vec<f64> = pids.iter().map(|&p| cpu_seconds(p)).collect();
    std::thread::sleep(Duration::from_secs(2));
    let used: Vec<f64> = pids.iter().zip(&before).map(|(&p, b)| cpu_seconds(p) - b).collect();
    drop(farm);
    for u in &used {
        assert!(*u < 0.2, "an idle worker used {u:.2} CPU-seconds in 2 s: {used:?}");
    }
}

#[test]
fn stale_namespaces_of_dead_runs_are_removed_at_start() {
    // Fake the leftovers of a crashed run: a namespace folder owned by a dead process and a
    // shared-memory file with its prefix.
    let run_id = format!("dead{:04x}", std::process::id() & 0xffff);
    let ns = hdca_proto::ensure_iox_root().unwrap().join(&run_id);
    std::fs::create_dir_all(&ns).unwrap();
    // PID 0x7ffffff0 is above Linux's pid_max, so it is never alive.
    std::fs::write(ns.join("owner.pid"), "2147483632").unwrap();
    let shm = PathBuf::from("/dev/shm").join(format!("{}leftover", hdca_proto::shm_prefix(&run_id)));
    std::fs::write(&shm, b"stale").unwrap();
    let dir = tmp!("stale");
    let o = bin()
        .args(["start", "--env", "Swimmer", "--workers", "1", "--max-iterations", "1", "--candidates", "2"])
        .arg("--run-dir")
        .arg(&dir)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(!shm.exists(), "stale shared memory survived");
    assert!(!ns.exists(), "stale namespace folder survived");
}

#[test]
fn corrected_variants_run_on_the_farm_with_identical_bytes() {
    // Bonferroni, common random numbers (paired test) and the confirmation round, through real
    // workers: the confirmation round is a second proposal of the same iteration.
    let cfg_dir = tmp!("variants-cfg");
    std::fs::create_dir_all(&cfg_dir).unwrap();
    let cfg = cfg_dir.join("variants.toml");
    std::fs::write(
        &cfg,
        "[hdca]\ncorrection = \"bonferroni\"\ncommon-random-numbers = true\nconfirm = true\nalpha = 0.2\n",
    )
    .unwrap();
    let run = |cmd: &[&str], name: &str| -> Vec<u8> {
        let dir = tmp!(name);
        let o = bin()
            .args(["--log-level", "warn"])
            .args(cmd)
            .args(["--env", "Swimmer", "--max-iterations", "4", "--candidates", "8", "--config"])
            .arg(&cfg)
            .arg("--run-dir")
            .arg(&dir)
            .output()
            .unwrap();
        assert!(o.status.success(), "{name}: {}", String::from_utf8_lossy(&o.stderr));
        std::fs::read(dir.join("policy.json")).unwrap()
    };
    let one = run(&["start", "--workers", "1"], "variants-w1");
    let two = run(&["start", "--workers", "2"], "variants-w2");
    let inproc = run(&["train"], "variants-inproc");
    assert!(one == two && two == inproc, "variant runs differ between worker counts");
}

#[test]
fn dense_baseline_jobs_give_identical_bytes_on_the_farm() {
    // ES and GLD send dense perturbations as (seed, scale): the workers regenerate them. CMA-ES
    // sends each candidate's σ·B·D·z as deltas of every coordinate.
    for algo in ["es", "gld", "cmaes"] {
        let mut out = Vec::new();
        for (cmd, name) in [(vec!["start", "--workers", "2"], "w2"), (vec!["train"], "inproc")] {
            let dir = tmp!(&format!("dense-{algo}-{name}"));
            let o = bin()
                .args(["--log-level", "warn"])
                .args(&cmd)
                .args(["--env", "Hopper", "--algo", algo, "--max-iterations", "2", "--candidates", "6"])
                .arg("--run-dir")
                .arg(&dir)
                .output()
                .unwrap();
            assert!(o.status.success(), "{algo} {name}: {}", String::from_utf8_lossy(&o.stderr));
            out.push(std::fs::read(dir.join("policy.json")).unwrap());
        }
        assert!(out[0] == out[1], "{algo}: farm and in-process policies differ");
    }
}

#[test]
fn chain_rounds_with_merged_statistics_reach_every_worker() {
    // `chain.merge-stats` changes the normalisation between rounds of one iteration: the
    // farm must send the new policy (θ with the newer statistics) before a round's jobs, or its
    // workers would run the round with the statistics of the round before and differ from the
    // in-process trainer. A CMA-ES chain (`chain.generator = "cmaes"`) sends its generations'
    // candidates as deltas of every coordinate from the chain's mean, under the same rule.
    let cfg_dir = tmp!("merge-cfg");
    std::fs::create_dir_all(&cfg_dir).unwrap();
    let overlay = |merge: bool, generator: &str| {
        let path = cfg_dir.join(format!("merge-{merge}-{generator}.toml"));
        std::fs::write(
            &path,
            format!(
                "[hdca]\nevaluation = \"chain-confirm\"\n[screen]\nconfirm-rollouts = 2\n[chain]\nsteps = 3\ncarry = true\n\
                 merge-stats = {merge}\ngenerator = \"{generator}\"\n[ars]\ndirections = 4\ntop = 2\n[cmaes]\npopulation = 6\n"
            ),
        )
        .unwrap();
        path
    };
    let run_with = |cmd: &[&str], merge: bool, generator: &str, name: &str| -> Vec<u8> {
        let dir = tmp!(name);
        let o = bin()
            .args(["--log-level", "warn"])
            .args(cmd)
            .args(["--env", "Hopper", "--max-iterations", "3", "--config"])
            .arg(overlay(merge, generator))
            .arg("--run-dir")
            .arg(&dir)
            .output()
            .unwrap();
        assert!(o.status.success(), "{name}: {}", String::from_utf8_lossy(&o.stderr));
        assert_eq!(metrics(&dir).iter().map(|m| m["rounds"].as_u64().unwrap()).min(), Some(4), "{name}");
        std::fs::read(dir.join("policy.json")).unwrap()
    };
    let run = |cmd: &[&str], merge: bool, name: &str| run_with(cmd, merge, "ars", name);
    let farm = run(&["start", "--workers", "2"], true, "merge-w2");
    let inproc = run(&["train"], true, "merge-inproc");
    assert!(farm == inproc, "the farm's policy differs from the in-process trainer's");
    let unmerged = run(&["train"], false, "merge-off");
    assert!(unmerged != inproc, "merging the statistics per round changed nothing");
    let cma_farm = run_with(&["start", "--workers", "2"], true, "cmaes", "merge-cma-w2");
    let cma_inproc = run_with(&["train"], true, "cmaes", "merge-cma-inproc");
    assert!(cma_farm == cma_inproc, "a CMA-ES chain's policy differs between the farm and in process");
    assert!(cma_inproc != inproc, "the generator changed nothing");
}

#[test]
fn a_chains_end_verified_on_the_farm_stops_the_run_with_the_in_process_bytes() {
    // `chain.verify-end` with the reset rule (Swimmer, seed 3, short chains of 4 directions and
    // 10 verification episodes to keep it quick): θ's screen stays below 40, and at iteration 6
    // a chain's end passes the screen and its verification episodes, which are a round of jobs
    // with deltas in every coordinate. The run stops there with the end as its
    // policy, the same bytes on the farm as in process. The second config adds re-expression
    // with merged statistics, which rewrite θ (and the carried chain) between rounds: the
    // farm must send that θ before each round.
    let cfg_dir = tmp!("verify-end-cfg");
    std::fs::create_dir_all(&cfg_dir).unwrap();
    let chain = "steps = 2\ncarry = true\ncarry-worse = true\nreset-after = 2\nverify-end = true\n";
    let verify = "[ars]\ndirections = 4\ntop = 2\n[verify]\nepisodes = 10\ninterval = 1\n";
    let configs = [
        (
            "end",
            format!(
                "[hdca]\nevaluation = \"chain-confirm\"\n[chain]\n{chain}{verify}[stop]\ntarget = 40.0\nmax-iterations = 20\n"
            ),
        ),
        (
            "reexpress",
            format!(
                "[policy]\nbias = true\n[hdca]\nevaluation = \"chain-confirm\"\nnormalize-until = 0\nreexpress = true\n\
                 [chain]\n{chain}merge-stats = true\n{verify}[stop]\nmax-iterations = 4\n"
            ),
        ),
    ];
    for (name, text) in configs {
        let cfg = cfg_dir.join(format!("{name}.toml"));
        std::fs::write(&cfg, text).unwrap();
        let run = |cmd: &[&str], tag: &str| -> (Vec<u8>, Vec<serde_json::Value>) {
            let dir = tmp!(&format!("verify-end-{name}-{tag}"));
            let o = bin()
                .args(["--log-level", "warn"])
                .args(cmd)
                .args(["--env", "Swimmer", "--seed", "3", "--config"])
                .arg(&cfg)
                .arg("--run-dir")
                .arg(&dir)
                .output()
                .unwrap();
            assert!(o.status.success(), "{name} {tag}: {}", String::from_utf8_lossy(&o.stderr));
            (std::fs::read(dir.join("policy.json")).unwrap(), metrics(&dir))
        };
        let (farm, lines) = run(&["start", "--workers", "2"], "w2");
        let (inproc, _) = run(&["train"], "inproc");
        assert!(farm == inproc, "{name}: the farm's policy differs from the in-process trainer's");
        let last = lines.last().unwrap();
        if name == "end" {
            // The end's stop: θ moved (accepted) in an iteration whose confirmation ran (a
            // best candidate) and whose verification passed; θ's own screen never started one.
            assert_eq!(last["iteration"], 6, "{last}");
            assert!(last["accepted"].as_bool().unwrap() && last["best_mean"].is_number(), "{last}");
            assert!(last["verification"]["passed"].as_bool().unwrap(), "{last}");
            assert!(last["mean"].as_f64().unwrap() - last["std"].as_f64().unwrap() < 40.0, "{last}");
            assert!(
                lines.iter().all(|l| l["verification"].is_null() || l["best_mean"].is_number()),
                "only ends verified"
            );
        } else {
            assert_eq!(lines.len(), 4);
        }
    }
}

#[test]
fn racing_branches_give_the_in_process_bytes_on_the_farm_through_crashes() {
    // Three branches (Swimmer, short chains), a race every 2 iterations: the branches' rounds go
    // out shifted to their own θ_b, and the races are rounds of their own. Workers crash on three
    // jobs (SIGSEGV, abort, SIGKILL), and the run ends with the in-process trainer's bytes.
    let cfg_dir = tmp!("race-cfg");
    std::fs::create_dir_all(&cfg_dir).unwrap();
    let cfg = cfg_dir.join("race.toml");
    std::fs::write(
        &cfg,
        "[hdca]\nevaluation = \"chain-confirm\"\n[chain]\nsteps = 2\ncarry = true\ncarry-worse = true\n[ars]\ndirections = 4\n\
         top = 2\n[race]\nbranches = 3\nevery = 2\nrollouts = 4\n[stop]\nmax-iterations = 8\n",
    )
    .unwrap();
    let run = |cmd: &[&str], fault: Option<&str>, tag: &str| -> (Vec<u8>, Vec<serde_json::Value>) {
        let dir = tmp!(&format!("race-{tag}"));
        let mut c = bin();
        c.args(["--log-level", "warn"]).args(cmd).args(["--env", "Swimmer", "--seed", "5", "--config"]).arg(&cfg);
        if let Some(f) = fault {
            c.env("HDCA_FARM_FAULT", f);
        }
        let o = c.arg("--run-dir").arg(&dir).output().unwrap();
        assert!(o.status.success(), "{tag}: {}", String::from_utf8_lossy(&o.stderr));
        (std::fs::read(dir.join("policy.json")).unwrap(), metrics(&dir))
    };
    let (farm, lines) = run(&["start", "--workers", "2"], Some("segv@job=25,abort@job=90,kill@job=160"), "w2");
    let (inproc, _) = run(&["train"], None, "inproc");
    assert!(farm == inproc, "the farm's policy differs from the in-process trainer's");
    assert_eq!(lines.last().unwrap()["worker_restarts"], 3);
    let races: Vec<&serde_json::Value> =
        lines.iter().map(|l| &l["race"]).filter(|r| !r["challenger"].is_null()).collect();
    assert_eq!(races.len(), 4, "a race every 2 iterations: {lines:?}");
    let branches: Vec<u64> = lines.iter().map(|l| l["race"]["branch"].as_u64().unwrap()).collect();
    assert_eq!(branches, [0, 1, 2, 0, 1, 2, 0, 1], "iteration i advances branch i mod 3");
}
