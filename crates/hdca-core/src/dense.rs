//! Dense perturbations of every parameter, as the gradient-estimating baselines use them, and
//! the antithetic proposal ARS and ES share.
//!
//! Perturbations travel as (seed, scale) and are regenerated where they are applied
//! ([`dense_noise`]), never as dense vectors per job.

use serde::{Deserialize, Serialize};

use crate::draws::{Stream, derive, kind};
use crate::proposal::{EvalRequest, Proposal};
use crate::state::OptimizerState;

/// A dense perturbation: `scale · δ`, with δ regenerated from `seed`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct DenseNoise {
    /// Stream key of δ.
    pub seed: u64,
    /// Multiplier (negative for the antithetic half).
    pub scale: f64,
    /// δ uniform in the unit ball (GLD) instead of standard normal (ARS, ES).
    #[serde(default)]
    pub ball: bool,
}

/// The perturbation vector `scale · δ` of dimension `dim`.
pub fn dense_noise(noise: &DenseNoise, dim: usize) -> Vec<f64> {
    let mut rng = Stream::from_key(noise.seed);
    let mut v: Vec<f64> = (0..dim).map(|_| rng.normal()).collect();
    if noise.ball {
        // Uniform in the unit ball: a uniform direction times a radius distributed as U^(1/d).
        let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt().max(f64::MIN_POSITIVE);
        let radius = rng.unit().powf(1.0 / dim as f64);
        v.iter_mut().for_each(|x| *x *= radius / norm);
    }
    v.iter_mut().for_each(|x| *x *= noise.scale);
    v
}

/// The current policy's request of a dense-method iteration (M rollouts, for reporting and the
/// stop rule; the methods' updates do not use it).
pub(crate) fn current_request(st: &OptimizerState) -> EvalRequest {
    let (cfg, i) = (&st.config, st.iteration);
    let seeds = (0..cfg.rollouts as u64).map(|m| derive(cfg.seed, &[kind::ROLLOUT, i, 0, m])).collect();
    EvalRequest { index: 0, deltas: vec![], seeds, noise: None, block: vec![] }
}

/// Push a dense request; its index is its position.
pub(crate) fn push(evals: &mut Vec<EvalRequest>, noise: DenseNoise, seeds: Vec<u64>) {
    let index = evals.len() as u32;
    evals.push(EvalRequest { index, deltas: vec![], seeds, noise: Some(noise), block: vec![] });
}

/// `pairs` antithetic pairs θ ± scale·δ_k, one rollout each; both halves of a pair start from
/// the same initial state (otherwise the reset noise swamps the ±ν difference: Swimmer's zero
/// policy alone varies by ±5).
pub(crate) fn antithetic_proposal(st: &OptimizerState, pairs: usize, scale: f64) -> Proposal {
    let (cfg, i) = (&st.config, st.iteration);
    let mut evals = vec![current_request(st)];
    for k in 0..pairs as u64 {
        let key = derive(cfg.seed, &[kind::PERTURB, i, k]);
        let pair_seed = vec![derive(cfg.seed, &[kind::ROLLOUT, i, 2 * k + 1, 0])];
        push(&mut evals, DenseNoise { seed: key, scale, ball: false }, pair_seed.clone());
        push(&mut evals, DenseNoise { seed: key, scale: -scale, ball: false }, pair_seed);
    }
    Proposal { iteration: i, block: vec![], evals, confirmation: false }
}

/// The pairs whose two halves both ran (a failed evaluation drops its whole pair: never used),
/// with the returns r⁺ and r⁻ of each, less `shift` per step.
pub(crate) struct Pairs {
    /// Pair numbers k (request 1 + 2k is θ + δ_k, request 2 + 2k is θ − δ_k).
    pub ok: Vec<usize>,
    /// r⁺ per pair in `ok`.
    pub plus: Vec<f64>,
    /// r⁻ per pair in `ok`.
    pub minus: Vec<f64>,
}

pub(crate) fn complete_pairs(results: &[crate::proposal::EvalResult], shift: f64) -> Pairs {
    let pairs = (results.len() - 1) / 2;
    let ok: Vec<usize> = (0..pairs).filter(|&k| !results[1 + 2 * k].failed && !results[2 + 2 * k].failed).collect();
    let shifted = |r: &crate::proposal::EvalResult| r.returns[0] - shift * r.steps[0] as f64;
    let plus = ok.iter().map(|&k| shifted(&results[1 + 2 * k])).collect();
    let minus = ok.iter().map(|&k| shifted(&results[2 + 2 * k])).collect();
    Pairs { ok, plus, minus }
}

pub(crate) fn mean(xs: &[f64]) -> f64 {
    xs.iter().sum::<f64>() / xs.len() as f64
}
