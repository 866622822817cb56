//! Augmented Random Search (Mania et al. 2018), V1 and V2-t, as a baseline on the same farm.
//!
//! N antithetic Gaussian directions θ ± ν·δ_k (one rollout each, both halves from the same
//! initial state), the top b directions by max(r⁺, r⁻), and the step
//! α/(b·σ_R)·Σ(r⁺ − r⁻)·δ_k with σ_R the standard deviation of the 2b returns used. V2 is ARS
//! with the policy's observation normalisation, whose statistics come from training rollouts
//! only. Returns are shaped by the run's objective and then by ARS's own per-step shift.

use crate::baseline::{Pairs, antithetic_proposal, baseline_round, complete_pairs, mean};
pub use crate::config::ArsConfig;
use crate::config::HdcaConfig;
use crate::dense::dense_noise;
use crate::method::{Ctx, FirstRound, Method, Next};
use crate::proposal::{EvalResult, Proposal};
use crate::report::IterationReport;

/// ARS under the driver: its `[ars]` settings, and nothing carried between iterations.
#[derive(Clone, Debug)]
pub(crate) struct Ars {
    cfg: ArsConfig,
    /// Rollouts of the current policy's measurement (reports and the stop rule only).
    rollouts: usize,
}

impl Ars {
    pub(crate) fn new(cfg: &HdcaConfig) -> Self {
        Self { cfg: cfg.ars.clone(), rollouts: cfg.rollouts }
    }
}

impl Ars {
    /// The settings ARS reads, beside those every method reads ([`HdcaConfig::reads`]).
    pub(crate) const READS: &'static [&'static str] = &["ars"];
}

impl Method for Ars {
    type State = ();

    fn propose(&self, ctx: &Ctx) -> Proposal {
        antithetic_proposal(ctx, self.rollouts, self.cfg.directions, self.cfg.noise)
    }

    fn first_round(&mut self, ctx: &mut Ctx, first: FirstRound) -> Next {
        Next::Done(baseline_round(ctx, first, |ctx, proposal, results, report| {
            update(&self.cfg, ctx, proposal, results, report)
        }))
    }

    fn state(&self) {}
}

fn update(a: &ArsConfig, ctx: &mut Ctx, proposal: &Proposal, results: &[EvalResult], report: &mut IterationReport) {
    let d = ctx.dim();
    let Pairs { ok, plus: rp, minus: rm } = complete_pairs(results, a.reward_shift);
    if ok.is_empty() {
        return;
    }
    let noise: Vec<Vec<f64>> = ok
        .iter()
        .map(|&k| dense_noise(&proposal.evals[1 + 2 * k].noise.expect("ARS requests carry noise"), d))
        .collect();
    let step = step(a, &rp, &rm, &noise);
    ctx.accept_dense(&step);
    report.accepted = true;
}

/// ARS's update from complete pairs: returns r⁺, r⁻ and the ν-scaled directions ν·δ_k of each
/// pair, the step α/(b·σ_R)·Σ_top (r⁺ − r⁻)·δ_k. Shared by `--algo ars` and HDCA's
/// chain-confirm candidates ([`crate::chain`]).
pub(crate) fn step(a: &ArsConfig, rp: &[f64], rm: &[f64], noise: &[Vec<f64>]) -> Vec<f64> {
    let d = noise.first().map_or(0, Vec::len);
    let mut step = vec![0.0; d];
    // Top b directions by max(r+, r-); ties keep the lower index.
    let mut order: Vec<usize> = (0..rp.len()).collect();
    order.sort_by(|&x, &y| rp[y].max(rm[y]).partial_cmp(&rp[x].max(rm[x])).unwrap().then(x.cmp(&y)));
    order.truncate(a.top.clamp(1, rp.len().max(1)));
    let used: Vec<f64> = order.iter().flat_map(|&x| [rp[x], rm[x]]).collect();
    let mu = mean(&used);
    let sigma_r = (used.iter().map(|r| (r - mu) * (r - mu)).sum::<f64>() / used.len() as f64).sqrt();
    let sigma_r = if sigma_r > 0.0 { sigma_r } else { 1.0 };
    for &x in &order {
        // noise[x] carries ν; ARS's update uses the unit direction δ.
        let w = (rp[x] - rm[x]) / a.noise;
        step.iter_mut().zip(&noise[x]).for_each(|(s, dv)| *s += w * dv);
    }
    let lr = a.step_size / (order.len() as f64 * sigma_r);
    step.iter_mut().for_each(|s| *s *= lr);
    step
}
