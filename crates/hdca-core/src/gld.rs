//! Gradientless descent with ball sampling (Golovin et al. 2019), as a baseline on the same farm.
//!
//! Candidate j is a uniform point in the ball of radius R·2^−((j−1) mod K) around θ; θ moves to
//! the best candidate if its mean (shaped) return beats the current policy's.

use serde::{Deserialize, Serialize};

use crate::dense::{DenseNoise, current_request, dense_noise, mean, push};
use crate::draws::{derive, kind};
use crate::proposal::{EvalResult, Proposal};
use crate::report::IterationReport;
use crate::state::OptimizerState;

/// `[gld]`: GLD hyperparameters (the candidates and rollouts are `[hdca]`'s).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct GldConfig {
    /// Largest ball radius R.
    pub max_radius: f64,
    /// Number of radii K (R, R/2, ..., R/2^(K−1)).
    pub radii: usize,
}

impl Default for GldConfig {
    fn default() -> Self {
        Self { max_radius: 1.0, radii: 5 }
    }
}

pub(crate) fn propose(st: &OptimizerState) -> Proposal {
    let (cfg, i) = (&st.config, st.iteration);
    let g = &cfg.gld;
    let mut evals = vec![current_request(st)];
    for j in 1..=cfg.candidates as u64 {
        let radius = g.max_radius * 0.5f64.powi(((j - 1) % g.radii.max(1) as u64) as i32);
        let key = derive(cfg.seed, &[kind::PERTURB, i, j]);
        let seeds = (0..cfg.rollouts as u64).map(|m| derive(cfg.seed, &[kind::ROLLOUT, i, j, m])).collect();
        push(&mut evals, DenseNoise { seed: key, scale: radius, ball: true }, seeds);
    }
    Proposal { iteration: i, block: vec![], evals, confirmation: false }
}

pub(crate) fn update(
    st: &mut OptimizerState,
    proposal: &Proposal,
    results: &[EvalResult],
    report: &mut IterationReport,
) {
    let d = st.params.len();
    let best = (1..results.len()).filter(|&k| !results[k].failed).map(|k| (k, mean(&results[k].returns))).fold(
        None::<(usize, f64)>,
        |acc, (k, m)| match acc {
            Some((_, bm)) if bm >= m => acc,
            _ => Some((k, m)),
        },
    );
    let current = mean(&results[0].returns);
    if let Some((k, m)) = best {
        report.best_candidate = Some(proposal.evals[k].index);
        report.best_mean = m;
        report.best_margin = m - current;
        if m > current {
            let delta = dense_noise(&proposal.evals[k].noise.expect("GLD requests carry noise"), d);
            st.params.iter_mut().zip(&delta).for_each(|(p, dv)| *p += dv);
            report.accepted = true;
            st.accepted += 1;
        }
    }
}
