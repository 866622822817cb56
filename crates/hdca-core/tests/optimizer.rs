//! Behaviour of the HDCA/ABCA core on a synthetic noisy objective.

use hdca_core::{
    Algorithm, CoreError, EvalResult, Hdca, HdcaConfig, Optimizer, OptimizerState, Proposal, StopReason, Termination,
    candidate_params, draws::Stream,
};

fn config(algorithm: Algorithm, seed: u64) -> HdcaConfig {
    HdcaConfig {
        algorithm,
        search_range: 0.5,
        candidates: 8,
        block_size: 2,
        rollouts: 4,
        alpha: 0.05,
        seed,
        reevaluate_current: true,
        termination: Termination { max_iterations: Some(30), ..Default::default() },
        correction: Default::default(),
        common_random_numbers: false,
        confirm: false,
        baseline: Default::default(),
    }
}

/// f(θ) = 10 − Σ(θ − 1)², observed with N(0, noise²) noise keyed by the rollout seed.
fn evaluate(opt: &Hdca, proposal: &Proposal, noise: f64) -> Vec<EvalResult> {
    proposal
        .evals
        .iter()
        .map(|req| {
            let p = candidate_params(opt.params(), proposal, req);
            let f = 10.0 - p.iter().map(|x| (x - 1.0).powi(2)).sum::<f64>();
            EvalResult {
                returns: req.seeds.iter().map(|&s| f + noise * Stream::from_key(s).normal()).collect(),
                steps: vec![10; req.seeds.len()],
                ..Default::default()
            }
        })
        .collect()
}

fn run(opt: &mut Hdca, noise: f64) -> Vec<Vec<f64>> {
    let mut trace = vec![opt.params().to_vec()];
    while let Ok(p) = opt.ask() {
        let results = evaluate(opt, &p, noise);
        let report = opt.tell(&results).unwrap();
        trace.push(opt.params().to_vec());
        if report.stop.is_some() {
            break;
        }
    }
    trace
}

fn objective(p: &[f64]) -> f64 {
    10.0 - p.iter().map(|x| (x - 1.0).powi(2)).sum::<f64>()
}

#[test]
fn hdca_improves_a_noisy_quadratic() {
    let mut opt = Hdca::new(config(Algorithm::Hdca, 1), vec![0.0; 6], None).unwrap();
    let trace = run(&mut opt, 0.1);
    let (start, end) = (objective(&trace[0]), objective(trace.last().unwrap()));
    assert!(end > start + 2.0, "objective went from {start} to {end}");
}

#[test]
fn hdca_never_accepts_under_pure_noise_more_than_chance_allows() {
    // Every candidate equals the current policy in expectation: acceptances are false positives.
    let mut cfg = config(Algorithm::Hdca, 3);
    cfg.search_range = 1e-12;
    cfg.termination.max_iterations = Some(200);
    let mut opt = Hdca::new(cfg, vec![0.0; 6], None).unwrap();
    let mut accepted = 0;
    while let Ok(p) = opt.ask() {
        let r = opt.tell(&evaluate(&opt, &p, 1.0)).unwrap();
        accepted += r.accepted as u32;
        if r.stop.is_some() {
            break;
        }
    }
    // With n = 8 uncorrected tests at α = 0.05 the chance per iteration is at most 1-(0.95)^8 ≈ 0.34.
    assert!(accepted < 110, "accepted {accepted} of 200 null iterations");
    assert!(accepted > 0, "an uncorrected test at α = 0.05 should accept some null candidates");
}

#[test]
fn same_seed_same_policies_bit_for_bit() {
    for algo in [Algorithm::Hdca, Algorithm::Abca] {
        let a = run(&mut Hdca::new(config(algo, 11), vec![0.0; 6], None).unwrap(), 0.3);
        let b = run(&mut Hdca::new(config(algo, 11), vec![0.0; 6], None).unwrap(), 0.3);
        let bits = |t: &Vec<Vec<f64>>| t.iter().flatten().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&a), bits(&b));
        let c = run(&mut Hdca::new(config(algo, 12), vec![0.0; 6], None).unwrap(), 0.3);
        assert_ne!(bits(&a), bits(&c), "a different seed should give a different run");
    }
}

#[test]
fn restored_state_continues_exactly() {
    let mut full = Hdca::new(config(Algorithm::Hdca, 5), vec![0.0; 6], None).unwrap();
    let full_trace = run(&mut full, 0.2);

    let mut first = Hdca::new(config(Algorithm::Hdca, 5), vec![0.0; 6], None).unwrap();
    for _ in 0..7 {
        let p = first.ask().unwrap();
        first.tell(&evaluate(&first, &p, 0.2)).unwrap();
    }
    // Through JSON, as a checkpoint would go.
    let json = serde_json::to_string(&first.state()).unwrap();
    let state: OptimizerState = serde_json::from_str(&json).unwrap();
    let mut resumed = Hdca::restore(state).unwrap();
    let rest = run(&mut resumed, 0.2);
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(rest.last().unwrap()), bits(full_trace.last().unwrap()));
    assert_eq!(resumed.state().iteration, full.state().iteration);
}

#[test]
fn abca_always_moves_and_hdca_can_stay() {
    let mut abca = Hdca::new(config(Algorithm::Abca, 2), vec![0.0; 6], None).unwrap();
    let mut hdca = Hdca::new(config(Algorithm::Hdca, 2), vec![1.0; 6], None).unwrap();
    for _ in 0..5 {
        let p = abca.ask().unwrap();
        assert!(abca.tell(&evaluate(&abca, &p, 0.1)).unwrap().accepted);
    }
    // At the optimum every candidate is worse: HDCA should reject them all.
    let mut stays = 0;
    for _ in 0..5 {
        let p = hdca.ask().unwrap();
        stays += !hdca.tell(&evaluate(&hdca, &p, 0.1)).unwrap().accepted as u32;
    }
    assert_eq!(stays, 5);
}

#[test]
fn block_is_distinct_and_shared_and_perturbations_in_range() {
    let mut opt = Hdca::new(config(Algorithm::Hdca, 9), vec![0.0; 6], None).unwrap();
    let p = opt.ask().unwrap();
    let mut b = p.block.clone();
    b.sort();
    b.dedup();
    assert_eq!(b.len(), 2);
    assert_eq!(p.evals[0].index, 0);
    assert!(p.evals[0].deltas.is_empty());
    assert_eq!(p.evals.len(), 9);
    for e in &p.evals[1..] {
        assert_eq!(e.deltas.len(), 2);
        assert!(e.deltas.iter().all(|d| d.abs() < 0.5));
    }
    // Rollout seeds never repeat within an iteration.
    let mut seeds: Vec<u64> = p.evals.iter().flat_map(|e| e.seeds.clone()).collect();
    seeds.sort();
    seeds.dedup();
    assert_eq!(seeds.len(), 9 * 4);
}

#[test]
fn target_stops_the_run_without_updating() {
    let mut cfg = config(Algorithm::Hdca, 4);
    cfg.termination.target = Some(9.0);
    let mut opt = Hdca::new(cfg, vec![1.0; 6], None).unwrap();
    let p = opt.ask().unwrap();
    let r = opt.tell(&evaluate(&opt, &p, 0.01)).unwrap();
    assert!(matches!(r.stop, Some(StopReason::TargetReached { .. })));
    assert!(!r.accepted);
    assert_eq!(opt.params(), &[1.0; 6]);
    assert!(matches!(opt.ask(), Err(CoreError::Stopped(_))));
}

#[test]
fn env_step_budget_stops_the_run() {
    let mut cfg = config(Algorithm::Hdca, 4);
    cfg.termination = Termination { max_env_steps: Some(500), ..Default::default() };
    let mut opt = Hdca::new(cfg, vec![0.0; 6], None).unwrap();
    let trace = run(&mut opt, 0.1);
    // 9 evaluations × 4 rollouts × 10 steps = 360 per iteration: stops after the second.
    assert_eq!(trace.len(), 3);
    assert_eq!(opt.stopped(), Some(&StopReason::MaxEnvSteps));
}

#[test]
fn bad_hyperparameters_are_named() {
    let mut cfg = config(Algorithm::Hdca, 1);
    cfg.rollouts = 1;
    let e = Hdca::new(cfg, vec![0.0; 3], None).unwrap_err();
    assert!(e.to_string().contains("`rollouts`") && e.to_string().contains("at least 2"), "{e}");
    let mut cfg = config(Algorithm::Hdca, 1);
    cfg.block_size = 4;
    let e = Hdca::new(cfg, vec![0.0; 3], None).unwrap_err();
    assert!(e.to_string().contains("`block-size`"), "{e}");
}

#[test]
fn malformed_results_are_refused_and_the_proposal_kept() {
    let mut opt = Hdca::new(config(Algorithm::Hdca, 1), vec![0.0; 6], None).unwrap();
    let p = opt.ask().unwrap();
    let mut results = evaluate(&opt, &p, 0.1);
    results[3].returns[1] = f64::NAN;
    assert!(matches!(opt.tell(&results), Err(CoreError::BadResults { .. })));
    results.pop();
    assert!(matches!(opt.tell(&results), Err(CoreError::BadResults { .. })));
    // The same proposal is still outstanding and can be answered properly.
    assert_eq!(opt.ask().unwrap(), p);
    assert!(opt.tell(&evaluate(&opt, &p, 0.1)).is_ok());
}

#[test]
fn carried_current_scores_skip_the_current_evaluation() {
    let mut cfg = config(Algorithm::Hdca, 8);
    cfg.reevaluate_current = false;
    let mut opt = Hdca::new(cfg, vec![0.0; 6], None).unwrap();
    let p0 = opt.ask().unwrap();
    assert_eq!(p0.evals[0].index, 0);
    opt.tell(&evaluate(&opt, &p0, 0.1)).unwrap();
    let p1 = opt.ask().unwrap();
    assert_eq!(p1.evals.len(), 8);
    assert!(p1.evals.iter().all(|e| e.index != 0));
}

#[test]
fn raising_the_iteration_limit_lifts_the_stop() {
    let mut cfg = config(Algorithm::Hdca, 6);
    cfg.termination.max_iterations = Some(2);
    let mut opt = Hdca::new(cfg, vec![0.0; 6], None).unwrap();
    run(&mut opt, 0.1);
    assert_eq!(opt.stopped(), Some(&StopReason::MaxIterations));
    let mut t = opt.config().termination.clone();
    t.max_iterations = Some(4);
    opt.set_termination(t);
    assert!(opt.ask().is_ok());
    run(&mut opt, 0.1);
    assert_eq!(opt.iteration(), 4);
    // The run resumed with a larger limit ends where a run with that limit from the start ends.
    let mut cfg = config(Algorithm::Hdca, 6);
    cfg.termination.max_iterations = Some(4);
    let mut straight = Hdca::new(cfg, vec![0.0; 6], None).unwrap();
    run(&mut straight, 0.1);
    assert_eq!(straight.params(), opt.params());
}

#[test]
fn failed_evaluations_are_never_accepted() {
    // Make the one candidate that would be the best fail: the update must not pick it.
    let mut opt = Hdca::new(config(Algorithm::Hdca, 1), vec![0.0; 6], None).unwrap();
    let p = opt.ask().unwrap();
    let mut results = evaluate(&opt, &p, 0.01);
    let best = (1..results.len())
        .max_by(|&a, &b| {
            let m = |i: usize| results[i].returns.iter().sum::<f64>();
            m(a).partial_cmp(&m(b)).unwrap()
        })
        .unwrap();
    results[best] = EvalResult::failed();
    let r = opt.tell(&results).unwrap();
    assert_eq!(r.failed_evaluations, 1);
    assert_ne!(r.best_candidate, Some(p.evals[best].index));
    // A failed current-policy evaluation makes no update at all, and the run goes on.
    let before = opt.params().to_vec();
    let p = opt.ask().unwrap();
    let mut results = evaluate(&opt, &p, 0.01);
    results[0] = EvalResult::failed();
    let r = opt.tell(&results).unwrap();
    assert!(!r.accepted && r.best_candidate.is_none());
    assert_eq!(opt.params(), &before[..]);
    assert!(opt.ask().is_ok());
}
