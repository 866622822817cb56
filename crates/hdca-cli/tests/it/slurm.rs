//! Slurm as users run it (scripts/slurm): each test brings up a real one-node cluster
//! (tests/slurm-cluster.sh: munged, slurmctld and slurmd from Debian's packages) inside a
//! network-namespace host of tests/netns-hosts.sh, so the node's address, the head's and the
//! daemons' ports are that host's own. Needs root, the packages (.ci/run installs them) and what
//! the multi-host tests need; without them each test says why it skipped.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use crate::common::*;
use crate::remote::{Hosts, Shared, has, log_of, plain_policy_with};

/// A one-node Slurm cluster in host `n1`; its daemons go with the host when dropped.
struct Cluster {
    hosts: Hosts,
    dir: Shared,
    conf: PathBuf,
}

impl Cluster {
    fn up(name: &str) -> Option<Cluster> {
        if !nix::unistd::geteuid().is_root() {
            eprintln!("skipped: a Slurm cluster runs its jobs as their user, which needs root");
            return None;
        }
        for tool in ["munged", "slurmctld", "slurmd", "sbatch"] {
            if !has(tool) {
                eprintln!("skipped: {tool} is not installed (apt-get install slurm-wlm munge; .ci/run does)");
                return None;
            }
        }
        let hosts = Hosts::up(&["n1"])?;
        let dir = Shared::new(&format!("slurm-{name}"));
        let state = dir.0.join("cluster");
        let out = hosts
            .script(&["on", "n1"])
            .arg(root().join("tests/slurm-cluster.sh"))
            .arg("up")
            .arg(&state)
            .env("SLURM_NODE_ADDR", hosts.ip("n1"))
            .env("SLURM_MOUNT_CGROUP", "1")
            .output()
            .unwrap();
        assert!(out.status.success(), "slurm-cluster.sh up: {}", String::from_utf8_lossy(&out.stderr));
        Some(Cluster { hosts, conf: state.join("slurm.conf"), dir })
    }

    /// `prog` on the cluster's node, as a user on it would run it (from the checkout).
    fn cmd(&self, prog: impl AsRef<std::ffi::OsStr>) -> Command {
        let mut c = self.hosts.script(&["on", "n1"]);
        c.arg(prog)
            .env("SLURM_CONF", &self.conf)
            .env("HDCA_FARM_ROOT", root())
            .env("HDCA_FARM_BIN", env!("CARGO_BIN_EXE_hdca-farm"))
            .current_dir(root());
        c
    }

    /// Run a Slurm command; its stdout.
    fn slurm(&self, args: &[&str]) -> String {
        let out = self.cmd(args[0]).args(&args[1..]).output().unwrap();
        assert!(out.status.success(), "{args:?}: {}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8(out.stdout).unwrap()
    }

    /// `sbatch --parsable ARGS` with `env` set; the job id.
    fn sbatch(&self, args: &[&str], env: &[(&str, &Path)]) -> String {
        let mut c = self.cmd("sbatch");
        c.arg("--parsable").arg(format!("--chdir={}", root().display())).args(args);
        for (k, v) in env {
            c.env(k, v);
        }
        let out = c.output().unwrap();
        assert!(out.status.success(), "sbatch {args:?}: {}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8(out.stdout).unwrap().trim().split(';').next().unwrap().to_string()
    }

    /// squeue's state of job `id` ("" once it has left the queue, or once slurmctld has
    /// forgotten it and calls its id invalid).
    fn state(&self, id: &str) -> String {
        let out = self.cmd("squeue").args(["-h", "-j", id, "-o", "%T"]).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        if !out.status.success() && err.contains("Invalid job id") {
            return String::new();
        }
        assert!(out.status.success(), "squeue -j {id}: {err}");
        String::from_utf8(out.stdout).unwrap().trim().to_string()
    }

    /// Wait (bounded at 240 s) until job `id` and every task of it have left the queue, with
    /// the cluster's logs and `logs` in the message if not.
    fn wait_gone(&self, id: &str, logs: &[&Path]) {
        self.wait(&format!("job {id} to end"), logs, || self.state(id).is_empty());
    }

    /// Start requeued job `id` again without Slurm's hold, until `started`. Slurm holds a
    /// requeued job about two minutes (its begin time), and refuses a launch within the second
    /// of the kill (the old credential is revoked until then): so once the job is pending, wait
    /// 3 s and make it eligible, as an operator would (again every 10 s while it is pending).
    fn start_requeued(&self, id: &str, logs: &[&Path], mut started: impl FnMut() -> bool) {
        self.wait(&format!("job {id} to be requeued"), logs, || self.state(id) == "PENDING" || started());
        std::thread::sleep(Duration::from_secs(3));
        let mut last: Option<Instant> = None;
        self.wait(&format!("job {id} to start again"), logs, || {
            if self.state(id) == "PENDING" && last.is_none_or(|t| t.elapsed() > Duration::from_secs(10)) {
                let _ = self.cmd("scontrol").args(["update", &format!("jobid={id}"), "StartTime=now"]).output();
                last = Some(Instant::now());
            }
            started()
        });
    }

    fn wait(&self, what: &str, logs: &[&Path], mut ok: impl FnMut() -> bool) {
        let deadline = Instant::now() + Duration::from_secs(240);
        while !ok() {
            if Instant::now() > deadline {
                let mut all: Vec<PathBuf> = logs.iter().map(|p| p.to_path_buf()).collect();
                all.push(self.dir.0.join("cluster/log/slurmctld.log"));
                all.push(self.dir.0.join("cluster/log/slurmd.log"));
                let tails: Vec<String> = all
                    .iter()
                    .map(|p| {
                        let text = log_of(p);
                        let lines: Vec<&str> = text.lines().collect();
                        format!("--- {}:\n{}", p.display(), lines[lines.len().saturating_sub(30)..].join("\n"))
                    })
                    .collect();
                panic!("timed out waiting for {what}\n{}", tails.join("\n"));
            }
            std::thread::sleep(Duration::from_millis(250));
        }
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ = self
            .hosts
            .script(&["on", "n1"])
            .arg(root().join("tests/slurm-cluster.sh"))
            .arg("down")
            .arg(self.dir.0.join("cluster"))
            .env("SLURM_CONF", &self.conf)
            .output();
    }
}

/// scripts/slurm/run.sbatch on a one-node allocation: the head in the batch step, a host agent
/// in an `srun` step on the same node, over mutual TLS with the node's certificate, at the
/// address Slurm gives the node. The policy bytes are a single-host run's.
#[test]
fn a_batch_job_runs_a_head_and_an_agent_with_the_single_host_bytes() {
    let Some(c) = Cluster::up("batch") else { return };
    if !has("openssl") {
        eprintln!("skipped: openssl is not installed (apt-get install openssl)");
        return;
    }
    let certs = c.dir.0.join("certs");
    for args in [vec!["ca"], vec!["host", "n1", &c.hosts.ip("n1")]] {
        let st = Command::new(root().join("scripts/certs")).arg(&certs).args(&args).output().unwrap();
        assert!(st.status.success(), "scripts/certs {args:?}: {}", String::from_utf8_lossy(&st.stderr));
    }
    let plain = plain_policy_with(&c.dir.0.join("plain"), "4", &["--seed", "3"]);
    let run = c.dir.0.join("run");
    let out = c.dir.0.join("job.out");
    let flags = ["--env", "Swimmer", "--seed", "3", "--max-iterations", "4"];
    let mut args = vec!["-o", out.to_str().unwrap(), "scripts/slurm/run.sbatch", run.to_str().unwrap()];
    args.extend(flags);
    let id = c.sbatch(&args, &[("HDCA_FARM_TLS_DIR", &certs), ("HDCA_FARM_WORKERS", Path::new("2"))]);
    c.wait_gone(&id, &[&out]);
    let log = log_of(&out);
    assert!(log.contains(&format!("head on n1 at tls/{}:", c.hosts.ip("n1"))), "{log}");
    assert!(log.contains("remote host joined") && log.contains("start ended (exit 0)"), "{log}");
    assert_eq!(std::fs::read(run.join("policy.json")).unwrap(), plain, "{log}");
}

/// `scontrol requeue` of a running job: Slurm kills it (SIGTERM to every process of the job),
/// the head checkpoints and stops, the script exits 75, and the requeued job resumes the run
/// from its checkpoint, with passwords this time. Then the time limit's warning (SIGUSR1 to the
/// batch shell, which `--signal=B:USR1@120` asks for): the script stops the run and requeues
/// the job itself. Every iteration is in metrics.jsonl once, the run learned after each stop,
/// and the bytes are an undisturbed single-host run's.
#[test]
fn scontrol_requeue_and_the_time_limit_warning_end_with_the_undisturbed_bytes() {
    let Some(c) = Cluster::up("requeue") else { return };
    let auth = c.dir.0.join("auth");
    std::fs::create_dir_all(&auth).unwrap();
    std::fs::write(auth.join("head.auth"), "n1:0f3c9a51e2b84d7a\n").unwrap();
    std::fs::write(auth.join("n1.auth"), "n1:0f3c9a51e2b84d7a\n").unwrap();
    let more = ["--seed", "5", "--target", "1e9"];
    let plain = plain_policy_with(&c.dir.0.join("plain"), "12", &more);
    let run = c.dir.0.join("run");
    let out = c.dir.0.join("job.out");
    let mut args = vec!["-o", out.to_str().unwrap(), "scripts/slurm/run.sbatch", run.to_str().unwrap()];
    args.extend(["--env", "Swimmer", "--max-iterations", "12"]);
    args.extend(more);
    let id = c.sbatch(&args, &[("HDCA_FARM_AUTH_DIR", &auth), ("HDCA_FARM_WORKERS", Path::new("2"))]);
    let restarted =
        |n: u32| c.start_requeued(&id, &[&out], || log_of(&out).contains(&format!("(restart {n}): resume")));
    let checkpoint = |k: u32| {
        let at = run.join(format!("checkpoints/iter-{k:08}.json"));
        c.wait(&format!("the run's checkpoint {k}"), &[&out], || at.is_file());
    };
    checkpoint(2);
    c.slurm(&["scontrol", "requeue", &id]);
    restarted(1);
    checkpoint(6);
    c.slurm(&["scancel", "--batch", "--signal=USR1", &id]);
    restarted(2);
    c.wait_gone(&id, &[&out]);
    let log = log_of(&out);
    assert!(log.contains("DUE TO JOB REQUEUE") && log.contains("SIGTERM: stopping the run at a checkpoint"), "{log}");
    // Each stop ended the script with 75 (it says so as it exits), and the last job with 0.
    assert_eq!(log.matches("resumes it (exit 75)").count(), 2, "{log}");
    assert!(log.contains("SIGUSR1: stopping the run at a checkpoint") && log.contains("requeueing job"), "{log}");
    assert!(log.contains("resume ended (exit 0)"), "{log}");
    let iterations: Vec<u64> = metrics(&run)
        .iter()
        .filter(|m| m.get("accepted").is_some())
        .map(|m| m["iteration"].as_u64().unwrap())
        .collect();
    assert_eq!(iterations, (0..12).collect::<Vec<u64>>(), "every iteration once, in order");
    let resumed_at: Vec<u64> = log
        .lines()
        .filter_map(|l| l.split("resuming checkpoint=").nth(1))
        .filter_map(|l| l.split("iteration=").nth(1))
        .filter_map(|i| i.trim().parse().ok())
        .collect();
    assert_eq!(resumed_at.len(), 2, "two resumes: {log}");
    let accepted_from = |from: u64| {
        metrics(&run)
            .iter()
            .filter(|m| m["iteration"].as_u64().is_some_and(|i| i >= from) && m["accepted"] == true)
            .count()
    };
    for at in resumed_at {
        assert!(accepted_from(at) > 0, "the run should still learn after the stop at iteration {at}");
    }
    assert_eq!(std::fs::read(run.join("policy.json")).unwrap(), plain, "{log}");
}

/// A 2-seed x 2-variant plan as a 4-task job array (scripts/slurm/submit-study), its report
/// written by the job that runs after the array, and its first task requeued mid-run
/// (`scontrol requeue`): the same report as scripts/study's for the same plan run one run
/// after another, and the same policy bytes run by run.
#[test]
fn a_job_array_runs_a_plan_and_reports_as_scripts_study_does() {
    let Some(c) = Cluster::up("array") else { return };
    let d = &c.dir.0;
    let plan = |name: &str| {
        let p = d.join(format!("{name}.toml"));
        std::fs::write(
            &p,
            format!(
                "name = \"{name}\"\nreport = \"{}\"\nphase = \"tuning\"\ntasks = [\"Swimmer\"]\nseeds = [1, 2]\n\
                 budget = 200000\nworkers = 1\nbaseline = \"hdca\"\nout = \"{}\"\n\n[variants.hdca]\nalgo = \"hdca\"\n\n\
                 [variants.ars]\nalgo = \"ars\"\n",
                d.join(format!("report-{name}.md")).display(),
                d.join(name).display()
            ),
        )
        .unwrap();
        p
    };
    let (array, serial) = (plan("on-slurm"), plan("one-by-one"));
    let out = c
        .cmd(root().join("scripts/slurm/submit-study"))
        .arg(&array)
        .arg(format!("--output={}/slurm-%A_%a.out", d.display()))
        .env("STUDY_NO_BUILD", "1")
        .env("STUDY_BIN", env!("CARGO_BIN_EXE_hdca-farm"))
        .output()
        .unwrap();
    let said = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(out.status.success(), "submit-study: {said}{}", String::from_utf8_lossy(&out.stderr));
    // "submit-study: 4 run(s) in array job A; the report job R writes the report after them"
    let words: Vec<&str> = said.split_whitespace().collect();
    assert_eq!(words.get(1), Some(&"4"), "{said}");
    let (array_id, report_id) = (words[6].trim_end_matches(';'), words[10]);
    let logs: Vec<PathBuf> = (0..4).map(|k| d.join(format!("slurm-{array_id}_{k}.out"))).collect();
    let log_refs: Vec<&Path> = logs.iter().map(PathBuf::as_path).collect();
    // Task 0 is hdca seed 1 (the plan's order): requeue it once its run has a checkpoint.
    let first = d.join("on-slurm/Swimmer/hdca/seed1/checkpoints/iter-00000001.json");
    c.wait("task 0's first checkpoint", &log_refs, || first.is_file());
    let task0 = format!("{array_id}_0");
    c.slurm(&["scontrol", "requeue", &task0]);
    c.start_requeued(&task0, &log_refs, || log_of(&logs[0]).contains("(restart 1)"));
    c.wait_gone(report_id, &log_refs);
    c.wait_gone(array_id, &log_refs);
    for (k, log) in logs.iter().enumerate() {
        let text = log_of(log);
        let runs: Vec<&str> = text.lines().filter(|l| l.starts_with("study: [") && l.contains("...")).collect();
        let want = if k == 0 { vec!["(start,", "(resume,"] } else { vec!["(start,"] };
        assert_eq!(runs.len(), want.len(), "array task {k}: {text}");
        for (line, how) in runs.iter().zip(want) {
            assert!(line.starts_with(&format!("study: [{}/4]", k + 1)) && line.contains(how), "array task {k}: {text}");
        }
    }
    let first = log_of(&logs[0]);
    assert!(first.contains("SIGTERM: stopping the run at a checkpoint"), "{first}");
    assert!(first.contains("(exit 75)") && first.contains("study.sbatch: exit 0"), "{first}");

    let st = Command::new(root().join("scripts/study"))
        .arg(&serial)
        .env("STUDY_NO_BUILD", "1")
        .env("STUDY_BIN", env!("CARGO_BIN_EXE_hdca-farm"))
        .output()
        .unwrap();
    assert!(st.status.success(), "scripts/study: {}", String::from_utf8_lossy(&st.stderr));

    // The sections, with the plan's own name and its run's wall time (a median of seconds)
    // taken out.
    let section = |name: &str| {
        let text = std::fs::read_to_string(d.join(format!("report-{name}.md"))).unwrap();
        text.replace(name, "PLAN")
            .lines()
            .map(|l| {
                if l.starts_with("| `") {
                    let mut cells: Vec<&str> = l.split(" | ").collect();
                    cells[5] = "WALL";
                    cells.join(" | ")
                } else {
                    l.to_string()
                }
            })
            .collect::<Vec<_>>()
            .join("\n")
    };
    let on_slurm = section("on-slurm");
    assert!(on_slurm.contains("| `hdca` | 2 / 2 |") && on_slurm.contains("| `ars` | 2 / 2 |"), "{on_slurm}");
    assert_eq!(on_slurm, section("one-by-one"));
    for variant in ["hdca", "ars"] {
        for seed in [1, 2] {
            let policy =
                |name: &str| std::fs::read(d.join(format!("{name}/Swimmer/{variant}/seed{seed}/policy.json"))).unwrap();
            assert_eq!(policy("on-slurm"), policy("one-by-one"), "{variant} seed {seed}");
        }
    }
}

/// An agent that fails before the run's first iteration (here: its password file is missing)
/// would leave the head waiting for its workers for the rest of the job: run.sbatch stops the
/// head and the job ends with exit 1, naming the node.
#[test]
fn a_batch_job_whose_agent_fails_at_the_start_ends_instead_of_waiting() {
    let Some(c) = Cluster::up("agent-fails") else { return };
    let auth = c.dir.0.join("auth");
    std::fs::create_dir_all(&auth).unwrap();
    std::fs::write(auth.join("head.auth"), "n1:0f3c9a51e2b84d7a\n").unwrap(); // and no n1.auth
    let run = c.dir.0.join("run");
    let out = c.dir.0.join("job.out");
    let args = ["-o", out.to_str().unwrap(), "scripts/slurm/run.sbatch", run.to_str().unwrap(), "--env", "Swimmer"];
    let id = c.sbatch(&args, &[("HDCA_FARM_AUTH_DIR", &auth), ("HDCA_FARM_WORKERS", Path::new("2"))]);
    c.wait_gone(&id, &[&out]);
    let log = log_of(&out);
    assert!(log.contains("the host agent on n1 ended with an error before the first iteration"), "{log}");
    assert!(log.contains("n1.auth"), "the agent's own error names its file: {log}");
    assert!(log.contains("run.sbatch: exit 1"), "{log}");
    assert_eq!(metrics_lines(&run), 0);
}
