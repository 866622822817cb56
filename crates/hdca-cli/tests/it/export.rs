//! `hdca-farm export --onnx`: the ONNX model of a trained policy computes the actions of
//! hdca-farm's own forward pass, checked with onnxruntime on observations of real rollouts.

use std::path::Path;

use hdca_policy::{PolicyFile, Workspace};
use hdca_tasks::{NativeTask, TaskId, TaskOptions};

use crate::common::*;

/// 10,000 observations of `policy`'s own Hopper episodes, and its actions for them, as the
/// rollouts of `eval` compute them (`PolicySpec::act` on the task's observations); the count of
/// action entries at a bound.
fn record(policy: &Path, dir: &Path) -> (usize, usize) {
    let doc = PolicyFile::read(policy).unwrap();
    let task = NativeTask::describe(TaskOptions::defaults(TaskId::Hopper)).unwrap();
    let (spec, params, norm) = doc.into_parts(task.obs_dim, task.act_dim).unwrap();
    let mut sim = task.load().unwrap();
    let mut ws = Workspace::new(&spec);
    let (mut obs, mut act, mut action) = (Vec::new(), Vec::new(), vec![0.0; spec.act_dim]);
    let mut seed = 0;
    while obs.len() < 10_000 * spec.obs_dim {
        sim.reset(seed);
        seed += 1;
        loop {
            spec.act(&params, norm.as_ref(), sim.obs(), &mut ws, &mut action);
            obs.extend_from_slice(sim.obs());
            act.extend_from_slice(&action);
            let out = sim.step(&action);
            if out.terminated || out.truncated || obs.len() >= 10_000 * spec.obs_dim {
                break;
            }
        }
    }
    let bytes = |v: &[f64]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    std::fs::write(dir.join("obs.f64"), bytes(&obs)).unwrap();
    std::fs::write(dir.join("act.f64"), bytes(&act)).unwrap();
    let bounds = spec.act_low.iter().chain(&spec.act_high).copied().collect::<Vec<_>>();
    (obs.len() / spec.obs_dim, act.iter().filter(|a| bounds.contains(a)).count())
}

#[test]
fn onnx_actions_equal_the_forward_pass_within_1e_12_for_linear_and_mlp_policies() {
    let d = tmp_dir!("onnx");
    for (arch, config) in [("linear", ""), ("mlp", "[policy]\nkind = \"mlp\"\nhidden = 32\n")] {
        let run_dir = d.join(arch);
        let cfg = d.join(format!("{arch}.toml"));
        std::fs::write(&cfg, config).unwrap();
        // A few iterations: normalisation statistics and weights away from their start.
        let mut c = bin();
        c.args(["--log-level", "warn", "train", "--env", "Hopper", "--max-iterations", "3", "--candidates", "8"]);
        let o = run(c.arg("--config").arg(&cfg).arg("--run-dir").arg(&run_dir));
        assert!(o.status.success(), "{arch}: {}", stderr(&o));
        // The trained policy (from its run directory), and a copy with its last layer scaled up
        // (from a policy file), whose actions often sit at the bounds: the clipping is checked too.
        let mut doc = PolicyFile::read(&run_dir.join("policy.json")).unwrap();
        doc.layers.last_mut().unwrap().weight.iter_mut().flatten().for_each(|w| *w *= 5.0);
        let loud = d.join(format!("{arch}-loud.json"));
        doc.write(&loud).unwrap();
        for (source, policy, clipped) in [(&run_dir, run_dir.join("policy.json"), false), (&loud, loud.clone(), true)] {
            let model = d.join(format!("{arch}.onnx"));
            let o = run(bin().arg("export").arg(source).arg("--onnx").arg(&model));
            assert!(o.status.success(), "{arch}: {}", stderr(&o));
            assert!(stderr(&o).contains("ONNX"), "{}", stderr(&o));
            let (rows, at_bound) = record(&policy, &d);
            let o = python()
                .arg(root().join("tests/python/tools/onnx_check.py"))
                .arg(&model)
                .args([d.join("obs.f64"), d.join("act.f64")])
                .args(["11", "3"])
                .output()
                .unwrap();
            assert!(o.status.success(), "{arch}: {}", stderr(&o));
            let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
            eprintln!("{arch} ({}): {report}, {at_bound} action entries at a bound", policy.display());
            assert_eq!(report["rows"], rows);
            assert!(!clipped || at_bound > rows / 10, "{arch}: only {at_bound} clipped actions");
            let diff = report["max_abs_diff"].as_f64().unwrap();
            assert!(diff <= 1e-12, "{arch}: onnxruntime's actions differ by up to {diff}");
        }
    }
}

#[test]
fn export_refuses_what_it_cannot_read_by_name() {
    let d = tmp_dir!("onnx-bad");
    let junk = d.join("junk.json");
    std::fs::write(&junk, "{\"format\": \"something else\"}").unwrap();
    assert_user_error(&run(bin().arg("export").arg(&junk).arg("--onnx").arg(d.join("x.onnx"))), &["junk.json"]);
    assert!(!d.join("x.onnx").exists());
    let o = run(bin().arg("export").arg(&junk));
    assert!(!o.status.success() && stderr(&o).contains("--out"), "{}", stderr(&o));
}
