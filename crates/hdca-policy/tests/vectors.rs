//! Shared policy test vectors (tests/data/policy_vectors.json): policies in the policy-file
//! format, observations, and the actions this crate computes. The Rust side must reproduce the
//! committed actions bit for bit; numpy (tests/python/tools/check_policy_vectors.py, the README's code)
//! must agree within 1e-12. Regenerate with HDCA_REGEN_VECTORS=1 (only after an intended change).

use std::path::PathBuf;
use std::process::Command;

use hdca_core::RunningStats;
use hdca_core::draws::Stream;
use hdca_policy::{Architecture, Normalizer, PolicyFile, PolicySpec, Workspace};
use serde_json::{Value, json};

fn path() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/data/policy_vectors.json"))
}

fn make_cases() -> Value {
    let shapes = [
        ("linear, Hopper-sized", Architecture::Linear { bias: false }, 11, 3, false),
        ("linear with bias and normalisation", Architecture::Linear { bias: true }, 8, 2, true),
        ("tanh MLP, LunarLander-sized (1102 parameters)", Architecture::Mlp { hidden: 100 }, 8, 2, true),
        ("tanh MLP, HalfCheetah-sized", Architecture::Mlp { hidden: 16 }, 17, 6, false),
    ];
    let mut cases = Vec::new();
    for (k, (name, arch, o, a, normalize)) in shapes.into_iter().enumerate() {
        let mut rng = Stream::new(2026, &[99, k as u64]);
        let spec = PolicySpec::new(arch, o, a, vec![-1.0; a], vec![1.0; a]);
        let params: Vec<f64> = (0..spec.num_params()).map(|_| rng.uniform(-0.7, 0.7)).collect();
        let observations: Vec<Vec<f64>> = (0..6).map(|_| (0..o).map(|_| 3.0 * rng.normal()).collect()).collect();
        let norm = normalize.then(|| {
            let mut st = RunningStats::new(o);
            for _ in 0..50 {
                st.push(&(0..o).map(|_| 1.0 + 2.0 * rng.normal()).collect::<Vec<_>>());
            }
            (Normalizer::from_stats(&st), st.count)
        });
        let mut ws = Workspace::new(&spec);
        let actions: Vec<Vec<f64>> = observations
            .iter()
            .map(|ob| {
                let mut out = vec![0.0; a];
                spec.act(&params, norm.as_ref().map(|(n, _)| n), ob, &mut ws, &mut out);
                out
            })
            .collect();
        let file = PolicyFile::from_params("vectors", &spec, &params, norm.as_ref().map(|(n, c)| (n, *c)));
        cases.push(json!({"name": name, "policy": file, "observations": observations, "actions": actions}));
    }
    json!({"note": "made by crates/hdca-policy/tests/vectors.rs; checked by tests/python/tools/check_policy_vectors.py", "cases": cases})
}

#[test]
fn rust_reproduces_the_committed_vectors_bit_for_bit() {
    let fresh = make_cases();
    if std::env::var_os("HDCA_REGEN_VECTORS").is_some() {
        std::fs::write(path(), serde_json::to_string_pretty(&fresh).unwrap() + "\n").unwrap();
    }
    let committed: Value = serde_json::from_str(&std::fs::read_to_string(path()).expect("vectors file")).unwrap();
    for (c, f) in committed["cases"].as_array().unwrap().iter().zip(fresh["cases"].as_array().unwrap()) {
        // Run the committed policy document (not our own parameters) through this crate.
        let doc: PolicyFile = serde_json::from_value(c["policy"].clone()).unwrap();
        let (o, a) = (doc.obs_dim, doc.act_dim);
        let (spec, params, norm) = doc.into_parts(o, a).unwrap();
        let mut ws = Workspace::new(&spec);
        for (ob, want) in c["observations"].as_array().unwrap().iter().zip(c["actions"].as_array().unwrap()) {
            let ob: Vec<f64> = serde_json::from_value(ob.clone()).unwrap();
            let want: Vec<f64> = serde_json::from_value(want.clone()).unwrap();
            let mut out = vec![0.0; a];
            spec.act(&params, norm.as_ref(), &ob, &mut ws, &mut out);
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&out), bits(&want), "{}", c["name"]);
        }
        assert_eq!(c["actions"], f["actions"], "{}: the generator changed", c["name"]);
    }
}

#[test]
fn numpy_agrees_with_the_vectors() {
    let py = std::env::var_os("HDCA_FARM_PYTHON").expect("HDCA_FARM_PYTHON is not set: run through scripts/test");
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/python/tools/check_policy_vectors.py");
    let out = Command::new(py).arg(script).arg(path()).output().expect("run python");
    assert!(out.status.success(), "{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    println!("{}", String::from_utf8_lossy(&out.stdout));
}
