//! HDCA (paper Algorithm 3) and ABCA (Algorithm 2) behind one two-step interface.
//!
//! A caller drives an iteration in two steps: [`Optimizer::ask`] returns the evaluations the
//! iteration needs (the current policy and n candidates, each with M rollout seeds), the caller
//! runs them however it likes (in process, or on a farm of processes), and
//! [`Optimizer::tell`] takes their returns in the same order and performs the update.
//!
//! Everything random is drawn from counter-based streams ([`crate::draws`]) keyed by the seed and
//! the iteration, so the proposal of iteration i is a pure function of (config, seed, θ^i), and a
//! serialised [`OptimizerState`] restores an optimizer that continues bit for bit.

use serde::{Deserialize, Serialize};

use crate::baselines::{AdamState, BaselineConfig, DenseNoise};
use crate::draws::{Stream, derive, kind};
use crate::running::RunningStats;
use crate::welch::{SampleStats, paired_test, welch_test};

/// Version of [`OptimizerState`]'s serialised layout; bump on any incompatible change.
pub const STATE_VERSION: u32 = 1;

/// The update rule.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Algorithm {
    /// Hypothesis-test Driven Coordinate Ascent: accept the most significant candidate by a
    /// one-sided Welch test, only if it is significant (Algorithm 3).
    Hdca,
    /// Approximate Block Coordinate Ascent: move to the candidate of highest mean (Algorithm 2).
    Abca,
    /// Augmented Random Search (baseline).
    Ars,
    /// OpenAI evolution strategies (baseline).
    Es,
    /// Gradientless descent with ball sampling (baseline).
    Gld,
}

impl Algorithm {
    /// One of the comparison methods rather than HDCA/ABCA.
    pub fn is_baseline(self) -> bool {
        matches!(self, Algorithm::Ars | Algorithm::Es | Algorithm::Gld)
    }
}

impl std::fmt::Display for Algorithm {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Algorithm::Hdca => "hdca",
            Algorithm::Abca => "abca",
            Algorithm::Ars => "ars",
            Algorithm::Es => "es",
            Algorithm::Gld => "gld",
        })
    }
}

/// When to stop; whichever limit is reached first ends the run.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Termination {
    /// Stop when mean − std of the current policy's returns reaches this (the paper's rule).
    pub target: Option<f64>,
    /// Stop after this many iterations.
    pub max_iterations: Option<u64>,
    /// Stop once this many environment steps have been spent.
    pub max_env_steps: Option<u64>,
}

/// Hyperparameters of HDCA/ABCA.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct HdcaConfig {
    /// Update rule.
    pub algorithm: Algorithm,
    /// Search range s: perturbations are drawn from Uniform(−s, s).
    pub search_range: f64,
    /// Candidates per iteration n.
    pub candidates: usize,
    /// Coordinates per block c (drawn without replacement).
    pub block_size: usize,
    /// Rollouts per evaluation M (>= 2: the Welch test needs a sample variance).
    pub rollouts: usize,
    /// Significance level α of the one-sided test (HDCA only).
    pub alpha: f64,
    /// Run seed; every random draw derives from it.
    pub seed: u64,
    /// Re-measure the current policy with fresh rollouts every iteration (default). When false,
    /// an accepted candidate's own scores are carried over as the current policy's, which is
    /// biased upward (winner's curse); offered only to reproduce that variant.
    pub reevaluate_current: bool,
    /// Stopping rule.
    pub termination: Termination,
    /// Multiple-comparison correction across the n tests of an iteration (HDCA only).
    #[serde(default)]
    pub correction: Correction,
    /// Common random numbers: every candidate and the current policy use the iteration's same
    /// rollout seeds, and HDCA compares them with a paired test.
    #[serde(default)]
    pub common_random_numbers: bool,
    /// Confirmation: before accepting, re-evaluate the winner with fresh rollouts and accept
    /// only if that fresh sample is also significantly better (one test at α).
    #[serde(default)]
    pub confirm: bool,
    /// Hyperparameters of the baselines (ARS, ES, GLD).
    #[serde(default)]
    pub baseline: BaselineConfig,
}

/// Multiple-comparison correction.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Correction {
    /// None: each of the n candidates is tested at α (the paper's HDCA).
    #[default]
    None,
    /// Bonferroni: each test at α / n, so the chance of accepting any candidate that is not
    /// better is at most α per iteration (family-wise). Holm's step-down would reject the same
    /// smallest p-value first, so for "is any candidate significant" it decides identically.
    Bonferroni,
}

impl HdcaConfig {
    /// Check the hyperparameters against a policy of `dim` parameters.
    pub fn validate(&self, dim: usize) -> Result<(), CoreError> {
        let bad = |key: &'static str, why: String| Err(CoreError::Config { key, why });
        if self.rollouts < 2 {
            return bad(
                "rollouts",
                format!("must be at least 2 (the Welch test needs a sample variance), got {}", self.rollouts),
            );
        }
        if self.candidates == 0 {
            return bad("candidates", "must be at least 1".into());
        }
        if dim == 0 {
            return bad("policy", "has no parameters".into());
        }
        if !self.algorithm.is_baseline() && (self.block_size == 0 || self.block_size > dim) {
            return bad(
                "block-size",
                format!("must be in 1..={dim} (the policy's parameter count), got {}", self.block_size),
            );
        }
        if !(self.search_range.is_finite() && self.search_range > 0.0) {
            return bad("search-range", format!("must be a positive number, got {}", self.search_range));
        }
        if !(self.alpha > 0.0 && self.alpha < 1.0) {
            return bad("alpha", format!("must lie strictly between 0 and 1, got {}", self.alpha));
        }
        let b = &self.baseline;
        if self.algorithm == Algorithm::Ars && (b.ars_directions == 0 || b.ars_top == 0 || b.ars_top > b.ars_directions)
        {
            return bad(
                "ars.top",
                format!("needs 1 <= top <= directions, got top {} of {}", b.ars_top, b.ars_directions),
            );
        }
        if self.algorithm == Algorithm::Es && (b.es_pairs == 0 || b.es_sigma <= 0.0) {
            return bad("es.pairs", "ES needs at least one pair and sigma > 0".into());
        }
        if self.algorithm == Algorithm::Gld && (b.gld_radii == 0 || b.gld_max_radius <= 0.0) {
            return bad("gld.radii", "GLD needs at least one radius and max-radius > 0".into());
        }
        if self.common_random_numbers && !self.reevaluate_current {
            return bad(
                "common-random-numbers",
                "needs reevaluate-current = true (the paired test compares each candidate with the current policy on the same seeds)".into(),
            );
        }
        if let Some(t) = self.termination.target
            && !t.is_finite()
        {
            return bad("target", format!("must be finite, got {t}"));
        }
        Ok(())
    }
}

/// Errors of the optimizer core.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum CoreError {
    /// A hyperparameter is out of range.
    #[error("invalid hyperparameter `{key}`: {why}")]
    Config {
        /// The offending key (as in the config file).
        key: &'static str,
        /// What is wrong with it.
        why: String,
    },
    /// `tell` got results that do not answer the pending proposal.
    #[error("bad results for iteration {iteration}: {why}")]
    BadResults {
        /// Iteration whose proposal was being answered.
        iteration: u64,
        /// What is wrong.
        why: String,
    },
    /// `tell` was called with no proposal outstanding.
    #[error("tell() called with no outstanding proposal (call ask() first)")]
    NoProposal,
    /// The run has met its termination rule.
    #[error("the optimizer has stopped: {0}")]
    Stopped(StopReason),
    /// A restored state does not fit.
    #[error("incompatible optimizer state: {0}")]
    State(String),
}

/// Why a run ended.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "reason", rename_all = "kebab-case")]
pub enum StopReason {
    /// mean − std of the current policy reached the target.
    TargetReached {
        /// The value of mean − std that met it.
        mean_minus_std: f64,
    },
    /// The iteration limit was reached.
    MaxIterations,
    /// The environment-step budget was spent.
    MaxEnvSteps,
}

impl std::fmt::Display for StopReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            StopReason::TargetReached { mean_minus_std } => {
                write!(f, "target reached (mean - std = {mean_minus_std:.3})")
            }
            StopReason::MaxIterations => f.write_str("iteration limit reached"),
            StopReason::MaxEnvSteps => f.write_str("environment-step budget spent"),
        }
    }
}

/// One evaluation to run: a policy (current or candidate) and its rollout seeds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalRequest {
    /// 0 for the current policy, j for candidate j (1..=n).
    pub index: u32,
    /// Perturbation added to the proposal's block coordinates (empty for the current policy).
    pub deltas: Vec<f64>,
    /// One seed per rollout; derived from (run seed, iteration, index, rollout) only.
    pub seeds: Vec<u64>,
    /// A dense perturbation of all parameters, regenerated from its seed (baselines).
    #[serde(default)]
    pub noise: Option<DenseNoise>,
}

/// What one iteration needs evaluated.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Proposal {
    /// Iteration number i (θ^i is the policy being improved).
    pub iteration: u64,
    /// The block of coordinates shared by all candidates of this iteration.
    pub block: Vec<u32>,
    /// Evaluations in a fixed order: the current policy first (when measured), then candidates.
    pub evals: Vec<EvalRequest>,
    /// This is the confirmation round of the iteration (a fresh evaluation of its winner).
    #[serde(default)]
    pub confirmation: bool,
}

/// The outcome of one [`EvalRequest`].
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EvalResult {
    /// Return of each rollout, in seed order.
    pub returns: Vec<f64>,
    /// Environment steps of each rollout, in seed order.
    pub steps: Vec<u64>,
    /// Observation statistics of these rollouts merged in seed order (when normalising).
    pub obs_stats: Option<RunningStats>,
    /// The evaluation could not be done (e.g. it killed every worker that tried it). A failed
    /// candidate is never accepted and never the best; a failed current-policy evaluation means
    /// the iteration makes no update. Its returns and steps are empty.
    #[serde(default)]
    pub failed: bool,
    /// Simulator instability warnings raised during these rollouts (MuJoCo's own recovery).
    #[serde(default)]
    pub sim_warnings: u64,
}

impl EvalResult {
    /// A failed evaluation.
    pub fn failed() -> Self {
        Self { failed: true, ..Default::default() }
    }
}

/// What happened in one iteration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct IterationReport {
    /// The iteration evaluated (θ^i was the current policy).
    pub iteration: u64,
    /// Returns of the current policy θ^i.
    pub current: SampleStats,
    /// Candidate judged best (1-based), if any was compared (None when the target stopped it).
    pub best_candidate: Option<u32>,
    /// Mean return of that candidate.
    pub best_mean: f64,
    /// HDCA: T − t(1−α, ν) of the best candidate; ABCA: best mean − current mean.
    pub best_margin: f64,
    /// Whether θ moved to the best candidate.
    pub accepted: bool,
    /// Environment steps spent in this iteration.
    pub iteration_env_steps: u64,
    /// Environment steps spent so far.
    pub env_steps: u64,
    /// Rollouts run so far.
    pub rollouts: u64,
    /// Set when this iteration ended the run.
    pub stop: Option<StopReason>,
    /// Evaluations of this iteration recorded as failed.
    pub failed_evaluations: u32,
    /// Simulator instability warnings raised in this iteration's rollouts.
    pub sim_warnings: u64,
    /// The iteration is not over: a confirmation round is outstanding (call `ask` again).
    #[serde(default)]
    pub awaiting_confirmation: bool,
    /// The winner failed its confirmation round.
    #[serde(default)]
    pub confirmation_failed: bool,
}

/// The first round's verdict, kept while the confirmation round runs.
#[derive(Clone, Debug)]
struct PendingConfirmation {
    round1: Proposal,
    winner: usize,
    current_returns: Vec<f64>,
    report: IterationReport,
    round1_stats: Option<RunningStats>,
}

/// Everything needed to continue a run exactly: parameters, counters, observation statistics.
///
/// There is no generator state to save: random draws are keyed by (seed, iteration, ...).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct OptimizerState {
    /// Layout version ([`STATE_VERSION`]).
    pub version: u32,
    /// Hyperparameters.
    pub config: HdcaConfig,
    /// Current policy parameters θ^i.
    pub params: Vec<f64>,
    /// Iteration counter i.
    pub iteration: u64,
    /// Environment steps spent.
    pub env_steps: u64,
    /// Rollouts run.
    pub rollouts: u64,
    /// Accepted updates so far.
    pub accepted: u64,
    /// Observation statistics (present when the policy normalises observations).
    pub obs_stats: Option<RunningStats>,
    /// Returns carried as the current policy's when `reevaluate_current` is false.
    pub carried_returns: Option<Vec<f64>>,
    /// Set once the run has stopped.
    pub stopped: Option<StopReason>,
    /// ES's Adam moments.
    #[serde(default)]
    pub adam: Option<AdamState>,
}

/// The two-step optimizer interface shared by HDCA, ABCA and (later) the baselines.
pub trait Optimizer {
    /// The evaluations of the next iteration. Calling it again before `tell` returns the same.
    fn ask(&mut self) -> Result<Proposal, CoreError>;
    /// Results for the outstanding proposal, one per request, in the proposal's order.
    fn tell(&mut self, results: &[EvalResult]) -> Result<IterationReport, CoreError>;
    /// Current parameters θ^i.
    fn params(&self) -> &[f64];
    /// Observation statistics the next proposal's policies use (frozen for the iteration).
    fn obs_stats(&self) -> Option<&RunningStats>;
    /// Serialisable snapshot.
    fn state(&self) -> OptimizerState;
}

/// HDCA / ABCA optimizer.
#[derive(Clone, Debug)]
pub struct Hdca {
    state: OptimizerState,
    pending: Option<Proposal>,
    confirming: Option<PendingConfirmation>,
}

impl Hdca {
    /// A new run starting from `params` (θ^0); `obs_dim` enables observation statistics.
    pub fn new(config: HdcaConfig, params: Vec<f64>, obs_dim: Option<usize>) -> Result<Self, CoreError> {
        config.validate(params.len())?;
        if let Some(bad) = params.iter().find(|p| !p.is_finite()) {
            return Err(CoreError::State(format!("initial parameters contain {bad}")));
        }
        Ok(Self {
            state: OptimizerState {
                version: STATE_VERSION,
                config,
                params,
                iteration: 0,
                env_steps: 0,
                rollouts: 0,
                accepted: 0,
                obs_stats: obs_dim.map(RunningStats::new),
                carried_returns: None,
                stopped: None,
                adam: None,
            },
            pending: None,
            confirming: None,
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
        Ok(Self { state, pending: None, confirming: None })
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

    fn propose(&self) -> Proposal {
        if self.state.config.algorithm.is_baseline() {
            return crate::baselines::propose(&self.state);
        }
        let cfg = &self.state.config;
        let i = self.state.iteration;
        let block = Stream::new(cfg.seed, &[kind::BLOCK, i]).choose_distinct(self.state.params.len(), cfg.block_size);
        // Common random numbers: every evaluation of the iteration uses candidate 0's seeds.
        let crn = cfg.common_random_numbers;
        let seeds = |j: u64| {
            (0..cfg.rollouts as u64)
                .map(|m| derive(cfg.seed, &[kind::ROLLOUT, i, if crn { 0 } else { j }, m]))
                .collect()
        };
        let mut evals = Vec::with_capacity(cfg.candidates + 1);
        if cfg.reevaluate_current || self.state.carried_returns.is_none() {
            evals.push(EvalRequest { index: 0, deltas: Vec::new(), seeds: seeds(0), noise: None });
        }
        let s = cfg.search_range;
        for j in 1..=cfg.candidates as u64 {
            // One stream per candidate: candidate j's perturbation does not depend on n.
            let mut rng = Stream::new(cfg.seed, &[kind::PERTURB, i, j]);
            let deltas = (0..cfg.block_size).map(|_| rng.uniform(-s, s)).collect();
            evals.push(EvalRequest { index: j as u32, deltas, seeds: seeds(j), noise: None });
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
            evals.push(EvalRequest { index: 0, deltas: Vec::new(), seeds: fresh(0), noise: None });
        }
        evals.push(EvalRequest { index: w.index, deltas: w.deltas.clone(), seeds: fresh(key), noise: None });
        Proposal { iteration: i, block: round1.block.clone(), evals, confirmation: true }
    }

    /// Count the iteration and apply the iteration and step limits.
    fn finish_iteration(&mut self, mut report: IterationReport) -> IterationReport {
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
}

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
        let cfg = st.config.clone();

        let iteration_env_steps: u64 = results.iter().flat_map(|r| &r.steps).sum();
        st.env_steps += iteration_env_steps;
        st.rollouts += proposal.evals.iter().map(|e| e.seeds.len() as u64).sum::<u64>();
        // Merge in proposal order, never arrival order: the floats must not depend on scheduling.
        // The iteration's statistics are applied when it ends, so a confirmation round runs with
        // the same normalisation as the first round.
        let round_stats = st.obs_stats.as_ref().map(|own| {
            let mut acc = RunningStats::new(own.dim());
            // ARS V2 (and ES) gather statistics from training rollouts only, not the evaluation
            // of the current policy.
            let skip_current = cfg.algorithm.is_baseline();
            for (r, req) in results.iter().zip(&proposal.evals) {
                if !(r.failed || (skip_current && req.index == 0)) {
                    acc.merge(r.obs_stats.as_ref().expect("validated"));
                }
            }
            acc
        });
        let failed_evaluations = results.iter().filter(|r| r.failed).count() as u32;
        let sim_warnings: u64 = results.iter().map(|r| r.sim_warnings).sum();

        if proposal.confirmation {
            let conf = self.confirming.take().expect("a confirmation round follows a first round");
            if let (Some(own), Some(a), Some(b)) = (st.obs_stats.as_mut(), &conf.round1_stats, &round_stats) {
                own.merge(a);
                own.merge(b);
            }
            let mut report = conf.report;
            report.iteration_env_steps += iteration_env_steps;
            report.env_steps = st.env_steps;
            report.rollouts = st.rollouts;
            report.failed_evaluations += failed_evaluations;
            report.sim_warnings += sim_warnings;
            report.awaiting_confirmation = false;
            let fresh = results.last().expect("the winner's evaluation");
            let passed = !fresh.failed
                && match (cfg.common_random_numbers, results.first()) {
                    (true, Some(cur)) if !cur.failed => {
                        paired_test(&fresh.returns, &cur.returns, cfg.alpha).margin > 0.0
                    }
                    (true, _) => false,
                    (false, _) => {
                        let cur = SampleStats::of(&conf.current_returns);
                        welch_test(&SampleStats::of(&fresh.returns), &cur, cfg.alpha).margin > 0.0
                    }
                };
            report.accepted = passed;
            report.confirmation_failed = !passed;
            if passed {
                let req = &conf.round1.evals[conf.winner];
                for (&b, &d) in conf.round1.block.iter().zip(&req.deltas) {
                    st.params[b as usize] += d;
                }
                st.accepted += 1;
            }
            return Ok(self.finish_iteration(report));
        }

        let (current_returns, cand_results) = if proposal.evals[0].index == 0 {
            (results[0].returns.clone(), &results[1..])
        } else {
            (st.carried_returns.clone().expect("carried returns exist when not re-evaluating"), results)
        };
        let current_failed = proposal.evals[0].index == 0 && results[0].failed;
        let current = if current_failed {
            SampleStats { n: 0, mean: f64::NAN, var: f64::NAN }
        } else {
            SampleStats::of(&current_returns)
        };
        let mut report = IterationReport {
            iteration: proposal.iteration,
            current,
            best_candidate: None,
            best_mean: f64::NAN,
            best_margin: f64::NAN,
            accepted: false,
            iteration_env_steps,
            env_steps: st.env_steps,
            rollouts: st.rollouts,
            stop: None,
            failed_evaluations,
            sim_warnings,
            awaiting_confirmation: false,
            confirmation_failed: false,
        };

        if let Some(target) = cfg.termination.target.filter(|_| !current_failed) {
            let score = current.mean - current.std();
            if score >= target {
                if let (Some(own), Some(r)) = (st.obs_stats.as_mut(), &round_stats) {
                    own.merge(r);
                }
                let reason = StopReason::TargetReached { mean_minus_std: score };
                st.stopped = Some(reason.clone());
                report.stop = Some(reason);
                return Ok(report);
            }
        }

        if cfg.algorithm.is_baseline() {
            if !current_failed {
                crate::baselines::update(st, &proposal, results, &mut report);
            }
            if let (Some(own), Some(r)) = (st.obs_stats.as_mut(), &round_stats) {
                own.merge(r);
            }
            return Ok(self.finish_iteration(report));
        }

        // Without a measurement of the current policy there is nothing to test against.
        let tested: Vec<usize> = if current_failed {
            Vec::new()
        } else {
            (0..cand_results.len()).filter(|&k| !cand_results[k].failed).collect()
        };
        let alpha = match cfg.correction {
            Correction::None => cfg.alpha,
            Correction::Bonferroni => cfg.alpha / tested.len().max(1) as f64,
        };
        // argmax over (margin, mean); ties keep the lowest candidate index.
        let mut best: Option<(usize, f64, SampleStats)> = None;
        for &k in &tested {
            let r = &cand_results[k];
            let cs = SampleStats::of(&r.returns);
            let margin = match (cfg.algorithm, cfg.common_random_numbers) {
                (Algorithm::Hdca, false) => welch_test(&cs, &current, alpha).margin,
                (Algorithm::Hdca, true) => paired_test(&r.returns, &current_returns, alpha).margin,
                (Algorithm::Abca, _) => cs.mean - current.mean,
                (a, _) => unreachable!("{a} is handled above"),
            };
            let better = match &best {
                None => true,
                Some((_, bm, bs)) => margin > *bm || (margin == *bm && cs.mean > bs.mean),
            };
            if better {
                best = Some((k, margin, cs));
            }
        }
        if let Some((k, margin, cs)) = best {
            let winner = proposal.evals.len() - cand_results.len() + k;
            let req = &proposal.evals[winner];
            report.best_candidate = Some(req.index);
            report.best_mean = cs.mean;
            report.best_margin = margin;
            report.accepted = match cfg.algorithm {
                Algorithm::Hdca => margin > 0.0,
                _ => true,
            };
            if report.accepted && cfg.confirm && cfg.algorithm == Algorithm::Hdca {
                // Not yet: the winner must pass again on fresh rollouts.
                report.accepted = false;
                report.awaiting_confirmation = true;
                let next = self.propose_confirmation(&proposal, winner);
                self.confirming = Some(PendingConfirmation {
                    round1: proposal,
                    winner,
                    current_returns,
                    report: report.clone(),
                    round1_stats: round_stats,
                });
                self.pending = Some(next);
                return Ok(report);
            }
            if report.accepted {
                for (&b, &d) in proposal.block.iter().zip(&req.deltas) {
                    st.params[b as usize] += d;
                }
                st.accepted += 1;
                if !cfg.reevaluate_current {
                    st.carried_returns = Some(cand_results[k].returns.clone());
                }
            } else if !cfg.reevaluate_current && !current_failed {
                st.carried_returns = Some(current_returns);
            }
        }
        if let (Some(own), Some(r)) = (st.obs_stats.as_mut(), &round_stats) {
            own.merge(r);
        }
        Ok(self.finish_iteration(report))
    }

    fn params(&self) -> &[f64] {
        &self.state.params
    }

    fn obs_stats(&self) -> Option<&RunningStats> {
        self.state.obs_stats.as_ref()
    }

    fn state(&self) -> OptimizerState {
        self.state.clone()
    }
}

/// Parameters of evaluation `req` of `proposal` built from the base `params`
/// (the same float operations the optimizer applies when it accepts).
pub fn candidate_params(params: &[f64], proposal: &Proposal, req: &EvalRequest) -> Vec<f64> {
    let mut p = params.to_vec();
    for (&b, &d) in proposal.block.iter().zip(&req.deltas) {
        p[b as usize] += d;
    }
    if let Some(noise) = &req.noise {
        let delta = crate::baselines::dense_noise(noise, p.len());
        p.iter_mut().zip(&delta).for_each(|(x, dv)| *x += dv);
    }
    p
}
