//! The driver of every method behind one two-step interface, and what all methods share: the
//! rounds of an iteration, the training objective, the stop rule and its verification, the
//! observation statistics, and the step and iteration limits.
//!
//! A caller drives a round in two steps: [`Optimizer::ask`] returns the evaluations the round
//! needs (the current policy and candidates, each with rollout seeds), the caller runs them
//! however it likes (in process, or on a farm of processes), and [`Optimizer::tell`] takes their
//! returns in the same order. An iteration is one round for the paper's methods, and several for
//! a confirmation, a screen-confirm race or a verification ([`IterationReport::round_pending`]).
//! The methods' own proposals, updates and state are behind the crate-private `Method` trait
//! (src/method.rs), in [`crate::hdca`], [`crate::screen`], [`crate::chain`], [`crate::ars`],
//! [`crate::es`] and [`crate::gld`]; the driver knows them only by that trait and builds them from the config.
//!
//! Everything random is drawn from counter-based streams ([`crate::draws`]) keyed by the seed and
//! the iteration, so the proposal of iteration i is a pure function of (config, seed, θ^i), and a
//! serialised [`OptimizerState`] restores an optimizer that continues bit for bit.

use crate::config::{Algorithm, HdcaConfig, Screen, Termination};
use crate::draws::{derive, kind};
use crate::error::CoreError;
use crate::method::{Ctx, FirstRound, Method, Next};
use crate::methods::AnyMethod;
use crate::proposal::{EvalRequest, EvalResult, Proposal, shaped};
use crate::report::{IterationReport, StopReason, Verification};
use crate::running::RunningStats;
use crate::state::{MethodState, OptimizerState, STATE_VERSION};
use crate::welch::SampleStats;

/// Where an iteration is between its rounds.
#[derive(Clone, Debug, Default)]
enum Stage {
    /// The next tell answers the iteration's first round.
    #[default]
    First,
    /// A verification of the current policy runs; the first round's data wait for its verdict.
    Verify { round1: Proposal, results: Vec<EvalResult> },
    /// A round the method asked for.
    Method,
    /// A verification of θ + `offset`, the policy a method's `Next::DoneOrVerify` named; the
    /// iteration's report waits for its verdict. `score`: the mean − std of its screen.
    VerifyEnd { report: Box<IterationReport>, offset: Vec<f64>, score: f64 },
}

/// What every method shares of the run's state (all of [`OptimizerState`] but the method's).
#[derive(Clone, Debug)]
struct Run {
    config: HdcaConfig,
    params: Vec<f64>,
    iteration: u64,
    env_steps: u64,
    rollouts: u64,
    accepted: u64,
    obs_stats: Option<RunningStats>,
    stopped: Option<StopReason>,
    last_verified: Option<u64>,
    verification_env_steps: u64,
}

impl Run {
    /// The view of the run a method gets.
    fn ctx(&mut self) -> Ctx<'_> {
        Ctx {
            seed: self.config.seed,
            iteration: self.iteration,
            shift: self.config.objective.shift_per_step,
            env_steps: self.env_steps,
            params: &mut self.params,
            accepted: &mut self.accepted,
        }
    }
}

/// What an iteration has spent so far, over all of its rounds.
#[derive(Clone, Debug, Default)]
struct Spent {
    env_steps: u64,
    failed: u32,
    sim_warnings: u64,
    rounds: u32,
    /// Observation statistics of each round, merged into the run's in round order when the
    /// iteration ends (so every round of an iteration runs with the same normalisation).
    stats: Vec<RunningStats>,
    verification: Option<Verification>,
}

/// The two-step optimizer interface shared by HDCA, ABCA and the baselines.
pub trait Optimizer {
    /// The evaluations of the next round. Calling it again before `tell` returns the same.
    fn ask(&mut self) -> Result<Proposal, CoreError>;
    /// Results for the outstanding proposal, one per request, in the proposal's order.
    fn tell(&mut self, results: &[EvalResult]) -> Result<IterationReport, CoreError>;
    /// Current parameters θ^i.
    fn params(&self) -> &[f64];
    /// Observation statistics the next proposal's policies use (frozen for the iteration, except
    /// with `chain.merge-stats`, which merges each chain round's when it is answered).
    fn obs_stats(&self) -> Option<&RunningStats>;
    /// Serialisable snapshot.
    fn state(&self) -> OptimizerState;
}

/// The driver of every method (HDCA and ABCA in their evaluation modes, and the baselines),
/// named after the first.
#[derive(Clone, Debug)]
pub struct Hdca {
    state: Run,
    method: AnyMethod,
    pending: Option<Proposal>,
    stage: Stage,
    spent: Spent,
}

impl Hdca {
    /// A new run starting from `params` (θ^0); `obs_dim` enables observation statistics.
    pub fn new(config: HdcaConfig, params: Vec<f64>, obs_dim: Option<usize>) -> Result<Self, CoreError> {
        config.validate(params.len())?;
        if let Some(bad) = params.iter().find(|p| !p.is_finite()) {
            return Err(CoreError::State(format!("initial parameters contain {bad}")));
        }
        let method = AnyMethod::new(&config, MethodState::fresh(&config))?;
        Ok(Self {
            state: Run {
                config,
                params,
                iteration: 0,
                env_steps: 0,
                rollouts: 0,
                accepted: 0,
                obs_stats: obs_dim.map(RunningStats::new),
                stopped: None,
                last_verified: None,
                verification_env_steps: 0,
            },
            method,
            pending: None,
            stage: Stage::First,
            spent: Spent::default(),
        })
    }

    /// Continue from a snapshot taken with [`Optimizer::state`].
    pub fn restore(state: OptimizerState) -> Result<Self, CoreError> {
        if state.version != STATE_VERSION {
            return Err(CoreError::State(format!(
                "state version {} is not the supported version {STATE_VERSION}",
                state.version
            )));
        }
        state.config.validate(state.params.len())?;
        let method = AnyMethod::new(&state.config, state.method)?;
        let state = Run {
            config: state.config,
            params: state.params,
            iteration: state.iteration,
            env_steps: state.env_steps,
            rollouts: state.rollouts,
            accepted: state.accepted,
            obs_stats: state.obs_stats,
            stopped: state.stopped,
            last_verified: state.last_verified,
            verification_env_steps: state.verification_env_steps,
        };
        Ok(Self { state, method, pending: None, stage: Stage::First, spent: Spent::default() })
    }

    /// Replace the stopping rule (e.g. `resume --max-iterations K`). A stop caused by a limit the
    /// new rule no longer imposes is lifted; a reached target stays reached.
    pub fn set_termination(&mut self, termination: Termination) {
        let st = &mut self.state;
        st.config.termination = termination;
        let t = &st.config.termination;
        let still = match &st.stopped {
            Some(StopReason::MaxIterations) => t.max_iterations.is_some_and(|m| st.iteration >= m),
            Some(StopReason::MaxEnvSteps) => t.max_env_steps.is_some_and(|m| st.env_steps >= m),
            Some(StopReason::TargetReached { .. }) => true,
            None => false,
        };
        if !still {
            st.stopped = None;
        }
        if st.stopped.is_none() {
            if t.max_iterations.is_some_and(|m| st.iteration >= m) {
                st.stopped = Some(StopReason::MaxIterations);
            } else if t.max_env_steps.is_some_and(|m| st.env_steps >= m) {
                st.stopped = Some(StopReason::MaxEnvSteps);
            }
        }
    }

    /// Hyperparameters.
    pub fn config(&self) -> &HdcaConfig {
        &self.state.config
    }

    /// Iteration counter i.
    pub fn iteration(&self) -> u64 {
        self.state.iteration
    }

    /// Why the run stopped, if it has.
    pub fn stopped(&self) -> Option<&StopReason> {
        self.state.stopped.as_ref()
    }

    /// The base search radius of the next iteration.
    pub fn radius(&self) -> f64 {
        self.method.radius().unwrap_or(self.state.config.search_range)
    }

    /// Env steps spent on verifications so far.
    pub fn verification_env_steps(&self) -> u64 {
        self.state.verification_env_steps
    }

    fn propose(&mut self) -> Proposal {
        let ctx = self.state.ctx();
        self.method.propose(&ctx)
    }

    /// The verification round: V episodes of the current policy (or of θ + `end`, on seeds
    /// apart from θ's) on seeds of their own, in chunks so that a farm spreads them over its
    /// workers.
    fn propose_verification(&self, end: Option<&[f64]>) -> Proposal {
        let cfg = &self.state.config;
        let i = self.state.iteration;
        let stream = if end.is_some() { kind::VERIFY_END } else { kind::VERIFY };
        let seeds: Vec<u64> = (0..cfg.verify.episodes as u64).map(|m| derive(cfg.seed, &[stream, i, m])).collect();
        let (deltas, block) = match end {
            Some(o) => (o.to_vec(), (0..o.len() as u32).collect()),
            None => (Vec::new(), Vec::new()),
        };
        let evals = seeds
            .chunks(VERIFY_CHUNK)
            .map(|c| EvalRequest {
                index: 0,
                deltas: deltas.clone(),
                seeds: c.to_vec(),
                noise: None,
                block: block.clone(),
            })
            .collect();
        Proposal { iteration: i, block: Vec::new(), evals, confirmation: true }
    }

    /// The verified stop's screen of a policy's true returns: the score, and whether a
    /// verification may run now (the target reached, and none in the last `verify.interval`
    /// iterations).
    fn screen(&self, returns: &SampleStats) -> (f64, bool) {
        let cfg = &self.state.config;
        let score = match cfg.verify.screen {
            Screen::MeanMinusStd => returns.mean - returns.std(),
            Screen::Mean => returns.mean,
        };
        let i = self.state.iteration;
        let due = self.state.last_verified.is_none_or(|l| i >= l + cfg.verify.interval);
        let reached = cfg.termination.target.is_some_and(|t| score >= t);
        (score, reached && due)
    }

    /// Ask for another round of the same iteration.
    fn next_round(&mut self, proposal: Proposal, stage: Stage) -> IterationReport {
        self.pending = Some(proposal);
        self.stage = stage;
        let mut r = IterationReport::empty(self.state.iteration, self.radius());
        r.round_pending = true;
        r
    }

    /// What the method answered a round with: ask for its next round, or end the iteration.
    fn method_answered(&mut self, next: Next) -> IterationReport {
        match next {
            Next::Round(proposal) => self.next_round(proposal, Stage::Method),
            Next::Done(report) => self.finish_iteration(report),
            Next::DoneOrVerify { report, offset, returns } => {
                let stats = SampleStats::of(&returns);
                let (_, verify) = self.screen(&stats);
                if verify && returns.len() >= 2 && self.state.config.verify.episodes > 0 {
                    let next = self.propose_verification(Some(&offset));
                    let score = stats.mean - stats.std();
                    self.next_round(next, Stage::VerifyEnd { report: Box::new(report), offset, score })
                } else {
                    self.finish_iteration(report)
                }
            }
        }
    }

    /// End the iteration: fill in what every round spent, apply the statistics, count the
    /// iteration and apply the iteration and step limits.
    fn finish_iteration(&mut self, mut report: IterationReport) -> IterationReport {
        self.fill_spent(&mut report);
        let st = &mut self.state;
        st.iteration += 1;
        let t = &st.config.termination;
        let stop = if t.max_iterations.is_some_and(|m| st.iteration >= m) {
            Some(StopReason::MaxIterations)
        } else if t.max_env_steps.is_some_and(|m| st.env_steps >= m) {
            Some(StopReason::MaxEnvSteps)
        } else {
            None
        };
        st.stopped = stop.clone();
        report.stop = stop;
        report
    }

    /// End the run at the target (the iteration is not counted: θ^i is the answer). `score`:
    /// the screen's mean − std (None: the current policy's, from the report).
    fn stop_at_target(
        &mut self,
        mut report: IterationReport,
        verified: Option<Verification>,
        score: Option<f64>,
    ) -> IterationReport {
        self.fill_spent(&mut report);
        let score = score.unwrap_or(report.current.mean - report.current.std());
        let reason = StopReason::TargetReached { mean_minus_std: score, verified };
        self.state.stopped = Some(reason.clone());
        report.stop = Some(reason);
        report
    }

    /// With `chain.merge-stats`, merge the statistics of the rounds answered so far into the
    /// run's, in round order, before the method answers the last of them rather than when the
    /// iteration ends: the next round's policies, θ's included, then run under the newer
    /// normalisation. Before, not after: with `reexpress`, θ and what the method keeps relative
    /// to it are rewritten before it builds the next round or applies an update from them.
    fn merge_round_stats(&mut self) {
        if self.method.merges_round_stats() {
            let stats = std::mem::take(&mut self.spent.stats);
            self.apply_stats(&stats);
        }
    }

    /// Merge rounds' statistics into the run's (unless frozen), re-expressing the first layer
    /// when `reexpress` asks for it.
    fn apply_stats(&mut self, stats: &[RunningStats]) {
        let st = &mut self.state;
        let hdca = matches!(st.config.algorithm, Algorithm::Hdca | Algorithm::Abca);
        let frozen = hdca && st.config.normalize_until.is_some_and(|n| st.iteration >= n);
        if let Some(own) = st.obs_stats.as_mut()
            && !frozen
            && !stats.is_empty()
        {
            let layer = st.config.reexpress.filter(|_| hdca);
            let before = layer.map(|_| (own.mean.clone(), own.std()));
            for r in stats {
                own.merge(r);
            }
            if let (Some(layer), Some((mean, std))) = (layer, before) {
                let after = (own.mean.clone(), own.std());
                let f = |p: &mut [f64]| reexpress(p, layer, (&mean, &std), (&after.0, &after.1));
                f(&mut st.params);
                self.method.reexpress(&f);
            }
        }
    }

    fn fill_spent(&mut self, report: &mut IterationReport) {
        let spent = std::mem::take(&mut self.spent);
        self.apply_stats(&spent.stats);
        let st = &mut self.state;
        report.iteration_env_steps = spent.env_steps;
        report.failed_evaluations = spent.failed;
        report.sim_warnings = spent.sim_warnings;
        report.rounds = spent.rounds;
        report.verification = spent.verification;
        report.env_steps = st.env_steps;
        report.rollouts = st.rollouts;
        report.radius = self.method.radius().unwrap_or(st.config.search_range);
        report.round_pending = false;
    }

    fn validate_results(&self, proposal: &Proposal, results: &[EvalResult]) -> Result<(), CoreError> {
        let bad = |why: String| Err(CoreError::BadResults { iteration: proposal.iteration, why });
        if results.len() != proposal.evals.len() {
            return bad(format!("expected {} evaluations, got {}", proposal.evals.len(), results.len()));
        }
        for (req, res) in proposal.evals.iter().zip(results) {
            if res.failed {
                continue;
            }
            let m = req.seeds.len();
            if res.returns.len() != m || res.steps.len() != m {
                return bad(format!(
                    "evaluation {} has {} returns and {} step counts, expected {m} of each",
                    req.index,
                    res.returns.len(),
                    res.steps.len()
                ));
            }
            if let Some(r) = res.returns.iter().find(|r| !r.is_finite()) {
                return bad(format!("evaluation {} has a non-finite return {r}", req.index));
            }
            match (&self.state.obs_stats, &res.obs_stats) {
                (Some(own), Some(theirs)) if own.dim() != theirs.dim() => {
                    return bad(format!(
                        "evaluation {} has observation statistics of dimension {}, expected {}",
                        req.index,
                        theirs.dim(),
                        own.dim()
                    ));
                }
                (Some(_), None) => {
                    return bad(format!("evaluation {} lacks observation statistics", req.index));
                }
                _ => {}
            }
        }
        Ok(())
    }

    /// The iteration's first round: the stop rule (and verification), then the update.
    /// `screened`: the stop rule was already applied to these data (after a verification).
    fn first_round(&mut self, proposal: Proposal, results: Vec<EvalResult>, screened: bool) -> IterationReport {
        let cfg = self.state.config.clone();
        let shift = cfg.objective.shift_per_step;
        let measured = proposal.evals.first().is_some_and(|e| e.index == 0);
        let current_failed = measured && results[0].failed;
        let (current_returns, current_shaped, cand_offset) = if measured {
            (results[0].returns.clone(), shaped(&results[0], shift), 1)
        } else {
            let carried = self.method.carried_current().expect("carried returns exist when not re-evaluating").to_vec();
            (carried.clone(), carried, 0)
        };
        let mut report = IterationReport::empty(proposal.iteration, self.radius());
        if !current_failed {
            report.current = SampleStats::of(&current_returns);
            report.current_shaped = SampleStats::of(&current_shaped);
        }

        if let Some(target) = cfg.termination.target.filter(|_| !current_failed && !screened) {
            let (score, due) = self.screen(&report.current);
            if score >= target {
                if cfg.verify.episodes == 0 {
                    return self.stop_at_target(report, None, None);
                }
                if due {
                    let next = self.propose_verification(None);
                    return self.next_round(next, Stage::Verify { round1: proposal, results });
                }
            }
        }
        if current_failed {
            // Without a measurement of the current policy there is nothing to test against.
            return self.finish_iteration(report);
        }

        let first = FirstRound { proposal, results, report, current_returns, current_shaped, cand_offset };
        self.merge_round_stats();
        let next = self.method.first_round(&mut self.state.ctx(), first);
        self.method_answered(next)
    }

    /// The verdict of a verification round, recorded as the iteration's verification.
    fn verdict(&mut self, results: &[EvalResult]) -> Verification {
        let cfg = &self.state.config;
        let target = cfg.termination.target.expect("verification runs only against a target");
        let returns: Vec<f64> = results.iter().filter(|r| !r.failed).flat_map(|r| r.returns.iter().copied()).collect();
        let stats = (returns.len() >= 2).then(|| SampleStats::of(&returns));
        let v = Verification {
            iteration: self.state.iteration,
            episodes: returns.len(),
            mean: stats.map_or(f64::NAN, |s| s.mean),
            std: stats.map_or(f64::NAN, |s| s.std()),
            passed: returns.len() == cfg.verify.episodes && stats.is_some_and(|s| s.mean >= target),
        };
        self.state.last_verified = Some(self.state.iteration);
        self.spent.verification = Some(v.clone());
        v
    }

    fn after_verification(
        &mut self,
        round1: Proposal,
        first: Vec<EvalResult>,
        results: &[EvalResult],
    ) -> IterationReport {
        let v = self.verdict(results);
        if v.passed {
            let shift = self.state.config.objective.shift_per_step;
            let mut report = IterationReport::empty(round1.iteration, self.radius());
            report.current = SampleStats::of(&first[0].returns);
            report.current_shaped = SampleStats::of(&shaped(&first[0], shift));
            return self.stop_at_target(report, Some(v), None);
        }
        self.first_round(round1, first, true)
    }

    /// The verification of a chain's end (`chain.verify-end`) has been answered: θ moves there
    /// and the run stops if it passed, else the iteration ends as the method reported it.
    fn after_end_verification(
        &mut self,
        mut report: IterationReport,
        offset: Vec<f64>,
        score: f64,
        results: &[EvalResult],
    ) -> IterationReport {
        let v = self.verdict(results);
        if !v.passed {
            return self.finish_iteration(report);
        }
        self.state.ctx().accept_dense(&offset);
        self.method.end_accepted();
        report.accepted = true;
        // The end was verified under the statistics in force now: the run ends with them, not
        // with this iteration's rounds merged in (with chain.merge-stats none are left).
        self.spent.stats.clear();
        self.stop_at_target(report, Some(v), Some(score))
    }
}

/// Rewrite the first layer for new normalisation statistics so that W·(o − μ)/s + b is the same
/// function of o before and after (up to rounding).
fn reexpress(params: &mut [f64], layer: crate::config::FirstLayer, old: (&[f64], &[f64]), new: (&[f64], &[f64])) {
    let (rows, cols) = (layer.rows, layer.cols);
    let (w, rest) = params.split_at_mut(rows * cols);
    let b = &mut rest[..rows];
    for r in 0..rows {
        let row = &mut w[r * cols..(r + 1) * cols];
        let mut shift = 0.0;
        for (c, w) in row.iter_mut().enumerate() {
            shift += *w * (new.0[c] - old.0[c]) / old.1[c];
            *w *= new.1[c] / old.1[c];
        }
        b[r] += shift;
    }
}

/// Verification episodes per request: small enough to spread over a farm's workers.
const VERIFY_CHUNK: usize = 5;

impl Optimizer for Hdca {
    fn ask(&mut self) -> Result<Proposal, CoreError> {
        if let Some(reason) = &self.state.stopped {
            return Err(CoreError::Stopped(reason.clone()));
        }
        if self.pending.is_none() {
            self.pending = Some(self.propose());
        }
        Ok(self.pending.clone().expect("just set"))
    }

    fn tell(&mut self, results: &[EvalResult]) -> Result<IterationReport, CoreError> {
        let proposal = self.pending.take().ok_or(CoreError::NoProposal)?;
        if let Err(e) = self.validate_results(&proposal, results) {
            self.pending = Some(proposal);
            return Err(e);
        }
        let st = &mut self.state;
        // Saturating: the counts come from workers, and a wrapped budget would never run out.
        let steps: u64 = results.iter().flat_map(|r| &r.steps).fold(0u64, |a, &b| a.saturating_add(b));
        st.env_steps = st.env_steps.saturating_add(steps);
        st.rollouts = st.rollouts.saturating_add(proposal.evals.iter().map(|e| e.seeds.len() as u64).sum::<u64>());
        let verifying = matches!(self.stage, Stage::Verify { .. } | Stage::VerifyEnd { .. });
        if verifying {
            st.verification_env_steps = st.verification_env_steps.saturating_add(steps);
        }
        // Merge in proposal order, never arrival order: the floats must not depend on scheduling.
        // Verification episodes are not training data and add no statistics.
        if let Some(own) = st.obs_stats.as_ref()
            && !verifying
        {
            let mut acc = RunningStats::new(own.dim());
            // ARS V2 (and ES) gather statistics from training rollouts only, not the evaluation
            // of the current policy.
            let skip_current = st.config.algorithm.is_baseline();
            for (r, req) in results.iter().zip(&proposal.evals) {
                if !(r.failed || (skip_current && req.index == 0)) {
                    acc.merge(r.obs_stats.as_ref().expect("validated"));
                }
            }
            self.spent.stats.push(acc);
        }
        self.spent.env_steps = self.spent.env_steps.saturating_add(steps);
        self.spent.failed += results.iter().filter(|r| r.failed).count() as u32;
        self.spent.sim_warnings += results.iter().map(|r| r.sim_warnings).sum::<u64>();
        self.spent.rounds += 1;

        Ok(match std::mem::take(&mut self.stage) {
            Stage::First => self.first_round(proposal, results.to_vec(), false),
            Stage::Verify { round1, results: first } => self.after_verification(round1, first, results),
            Stage::VerifyEnd { report, offset, score } => self.after_end_verification(*report, offset, score, results),
            Stage::Method => {
                self.merge_round_stats();
                let next = self.method.next_round(&mut self.state.ctx(), &proposal, results);
                self.method_answered(next)
            }
        })
    }

    fn params(&self) -> &[f64] {
        &self.state.params
    }

    fn obs_stats(&self) -> Option<&RunningStats> {
        self.state.obs_stats.as_ref()
    }

    fn state(&self) -> OptimizerState {
        let st = self.state.clone();
        OptimizerState {
            version: STATE_VERSION,
            config: st.config,
            params: st.params,
            iteration: st.iteration,
            env_steps: st.env_steps,
            rollouts: st.rollouts,
            accepted: st.accepted,
            obs_stats: st.obs_stats,
            stopped: st.stopped,
            last_verified: st.last_verified,
            verification_env_steps: st.verification_env_steps,
            method: self.method.state(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reexpressed_first_layer_computes_the_same_function() {
        let layer = crate::config::FirstLayer { rows: 2, cols: 3 };
        let mut params = vec![0.3, -1.2, 0.7, 2.0, 0.1, -0.4, 0.05, -0.6, 9.0];
        let (m0, s0) = (vec![0.1, -2.0, 5.0], vec![1.0, 0.5, 3.0]);
        let (m1, s1) = (vec![0.4, -1.0, 4.0], vec![2.0, 0.25, 1.5]);
        let f = |p: &[f64], m: &[f64], s: &[f64], o: &[f64]| -> Vec<f64> {
            (0..2).map(|r| (0..3).map(|c| p[r * 3 + c] * (o[c] - m[c]) / s[c]).sum::<f64>() + p[6 + r]).collect()
        };
        let obs = [[1.0, 2.0, 3.0], [-4.0, 0.5, 10.0], [0.0, 0.0, 0.0]];
        let before: Vec<Vec<f64>> = obs.iter().map(|o| f(&params, &m0, &s0, o)).collect();
        reexpress(&mut params, layer, (&m0, &s0), (&m1, &s1));
        for (o, want) in obs.iter().zip(&before) {
            let got = f(&params, &m1, &s1, o);
            for (g, w) in got.iter().zip(want) {
                assert!((g - w).abs() < 1e-12, "{g} vs {w}");
            }
        }
        assert_eq!(params[8], 9.0, "parameters after the first layer's bias are untouched");
    }
}
