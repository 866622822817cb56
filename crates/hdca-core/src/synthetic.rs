//! A cheap synthetic task with a known optimum and tunable noise, for statistical tests of the
//! optimizers (false-acceptance rates) that would be far too slow on MuJoCo.
//!
//! The return of a rollout of θ from seed `s` is `f(θ) + σ·(√ρ·z(s) + √(1−ρ)·z(s, θ))`, with
//! `f(θ) = −Σ(θ − θ*)²` and standard normal draws `z`: a fraction ρ of the noise variance is
//! shared by every policy rolled out from the same seed, as it is (partly) for a simulator whose
//! reset noise comes from the seed. That is what common random numbers exploit.

use crate::draws::{Stream, mix64};
use crate::{EvalResult, Proposal, candidate_params};

/// The synthetic objective.
#[derive(Clone, Debug)]
pub struct NoisyQuadratic {
    /// θ*, where f is maximal (f(θ*) = 0).
    pub optimum: Vec<f64>,
    /// σ: the standard deviation of a rollout's return.
    pub noise: f64,
    /// ρ: the fraction of noise variance common to all policies under one seed.
    pub shared: f64,
}

impl NoisyQuadratic {
    /// True expected return f(θ).
    pub fn value(&self, params: &[f64]) -> f64 {
        -params.iter().zip(&self.optimum).map(|(p, o)| (p - o) * (p - o)).sum::<f64>()
    }

    /// One rollout's return.
    pub fn rollout(&self, params: &[f64], seed: u64) -> f64 {
        let own = params.iter().fold(seed ^ 0x5EED, |h, p| mix64(h ^ p.to_bits()));
        let common = Stream::from_key(seed).normal();
        let private = Stream::from_key(own).normal();
        self.value(params) + self.noise * (self.shared.sqrt() * common + (1.0 - self.shared).sqrt() * private)
    }

    /// Results for every request of `proposal` around base parameters `params`.
    pub fn evaluate(&self, params: &[f64], proposal: &Proposal) -> Vec<EvalResult> {
        proposal
            .evals
            .iter()
            .map(|req| {
                let p = candidate_params(params, proposal, req);
                EvalResult {
                    returns: req.seeds.iter().map(|&s| self.rollout(&p, s)).collect(),
                    steps: vec![1; req.seeds.len()],
                    ..Default::default()
                }
            })
            .collect()
    }
}
