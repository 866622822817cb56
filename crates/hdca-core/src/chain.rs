//! HDCA's chained evaluation (`evaluation = "chain-confirm"`): a candidate built by ARS steps,
//! accepted only by the test.
//!
//! One iteration, in ask/tell rounds:
//! 1. **Chain.** K = `chain.steps` rounds of N = `ars.directions` mirrored pairs around
//!    θ + o_k (o_0 = 0, see 3.), one rollout per pair on a seed both halves share, and
//!    o_{k+1} = o_k + ARS's step from those pairs (top b by max(r⁺, r⁻), scaled by α/(b·σ_R)),
//!    on the shaped return. The first round also measures the current policy for the stop rule.
//! 2. **Confirm.** θ + o_K and θ run on `screen.confirm-rollouts` seeds no chain round used. The
//!    candidate replaces θ only if a one-sided paired t-test at α passes on those data alone.
//! 3. **Carry** (`chain.carry`, off by default). A rejected chain is not thrown away: the
//!    next iteration's o_0 is its o_K (kept in the state, so checkpoints carry it), unless the
//!    mirror test on the same data says the candidate is worse than θ, or it failed to run.
//!    With `chain.carry-worse` a worse chain goes on too: the chain is then ARS's own
//!    iterate, and θ follows it only where the test says it is better.
//!
//! 4. **Statistics** (`chain.merge-stats`, off by default). Each round's observation
//!    statistics are merged into the run's when the round is answered, as ARS merges after each
//!    step, so the next round and the confirmation (θ too) run under the newest normalisation.
//!    Off, the iteration's rounds all run under the statistics it began with.
//!
//! 5. **Step size** (`chain.shrink` < 1, off by default). A chain the confirmation finds
//!    significantly worse than θ shortens the next chains' ARS steps by that factor; an
//!    acceptance lengthens them again, up to `ars.step-size`.
//!
//! 6. **Reset** (`chain.reset-after` = k, with `chain.carry-worse`; off by default). After k
//!    chains in a row that tested significantly worse than θ, the next starts from θ again.
//!
//! 7. **The end's verified stop** (`chain.verify-end`, off by default). A rejected chain's end
//!    whose confirmation rollouts pass the stop rule's screen is verified as θ would be, and
//!    the run stops there if it passes. θ is the certified policy, the chain ARS's iterate; this
//!    lets the verified stop see either, as it sees ARS's iterate.
//!
//! 8. **Generator** (`chain.generator`, "ars" by default). With "cmaes" a chain round is one
//!    CMA-ES generation around the chain's mean θ + o_k (`[cmaes]`: λ candidates, each on
//!    `cmaes.rollouts` seeds of its own), and o_{k+1} = o_k + σ·y_w, the generation's step of
//!    the mean. σ, the paths and the covariance are the chain's: checkpointed in the state and
//!    kept across iterations, rejections and acceptances (an accepted θ is the chain's mean).
//!    On a task without local traps CMA-ES's learned metric moves much faster than isotropic
//!    steps (HalfCheetah, docs/reproduction.md); the test still gates θ.
//!
//! With `reexpress` (and the policy's bias) the statistics rewrite θ's first layer so that its
//! function is unchanged when they move; the carried chain's offset is rewritten the same way
//! (the map is linear), so θ + o keeps its function too.
//!
//! Why: near Hopper's top a random candidate of any radius is worse, and a single ARS-sized step
//! improves too little for a few paired rollouts to show it; K steps along ARS's estimates add up
//! to an improvement the test can see. As in [`crate::screen`], the confirmation data are
//! independent of how the candidate was built, so a candidate that is not better is accepted
//! with probability at most α. What the test costs is the confirmation's 2 × confirm-rollouts
//! rollouts per K·2N, and a rejected chain's rollouts.

use serde::{Deserialize, Serialize};

use crate::ars::ArsConfig;
use crate::cmaes::{Cmaes, CmaesState};
use crate::config::{ChainConfig, Generator, HdcaConfig, ScreenConfig};
use crate::confirm;
use crate::dense::{DenseNoise, dense_noise};
use crate::draws::{derive, kind};
use crate::hdca::Search;
use crate::method::{Ctx, FirstRound, Method, Next};
use crate::proposal::{EvalRequest, EvalResult, Proposal, shaped, shaped_results};
use crate::report::IterationReport;

/// What chain-confirm carries between iterations.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ChainState {
    /// `chain.carry`: where a rejected chain ended, relative to θ (the next chain's o_0).
    #[serde(default, with = "crate::nonfinite::option_vec")]
    pub offset: Option<Vec<f64>>,
    /// `chain.shrink`: the next chain's ARS step size as a multiple of `ars.step-size`
    /// (None: 1).
    #[serde(default, with = "crate::nonfinite::option")]
    pub scale: Option<f64>,
    /// The base search radius of the reports. Only `geometry.adapt-radius` moves it, on an
    /// acceptance, as for a fixed-evaluation candidate 1; no chain reads it.
    #[serde(default, with = "crate::nonfinite::option")]
    pub radius: Option<f64>,
    /// `chain.reset-after`: chains in a row that tested significantly worse than θ (left out
    /// of the checkpoint at 0, so states without the setting keep their bytes).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub worse_streak: u64,
    /// `chain.generator = "cmaes"`: the chain's CMA-ES state (σ, paths, covariance; its mean is
    /// θ + offset). Left out of the checkpoint otherwise.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cmaes: Option<CmaesState>,
}

fn is_zero(n: &u64) -> bool {
    *n == 0
}

/// HDCA with `evaluation = "chain-confirm"`.
#[derive(Clone, Debug)]
pub(crate) struct ChainConfirm {
    ars: ArsConfig,
    screen: ScreenConfig,
    cfg: ChainConfig,
    alpha: f64,
    /// The current policy's rollouts in the first round (the stop rule's).
    rollouts: usize,
    /// The radius rule of the reports ([`ChainState::radius`]).
    search: Search,
    state: ChainState,
    /// `chain.generator = "cmaes"`: the chain's CMA-ES (its state is taken into `state` at
    /// each snapshot).
    cma: Option<Box<Cmaes>>,
    /// The chain under way.
    chain: Option<Chain>,
}

impl ChainConfirm {
    pub(crate) fn new(cfg: &HdcaConfig, mut state: ChainState) -> Self {
        let cma = (cfg.chain.generator == Generator::Cmaes)
            .then(|| Box::new(Cmaes::new(cfg, state.cmaes.take().unwrap_or_default())));
        Self {
            ars: cfg.ars.clone(),
            screen: cfg.screen.clone(),
            cfg: cfg.chain.clone(),
            alpha: cfg.alpha,
            rollouts: cfg.rollouts,
            search: Search::new(cfg),
            state,
            cma,
            chain: None,
        }
    }

    /// o_0: θ itself, or (`chain.carry`) where the last rejected chain ended.
    fn origin(&self, d: usize) -> Vec<f64> {
        match &self.state.offset {
            Some(o) if self.cfg.carry && o.len() == d => o.clone(),
            _ => vec![0.0; d],
        }
    }

    /// Round k's N pairs θ + o_k ± ν·δ, as block deltas over every coordinate (the wire carries
    /// a block or a dense seed, not both). Indices 1..=2N in pair order.
    fn pairs_round(&self, ctx: &Ctx, k: u64, offset: &[f64]) -> Proposal {
        if let Some(cma) = &self.cma {
            return generation_round(cma, ctx, k, offset);
        }
        let (i, d) = (ctx.iteration, offset.len());
        let mut evals = Vec::with_capacity(2 * self.ars.directions + 1);
        for p in 0..self.ars.directions as u64 {
            let delta = self.pair_noise(ctx, k, p);
            let seeds = vec![derive(ctx.seed, &[kind::SCREEN, i, k, p])];
            for (j, sign) in [(1, 1.0), (2, -1.0)] {
                evals.push(EvalRequest {
                    index: (2 * p + j) as u32,
                    deltas: offset.iter().zip(&delta).map(|(o, x)| o + sign * x).collect(),
                    seeds: seeds.clone(),
                    noise: None,
                    block: (0..d as u32).collect(),
                });
            }
        }
        Proposal { iteration: i, block: Vec::new(), evals, confirmation: false }
    }

    /// ν·δ of pair p in chain round k.
    fn pair_noise(&self, ctx: &Ctx, k: u64, p: u64) -> Vec<f64> {
        let key = derive(ctx.seed, &[kind::PERTURB, ctx.iteration, k, p]);
        dense_noise(&DenseNoise { seed: key, scale: self.ars.noise, ball: false }, ctx.dim())
    }

    /// The current chains' ARS step size as a multiple of `ars.step-size`.
    fn scale(&self) -> f64 {
        self.state.scale.unwrap_or(1.0)
    }

    /// ARS's step from a round's pairs (a pair with a failed half is dropped; a round without a
    /// complete pair does not move the chain), then the next round.
    fn step_then_advance(&mut self, ctx: &Ctx, mut c: Chain, results: &[EvalResult]) -> Next {
        let shift = ctx.shift;
        if let Some(cma) = self.cma.as_mut() {
            let shaped = shaped_results(results, shift);
            let generation = [ctx.iteration, c.steps_done as u64];
            if let (_, Some(step)) = cma.tell(c.offset.len(), ctx.seed, &generation, &shaped) {
                c.offset.iter_mut().zip(&step).for_each(|(o, s)| *o += s);
            }
            return self.advance(ctx, c);
        }
        let (mut rp, mut rm, mut noise) = (Vec::new(), Vec::new(), Vec::new());
        debug_assert_eq!(results.len(), 2 * self.ars.directions);
        for (p, res) in results.chunks(2).enumerate() {
            if res[0].failed || res[1].failed {
                continue;
            }
            let ret = |r: &EvalResult| shaped(r, shift)[0] - self.ars.reward_shift * r.steps[0] as f64;
            rp.push(ret(&res[0]));
            rm.push(ret(&res[1]));
            // Regenerated, not taken as deltas − o_k, which would round.
            noise.push(self.pair_noise(ctx, c.steps_done as u64, p as u64));
        }
        if !rp.is_empty() {
            let ars = ArsConfig { step_size: self.ars.step_size * self.scale(), ..self.ars.clone() };
            let step = crate::ars::step(&ars, &rp, &rm, &noise);
            c.offset.iter_mut().zip(&step).for_each(|(o, s)| *o += s);
        }
        self.advance(ctx, c)
    }

    /// A chain round has moved the chain: the next round, or the confirmation after the last.
    fn advance(&mut self, ctx: &Ctx, mut c: Chain) -> Next {
        c.steps_done += 1;
        let i = c.report.iteration;
        if c.steps_done < self.cfg.steps {
            let next = self.pairs_round(ctx, c.steps_done as u64, &c.offset);
            self.chain = Some(c);
            return Next::Round(next);
        }
        if c.offset.iter().all(|&o| o == 0.0) {
            // No round had a complete pair: nothing to test.
            return Next::Done(c.report);
        }
        let d = c.offset.len() as u32;
        let candidate =
            EvalRequest { index: 1, deltas: c.offset.clone(), seeds: vec![], noise: None, block: (0..d).collect() };
        let next = confirm::round(ctx.seed, i, self.screen.confirm_rollouts, Vec::new(), candidate);
        c.confirming = true;
        self.chain = Some(c);
        Next::Round(next)
    }

    /// The confirmation round has been answered.
    fn after_confirmation(&mut self, ctx: &mut Ctx, mut c: Chain, results: &[EvalResult]) -> Next {
        let shift = ctx.shift;
        c.report.best_candidate = Some(1);
        let (cur, cand) = (&results[0], &results[1]);
        if cur.failed || cand.failed {
            c.report.confirmation_failed = true;
            if cand.failed {
                self.state.offset = None; // a candidate that cannot be measured is not continued
            }
            return Next::Done(c.report);
        }
        let current = shaped(cur, shift);
        let shrink = self.cfg.shrink;
        if confirm::decide(self.alpha, shift, &current, cand, &mut c.report) {
            let block: Vec<u32> = (0..c.offset.len() as u32).collect();
            ctx.accept_sparse(&block, &c.offset);
            self.search.adapt_radius(&mut self.state.radius, 1);
            self.state.offset = None;
            self.state.worse_streak = 0;
            if shrink < 1.0 {
                self.state.scale = Some((self.scale() / shrink).min(1.0));
            }
            return Next::Done(c.report);
        }
        // The end of a rejected chain, for `chain.verify-end` (the chain's offset may be
        // carried into the state below).
        let end = self.cfg.verify_end.then(|| (c.offset.clone(), cand.returns.clone()));
        if self.cfg.carry || shrink < 1.0 {
            // Continue the rejected chain unless the same data say it is worse than θ; a worse
            // one also shortens the next chains' steps.
            let worse = confirm::worse(self.alpha, shift, &current, cand);
            if self.cfg.carry {
                let mut keep = !worse || self.cfg.carry_worse;
                if self.cfg.reset_after > 0 {
                    self.state.worse_streak = if worse { self.state.worse_streak + 1 } else { 0 };
                    if self.state.worse_streak >= self.cfg.reset_after {
                        // k worse verdicts in a row: this chain is given up on, from θ again.
                        keep = false;
                        self.state.worse_streak = 0;
                    }
                }
                self.state.offset = if keep { Some(c.offset) } else { None };
            }
            if worse && shrink < 1.0 {
                self.state.scale = Some((self.scale() * shrink).max(MIN_SCALE));
            }
        }
        match end {
            Some((offset, returns)) => Next::DoneOrVerify { report: c.report, offset, returns },
            None => Next::Done(c.report),
        }
    }
}

impl ChainConfirm {
    /// The settings chain-confirm reads, beside those every method reads
    /// ([`HdcaConfig::reads`]) and its generator's section ([`ChainConfirm::generator_reads`]).
    /// Its one candidate comes from the chain, so `[hdca]`'s candidate settings, `[geometry]`
    /// (but for the reported radius) and the screening rounds have no effect.
    pub(crate) const READS: &'static [&'static str] = &[
        "alpha",
        "reevaluate_current",
        "evaluation",
        "normalize_until",
        "reexpress",
        "screen.confirm_rollouts",
        "chain",
        "race.branches",
    ];

    /// The section that moves the chain: `[ars]`, or `[cmaes]` with `chain.generator = "cmaes"`.
    pub(crate) fn generator_reads(cfg: &HdcaConfig) -> &'static [&'static str] {
        match cfg.chain.generator {
            Generator::Ars => &["ars"],
            Generator::Cmaes => &["cmaes"],
        }
    }
}

/// Round k of a CMA-ES chain: the generation's λ candidates around the chain's mean θ + o_k,
/// each on `cmaes.rollouts` seeds of its own (no chain round, confirmation or race uses them).
/// Indices 1..=λ.
fn generation_round(cma: &Cmaes, ctx: &Ctx, k: u64, offset: &[f64]) -> Proposal {
    let (i, d) = (ctx.iteration, offset.len());
    let rollouts = cma.rollouts_per_candidate() as u64;
    let evals = cma
        .candidates(d, ctx.seed, &[i, k])
        .into_iter()
        .enumerate()
        .map(|(p, step)| {
            let p = p as u64;
            EvalRequest {
                index: p as u32 + 1,
                deltas: offset.iter().zip(&step).map(|(o, s)| o + s).collect(),
                seeds: (0..rollouts).map(|m| derive(ctx.seed, &[kind::SCREEN, i, k, p, m])).collect(),
                noise: None,
                block: (0..d as u32).collect(),
            }
        })
        .collect();
    Proposal { iteration: i, block: Vec::new(), evals, confirmation: false }
}

impl Method for ChainConfirm {
    type State = ChainState;

    /// The first round: the current policy's M rollouts, then the first round of pairs around θ.
    fn propose(&self, ctx: &Ctx) -> Proposal {
        let current = EvalRequest {
            index: 0,
            deltas: Vec::new(),
            seeds: ctx.rollout_seeds(0, 0..self.rollouts as u64),
            noise: None,
            block: Vec::new(),
        };
        let mut p = self.pairs_round(ctx, 0, &self.origin(ctx.dim()));
        p.evals.insert(0, current);
        p
    }

    /// The first round has been answered (and the stop rule applied): take the first step.
    fn first_round(&mut self, ctx: &mut Ctx, first: FirstRound) -> Next {
        let c = Chain { offset: self.origin(ctx.dim()), steps_done: 0, confirming: false, report: first.report };
        self.step_then_advance(ctx, c, &first.results[1..])
    }

    /// A chain or confirmation round has been answered.
    fn next_round(&mut self, ctx: &mut Ctx, _: &Proposal, results: &[EvalResult]) -> Next {
        let c = self.chain.take().expect("a chain round is outstanding");
        if c.confirming { self.after_confirmation(ctx, c, results) } else { self.step_then_advance(ctx, c, results) }
    }

    fn radius(&self) -> Option<f64> {
        self.state.radius
    }

    fn merges_round_stats(&self) -> bool {
        self.cfg.merge_stats
    }

    /// The carried chain, and (with `chain.merge-stats`) the chain under way, are offsets from
    /// θ: re-expressed with it, θ + o keeps its function.
    fn reexpress(&mut self, f: &dyn Fn(&mut [f64])) {
        if let Some(o) = self.state.offset.as_mut() {
            f(o);
        }
        if let Some(c) = self.chain.as_mut() {
            f(&mut c.offset);
        }
    }

    fn end_accepted(&mut self) {
        self.state.offset = None;
        self.state.worse_streak = 0;
    }

    fn state(&self) -> ChainState {
        ChainState { cmaes: self.cma.as_ref().map(|c| c.state()), ..self.state.clone() }
    }
}

/// An iteration between its rounds.
#[derive(Clone, Debug)]
struct Chain {
    /// o_k: where the chain has got to, relative to θ (all coordinates).
    offset: Vec<f64>,
    /// Chain rounds answered so far.
    steps_done: usize,
    /// The confirmation round has been asked for.
    confirming: bool,
    /// The report begun in the first round (the current policy's statistics).
    report: IterationReport,
}

/// The smallest step-size multiple `chain.shrink` goes down to.
const MIN_SCALE: f64 = 0.05;
