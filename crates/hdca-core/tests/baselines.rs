//! The baselines (ARS, ES, GLD, CMA-ES) improve the synthetic quadratic, and stay reproducible.

use hdca_core::synthetic::NoisyQuadratic;
use hdca_core::{Algorithm, Hdca, HdcaConfig, Optimizer, Termination};

fn config(algorithm: Algorithm, seed: u64) -> HdcaConfig {
    let mut c = HdcaConfig {
        algorithm,
        search_range: 0.5,
        candidates: 16,
        block_size: 2,
        rollouts: 3,
        alpha: 0.05,
        seed,
        reevaluate_current: true,
        termination: Termination { max_iterations: Some(60), ..Default::default() },
        correction: Default::default(),
        common_random_numbers: false,
        confirm: false,
        ..Default::default()
    };
    c.ars.directions = 8;
    c.ars.top = 4;
    c.ars.noise = 0.05;
    c.ars.step_size = 0.05;
    c.gld.max_radius = 1.0;
    c.es.learning_rate = 0.03;
    c
}

fn run(algorithm: Algorithm, seed: u64) -> (f64, f64, Vec<u64>) {
    let task = NoisyQuadratic { optimum: vec![1.0; 8], noise: 0.05, shared: 0.5 };
    let mut opt = Hdca::new(config(algorithm, seed), vec![0.0; 8], None).unwrap();
    let start = task.value(opt.params());
    while let Ok(p) = opt.ask() {
        let r = opt.tell(&task.evaluate(opt.params(), &p)).unwrap();
        if r.stop.is_some() {
            break;
        }
    }
    (start, task.value(opt.params()), opt.params().iter().map(|x| x.to_bits()).collect())
}

#[test]
fn every_baseline_improves_the_quadratic_reproducibly() {
    for algo in [Algorithm::Ars, Algorithm::Es, Algorithm::Gld, Algorithm::Cmaes] {
        let (start, end, bits) = run(algo, 3);
        eprintln!("{algo}: f from {start:.3} to {end:.3}");
        assert!(end > start * 0.25, "{algo} went from {start} to {end}");
        assert_eq!(bits, run(algo, 3).2, "{algo} is not reproducible");
    }
}

/// One ARS update on a noise-free quadratic: how well its step points along the gradient, and
/// how long it is. The paper's LunarLander setting uses N = 5000 directions; whether our ARS
/// is right at that size is checked here, where the answer is known.
fn ars_step(directions: usize) -> (f64, f64) {
    let d = 16;
    let optimum: Vec<f64> = (0..d).map(|i| 1.0 + i as f64 / 4.0).collect();
    let task = NoisyQuadratic { optimum: optimum.clone(), noise: 0.0, shared: 0.0 };
    let mut c = config(Algorithm::Ars, 7);
    c.ars.directions = directions;
    c.ars.top = directions;
    c.ars.noise = 0.01;
    c.ars.step_size = 0.02;
    let theta = vec![0.0; d];
    let mut opt = Hdca::new(c, theta.clone(), None).unwrap();
    let p = opt.ask().unwrap();
    opt.tell(&task.evaluate(opt.params(), &p)).unwrap();
    let step: Vec<f64> = opt.params().iter().zip(&theta).map(|(a, b)| a - b).collect();
    let grad: Vec<f64> = optimum.iter().zip(&theta).map(|(o, t)| 2.0 * (o - t)).collect();
    let dot: f64 = step.iter().zip(&grad).map(|(s, g)| s * g).sum();
    let norm = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
    (dot / (norm(&step) * norm(&grad)), norm(&step))
}

#[test]
fn ars_with_many_directions_steps_along_the_gradient() {
    let (cos_8, _) = ars_step(8);
    let (cos_5000, len_5000) = ars_step(5000);
    eprintln!("cosine with the gradient: N = 8 {cos_8:.3}, N = 5000 {cos_5000:.4}; step length {len_5000:.4}");
    // E[cos] is about 1/sqrt(1 + d/N): 0.58 for N = 8, 0.998 for N = 5000 (d = 16).
    assert!(cos_5000 > 0.99, "N = 5000: cosine {cos_5000}");
    assert!(cos_8 < cos_5000);
    // Returns f(θ ± νδ) spread by about ν|∇f| around f(θ), so σ_R ≈ ν|∇f| and the step is about
    // 2α long whatever N and ν: more directions make ARS's step cleaner, not longer.
    assert!((len_5000 - 2.0 * 0.02).abs() < 0.004, "step length {len_5000}");
}
