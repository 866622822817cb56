//! The paper-faithful configs (configs/paper/) and the verified stop, end to end.
//!
//! tests/data/paper-golden/ holds what the binary wrote before the defaults study changed the
//! per-task defaults (commit 85e1cb4, `train --env TASK --algo A --seed 1 --max-iterations 3` with
//! the then-default configs): each policy.json byte for byte, and each iteration's mean and
//! accepted flag. `--config configs/paper/TASK.toml` must give exactly that.

use std::path::Path;
use std::process::{Command, Output};

use crate::common::*;

fn run(cmd: &mut Command) -> Output {
    let o = cmd.output().expect("spawn hdca-farm");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    o
}

/// `train` with a paper config reproduces the golden run of `task` and `algo`.
fn reproduces(task: &str, algo: &str) {
    let slug = task.to_lowercase();
    let dir = tmp_dir!(&format!("{slug}-{algo}"));
    run(bin()
        .args(["train", "--env", task, "--algo", algo, "--seed", "1", "--max-iterations", "3", "--config"])
        .arg(root().join(format!("configs/paper/{slug}.toml")))
        .arg("--run-dir")
        .arg(&dir));
    let golden = root().join(format!("tests/data/paper-golden/{slug}-{algo}"));
    let want = std::fs::read(golden.join("policy.json")).unwrap();
    let got = std::fs::read(dir.join("policy.json")).unwrap();
    assert!(got == want, "{task}/{algo}: policy.json differs from the golden run");
    let trace = |m: Vec<serde_json::Value>| -> Vec<(u64, bool)> {
        m.iter().map(|r| (r["mean"].as_f64().unwrap().to_bits(), r["accepted"].as_bool().unwrap())).collect()
    };
    let golden_metrics: Vec<serde_json::Value> = std::fs::read_to_string(golden.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(trace(metrics(&dir)), trace(golden_metrics), "{task}/{algo}: iterations differ");
}

#[test]
fn paper_hopper_hdca_reproduces_the_earlier_defaults_bit_for_bit() {
    reproduces("Hopper", "hdca");
}

#[test]
fn paper_hopper_baselines_reproduce_the_earlier_defaults_bit_for_bit() {
    // ES took ARS's reward shift then; the paper config now sets it on ES itself.
    for algo in ["ars", "es", "gld"] {
        reproduces("Hopper", algo);
    }
}

#[test]
fn paper_swimmer_hdca_reproduces_the_earlier_defaults_bit_for_bit() {
    reproduces("Swimmer", "hdca");
}

/// A verified stop on the farm: the screen passes at once (a target far below any return), V
/// fresh episodes run, their steps count, and the run says it was verified, with the same bytes
/// in process and on two workers.
#[test]
fn verified_stop_runs_its_episodes_and_says_so() {
    let overlay_dir = tmp_dir!("verify-overlay");
    let overlay = overlay_dir.join("verify.toml");
    std::fs::write(&overlay, "[verify]\nepisodes = 10\ninterval = 1\n").unwrap();
    let go = |sub: &str, dir: &Path| -> serde_json::Value {
        let mut cmd = bin();
        cmd.args([sub, "--env", "Swimmer", "--seed", "4", "--target=-1000", "--max-iterations", "5"]);
        if sub == "start" {
            cmd.args(["--workers", "2"]);
        }
        let o = run(cmd.arg("--config").arg(&overlay).arg("--run-dir").arg(dir));
        serde_json::from_slice(&o.stdout).unwrap()
    };
    let (a, b) = (tmp_dir!("verify-farm"), tmp_dir!("verify-inproc"));
    let summary = go("start", &a);
    go("train", &b);
    let v = &summary["verified"];
    assert_eq!(v["episodes"], 10, "{summary}");
    assert!(v["mean"].as_f64().unwrap() >= -1000.0);
    let status = json(&a.join("status.json"));
    assert_eq!(status["verified"], *v);
    // Swimmer episodes never terminate early: 10 verification episodes are 10,000 steps, and
    // they are counted in the run's env steps.
    assert_eq!(status["verification_env_steps"], 10_000);
    let m = metrics(&a);
    assert_eq!(m.len(), 1, "the target was verified in the first iteration");
    assert_eq!(m[0]["verification"]["episodes"], 10);
    assert!(m[0]["iteration_env_steps"].as_u64().unwrap() > 10_000);
    assert_eq!(m[0]["env_steps"], status["env_steps"]);
    // The 10 episodes are not the M screening rollouts: their mean is a different number.
    assert_ne!(m[0]["verification"]["mean"], m[0]["mean"]);
    assert_eq!(std::fs::read(a.join("policy.json")).unwrap(), std::fs::read(b.join("policy.json")).unwrap());
    assert_eq!(json(&b.join("status.json"))["verified"], *v, "in process and on the farm agree");
}

/// The shaped return is logged beside the true one: with Hopper's survival bonus removed per
/// step, shaped = true − steps, so shaped < true for every iteration.
#[test]
fn metrics_carry_the_shaped_and_the_true_return() {
    let overlay_dir = tmp_dir!("shaped-overlay");
    let overlay = overlay_dir.join("shaped.toml");
    std::fs::write(&overlay, "[objective]\nshift-per-step = 1.0\n[verify]\nepisodes = 0\n").unwrap();
    let dir = tmp_dir!("shaped");
    run(bin()
        .args(["train", "--env", "Hopper", "--seed", "2", "--max-iterations", "2", "--candidates", "4", "--config"])
        .arg(&overlay)
        .arg("--run-dir")
        .arg(&dir));
    for r in metrics(&dir) {
        let (t, s) = (r["mean"].as_f64().unwrap(), r["shaped_mean"].as_f64().unwrap());
        assert!(s < t - 10.0, "shaped {s} vs true {t}");
    }
}

/// One task config serves every method: screen-confirm and its geometry are HDCA's, and the
/// others ignore them. (Regression: `--algo ars` was refused and ABCA panicked on the new
/// defaults.)
#[test]
fn every_method_runs_an_iteration_on_the_default_configs() {
    for task in ["Hopper", "Swimmer"] {
        for algo in ["hdca", "abca", "ars", "es", "gld"] {
            let dir = tmp_dir!(&format!("defaults-{task}-{algo}"));
            run(bin().args(["train", "--env", task, "--algo", algo, "--max-iterations", "1", "--run-dir"]).arg(&dir));
            assert_eq!(metrics(&dir).len(), 1, "{task}/{algo}");
        }
    }
}
