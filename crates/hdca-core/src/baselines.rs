//! The methods HDCA is compared with, as optimizers of the same two-step interface, so they run
//! on the same farm under the same budget:
//!
//! - **ARS** (Mania et al. 2018), V1 and V2-t: N antithetic Gaussian directions θ ± ν·δ_k (one
//!   rollout each, both halves of a pair from the same initial state), the top b directions by max(r⁺, r⁻), step α/(b·σ_R)·Σ(r⁺ − r⁻)·δ_k with σ_R the
//!   standard deviation of the 2b returns used, and an optional per-step reward shift (returns
//!   minus shift × steps). V2 is ARS with the policy's observation normalisation, whose
//!   statistics come from training rollouts only.
//! - **ES** (Salimans et al. 2017): P antithetic pairs θ ± σ·ε_k (paired initial states), centred ranks of all 2P
//!   returns, gradient Σ(c⁺_k − c⁻_k)·ε_k / (P·σ) minus weight decay, and an Adam step.
//! - **GLD** (Golovin et al. 2019): gradientless descent with ball sampling. Candidate j is a
//!   uniform point in the ball of radius R·2^−((j−1) mod K) around θ; θ moves to the best candidate
//!   if its mean return beats the current policy's.
//!
//! Perturbations travel as (seed, scale) and are regenerated where they are applied
//! ([`dense_noise`]), never as dense vectors per job.

use serde::{Deserialize, Serialize};

use crate::draws::{Stream, derive, kind};
use crate::optimizer::{Algorithm, EvalRequest, EvalResult, IterationReport, OptimizerState, Proposal};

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

/// Hyperparameters of the baselines (ignored by HDCA and ABCA).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct BaselineConfig {
    /// ARS step size α.
    pub ars_step_size: f64,
    /// ARS exploration noise ν.
    pub ars_noise: f64,
    /// ARS directions per iteration N.
    pub ars_directions: usize,
    /// ARS top directions b (b = N is V1/V2 without "-t").
    pub ars_top: usize,
    /// ARS reward shift per step (1 for Hopper, removing the survival bonus).
    pub ars_reward_shift: f64,
    /// ES noise σ.
    pub es_sigma: f64,
    /// ES antithetic pairs per iteration P.
    pub es_pairs: usize,
    /// ES Adam learning rate.
    pub es_learning_rate: f64,
    /// ES L2 weight decay coefficient.
    pub es_weight_decay: f64,
    /// GLD largest ball radius R.
    pub gld_max_radius: f64,
    /// GLD number of radii K (R, R/2, ..., R/2^(K−1)).
    pub gld_radii: usize,
}

impl Default for BaselineConfig {
    fn default() -> Self {
        Self {
            ars_step_size: 0.02,
            ars_noise: 0.03,
            ars_directions: 8,
            ars_top: 4,
            ars_reward_shift: 0.0,
            es_sigma: 0.02,
            es_pairs: 16,
            es_learning_rate: 0.01,
            es_weight_decay: 0.005,
            gld_max_radius: 1.0,
            gld_radii: 5,
        }
    }
}

/// Adam moments of ES.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AdamState {
    /// First moment.
    pub m: Vec<f64>,
    /// Second moment.
    pub v: Vec<f64>,
    /// Steps taken.
    pub t: u64,
}

fn one_seed(seed: u64, i: u64, j: u64) -> Vec<u64> {
    vec![derive(seed, &[kind::ROLLOUT, i, j, 0])]
}

/// The evaluations of a baseline iteration: the current policy (M rollouts, for reporting and
/// the target), then the method's perturbations.
pub(crate) fn propose(st: &OptimizerState) -> Proposal {
    let cfg = &st.config;
    let b = &cfg.baseline;
    let i = st.iteration;
    let current_seeds = (0..cfg.rollouts as u64).map(|m| derive(cfg.seed, &[kind::ROLLOUT, i, 0, m])).collect();
    let mut evals = vec![EvalRequest { index: 0, deltas: vec![], seeds: current_seeds, noise: None }];
    let mut push = |noise: DenseNoise, seeds: Vec<u64>| {
        let index = evals.len() as u32;
        evals.push(EvalRequest { index, deltas: vec![], seeds, noise: Some(noise) });
    };
    match cfg.algorithm {
        Algorithm::Ars | Algorithm::Es => {
            let (pairs, scale) = if cfg.algorithm == Algorithm::Ars {
                (b.ars_directions, b.ars_noise)
            } else {
                (b.es_pairs, b.es_sigma)
            };
            for k in 0..pairs as u64 {
                let key = derive(cfg.seed, &[kind::PERTURB, i, k]);
                // Both halves of a pair start from the same initial state: otherwise the reset
                // noise swamps the ±ν difference (Swimmer's zero policy alone varies by ±5).
                let pair_seed = one_seed(cfg.seed, i, 2 * k + 1);
                push(DenseNoise { seed: key, scale, ball: false }, pair_seed.clone());
                push(DenseNoise { seed: key, scale: -scale, ball: false }, pair_seed);
            }
        }
        Algorithm::Gld => {
            for j in 1..=cfg.candidates as u64 {
                let radius = b.gld_max_radius * 0.5f64.powi(((j - 1) % b.gld_radii.max(1) as u64) as i32);
                let key = derive(cfg.seed, &[kind::PERTURB, i, j]);
                let seeds = (0..cfg.rollouts as u64).map(|m| derive(cfg.seed, &[kind::ROLLOUT, i, j, m])).collect();
                push(DenseNoise { seed: key, scale: radius, ball: true }, seeds);
            }
        }
        Algorithm::Hdca | Algorithm::Abca => unreachable!("not a baseline"),
    }
    Proposal { iteration: i, block: vec![], evals, confirmation: false }
}

fn mean(xs: &[f64]) -> f64 {
    xs.iter().sum::<f64>() / xs.len() as f64
}

/// Apply a baseline's update from this iteration's results (request 0 is the current policy).
pub(crate) fn update(
    st: &mut OptimizerState,
    proposal: &Proposal,
    results: &[EvalResult],
    report: &mut IterationReport,
) {
    let cfg = st.config.clone();
    let b = &cfg.baseline;
    let d = st.params.len();
    let noise = |k: usize| dense_noise(&proposal.evals[k].noise.expect("baseline requests carry noise"), d);
    match cfg.algorithm {
        Algorithm::Ars | Algorithm::Es => {
            let pairs = (proposal.evals.len() - 1) / 2;
            // A failed evaluation drops its whole pair (documented rule: never used, never accepted).
            let ok: Vec<usize> =
                (0..pairs).filter(|&k| !results[1 + 2 * k].failed && !results[2 + 2 * k].failed).collect();
            if ok.is_empty() {
                return;
            }
            let shifted = |r: &EvalResult| r.returns[0] - b.ars_reward_shift * r.steps[0] as f64;
            let rp: Vec<f64> = ok.iter().map(|&k| shifted(&results[1 + 2 * k])).collect();
            let rm: Vec<f64> = ok.iter().map(|&k| shifted(&results[2 + 2 * k])).collect();
            let mut step = vec![0.0; d];
            if cfg.algorithm == Algorithm::Ars {
                // Top b directions by max(r+, r-); ties keep the lower index.
                let mut order: Vec<usize> = (0..ok.len()).collect();
                order.sort_by(|&x, &y| rp[y].max(rm[y]).partial_cmp(&rp[x].max(rm[x])).unwrap().then(x.cmp(&y)));
                order.truncate(b.ars_top.clamp(1, ok.len()));
                let used: Vec<f64> = order.iter().flat_map(|&x| [rp[x], rm[x]]).collect();
                let mu = mean(&used);
                let sigma_r = (used.iter().map(|r| (r - mu) * (r - mu)).sum::<f64>() / used.len() as f64).sqrt();
                let sigma_r = if sigma_r > 0.0 { sigma_r } else { 1.0 };
                for &x in &order {
                    let delta = noise(1 + 2 * ok[x]);
                    // noise() already carries ν; ARS's update uses the unit direction δ.
                    let w = (rp[x] - rm[x]) / b.ars_noise;
                    step.iter_mut().zip(&delta).for_each(|(s, dv)| *s += w * dv);
                }
                let lr = b.ars_step_size / (order.len() as f64 * sigma_r);
                st.params.iter_mut().zip(&step).for_each(|(p, s)| *p += lr * s);
            } else {
                // Centred ranks over all 2P returns, in [-0.5, 0.5].
                let all: Vec<f64> = rp.iter().chain(&rm).copied().collect();
                let mut idx: Vec<usize> = (0..all.len()).collect();
                idx.sort_by(|&x, &y| all[x].partial_cmp(&all[y]).unwrap().then(x.cmp(&y)));
                let mut rank = vec![0.0; all.len()];
                let denom = (all.len() - 1).max(1) as f64;
                for (r, &x) in idx.iter().enumerate() {
                    rank[x] = r as f64 / denom - 0.5;
                }
                let n = ok.len();
                for (x, &k) in ok.iter().enumerate() {
                    let eps = noise(1 + 2 * k);
                    let w = (rank[x] - rank[n + x]) / b.es_sigma; // eps carries sigma: unit ε = eps / σ
                    step.iter_mut().zip(&eps).for_each(|(s, e)| *s += w * e / b.es_sigma);
                }
                let g: Vec<f64> =
                    step.iter().zip(&st.params).map(|(s, p)| s / n as f64 - b.es_weight_decay * p).collect();
                let adam = st.adam.get_or_insert_with(|| AdamState { m: vec![0.0; d], v: vec![0.0; d], t: 0 });
                let (b1, b2) = (0.9f64, 0.999f64);
                adam.t += 1;
                let lr = b.es_learning_rate * (1.0 - b2.powi(adam.t as i32)).sqrt() / (1.0 - b1.powi(adam.t as i32));
                for (((p, m), v), gk) in st.params.iter_mut().zip(&mut adam.m).zip(&mut adam.v).zip(&g) {
                    *m = b1 * *m + (1.0 - b1) * gk;
                    *v = b2 * *v + (1.0 - b2) * gk * gk;
                    *p += lr * *m / (v.sqrt() + 1e-8);
                }
            }
            report.accepted = true;
            st.accepted += 1;
        }
        Algorithm::Gld => {
            let best = (1..results.len()).filter(|&k| !results[k].failed).map(|k| (k, mean(&results[k].returns))).fold(
                None::<(usize, f64)>,
                |acc, (k, m)| match acc {
                    Some((_, bm)) if bm >= m => acc,
                    _ => Some((k, m)),
                },
            );
            if let Some((k, m)) = best {
                report.best_candidate = Some(proposal.evals[k].index);
                report.best_mean = m;
                report.best_margin = m - report.current.mean;
                if m > report.current.mean {
                    let delta = noise(k);
                    st.params.iter_mut().zip(&delta).for_each(|(p, dv)| *p += dv);
                    report.accepted = true;
                    st.accepted += 1;
                }
            }
        }
        Algorithm::Hdca | Algorithm::Abca => unreachable!("not a baseline"),
    }
}
