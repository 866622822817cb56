//! Parity with the Python package itself: gymnasium 1.4.0 + mujoco 3.17.0 from the provisioned
//! venv record whole episodes under random actions; the Rust task replays them from the same
//! initial qpos/qvel and must agree on every observation and reward within 1e-9 and terminate
//! on the same step. The maximum errors are printed (run with --nocapture to see them).

use std::path::PathBuf;
use std::process::Command;

use hdca_tasks::{TaskId, models_dir};
use serde_json::Value;

const TOL: f64 = 1e-9;

fn python() -> PathBuf {
    let p = std::env::var_os("HDCA_FARM_PYTHON")
        .map(PathBuf::from)
        .expect("HDCA_FARM_PYTHON is not set: run the tests through scripts/test (it provisions the venv)");
    assert!(p.exists(), "{} does not exist: run scripts/provision", p.display());
    p
}

fn record(gym_id: &str, episodes: usize, seed: u64) -> Value {
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/python/tools/gym_trajectories.py");
    let out = std::env::temp_dir().join(format!("hdca-parity-{gym_id}-{}.json", std::process::id()));
    let status = Command::new(python())
        .args([script, "--task", gym_id, "--episodes", &episodes.to_string(), "--seed", &seed.to_string()])
        .arg("--out")
        .arg(&out)
        .status()
        .expect("run python");
    assert!(status.success(), "gym_trajectories.py failed for {gym_id}");
    let doc: Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    std::fs::remove_file(&out).ok();
    assert_eq!(doc["gymnasium"], "1.4.0");
    assert_eq!(doc["mujoco"], "3.17.0");
    doc
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()
}

fn check(task_id: TaskId, episodes: usize) {
    let info = task_id.info();
    let doc = record(info.gym_id, episodes, 7);
    let mut task = task_id.load(&models_dir()).expect("load task");
    let (mut max_obs, mut max_rew, mut steps_total) = (0.0f64, 0.0f64, 0usize);
    let mut lengths = Vec::new();
    for (e, ep) in doc["episodes"].as_array().unwrap().iter().enumerate() {
        let obs0 = task.reset_to(&floats(&ep["qpos"]), &floats(&ep["qvel"])).unwrap().to_vec();
        for (a, b) in obs0.iter().zip(floats(&ep["obs0"])) {
            max_obs = max_obs.max((a - b).abs());
        }
        let actions = ep["actions"].as_array().unwrap();
        for (t, action) in actions.iter().enumerate() {
            let out = task.step(&floats(action));
            let want_obs = floats(&ep["obs"][t]);
            assert_eq!(task.obs().len(), want_obs.len());
            for (i, (a, b)) in task.obs().iter().zip(&want_obs).enumerate() {
                let d = (a - b).abs();
                assert!(d <= TOL, "{}: episode {e} step {t} obs[{i}] {a} vs gymnasium {b}", info.name);
                max_obs = max_obs.max(d);
            }
            let want_r = ep["rewards"][t].as_f64().unwrap();
            let d = (out.reward - want_r).abs();
            assert!(d <= TOL, "{}: episode {e} step {t} reward {} vs gymnasium {want_r}", info.name, out.reward);
            max_rew = max_rew.max(d);
            let (term, trunc) = (ep["terminated"][t].as_bool().unwrap(), ep["truncated"][t].as_bool().unwrap());
            assert_eq!(out.terminated, term, "{}: episode {e} step {t} terminated", info.name);
            assert_eq!(out.truncated, trunc, "{}: episode {e} step {t} truncated", info.name);
        }
        steps_total += actions.len();
        lengths.push(actions.len());
    }
    println!(
        "parity {}: {episodes} episodes (lengths {lengths:?}), {steps_total} steps, max |obs err| = {max_obs:.3e}, max |reward err| = {max_rew:.3e}",
        info.name
    );
}

#[test]
fn hopper_matches_gymnasium() {
    check(TaskId::Hopper, 6);
}

#[test]
fn swimmer_matches_gymnasium() {
    check(TaskId::Swimmer, 2);
}

#[test]
fn half_cheetah_matches_gymnasium() {
    check(TaskId::HalfCheetah, 2);
}

#[test]
fn walker2d_matches_gymnasium() {
    check(TaskId::Walker2d, 6);
}

#[test]
fn a_blown_up_simulation_is_counted_and_recovered_like_gymnasium() {
    // An absurd initial velocity makes MuJoCo's accelerations non-finite; MuJoCo resets mjData
    // itself (as it does under Gymnasium) and the episode continues with finite values.
    let mut task = TaskId::Hopper.load(&models_dir()).unwrap();
    let qpos = [0.0, 1.25, 0.0, 0.0, 0.0, 0.0];
    let qvel = [1e300, 0.0, 1e300, -1e300, 0.0, 0.0];
    task.reset_to(&qpos, &qvel).unwrap();
    let out = task.step(&[0.0, 0.0, 0.0]);
    assert!(task.sim_warnings() >= 1, "no instability warning counted");
    assert!(task.obs().iter().all(|x| x.is_finite()), "{:?}", task.obs());
    assert!(out.reward.is_finite());
    // A new episode starts with a clean count.
    task.reset(1);
    assert_eq!(task.sim_warnings(), 0);
}
