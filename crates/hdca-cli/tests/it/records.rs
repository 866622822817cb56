//! Nothing a run wrote is ever lost, and nothing of the user's is overwritten: a finished run
//! resumed, a `start` into a folder of the user's, a run whose every evaluation fails, a policy
//! that overflows in `eval`, a closed stdout, bad environment variables, and signals at every
//! moment of startup.

use std::path::Path;
use std::process::Stdio;
use std::time::Duration;

use crate::common::*;

/// The bytes of every file in a run directory (checkpoints included), by name.
fn snapshot(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut files = Vec::new();
    for d in [dir.to_path_buf(), dir.join("checkpoints")] {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            if e.path().is_file() && e.file_name() != "lock" {
                files.push((e.path().display().to_string(), std::fs::read(e.path()).unwrap()));
            }
        }
    }
    files.sort();
    files
}

#[test]
fn resume_of_a_finished_run_says_so_and_keeps_every_record() {
    // One run that spent its iteration budget and one that stopped at (a low) target with its
    // verification: the verified-stop record is the line a resume used to drop.
    for (name, args) in [("budget", &["--max-iterations", "2"][..]), ("target", &["--target", "-1000"][..])] {
        let dir = tmp!(name);
        let o = bin()
            .args(["--log-level", "warn", "train", "--env", "Swimmer", "--candidates", "4"])
            .args(args)
            .arg("--run-dir")
            .arg(&dir)
            .output()
            .unwrap();
        assert!(o.status.success(), "{name}: {}", stderr(&o));
        let before = snapshot(&dir);
        let last = last_metrics(&dir);
        assert!(last["stop"].is_string(), "{name}: {last}");
        let o = bin().args(["resume", "--workers", "0"]).arg(&dir).output().unwrap();
        assert!(o.status.success(), "{name}: {}", stderr(&o));
        assert!(stderr(&o).contains("already finished"), "{name}: {}", stderr(&o));
        assert!(snapshot(&dir) == before, "{name}: resume of a finished run changed its files");
        let line: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!(line["already_finished"], true, "{line}");
        assert_eq!(line["last_mean"], last["mean"], "{line}");
        assert_eq!(line["stop"], last["stop"], "{line}");
        assert_eq!(line["verified"], last["verified"], "{line}");
    }
}

#[test]
fn start_refuses_a_folder_that_holds_no_run_and_touches_nothing_in_it() {
    let dir = tmp_dir!("users-folder");
    std::fs::write(dir.join("policy.json"), "my own policy").unwrap();
    let attempts: [&[&str]; 2] = [
        &["train", "--env", "Swimmer", "--max-iterations", "1"],
        &["start", "--env", "Swimmer", "--workers", "1", "--max-iterations", "1"],
    ];
    for args in attempts {
        let o = bin().args(args).arg("--run-dir").arg(&*dir).output().unwrap();
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", stderr(&o));
        assert!(stderr(&o).contains("is not empty and holds no run (it has policy.json)"), "{}", stderr(&o));
        assert_eq!(std::fs::read(dir.join("policy.json")).unwrap(), b"my own policy");
        let names: Vec<_> = std::fs::read_dir(&*dir).unwrap().flatten().map(|e| e.file_name()).collect();
        assert_eq!(names, ["policy.json"], "{args:?} left files behind");
    }
    // A file where the folder would go.
    let file = dir.join("policy.json");
    let o =
        bin().args(["train", "--env", "Swimmer", "--max-iterations", "1", "--run-dir"]).arg(&file).output().unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("exists and is not a directory"), "{}", stderr(&o));
}

#[test]
fn a_run_whose_every_evaluation_fails_exits_non_zero_and_says_why() {
    // A Python env that raises on every step: every job fails on every worker that runs it.
    let dir = tmp!("all-fail");
    let code = tmp_dir!("all-fail-env");
    std::fs::write(
        code.join("broken_env.py"),
        "import gymnasium as gym, numpy as np\n\
         class Broken(gym.Env):\n\
         \x20   observation_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float64)\n\
         \x20   action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)\n\
         \x20   def reset(self, seed=None, options=None):\n\
         \x20       return np.zeros(3), {}\n\
         \x20   def step(self, action):\n\
         \x20       raise RuntimeError('this env is broken')\n",
    )
    .unwrap();
    let o = bin()
        .env("PYTHONPATH", &*code)
        .args(["--log-level", "warn", "start", "--env", "gym:broken_env:Broken", "--workers", "1"])
        .args(["--candidates", "2", "--max-iterations", "3", "--run-dir"])
        .arg(&dir)
        .output()
        .unwrap();
    let e = stderr(&o);
    if o.status.success() {
        panic!("a run whose every evaluation failed exited 0: {e}");
    }
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(e.contains("every evaluation of iteration 0 failed"), "{e}");
    let status = json(&dir.join("status.json"));
    assert_eq!(status["state"], "failed", "{status}");
    assert_eq!(metrics_lines(&dir), 1, "the failed iteration's record is kept");
}

#[test]
fn eval_of_a_policy_that_overflows_reports_no_figures_and_exits_non_zero() {
    let dir = tmp!("overflow");
    let o = bin()
        .args(["train", "--env", "Swimmer", "--max-iterations", "1", "--candidates", "2", "--run-dir"])
        .arg(&dir)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let mut doc = json(&dir.join("policy.json"));
    // A normalisation std that passes validation (positive, finite) but divides to ±inf, with
    // weights that carry it into the actions.
    doc["obs_norm"] = serde_json::json!({"mean": vec![0.0; 8], "std": vec![1e-320; 8], "count": 10});
    doc["layers"][0]["weight"] = serde_json::json!(vec![vec![0.5; 8]; 2]);
    let f = dir.join("tiny-std.json");
    std::fs::write(&f, doc.to_string()).unwrap();
    let o = bin().args(["eval", "--env", "Swimmer", "--episodes", "2", "--json", "--policy"]).arg(&f).output().unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("non-finite return"), "{}", stderr(&o));
    assert!(o.stdout.is_empty(), "no figures: {}", String::from_utf8_lossy(&o.stdout));
}

#[test]
fn bad_environment_variables_and_a_closed_stdout_are_handled() {
    for (var, value, words) in [
        ("HDCA_FARM_JOB_DEADLINE", "-1", "HDCA_FARM_JOB_DEADLINE=\"-1\""),
        ("HDCA_FARM_JOB_DEADLINE", "nan", "is not a number of seconds"),
        ("HDCA_FARM_JOB_DEADLINE", "1e30", "is not a number of seconds"),
        ("RUST_LOG", "shout", "`shout` is neither a level"),
    ] {
        let dir = tmp!("badenv");
        let o = bin().env(var, value).args(["train", "--env", "Swimmer", "--run-dir"]).arg(&dir).output().unwrap();
        assert_eq!(o.status.code(), Some(2), "{var}={value}: {}", stderr(&o));
        assert!(stderr(&o).contains(words), "{var}={value}: {}", stderr(&o));
        assert!(!dir.exists(), "{var}={value}: a refused run leaves nothing behind");
    }
    let o = bin().args(["config", "--env", "Swimmer", "--config", "/dev/zero"]).output().unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("larger than the limit"), "{}", stderr(&o));
    // A policy "file" that is a device or a FIFO is refused before it is opened or read.
    let fifo_dir = tmp_dir!("fifo-policy");
    let fifo = fifo_dir.join("policy.json");
    nix::unistd::mkfifo(&fifo, nix::sys::stat::Mode::S_IRWXU).unwrap();
    for policy in [std::path::PathBuf::from("/dev/zero"), fifo] {
        let o = bin().args(["eval", "--env", "Swimmer", "--episodes", "2", "--policy"]).arg(&policy).output().unwrap();
        assert_eq!(o.status.code(), Some(2), "{}: {}", policy.display(), stderr(&o));
        assert!(stderr(&o).contains("is not a regular file"), "{}: {}", policy.display(), stderr(&o));
    }
    // stdout closed before the summary line (as `| head -0` does): the run still ends recorded.
    let dir = tmp!("closed-stdout");
    let mut child = bin()
        .args(["--log-level", "warn", "start", "--env", "Swimmer", "--workers", "1", "--max-iterations", "1"])
        .arg("--run-dir")
        .arg(&dir)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let o = child.wait_with_output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(!stderr(&o).contains("panicked"), "{}", stderr(&o));
    assert_eq!(json(&dir.join("status.json"))["state"], "finished");
    let o = bin().args(["eval", "--episodes", "3"]).arg("--run-dir").arg(&dir).stdout(Stdio::piped()).spawn().unwrap();
    let mut o = o;
    drop(o.stdout.take());
    let o = o.wait_with_output().unwrap();
    assert!(!stderr(&o).contains("panicked"), "{}", stderr(&o));
}

#[test]
fn a_signal_at_any_moment_of_startup_ends_the_run_cleanly() {
    use nix::sys::signal::Signal;
    // A private TMPDIR: the run's namespace folder (and so its /dev/shm files, named after it)
    // must be gone after every exit, whatever the signal hit.
    let tmp = tmp_dir!("sig-tmp");
    let mut seen_codes = Vec::new();
    for (i, (sig, delay_ms)) in [Signal::SIGINT, Signal::SIGTERM, Signal::SIGHUP]
        .into_iter()
        .flat_map(|s| [5u64, 30, 80, 150, 300, 600].map(|d| (s, d)))
        .enumerate()
    {
        let dir = tmp.join(format!("run-{i}"));
        let child = bin()
            .env("TMPDIR", &*tmp)
            .args(["--log-level", "warn", "start", "--env", "Swimmer", "--workers", "1", "--candidates", "2"])
            .args(["--max-iterations", "1", "--run-dir"])
            .arg(&dir)
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        std::thread::sleep(Duration::from_millis(delay_ms));
        let _ = nix::sys::signal::kill(nix::unistd::Pid::from_raw(child.id() as i32), sig);
        let o = child.wait_with_output().unwrap();
        let what = format!("{sig} after {delay_ms} ms: {:?}, {}", o.status, stderr(&o));
        {
            use std::os::unix::process::ExitStatusExt;
            // Killed by the signal only if it came before main() could install its handlers,
            // and then nothing may exist yet.
            if o.status.signal().is_some() {
                assert!(!dir.exists(), "killed by default action after the run began: {what}");
                continue;
            }
        }
        let code = o.status.code().unwrap();
        assert!(code == 130 || code == 0, "{what}");
        seen_codes.push(code);
        if dir.exists() {
            for d in [dir.clone(), dir.join("checkpoints")] {
                for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
                    assert!(!e.file_name().to_string_lossy().ends_with(".partial"), "{what}: {}", e.path().display());
                }
            }
            if let Ok(text) = std::fs::read_to_string(dir.join("status.json")) {
                assert!(!text.contains("\"running\""), "{what}: status.json says running");
            }
        }
        let ns = tmp.join(format!("hdca-farm-{}", nix::unistd::getuid()));
        let left: Vec<_> = std::fs::read_dir(&ns).into_iter().flatten().flatten().map(|e| e.file_name()).collect();
        assert!(left.is_empty(), "{what}: namespace folders left: {left:?}");
    }
    assert!(seen_codes.contains(&130), "no signal landed during a run: {seen_codes:?}");
}
