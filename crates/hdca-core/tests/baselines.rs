//! The baselines (ARS, ES, GLD) improve the synthetic quadratic, and stay reproducible.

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
    for algo in [Algorithm::Ars, Algorithm::Es, Algorithm::Gld] {
        let (start, end, bits) = run(algo, 3);
        eprintln!("{algo}: f from {start:.3} to {end:.3}");
        assert!(end > start * 0.25, "{algo} went from {start} to {end}");
        assert_eq!(bits, run(algo, 3).2, "{algo} is not reproducible");
    }
}
