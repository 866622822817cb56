//! HDCA's sequential evaluation (`evaluation = "screen-confirm"`): screen, halve, confirm.
//!
//! One iteration, in ask/tell rounds:
//! 1. **Screen.** The current policy and every candidate run on the same fresh seeds (common
//!    random numbers), `screen.rollouts` each. A candidate's score is the mean of its paired
//!    differences to the current policy over all the screening seeds it has seen.
//! 2. **Halve.** While rounds remain and more than one candidate survives, the better half (by
//!    score; ties keep the lower index) runs again on the next round's fresh shared seeds, and
//!    so does the current policy, for the pairing. This is successive halving (Karnin et al.
//!    2013) with common random numbers (Kim & Nelson 2001).
//! 3. **Confirm.** The winner, if its score is positive, and the current policy run on
//!    `screen.confirm-rollouts` confirmation seeds no screening round used. It is accepted only
//!    if a one-sided paired t-test at α passes on those data alone.
//!
//! Why the guarantee holds for any n: the confirmation data are independent of the selection,
//! so for a winner that is not better the test rejects with probability at most α, whichever
//! candidate the screen picked. The screen only decides which candidate is worth the test.
//!
//! Every test and score uses the shaped return (the training objective); reports use the true one.

use crate::config::HdcaConfig;
use crate::confirm;
use crate::draws::{derive, kind};
use crate::optimizer::{Hdca, Stage};
use crate::proposal::{EvalRequest, EvalResult, Proposal, shaped};
use crate::report::IterationReport;
use crate::welch::SampleStats;

/// Seeds of screening round `round` of iteration `i`, shared by every evaluation of the round.
pub(crate) fn round_seeds(cfg: &HdcaConfig, i: u64, round: u64) -> Vec<u64> {
    (0..cfg.screen.rollouts as u64).map(|m| derive(cfg.seed, &[kind::SCREEN, i, round, m])).collect()
}

/// An iteration between its rounds.
#[derive(Clone, Debug)]
pub(crate) struct Screen {
    /// The first round: every candidate's request (index, deltas, own block).
    first: Proposal,
    /// Positions in `first.evals` of the candidates still in the race.
    alive: Vec<usize>,
    /// Paired shaped differences to the current policy, per position in `first.evals`.
    diffs: Vec<Vec<f64>>,
    /// Screening rounds done.
    rounds_done: usize,
    /// Set once the confirmation round has been asked for: the winner's position.
    confirming: Option<usize>,
    /// The report begun in the first round (the current policy's statistics).
    report: IterationReport,
    /// Candidates built from the first round's data (positions in `first.evals`): they run in
    /// the second round whatever the ranking (they have no first-round score).
    newcomers: Vec<usize>,
}

fn score(d: &[f64]) -> f64 {
    d.iter().sum::<f64>() / d.len() as f64
}

/// The first round has been answered (and the stop rule applied): start the race.
pub(crate) fn start(
    opt: &mut Hdca,
    first: Proposal,
    results: &[EvalResult],
    report: IterationReport,
) -> IterationReport {
    let shift = opt.state.config.objective.shift_per_step;
    let m0 = opt.state.config.screen.rollouts;
    let current = shaped(&results[0], shift);
    let mut diffs = vec![Vec::new(); first.evals.len()];
    let mut alive = Vec::new();
    for (pos, r) in results.iter().enumerate().skip(1) {
        if !r.failed {
            diffs[pos] = shaped(r, shift).iter().zip(&current[..m0]).map(|(c, u)| c - u).collect();
            alive.push(pos);
        }
    }
    let mut s = Screen { first, alive, diffs, rounds_done: 1, confirming: None, report, newcomers: Vec::new() };
    if opt.state.config.geometry.gradient_candidate {
        for req in gradient_candidates(opt, &s) {
            s.newcomers.push(s.first.evals.len());
            s.first.evals.push(req);
            s.diffs.push(Vec::new());
        }
    }
    advance(opt, s)
}

/// The step Σ_k (d⁺_k − d⁻_k)/2 · δ_k over the mirrored pairs of the first round (candidates 2k−1
/// and 2k at positions 2k−1 and 2k), or with `gradient-memory` β > 0 the remembered direction
/// G_t = β·G_{t−1} + that step / σ (σ: the spread of the pairs' slopes), scaled to m·r·√(d/3)
/// for each m in `gradient-scales`, where r·√(d/3) is the norm of a Uniform(−r, r) step in all d
/// coordinates at the base radius. Candidate indices n + 2, n + 3, ... (n + 1 is the momentum
/// candidate). None when no pair ran or the pairs cancel out.
///
/// G is stored in the state here, in the iteration's first round: checkpoints are taken between
/// iterations, so a resume recomputes it from the same G_{t−1} and the same rollouts.
fn gradient_candidates(opt: &mut Hdca, s: &Screen) -> Vec<EvalRequest> {
    let beta = opt.state.config.geometry.gradient_memory;
    let fresh = pairs_step(opt, s);
    let g = if beta > 0.0 {
        let fresh = fresh.map(|(g, sigma)| g.into_iter().map(|x| x / sigma).collect::<Vec<f64>>());
        let g = match (opt.state.gradient.take(), fresh) {
            (Some(old), Some(new)) => Some(old.iter().zip(&new).map(|(o, n)| beta * o + n).collect()),
            (Some(old), None) => Some(old.iter().map(|o| beta * o).collect()),
            (None, new) => new,
        };
        opt.state.gradient = g.clone();
        g
    } else {
        fresh.map(|(g, _)| g)
    };
    let Some(g) = g else { return Vec::new() };
    let norm = g.iter().map(|x| x * x).sum::<f64>().sqrt();
    if !(norm.is_finite() && norm > 0.0) {
        return Vec::new();
    }
    let cfg = &opt.state.config;
    let d = g.len();
    cfg.geometry
        .gradient_scales
        .iter()
        .enumerate()
        .map(|(k, m)| {
            // m = 1 gives exactly the single gradient candidate of earlier versions.
            let scale = m * opt.radius() * (d as f64 / 3.0).sqrt() / norm;
            EvalRequest {
                index: (cfg.candidates + 2 + k) as u32,
                deltas: g.iter().map(|x| x * scale).collect(),
                seeds: Vec::new(),
                noise: None,
                block: (0..d as u32).collect(),
            }
        })
        .collect()
}

/// The pairs' step Σ_k slope_k·δ_k and the standard deviation of the slopes (1 when fewer than
/// two pairs ran or they all agree, so the step is then not rescaled). None when no pair ran.
fn pairs_step(opt: &Hdca, s: &Screen) -> Option<(Vec<f64>, f64)> {
    let cfg = &opt.state.config;
    let d = opt.state.params.len();
    let mut g = vec![0.0; d];
    let mut slopes = Vec::new();
    for k in 1..=cfg.candidates / 2 {
        let (plus, minus) = (2 * k - 1, 2 * k);
        if s.diffs[plus].is_empty() || s.diffs[minus].is_empty() {
            continue;
        }
        let slope = (score(&s.diffs[plus]) - score(&s.diffs[minus])) / 2.0;
        slopes.push(slope);
        let req = &s.first.evals[plus];
        for (&b, &delta) in req.block_in(&s.first).iter().zip(&req.deltas) {
            g[b as usize] += slope * delta;
        }
    }
    if slopes.is_empty() {
        return None;
    }
    let sigma = if slopes.len() >= 2 { SampleStats::of(&slopes).std() } else { 0.0 };
    Some((g, if sigma.is_finite() && sigma > 0.0 { sigma } else { 1.0 }))
}

/// Decide what comes after the rounds done so far: another screening round, the confirmation,
/// or the end of the iteration.
fn advance(opt: &mut Hdca, mut s: Screen) -> IterationReport {
    let cfg = opt.state.config.clone();
    if s.alive.is_empty() {
        return opt.finish_iteration(s.report);
    }
    // Rank by score, best first; ties keep the lower position (lower candidate index).
    s.alive.sort_by(|&a, &b| score(&s.diffs[b]).total_cmp(&score(&s.diffs[a])).then(a.cmp(&b)));
    let i = s.report.iteration;
    if s.rounds_done < cfg.screen.rounds && (s.alive.len() > 1 || !s.newcomers.is_empty()) {
        s.alive.truncate(s.alive.len().div_ceil(2));
        s.alive.append(&mut s.newcomers);
        s.alive.sort_unstable();
        let seeds = round_seeds(&cfg, i, s.rounds_done as u64);
        let mut evals =
            vec![EvalRequest { index: 0, deltas: vec![], seeds: seeds.clone(), noise: None, block: vec![] }];
        for &pos in &s.alive {
            let r = &s.first.evals[pos];
            evals.push(EvalRequest { seeds: seeds.clone(), block: r.block_in(&s.first).to_vec(), ..r.clone() });
        }
        let next = Proposal { iteration: i, block: s.first.block.clone(), evals, confirmation: false };
        return opt.next_round(next, Some(Stage::Screen(Box::new(s))));
    }
    let winner = s.alive[0];
    let w = &s.first.evals[winner];
    s.report.best_candidate = Some(w.index);
    if score(&s.diffs[winner]) <= 0.0 {
        // Nothing looked better than the current policy: no confirmation worth its steps, and
        // (with an adaptive radius) a smaller radius next time.
        opt.shrink_radius();
        return opt.finish_iteration(s.report);
    }
    let candidate = EvalRequest { block: w.block_in(&s.first).to_vec(), ..w.clone() };
    let next = confirm::round(&cfg, i, s.first.block.clone(), candidate);
    s.confirming = Some(winner);
    opt.next_round(next, Some(Stage::Screen(Box::new(s))))
}

/// A screening or confirmation round has been answered.
pub(crate) fn next(opt: &mut Hdca, mut s: Screen, proposal: &Proposal, results: &[EvalResult]) -> IterationReport {
    let cfg = opt.state.config.clone();
    let shift = cfg.objective.shift_per_step;
    if results[0].failed {
        // The current policy could not be measured on these seeds: no pairing, no update.
        return opt.finish_iteration(s.report);
    }
    let current = shaped(&results[0], shift);
    if let Some(winner) = s.confirming {
        let w = &results[1];
        if w.failed {
            s.report.confirmation_failed = true;
            return opt.finish_iteration(s.report);
        }
        if confirm::decide(&cfg, &current, w, &mut s.report) {
            let req = &s.first.evals[winner];
            let (block, deltas, index) = (req.block_in(&s.first).to_vec(), req.deltas.clone(), req.index);
            opt.accept(&block, &deltas, index);
        }
        return opt.finish_iteration(s.report);
    }
    let mut still = Vec::new();
    for (k, &pos) in s.alive.iter().enumerate() {
        let r = &results[k + 1];
        debug_assert_eq!(proposal.evals[k + 1].index, s.first.evals[pos].index);
        if !r.failed {
            s.diffs[pos].extend(shaped(r, shift).iter().zip(&current).map(|(c, u)| c - u));
            still.push(pos);
        }
    }
    s.alive = still;
    s.rounds_done += 1;
    advance(opt, s)
}
