//! Crash isolation and checkpoint/resume, with real worker processes and injected faults
//! (HDCA_FARM_FAULT, see crates/hdca-farm/src/worker.rs). The reference for every check is the
//! fault-free run of the same seed: faults may cost time, never change a policy byte. The runs
//! use the default HDCA (screen-confirm), so faults land in screening and confirmation rounds.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use crate::common::*;

const ITERS: &str = "4";

fn start(dir: &Path, fault: Option<&str>, iters: &str) -> Output {
    let mut c = bin();
    c.args(["--log-level", "warn", "start", "--env", "Hopper", "--workers", "2", "--candidates", "6"])
        .args(["--max-iterations", iters])
        .arg("--run-dir")
        .arg(dir);
    if let Some(f) = fault {
        c.env("HDCA_FARM_FAULT", f);
        // Only a hang needs a short deadline to be seen soon. Elsewhere the default stands: on
        // a loaded machine an honest job can take longer than a short one, and a worker killed
        // for it would change the restart counts these tests check.
        if f.contains("hang") {
            c.env("HDCA_FARM_JOB_DEADLINE", "5");
        }
    }
    c.output().unwrap()
}

/// Policy bytes of the fault-free run (computed once).
fn reference() -> &'static (Vec<u8>, Vec<u8>) {
    static R: OnceLock<(Vec<u8>, Vec<u8>)> = OnceLock::new();
    R.get_or_init(|| {
        let dir = tmp!("reference");
        let o = start(&dir, None, ITERS);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        (std::fs::read(dir.join("policy.json")).unwrap(), std::fs::read(dir.join("best.json")).unwrap())
    })
}

fn assert_same_as_reference(dir: &Path) {
    let (p, b) = reference();
    assert!(std::fs::read(dir.join("policy.json")).unwrap() == *p, "policy.json differs from the fault-free run");
    assert!(std::fs::read(dir.join("best.json")).unwrap() == *b, "best.json differs from the fault-free run");
    let iterations: Vec<u64> = metrics(dir).iter().map(|m| m["iteration"].as_u64().unwrap()).collect();
    assert_eq!(iterations, (0..ITERS.parse().unwrap()).collect::<Vec<u64>>(), "metrics.jsonl iterations");
}

fn check_fault(name: &str, fault: &str, restarts: u64) {
    let dir = tmp!(name);
    let o = start(&dir, Some(fault), ITERS);
    assert!(o.status.success(), "{name}: {}", String::from_utf8_lossy(&o.stderr));
    assert_same_as_reference(&dir);
    let m = last_metrics(&dir);
    assert_eq!(m["worker_restarts"].as_u64(), Some(restarts), "{name}: restarts");
    assert!(m["jobs_requeued"].as_u64().unwrap() >= restarts, "{name}: requeued {}", m["jobs_requeued"]);
}

#[test]
fn crashing_workers_change_nothing() {
    // SIGSEGV, abort and SIGKILL inside workers, on three different jobs.
    check_fault("crash", "segv@job=3,abort@job=11,kill@job=20", 3);
}

#[test]
fn a_hung_worker_is_killed_and_its_jobs_requeued() {
    check_fault("hang", "hang@job=5", 1);
}

#[test]
fn malformed_results_are_refused_and_redone() {
    // An answer for a job the worker does not hold, a result with a rollout missing, and a
    // result claiming another protocol version: each gets its worker replaced. A NaN return is
    // redone on another worker without blaming this one (a diverged policy would give it on
    // every worker).
    check_fault("bad", "nan@job=4,wrongjob@job=9,short@job=15,protocol@job=22", 3);
}

#[test]
fn a_diverged_policy_is_a_failed_evaluation_on_the_farm_and_in_process_alike() {
    // Perturbations of ±1e308 overflow the policy's sums to ±inf, and inf − inf gives NaN
    // actions and returns on every worker: the policy's fault. Both evaluators record those
    // candidates as failed evaluations, no worker is replaced, and the bytes agree.
    let cfg = tmp!("diverge-cfg");
    std::fs::create_dir_all(&cfg).unwrap();
    std::fs::write(cfg.join("c.toml"), "[hdca]\nsearch-range = 1e308\n").unwrap();
    let run = |dir: &Path, farm: bool| {
        let mut c = bin();
        c.args(["--log-level", "warn"]).arg(if farm { "start" } else { "train" });
        c.args(["--env", "Swimmer", "--candidates", "6", "--max-iterations", "2", "--config"]).arg(cfg.join("c.toml"));
        if farm {
            c.args(["--workers", "2"]);
        }
        let o = c.arg("--run-dir").arg(dir).output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    let (a, b) = (tmp!("diverge-inproc"), tmp!("diverge-farm"));
    let log_a = run(&a, false);
    let log_b = run(&b, true);
    assert!(log_a.contains("non-finite return") && log_b.contains("non-finite return"), "{log_a}\n{log_b}");
    let (ma, mb) = (last_metrics(&a), last_metrics(&b));
    assert!(ma["failed_evaluations"].as_u64().unwrap() >= 1, "{ma}");
    assert_eq!(ma["failed_evaluations"], mb["failed_evaluations"], "{ma}\n{mb}");
    assert_eq!(mb["worker_restarts"], 0, "{mb}");
    assert!(std::fs::read(a.join("policy.json")).unwrap() == std::fs::read(b.join("policy.json")).unwrap());
}

#[test]
fn a_poisoned_request_is_recorded_as_failed_and_the_run_goes_on() {
    // Request 2 of iteration 1 crashes every worker that runs it. The default HDCA screens in
    // rounds, so position 2 is poisoned in each of iteration 1's rounds: its first-round
    // candidate 2, then whichever survivor sits there.
    let dir = tmp!("poison");
    let o = start(&dir, Some("segv@iter=1:req=2"), ITERS);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{e}");
    assert!(e.contains("recorded as a failed evaluation"), "{e}");
    let lines = metrics(&dir);
    assert_eq!(lines.len(), 4, "the run went on to its iteration limit");
    let failed = lines[1]["failed_evaluations"].as_u64().unwrap();
    assert!(failed >= 1, "{}", lines[1]);
    assert_ne!(lines[1]["best_candidate"], 2, "a failed candidate must never be chosen");
    assert_eq!(lines[1]["worker_restarts"], 3 * failed, "each poisoned job took 3 workers with it");
    let status = json(&dir.join("status.json"));
    assert_eq!(status["state"], "finished");
}

#[test]
fn a_crash_loop_stops_the_run() {
    let dir = tmp!("loop");
    let o = start(&dir, Some("exit@start"), ITERS);
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(e.contains("crash loop"), "{e}");
}

#[test]
fn killed_and_resumed_runs_end_with_identical_policies() {
    const N: &str = "10";
    let reference = tmp!("resume-ref");
    assert!(start(&reference, None, N).status.success());
    let dir = tmp!("resume");
    // Each round runs until it has finished at least one more iteration, then is SIGKILLed after
    // a spread-out delay (landing mid-iteration, mid-checkpoint or mid-metrics write), and the
    // next round resumes. Progress-based, so the number of kills does not depend on machine speed.
    let delays_ms = [0u64, 7, 23, 3, 41, 13, 1, 30, 17, 5];
    let mut kills = 0;
    for round in 0.. {
        assert!(round < 40, "the run never finished");
        let mut c = bin();
        c.args(["--log-level", "warn"]);
        if round == 0 {
            c.args(["start", "--env", "Hopper", "--workers", "2", "--candidates", "6", "--max-iterations", N])
                .arg("--run-dir")
                .arg(&dir);
        } else {
            c.arg("resume").arg(&dir).args(["--workers", "2"]);
        }
        let before = metrics_lines(&dir);
        let mut child = c.stdout(Stdio::null()).stderr(Stdio::piped()).spawn().unwrap();
        let t = Instant::now();
        let mut progressed_at: Option<Instant> = None;
        let finished = loop {
            if let Some(st) = child.try_wait().unwrap() {
                let out = child.wait_with_output().unwrap();
                assert!(st.success(), "round {round} exited with {st}: {}", String::from_utf8_lossy(&out.stderr));
                break true;
            }
            assert!(t.elapsed() < Duration::from_secs(120), "round {round} made no progress");
            if progressed_at.is_none() && metrics_lines(&dir) > before {
                progressed_at = Some(Instant::now());
            }
            if progressed_at.is_some_and(|p| p.elapsed() >= Duration::from_millis(delays_ms[round % delays_ms.len()])) {
                kill9(child.id());
                let _ = child.wait();
                kills += 1;
                break false;
            }
            std::thread::sleep(Duration::from_millis(1));
        };
        if finished {
            break;
        }
    }
    assert!(kills >= 3, "only {kills} kills happened; the test proved too little");
    for f in ["policy.json", "best.json"] {
        assert!(
            std::fs::read(dir.join(f)).unwrap() == std::fs::read(reference.join(f)).unwrap(),
            "{f} differs after {kills} kills"
        );
    }
    let iterations: Vec<u64> = metrics(&dir).iter().map(|m| m["iteration"].as_u64().unwrap()).collect();
    assert_eq!(iterations, (0..10).collect::<Vec<u64>>(), "metrics.jsonl after resumes");
    let status = json(&dir.join("status.json"));
    assert_eq!(status["state"], "finished");
}

#[test]
fn a_corrupt_newest_checkpoint_is_named_and_the_previous_used() {
    let dir = tmp!("corrupt");
    let o = start(&dir, None, "2");
    assert!(o.status.success());
    let mut ckpts: Vec<PathBuf> =
        std::fs::read_dir(dir.join("checkpoints")).unwrap().flatten().map(|e| e.path()).collect();
    ckpts.sort();
    let newest = ckpts.last().unwrap().clone();
    let text = std::fs::read(&newest).unwrap();
    std::fs::write(&newest, &text[..text.len() / 2]).unwrap();
    let o = bin().args(["resume"]).arg(&dir).args(["--workers", "2", "--max-iterations", ITERS]).output().unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{e}");
    assert!(e.contains(&newest.file_name().unwrap().to_string_lossy().to_string()), "newest checkpoint not named: {e}");
    assert_same_as_reference(&dir);
}

#[test]
fn incompatible_checkpoints_and_edited_configs_are_refused() {
    let dir = tmp!("refuse");
    assert!(start(&dir, None, "1").status.success());
    // An edited config is refused unless forced.
    let cfg = dir.join("config.toml");
    let orig = std::fs::read_to_string(&cfg).unwrap();
    std::fs::write(&cfg, orig.replace("candidates = 6", "candidates = 7")).unwrap();
    let o = bin().arg("resume").arg(&dir).args(["--max-iterations", "2"]).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--force-config"));
    // A changed seed is refused even when forced: every draw so far came from the old one.
    let edited = std::fs::read_to_string(&cfg).unwrap();
    std::fs::write(&cfg, edited.replace("seed = 1", "seed = 2")).unwrap();
    let o = bin().arg("resume").arg(&dir).args(["--max-iterations", "2", "--force-config"]).output().unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert!(e.contains("seed 2") && e.contains("seed 1"), "{e}");
    std::fs::write(&cfg, edited).unwrap();
    let o = bin().arg("resume").arg(&dir).args(["--max-iterations", "0"]).output().unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", String::from_utf8_lossy(&o.stderr));
    let o = bin().arg("resume").arg(&dir).args(["--max-iterations", "2", "--force-config"]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // A checkpoint of another format version is refused, naming the file.
    let mut ckpts: Vec<PathBuf> =
        std::fs::read_dir(dir.join("checkpoints")).unwrap().flatten().map(|e| e.path()).collect();
    ckpts.sort();
    let newest = ckpts.last().unwrap();
    let doc = std::fs::read_to_string(newest).unwrap().replacen("\"version\":1", "\"version\":99", 1);
    std::fs::write(newest, doc).unwrap();
    let o = bin().arg("resume").arg(&dir).args(["--max-iterations", "3", "--force-config"]).output().unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert!(e.contains("format version 99"), "{e}");
}

#[test]
fn a_second_supervisor_is_refused_and_status_sees_the_live_one() {
    let dir = tmp!("lock");
    let mut child = bin()
        .args(["--log-level", "warn", "start", "--env", "HalfCheetah", "--workers", "2", "--max-iterations", "100"])
        .arg("--run-dir")
        .arg(&dir)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let t = Instant::now();
    while metrics_lines(&dir) == 0 {
        assert!(t.elapsed() < Duration::from_secs(120));
        std::thread::sleep(Duration::from_millis(50));
    }
    let o = bin().arg("resume").arg(&dir).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("in use by another live"));
    let o = bin().args(["status", "--json"]).arg(&dir).output().unwrap();
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["live"], true);
    assert_eq!(v["workers_alive"], 2);
    kill9(child.id());
    let _ = child.wait();
    // The kernel released the lock with the process: status says so and resume would be allowed.
    let o = bin().args(["status", "--json"]).arg(&dir).output().unwrap();
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["live"], false);
    let out = dir.join("exported.json");
    let o = bin().arg("export").arg(&dir).arg("--out").arg(&out).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(std::fs::read(&out).unwrap(), std::fs::read(dir.join("policy.json")).unwrap(), "export is the policy");
    let o = bin().args(["eval", "--episodes", "2", "--json"]).arg(&dir).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let e: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(e["episodes"], 2, "{e}");
    assert_eq!(e["returns"].as_array().map(Vec::len), Some(2), "{e}");
    assert!(e["mean"].as_f64().is_some_and(f64::is_finite), "{e}");
    // The killed session never recorded how it ended: status says unknown, not "running" and
    // not the state of some earlier session.
    assert_eq!(v["state"], "unknown", "{v}");
}

#[test]
fn a_run_directory_replaced_under_a_live_run_stops_that_run_and_is_left_to_the_new_one() {
    let dir = tmp!("replaced");
    let live = bin()
        .args(["--log-level", "warn", "start", "--env", "Swimmer", "--workers", "1", "--max-iterations", "1000"])
        .arg("--run-dir")
        .arg(&dir)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    wait_for("1 iteration(s) in metrics.jsonl", || metrics_lines(&dir) >= 1);
    // Delete the directory under the live run and start another run at the same path: the lock
    // of the new directory is a new file, so the second run gets it. The live run may add a
    // file while the directory is being removed (as under `rm -rf`): remove again until gone.
    wait_for("the run directory removed", || std::fs::remove_dir_all(&dir).is_ok() || !dir.exists());
    let o = bin()
        .args(["--log-level", "warn", "train", "--env", "Swimmer", "--max-iterations", "3", "--candidates", "4"])
        .arg("--run-dir")
        .arg(&dir)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let out = live.wait_with_output().unwrap();
    let e = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{e}");
    assert!(e.contains("removed or replaced"), "{e}");
    // The new run's files are its own: 3 iterations, numbered from 0.
    let its: Vec<u64> = metrics(&dir).iter().map(|m| m["iteration"].as_u64().unwrap()).collect();
    assert_eq!(its, vec![0, 1, 2]);
}

#[test]
fn sigterm_while_waiting_for_workers_is_recorded_in_status_json() {
    let dir = tmp!("wait-term");
    let mut sup = bin()
        .args(["--log-level", "warn", "start", "--env", "Swimmer", "--workers", "0", "--external", "1"])
        .args(["--wait-workers", "1"])
        .arg("--run-dir")
        .arg(&dir)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    wait_for_live(&dir);
    let _ = nix::sys::signal::kill(nix::unistd::Pid::from_raw(sup.id() as i32), nix::sys::signal::Signal::SIGTERM);
    assert_eq!(sup.wait().unwrap().code(), Some(130));
    let status = json(&dir.join("status.json"));
    assert_eq!(status["state"], "interrupted", "{status}");
    let o = bin().args(["status", "--json"]).arg(&dir).output().unwrap();
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["state"], "interrupted", "{v}");
}

#[test]
fn a_version_1_checkpoint_still_resumes() {
    // tests/data/run-v1 was written by the first release of the checkpoint format (Swimmer,
    // one iteration); this build must keep reading it.
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/data/run-v1");
    let dir = tmp!("v1");
    std::fs::create_dir_all(dir.join("checkpoints")).unwrap();
    for f in ["config.toml", "metrics.jsonl", "checkpoints/iter-00000001.json"] {
        std::fs::copy(src.join(f), dir.join(f)).unwrap();
    }
    let o = bin().arg("resume").arg(&dir).args(["--workers", "0", "--max-iterations", "2"]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let lines = metrics_lines(&dir);
    assert_eq!(lines, 2);
}

#[test]
fn a_version_2_chain_checkpoint_resumes_bit_for_bit() {
    // tests/data/run-v2-chain was written by the last build before [chain] (state version 2,
    // the chain-confirm settings in [screen] as chain-*, in config.toml and in the checkpoint):
    // Swimmer, chain-confirm with 2 ARS steps, carry, carry-worse, merged statistics and a
    // shrink, stopped after iteration 2. That build resumed it to iteration 4 and wrote
    // policy-after-iteration-4.json; this one must write the same bytes.
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/data/run-v2-chain");
    let dir = tmp!("v2-chain");
    std::fs::create_dir_all(dir.join("checkpoints")).unwrap();
    for f in ["config.toml", "metrics.jsonl", "checkpoints/iter-00000002.json"] {
        std::fs::copy(src.join(f), dir.join(f)).unwrap();
    }
    let o = bin().arg("resume").arg(&dir).args(["--workers", "0", "--max-iterations", "4"]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let want = std::fs::read(src.join("policy-after-iteration-4.json")).unwrap();
    assert!(std::fs::read(dir.join("policy.json")).unwrap() == want, "the resumed policy differs from the old build's");
    assert_eq!(metrics_lines(&dir), 4);
}

/// Whether this process can mount filesystems in a private mount namespace (root and `unshare`);
/// if not, says that the test mounting `what` skips.
fn can_mount_privately(what: &str) -> bool {
    let can = nix::unistd::geteuid().is_root() && Command::new("unshare").arg("--version").output().is_ok();
    if !can {
        eprintln!("skipping: needs root and unshare to mount {what}");
    }
    can
}

#[test]
fn a_full_disk_stops_the_run_with_one_clear_message_naming_the_file() {
    // A 32 KiB tmpfs in a private mount namespace (it vanishes with the process): root only.
    if !can_mount_privately("a tiny filesystem") {
        return;
    }
    let mnt = tmp!("full");
    std::fs::create_dir_all(&mnt).unwrap();
    let script = format!(
        "mount -t tmpfs -o size=32k tmpfs {m} && exec {bin} --log-level warn train --env Swimmer --candidates 2 --target 1e9 \
         --max-iterations 100000 --run-dir {m}/run",
        m = mnt.display(),
        bin = env!("CARGO_BIN_EXE_hdca-farm")
    );
    let o =
        Command::new("unshare").args(["--mount", "--propagation", "private", "sh", "-c", &script]).output().unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    if e.contains("mount:") || e.contains("unshare:") {
        eprintln!("skipping: this machine does not allow mounting here: {e}");
        return;
    }
    assert_eq!(o.status.code(), Some(1), "{e}");
    let error = e.lines().find(|l| l.starts_with("error:")).unwrap_or_else(|| panic!("no error line: {e}"));
    assert!(error.contains(&format!("{}/run/", mnt.display())), "the message names no file: {error}");
    assert_eq!(error.matches("No space left on device").count(), 1, "{error}");
}

/// A container's /dev/shm (Docker's default is 64 MiB) too small for the run: `start` refuses
/// with exit 2, saying what the run needs, what there is and how to give more, and leaves nothing
/// in /dev/shm; a run that fits starts in the same /dev/shm. Here an 8 MiB tmpfs mounted on
/// /dev/shm in a private mount namespace (root only).
#[test]
fn a_dev_shm_too_small_for_the_run_is_refused_before_it_starts() {
    if !can_mount_privately("a small /dev/shm") {
        return;
    }
    let d = tmp!("small-shm");
    std::fs::create_dir_all(&*d).unwrap();
    // A 300,000-parameter MLP: its policy messages alone reserve about 2.4 MB per sample.
    std::fs::write(d.join("big.toml"), "[policy]\nkind = \"mlp\"\nhidden = 20000\n").unwrap();
    let script = format!(
        "mount -t tmpfs -o size=8m tmpfs /dev/shm || exit 97
         {bin} --log-level warn start --env Hopper --workers 2 --config {d}/big.toml --max-iterations 1 --run-dir {d}/big
         echo \"big=$?\"; echo \"left=$(ls /dev/shm | wc -l)\"
         {bin} --log-level warn start --env Hopper --workers 2 --max-iterations 1 --run-dir {d}/small > /dev/null
         echo \"small=$?\"",
        d = d.display(),
        bin = env!("CARGO_BIN_EXE_hdca-farm")
    );
    let o =
        Command::new("unshare").args(["--mount", "--propagation", "private", "sh", "-c", &script]).output().unwrap();
    let (out, err) = (String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    if o.status.code() == Some(97) {
        eprintln!("skipping: this machine does not allow mounting here: {err}");
        return;
    }
    assert!(out.contains("big=2"), "{out}\n{err}");
    let error = err.lines().find(|l| l.starts_with("error:")).unwrap_or_else(|| panic!("no error line: {err}"));
    for part in ["/dev/shm is too small", "needs", "MiB free", "--shm-size", "emptyDir"] {
        assert!(error.contains(part), "{part:?} missing: {error}");
    }
    assert!(out.contains("left=0"), "the refused run left files in /dev/shm: {out}");
    assert!(!d.join("big").join("metrics.jsonl").exists() || metrics_lines(&d.join("big")) == 0);
    assert!(out.contains("small=0"), "a run that fits did not run: {out}\n{err}");
    assert_eq!(metrics_lines(&d.join("small")), 1);
}

#[test]
fn ctrl_c_stops_in_process_training_cleanly_and_it_resumes() {
    let dir = tmp!("train-int");
    let child = bin()
        .args(["--log-level", "warn", "train", "--env", "Swimmer", "--candidates", "4", "--target", "1e9"])
        .args(["--max-iterations", "100000"])
        .arg("--run-dir")
        .arg(&dir)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    wait_for("2 iteration(s) in metrics.jsonl", || metrics_lines(&dir) >= 2);
    let _ = nix::sys::signal::kill(nix::unistd::Pid::from_raw(child.id() as i32), nix::sys::signal::Signal::SIGINT);
    let o = child.wait_with_output().unwrap();
    assert_eq!(o.status.code(), Some(130), "{}", String::from_utf8_lossy(&o.stderr));
    let status = json(&dir.join("status.json"));
    assert_eq!(status["state"], "interrupted", "{status}");
    for d in [dir.to_path_buf(), dir.join("checkpoints")] {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            assert!(!e.file_name().to_string_lossy().ends_with(".partial"), "left behind: {}", e.path().display());
        }
    }
    let n = metrics_lines(&dir) as u64;
    let o = bin()
        .arg("resume")
        .arg(&dir)
        .args(["--workers", "0", "--max-iterations"])
        .arg((n + 1).to_string())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn a_fault_rule_a_worker_cannot_carry_out_is_refused_with_a_message() {
    // One grammar (crates/hdca-farm/src/faults.rs) for Rust and Python workers; a kind only
    // Python workers know, or a malformed rule, is refused before any worker starts.
    for (spec, words) in
        [("raise@job=1", "not one a Rust worker can inject"), ("segv@sometime", "the selector must be")]
    {
        let dir = tmp!("bad-fault");
        let o = bin()
            .env("HDCA_FARM_FAULT", spec)
            .args(["start", "--env", "Swimmer", "--workers", "1", "--max-iterations", "1", "--run-dir"])
            .arg(&dir)
            .output()
            .unwrap();
        let e = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{spec}: {e}");
        assert!(e.contains(words) && !e.contains("crash loop"), "{spec}: {e}");
    }
    // And a Python worker refuses a Rust-only kind the same way.
    let o = py_worker().env("HDCA_FARM_FAULT", "segv@job=1").args(["--run", "deadbeef"]).output().unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert_ne!(o.status.code(), Some(0), "{e}");
}
