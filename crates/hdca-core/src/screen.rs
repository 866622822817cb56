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

use serde::{Deserialize, Serialize};

use crate::config::{HdcaConfig, ScreenConfig};
use crate::confirm;
use crate::draws::{derive, kind};
use crate::hdca::{Search, SearchState, Step};
use crate::method::{Ctx, FirstRound, Method, Next};
use crate::proposal::{EvalRequest, EvalResult, Proposal, shaped};
use crate::report::IterationReport;
use crate::welch::SampleStats;

/// What screen-confirm carries between iterations.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ScreenState {
    /// Base search radius (None: `search_range`; it moves only with `geometry.adapt-radius`).
    #[serde(default, with = "crate::nonfinite::option")]
    pub radius: Option<f64>,
    /// The last accepted step (kept for `geometry.momentum`).
    #[serde(default)]
    pub last_step: Option<Step>,
    /// The remembered direction G of the gradient candidates (`geometry.gradient-memory` > 0).
    #[serde(default, with = "crate::nonfinite::option_vec")]
    pub gradient: Option<Vec<f64>>,
}

/// HDCA with `evaluation = "screen-confirm"`.
#[derive(Clone, Debug)]
pub(crate) struct ScreenConfirm {
    search: Search,
    screen: ScreenConfig,
    alpha: f64,
    geo: SearchState,
    gradient: Option<Vec<f64>>,
    /// The race under way.
    race: Option<Screen>,
}

impl ScreenConfirm {
    pub(crate) fn new(cfg: &HdcaConfig, state: ScreenState) -> Self {
        Self {
            search: Search::new(cfg),
            screen: cfg.screen.clone(),
            alpha: cfg.alpha,
            geo: SearchState { radius: state.radius, last_step: state.last_step },
            gradient: state.gradient,
            race: None,
        }
    }

    /// Seeds of screening round `round` of the iteration, shared by every evaluation of the round.
    fn round_seeds(&self, ctx: &Ctx, round: u64) -> Vec<u64> {
        (0..self.screen.rollouts as u64).map(|m| derive(ctx.seed, &[kind::SCREEN, ctx.iteration, round, m])).collect()
    }
}

impl ScreenConfirm {
    /// The settings screen-confirm reads beside the search's ([`crate::hdca::Search::READS`])
    /// and those every method reads ([`HdcaConfig::reads`]): its own confirmation replaces the
    /// correction, the common random numbers and `confirm`.
    pub(crate) const READS: &'static [&'static str] = &["alpha", "geometry", "screen"];
}

impl Method for ScreenConfirm {
    type State = ScreenState;

    fn propose(&self, ctx: &Ctx) -> Proposal {
        // reevaluate-current is required: the current policy is always measured.
        self.search.propose_candidates(ctx, &self.geo, false, Some(&self.round_seeds(ctx, 0)))
    }

    fn first_round(&mut self, ctx: &mut Ctx, first: FirstRound) -> Next {
        start(self, ctx, first.proposal, &first.results, first.report)
    }

    fn next_round(&mut self, ctx: &mut Ctx, proposal: &Proposal, results: &[EvalResult]) -> Next {
        let race = self.race.take().expect("a screening round is outstanding");
        next(self, ctx, race, proposal, results)
    }

    fn radius(&self) -> Option<f64> {
        self.geo.radius
    }

    fn state(&self) -> ScreenState {
        ScreenState { radius: self.geo.radius, last_step: self.geo.last_step.clone(), gradient: self.gradient.clone() }
    }
}

/// An iteration between its rounds.
#[derive(Clone, Debug)]
struct Screen {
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
fn start(
    opt: &mut ScreenConfirm,
    ctx: &mut Ctx,
    first: Proposal,
    results: &[EvalResult],
    report: IterationReport,
) -> Next {
    let shift = ctx.shift;
    let m0 = opt.screen.rollouts;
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
    if opt.search.geometry.gradient_candidate {
        for req in gradient_candidates(opt, ctx, &s) {
            s.newcomers.push(s.first.evals.len());
            s.first.evals.push(req);
            s.diffs.push(Vec::new());
        }
    }
    advance(opt, ctx, s)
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
fn gradient_candidates(opt: &mut ScreenConfirm, ctx: &Ctx, s: &Screen) -> Vec<EvalRequest> {
    let beta = opt.search.geometry.gradient_memory;
    let fresh = pairs_step(&opt.search, ctx.dim(), s);
    let g = if beta > 0.0 {
        let fresh = fresh.map(|(g, sigma)| g.into_iter().map(|x| x / sigma).collect::<Vec<f64>>());
        let g = match (opt.gradient.take(), fresh) {
            (Some(old), Some(new)) => Some(old.iter().zip(&new).map(|(o, n)| beta * o + n).collect()),
            (Some(old), None) => Some(old.iter().map(|o| beta * o).collect()),
            (None, new) => new,
        };
        opt.gradient = g.clone();
        g
    } else {
        fresh.map(|(g, _)| g)
    };
    let Some(g) = g else { return Vec::new() };
    let norm = g.iter().map(|x| x * x).sum::<f64>().sqrt();
    if !(norm.is_finite() && norm > 0.0) {
        return Vec::new();
    }
    let cfg = &opt.search;
    let d = g.len();
    cfg.geometry
        .gradient_scales
        .iter()
        .enumerate()
        .map(|(k, m)| {
            // m = 1 gives exactly the single gradient candidate of earlier versions.
            let scale = m * cfg.radius(opt.geo.radius) * (d as f64 / 3.0).sqrt() / norm;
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
fn pairs_step(cfg: &Search, d: usize, s: &Screen) -> Option<(Vec<f64>, f64)> {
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
fn advance(opt: &mut ScreenConfirm, ctx: &Ctx, mut s: Screen) -> Next {
    if s.alive.is_empty() {
        return Next::Done(s.report);
    }
    // Rank by score, best first; ties keep the lower position (lower candidate index).
    s.alive.sort_by(|&a, &b| score(&s.diffs[b]).total_cmp(&score(&s.diffs[a])).then(a.cmp(&b)));
    let i = s.report.iteration;
    if s.rounds_done < opt.screen.rounds && (s.alive.len() > 1 || !s.newcomers.is_empty()) {
        s.alive.truncate(s.alive.len().div_ceil(2));
        s.alive.append(&mut s.newcomers);
        s.alive.sort_unstable();
        let seeds = opt.round_seeds(ctx, s.rounds_done as u64);
        let mut evals =
            vec![EvalRequest { index: 0, deltas: vec![], seeds: seeds.clone(), noise: None, block: vec![] }];
        for &pos in &s.alive {
            let r = &s.first.evals[pos];
            evals.push(EvalRequest { seeds: seeds.clone(), block: r.block_in(&s.first).to_vec(), ..r.clone() });
        }
        let next = Proposal { iteration: i, block: s.first.block.clone(), evals, confirmation: false };
        opt.race = Some(s);
        return Next::Round(next);
    }
    let winner = s.alive[0];
    let w = &s.first.evals[winner];
    s.report.best_candidate = Some(w.index);
    if score(&s.diffs[winner]) <= 0.0 {
        // Nothing looked better than the current policy: no confirmation worth its steps, and
        // (with an adaptive radius) a smaller radius next time.
        opt.search.shrink_radius(&mut opt.geo.radius);
        return Next::Done(s.report);
    }
    let candidate = EvalRequest { block: w.block_in(&s.first).to_vec(), ..w.clone() };
    let next = confirm::round(ctx.seed, i, opt.screen.confirm_rollouts, s.first.block.clone(), candidate);
    s.confirming = Some(winner);
    opt.race = Some(s);
    Next::Round(next)
}

/// A screening or confirmation round has been answered.
fn next(opt: &mut ScreenConfirm, ctx: &mut Ctx, mut s: Screen, proposal: &Proposal, results: &[EvalResult]) -> Next {
    let shift = ctx.shift;
    if results[0].failed {
        // The current policy could not be measured on these seeds: no pairing, no update.
        return Next::Done(s.report);
    }
    let current = shaped(&results[0], shift);
    if let Some(winner) = s.confirming {
        let w = &results[1];
        if w.failed {
            s.report.confirmation_failed = true;
            return Next::Done(s.report);
        }
        if confirm::decide(opt.alpha, shift, &current, w, &mut s.report) {
            let req = &s.first.evals[winner];
            let (block, deltas, index) = (req.block_in(&s.first).to_vec(), req.deltas.clone(), req.index);
            opt.search.accept(ctx, &mut opt.geo, &block, &deltas, index);
        }
        return Next::Done(s.report);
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
    advance(opt, ctx, s)
}
