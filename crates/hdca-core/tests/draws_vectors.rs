//! Shared random-stream test vectors (tests/data/draws_vectors.json): raw ChaCha8 words, uniform
//! and normal draws, and dense perturbations of a few keys, with every float as its bit pattern.
//! Rust must reproduce the committed file exactly; the Python worker's port
//! (python/hdca_farm/draws.py, tests/python/test_hdca_farm.py) must too, bit for bit: it draws the
//! reset noise of native tasks and the dense noise of ARS/ES/GLD jobs from these streams.
//! Regenerate with HDCA_REGEN_VECTORS=1 (only after an intended change).

use std::path::PathBuf;

use hdca_core::draws::{Stream, derive};
use hdca_core::{DenseNoise, dense_noise};
use serde_json::{Value, json};

fn path() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/data/draws_vectors.json"))
}

fn make() -> Value {
    let keys = [0u64, 1, (1 << 63) + 5, derive(7, &[3, 1, 2, 0])];
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    let cases: Vec<Value> = keys
        .iter()
        .map(|&key| {
            let mut s = Stream::from_key(key);
            // 40 words cross rand_chacha's 4-block buffer, so a refill is covered.
            let u64s: Vec<u64> = (0..40).map(|_| s.next_u64()).collect();
            let uniform: Vec<f64> = (0..10).map(|_| s.uniform(-0.1, 0.1)).collect();
            let normal: Vec<f64> = (0..10).map(|_| s.normal()).collect();
            let gauss = dense_noise(&DenseNoise { seed: key, scale: 0.02, ball: false }, 33);
            let ball = dense_noise(&DenseNoise { seed: key, scale: 0.5, ball: true }, 16);
            json!({"key": key, "next_u64": u64s, "uniform_bits": bits(&uniform), "normal_bits": bits(&normal),
                   "gaussian_0.02_dim33_bits": bits(&gauss), "ball_0.5_dim16_bits": bits(&ball)})
        })
        .collect();
    json!({"note": "made by crates/hdca-core/tests/draws_vectors.rs; checked by tests/python/test_hdca_farm.py",
           "derive_7_3_1_2_0": derive(7, &[3, 1, 2, 0]), "cases": cases})
}

#[test]
fn rust_reproduces_the_committed_draws_exactly() {
    let fresh = make();
    if std::env::var_os("HDCA_REGEN_VECTORS").is_some() {
        std::fs::write(path(), serde_json::to_string_pretty(&fresh).unwrap() + "\n").unwrap();
    }
    let committed: Value = serde_json::from_str(&std::fs::read_to_string(path()).expect("vectors file")).unwrap();
    assert_eq!(committed, fresh, "the streams changed: every seeded run changes with them");
}
