//! What the baselines (ARS, ES, GLD) share: the current policy's request, dense requests, the
//! antithetic proposal of ARS and ES, the pairs they read back, and their one-round iteration.

use crate::dense::DenseNoise;
use crate::draws::{derive, kind};
use crate::method::{Ctx, FirstRound};
use crate::proposal::{EvalRequest, EvalResult, Proposal, shaped_results};
use crate::report::IterationReport;

/// The current policy's request of a dense-method iteration (M rollouts, for reporting and the
/// stop rule; the methods' updates do not use it).
pub(crate) fn current_request(ctx: &Ctx, rollouts: usize) -> EvalRequest {
    EvalRequest {
        index: 0,
        deltas: vec![],
        seeds: ctx.rollout_seeds(0, 0..rollouts as u64),
        noise: None,
        block: vec![],
    }
}

/// Push a dense request; its index is its position.
pub(crate) fn push(evals: &mut Vec<EvalRequest>, noise: DenseNoise, seeds: Vec<u64>) {
    let index = evals.len() as u32;
    evals.push(EvalRequest { index, deltas: vec![], seeds, noise: Some(noise), block: vec![] });
}

/// `pairs` antithetic pairs θ ± scale·δ_k, one rollout each; both halves of a pair start from
/// the same initial state (otherwise the reset noise swamps the ±ν difference: Swimmer's zero
/// policy alone varies by ±5).
pub(crate) fn antithetic_proposal(ctx: &Ctx, rollouts: usize, pairs: usize, scale: f64) -> Proposal {
    let i = ctx.iteration;
    let mut evals = vec![current_request(ctx, rollouts)];
    for k in 0..pairs as u64 {
        let key = derive(ctx.seed, &[kind::PERTURB, i, k]);
        let pair_seed = ctx.rollout_seeds(2 * k + 1, 0..1);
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

pub(crate) fn complete_pairs(results: &[EvalResult], shift: f64) -> Pairs {
    let pairs = (results.len() - 1) / 2;
    let ok: Vec<usize> = (0..pairs).filter(|&k| !results[1 + 2 * k].failed && !results[2 + 2 * k].failed).collect();
    let shifted = |r: &EvalResult| r.returns[0] - shift * r.steps[0] as f64;
    let plus = ok.iter().map(|&k| shifted(&results[1 + 2 * k])).collect();
    let minus = ok.iter().map(|&k| shifted(&results[2 + 2 * k])).collect();
    Pairs { ok, plus, minus }
}

/// A baseline's iteration after the stop rule: `update` sees the shaped returns (the training
/// objective), and the report carries the best candidate's true mean.
pub(crate) fn baseline_round(
    ctx: &mut Ctx,
    first: FirstRound,
    update: impl FnOnce(&mut Ctx, &Proposal, &[EvalResult], &mut IterationReport),
) -> IterationReport {
    let FirstRound { proposal, results, mut report, .. } = first;
    let shift = ctx.shift;
    let shaped: Vec<EvalResult>;
    let used = if shift == 0.0 {
        &results
    } else {
        shaped = shaped_results(&results, shift);
        &shaped
    };
    update(ctx, &proposal, used, &mut report);
    if let Some(j) = report.best_candidate {
        // Reports carry true returns.
        report.best_mean = mean(&results[j as usize].returns);
    }
    report
}

pub(crate) fn mean(xs: &[f64]) -> f64 {
    xs.iter().sum::<f64>() / xs.len() as f64
}
