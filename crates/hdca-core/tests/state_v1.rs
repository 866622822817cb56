//! Optimizer states written before the method seam (layout version 1: every method's state in
//! flat fields of one struct) still restore, and continue bit for bit.
//!
//! `tests/data/optimizer-state-v1/` holds, for one run of each method kind below, the state
//! between two iterations in the middle of the run (`<kind>-start.json`) and at its end
//! (`<kind>-end.json`), both serialised by the last build with the flat layout from these same
//! scenarios (the commit that added the data holds the writer, `HDCA_WRITE_STATE_V1=1`). So the
//! test reads the old layout as old checkpoints hold it, not a re-creation of it, and checks
//! this build against the old build's numbers.

use std::path::PathBuf;

use hdca_core::{
    Algorithm, ArsConfig, ChainConfig, EsConfig, EvalResult, Evaluation, Geometry, GldConfig, Hdca, HdcaConfig,
    Objective, Optimizer, OptimizerState, Proposal, RunningStats, ScreenConfig, Termination, VerifyConfig,
    candidate_params, draws::Stream,
};

/// A scenario: its name, config, observation dimension, and whether a state holds what the
/// kind keeps between iterations (the start state is the first such after iteration 3).
struct Scenario {
    name: &'static str,
    config: HdcaConfig,
    obs_dim: Option<usize>,
    holds: fn(&serde_json::Value) -> bool,
}

fn base(algorithm: Algorithm, seed: u64) -> HdcaConfig {
    HdcaConfig {
        algorithm,
        search_range: 0.5,
        candidates: 8,
        block_size: 2,
        rollouts: 4,
        alpha: 0.1,
        seed,
        reevaluate_current: true,
        termination: Termination { max_iterations: Some(12), ..Default::default() },
        ..Default::default()
    }
}

fn set(v: &serde_json::Value, key: &str) -> bool {
    !v[key].is_null()
}

fn scenarios() -> Vec<Scenario> {
    vec![
        Scenario {
            name: "fixed",
            // The winner's scores carried as the current policy's, an adaptive radius, momentum,
            // and a first layer re-expressed when the statistics move, until they freeze.
            config: HdcaConfig {
                reevaluate_current: false,
                geometry: Geometry { radii: vec![1.0, 0.5], adapt_radius: true, momentum: true, ..Default::default() },
                normalize_until: Some(8),
                reexpress: Some(hdca_core::FirstLayer { rows: 2, cols: 2 }),
                ..base(Algorithm::Hdca, 21)
            },
            obs_dim: Some(2),
            holds: |v| set(v, "carried_returns") && set(v, "radius") && set(v, "last_step"),
        },
        Scenario {
            name: "screen-confirm",
            config: HdcaConfig {
                evaluation: Evaluation::ScreenConfirm,
                screen: ScreenConfig { rollouts: 2, rounds: 3, confirm_rollouts: 4 },
                geometry: Geometry {
                    radii: vec![0.5, 1.0, 2.0],
                    adapt_radius: true,
                    shrink: 0.9,
                    block_per_candidate: true,
                    momentum: true,
                    antithetic: true,
                    gradient_candidate: true,
                    gradient_scales: vec![0.5, 1.0],
                    gradient_memory: 0.8,
                },
                objective: Objective { shift_per_step: 0.5 },
                verify: VerifyConfig { episodes: 12, interval: 3, ..Default::default() },
                termination: Termination { max_iterations: Some(12), target: Some(9.0), ..Default::default() },
                ..base(Algorithm::Hdca, 22)
            },
            obs_dim: None,
            holds: |v| set(v, "radius") && set(v, "last_step") && set(v, "gradient"),
        },
        Scenario {
            name: "chain-confirm",
            config: HdcaConfig {
                evaluation: Evaluation::ChainConfirm,
                screen: ScreenConfig { confirm_rollouts: 4, ..Default::default() },
                chain: ChainConfig {
                    steps: 2,
                    carry: true,
                    carry_worse: true,
                    merge_stats: true,
                    shrink: 0.5,
                    ..Default::default()
                },
                ars: ArsConfig { step_size: 0.3, noise: 0.1, directions: 4, top: 2, reward_shift: 0.0 },
                objective: Objective { shift_per_step: 0.25 },
                ..base(Algorithm::Hdca, 23)
            },
            obs_dim: Some(2),
            holds: |v| set(v, "chain_offset") && set(v, "chain_scale"),
        },
        Scenario {
            name: "ars",
            config: HdcaConfig {
                ars: ArsConfig { step_size: 0.05, noise: 0.05, directions: 4, top: 2, reward_shift: 0.5 },
                ..base(Algorithm::Ars, 24)
            },
            obs_dim: Some(2),
            holds: |_| true,
        },
        Scenario {
            name: "es",
            config: HdcaConfig {
                es: EsConfig { sigma: 0.05, pairs: 4, learning_rate: 0.05, weight_decay: 0.005, reward_shift: 0.0 },
                ..base(Algorithm::Es, 25)
            },
            obs_dim: None,
            holds: |v| set(v, "adam"),
        },
        Scenario {
            name: "gld",
            config: HdcaConfig { gld: GldConfig { max_radius: 0.5, radii: 3 }, ..base(Algorithm::Gld, 26) },
            obs_dim: None,
            holds: |_| true,
        },
    ]
}

/// f(θ) = 10 − Σ(θ − 1)² with N(0, 0.3²) noise keyed by the rollout seed, 10 steps a rollout,
/// and (with `obs_dim`) observation statistics drawn from the first seed.
fn evaluate(opt: &Hdca, proposal: &Proposal, obs_dim: Option<usize>) -> Vec<EvalResult> {
    proposal
        .evals
        .iter()
        .map(|req| {
            let p = candidate_params(opt.params(), proposal, req);
            let f = 10.0 - p.iter().map(|x| (x - 1.0).powi(2)).sum::<f64>();
            let obs_stats = obs_dim.map(|d| {
                let x = Stream::from_key(req.seeds[0] ^ 0x5eed).normal();
                RunningStats {
                    count: 10,
                    mean: (0..d).map(|k| x * (k + 1) as f64).collect(),
                    m2: (0..d).map(|k| 1.0 + x * x + k as f64).collect(),
                }
            });
            EvalResult {
                returns: req.seeds.iter().map(|&s| f + 0.3 * Stream::from_key(s).normal()).collect(),
                steps: vec![10; req.seeds.len()],
                obs_stats,
                ..Default::default()
            }
        })
        .collect()
}

/// Answer rounds until the current iteration ends; false once the run has stopped.
fn iterate(opt: &mut Hdca, obs_dim: Option<usize>) -> bool {
    loop {
        let Ok(p) = opt.ask() else { return false };
        let r = opt.tell(&evaluate(opt, &p, obs_dim)).unwrap();
        if r.stop.is_some() {
            return false;
        }
        if !r.round_pending {
            return true;
        }
    }
}

fn data_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/data/optimizer-state-v1")
}

fn read(name: &str) -> OptimizerState {
    let text = std::fs::read_to_string(data_dir().join(name)).unwrap();
    assert!(text.contains("\"version\":1,") && !text.contains("\"method\""), "{name} is in the old layout");
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{name}: {e}"))
}

#[test]
fn version_1_states_of_every_method_kind_restore_and_continue_bit_for_bit() {
    for s in scenarios() {
        let (start, end) = (read(&format!("{}-start.json", s.name)), read(&format!("{}-end.json", s.name)));
        assert_eq!(start.method.kind(), s.name, "the flat fields go to the config's method");
        assert_eq!(start.version, hdca_core::STATE_VERSION);
        // The old layout's per-method fields land in the method's state.
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(data_dir().join(format!("{}-start.json", s.name))).unwrap())
                .unwrap();
        assert!((s.holds)(&v), "{}: the start state holds the kind's fields", s.name);
        let moved = serde_json::to_value(&start.method).unwrap();
        for (old, new) in [
            ("carried_returns", "carried_returns"),
            ("radius", "radius"),
            ("last_step", "last_step"),
            ("gradient", "gradient"),
            ("chain_offset", "offset"),
            ("chain_scale", "scale"),
            ("adam", "adam"),
        ] {
            if !v[old].is_null() {
                assert_eq!(v[old], moved[new], "{}: {old}", s.name);
            }
        }

        // Resumed from the old state, the run ends where the old build's uninterrupted run did.
        let mut resumed = Hdca::restore(start).unwrap();
        while iterate(&mut resumed, s.obs_dim) {}
        assert_eq!(resumed.state(), end, "{}: resumed", s.name);
        // and so does this build's uninterrupted run.
        let mut full = Hdca::new(s.config.clone(), vec![0.0; 6], s.obs_dim).unwrap();
        while iterate(&mut full, s.obs_dim) {}
        assert_eq!(full.state(), end, "{}: uninterrupted", s.name);
        let bits = |st: &OptimizerState| st.params.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&full.state()), bits(&end), "{}: the same policy bytes", s.name);

        // The new layout is tagged, and reads back to the same state.
        let json = serde_json::to_string(&full.state()).unwrap();
        assert!(json.contains(&format!("\"method\":{{\"kind\":\"{}\"", s.name)), "{json}");
        assert_eq!(serde_json::from_str::<OptimizerState>(&json).unwrap(), end);
    }
}

#[test]
fn a_method_state_of_another_kind_than_the_config_is_refused() {
    let mut st = read("chain-confirm-start.json");
    st.config.evaluation = Evaluation::Fixed;
    let err = Hdca::restore(st).unwrap_err().to_string();
    assert!(err.contains("chain-confirm") && err.contains("fixed"), "{err}");
}
