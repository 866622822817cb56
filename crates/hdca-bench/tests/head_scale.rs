//! The head-scale benchmark's smoke case (the remote tier): a few simulated agents, two
//! iterations of each shape, and a report whose figures hold what physics allows. The benchmark
//! itself is `scripts/bench --head-scale` (64 agents x 4 workers), never a test: its figures are
//! wall-clock ones.

#![cfg(feature = "remote")]

use std::process::Command;

#[test]
fn head_scale_smoke_reports_both_shapes_no_faster_than_the_ideal() {
    if !nix::unistd::geteuid().is_root() {
        eprintln!("skipped: the head-scale benchmark makes network namespaces, which needs root");
        return;
    }
    let bench = env!("CARGO_BIN_EXE_hdca-bench");
    let farm = std::path::Path::new(bench).with_file_name("hdca-farm");
    if !farm.is_file() {
        eprintln!("skipped: {} is not built (scripts/test builds it with the workspace)", farm.display());
        return;
    }
    let out = Command::new(bench)
        .args(["head-scale", "--agents", "3", "--workers", "2", "--rollout-ms", "5", "--iterations", "2"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "head-scale: {err}");
    let doc: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("{e}: {err}"));
    let rows = doc["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 2, "{doc:#}");
    for (row, shape, rollouts) in [(&rows[0], "ars", 460), (&rows[1], "hdca", 68)] {
        assert_eq!(row["shape"], shape);
        assert_eq!(row["rollouts_per_iteration"], rollouts);
        assert_eq!(row["workers"], 6);
        assert_eq!(row["waves"], (rollouts as u64).div_ceil(6));
        assert_eq!(row["iteration_s"].as_array().unwrap().len(), 2);
        // Each worker sleeps 5 ms per rollout, one rollout at a time: no iteration can beat that.
        let ideal = row["ideal_s"].as_f64().unwrap();
        for wall in row["iteration_s"].as_array().unwrap() {
            let wall = wall.as_f64().unwrap();
            assert!(wall >= ideal, "{shape}: an iteration of {wall} s, under the ideal {ideal} s");
        }
        assert!(row["median_s"].as_f64().unwrap() >= ideal);
        // The head's own latency: both readings exist for every iteration and are not negative
        // beyond clock noise (a simulated rollout's return is when it ended, on this one clock).
        for key in ["first_rollout_began_after_s", "last_result_at_head_after_s"] {
            let v = row[key].as_array().unwrap();
            assert_eq!(v.len(), 2, "{key}");
            assert!(v.iter().all(|x| x.as_f64().unwrap() > -0.005), "{key}: {v:?}");
        }
        let cores = row["head_cores"].as_f64().unwrap();
        assert!(cores > 0.0 && cores.is_finite(), "{shape}: head cores {cores}");
    }
    assert_eq!(doc["agents_cpu_cores_while_measuring"].as_array().unwrap().len(), 2);
}
