//! The native task registry and the `[task]` table end to end: every task in the help, the
//! README and python/hdca_farm/native_tasks.json; bad keys, bad values and a model that does not
//! fit refused with exit 2 and a message; a run with constructor arguments shared bit for bit
//! by a Rust and a Python worker (the Python twin gets the same keywords), and resumed.

use std::path::Path;
use std::process::{Child, Command, Stdio};

use hdca_tasks::TaskId;

use crate::common::*;

/// The registry is the one list: a task missing from `--help`, the README's task list or
/// native_tasks.json (whose full content hdca-farm's own test checks) fails here.
#[test]
fn every_registered_task_is_in_the_help_the_readme_and_native_tasks_json() {
    let o = bin().args(["start", "--help"]).output().unwrap();
    let help = String::from_utf8_lossy(&o.stdout).into_owned();
    let readme = std::fs::read_to_string(root().join("README.md")).unwrap();
    let (_, list) = readme.split_once("a test checks this list -->").expect("README task list marker");
    let (list, _) = list.split_once("<!-- end -->").expect("README task list end");
    let named: Vec<&str> = list.split(", ").map(|t| t.trim_matches('`')).collect();
    let native: serde_json::Value = json(&root().join("python/hdca_farm/native_tasks.json"));
    assert_eq!(named, TaskId::names(), "README's task list is not the registry's");
    for t in TaskId::ALL {
        let name = t.to_string();
        assert!(help.contains(&name), "`start --help` does not name {name}:\n{help}");
        assert_eq!(native["tasks"][&name]["gym_id"], t.info().gym_id, "native_tasks.json lacks {name}");
    }
    assert_eq!(native["tasks"].as_object().unwrap().len(), TaskId::ALL.len());
}

/// Every registered task resolves with its embedded defaults (configs/<task>.toml).
#[test]
fn every_registered_task_has_a_default_config_that_resolves() {
    for t in TaskId::ALL {
        let o = bin().args(["config", "--env", &t.to_string()]).output().unwrap();
        assert!(o.status.success(), "{t}: {}", stderr(&o));
        let text = String::from_utf8_lossy(&o.stdout);
        assert!(text.contains(&format!("task = \"{t}\"")), "{t}: {text}");
        assert!(text.contains("#   xml_file = "), "{t}: the resolved arguments are listed: {text}");
    }
}

#[test]
fn bad_task_keys_values_and_misfitting_models_exit_2_with_a_message() {
    let d = tmp_dir!("task-table");
    let write = |name: &str, text: &str| {
        let p = d.join(name);
        std::fs::write(&p, text).unwrap();
        p
    };
    let config = |file: &Path, env: Option<&str>| {
        let mut cmd = bin();
        cmd.arg("config");
        if let Some(e) = env {
            cmd.args(["--env", e]);
        }
        cmd.arg("--config").arg(file).output().unwrap()
    };
    let f = write("unknown.toml", "[task]\nname = \"Ant\"\nctrl_cost = 0.1\n");
    assert_user_error(&config(&f, None), &["`ctrl_cost`", "Ant", "ctrl_cost_weight", "contact_force_range"]);
    let f = write("kind.toml", "[task]\nframe_skip = 2.5\n");
    assert_user_error(&config(&f, Some("Hopper")), &["`frame_skip`", "whole number"]);
    let f = write("range.toml", "[task]\nhealthy_z_range = [1.0, 0.5]\n");
    assert_user_error(&config(&f, Some("Walker2d")), &["`healthy_z_range`", "low <= high"]);
    let f = write("nan.toml", "[task]\nhealthy_z_range = [nan, 1.0]\n");
    assert_user_error(&config(&f, Some("Walker2d")), &["task.healthy_z_range", "finite"]);
    let f = write("gym.toml", "[task]\nname = \"gym:Pendulum-v1\"\ng = 9.0\n");
    assert_user_error(&config(&f, None), &["`g`", "native tasks"]);
    // A model whose joints do not fit (Ant's free root made a hinge) and one without actuators.
    let ant = std::fs::read_to_string(hdca_tasks::models_dir().join("ant.xml")).unwrap();
    std::fs::write(d.join("hinge.xml"), ant.replace("type=\"free\"", "type=\"hinge\"")).unwrap();
    let motorless: String = ant.lines().filter(|l| !l.contains("<motor")).map(|l| l.to_string() + "\n").collect();
    std::fs::write(d.join("still.xml"), motorless).unwrap();
    let f = write("hinge.toml", "[task]\nname = \"Ant\"\nxml_file = \"./hinge.xml\"\n");
    assert_user_error(&config(&f, None), &["hinge.xml", "does not fit Ant", "free joint"]);
    let f = write("still.toml", "[task]\nname = \"Ant\"\nxml_file = \"./still.xml\"\n");
    assert_user_error(&config(&f, None), &["still.xml", "does not fit Ant", "no actuators"]);
    // Reacher's rules read two named bodies; Hopper's model has neither.
    let f = write("bodies.toml", "[task]\nname = \"Reacher\"\nxml_file = \"hopper.xml\"\n");
    assert_user_error(&config(&f, None), &["hopper.xml", "does not fit Reacher", "fingertip"]);
    let f = write("missing.toml", "[task]\nname = \"Ant\"\nxml_file = \"./nowhere/ant.xml\"\n");
    assert_user_error(&config(&f, None), &["nowhere/ant.xml", "not found"]);
    // The same refusal stops `train` before it makes a run directory.
    let run = d.join("run");
    let o = bin().args(["train", "--config"]).arg(d.join("hinge.toml")).arg("--run-dir").arg(&run).output().unwrap();
    assert_user_error(&o, &["does not fit Ant"]);
    assert!(!run.exists());
}

/// A background supervisor, killed if the test fails before waiting for it.
struct Sup(Option<Child>);

impl Drop for Sup {
    fn drop(&mut self) {
        if let Some(mut c) = self.0.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn outcome(dir: &Path) -> (Vec<u8>, Vec<String>) {
    let stats = metrics(dir)
        .iter()
        .map(|r| ["mean", "std", "best_mean", "env_steps", "accepted"].map(|k| r[k].to_string()).join(" "))
        .collect();
    (std::fs::read(dir.join("policy.json")).unwrap(), stats)
}

/// `task` with the `[task]` table `table` on two Rust workers, and on one Rust and one attached
/// Python worker: the same bytes. The Rust worker gets the arguments by flag, the Python one
/// from farm.json; a Python worker that ignored them, or drew another reset, would differ.
fn mixed_run_matches_rust_only(task: &str, table: &str) -> TempRun {
    let cfg_dir = tmp_dir!(&format!("cfg-{task}"));
    let cfg = cfg_dir.join("task.toml");
    std::fs::write(&cfg, format!("[task]\nname = \"{task}\"\n{table}")).unwrap();
    let args = |cmd: &mut Command, dir: &Path| {
        cmd.args(["--log-level", "info", "start", "--algo", "abca", "--candidates", "4", "--rollouts", "2"])
            .args(["--max-iterations", "2", "--config"])
            .arg(&cfg)
            .arg("--run-dir")
            .arg(dir);
    };
    let rust = tmp!(&format!("rust-{task}"));
    let mut cmd = bin();
    args(&mut cmd, &rust);
    let o = cmd.args(["--workers", "2"]).output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));

    let mixed = tmp!(&format!("mixed-{task}"));
    let mut cmd = bin();
    args(&mut cmd, &mixed);
    cmd.args(["--workers", "1", "--external", "1", "--wait-workers", "2"]).stdout(Stdio::null()).stderr(Stdio::piped());
    let mut sup = Sup(Some(cmd.spawn().unwrap()));
    wait_for_live(&mixed);
    let py = py_worker().args(["--run"]).arg(&mixed).stderr(Stdio::piped()).spawn().unwrap();
    let o = sup.0.take().unwrap().wait_with_output().unwrap();
    assert!(o.status.success(), "supervisor failed: {}", stderr(&o));
    let py_out = py.wait_with_output().unwrap();
    assert!(py_out.status.success(), "the Python worker failed: {}", stderr(&py_out));
    let attached = last_metrics(&mixed)["workers"]["attached_results"].as_u64().unwrap();
    assert!(attached > 0, "no result came from the Python worker: {}", stderr(&py_out));
    let (r, m) = (outcome(&rust), outcome(&mixed));
    assert_eq!(r.1, m.1, "{task}: per-iteration statistics differ between Rust-only and mixed runs");
    assert!(r.0 == m.0, "{task}: policy bytes differ between Rust-only and mixed runs");
    rust
}

#[test]
fn rust_and_python_workers_share_an_ant_run_with_task_arguments_bit_for_bit() {
    let dir = mixed_run_matches_rust_only(
        "Ant",
        "ctrl_cost_weight = 0.1\ncontact_force_range = [-0.5, 2.0]\nhealthy_z_range = [0.25, \"inf\"]\nframe_skip = 4\n",
    );
    // The run directory keeps the arguments; a resume reads them back (and would refuse a
    // config that lost them).
    let cfg = std::fs::read_to_string(dir.join("config.toml")).unwrap();
    assert!(cfg.contains("[task]") && cfg.contains("ctrl_cost_weight = 0.1") && cfg.contains("\"inf\""), "{cfg}");
    let o = bin().args(["resume", "--workers", "1", "--max-iterations", "3"]).arg(&dir).output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(metrics(&dir).len(), 3);
}

#[test]
fn rust_and_python_workers_share_reacher_and_pusher_runs_bit_for_bit() {
    // Their own reset rules (a goal in a disc, a cylinder away from the goal) on both sides.
    mixed_run_matches_rust_only("Reacher", "reward_control_weight = 0.5\n");
    mixed_run_matches_rust_only("Pusher", "reward_near_weight = 1.0\n");
}

/// The user's own model on a farm: a modified Ant whose fourth leg has no motors (6 actions);
/// the policy takes the model's sizes, and eval of the run directory uses the same model.
#[test]
fn a_run_trains_and_evaluates_on_the_users_own_model() {
    let d = tmp_dir!("own-model");
    let ant = std::fs::read_to_string(hdca_tasks::models_dir().join("ant.xml")).unwrap();
    let six: String =
        ant.lines().filter(|l| !(l.contains("<motor") && l.contains("_4\""))).map(|l| l.to_string() + "\n").collect();
    std::fs::create_dir_all(d.join("models")).unwrap();
    std::fs::write(d.join("models/six.xml"), six).unwrap();
    // configs/ant.toml perturbs all 840 coordinates of Ant's policy; this one has 105 x 6.
    let cfg = "[task]\nname = \"Ant\"\nxml_file = \"models/six.xml\"\n[hdca]\nblock-size = 630\n";
    std::fs::write(d.join("six.toml"), cfg).unwrap();
    let run = d.join("run");
    let o = bin()
        .args([
            "start",
            "--workers",
            "2",
            "--algo",
            "abca",
            "--candidates",
            "2",
            "--rollouts",
            "2",
            "--max-iterations",
            "1",
        ])
        .arg("--config")
        .arg(d.join("six.toml"))
        .arg("--run-dir")
        .arg(&run)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let policy = json(&run.join("policy.json"));
    assert_eq!(policy["act_dim"], 6, "{policy}");
    // The policy file records the model it was trained on.
    let xml = policy["task_options"]["kwargs"]["xml_file"].as_str().unwrap_or_else(|| panic!("{policy}"));
    assert!(xml.ends_with("models/six.xml"), "{xml}");
    let o = bin().args(["eval", "--episodes", "2", "--json"]).arg(&run).output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let eval: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    // The Python API rebuilds that task from the policy file alone (make_env), with the same
    // episodes, bit for bit.
    let o = python()
        .arg(root().join("python/examples/evaluate_in_gymnasium.py"))
        .arg(run.join("policy.json"))
        .args(["--episodes", "2", "--json"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let py: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(py["returns"], eval["returns"], "python {py}\neval {eval}");
    // On Gymnasium's own Ant the policy is refused, naming the arguments it was trained with.
    let o = bin()
        .args(["eval", "--env", "Ant", "--episodes", "1", "--policy"])
        .arg(run.join("policy.json"))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("was trained with the [task] arguments") && stderr(&o).contains("six.xml"),
        "{}",
        stderr(&o)
    );
}
