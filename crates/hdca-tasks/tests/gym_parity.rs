//! Parity with the Python package itself: gymnasium 1.4.0 + mujoco 3.17.0 from the provisioned
//! venv record whole episodes under random actions (`gymnasium.make(id, **kwargs)`); the Rust
//! task, built with the same arguments, replays them from the same initial qpos/qvel and must
//! agree on every observation and reward within 1e-9 and terminate and truncate on the same
//! step. Every task runs 20 episodes with Gymnasium's defaults and 20 with a non-default
//! argument set (Ant's also with a modified model file); the three tasks whose episodes never end
//! early run 5 of 1,000 steps each ([`episodes`]). The maximum errors are printed (run with
//! --nocapture to see them).

use std::path::PathBuf;
use std::process::Command;

use hdca_tasks::{TaskId, TaskOptions, models_dir};
use serde_json::Value;

const TOL: f64 = 1e-9;

/// Episodes per check: 20, except for the tasks no episode of which ends before its 1,000 steps
/// (Swimmer, HalfCheetah, HumanoidStandup): 5 there, still every action scale the recorder
/// cycles through and 5,000 steps, at a quarter of the time (HumanoidStandup's 20 took 32 s).
fn episodes(task: TaskId) -> usize {
    match task {
        TaskId::Swimmer | TaskId::HalfCheetah | TaskId::HumanoidStandup => 5,
        _ => 20,
    }
}

fn python() -> PathBuf {
    let p = std::env::var_os("HDCA_FARM_PYTHON")
        .map(PathBuf::from)
        .expect("HDCA_FARM_PYTHON is not set: run the tests through scripts/test (it provisions the venv)");
    assert!(p.exists(), "{} does not exist: run scripts/provision", p.display());
    p
}

/// Gymnasium's episodes: the JSON description and the numbers (see gym_trajectories.py).
fn record(gym_id: &str, kwargs: &Value, tag: &str, episodes: usize) -> (Value, Vec<f64>) {
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/python/tools/gym_trajectories.py");
    let out = std::env::temp_dir().join(format!("hdca-parity-{gym_id}-{tag}-{}.json", std::process::id()));
    let status = Command::new(python())
        .args([script, "--task", gym_id, "--episodes", &episodes.to_string(), "--seed", "7"])
        .args(["--kwargs", &kwargs.to_string()])
        .arg("--out")
        .arg(&out)
        .status()
        .expect("run python");
    assert!(status.success(), "gym_trajectories.py failed for {gym_id} {kwargs}");
    let doc: Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    let bin = PathBuf::from(format!("{}.f64", out.display()));
    let bytes = std::fs::read(&bin).unwrap();
    std::fs::remove_file(&out).ok();
    std::fs::remove_file(&bin).ok();
    assert_eq!(doc["gymnasium"], "1.4.0");
    assert_eq!(doc["mujoco"], "3.17.0");
    let numbers = bytes.chunks_exact(8).map(|b| f64::from_le_bytes(b.try_into().unwrap())).collect();
    (doc, numbers)
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()
}

/// Replay Gymnasium's episodes of `task` built with `kwargs` (Gymnasium's keywords, pairs as
/// lists, infinities as "inf").
fn check(task: TaskId, kwargs: Value, tag: &str) {
    let name = format!("{task} {tag}");
    let options = TaskOptions::from_json(task, &kwargs).expect("arguments");
    let (doc, numbers) = record(task.info().gym_id, &kwargs, tag, episodes(task));
    let mut sim = task.load_with(&models_dir(), &options).expect("load task");
    let mut next = {
        let mut at = 0;
        move |n: usize| {
            at += n;
            numbers[at - n..at].to_vec()
        }
    };
    let (mut max_obs, mut max_rew, mut steps_total) = (0.0f64, 0.0f64, 0usize);
    let (mut lengths, mut ended) = (Vec::new(), 0);
    for (e, ep) in doc["episodes"].as_array().unwrap().iter().enumerate() {
        let (obs_dim, act_dim) = (ep["obs_dim"].as_u64().unwrap() as usize, ep["act_dim"].as_u64().unwrap() as usize);
        assert_eq!((sim.obs_dim(), sim.act_dim()), (obs_dim, act_dim), "{name}: observation and action sizes");
        let obs0 = sim.reset_to(&floats(&ep["qpos"]), &floats(&ep["qvel"])).unwrap().to_vec();
        for (a, b) in obs0.iter().zip(next(obs_dim)) {
            max_obs = max_obs.max((a - b).abs());
        }
        let steps = ep["steps"].as_u64().unwrap() as usize;
        for t in 0..steps {
            let action = next(act_dim);
            let out = sim.step(&action);
            let want_obs = next(obs_dim);
            for (i, (a, b)) in sim.obs().iter().zip(&want_obs).enumerate() {
                let d = (a - b).abs();
                assert!(
                    d <= TOL || (a.is_nan() && b.is_nan()),
                    "{name}: episode {e} step {t} obs[{i}] {a} vs gymnasium {b}"
                );
                max_obs = max_obs.max(d);
            }
            let want_r = next(1)[0];
            let d = (out.reward - want_r).abs();
            assert!(d <= TOL, "{name}: episode {e} step {t} reward {} vs gymnasium {want_r}", out.reward);
            max_rew = max_rew.max(d);
            let (term, trunc) = (ep["terminated"][t].as_bool().unwrap(), ep["truncated"][t].as_bool().unwrap());
            assert_eq!(out.terminated, term, "{name}: episode {e} step {t} terminated");
            assert_eq!(out.truncated, trunc, "{name}: episode {e} step {t} truncated");
            ended += out.terminated as usize;
        }
        steps_total += steps;
        lengths.push(steps);
    }
    assert_eq!(lengths.len(), episodes(task), "{name}: Gymnasium recorded another number of episodes");
    println!(
        "parity {name}: {} episodes ({ended} terminated; lengths {lengths:?}), {steps_total} steps, \
         max |obs err| = {max_obs:.3e}, max |reward err| = {max_rew:.3e}",
        lengths.len()
    );
}

/// One line per task: its default arguments and one non-default set, both against Gymnasium.
macro_rules! parity {
    ($($test:ident: $task:ident, $kwargs:tt;)*) => {$(
        mod $test {
            use super::*;

            #[test]
            fn matches_gymnasium_with_default_arguments() {
                check(TaskId::$task, serde_json::json!({}), "defaults");
            }

            #[test]
            fn matches_gymnasium_with_other_arguments() {
                check(TaskId::$task, serde_json::json!($kwargs), "kwargs");
            }
        }
    )*};
}

parity! {
    hopper: Hopper, {"ctrl_cost_weight": 0.01, "healthy_z_range": [0.8, "inf"], "healthy_angle_range": [-0.3, 0.3],
        "forward_reward_weight": 2.0, "exclude_current_positions_from_observation": false};
    swimmer: Swimmer, {"frame_skip": 2, "ctrl_cost_weight": 0.01, "exclude_current_positions_from_observation": false};
    half_cheetah: HalfCheetah, {"forward_reward_weight": 0.5, "ctrl_cost_weight": 0.2, "frame_skip": 4};
    walker2d: Walker2d, {"healthy_reward": 2.0, "healthy_z_range": [0.9, 1.9], "terminate_when_unhealthy": false,
        "xml_file": "walker2d.xml"};
    inverted_pendulum: InvertedPendulum, {"frame_skip": 3};
    inverted_double_pendulum: InvertedDoublePendulum, {"healthy_reward": 5.0, "frame_skip": 4};
    reacher: Reacher, {"reward_dist_weight": 2.0, "reward_control_weight": 0.5};
    pusher: Pusher, {"reward_near_weight": 1.0, "reward_dist_weight": 0.5, "reward_control_weight": 0.05};
    ant: Ant, {"contact_cost_weight": 1e-3, "contact_force_range": [-0.5, 2.0], "healthy_z_range": [0.3, 1.5],
        "main_body": "torso", "ctrl_cost_weight": 0.1, "include_cfrc_ext_in_observation": false};
    humanoid: Humanoid, {"contact_cost_range": [0.0, 5.0], "healthy_z_range": [0.8, 2.1], "forward_reward_weight": 2.0,
        "include_cinert_in_observation": false, "include_cvel_in_observation": false};
    humanoid_standup: HumanoidStandup, {"impact_cost_weight": 1e-6, "impact_cost_range": ["-inf", 2.0],
        "ctrl_cost_weight": 0.2, "include_qfrc_actuator_in_observation": false, "exclude_current_positions_from_observation": false};
}

/// The user's own model: Ant with its fourth leg's motors removed (6 actuators) and weaker,
/// narrower-ranged ones elsewhere; sizes and bounds come from the model, as in Gymnasium.
#[test]
fn ant_with_a_modified_model_file_matches_gymnasium() {
    let xml = std::fs::read_to_string(models_dir().join("ant.xml")).unwrap();
    let xml: String = xml
        .lines()
        .filter(|l| !(l.contains("<motor") && l.contains("_4\"")))
        .map(|l| {
            l.replace("gear=\"150\"", "gear=\"110\"").replace("ctrlrange=\"-1.0 1.0\"", "ctrlrange=\"-0.8 0.8\"") + "\n"
        })
        .collect();
    let dir = std::env::temp_dir().join(format!("hdca-parity-ant-model-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("my_ant.xml");
    std::fs::write(&path, xml).unwrap();
    let sim = TaskId::Ant
        .load_with(
            &models_dir(),
            &TaskOptions::from_json(TaskId::Ant, &serde_json::json!({"xml_file": path.to_str().unwrap()})).unwrap(),
        )
        .unwrap();
    assert_eq!((sim.act_dim(), sim.act_low()[0]), (6, -0.8));
    check(TaskId::Ant, serde_json::json!({"xml_file": path.to_str().unwrap(), "healthy_reward": 0.5}), "own-model");
    std::fs::remove_dir_all(&dir).ok();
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
