//! Behaviour of the HDCA/ABCA core on a synthetic noisy objective.

use hdca_core::{
    Algorithm, ArsConfig, ChainConfig, ChainState, CmaesConfig, CoreError, EvalResult, Evaluation, FirstLayer,
    Generator, Geometry, Hdca, HdcaConfig, IterationReport, MethodState, Objective, Optimizer, OptimizerState,
    Proposal, RaceConfig, RaceRestart, RaceState, RunningStats, Screen, ScreenConfig, ScreenState, StopReason,
    Termination, VerifyConfig, candidate_params, draws::Stream,
};

/// The chain-confirm state of a snapshot.
fn chain(st: &OptimizerState) -> ChainState {
    match &st.method {
        MethodState::ChainConfirm(c) => c.clone(),
        other => panic!("a {} state", other.kind()),
    }
}

fn chain_mut(st: &mut OptimizerState) -> &mut ChainState {
    match &mut st.method {
        MethodState::ChainConfirm(c) => c,
        other => panic!("a {} state", other.kind()),
    }
}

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
        ..Default::default()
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
    // With n = 8 uncorrected tests at α = 0.05 the chance per iteration is at most
    // 1 − 0.95^8 ≈ 0.337 (Šidák; the tests share the current policy's rollouts, and positive
    // dependence only lowers it), so at most 67.5 of 200 are expected, sd 6.7: 90 is 3.4 sd
    // above. At least the best candidate's own test has α = 0.05 per iteration: 10 expected, sd
    // 3.1, so fewer than 3 would mean the test cannot reject at all. (Seed 3 gives 34.)
    assert!(accepted <= 90, "accepted {accepted} of 200 null iterations");
    assert!(accepted >= 3, "accepted only {accepted} of 200 null iterations: the test never fires");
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

/// The screen-confirm mode with every search-geometry option on, shaping and verification.
fn sequential(seed: u64) -> HdcaConfig {
    HdcaConfig {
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
            gradient_scales: vec![1.0],
            gradient_memory: 0.0,
        },
        objective: Objective { shift_per_step: 0.5 },
        verify: VerifyConfig { episodes: 12, interval: 3, ..Default::default() },
        termination: Termination { max_iterations: Some(25), target: Some(8.0), ..Default::default() },
        ..config(Algorithm::Hdca, seed)
    }
}

/// Drive a run to its end, recording every round's proposal; `fail` marks results as failed
/// (a worker that died on them) by (iteration, round, request).
fn run_rounds(opt: &mut Hdca, fail: &dyn Fn(u64, u32, usize) -> bool) -> (Vec<Proposal>, Vec<Vec<u64>>) {
    let mut proposals = Vec::new();
    let mut trace = vec![opt.params().iter().map(|x| x.to_bits()).collect()];
    let mut round = 0;
    while let Ok(p) = opt.ask() {
        let mut results = evaluate(opt, &p, 0.3);
        for (k, r) in results.iter_mut().enumerate() {
            if fail(p.iteration, round, k) {
                *r = EvalResult::failed();
            }
        }
        let report = opt.tell(&results).unwrap();
        proposals.push(p);
        round = if report.round_pending { round + 1 } else { 0 };
        if !report.round_pending {
            trace.push(opt.params().iter().map(|x| x.to_bits()).collect());
        }
        if report.stop.is_some() {
            break;
        }
    }
    (proposals, trace)
}

/// Two runs of `cfg` from θ = 0 give the same rounds and the same policies bit for bit, and f
/// rises by more than `gain`; returns the rounds and the policies.
fn same_bytes_and_better(cfg: HdcaConfig, gain: f64) -> (Vec<Proposal>, Vec<Vec<u64>>) {
    let never = |_, _, _| false;
    let (pa, a) = run_rounds(&mut Hdca::new(cfg.clone(), vec![0.0; 6], None).unwrap(), &never);
    let (pb, b) = run_rounds(&mut Hdca::new(cfg, vec![0.0; 6], None).unwrap(), &never);
    assert_eq!(a, b, "same seed, same policies bit for bit");
    assert_eq!(pa, pb, "same seed, same rounds");
    let last: Vec<f64> = a.last().unwrap().iter().map(|&x| f64::from_bits(x)).collect();
    assert!(objective(&last) > objective(&[0.0; 6]) + gain, "f went from 4 to {}", objective(&last));
    (pa, a)
}

#[test]
fn screen_confirm_is_deterministic_and_improves() {
    let (pa, a) = same_bytes_and_better(sequential(3), 2.0);
    let rounds_per_iteration = pa.len() as f64 / (a.len() - 1) as f64;
    assert!(rounds_per_iteration > 2.0, "screening should take several rounds, got {rounds_per_iteration}");
}

#[test]
fn gradient_scales_give_one_candidate_per_step_length_along_one_direction() {
    let mut cfg = sequential(5);
    cfg.geometry.gradient_scales = vec![0.5, 1.0, 4.0];
    let n = cfg.candidates as u32;
    let mut opt = Hdca::new(cfg, vec![0.0; 6], None).unwrap();
    let p = opt.ask().unwrap();
    let results = evaluate(&opt, &p, 0.3);
    let r = opt.tell(&results).unwrap();
    assert!(r.round_pending, "screening continues into a second round");
    let second = opt.ask().unwrap();
    let grads: Vec<_> = second.evals.iter().filter(|e| e.index >= n + 2).collect();
    assert_eq!(grads.iter().map(|e| e.index).collect::<Vec<_>>(), vec![n + 2, n + 3, n + 4], "one per scale");
    let norm = |e: &hdca_core::EvalRequest| e.deltas.iter().map(|x| x * x).sum::<f64>().sqrt();
    let (a, b, c) = (norm(grads[0]), norm(grads[1]), norm(grads[2]));
    assert!((b / a - 2.0).abs() < 1e-12 && (c / a - 8.0).abs() < 1e-12, "norms {a} {b} {c}");
    // The same direction: the deltas are proportional.
    for (x, y) in grads[0].deltas.iter().zip(&grads[2].deltas) {
        assert!((y - 8.0 * x).abs() <= 1e-12 * y.abs().max(1e-300));
    }
    let mut bad = sequential(5);
    bad.geometry.gradient_scales = vec![1.0, -2.0];
    assert!(Hdca::new(bad, vec![0.0; 6], None).is_err(), "a negative scale is refused");
}

/// Run `cfg` whole; run it again, stop inside iteration `inside` + 1 (after one of its rounds),
/// checkpoint the state as of that iteration's start and resume: the iteration re-runs from its
/// first round, and the two runs end with the same parameters and state. Returns the whole run.
fn resumes_mid_iteration_to_the_same_bytes(cfg: HdcaConfig, inside: u64) -> Hdca {
    let never = |_, _, _| false;
    let mut full = Hdca::new(cfg.clone(), vec![0.0; 6], None).unwrap();
    let (_, whole) = run_rounds(&mut full, &never);
    let mut first = Hdca::new(cfg, vec![0.0; 6], None).unwrap();
    let mut state = first.state();
    loop {
        let p = first.ask().unwrap();
        let r = first.tell(&evaluate(&first, &p, 0.3)).unwrap();
        if !r.round_pending {
            state = first.state();
        } else if state.iteration >= inside {
            break;
        }
    }
    let json = serde_json::to_string(&state).unwrap();
    let mut resumed = Hdca::restore(serde_json::from_str(&json).unwrap()).unwrap();
    let (_, rest) = run_rounds(&mut resumed, &never);
    assert_eq!(rest.last(), whole.last());
    assert_eq!(resumed.state(), full.state());
    full
}

#[test]
fn screen_confirm_resumes_mid_run_to_the_same_bytes() {
    resumes_mid_iteration_to_the_same_bytes(sequential(4), 2);
}

/// The cosine, in each iteration, between the first gradient candidate's step and ∇f at θ = 0,
/// with every confirmation made to fail so θ stays at 0 and each iteration estimates the same
/// gradient. The noise is drawn per (seed, candidate), so the pairs do not cancel it.
fn gradient_cosines(memory: f64, iterations: u64) -> Vec<f64> {
    let mut cfg = sequential(9);
    cfg.geometry.gradient_memory = memory;
    cfg.termination = Termination { max_iterations: Some(iterations), ..Default::default() };
    let n = cfg.candidates as u32;
    let mut opt = Hdca::new(cfg, vec![0.0; 6], None).unwrap();
    let (mut cosines, mut seen) = (Vec::new(), None);
    while let Ok(p) = opt.ask() {
        let mut results = evaluate(&opt, &p, 0.0);
        for (r, e) in results.iter_mut().zip(&p.evals) {
            for (x, &s) in r.returns.iter_mut().zip(&e.seeds) {
                *x += 2.0 * Stream::from_key(s ^ (u64::from(e.index) << 40)).normal();
            }
            if p.confirmation && e.index != 0 {
                r.returns.iter_mut().for_each(|x| *x -= 100.0);
            }
        }
        // The candidate is built after the first round and may race in later rounds too.
        let fresh = seen != Some(p.iteration);
        if let Some(g) = p.evals.iter().find(|e| e.index == n + 2 && !p.confirmation).filter(|_| fresh) {
            seen = Some(p.iteration);
            // ∇f(0) = 2·(1, ..., 1): the cosine is Σδ / (|δ|·√d).
            let norm = g.deltas.iter().map(|x| x * x).sum::<f64>().sqrt();
            cosines.push(g.deltas.iter().sum::<f64>() / (norm * (g.deltas.len() as f64).sqrt()));
        }
        let r = opt.tell(&results).unwrap();
        assert!(!r.accepted, "every confirmation fails, so θ stays put");
        if r.stop.is_some() {
            break;
        }
    }
    assert_eq!(opt.params(), &[0.0; 6][..]);
    cosines
}

#[test]
fn gradient_memory_averages_the_noise_of_repeated_estimates() {
    let single = gradient_cosines(0.0, 16);
    let memory = gradient_cosines(0.9, 16);
    assert_eq!(single.len(), 16);
    assert_eq!(memory.len(), 16);
    assert!((single[0] - memory[0]).abs() < 1e-12, "the first iteration has nothing to remember");
    let late = |c: &[f64]| c[8..].iter().sum::<f64>() / 8.0;
    // Four noisy pairs in 6 dimensions point loosely (0.39 on average over the last 8 here); ten or
    // so iterations of them better (0.73).
    assert!(late(&memory) > 0.6, "remembered direction's cosine {:.3}", late(&memory));
    assert!(late(&memory) > late(&single) + 0.2, "memory {:.3} against single {:.3}", late(&memory), late(&single));
}

#[test]
fn gradient_memory_resumes_mid_iteration_to_the_same_bytes_and_is_checked() {
    let mut cfg = sequential(4);
    cfg.geometry.gradient_memory = 0.8;
    // Inside iteration 4, after the round that updated the direction.
    let full = resumes_mid_iteration_to_the_same_bytes(cfg, 3);
    assert!(
        matches!(full.state().method, MethodState::ScreenConfirm(ScreenState { gradient: Some(_), .. })),
        "the direction is remembered"
    );

    for (beta, gradient, why) in [(1.0, true, "[0, 1)"), (-0.1, true, "[0, 1)"), (0.5, false, "gradient-candidate")] {
        let mut bad = sequential(4);
        bad.geometry.gradient_memory = beta;
        bad.geometry.gradient_candidate = gradient;
        let err = Hdca::new(bad, vec![0.0; 6], None).unwrap_err().to_string();
        assert!(err.contains("gradient-memory") && err.contains(why), "{err}");
    }
}

#[test]
fn screen_confirm_survives_failed_evaluations_in_every_round() {
    // Faults in screening rounds, confirmations and verifications: the run goes on, a failed
    // candidate is never accepted, and the same faults give the same bytes.
    let faults = |i: u64, round: u32, k: usize| (i * 7 + round as u64 * 3 + k as u64).is_multiple_of(5);
    let (_, a) = run_rounds(&mut Hdca::new(sequential(5), vec![0.0; 6], None).unwrap(), &faults);
    let (_, b) = run_rounds(&mut Hdca::new(sequential(5), vec![0.0; 6], None).unwrap(), &faults);
    assert_eq!(a, b);
    assert!(a.len() > 5, "the run should go on through the faults");
}

/// The chain-confirm mode: 3 ARS steps of 4 pairs per candidate, shaping and verification.
fn chained(seed: u64) -> HdcaConfig {
    HdcaConfig {
        evaluation: Evaluation::ChainConfirm,
        screen: ScreenConfig { confirm_rollouts: 4, ..Default::default() },
        chain: ChainConfig { steps: 3, ..Default::default() },
        ars: ArsConfig { step_size: 0.05, noise: 0.05, directions: 4, top: 2, reward_shift: 0.0 },
        objective: Objective { shift_per_step: 0.5 },
        verify: VerifyConfig { episodes: 12, interval: 3, ..Default::default() },
        termination: Termination { max_iterations: Some(25), target: Some(9.5), ..Default::default() },
        ..config(Algorithm::Hdca, seed)
    }
}

#[test]
fn chain_confirm_is_deterministic_improves_and_tests_every_chain() {
    let (pa, _) = same_bytes_and_better(chained(3), 3.0);
    // Every iteration that ran to its end: 3 rounds of 4 pairs (the first with the current
    // policy), then the confirmation of one candidate against the current policy on fresh seeds.
    let first = &pa[0];
    assert_eq!(first.evals.len(), 1 + 8);
    assert!(pa[1].evals.len() == 8 && pa[2].evals.len() == 8 && !pa[2].confirmation);
    let conf = &pa[3];
    assert!(conf.confirmation && conf.evals.len() == 2 && conf.evals[0].index == 0);
    let chain_seeds: std::collections::HashSet<u64> =
        pa[..3].iter().flat_map(|p| p.evals.iter().flat_map(|e| e.seeds.clone())).collect();
    assert!(conf.evals.iter().flat_map(|e| &e.seeds).all(|s| !chain_seeds.contains(s)), "fresh seeds");
    assert!(conf.evals[1].deltas.iter().any(|x| *x != 0.0));
}

#[test]
fn chain_confirm_resumes_mid_iteration_and_survives_faults() {
    resumes_mid_iteration_to_the_same_bytes(chained(4), 2);

    // Faults in chain rounds and confirmations: the run goes on, and the same faults give the
    // same bytes; a failed confirmation of either side accepts nothing.
    let faults = |i: u64, round: u32, k: usize| (i * 7 + round as u64 * 3 + k as u64).is_multiple_of(4);
    let (_, a) = run_rounds(&mut Hdca::new(chained(5), vec![0.0; 6], None).unwrap(), &faults);
    let (_, b) = run_rounds(&mut Hdca::new(chained(5), vec![0.0; 6], None).unwrap(), &faults);
    assert_eq!(a, b);
    assert!(a.len() > 5, "the run should go on through the faults");
    let mut opt = Hdca::new(chained(6), vec![0.0; 6], None).unwrap();
    loop {
        let p = opt.ask().unwrap();
        let mut results = evaluate(&opt, &p, 0.3);
        if p.confirmation {
            results[1] = EvalResult::failed();
            let before = opt.params().to_vec();
            let r = opt.tell(&results).unwrap();
            assert!(!r.accepted && r.confirmation_failed);
            assert_eq!(opt.params(), &before[..]);
            break;
        }
        opt.tell(&results).unwrap();
    }

    for (cfg, key) in [
        (HdcaConfig { chain: ChainConfig { steps: 0, ..chained(1).chain }, ..chained(1) }, "chain.steps"),
        (HdcaConfig { ars: ArsConfig { top: 5, ..chained(1).ars }, ..chained(1) }, "ars"),
        (
            HdcaConfig { screen: ScreenConfig { confirm_rollouts: 1, ..chained(1).screen }, ..chained(1) },
            "screen.confirm-rollouts",
        ),
    ] {
        let err = Hdca::new(cfg, vec![0.0; 6], None).unwrap_err().to_string();
        assert!(err.contains(key), "{err}");
    }
}

/// chain-confirm whose chains are CMA-ES generations (λ = 4 + ⌊3 ln 6⌋ = 9), carried on.
fn cma_chained(seed: u64) -> HdcaConfig {
    let c = chained(seed);
    HdcaConfig {
        chain: ChainConfig { generator: Generator::Cmaes, carry: true, ..c.chain },
        cmaes: CmaesConfig { sigma: 0.1, ..Default::default() },
        ..c
    }
}

#[test]
fn a_cmaes_chain_is_deterministic_improves_resumes_and_keeps_its_state() {
    let (pa, _) = same_bytes_and_better(cma_chained(3), 3.0);
    // Rounds of λ candidates (the first with the current policy), each a full-block delta from
    // the chain's mean on seeds of its own, then the confirmation on fresh seeds.
    assert_eq!(pa[0].evals.len(), 1 + 9);
    assert!(pa[1].evals.len() == 9 && pa[2].evals.len() == 9 && !pa[2].confirmation);
    assert!(pa[1].evals.iter().all(|e| e.block.len() == 6 && e.seeds.len() == 1 && e.noise.is_none()));
    let conf = &pa[3];
    assert!(conf.confirmation && conf.evals.len() == 2);
    let chain_seeds: std::collections::HashSet<u64> =
        pa[..3].iter().flat_map(|p| p.evals.iter().flat_map(|e| e.seeds.clone())).collect();
    assert_eq!(chain_seeds.len(), 4 + 3 * 9, "every candidate of every generation on a seed of its own");
    assert!(conf.evals.iter().flat_map(|e| &e.seeds).all(|s| !chain_seeds.contains(s)), "fresh seeds");

    // The chain's CMA-ES state is checkpointed: one generation per chain round, and a snapshot
    // taken inside an iteration resumes to the same bytes.
    let full = resumes_mid_iteration_to_the_same_bytes(cma_chained(4), 2);
    let st = chain(&full.state());
    let cma = st.cmaes.expect("the chain's CMA-ES state");
    assert_eq!(cma.generation, 3 * full.state().iteration, "3 generations per iteration");
    assert!(cma.sigma.is_some_and(|s| s != 0.1) && !cma.cov.is_empty());
    // ARS-stepped chains leave it out.
    assert!(chain(&resumes_mid_iteration_to_the_same_bytes(chained(4), 1).state()).cmaes.is_none());

    // Faults in generations: a failed candidate ranks last, and the same faults give the same
    // bytes.
    let faults = |i: u64, round: u32, k: usize| (i * 5 + round as u64 * 3 + k as u64).is_multiple_of(6);
    let (_, a) = run_rounds(&mut Hdca::new(cma_chained(5), vec![0.0; 6], None).unwrap(), &faults);
    let (_, b) = run_rounds(&mut Hdca::new(cma_chained(5), vec![0.0; 6], None).unwrap(), &faults);
    assert_eq!(a, b);
    assert!(a.len() > 5, "the run should go on through the faults");

    // What does not apply to a CMA-ES chain is refused by name.
    let shrink = HdcaConfig { chain: ChainConfig { shrink: 0.5, ..cma_chained(1).chain }, ..cma_chained(1) };
    let reexpress = HdcaConfig { reexpress: Some(FirstLayer { rows: 2, cols: 2 }), ..cma_chained(1) };
    let sigma = HdcaConfig { cmaes: CmaesConfig { sigma: 0.0, ..Default::default() }, ..cma_chained(1) };
    for (cfg, key) in [(shrink, "chain.shrink"), (reexpress, "chain.generator"), (sigma, "cmaes.sigma")] {
        let err = Hdca::new(cfg, vec![0.0; 6], None).unwrap_err().to_string();
        assert!(err.contains(key), "{err}");
    }
}

/// chain-confirm with `chain.carry`: a rejected chain is continued by the next iteration.
fn carried(seed: u64) -> HdcaConfig {
    let c = chained(seed);
    HdcaConfig { chain: ChainConfig { carry: true, ..c.chain }, ..c }
}

#[test]
fn chain_carry_continues_a_rejected_chain_and_drops_a_worse_one() {
    same_bytes_and_better(carried(3), 3.0);
    resumes_mid_iteration_to_the_same_bytes(carried(4), 2);

    // By hand: reject a chain whose candidate merely fails to look better (ties with θ), and
    // the next iteration's first pairs are centred where it ended, not on θ.
    let tie = |r: &mut [EvalResult]| r[1].returns = r[0].returns.clone();
    let (mut opt, conf, r) = to_first_confirmation(carried(8), tie);
    assert!(!r.accepted);
    let ended = conf.evals[1].deltas.clone();
    assert_eq!(opt.params(), &[0.0; 6][..], "θ changes only by an accepted test");
    assert_eq!(chain(&opt.state()).offset.as_deref(), Some(&ended[..]));
    let next = opt.ask().unwrap();
    let (plus, minus) = (&next.evals[1].deltas, &next.evals[2].deltas);
    for ((p, m), o) in plus.iter().zip(minus).zip(&ended) {
        assert!(((p + m) / 2.0 - o).abs() < 1e-12, "the pairs are centred on the carried offset");
    }
    // A candidate significantly worse than θ ends the carry: the next chain starts from θ.
    let worse = |r: &mut [EvalResult]| r[1].returns.iter_mut().enumerate().for_each(|(k, x)| *x -= 50.0 + k as f64);
    let (mut opt, _, _) = to_first_confirmation(carried(8), worse);
    assert_eq!(chain(&opt.state()).offset, None);
    let next = opt.ask().unwrap();
    for (p, m) in next.evals[1].deltas.iter().zip(&next.evals[2].deltas) {
        assert!((p + m).abs() < 1e-12, "the pairs are centred on θ again");
    }
    // Off (the default), a rejected chain is forgotten: the next one starts from θ.
    let (opt, _, _) = to_first_confirmation(chained(8), tie);
    assert_eq!(chain(&opt.state()).offset, None);
}

#[test]
fn chain_carry_worse_continues_a_worse_chain_too() {
    let keep_worse = |seed: u64| {
        let c = carried(seed);
        HdcaConfig { chain: ChainConfig { carry_worse: true, ..c.chain }, ..c }
    };
    same_bytes_and_better(keep_worse(3), 3.0);
    resumes_mid_iteration_to_the_same_bytes(keep_worse(4), 2);

    let worse = |r: &mut [EvalResult]| r[1].returns.iter_mut().enumerate().for_each(|(k, x)| *x -= 50.0 + k as f64);
    let (mut opt, conf, r) = to_first_confirmation(keep_worse(8), worse);
    assert!(!r.accepted);
    assert_eq!(opt.params(), &[0.0; 6][..], "θ changes only by an accepted test");
    let ended = conf.evals[1].deltas.clone();
    assert_eq!(chain(&opt.state()).offset.as_deref(), Some(&ended[..]), "the worse chain goes on");
    let next = opt.ask().unwrap();
    for ((p, m), o) in next.evals[1].deltas.iter().zip(&next.evals[2].deltas).zip(&ended) {
        assert!(((p + m) / 2.0 - o).abs() < 1e-12, "the pairs are centred where the worse chain ended");
    }
    // A candidate that failed to run still ends the chain.
    let failed = |r: &mut [EvalResult]| r[1].failed = true;
    let (opt, _, _) = to_first_confirmation(keep_worse(8), failed);
    assert_eq!(chain(&opt.state()).offset, None);
    // It continues carried chains, so without chain-carry it is refused by name.
    let c = chained(8);
    let alone = HdcaConfig { chain: ChainConfig { carry_worse: true, ..c.chain }, ..c };
    let err = Hdca::new(alone, vec![0.0; 6], None).unwrap_err().to_string();
    assert!(err.contains("chain.carry-worse"), "{err}");
}

#[test]
fn chain_merge_stats_moves_the_normalisation_between_rounds_only_when_asked() {
    // Results with observation statistics drawn from each request's first seed.
    let with_stats = |opt: &Hdca, p: &Proposal| -> Vec<EvalResult> {
        let mut results = evaluate(opt, p, 0.3);
        for (r, e) in results.iter_mut().zip(&p.evals) {
            let x = Stream::from_key(e.seeds[0] ^ 0x5eed).normal();
            r.obs_stats = Some(RunningStats { count: 10, mean: vec![x, 2.0 * x], m2: vec![1.0 + x * x, 3.0] });
        }
        results
    };
    // The statistics' count each round runs under, per iteration, and the run's after 3 iterations.
    let trace = |merge: bool| {
        let mut cfg = carried(7);
        cfg.chain.merge_stats = merge;
        let mut opt = Hdca::new(cfg, vec![0.0; 6], Some(2)).unwrap();
        let mut seen: Vec<Vec<u64>> = Vec::new();
        while opt.iteration() < 3 {
            let p = opt.ask().unwrap();
            let i = opt.iteration() as usize;
            seen.resize(i + 1, Vec::new());
            seen[i].push(opt.obs_stats().unwrap().count);
            opt.tell(&with_stats(&opt, &p)).unwrap();
        }
        (seen, opt.state())
    };
    let (off, end_off) = trace(false);
    let (on, end_on) = trace(true);
    assert!(
        off.iter().all(|it| it.len() == 4 && it.iter().all(|&c| c == it[0])),
        "off: one normalisation per iteration {off:?}"
    );
    assert!(
        on.iter().all(|it| it.len() == 4 && it.windows(2).all(|w| w[1] > w[0])),
        "on: newer after every round {on:?}"
    );
    // Merging early changes when statistics arrive, not what they add up to (the same order).
    assert_eq!(end_on.obs_stats, end_off.obs_stats);
    // and the proposals do not depend on the statistics, so the same results give the same θ.
    assert_eq!(end_on.params, end_off.params);

    // Stopped inside iteration 2 (its first rounds' statistics already merged) and resumed from
    // the checkpoint of iteration 2's start: the rounds run again and end in the same bytes.
    let mut cfg = carried(7);
    cfg.chain.merge_stats = true;
    let mut opt = Hdca::new(cfg, vec![0.0; 6], Some(2)).unwrap();
    let mut checkpoint = opt.state();
    loop {
        let p = opt.ask().unwrap();
        let r = opt.tell(&with_stats(&opt, &p)).unwrap();
        if !r.round_pending {
            checkpoint = opt.state();
        } else if checkpoint.iteration == 2 {
            break;
        }
    }
    assert_ne!(opt.state().obs_stats, checkpoint.obs_stats, "stopped after a merge inside the iteration");
    let json = serde_json::to_string(&checkpoint).unwrap();
    let mut resumed = Hdca::restore(serde_json::from_str(&json).unwrap()).unwrap();
    while resumed.iteration() < 3 {
        let p = resumed.ask().unwrap();
        resumed.tell(&with_stats(&resumed, &p)).unwrap();
    }
    assert_eq!(resumed.state(), end_on);
}

#[test]
fn chain_shrink_shortens_steps_after_a_worse_chain_and_lengthens_them_after_an_acceptance() {
    let shrinking = |seed: u64, f: f64| {
        let c = carried(seed);
        HdcaConfig { chain: ChainConfig { shrink: f, ..c.chain }, ..c }
    };
    same_bytes_and_better(shrinking(3, 0.5), 3.0);
    resumes_mid_iteration_to_the_same_bytes(shrinking(4, 0.5), 2);

    // A worse chain halves the next chains' steps; a tie leaves them; off, nothing is kept.
    let worse = |r: &mut [EvalResult]| r[1].returns.iter_mut().enumerate().for_each(|(k, x)| *x -= 50.0 + k as f64);
    let tie = |r: &mut [EvalResult]| r[1].returns = r[0].returns.clone();
    let (opt, _, _) = to_first_confirmation(shrinking(8, 0.5), worse);
    assert_eq!(chain(&opt.state()).scale, Some(0.5));
    let (opt, _, _) = to_first_confirmation(shrinking(8, 0.5), tie);
    assert_eq!(chain(&opt.state()).scale, None);
    let (opt, _, _) = to_first_confirmation(carried(8), worse);
    assert_eq!(chain(&opt.state()).scale, None, "chain-shrink = 1 keeps the step fixed");
    // An acceptance doubles it back, never above the configured step; the floor is 1/20.
    let better = |r: &mut [EvalResult]| r[1].returns.iter_mut().enumerate().for_each(|(k, x)| *x += 50.0 + k as f64);
    let accept_from = |scale: f64| {
        let mut st = Hdca::new(shrinking(8, 0.5), vec![0.0; 6], None).unwrap().state();
        chain_mut(&mut st).scale = Some(scale);
        let (opt, _, r) = confirm_from(Hdca::restore(st).unwrap(), better);
        assert!(r.accepted);
        chain(&opt.state()).scale
    };
    assert_eq!(accept_from(0.25), Some(0.5));
    assert_eq!(accept_from(0.75), Some(1.0));

    // The chain's offset is the ARS step at that size: with one chain step, half the scale gives
    // half the candidate on the same data.
    let one_step = |scale: Option<f64>| {
        let c = shrinking(9, 0.5);
        let cfg = HdcaConfig { chain: ChainConfig { steps: 1, ..c.chain }, ..c };
        let mut st = Hdca::new(cfg, vec![0.0; 6], None).unwrap().state();
        chain_mut(&mut st).scale = scale;
        let (_, conf, _) = confirm_from(Hdca::restore(st).unwrap(), |_| {});
        conf.evals[1].deltas.clone()
    };
    let (full, half) = (one_step(None), one_step(Some(0.5)));
    assert!(full.iter().any(|x| *x != 0.0));
    for (f, h) in full.iter().zip(&half) {
        assert!((f / 2.0 - h).abs() <= 1e-12 * f.abs().max(1e-300), "{f} vs {h}");
    }

    for bad in [0.0, 1.5, f64::NAN] {
        let err = Hdca::new(shrinking(1, bad), vec![0.0; 6], None).unwrap_err().to_string();
        assert!(err.contains("chain.shrink"), "{err}");
    }
}

#[test]
fn chain_reset_after_starts_from_theta_again_after_k_worse_chains_in_a_row() {
    let resetting = |seed: u64, k: u64| {
        let c = carried(seed);
        HdcaConfig { chain: ChainConfig { carry_worse: true, reset_after: k, ..c.chain }, ..c }
    };
    same_bytes_and_better(resetting(3, 2), 3.0);
    resumes_mid_iteration_to_the_same_bytes(resetting(4, 2), 2);

    let worse = |r: &mut [EvalResult]| r[1].returns.iter_mut().enumerate().for_each(|(k, x)| *x -= 50.0 + k as f64);
    let tie = |r: &mut [EvalResult]| r[1].returns = r[0].returns.clone();
    let through_json = |opt: &Hdca| {
        Hdca::restore(serde_json::from_str(&serde_json::to_string(&opt.state()).unwrap()).unwrap()).unwrap()
    };
    // Worse, then worse again: the first worse chain goes on (carry-worse), the second resets.
    let (opt, first, _) = to_first_confirmation(resetting(8, 2), worse);
    let st = chain(&opt.state());
    assert_eq!(st.offset.as_deref(), Some(&first.evals[1].deltas[..]), "one worse chain goes on");
    assert_eq!(st.worse_streak, 1);
    let (mut opt, _, r) = confirm_from(through_json(&opt), worse);
    assert!(!r.accepted);
    assert_eq!(opt.params(), &[0.0; 6][..], "θ changes only by an accepted test");
    assert_eq!((chain(&opt.state()).offset, chain(&opt.state()).worse_streak), (None, 0), "the second resets");
    let next = opt.ask().unwrap();
    for (p, m) in next.evals[1].deltas.iter().zip(&next.evals[2].deltas) {
        assert!((p + m).abs() < 1e-12, "the pairs are centred on θ again");
    }
    // Worse, a tie, worse: the tie ends the streak, so the chain still goes on.
    let (opt, _, _) = to_first_confirmation(resetting(8, 2), worse);
    let (opt, _, _) = confirm_from(opt, tie);
    assert_eq!(chain(&opt.state()).worse_streak, 0);
    let (opt, third, _) = confirm_from(opt, worse);
    assert_eq!(chain(&opt.state()).offset.as_deref(), Some(&third.evals[1].deltas[..]));
    assert_eq!(chain(&opt.state()).worse_streak, 1);
    // With k = 1 carry-worse carries nothing worse; unset (0) it never resets, and the state's
    // JSON has no streak (old checkpoints' bytes).
    let (opt, _, _) = to_first_confirmation(resetting(8, 1), worse);
    assert_eq!(chain(&opt.state()).offset, None);
    let (opt, _, _) = to_first_confirmation(resetting(8, 0), worse);
    assert!(chain(&opt.state()).offset.is_some());
    assert!(!serde_json::to_string(&opt.state()).unwrap().contains("worse_streak"));
    // It resets chains that go on after testing worse: without carry-worse it is refused.
    let c = carried(8);
    let alone = HdcaConfig { chain: ChainConfig { reset_after: 2, ..c.chain }, ..c };
    let err = Hdca::new(alone, vec![0.0; 6], None).unwrap_err().to_string();
    assert!(err.contains("chain.reset-after"), "{err}");
}

#[test]
fn chain_verify_end_verifies_a_rejected_chains_end_and_stops_there() {
    use hdca_core::draws::{derive, kind};
    let ending = |seed: u64| {
        let c = carried(seed);
        HdcaConfig {
            chain: ChainConfig { verify_end: true, ..c.chain },
            termination: Termination { target: Some(5.0), ..c.termination },
            ..c
        }
    };
    same_bytes_and_better(ending(3), 1.0); // it stops at the target 5
    resumes_mid_iteration_to_the_same_bytes(ending(4), 2);

    // θ = 0 scores about 4, below the target 5. Its chain's end ties with θ on the confirmation
    // seeds, both raised to about 9: rejected, but the end passes the stop rule's screen.
    let high = |r: &mut [EvalResult]| {
        r[1].returns = vec![9.0, 9.1, 8.9, 9.05];
        r[0].returns = r[1].returns.clone();
    };
    let (mut opt, conf, r) = to_first_confirmation(ending(8), high);
    assert!(r.round_pending && !r.accepted, "a rejected end that passes the screen is verified");
    let end = conf.evals[1].deltas.clone();
    let verify = opt.ask().unwrap();
    assert!(verify.confirmation);
    assert!(verify.evals.iter().all(|e| e.index == 0 && e.deltas == end && e.block.len() == 6), "θ + the end");
    let seeds: Vec<u64> = verify.evals.iter().flat_map(|e| e.seeds.clone()).collect();
    assert_eq!(seeds.len(), 12);
    let i = verify.iteration;
    let thetas: Vec<u64> = (0..12).map(|m| derive(8, &[kind::VERIFY, i, m])).collect();
    assert!(seeds.iter().all(|s| !thetas.contains(s)), "seeds apart from θ's verification");

    // It passes: θ moves to the end, which is the run's policy, and the run stops verified.
    let mut passed = evaluate(&opt, &verify, 0.3);
    passed.iter_mut().for_each(|r| r.returns.iter_mut().for_each(|x| *x = 6.0));
    let before = opt.state().accepted;
    let mut stopped = opt.clone();
    let r = stopped.tell(&passed).unwrap();
    assert!(r.accepted && !r.round_pending);
    let Some(StopReason::TargetReached { verified: Some(v), mean_minus_std }) = &r.stop else { panic!("{:?}", r.stop) };
    assert!(v.passed && v.episodes == 12 && (v.mean - 6.0).abs() < 1e-12);
    assert!(*mean_minus_std > 8.8, "the end's screen, not θ's: {mean_minus_std}");
    assert_eq!(stopped.params(), &end[..], "θ + the end (θ was 0)");
    assert_eq!(stopped.state().accepted, before + 1);
    assert_eq!(chain(&stopped.state()).offset, None);
    assert!(stopped.ask().is_err(), "the run is over");

    // It fails: the iteration ends as it would have, θ stays, the chain is carried, and the
    // next verification (θ's or an end's) waits out verify.interval.
    let mut failed = evaluate(&opt, &verify, 0.3);
    failed.iter_mut().for_each(|r| r.returns.iter_mut().for_each(|x| *x = 4.0));
    let r = opt.tell(&failed).unwrap();
    assert!(!r.accepted && !r.round_pending && r.stop.is_none());
    assert!(r.verification.as_ref().is_some_and(|v| !v.passed));
    assert_eq!(opt.params(), &[0.0; 6][..]);
    assert_eq!(chain(&opt.state()).offset.as_deref(), Some(&end[..]));
    let (opt, _, r) = confirm_from(opt, high);
    assert!(!r.round_pending, "one iteration later (interval 3) the end is not verified again");
    let (opt, _, r) = confirm_from(opt, high);
    assert!(!r.round_pending);
    let (_, _, r) = confirm_from(opt, high);
    assert!(r.round_pending, "three iterations later it is");

    // Off (the default) a rejected end is never verified; on, it needs verification episodes.
    let (_, _, r) = to_first_confirmation(carried(8), high);
    assert!(!r.round_pending);
    let mut cfg = ending(8);
    cfg.verify.episodes = 0;
    let err = Hdca::new(cfg, vec![0.0; 6], None).unwrap_err().to_string();
    assert!(err.contains("chain.verify-end"), "{err}");
}

#[test]
fn reexpression_keeps_the_function_of_the_carried_chain_too() {
    // A linear policy with a bias on 2 observations and 2 actions: W (2 × 2) then b (2).
    let layer = hdca_core::config::FirstLayer { rows: 2, cols: 2 };
    let act = |p: &[f64], st: &RunningStats, o: [f64; 2]| -> Vec<f64> {
        let s = st.std();
        (0..2).map(|r| (0..2).map(|c| p[r * 2 + c] * (o[c] - st.mean[c]) / s[c]).sum::<f64>() + p[4 + r]).collect()
    };
    let with_stats = |opt: &Hdca, p: &Proposal| -> Vec<EvalResult> {
        let mut results = evaluate(opt, p, 0.3);
        for (r, e) in results.iter_mut().zip(&p.evals) {
            let x = Stream::from_key(e.seeds[0] ^ 0x5eed).normal();
            r.obs_stats = Some(RunningStats { count: 10, mean: vec![3.0 + x, -2.0 * x], m2: vec![40.0 + x * x, 3.0] });
        }
        results
    };
    for merge in [false, true] {
        let mut cfg = carried(7);
        cfg.chain.merge_stats = merge;
        cfg.reexpress = Some(layer);
        let mut opt = Hdca::new(cfg, vec![0.3, -0.2, 0.5, 0.1, 0.05, -0.4], Some(2)).unwrap();
        let mut checked = 0;
        while opt.iteration() < 4 {
            let p = opt.ask().unwrap();
            let mut results = with_stats(&opt, &p);
            if p.confirmation {
                results[1].returns = results[0].returns.clone(); // a tie: the chain is carried
            }
            let (theta, stats) = (opt.params().to_vec(), opt.obs_stats().unwrap().clone());
            let carried_before = chain(&opt.state()).offset;
            let r = opt.tell(&results).unwrap();
            let after = (opt.params().to_vec(), opt.obs_stats().unwrap().clone(), chain(&opt.state()).offset);
            // Whenever the statistics moved between two states with a carried chain, θ + o
            // computes what it computed before.
            if let (Some(o0), Some(o1)) = (carried_before, after.2.clone())
                && after.1 != stats
                && !r.round_pending
                && o0 == o1
            {
                unreachable!("a moved normalisation must rewrite the carried offset");
            }
            if p.confirmation && !r.round_pending {
                let o_old = p.evals[1].deltas.clone();
                let o_new = after.2.clone().expect("a tie is carried");
                assert_ne!(after.1, stats, "the iteration's statistics were merged");
                let plus = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x + y).collect::<Vec<f64>>();
                for obs in [[0.0, 0.0], [1.5, -3.0], [10.0, 4.0]] {
                    for (want, got) in [
                        (act(&theta, &stats, obs), act(&after.0, &after.1, obs)),
                        (act(&plus(&theta, &o_old), &stats, obs), act(&plus(&after.0, &o_new), &after.1, obs)),
                    ] {
                        for (w, g) in want.iter().zip(&got) {
                            assert!((w - g).abs() < 1e-9, "merge {merge}: {w} vs {g}");
                        }
                    }
                }
                checked += 1;
            }
        }
        assert!(checked >= 3, "merge {merge}: {checked} carried chains checked");
    }
}

/// Racing branches: 3 carried chains, a race every 2 iterations on 6 paired seeds.
fn raced(seed: u64) -> HdcaConfig {
    let c = carried(seed);
    HdcaConfig { race: RaceConfig { branches: 3, every: 2, rollouts: 6, ..Default::default() }, ..c }
}

fn race_state(st: &OptimizerState) -> RaceState {
    match &st.method {
        MethodState::Race(r) => r.clone(),
        other => panic!("a {} state", other.kind()),
    }
}

#[test]
fn racing_branches_are_deterministic_resume_mid_race_and_survive_faults() {
    let (pa, _) = same_bytes_and_better(raced(3), 3.0);
    // Races ran: a round of two requests on seeds of their own after some iterations' chains.
    assert!(pa.iter().any(|p| p.confirmation && p.evals.len() == 2 && p.evals[1].seeds.len() == 6));
    // Resumed from the start of iteration 3, whose race round is the last of its rounds.
    let full = resumes_mid_iteration_to_the_same_bytes(raced(4), 3);
    let st = race_state(&full.state());
    assert_eq!(st.branches.len(), 3);
    // The run's θ is the leader's θ_b, bit for bit.
    assert_eq!(full.params(), &st.branches[st.leader].params[..]);

    // Faults in every kind of round, the race's included: the same faults give the same bytes.
    let faults = |i: u64, round: u32, k: usize| (i * 5 + round as u64 * 3 + k as u64).is_multiple_of(4);
    let (_, a) = run_rounds(&mut Hdca::new(raced(5), vec![0.0; 6], None).unwrap(), &faults);
    let (_, b) = run_rounds(&mut Hdca::new(raced(5), vec![0.0; 6], None).unwrap(), &faults);
    assert_eq!(a, b);
    assert!(a.len() > 10, "the run should go on through the faults");

    // One branch is chain-confirm itself: the same state kind and the same bytes.
    let one = HdcaConfig { race: RaceConfig { branches: 1, every: 2, ..Default::default() }, ..carried(6) };
    let (_, x) = same_bytes_and_better(one.clone(), 3.0);
    let (_, y) = same_bytes_and_better(carried(6), 3.0);
    assert_eq!(x, y);
    assert_eq!(Hdca::new(one, vec![0.0; 6], None).unwrap().state().method.kind(), "chain-confirm");
}

/// An optimizer of `cfg` at iteration `i` (a race due at its end) whose branches are `params`
/// with measured means `means`, led by `leader`.
fn race_at(cfg: HdcaConfig, i: u64, params: Vec<Vec<f64>>, means: Vec<Option<f64>>, leader: usize) -> Hdca {
    let mut st = Hdca::new(cfg, params[leader].clone(), None).unwrap().state();
    st.iteration = i;
    let MethodState::Race(r) = &mut st.method else { panic!("a race") };
    r.start = vec![0.0; 6];
    r.leader = leader;
    r.branches = params
        .into_iter()
        .zip(means)
        .map(|(params, last_mean)| hdca_core::BranchState { params, chain: Default::default(), last_mean, began: 0 })
        .collect();
    Hdca::restore(st).unwrap()
}

/// Answer every round of one iteration with `tamper` on the race round; the iteration's report.
fn one_iteration(opt: &mut Hdca, tamper: impl Fn(&Proposal, &mut [EvalResult])) -> IterationReport {
    loop {
        let p = opt.ask().unwrap();
        let mut results = evaluate(opt, &p, 0.3);
        let race = p.confirmation && p.evals[0].seeds.len() == 6;
        if race {
            tamper(&p, &mut results);
        }
        let r = opt.tell(&results).unwrap();
        if !r.round_pending {
            return r;
        }
    }
}

#[test]
fn a_challenger_takes_over_only_on_a_passed_test_and_off_track_branches_restart() {
    // Iteration 1 advances branch 1 (1 mod 3) and ends with a race (every 2). Branch 2 measured
    // best of the others, so it challenges the leader 0.
    let near = vec![0.9; 6];
    let far = vec![0.2; 6];
    let params = vec![vec![0.0; 6], far.clone(), near.clone()];
    let means = vec![Some(4.0), Some(0.0), Some(9.0)];
    let mut opt = race_at(raced(8), 1, params.clone(), means.clone(), 0);
    let race_round = std::cell::RefCell::new(None);
    let r = one_iteration(&mut opt, |p, _| *race_round.borrow_mut() = Some(p.clone()));
    let race = r.race.clone().expect("a race report");
    assert_eq!((race.branch, race.challenger), (1, Some(2)));
    let p = race_round.into_inner().unwrap();
    assert!(p.evals[0].deltas.is_empty() && p.evals[1].deltas == near, "the leader against θ_2 (θ = 0)");
    // f(0.9…) = 9.94 against f(0) = 4: the challenger wins and θ is its θ_b, bit for bit.
    assert!(race.switched && race.margin > 0.0 && r.accepted, "{race:?}");
    assert_eq!(race.leader, 2);
    assert_eq!(opt.params(), &near[..]);
    assert_eq!(race_state(&opt.state()).switches, 1);

    // Away from θ = 0 too, θ becomes exactly the policy the race measured (θ plus the
    // challenger's request, as the workers add it), and the leader's θ_b is that θ.
    let leader = vec![0.3, -0.7, 1.1, 0.123456789, -2.5, 0.01];
    let challenger: Vec<f64> = leader.iter().map(|x| x + 0.6 + 1e-9).collect();
    let mut opt = race_at(raced(8), 1, vec![leader.clone(), far.clone(), challenger.clone()], means.clone(), 0);
    let seen = std::cell::RefCell::new(None);
    let r = one_iteration(&mut opt, |p, res| {
        *seen.borrow_mut() = Some(p.clone());
        res[1].returns.iter_mut().for_each(|x| *x += 100.0);
    });
    assert!(r.race.as_ref().unwrap().switched);
    let p = seen.into_inner().unwrap();
    assert_eq!(opt.params(), &candidate_params(&leader, &p, &p.evals[1])[..]);
    let st = race_state(&opt.state());
    assert_eq!(&st.branches[2].params[..], opt.params());
    // Branch 1 advanced (its own test may have moved θ_1); θ moved only by the race.
    assert_eq!(r.race.as_ref().map(|x| x.leader), Some(2));

    // A branch other than the leader that passes its own test: θ_b becomes exactly what was
    // measured (θ plus its shifted candidate), and θ does not move (not counted as accepted).
    let mut opt = race_at(raced(8), 2, vec![leader.clone(), far.clone(), challenger.clone()], means.clone(), 0);
    let accepted_before = opt.state().accepted;
    let r = loop {
        let p = opt.ask().unwrap();
        let mut results = evaluate(&opt, &p, 0.3);
        let conf = p.confirmation && p.evals[0].seeds.len() == 4;
        if conf {
            results[1].returns.iter_mut().for_each(|x| *x += 100.0);
        }
        let r = opt.tell(&results).unwrap();
        if conf {
            assert_eq!(race_state(&opt.state()).branches[2].params, candidate_params(&leader, &p, &p.evals[1]));
        }
        if !r.round_pending {
            break r;
        }
    };
    let race = r.race.unwrap();
    assert!(race.branch == 2 && race.branch_accepted && !r.accepted, "{race:?}");
    assert_eq!(opt.params(), &leader[..]);
    assert_eq!(opt.state().accepted, accepted_before);

    // The same race, answered as a tie: no switch, θ stays.
    let mut opt = race_at(raced(8), 1, params.clone(), means.clone(), 0);
    let r = one_iteration(&mut opt, |_, res| res[1].returns = res[0].returns.clone());
    let race = r.race.unwrap();
    assert!(!race.switched && race.leader == 0);
    assert_eq!(opt.params(), &[0.0; 6][..]);
    // A failed side decides nothing.
    let mut opt = race_at(raced(8), 1, params.clone(), means.clone(), 0);
    let r = one_iteration(&mut opt, |_, res| res[1] = EvalResult::failed());
    assert!(!r.race.unwrap().switched && race_state(&opt.state()).leader == 0);

    // On track: with a target of 10 and 4,000 env steps of a 10,000 budget spent, the line is
    // 0.5 × 10 × 0.4 = 2. Branch 1 (mean 0) restarts from θ^0 (scratch) or from the leader's θ.
    for (restart, from) in [(RaceRestart::Scratch, vec![0.0; 6]), (RaceRestart::Incumbent, near.clone())] {
        let mut cfg = raced(8);
        cfg.race.on_track = 0.5;
        cfg.race.restart = restart;
        cfg.termination.target = Some(10.0);
        cfg.termination.max_env_steps = Some(10_000);
        let mut st = race_at(cfg, 1, params.clone(), means.clone(), 0).state();
        st.env_steps = 4_000;
        let mut opt = Hdca::restore(st).unwrap();
        // Branch 1's chain confirms (its mean is then measured again): make it stay below 2.
        let r = loop {
            let p = opt.ask().unwrap();
            let mut results = evaluate(&opt, &p, 0.3);
            if p.confirmation && p.evals[0].seeds.len() == 4 {
                results.iter_mut().for_each(|x| x.returns.iter_mut().for_each(|v| *v = 1.0));
            }
            let r = opt.tell(&results).unwrap();
            if !r.round_pending {
                break r;
            }
        };
        let race = r.race.unwrap();
        assert_eq!(race.restarted, vec![1], "{race:?}");
        let st = race_state(&opt.state());
        assert!(race.switched, "branch 2 takes over first, so the incumbent is θ_2");
        assert_eq!(st.branches[1].params, from);
        assert_eq!(st.branches[1].last_mean, None);
        assert!(st.branches[1].began > 4_000, "its age starts again at the restart");
        assert_eq!(st.restarts, 1);
        assert!(!race.restarted.contains(&st.leader), "the leader never restarts");
    }

    // Restarts are checked at races only: iteration 0 (no race due with every = 2) keeps a
    // branch far below the line.
    let mut cfg = raced(8);
    cfg.race.on_track = 0.5;
    cfg.termination.target = Some(10.0);
    cfg.termination.max_env_steps = Some(10_000);
    let mut st = race_at(cfg, 0, params.clone(), vec![Some(4.0), Some(-100.0), Some(-100.0)], 0).state();
    st.env_steps = 9_000;
    let mut opt = Hdca::restore(st).unwrap();
    let r = one_iteration(&mut opt, |_, _| {});
    assert_eq!(r.race.unwrap().restarted, Vec::<usize>::new());
    assert_eq!(race_state(&opt.state()).restarts, 0);

    // Bad settings are named.
    for (race, key) in [
        (RaceConfig { branches: 0, ..Default::default() }, "race.branches"),
        (RaceConfig { branches: 2, rollouts: 1, ..Default::default() }, "race.rollouts"),
        (RaceConfig { branches: 2, every: 0, ..Default::default() }, "race.every"),
        (RaceConfig { branches: 2, on_track: 0.5, ..Default::default() }, "race.on-track"),
    ] {
        let mut cfg = raced(1);
        cfg.race = race;
        cfg.termination.max_env_steps = None;
        let err = Hdca::new(cfg, vec![0.0; 6], None).unwrap_err().to_string();
        assert!(err.contains(key), "{err}");
    }
}

#[test]
fn ars_restarts_from_theta0_below_the_on_track_line_as_the_control_for_races() {
    let ars = |on_track: f64| {
        let mut cfg = config(Algorithm::Ars, 3);
        cfg.ars = ArsConfig { step_size: 0.05, noise: 0.05, directions: 4, top: 2, reward_shift: 0.0 };
        cfg.race = RaceConfig { on_track, every: 3, ..Default::default() };
        cfg.termination = Termination { max_iterations: Some(9), target: Some(9.9), max_env_steps: Some(2_000) };
        cfg
    };
    // Without restarts the state is what it always was.
    let plain = Hdca::new(ars(0.0), vec![0.0; 6], None).unwrap();
    assert_eq!(serde_json::to_value(&plain.state().method).unwrap(), serde_json::json!({"kind": "ars"}));
    // A line far above anything reachable: every check (iterations 2, 5, 8) restarts from θ^0.
    let theta0 = vec![0.2; 6];
    let mut opt = Hdca::new(ars(100.0), theta0.clone(), None).unwrap();
    let mut restarted_at = Vec::new();
    while let Ok(p) = opt.ask() {
        let r = opt.tell(&evaluate(&opt, &p, 0.3)).unwrap();
        assert!(r.accepted, "ARS steps every iteration");
        if r.race.as_ref().is_some_and(|x| x.restarted == [0]) {
            restarted_at.push(r.iteration);
            assert_eq!(opt.params(), &theta0[..], "a restart begins at θ^0 exactly");
        } else {
            assert_ne!(opt.params(), &theta0[..]);
        }
    }
    assert_eq!(restarted_at, [2, 5, 8]);
    let MethodState::Ars(st) = opt.state().method else { panic!("an ARS state") };
    assert_eq!((st.restarts, st.start), (3, theta0.clone()));
    // Resumed from any checkpoint, the same bytes; a low line never restarts.
    let mut part = Hdca::new(ars(100.0), theta0.clone(), None).unwrap();
    while part.iteration() < 4 {
        let p = part.ask().unwrap();
        part.tell(&evaluate(&part, &p, 0.3)).unwrap();
    }
    let mut resumed =
        Hdca::restore(serde_json::from_str(&serde_json::to_string(&part.state()).unwrap()).unwrap()).unwrap();
    run(&mut resumed, 0.3);
    assert_eq!(resumed.state(), opt.state());
    let mut low = Hdca::new(ars(1e-9), vec![0.0; 6], None).unwrap();
    run(&mut low, 0.3);
    let MethodState::Ars(st) = low.state().method else { panic!("an ARS state") };
    assert_eq!(st.restarts, 0);
    // The same rule's settings are checked by name.
    let mut bad = ars(0.5);
    bad.termination.max_env_steps = None;
    let err = Hdca::new(bad, vec![0.0; 6], None).unwrap_err().to_string();
    assert!(err.contains("race.on-track"), "{err}");
}

/// Run `cfg` up to its first confirmation round, answer it with `tamper` applied to the
/// results, and return the optimizer, that round and the iteration's report.
fn to_first_confirmation(cfg: HdcaConfig, tamper: impl Fn(&mut [EvalResult])) -> (Hdca, Proposal, IterationReport) {
    confirm_from(Hdca::new(cfg, vec![0.0; 6], None).unwrap(), tamper)
}

/// As [`to_first_confirmation`], from an optimizer already made.
fn confirm_from(mut opt: Hdca, tamper: impl Fn(&mut [EvalResult])) -> (Hdca, Proposal, IterationReport) {
    loop {
        let p = opt.ask().unwrap();
        let mut results = evaluate(&opt, &p, 0.3);
        if p.confirmation {
            tamper(&mut results);
            let r = opt.tell(&results).unwrap();
            return (opt, p, r);
        }
        opt.tell(&results).unwrap();
    }
}

#[test]
fn verification_runs_on_seeds_no_training_rollout_used() {
    let mut cfg = sequential(6);
    cfg.termination.target = Some(-1e9); // the screen passes at once
    let mut opt = Hdca::new(cfg, vec![0.0; 6], None).unwrap();
    let first = opt.ask().unwrap();
    let r = opt.tell(&evaluate(&opt, &first, 0.3)).unwrap();
    assert!(r.round_pending, "a passed screen asks for a verification");
    let verify = opt.ask().unwrap();
    let seeds: Vec<u64> = verify.evals.iter().flat_map(|e| e.seeds.clone()).collect();
    assert_eq!(seeds.len(), 12);
    assert!(verify.evals.iter().all(|e| e.index == 0 && e.deltas.is_empty()), "the current policy only");
    let steps_before = opt.state().env_steps;
    let r = opt.tell(&evaluate(&opt, &verify, 0.3)).unwrap();
    let v = r.verification.clone().expect("reported");
    assert_eq!(v.episodes, 12);
    assert!(v.passed);
    assert!(matches!(r.stop, Some(StopReason::TargetReached { verified: Some(_), .. })));
    assert_eq!(opt.state().env_steps, steps_before + 120, "verification steps count in the budget");
    assert_eq!(opt.verification_env_steps(), 120);

    // Every training rollout seed of a long run (all rounds) is disjoint from the verification's.
    let mut cfg = sequential(6);
    cfg.termination.target = None;
    let (proposals, _) = run_rounds(&mut Hdca::new(cfg, vec![0.0; 6], None).unwrap(), &|_, _, _| false);
    let training: std::collections::HashSet<u64> =
        proposals.iter().flat_map(|p| p.evals.iter().flat_map(|e| e.seeds.clone())).collect();
    assert!(seeds.iter().all(|s| !training.contains(s)));
}

#[test]
fn failed_verification_continues_the_iteration_and_is_rate_limited() {
    let mut cfg = sequential(7);
    cfg.termination.target = Some(-1e9);
    cfg.verify.interval = 4;
    let mut opt = Hdca::new(cfg, vec![0.0; 6], None).unwrap();
    let mut verified_at = Vec::new();
    for _ in 0..60 {
        let Ok(p) = opt.ask() else { break };
        let mut results = evaluate(&opt, &p, 0.3);
        if p.confirmation && p.evals.iter().all(|e| e.index == 0) {
            // Make every verification fail: its episodes score below the target.
            results.iter_mut().for_each(|r| r.returns.iter_mut().for_each(|x| *x = -2e9));
        }
        let r = opt.tell(&results).unwrap();
        if let Some(v) = &r.verification {
            assert!(!v.passed);
            verified_at.push(v.iteration);
        }
    }
    assert!(verified_at.len() >= 2, "{verified_at:?}");
    assert!(verified_at.windows(2).all(|w| w[1] - w[0] >= 4), "at most one check per 4 iterations: {verified_at:?}");
}

#[test]
fn the_verified_stop_can_screen_on_the_mean() {
    // The current policy's rollouts alternate 0 and 10: mean 5, mean − std below 0. Against a
    // target of 1 only the mean screen asks for a verification.
    let next_after_first = |screen| {
        let mut cfg = sequential(6);
        cfg.verify.screen = screen;
        cfg.termination.target = Some(1.0);
        let mut opt = Hdca::new(cfg, vec![0.0; 6], None).unwrap();
        let p = opt.ask().unwrap();
        let mut results = evaluate(&opt, &p, 0.3);
        let n = results[0].returns.len();
        results[0].returns = (0..n).map(|m| if m % 2 == 0 { 0.0 } else { 10.0 }).collect();
        opt.tell(&results).unwrap();
        opt.ask().unwrap()
    };
    let is_verification = |p: &Proposal| {
        p.evals.iter().all(|e| e.index == 0 && e.deltas.is_empty())
            && p.evals.iter().map(|e| e.seeds.len()).sum::<usize>() == 12
    };
    assert!(is_verification(&next_after_first(Screen::Mean)), "mean 5 >= 1: a verification");
    assert!(!is_verification(&next_after_first(Screen::MeanMinusStd)), "mean − std < 1: no verification");
    // Without verification episodes a mean alone would stop the run: refused.
    let mut cfg = sequential(6);
    cfg.verify = VerifyConfig { episodes: 0, screen: Screen::Mean, ..Default::default() };
    let err = Hdca::new(cfg, vec![0.0; 6], None).unwrap_err().to_string();
    assert!(err.contains("verify.screen"), "{err}");
}
