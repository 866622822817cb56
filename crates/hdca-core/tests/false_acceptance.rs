//! How often each HDCA variant accepts a candidate that is truly worse than the current policy,
//! on the synthetic task started at its optimum (where every candidate is worse), over many
//! seeded single iterations. The paper's uncorrected test with n = 20 candidates accepts far more
//! often than α; the corrected variants must stay at or below α.

use hdca_core::synthetic::NoisyQuadratic;
use hdca_core::{
    Algorithm, ArsConfig, ChainConfig, CmaesConfig, Correction, Evaluation, Generator, Geometry, Hdca, HdcaConfig,
    MethodState, Optimizer, ScreenConfig, Termination,
};

const TRIALS: u64 = 3000;
const ALPHA: f64 = 0.05;

fn config(seed: u64, correction: Correction, crn: bool, confirm: bool) -> HdcaConfig {
    HdcaConfig {
        algorithm: Algorithm::Hdca,
        // Tiny perturbations: candidates are worse, but by far less than the noise — the
        // hardest case for a test, right at the edge of its null hypothesis.
        search_range: 1e-3,
        candidates: 20,
        block_size: 2,
        rollouts: 5,
        alpha: ALPHA,
        seed,
        reevaluate_current: true,
        termination: Termination { max_iterations: Some(1), ..Default::default() },
        correction,
        common_random_numbers: crn,
        confirm,
        ..Default::default()
    }
}

/// Fraction of trials whose single iteration accepted a truly worse candidate.
fn false_acceptance_rate(correction: Correction, crn: bool, confirm: bool) -> f64 {
    rate_of(TRIALS, |seed| config(seed, correction, crn, confirm))
}

/// The screen-confirm mode with n candidates and the geometry a default config would use.
fn screen_config(seed: u64, n: usize) -> HdcaConfig {
    HdcaConfig {
        candidates: n,
        evaluation: Evaluation::ScreenConfirm,
        screen: ScreenConfig { rollouts: 2, rounds: 3, confirm_rollouts: 4 },
        geometry: Geometry { radii: vec![0.5, 1.0, 2.0], block_per_candidate: true, ..Default::default() },
        ..config(seed, Correction::None, false, false)
    }
}

fn rate_of(trials: u64, config: impl Fn(u64) -> HdcaConfig) -> f64 {
    let task = NoisyQuadratic { optimum: vec![0.5; 6], noise: 1.0, shared: 0.7 };
    let mut false_accepts = 0u64;
    for seed in 0..trials {
        let mut opt = Hdca::new(config(seed), task.optimum.clone(), None).unwrap();
        let before = task.value(opt.params());
        loop {
            let p = opt.ask().unwrap();
            let results = task.evaluate(opt.params(), &p);
            let r = opt.tell(&results).unwrap();
            if !r.round_pending {
                if r.accepted && task.value(opt.params()) < before {
                    false_accepts += 1;
                }
                break;
            }
        }
    }
    false_accepts as f64 / trials as f64
}

/// In how many of `trials` single iterations from θ = 0 (away from the optimum, where candidates
/// can really improve f) a candidate was accepted and f rose.
fn improvements(trials: u64, cfg: &dyn Fn(u64) -> HdcaConfig) -> u64 {
    let task = NoisyQuadratic { optimum: vec![0.5; 6], noise: 0.3, shared: 0.7 };
    (0..trials)
        .map(|seed| {
            let mut opt = Hdca::new(cfg(seed), vec![0.0; 6], None).unwrap();
            let before = task.value(opt.params());
            loop {
                let p = opt.ask().unwrap();
                let r = opt.tell(&task.evaluate(opt.params(), &p)).unwrap();
                if !r.round_pending {
                    return (r.accepted && task.value(opt.params()) > before) as u64;
                }
            }
        })
        .sum()
}

/// α plus three binomial standard errors: a correct test exceeds this by chance ~0.1% of the time.
fn bound() -> f64 {
    bound_for(TRIALS)
}

fn bound_for(trials: u64) -> f64 {
    ALPHA + 3.0 * (ALPHA * (1.0 - ALPHA) / trials as f64).sqrt()
}

#[test]
fn screen_confirm_keeps_false_acceptance_at_or_below_alpha_with_20_candidates() {
    let rate = rate_of(TRIALS, |seed| screen_config(seed, 20));
    eprintln!("screen-confirm, n = 20: false-acceptance rate {rate:.4}");
    assert!(rate <= bound(), "rate {rate} > {}", bound());
}

#[test]
fn screen_confirm_keeps_false_acceptance_at_or_below_alpha_with_5000_candidates() {
    // The screen picks the luckiest of 5000; only the fresh confirmation decides.
    let trials = 1000;
    let rate = rate_of(trials, |seed| screen_config(seed, 5000));
    eprintln!("screen-confirm, n = 5000: false-acceptance rate {rate:.4}");
    assert!(rate <= bound_for(trials), "rate {rate} > {}", bound_for(trials));
}

#[test]
fn screen_confirm_has_power_when_some_candidates_are_better() {
    // Away from the optimum, with candidates that really improve f, the mode must accept most
    // iterations; the paper's fixed test with Bonferroni (also ≤ α) is the comparison.
    let accepted = |cfg: &dyn Fn(u64) -> HdcaConfig| improvements(400, cfg);
    let wide = |mut c: HdcaConfig| {
        c.search_range = 0.3;
        c
    };
    let screen = accepted(&|s| wide(screen_config(s, 20)));
    let fixed = accepted(&|s| wide(config(s, Correction::Bonferroni, false, false)));
    eprintln!("true improvements accepted in 400 iterations: screen-confirm {screen}, fixed + Bonferroni {fixed}");
    assert!(screen >= 240, "screen-confirm accepted a true improvement in only {screen} of 400 iterations");
    assert!(screen > fixed, "screen-confirm {screen} vs fixed + Bonferroni {fixed}");
}

/// The chain-confirm mode: 4 ARS steps of 4 pairs, each step of length about `step`.
fn chain_config(seed: u64, step: f64) -> HdcaConfig {
    HdcaConfig {
        evaluation: Evaluation::ChainConfirm,
        screen: ScreenConfig { confirm_rollouts: 4, ..Default::default() },
        chain: ChainConfig { steps: 4, ..Default::default() },
        ars: ArsConfig { step_size: step, noise: step, directions: 4, top: 2, reward_shift: 0.0 },
        ..config(seed, Correction::None, false, false)
    }
}

#[test]
fn chain_confirm_keeps_false_acceptance_at_or_below_alpha() {
    // From the optimum every chain ends somewhere worse; only the fresh confirmation decides.
    let rate = rate_of(TRIALS, |seed| chain_config(seed, 1e-3));
    eprintln!("chain-confirm: false-acceptance rate {rate:.4}");
    assert!(rate <= bound(), "rate {rate} > {}", bound());
}

#[test]
fn chain_confirm_has_power_away_from_the_optimum() {
    let improved = improvements(400, &|seed| chain_config(seed, 0.05));
    eprintln!("chain-confirm: true improvements accepted in {improved} of 400 iterations");
    assert!(improved >= 240, "chain-confirm accepted a true improvement in only {improved} of 400 iterations");
}

/// The chain-confirm mode with CMA-ES generations (λ = 9 for d = 6), σ₀ = `sigma`.
fn cma_chain_config(seed: u64, sigma: f64) -> HdcaConfig {
    let c = chain_config(seed, sigma);
    HdcaConfig {
        chain: ChainConfig { generator: Generator::Cmaes, ..c.chain },
        cmaes: CmaesConfig { sigma, ..Default::default() },
        ..c
    }
}

#[test]
fn a_cmaes_chain_keeps_false_acceptance_at_or_below_alpha_and_has_power() {
    // The generator changes how the candidate is built, not the data that decide it.
    let rate = rate_of(TRIALS, |seed| cma_chain_config(seed, 1e-3));
    eprintln!("chain-confirm with CMA-ES generations: false-acceptance rate {rate:.4}");
    assert!(rate <= bound(), "rate {rate} > {}", bound());
    // Away from the optimum, σ₀ = 0.15: CMA-ES's mean moves by about σ·|y_w| per generation
    // (ranked on one noisy rollout each), so with 0.05 the chain's 4 generations gain too little
    // for 4 paired rollouts to show (135 of 400).
    let improved = improvements(400, &|seed| cma_chain_config(seed, 0.15));
    eprintln!("chain-confirm with CMA-ES generations: true improvements accepted in {improved} of 400 iterations");
    assert!(improved >= 240, "accepted a true improvement in only {improved} of 400 iterations");
}

#[test]
fn uncorrected_hdca_accepts_worse_candidates_far_more_often_than_alpha() {
    let rate = false_acceptance_rate(Correction::None, false, false);
    eprintln!("uncorrected: false-acceptance rate {rate:.4}");
    assert!(rate > 3.0 * ALPHA, "rate {rate}: the multiple-comparison problem should show");
}

#[test]
fn bonferroni_keeps_false_acceptance_at_or_below_alpha() {
    let rate = false_acceptance_rate(Correction::Bonferroni, false, false);
    eprintln!("bonferroni: false-acceptance rate {rate:.4}");
    assert!(rate <= bound(), "rate {rate} > {}", bound());
}

#[test]
fn confirmation_keeps_false_acceptance_at_or_below_alpha() {
    let rate = false_acceptance_rate(Correction::None, false, true);
    eprintln!("confirmation: false-acceptance rate {rate:.4}");
    assert!(rate <= bound(), "rate {rate} > {}", bound());
}

#[test]
fn paired_common_random_numbers_with_bonferroni_keep_it_at_or_below_alpha() {
    let rate = false_acceptance_rate(Correction::Bonferroni, true, false);
    eprintln!("crn + paired + bonferroni: false-acceptance rate {rate:.4}");
    assert!(rate <= bound(), "rate {rate} > {}", bound());
}

#[test]
fn common_random_numbers_find_real_improvements_more_often() {
    // Away from the optimum the paired test should detect true improvements at least as often.
    let task = NoisyQuadratic { optimum: vec![0.5; 6], noise: 1.0, shared: 0.9 };
    let accepted = |crn: bool| -> u64 {
        (0..400)
            .map(|seed| {
                let mut cfg = config(seed, Correction::Bonferroni, crn, false);
                cfg.search_range = 0.3;
                let mut opt = Hdca::new(cfg, vec![0.0; 6], None).unwrap();
                let p = opt.ask().unwrap();
                let results = task.evaluate(opt.params(), &p);
                opt.tell(&results).unwrap().accepted as u64
            })
            .sum()
    };
    let (plain, crn) = (accepted(false), accepted(true));
    eprintln!("true improvements accepted in 400 iterations: independent seeds {plain}, CRN {crn}");
    assert!(crn > plain, "CRN {crn} vs independent {plain}");
}

#[test]
fn chain_carry_keeps_false_acceptance_at_or_below_alpha_across_iterations() {
    // With `chain.carry` a rejected chain goes on in the next iteration, so a candidate
    // is built from earlier iterations' data too (and with `chain.shrink`, its step size
    // as well). Each confirmation's seeds are still fresh, so every decision taken at the
    // optimum (until the first acceptance moves θ off it) accepts a worse candidate with
    // probability at most α. `chain.carry-worse` carries the chains that tested worse
    // as well, which are the most likely to be far from θ; `chain.reset-after` restarts such a
    // chain from θ after k worse verdicts in a row, so candidates also depend on the verdicts.
    // A CMA-ES chain carries its σ and covariance too, learned from every earlier generation.
    let task = NoisyQuadratic { optimum: vec![0.5; 6], noise: 1.0, shared: 0.7 };
    for (shrink, carry_worse, reset_after, generator) in [
        (1.0, false, 0, Generator::Ars),
        (0.7, false, 0, Generator::Ars),
        (1.0, true, 0, Generator::Ars),
        (1.0, true, 2, Generator::Ars),
        (1.0, true, 0, Generator::Cmaes),
    ] {
        let (mut decisions, mut false_accepts, mut carried, mut shrunk, mut streaks) = (0u64, 0u64, 0u64, 0u64, 0u64);
        for seed in 0..1000 {
            let mut cfg = match generator {
                Generator::Ars => chain_config(seed, 1e-3),
                Generator::Cmaes => cma_chain_config(seed, 1e-3),
            };
            cfg.chain.carry = true;
            cfg.chain.shrink = shrink;
            cfg.chain.carry_worse = carry_worse;
            cfg.chain.reset_after = reset_after;
            cfg.termination.max_iterations = Some(3);
            let mut opt = Hdca::new(cfg, task.optimum.clone(), None).unwrap();
            while let Ok(p) = opt.ask() {
                let decided = p.confirmation;
                let MethodState::ChainConfirm(chain) = opt.state().method else { unreachable!("a chain-confirm run") };
                carried += (decided && chain.offset.is_some()) as u64;
                shrunk += (decided && chain.scale.is_some_and(|s| s < 1.0)) as u64;
                streaks += (decided && chain.worse_streak > 0) as u64;
                let r = opt.tell(&task.evaluate(opt.params(), &p)).unwrap();
                if decided {
                    decisions += 1;
                    if r.accepted {
                        false_accepts += (task.value(opt.params()) < task.value(&task.optimum)) as u64;
                        break; // θ has left the optimum: later candidates may really be better
                    }
                }
            }
        }
        let rate = false_accepts as f64 / decisions as f64;
        eprintln!(
            "chain-carry, {generator:?} chains, shrink {shrink}, carry-worse {carry_worse}, reset-after {reset_after}: \
             false-acceptance rate \
             {rate:.4} over {decisions} decisions ({carried} on carried chains, {shrunk} with a shortened step, {streaks} \
             after a worse verdict in a row)"
        );
        assert!(carried > decisions / 3, "the test should exercise carried chains: {carried} of {decisions}");
        if shrink < 1.0 {
            assert!(shrunk > decisions / 50, "the test should exercise shortened steps: {shrunk} of {decisions}");
        }
        if reset_after > 0 {
            assert!(streaks > decisions / 50, "the test should exercise worse streaks: {streaks} of {decisions}");
        }
        assert!(
            rate <= bound_for(decisions),
            "shrink {shrink}, carry-worse {carry_worse}: rate {rate} > {}",
            bound_for(decisions)
        );
    }
}

/// A race of `cfg` (two branches, a race every iteration) at iteration 1, which advances branch
/// 1 and then races it against the leader 0: the leader at `leader`, branch 1 at `challenger`,
/// measured best so that it is the one to challenge.
fn race_trial(seed: u64, leader: &[f64], challenger: &[f64]) -> Hdca {
    let mut cfg = chain_config(seed, 1e-3);
    cfg.chain.carry = true;
    cfg.race = hdca_core::RaceConfig { branches: 2, every: 1, rollouts: 6, ..Default::default() };
    let mut st = Hdca::new(cfg, leader.to_vec(), None).unwrap().state();
    st.iteration = 1;
    let MethodState::Race(r) = &mut st.method else { unreachable!("a race") };
    r.start = leader.to_vec();
    r.branches = [(leader, None), (challenger, Some(1e9))]
        .into_iter()
        .map(|(p, m)| hdca_core::BranchState { params: p.to_vec(), chain: Default::default(), last_mean: m, began: 0 })
        .collect();
    Hdca::restore(st).unwrap()
}

#[test]
fn a_race_moves_theta_to_a_challenger_that_is_not_better_at_most_alpha_of_the_time() {
    // The leader sits at the optimum and the challenger just off it (worse by far less than the
    // noise, the edge of the null), chosen from earlier data; the race's seeds are fresh. A
    // switch is a false acceptance. (The challenger's own chain runs first and may move it, by
    // its own test, but never to the optimum.)
    let task = NoisyQuadratic { optimum: vec![0.5; 6], noise: 1.0, shared: 0.7 };
    let off: Vec<f64> = task.optimum.iter().map(|x| x + 1e-3).collect();
    let (mut races, mut switches) = (0u64, 0u64);
    for seed in 0..TRIALS {
        let mut opt = race_trial(seed, &task.optimum, &off);
        loop {
            let p = opt.ask().unwrap();
            let r = opt.tell(&task.evaluate(opt.params(), &p)).unwrap();
            if !r.round_pending {
                let race = r.race.expect("a race report");
                races += race.challenger.is_some() as u64;
                if race.switched {
                    assert!(task.value(opt.params()) < task.value(&task.optimum));
                    switches += 1;
                }
                break;
            }
        }
    }
    let rate = switches as f64 / races as f64;
    eprintln!("race: false switches {rate:.4} over {races} races");
    assert_eq!(races, TRIALS, "every trial should race");
    assert!(rate <= bound_for(races), "rate {rate} > {}", bound_for(races));
}

#[test]
fn a_race_moves_theta_to_a_better_challenger_most_of_the_time() {
    let task = NoisyQuadratic { optimum: vec![0.5; 6], noise: 1.0, shared: 0.7 };
    let behind = vec![0.0; 6]; // f = −1.5, the challenger at the optimum f = 0
    let switched: u64 = (0..400)
        .map(|seed| {
            let mut opt = race_trial(seed, &behind, &task.optimum);
            loop {
                let p = opt.ask().unwrap();
                let r = opt.tell(&task.evaluate(opt.params(), &p)).unwrap();
                if !r.round_pending {
                    return r.race.is_some_and(|x| x.switched) as u64;
                }
            }
        })
        .sum();
    eprintln!("race: a better challenger took over in {switched} of 400 races");
    assert!(switched >= 300, "only {switched} of 400");
}
