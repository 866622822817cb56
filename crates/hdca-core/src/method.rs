//! The seam between the driver ([`crate::optimizer`]) and the methods: what a method is asked to
//! do ([`Method`]), and the narrow view of the run it gets to do it ([`Ctx`]).
//!
//! The driver keeps what every method shares: ask/tell, the rounds of an iteration, the stop rule
//! and its verification, the observation statistics, the step and iteration limits and the
//! checkpoint. A method proposes an iteration's first round, answers each of its rounds with
//! another round or the iteration's report, and owns its settings and the state it carries
//! between iterations. It sees θ, the seed and the iteration through [`Ctx`], never the driver.

use std::ops::Range;

use crate::draws::{derive, kind};
use crate::proposal::{EvalResult, Proposal};
use crate::report::IterationReport;

/// What a method sees of the run while it proposes or answers a round.
pub(crate) struct Ctx<'a> {
    /// The run's seed: every draw derives from it.
    pub seed: u64,
    /// The iteration under way (i: θ^i is the current policy).
    pub iteration: u64,
    /// The training objective's shift per environment step.
    pub shift: f64,
    /// Environment steps spent so far (before the rounds under way).
    pub env_steps: u64,
    /// θ^i; a method changes it only to apply an update.
    pub params: &'a mut Vec<f64>,
    /// Updates applied so far.
    pub accepted: &'a mut u64,
}

impl Ctx<'_> {
    /// The same view of the run with another θ and update count (a race's branch).
    pub fn with<'b>(&self, params: &'b mut Vec<f64>, accepted: &'b mut u64) -> Ctx<'b> {
        Ctx {
            seed: self.seed,
            iteration: self.iteration,
            shift: self.shift,
            env_steps: self.env_steps,
            params,
            accepted,
        }
    }

    /// The number of policy parameters.
    pub fn dim(&self) -> usize {
        self.params.len()
    }

    /// Seeds of evaluation `j`'s first-round rollouts `m` (the current policy is j = 0).
    pub fn rollout_seeds(&self, j: u64, m: Range<u64>) -> Vec<u64> {
        m.map(|m| derive(self.seed, &[kind::ROLLOUT, self.iteration, j, m])).collect()
    }

    /// Add `deltas` to θ's coordinates `block` and count the update.
    pub fn accept_sparse(&mut self, block: &[u32], deltas: &[f64]) {
        for (&b, &d) in block.iter().zip(deltas) {
            self.params[b as usize] += d;
        }
        *self.accepted += 1;
    }

    /// Add a step in every coordinate to θ and count the update.
    pub fn accept_dense(&mut self, step: &[f64]) {
        self.params.iter_mut().zip(step).for_each(|(p, s)| *p += s);
        *self.accepted += 1;
    }
}

/// An answered first round, after the stop rule.
pub(crate) struct FirstRound {
    pub proposal: Proposal,
    pub results: Vec<EvalResult>,
    /// The report begun by the driver (the current policy's statistics).
    pub report: IterationReport,
    /// The current policy's true and shaped returns (carried ones when not re-measured).
    pub current_returns: Vec<f64>,
    pub current_shaped: Vec<f64>,
    /// Position of the first candidate in `results` (0 when the current policy was not measured).
    pub cand_offset: usize,
}

/// What a method answers a round with.
pub(crate) enum Next {
    /// Another round of the same iteration.
    Round(Proposal),
    /// The iteration's update is done; the driver ends the iteration with this report.
    Done(IterationReport),
    /// As `Done`, and a policy other than θ may have reached the target: θ + `offset` (every
    /// coordinate), whose true returns `returns` the verified stop screens as it screens θ's
    /// (`chain.verify-end`). If it passes, the driver verifies that policy; if the verification
    /// passes too, θ moves there ([`Method::end_accepted`]) and the run stops.
    DoneOrVerify { report: IterationReport, offset: Vec<f64>, returns: Vec<f64> },
}

/// One optimization method under the shared driver.
///
/// Everything random is drawn from streams keyed by (seed, iteration, ...), so a method's
/// proposal of iteration i is a pure function of its settings, its [`Method::State`] and θ^i, and
/// a method rebuilt from a snapshot of that state continues bit for bit. A snapshot is taken
/// between iterations; what a method keeps during one (its race, its chain) is not in it, and a
/// resumed iteration runs again from its first round.
pub(crate) trait Method {
    /// What the method carries from one iteration to the next (checkpointed).
    type State;

    /// The iteration's first round.
    fn propose(&self, ctx: &Ctx) -> Proposal;

    /// The first round has been answered, and the stop rule did not end the run.
    fn first_round(&mut self, ctx: &mut Ctx, first: FirstRound) -> Next;

    /// A later round this method asked for has been answered.
    fn next_round(&mut self, ctx: &mut Ctx, proposal: &Proposal, results: &[EvalResult]) -> Next {
        let _ = (ctx, proposal, results);
        unreachable!("a method of one round per iteration was told a second round")
    }

    /// The current policy's returns, when the first round does not measure it (fixed HDCA with
    /// `reevaluate-current = false` carries the winner's).
    fn carried_current(&self) -> Option<&[f64]> {
        None
    }

    /// The base search radius, where the method adapts one (None: the configured search range).
    fn radius(&self) -> Option<f64> {
        None
    }

    /// Merge each round's observation statistics as soon as the method asks for the next round,
    /// rather than when the iteration ends (chain-confirm's `chain.merge-stats`).
    fn merges_round_stats(&self) -> bool {
        false
    }

    /// The observation statistics moved and θ's first layer was re-expressed by `f` (a linear
    /// map, `reexpress`): re-express what the method keeps relative to θ the same way, so that
    /// θ + offset keeps its function too (chain-confirm's carried chain).
    fn reexpress(&mut self, f: &dyn Fn(&mut [f64])) {
        let _ = f;
    }

    /// θ moved to the policy of a `Next::DoneOrVerify` that passed its verification.
    fn end_accepted(&mut self) {}

    /// A snapshot of what the method carries between iterations.
    fn state(&self) -> Self::State;
}
