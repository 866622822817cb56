//! CMA-ES under the shared driver: it converges where the answer is known, its covariance learns
//! a rotated ill-conditioned problem that an isotropic search cannot, and it is deterministic and
//! resumes to the same bytes.

use hdca_core::{
    Algorithm, CmaesConfig, Covariance, EvalResult, Hdca, HdcaConfig, MethodState, Optimizer, OptimizerState, Proposal,
    Termination, candidate_params,
};

const D: usize = 8;

fn config(covariance: Covariance, seed: u64, iterations: u64) -> HdcaConfig {
    HdcaConfig {
        algorithm: Algorithm::Cmaes,
        seed,
        rollouts: 2,
        termination: Termination { max_iterations: Some(iterations), ..Default::default() },
        cmaes: CmaesConfig { sigma: 0.5, covariance, ..Default::default() },
        ..Default::default()
    }
}

/// f(θ) = −Σ_i κ^(i/(d−1))·(R(θ − θ*))_i², with R a fixed rotation mixing every coordinate and
/// κ the condition number (1: the sphere). Its maximum is 0 at θ* = (1, 2, ..., d).
fn objective(kappa: f64) -> impl Fn(&[f64]) -> f64 {
    // A rotation: the product of Givens rotations over every pair (i, j), at angles fixed here.
    let mut r = vec![vec![0.0; D]; D];
    (0..D).for_each(|i| r[i][i] = 1.0);
    for i in 0..D {
        for j in i + 1..D {
            let a = 0.3 + 0.1 * (i * D + j) as f64;
            let (c, s) = (a.cos(), a.sin());
            for row in r.iter_mut() {
                let (x, y) = (row[i], row[j]);
                row[i] = c * x - s * y;
                row[j] = s * x + c * y;
            }
        }
    }
    move |p: &[f64]| {
        -(0..D)
            .map(|i| {
                let z: f64 = (0..D).map(|k| r[i][k] * (p[k] - (k + 1) as f64)).sum();
                kappa.powf(i as f64 / (D - 1) as f64) * z * z
            })
            .sum::<f64>()
    }
}

fn evaluate(f: &dyn Fn(&[f64]) -> f64, params: &[f64], proposal: &Proposal) -> Vec<EvalResult> {
    let results = proposal.evals.iter().map(|req| {
        let v = f(&candidate_params(params, proposal, req));
        EvalResult { returns: vec![v; req.seeds.len()], steps: vec![1; req.seeds.len()], ..Default::default() }
    });
    results.collect()
}

/// Run `cfg` to its iteration limit on `f`, from θ = 0; the states after every iteration.
fn run(cfg: HdcaConfig, f: &dyn Fn(&[f64]) -> f64) -> (Hdca, Vec<OptimizerState>) {
    let mut opt = Hdca::new(cfg, vec![0.0; D], None).unwrap();
    let mut states = vec![];
    while let Ok(p) = opt.ask() {
        let r = opt.tell(&evaluate(f, opt.params(), &p)).unwrap();
        states.push(opt.state());
        if r.stop.is_some() {
            break;
        }
    }
    (opt, states)
}

fn sigma(st: &OptimizerState) -> f64 {
    match &st.method {
        MethodState::Cmaes(s) => s.sigma.unwrap(),
        other => panic!("a CMA-ES run holds a {} state", other.kind()),
    }
}

#[test]
fn cmaes_converges_on_a_quadratic_and_its_step_size_shrinks_with_the_distance() {
    let f = objective(1.0);
    let (opt, states) = run(config(Covariance::Full, 1, 300), &f);
    let end = f(opt.params());
    eprintln!(
        "sphere: f(0) = {:.1}, f after 300 iterations = {end:.3e}, σ = {:.3e}",
        f(&[0.0; D]),
        sigma(&states[299])
    );
    assert!(end > -1e-12, "f = {end}");
    assert!(sigma(&states[299]) < 1e-4 * sigma(&states[0]));
}

#[test]
fn the_full_covariance_learns_a_rotated_ellipsoid_that_the_diagonal_cannot() {
    let f = objective(1e4);
    let iterations = 400;
    let (full, _) = run(config(Covariance::Full, 2, iterations), &f);
    let (diagonal, _) = run(config(Covariance::Diagonal, 2, iterations), &f);
    let (f_full, f_diag) = (f(full.params()), f(diagonal.params()));
    eprintln!("rotated ellipsoid, condition 1e4, {iterations} iterations: full {f_full:.3e}, diagonal {f_diag:.3e}");
    assert!(f_full > -1e-10, "full covariance reached only {f_full}");
    assert!(f_full > 1e3 * f_diag, "full {f_full} vs diagonal {f_diag}: the covariance learned nothing");
}

#[test]
fn the_diagonal_variant_converges_on_an_axis_aligned_ellipsoid() {
    // Without rotation the diagonal is the right model: f = −Σ 10^(3i/(d−1)) (θ_i − θ*_i)².
    let f = |p: &[f64]| -> f64 {
        -(0..D).map(|i| 1e3f64.powf(i as f64 / (D - 1) as f64) * (p[i] - (i + 1) as f64).powi(2)).sum::<f64>()
    };
    let (opt, _) = run(config(Covariance::Diagonal, 3, 400), &f);
    let end = f(opt.params());
    eprintln!("axis-aligned ellipsoid, diagonal covariance: {end:.3e}");
    assert!(end > -1e-10, "f = {end}");
}

#[test]
fn cmaes_is_deterministic_and_resumes_to_the_same_bytes() {
    let f = objective(100.0);
    for covariance in [Covariance::Full, Covariance::Diagonal] {
        let cfg = config(covariance, 4, 40);
        let (whole, states) = run(cfg.clone(), &f);
        let (again, _) = run(cfg.clone(), &f);
        assert_eq!(whole.state(), again.state(), "{covariance:?}: two runs differ");
        // Restore from the JSON of iteration 17 (a checkpoint), between two decompositions or
        // not, and run to the end.
        for at in [5, 17, 23] {
            let json = serde_json::to_string(&states[at]).unwrap();
            let mut resumed = Hdca::restore(serde_json::from_str(&json).unwrap()).unwrap();
            while let Ok(p) = resumed.ask() {
                if resumed.tell(&evaluate(&f, resumed.params(), &p)).unwrap().stop.is_some() {
                    break;
                }
            }
            let bits = |o: &Hdca| o.params().iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&resumed), bits(&whole), "{covariance:?}: resumed at {at}");
            assert_eq!(resumed.state(), whole.state(), "{covariance:?}: resumed at {at}");
        }
    }
}

#[test]
fn candidates_are_full_block_deltas_of_the_default_population() {
    let mut opt = Hdca::new(config(Covariance::Full, 5, 3), vec![0.0; D], None).unwrap();
    let p = opt.ask().unwrap();
    let lambda = 4 + (3.0 * (D as f64).ln()) as usize;
    assert_eq!(p.evals.len(), 1 + lambda, "the current policy and λ candidates");
    assert_eq!(p.block, (0..D as u32).collect::<Vec<_>>());
    assert!(p.evals[0].deltas.is_empty());
    assert!(p.evals[1..].iter().all(|e| e.deltas.len() == D && e.noise.is_none() && e.seeds.len() == 1));
}

#[test]
fn a_failed_candidate_ranks_last_and_too_many_failures_make_no_update() {
    let f = objective(1.0);
    let mut opt = Hdca::new(config(Covariance::Full, 6, 5), vec![0.0; D], None).unwrap();
    let p = opt.ask().unwrap();
    // Every candidate fails: nothing to recombine, θ stays.
    let mut results = evaluate(&f, opt.params(), &p);
    results[1..].iter_mut().for_each(|r| *r = EvalResult::failed());
    let report = opt.tell(&results).unwrap();
    assert!(!report.accepted);
    assert_eq!(opt.params(), &[0.0; D]);
    // One failure among λ: it is never recombined, and the update goes on.
    let p = opt.ask().unwrap();
    let mut results = evaluate(&f, opt.params(), &p);
    results[1] = EvalResult::failed();
    assert!(opt.tell(&results).unwrap().accepted);
}

#[test]
fn bad_cmaes_settings_are_named() {
    let refused = |edit: &dyn Fn(&mut HdcaConfig), dim: usize| {
        let mut c = config(Covariance::Full, 1, 5);
        edit(&mut c);
        Hdca::new(c, vec![0.0; dim], None).unwrap_err().to_string()
    };
    assert!(refused(&|c| c.cmaes.sigma = 0.0, D).contains("cmaes.sigma"));
    assert!(refused(&|c| c.cmaes.sigma = f64::NAN, D).contains("cmaes.sigma"));
    assert!(refused(&|c| c.cmaes.population = 1, D).contains("cmaes.population"));
    assert!(refused(&|c| c.cmaes.rollouts = 0, D).contains("cmaes.rollouts"));
    let big = refused(&|_| {}, 2001);
    assert!(big.contains("cmaes.covariance") && big.contains("diagonal"), "{big}");
    let mut c = config(Covariance::Diagonal, 1, 5);
    c.cmaes.covariance = Covariance::Diagonal;
    assert!(Hdca::new(c, vec![0.0; 2001], None).is_ok(), "the diagonal has no such limit");
}
