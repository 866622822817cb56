//! Gradientless descent with ball sampling (Golovin et al. 2019), as a baseline on the same farm.
//!
//! Candidate j is a uniform point in the ball of radius R·2^−((j−1) mod K) around θ; θ moves to
//! the best candidate if its mean (shaped) return beats the current policy's.

use crate::baseline::{baseline_round, current_request, mean, push};
pub use crate::config::GldConfig;
use crate::config::HdcaConfig;
use crate::dense::{DenseNoise, dense_noise};
use crate::draws::{derive, kind};
use crate::method::{Ctx, FirstRound, Method, Next};
use crate::proposal::{EvalResult, Proposal};
use crate::report::IterationReport;

/// GLD under the driver: its `[gld]` settings and `[hdca]`'s candidates and rollouts; nothing
/// carried between iterations.
#[derive(Clone, Debug)]
pub(crate) struct Gld {
    cfg: GldConfig,
    candidates: usize,
    rollouts: usize,
}

impl Gld {
    pub(crate) fn new(cfg: &HdcaConfig) -> Self {
        Self { cfg: cfg.gld.clone(), candidates: cfg.candidates, rollouts: cfg.rollouts }
    }
}

impl Gld {
    /// The settings GLD reads, beside those every method reads ([`HdcaConfig::reads`]).
    pub(crate) const READS: &'static [&'static str] = &["gld", "candidates"];
}

impl Method for Gld {
    type State = ();

    fn propose(&self, ctx: &Ctx) -> Proposal {
        let (g, i) = (&self.cfg, ctx.iteration);
        let mut evals = vec![current_request(ctx, self.rollouts)];
        for j in 1..=self.candidates as u64 {
            let radius = g.max_radius * 0.5f64.powi(((j - 1) % g.radii.max(1) as u64) as i32);
            let key = derive(ctx.seed, &[kind::PERTURB, i, j]);
            push(
                &mut evals,
                DenseNoise { seed: key, scale: radius, ball: true },
                ctx.rollout_seeds(j, 0..self.rollouts as u64),
            );
        }
        Proposal { iteration: i, block: vec![], evals, confirmation: false }
    }

    fn first_round(&mut self, ctx: &mut Ctx, first: FirstRound) -> Next {
        Next::Done(baseline_round(ctx, first, update))
    }

    fn state(&self) {}
}

fn update(ctx: &mut Ctx, proposal: &Proposal, results: &[EvalResult], report: &mut IterationReport) {
    let d = ctx.dim();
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
            ctx.accept_dense(&delta);
            report.accepted = true;
        }
    }
}
