//! HDCA (paper Algorithm 3) and ABCA (Algorithm 2): block coordinate ascent by uniform random
//! search, with the paper's fixed evaluation (every candidate gets M rollouts and one test
//! against the current policy). The sequential mode lives in [`crate::screen`].
//!
//! Candidates: candidate j perturbs a block of c coordinates by Uniform(−s·m_j, s·m_j), with the
//! iteration's shared block (the paper) or a block of its own, m_j from the radius multipliers,
//! optionally in mirrored pairs, and optionally with the last accepted step as candidate n + 1
//! ([`crate::Geometry`]). The defaults reproduce the paper's draws exactly.

use crate::config::{Algorithm, Correction};
use crate::draws::{Stream, derive, kind};
use crate::optimizer::{Hdca, Stage};
use crate::proposal::{EvalRequest, EvalResult, Proposal, shaped};
use crate::report::IterationReport;
use crate::welch::{SampleStats, paired_test, welch_test};

/// The first round's verdict, kept while the confirmation round runs (fixed evaluation).
#[derive(Clone, Debug)]
pub(crate) struct PendingConfirmation {
    round1: Proposal,
    winner: usize,
    current_shaped: Vec<f64>,
    report: IterationReport,
}

/// An answered first round, after the stop rule.
pub(crate) struct FirstRound {
    pub proposal: Proposal,
    pub results: Vec<EvalResult>,
    pub report: IterationReport,
    /// The current policy's true and shaped returns (carried ones when not re-measured).
    pub current_returns: Vec<f64>,
    pub current_shaped: Vec<f64>,
    /// Position of the first candidate in `results` (0 when the current policy was not measured).
    pub cand_offset: usize,
}

/// The first round of an HDCA/ABCA iteration.
pub(crate) fn propose(opt: &Hdca) -> Proposal {
    opt.propose_candidates()
}

/// The update after the first round (fixed evaluation).
pub(crate) fn update(opt: &mut Hdca, first: FirstRound) -> IterationReport {
    opt.fixed_update(first)
}

impl Hdca {
    /// Candidate j's own block (empty: it uses the iteration's) and deltas.
    fn draw_candidate(&self, j: u64) -> (Vec<u32>, Vec<f64>) {
        let cfg = &self.state.config;
        let i = self.state.iteration;
        let g = &cfg.geometry;
        // A mirrored pair draws once, under its first member's number.
        let (draw, sign) =
            if g.antithetic { (j.div_ceil(2), if j.is_multiple_of(2) { -1.0 } else { 1.0 }) } else { (j, 1.0) };
        let block = if g.block_per_candidate {
            Stream::new(cfg.seed, &[kind::BLOCK, i, draw]).choose_distinct(self.state.params.len(), cfg.block_size)
        } else {
            Vec::new()
        };
        let s = self.radius() * g.radii[((draw - 1) % g.radii.len() as u64) as usize];
        // One stream per candidate: candidate j's perturbation does not depend on n.
        let mut rng = Stream::new(cfg.seed, &[kind::PERTURB, i, draw]);
        let deltas = (0..cfg.block_size)
            .map(|_| {
                let d = rng.uniform(-s, s);
                if sign < 0.0 { -d } else { d }
            })
            .collect();
        (block, deltas)
    }

    fn propose_candidates(&self) -> Proposal {
        let cfg = &self.state.config;
        let i = self.state.iteration;
        let block = Stream::new(cfg.seed, &[kind::BLOCK, i]).choose_distinct(self.state.params.len(), cfg.block_size);
        let screen = cfg.screening();
        let m = cfg.rollouts as u64;
        let mut evals = Vec::with_capacity(cfg.candidates + 2);
        // Screen-confirm: the candidates share the round's screening seeds, and the current
        // policy runs on those and on enough more for the stop rule's mean − std.
        let screen_seeds = crate::screen::round_seeds(cfg, i, 0);
        let cand_seeds = |me: &Self, j: u64| -> Vec<u64> {
            if screen {
                screen_seeds.clone()
            } else if cfg.common_random_numbers {
                me.rollout_seeds(0, 0..m)
            } else {
                me.rollout_seeds(j, 0..m)
            }
        };
        if cfg.reevaluate_current || self.state.carried_returns.is_none() {
            let seeds = if screen {
                let extra = m.saturating_sub(screen_seeds.len() as u64);
                screen_seeds.iter().copied().chain(self.rollout_seeds(0, 0..extra)).collect()
            } else {
                self.rollout_seeds(0, 0..m)
            };
            evals.push(EvalRequest { index: 0, deltas: Vec::new(), seeds, noise: None, block: Vec::new() });
        }
        for j in 1..=cfg.candidates as u64 {
            let (own, deltas) = self.draw_candidate(j);
            evals.push(EvalRequest { index: j as u32, deltas, seeds: cand_seeds(self, j), noise: None, block: own });
        }
        if cfg.geometry.momentum
            && let Some(step) = &self.state.last_step
        {
            let j = cfg.candidates as u64 + 1;
            evals.push(EvalRequest {
                index: j as u32,
                deltas: step.deltas.clone(),
                seeds: cand_seeds(self, j),
                noise: None,
                block: step.block.clone(),
            });
        }
        Proposal { iteration: i, block, evals, confirmation: false }
    }

    /// The confirmation round: the winner (and, with common random numbers, the current policy
    /// too, so the pair shares seeds) on fresh seeds no first-round evaluation used.
    fn propose_confirmation(&self, round1: &Proposal, winner: usize) -> Proposal {
        let cfg = &self.state.config;
        let i = round1.iteration;
        let fresh = |j: u64| -> Vec<u64> {
            (0..cfg.rollouts as u64).map(|m| derive(cfg.seed, &[kind::CONFIRM, i, j, m])).collect()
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

    /// The fixed evaluation's update (Algorithm 3's test, or ABCA's argmax), after the stop rule.
    fn fixed_update(&mut self, first: FirstRound) -> IterationReport {
        let FirstRound { proposal, results, mut report, current_returns, current_shaped, cand_offset } = first;
        let cfg = self.state.config.clone();
        let shift = cfg.objective.shift_per_step;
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
            let margin = match (cfg.algorithm, cfg.common_random_numbers) {
                (Algorithm::Hdca, false) => welch_test(&cs, &current, alpha).margin,
                (Algorithm::Hdca, true) => paired_test(&objective, &current_shaped, alpha).margin,
                _ => cs.mean - current.mean,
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
            report.accepted = match cfg.algorithm {
                Algorithm::Hdca => margin > 0.0,
                _ => true,
            };
            if report.accepted && cfg.confirm && cfg.algorithm == Algorithm::Hdca {
                // Not yet: the winner must pass again on fresh rollouts.
                report.accepted = false;
                let next = self.propose_confirmation(&proposal, winner);
                self.stage =
                    Stage::Confirm(Box::new(PendingConfirmation { round1: proposal, winner, current_shaped, report }));
                return self.next_round(next, None);
            }
            if report.accepted {
                let (block, deltas, index) = (req.block_in(&proposal).to_vec(), req.deltas.clone(), req.index);
                self.accept(&block, &deltas, index);
                if !cfg.reevaluate_current {
                    self.state.carried_returns = Some(cand_results[k].returns.clone());
                }
            } else if !cfg.reevaluate_current {
                self.state.carried_returns = Some(current_returns);
            }
        }
        self.finish_iteration(report)
    }

    pub(crate) fn after_confirmation(&mut self, conf: PendingConfirmation, results: &[EvalResult]) -> IterationReport {
        let cfg = self.state.config.clone();
        let shift = cfg.objective.shift_per_step;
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
            self.accept(&block, &deltas, index);
        }
        self.finish_iteration(report)
    }
}
