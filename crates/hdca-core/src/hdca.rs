//! HDCA (paper Algorithm 3) and ABCA (Algorithm 2): block coordinate ascent by uniform random
//! search, with the paper's fixed evaluation (every candidate gets M rollouts and one test
//! against the current policy), and the search both it and the sequential mode
//! ([`crate::screen`]) draw their candidates from.
//!
//! Candidates: candidate j perturbs a block of c coordinates by Uniform(−s·m_j, s·m_j), with the
//! iteration's shared block (the paper) or a block of its own, m_j from the radius multipliers,
//! optionally in mirrored pairs, and optionally with the last accepted step as candidate n + 1
//! ([`crate::Geometry`]). The defaults reproduce the paper's draws exactly.

use serde::{Deserialize, Serialize};

use crate::config::{Correction, Geometry, HdcaConfig};
use crate::draws::{Stream, derive, kind};
use crate::method::{Ctx, FirstRound, Method, Next};
use crate::proposal::{EvalRequest, EvalResult, Proposal, shaped};
use crate::report::IterationReport;
use crate::welch::{SampleStats, paired_test, welch_test};

/// A step θ took: its block and deltas (the momentum candidate replays it).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Step {
    /// Coordinates.
    pub block: Vec<u32>,
    /// Deltas added to them.
    #[serde(with = "crate::nonfinite::vec")]
    pub deltas: Vec<f64>,
}

/// HDCA/ABCA's search settings: the top level of the run's config that the candidates and the
/// fixed evaluation's test read.
#[derive(Clone, Debug)]
pub(crate) struct Search {
    /// ABCA: move to the highest mean, untested.
    pub abca: bool,
    pub search_range: f64,
    pub candidates: usize,
    pub block_size: usize,
    pub rollouts: usize,
    pub alpha: f64,
    pub correction: Correction,
    pub common_random_numbers: bool,
    pub confirm: bool,
    pub reevaluate_current: bool,
    pub geometry: Geometry,
}

impl Search {
    /// The settings of HDCA/ABCA's search, which fixed evaluation and screen-confirm share.
    pub(crate) const READS: &'static [&'static str] = &[
        "search_range",
        "candidates",
        "block_size",
        "reevaluate_current",
        "evaluation",
        "normalize_until",
        "reexpress",
    ];
}

impl Search {
    pub(crate) fn new(cfg: &HdcaConfig) -> Self {
        Self {
            abca: cfg.algorithm == crate::config::Algorithm::Abca,
            search_range: cfg.search_range,
            candidates: cfg.candidates,
            block_size: cfg.block_size,
            rollouts: cfg.rollouts,
            alpha: cfg.alpha,
            correction: cfg.correction,
            common_random_numbers: cfg.common_random_numbers,
            confirm: cfg.confirm,
            reevaluate_current: cfg.reevaluate_current,
            geometry: cfg.geometry.clone(),
        }
    }

    /// The base radius: `radius` when one was adapted, else the search range.
    pub(crate) fn radius(&self, radius: Option<f64>) -> f64 {
        radius.unwrap_or(self.search_range)
    }

    /// Candidate j's own block (empty: it uses the iteration's) and deltas.
    fn draw_candidate(&self, ctx: &Ctx, radius: Option<f64>, j: u64) -> (Vec<u32>, Vec<f64>) {
        let i = ctx.iteration;
        let g = &self.geometry;
        // A mirrored pair draws once, under its first member's number.
        let (draw, sign) =
            if g.antithetic { (j.div_ceil(2), if j.is_multiple_of(2) { -1.0 } else { 1.0 }) } else { (j, 1.0) };
        let block = if g.block_per_candidate {
            Stream::new(ctx.seed, &[kind::BLOCK, i, draw]).choose_distinct(ctx.dim(), self.block_size)
        } else {
            Vec::new()
        };
        let s = self.radius(radius) * g.radii[((draw - 1) % g.radii.len() as u64) as usize];
        // One stream per candidate: candidate j's perturbation does not depend on n.
        let mut rng = Stream::new(ctx.seed, &[kind::PERTURB, i, draw]);
        let deltas = (0..self.block_size)
            .map(|_| {
                let d = rng.uniform(-s, s);
                if sign < 0.0 { -d } else { d }
            })
            .collect();
        (block, deltas)
    }

    /// The first round: the current policy (unless its returns are carried) and the candidates.
    /// `screen_seeds`: screen-confirm's first screening seeds, which the candidates share and
    /// the current policy runs on too, with enough more for the stop rule's mean − std.
    pub(crate) fn propose_candidates(
        &self,
        ctx: &Ctx,
        geo: &SearchState,
        carried: bool,
        screen_seeds: Option<&[u64]>,
    ) -> Proposal {
        let i = ctx.iteration;
        let block = Stream::new(ctx.seed, &[kind::BLOCK, i]).choose_distinct(ctx.dim(), self.block_size);
        let m = self.rollouts as u64;
        let mut evals = Vec::with_capacity(self.candidates + 2);
        let cand_seeds = |j: u64| -> Vec<u64> {
            if let Some(seeds) = screen_seeds {
                seeds.to_vec()
            } else if self.common_random_numbers {
                ctx.rollout_seeds(0, 0..m)
            } else {
                ctx.rollout_seeds(j, 0..m)
            }
        };
        if self.reevaluate_current || !carried {
            let seeds = if let Some(screen) = screen_seeds {
                let extra = m.saturating_sub(screen.len() as u64);
                screen.iter().copied().chain(ctx.rollout_seeds(0, 0..extra)).collect()
            } else {
                ctx.rollout_seeds(0, 0..m)
            };
            evals.push(EvalRequest { index: 0, deltas: Vec::new(), seeds, noise: None, block: Vec::new() });
        }
        for j in 1..=self.candidates as u64 {
            let (own, deltas) = self.draw_candidate(ctx, geo.radius, j);
            evals.push(EvalRequest { index: j as u32, deltas, seeds: cand_seeds(j), noise: None, block: own });
        }
        if self.geometry.momentum
            && let Some(step) = &geo.last_step
        {
            let j = self.candidates as u64 + 1;
            evals.push(EvalRequest {
                index: j as u32,
                deltas: step.deltas.clone(),
                seeds: cand_seeds(j),
                noise: None,
                block: step.block.clone(),
            });
        }
        Proposal { iteration: i, block, evals, confirmation: false }
    }

    /// Move θ by an accepted step; remember it for momentum and adapt the radius toward the
    /// winner's.
    pub(crate) fn accept(&self, ctx: &mut Ctx, geo: &mut SearchState, block: &[u32], deltas: &[f64], candidate: u32) {
        ctx.accept_sparse(block, deltas);
        let g = &self.geometry;
        if g.momentum {
            geo.last_step = Some(Step { block: block.to_vec(), deltas: deltas.to_vec() });
        }
        self.adapt_radius(&mut geo.radius, candidate);
    }

    /// After an acceptance of `candidate`, move the adaptive radius halfway (geometrically) to
    /// the winner's.
    pub(crate) fn adapt_radius(&self, radius: &mut Option<f64>, candidate: u32) {
        let g = &self.geometry;
        let j = candidate as usize;
        if g.adapt_radius && (1..=self.candidates).contains(&j) {
            let draw = if g.antithetic { j.div_ceil(2) } else { j };
            let mult = g.radii[(draw - 1) % g.radii.len()];
            let r = self.radius(*radius) * mult.sqrt();
            *radius = Some(clamp_radius(r, self.search_range));
        }
    }

    /// After an iteration that found nothing better: shrink the adaptive radius.
    pub(crate) fn shrink_radius(&self, radius: &mut Option<f64>) {
        let g = &self.geometry;
        if g.adapt_radius && g.shrink < 1.0 {
            let r = self.radius(*radius) * g.shrink;
            *radius = Some(clamp_radius(r, self.search_range));
        }
    }
}

/// Keep an adapted radius within a factor 20 of the configured search range.
fn clamp_radius(r: f64, base: f64) -> f64 {
    r.clamp(base / 20.0, base * 20.0)
}

/// What the search carries between iterations: the adapted radius and the last accepted step.
#[derive(Clone, Debug, Default, PartialEq)]
pub(crate) struct SearchState {
    pub radius: Option<f64>,
    pub last_step: Option<Step>,
}

/// What the fixed evaluation carries between iterations.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct FixedState {
    /// Base search radius (None: `search_range`; it moves only with `geometry.adapt-radius`).
    #[serde(default, with = "crate::nonfinite::option")]
    pub radius: Option<f64>,
    /// The last accepted step (kept for `geometry.momentum`).
    #[serde(default)]
    pub last_step: Option<Step>,
    /// Returns carried as the current policy's when `reevaluate_current` is false.
    #[serde(default, with = "crate::nonfinite::option_vec")]
    pub carried_returns: Option<Vec<f64>>,
}

/// The first round's verdict, kept while the confirmation round runs.
#[derive(Clone, Debug)]
struct PendingConfirmation {
    round1: Proposal,
    winner: usize,
    current_shaped: Vec<f64>,
    report: IterationReport,
}

/// HDCA/ABCA with the paper's fixed evaluation (and the optional confirmation round).
#[derive(Clone, Debug)]
pub(crate) struct Fixed {
    search: Search,
    geo: SearchState,
    carried_returns: Option<Vec<f64>>,
    /// The confirmation round under way.
    pending: Option<PendingConfirmation>,
}

impl Fixed {
    pub(crate) fn new(cfg: &HdcaConfig, state: FixedState) -> Self {
        Self {
            search: Search::new(cfg),
            geo: SearchState { radius: state.radius, last_step: state.last_step },
            carried_returns: state.carried_returns,
            pending: None,
        }
    }

    /// The confirmation round: the winner (and, with common random numbers, the current policy
    /// too, so the pair shares seeds) on fresh seeds no first-round evaluation used.
    fn propose_confirmation(&self, ctx: &Ctx, round1: &Proposal, winner: usize) -> Proposal {
        let cfg = &self.search;
        let i = round1.iteration;
        let fresh = |j: u64| -> Vec<u64> {
            (0..cfg.rollouts as u64).map(|m| derive(ctx.seed, &[kind::CONFIRM, i, j, m])).collect()
        };
        let w = &round1.evals[winner];
        let key = if cfg.common_random_numbers { 0 } else { w.index as u64 };
        let mut evals = Vec::new();
        if cfg.common_random_numbers {
            evals.push(EvalRequest { index: 0, deltas: Vec::new(), seeds: fresh(0), noise: None, block: Vec::new() });
        }
        evals.push(EvalRequest {
            index: w.index,
            deltas: w.deltas.clone(),
            seeds: fresh(key),
            noise: None,
            block: w.block.clone(),
        });
        Proposal { iteration: i, block: round1.block.clone(), evals, confirmation: true }
    }
}

impl Fixed {
    /// The settings fixed evaluation reads beside the search's ([`Search::READS`]) and those
    /// every method reads ([`HdcaConfig::reads`]); the geometry's gradient candidates are
    /// screen-confirm's.
    pub(crate) const READS: &'static [&'static str] = &[
        "common_random_numbers",
        "geometry.radii",
        "geometry.adapt_radius",
        "geometry.shrink",
        "geometry.block_per_candidate",
        "geometry.momentum",
        "geometry.antithetic",
    ];
    /// The test's settings, which HDCA reads and ABCA (the highest mean wins) does not.
    pub(crate) const TEST_READS: &'static [&'static str] = &["alpha", "correction", "confirm"];
}

impl Method for Fixed {
    type State = FixedState;

    fn propose(&self, ctx: &Ctx) -> Proposal {
        self.search.propose_candidates(ctx, &self.geo, self.carried_returns.is_some(), None)
    }

    fn carried_current(&self) -> Option<&[f64]> {
        self.carried_returns.as_deref()
    }

    /// Algorithm 3's test, or ABCA's argmax.
    fn first_round(&mut self, ctx: &mut Ctx, first: FirstRound) -> Next {
        let FirstRound { proposal, results, mut report, current_returns, current_shaped, cand_offset } = first;
        let cfg = self.search.clone();
        let shift = ctx.shift;
        let cand_results = &results[cand_offset..];
        let tested: Vec<usize> = (0..cand_results.len()).filter(|&k| !cand_results[k].failed).collect();
        let alpha = match cfg.correction {
            Correction::None => cfg.alpha,
            Correction::Bonferroni => cfg.alpha / tested.len().max(1) as f64,
        };
        let current = report.current_shaped;
        // argmax over (margin, mean); ties keep the lowest candidate index.
        let mut best: Option<(usize, f64, SampleStats)> = None;
        for &k in &tested {
            let r = &cand_results[k];
            let objective = shaped(r, shift);
            let cs = SampleStats::of(&objective);
            let margin = match (cfg.abca, cfg.common_random_numbers) {
                (false, false) => welch_test(&cs, &current, alpha).margin,
                (false, true) => paired_test(&objective, &current_shaped, alpha).margin,
                (true, _) => cs.mean - current.mean,
            };
            let better = match &best {
                None => true,
                Some((_, bm, bs)) => margin > *bm || (margin == *bm && cs.mean > bs.mean),
            };
            if better {
                best = Some((k, margin, cs));
            }
        }
        if let Some((k, margin, _)) = best {
            let winner = cand_offset + k;
            let req = &proposal.evals[winner];
            report.best_candidate = Some(req.index);
            report.best_mean = SampleStats::of(&cand_results[k].returns).mean;
            report.best_margin = margin;
            report.accepted = cfg.abca || margin > 0.0;
            if report.accepted && cfg.confirm && !cfg.abca {
                // Not yet: the winner must pass again on fresh rollouts.
                report.accepted = false;
                let next = self.propose_confirmation(ctx, &proposal, winner);
                self.pending = Some(PendingConfirmation { round1: proposal, winner, current_shaped, report });
                return Next::Round(next);
            }
            if report.accepted {
                let (block, deltas, index) = (req.block_in(&proposal).to_vec(), req.deltas.clone(), req.index);
                cfg.accept(ctx, &mut self.geo, &block, &deltas, index);
                if !cfg.reevaluate_current {
                    self.carried_returns = Some(cand_results[k].returns.clone());
                }
            } else if !cfg.reevaluate_current {
                self.carried_returns = Some(current_returns);
            }
        }
        Next::Done(report)
    }

    /// The confirmation round has been answered.
    fn next_round(&mut self, ctx: &mut Ctx, _: &Proposal, results: &[EvalResult]) -> Next {
        let conf = self.pending.take().expect("a confirmation round is outstanding");
        let cfg = &self.search;
        let shift = ctx.shift;
        let mut report = conf.report;
        let fresh = results.last().expect("the winner's evaluation");
        let passed = !fresh.failed
            && match (cfg.common_random_numbers, results.first()) {
                (true, Some(cur)) if !cur.failed => {
                    paired_test(&shaped(fresh, shift), &shaped(cur, shift), cfg.alpha).margin > 0.0
                }
                (true, _) => false,
                (false, _) => {
                    let cur = SampleStats::of(&conf.current_shaped);
                    welch_test(&SampleStats::of(&shaped(fresh, shift)), &cur, cfg.alpha).margin > 0.0
                }
            };
        report.accepted = passed;
        report.confirmation_failed = !passed;
        if passed {
            let req = &conf.round1.evals[conf.winner];
            let (block, deltas, index) = (req.block_in(&conf.round1).to_vec(), req.deltas.clone(), req.index);
            cfg.accept(ctx, &mut self.geo, &block, &deltas, index);
        }
        Next::Done(report)
    }

    fn radius(&self) -> Option<f64> {
        self.geo.radius
    }

    fn state(&self) -> FixedState {
        FixedState {
            radius: self.geo.radius,
            last_step: self.geo.last_step.clone(),
            carried_returns: self.carried_returns.clone(),
        }
    }
}
