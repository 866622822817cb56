//! Augmented Random Search (Mania et al. 2018), V1 and V2-t, as a baseline on the same farm.
//!
//! N antithetic Gaussian directions θ ± ν·δ_k (one rollout each, both halves from the same
//! initial state), the top b directions by max(r⁺, r⁻), and the step
//! α/(b·σ_R)·Σ(r⁺ − r⁻)·δ_k with σ_R the standard deviation of the 2b returns used. V2 is ARS
//! with the policy's observation normalisation, whose statistics come from training rollouts
//! only. Returns are shaped by the run's objective and then by ARS's own per-step shift.
//!
//! **Restarts** (`race.on-track` > 0): the control for HDCA's racing branches ([`crate::race`]),
//! with the same on-track rule. Every `race.every` iterations, if the current policy's measured
//! mean lies below on-track × target × (its age / budget), ARS starts again from θ^0, its
//! observation statistics kept as a branch keeps them. Its age is the env steps since the run, or
//! its latest restart, began. ARS has no test, so it has one iterate and no race: a restart gives
//! up what the iterate had, where HDCA's leader never restarts.

use crate::baseline::{Pairs, antithetic_proposal, baseline_round, complete_pairs, mean};
pub use crate::config::ArsConfig;
use serde::{Deserialize, Serialize};

use crate::config::HdcaConfig;
use crate::dense::dense_noise;
use crate::method::{Ctx, FirstRound, Method, Next};
use crate::proposal::{EvalResult, Proposal};
use crate::report::{IterationReport, RaceReport};

/// What ARS carries between iterations: only what its restarts need (nothing is written for a
/// run without them, so its checkpoint is `{"kind": "ars"}` as before).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ArsState {
    /// θ^0, where a restart begins (recorded in the first iteration of a run with restarts).
    #[serde(default, skip_serializing_if = "Vec::is_empty", with = "crate::nonfinite::vec")]
    pub start: Vec<f64>,
    /// Restarts so far.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub restarts: u64,
    /// The run's env steps at the latest restart (the iterate's age is measured from there).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub began: u64,
}

fn is_zero(n: &u64) -> bool {
    *n == 0
}

/// ARS under the driver: its `[ars]` settings, and (with restarts) θ^0.
#[derive(Clone, Debug)]
pub(crate) struct Ars {
    cfg: ArsConfig,
    /// Rollouts of the current policy's measurement (reports and the stop rule only).
    rollouts: usize,
    /// The on-track line's factor, the checks' period, the target and the budget (restarts).
    on_track: f64,
    every: u64,
    target: Option<f64>,
    budget: Option<u64>,
    state: ArsState,
}

impl Ars {
    pub(crate) fn new(cfg: &HdcaConfig, state: ArsState) -> Self {
        Self {
            cfg: cfg.ars.clone(),
            rollouts: cfg.rollouts,
            on_track: cfg.race.on_track,
            every: cfg.race.every,
            target: cfg.termination.target,
            budget: cfg.termination.max_env_steps,
            state,
        }
    }

    /// Restart from θ^0 if the current policy measured below the on-track line at a check.
    fn restart(&mut self, ctx: &mut Ctx, measured: f64, report: &mut IterationReport) {
        let (Some(target), Some(budget)) = (self.target, self.budget) else { return };
        if self.on_track <= 0.0 || budget == 0 || !(ctx.iteration + 1).is_multiple_of(self.every) {
            return;
        }
        let age = ctx.env_steps.saturating_sub(self.state.began);
        let line = self.on_track * target * (age as f64 / budget as f64).min(1.0);
        let restarted = measured < line && self.state.start.len() == ctx.dim();
        if restarted {
            ctx.params.clone_from(&self.state.start);
            self.state.restarts += 1;
            self.state.began = ctx.env_steps;
        }
        let restarted = if restarted { vec![0] } else { Vec::new() };
        report.race = Some(RaceReport {
            branch: 0,
            branch_accepted: report.accepted,
            leader: 0,
            challenger: None,
            switched: false,
            margin: f64::NAN,
            restarted,
        });
    }
}

impl Ars {
    /// The settings ARS reads, beside those every method reads ([`HdcaConfig::reads`]).
    pub(crate) const READS: &'static [&'static str] = &["ars", "race.on_track", "race.every"];
}

impl Method for Ars {
    type State = ArsState;

    fn propose(&self, ctx: &Ctx) -> Proposal {
        antithetic_proposal(ctx, self.rollouts, self.cfg.directions, self.cfg.noise)
    }

    fn first_round(&mut self, ctx: &mut Ctx, first: FirstRound) -> Next {
        // θ^0: θ has not moved before ARS's first update (an iteration whose current policy
        // failed to run never reaches the method).
        if self.on_track > 0.0 && self.state.start.is_empty() {
            self.state.start = ctx.params.clone();
        }
        let measured = first.report.current.mean;
        let mut report = baseline_round(ctx, first, |ctx, proposal, results, report| {
            update(&self.cfg, ctx, proposal, results, report)
        });
        if self.on_track > 0.0 {
            self.restart(ctx, measured, &mut report);
        }
        Next::Done(report)
    }

    fn state(&self) -> ArsState {
        self.state.clone()
    }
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
