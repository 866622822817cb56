//! Racing branches (`race.branches` = B > 1, with `evaluation = "chain-confirm"`): restarts and
//! the choice among branches decided by tests.
//!
//! Each branch is a chain-confirm search ([`crate::chain`]) with a certified θ_b of its own: θ_b
//! moves only when that branch's confirmation test passes. Iteration i advances branch i mod B
//! (its chain rounds and its confirmation). The run's θ, the policy the stop rule measures and a
//! checkpoint's policy, is the leader's θ_b.
//!
//! Every `race.every` iterations, after that iteration's branch:
//! 1. **Race.** The leader and a challenger, the other branch whose θ_b measured best on its
//!    latest confirmation, run on `race.rollouts` fresh paired seeds of their own. The
//!    challenger becomes the leader (θ moves to its θ_b) only if a one-sided paired t-test at α
//!    on those data says it is better. The seeds depend on the iteration only and the challenger
//!    is chosen from earlier data, so a challenger that is not better takes over with
//!    probability at most α per race, whatever B is.
//! 2. **Restart** (`race.on-track` > 0). A branch other than the leader whose latest measured
//!    mean lies below the on-track line, on-track × target × (its age / budget), starts
//!    again: from θ^0 (`race.restart = "scratch"`) or from the leader's θ ("incumbent"), with a
//!    fresh chain. A branch's age is the run's env steps since the branch began (the branches
//!    share them, as they share the budget), so a restarted branch is held to a line that starts
//!    at 0 again. Nothing the run's θ holds is given up: the leader never restarts.
//!
//! Why: which seeds fail on HalfCheetah depends on the basin a run falls into, and restarts read
//! off the archive would succeed 0.73 of the time for HDCA (issue 30). HDCA's test can do what ARS
//! cannot: tell which of several searches is ahead, and move the run's policy only when that is
//! significant.
//!
//! A branch's rounds are the chain's rounds shifted to θ_b: each of their evaluations carries
//! θ_b − θ + its own deltas over every coordinate (the first round's measurement of the run's θ,
//! for the stop rule, stays as it is). The leader's are not shifted, so B = 1 is chain-confirm
//! itself, and is run as such (this module is not used).

use serde::{Deserialize, Serialize};

use crate::chain::{ChainConfirm, ChainState};
use crate::config::{HdcaConfig, RaceConfig, RaceRestart};
use crate::draws::{derive, kind};
use crate::method::{Ctx, FirstRound, Method, Next};
use crate::proposal::{EvalRequest, EvalResult, Proposal, candidate_params, shaped};
use crate::report::{IterationReport, RaceReport};
use crate::welch::{SampleStats, paired_test};

/// What a race carries between iterations.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RaceState {
    /// θ^0, where a branch restarted from scratch begins (empty until the first iteration).
    #[serde(default, with = "crate::nonfinite::vec")]
    pub start: Vec<f64>,
    /// The branches (empty until the first iteration, when each begins at θ^0).
    #[serde(default)]
    pub branches: Vec<BranchState>,
    /// The branch whose θ_b is the run's θ.
    #[serde(default)]
    pub leader: usize,
    /// Races a challenger won.
    #[serde(default)]
    pub switches: u64,
    /// Branches restarted.
    #[serde(default)]
    pub restarts: u64,
}

/// One branch of a race.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct BranchState {
    /// θ_b, the branch's certified policy.
    #[serde(with = "crate::nonfinite::vec")]
    pub params: Vec<f64>,
    /// Its chain's state (the carried chain, relative to θ_b).
    pub chain: ChainState,
    /// θ_b's mean true return on its latest confirmation (None: not measured since it began).
    #[serde(default, with = "crate::nonfinite::option")]
    pub last_mean: Option<f64>,
    /// The run's env steps when the branch began (its age is measured from there).
    #[serde(default)]
    pub began: u64,
}

/// HDCA's chain-confirm with racing branches.
#[derive(Clone, Debug)]
pub(crate) struct Race {
    hdca: HdcaConfig,
    cfg: RaceConfig,
    alpha: f64,
    state: RaceState,
    /// One chain per branch (their states are snapshotted into `state` by [`Method::state`]).
    chains: Vec<ChainConfirm>,
    /// The iteration under way.
    now: Option<Now>,
    /// A policy the workers measured becomes θ_b (or θ) bit for bit: built from the run's θ and
    /// the request's deltas as the workers built it. Not with `chain.merge-stats` and
    /// `reexpress`, where the statistics (and so θ) may be rewritten between the measurement and
    /// the decision: the rewritten branch is then kept, as chain-confirm keeps it.
    exact: bool,
}

/// An iteration between its rounds.
#[derive(Clone, Debug)]
struct Now {
    /// The branch this iteration advances.
    branch: usize,
    /// θ_b's and the candidate's means on the branch's confirmation, once answered.
    confirmed: Option<(Option<f64>, Option<f64>)>,
    /// The branch's answer and the challenger, once given, while the race round runs.
    done: Option<(Done, usize)>,
}

/// A branch's last answer of an iteration: its report, and (`chain.verify-end`) its chain's end
/// relative to θ_b with the end's returns.
#[derive(Clone, Debug)]
struct Done {
    report: IterationReport,
    end: Option<(Vec<f64>, Vec<f64>)>,
    /// The branch's own confirmation accepted (θ_b moved).
    branch_accepted: bool,
}

impl Race {
    pub(crate) fn new(cfg: &HdcaConfig, state: RaceState) -> Self {
        let b = cfg.race.branches;
        let chains = (0..b)
            .map(|k| ChainConfirm::new(cfg, state.branches.get(k).map(|s| s.chain.clone()).unwrap_or_default()))
            .collect();
        let exact = !(cfg.chain.merge_stats && cfg.reexpress.is_some());
        Self { hdca: cfg.clone(), cfg: cfg.race.clone(), alpha: cfg.alpha, state, chains, now: None, exact }
    }

    /// The settings a race reads beside chain-confirm's.
    pub(crate) const READS: &'static [&'static str] = &["race"];

    fn active(&self, iteration: u64) -> usize {
        (iteration % self.cfg.branches as u64) as usize
    }

    /// Every branch begins at θ^0, in the first iteration.
    fn begin(&mut self, params: &[f64]) {
        if self.state.branches.len() != self.cfg.branches {
            self.state.start = params.to_vec();
            self.state.branches = (0..self.cfg.branches)
                .map(|_| BranchState {
                    params: params.to_vec(),
                    chain: ChainState::default(),
                    last_mean: None,
                    began: 0,
                })
                .collect();
            self.state.leader = 0;
        }
    }

    /// θ_b, or the run's θ before the branches begin.
    fn params_of<'a>(&'a self, b: usize, theta: &'a [f64]) -> &'a [f64] {
        self.state.branches.get(b).map_or(theta, |s| &s.params)
    }

    /// Shift a branch's round to θ_b (see the module doc); the leader's stays as it is.
    fn shift(&self, b: usize, theta: &[f64], mut p: Proposal, first: bool) -> Proposal {
        if b == self.state.leader || self.state.branches.is_empty() {
            return p;
        }
        let diff: Vec<f64> = self.params_of(b, theta).iter().zip(theta).map(|(x, t)| x - t).collect();
        let all: Vec<u32> = (0..diff.len() as u32).collect();
        for e in &mut p.evals {
            if first && e.index == 0 {
                continue; // the stop rule's measurement of the run's θ
            }
            if e.deltas.is_empty() {
                e.deltas = diff.clone();
            } else {
                debug_assert!(e.block == all, "a chain's rounds cover every coordinate");
                e.deltas.iter_mut().zip(&diff).for_each(|(d, x)| *d += x);
            }
            e.block = all.clone();
        }
        p
    }

    /// Run `f` on branch b's chain with a view of the run in which θ is θ_b (the leader's is
    /// the run's θ itself, kept equal to θ_b).
    fn on_branch<T>(&mut self, ctx: &mut Ctx, b: usize, f: impl FnOnce(&mut ChainConfirm, &mut Ctx) -> T) -> T {
        if b == self.state.leader {
            let out = f(&mut self.chains[b], ctx);
            self.state.branches[b].params.clone_from(ctx.params);
            return out;
        }
        let mut params = std::mem::take(&mut self.state.branches[b].params);
        // θ does not move when another branch's θ_b does: the run's count of updates stays.
        let mut accepted = 0;
        let out = f(&mut self.chains[b], &mut ctx.with(&mut params, &mut accepted));
        self.state.branches[b].params = params;
        out
    }

    /// The branch answered: shift its next round, or end its part of the iteration.
    fn branch_answered(&mut self, ctx: &mut Ctx, b: usize, next: Next) -> Next {
        let mut done = match next {
            Next::Round(p) => return Next::Round(self.shift(b, ctx.params, p, false)),
            Next::Done(report) => Done { report, end: None, branch_accepted: false },
            Next::DoneOrVerify { report, offset, returns } => {
                Done { report, end: Some((offset, returns)), branch_accepted: false }
            }
        };
        done.branch_accepted = done.report.accepted;
        if b != self.state.leader {
            done.report.accepted = false; // θ_b moved, not θ
        }
        let now = self.now.as_mut().expect("an iteration is under way");
        if let Some((current, candidate)) = now.confirmed {
            let m = if done.branch_accepted { candidate } else { current };
            if m.is_some() {
                self.state.branches[b].last_mean = m;
            }
        }
        if b == self.state.leader && done.report.current.n > 0 {
            // The leader's θ was measured in the first round too; its latest measurement counts.
            if self.state.branches[b].last_mean.is_none() {
                self.state.branches[b].last_mean = Some(done.report.current.mean);
            }
        }
        let due = (ctx.iteration + 1).is_multiple_of(self.cfg.every);
        match self.challenger().filter(|_| due) {
            Some(c) => {
                let p = self.race_round(ctx, c);
                self.now.as_mut().expect("under way").done = Some((done, c));
                Next::Round(p)
            }
            None => {
                // A race is due but no other branch has been measured: the restarts still are.
                let restarted = if due { self.restarts(ctx) } else { Vec::new() };
                let race = RaceReport {
                    branch: b,
                    branch_accepted: done.branch_accepted,
                    leader: self.state.leader,
                    challenger: None,
                    switched: false,
                    margin: f64::NAN,
                    restarted,
                };
                self.finish(ctx, b, done, race)
            }
        }
    }

    /// The race round of the leader against challenger `c`, on fresh seeds of its own.
    fn race_round(&self, ctx: &Ctx, c: usize) -> Proposal {
        let i = ctx.iteration;
        let seeds: Vec<u64> = (0..self.cfg.rollouts as u64).map(|m| derive(ctx.seed, &[kind::RACE, i, m])).collect();
        let diff: Vec<f64> = self.state.branches[c].params.iter().zip(ctx.params.iter()).map(|(x, t)| x - t).collect();
        let evals = vec![
            EvalRequest { index: 0, deltas: vec![], seeds: seeds.clone(), noise: None, block: vec![] },
            EvalRequest { index: 1, block: (0..diff.len() as u32).collect(), deltas: diff, seeds, noise: None },
        ];
        Proposal { iteration: i, block: Vec::new(), evals, confirmation: true }
    }

    /// The branch other than the leader whose θ_b measured best (the lowest index on a tie).
    fn challenger(&self) -> Option<usize> {
        let mut best: Option<(usize, f64)> = None;
        for (k, s) in self.state.branches.iter().enumerate() {
            if k == self.state.leader {
                continue;
            }
            if let Some(m) = s.last_mean
                && best.is_none_or(|(_, b)| m > b)
            {
                best = Some((k, m));
            }
        }
        best.map(|(k, _)| k)
    }

    /// The race round has been answered: the challenger takes over only on a passed test.
    fn after_race(&mut self, ctx: &mut Ctx, proposal: &Proposal, results: &[EvalResult]) -> Next {
        let now = self.now.as_mut().expect("under way");
        let b = now.branch;
        let (mut done, c) = now.done.take().expect("the branch answered before the race");
        let (leader, challenger) = (&results[0], &results[1]);
        let mut margin = f64::NAN;
        let mut switched = false;
        if !(leader.failed || challenger.failed) {
            let test = paired_test(&shaped(challenger, ctx.shift), &shaped(leader, ctx.shift), self.alpha);
            margin = test.margin;
            // The race's own fresh means are the latest measurements of both.
            self.state.branches[self.state.leader].last_mean = Some(SampleStats::of(&leader.returns).mean);
            self.state.branches[c].last_mean = Some(SampleStats::of(&challenger.returns).mean);
            if test.margin > 0.0 {
                self.state.leader = c;
                if self.exact {
                    // What the race measured: θ plus the challenger's request, as workers add it.
                    let measured = candidate_params(ctx.params, proposal, &proposal.evals[1]);
                    self.state.branches[c].params.clone_from(&measured);
                }
                ctx.params.clone_from(&self.state.branches[c].params);
                *ctx.accepted += 1;
                self.state.switches += 1;
                switched = true;
                done.report.accepted = true;
            }
        }
        let restarted = self.restarts(ctx);
        let race = RaceReport {
            branch: b,
            branch_accepted: done.branch_accepted,
            leader: self.state.leader,
            challenger: Some(c),
            switched,
            margin,
            restarted,
        };
        self.finish(ctx, b, done, race)
    }

    /// Restart the branches below the on-track line; returns them.
    fn restarts(&mut self, ctx: &Ctx) -> Vec<usize> {
        let (Some(target), Some(budget)) = (self.hdca.termination.target, self.hdca.termination.max_env_steps) else {
            return Vec::new();
        };
        if self.cfg.on_track <= 0.0 || budget == 0 {
            return Vec::new();
        }
        let line = |began: u64| {
            self.cfg.on_track * target * (ctx.env_steps.saturating_sub(began) as f64 / budget as f64).min(1.0)
        };
        let mut out = Vec::new();
        for k in 0..self.state.branches.len() {
            let b = &self.state.branches[k];
            if k == self.state.leader || b.last_mean.is_none_or(|m| m >= line(b.began)) {
                continue;
            }
            let from = match self.cfg.restart {
                RaceRestart::Scratch => self.state.start.clone(),
                RaceRestart::Incumbent => ctx.params.to_vec(),
            };
            self.state.branches[k] =
                BranchState { params: from, chain: ChainState::default(), last_mean: None, began: ctx.env_steps };
            self.chains[k] = ChainConfirm::new(&self.hdca, ChainState::default());
            self.state.restarts += 1;
            out.push(k);
        }
        out
    }

    /// End the iteration. A chain's end (relative to θ_b) becomes relative to the run's θ; it
    /// is verified only if it is still the policy its confirmation measured: not when θ moved
    /// to another branch in this iteration's race, nor when its own branch was restarted.
    fn finish(&mut self, ctx: &Ctx, b: usize, done: Done, race: RaceReport) -> Next {
        self.now = None;
        let Done { mut report, end, .. } = done;
        let measured = !race.switched && !race.restarted.contains(&b);
        report.race = Some(race);
        match end.filter(|_| measured) {
            Some((offset, returns)) if b == self.state.leader => {
                self.now = Some(Now { branch: b, confirmed: None, done: None });
                Next::DoneOrVerify { report, offset, returns }
            }
            Some((offset, returns)) => {
                let offset = self
                    .params_of(b, ctx.params)
                    .iter()
                    .zip(ctx.params.iter())
                    .zip(&offset)
                    .map(|((x, t), o)| (x - t) + o)
                    .collect();
                self.now = Some(Now { branch: b, confirmed: None, done: None });
                Next::DoneOrVerify { report, offset, returns }
            }
            None => Next::Done(report),
        }
    }
}

impl Method for Race {
    type State = RaceState;

    fn propose(&self, ctx: &Ctx) -> Proposal {
        let b = self.active(ctx.iteration);
        let mut theta = self.params_of(b, ctx.params).to_vec();
        let mut accepted = 0;
        let p = self.chains[b].propose(&ctx.with(&mut theta, &mut accepted));
        self.shift(b, ctx.params, p, true)
    }

    fn first_round(&mut self, ctx: &mut Ctx, first: FirstRound) -> Next {
        self.begin(ctx.params);
        let b = self.active(ctx.iteration);
        self.now = Some(Now { branch: b, confirmed: None, done: None });
        let next = self.on_branch(ctx, b, |chain, view| chain.first_round(view, first));
        self.branch_answered(ctx, b, next)
    }

    fn next_round(&mut self, ctx: &mut Ctx, proposal: &Proposal, results: &[EvalResult]) -> Next {
        let now = self.now.as_mut().expect("a round of this iteration is outstanding");
        if now.done.is_some() {
            return self.after_race(ctx, proposal, results);
        }
        let b = now.branch;
        let confirming = proposal.confirmation && results.len() == 2;
        if confirming {
            let mean = |r: &EvalResult| (!r.failed).then(|| SampleStats::of(&r.returns).mean);
            now.confirmed = Some((mean(&results[0]), mean(&results[1])));
        }
        let before =
            (b != self.state.leader && self.exact && confirming).then(|| self.state.branches[b].params.clone());
        let next = self.on_branch(ctx, b, |chain, view| chain.next_round(view, proposal, results));
        if let Some(before) = before
            && before != self.state.branches[b].params
        {
            // Accepted: θ_b becomes what the workers measured, θ plus the shifted candidate.
            self.state.branches[b].params = candidate_params(ctx.params, proposal, &proposal.evals[1]);
        }
        self.branch_answered(ctx, b, next)
    }

    fn merges_round_stats(&self) -> bool {
        self.hdca.chain.merge_stats
    }

    /// Every θ_b and chain, and the end a race round holds back. θ^0 is kept as it is: a
    /// restart from scratch begins at θ^0's parameters.
    fn reexpress(&mut self, f: &dyn Fn(&mut [f64])) {
        for (s, chain) in self.state.branches.iter_mut().zip(&mut self.chains) {
            f(&mut s.params);
            chain.reexpress(f);
        }
        if let Some((Done { end: Some((offset, _)), .. }, _)) = self.now.as_mut().and_then(|n| n.done.as_mut()) {
            f(offset);
        }
    }

    /// The run stops at the verified end (θ there, the branches as they were: the run is over).
    fn end_accepted(&mut self) {
        if let Some(now) = self.now.take() {
            self.chains[now.branch].end_accepted();
        }
    }

    fn state(&self) -> RaceState {
        let mut s = self.state.clone();
        for (b, chain) in s.branches.iter_mut().zip(&self.chains) {
            b.chain = chain.state();
        }
        s
    }
}
