//! The confirmation round that screen-confirm and chain-confirm both end with, and its test.
//!
//! The current policy (request index 0) and the one candidate run on `screen.confirm-rollouts`
//! seeds that no screening or chain round used, and the candidate replaces θ only if a one-sided
//! paired t-test at α passes on those data alone. The seeds depend on the iteration only, never
//! on how the candidate was found: that independence is what bounds false acceptance by α.

use crate::draws::{derive, kind};
use crate::proposal::{EvalRequest, EvalResult, Proposal, shaped};
use crate::report::IterationReport;
use crate::welch::{SampleStats, paired_test};

/// Iteration `i`'s confirmation round: the current policy and `candidate` (its seeds replaced)
/// on `rollouts` fresh CONFIRM seeds of the run's `seed`.
pub(crate) fn round(seed: u64, i: u64, rollouts: usize, block: Vec<u32>, candidate: EvalRequest) -> Proposal {
    let seeds: Vec<u64> = (0..rollouts as u64).map(|m| derive(seed, &[kind::CONFIRM, i, 0, m])).collect();
    let evals = vec![
        EvalRequest { index: 0, deltas: vec![], seeds: seeds.clone(), noise: None, block: vec![] },
        EvalRequest { seeds, ..candidate },
    ];
    Proposal { iteration: i, block, evals, confirmation: true }
}

/// The paired test at `alpha` of the candidate's confirmation rollouts (shaped by `shift`)
/// against the current policy's (`current`, shaped), both measured in full; records it in
/// `report` and says whether the candidate is accepted.
pub(crate) fn decide(
    alpha: f64,
    shift: f64,
    current: &[f64],
    candidate: &EvalResult,
    report: &mut IterationReport,
) -> bool {
    let test = paired_test(&shaped(candidate, shift), current, alpha);
    report.best_margin = test.margin;
    report.best_mean = SampleStats::of(&candidate.returns).mean;
    report.accepted = test.margin > 0.0;
    report.confirmation_failed = !report.accepted;
    report.accepted
}

/// The mirror test on the same data: is the candidate significantly worse than the current
/// policy at α? (`chain.carry` drops a chain that is.)
pub(crate) fn worse(alpha: f64, shift: f64, current: &[f64], candidate: &EvalResult) -> bool {
    paired_test(current, &shaped(candidate, shift), alpha).margin > 0.0
}
