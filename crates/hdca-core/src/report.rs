//! What an optimizer reports: one [`IterationReport`] per iteration, why a run stopped, and the
//! outcome of a verification.

use serde::{Deserialize, Serialize};

use crate::welch::SampleStats;

/// The outcome of a verification.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Verification {
    /// Iteration whose current policy was verified.
    pub iteration: u64,
    /// Episodes that ran (a failed chunk is missing, and then the check cannot pass).
    pub episodes: usize,
    /// Mean true return over them.
    #[serde(with = "crate::nonfinite::float")]
    pub mean: f64,
    /// Their sample standard deviation.
    #[serde(with = "crate::nonfinite::float")]
    pub std: f64,
    /// The mean reached the target with every episode run.
    pub passed: bool,
}

/// Why a run ended.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "reason", rename_all = "kebab-case")]
pub enum StopReason {
    /// mean − std of the current policy reached the target.
    TargetReached {
        /// The value of mean − std that met it.
        #[serde(with = "crate::nonfinite::float")]
        mean_minus_std: f64,
        /// The verification that confirmed it (None: the paper's unverified stop).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        verified: Option<Verification>,
    },
    /// The iteration limit was reached.
    MaxIterations,
    /// The environment-step budget was spent.
    MaxEnvSteps,
}

impl std::fmt::Display for StopReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            StopReason::TargetReached { mean_minus_std, verified: None } => {
                write!(f, "target reached (mean - std = {mean_minus_std:.3}, not verified)")
            }
            StopReason::TargetReached { verified: Some(v), .. } => write!(
                f,
                "target reached, verified: {} fresh episodes averaged {:.3} (mean - std {:.3})",
                v.episodes,
                v.mean,
                v.mean - v.std
            ),
            StopReason::MaxIterations => f.write_str("iteration limit reached"),
            StopReason::MaxEnvSteps => f.write_str("environment-step budget spent"),
        }
    }
}

/// What happened in one iteration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct IterationReport {
    /// The iteration evaluated (θ^i was the current policy).
    pub iteration: u64,
    /// True returns of the current policy θ^i (what the stop rule and every report use).
    pub current: SampleStats,
    /// The same rollouts' shaped returns (the training objective; equal without shaping).
    pub current_shaped: SampleStats,
    /// Candidate judged best (1-based), if any was compared (None when the target stopped it).
    pub best_candidate: Option<u32>,
    /// Mean true return of that candidate (on the data that accepted or rejected it).
    pub best_mean: f64,
    /// HDCA: T − t(1−α, ν) of the best candidate (screen-confirm: of its confirmation test);
    /// ABCA: best mean − current mean (shaped).
    pub best_margin: f64,
    /// Whether θ moved to the best candidate.
    pub accepted: bool,
    /// Environment steps spent in this iteration (every round, verification included).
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
    /// The iteration is not over: another round is outstanding (call `ask` again). Such a
    /// report carries nothing else worth recording.
    #[serde(default)]
    pub round_pending: bool,
    /// The winner failed its confirmation round.
    #[serde(default)]
    pub confirmation_failed: bool,
    /// A verification ran in this iteration.
    #[serde(default)]
    pub verification: Option<Verification>,
    /// Base search radius this iteration's candidates were drawn with.
    #[serde(default)]
    pub radius: f64,
    /// Ask/tell rounds this iteration took.
    #[serde(default)]
    pub rounds: u32,
    /// Racing branches (`race.branches` > 1): what this iteration did.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub race: Option<RaceReport>,
}

/// What an iteration of racing branches did ([`crate::race`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RaceReport {
    /// The branch this iteration advanced.
    pub branch: usize,
    /// That branch's confirmation accepted: its θ_b moved (θ too only if it is the leader).
    pub branch_accepted: bool,
    /// The leader after the iteration (its θ_b is the run's θ).
    pub leader: usize,
    /// The branch that raced the leader, if a race ran.
    pub challenger: Option<usize>,
    /// The challenger won: θ moved to its θ_b.
    pub switched: bool,
    /// The race's T − t(1−α, ν) (NaN without a race, or when a side failed).
    #[serde(with = "crate::nonfinite::float")]
    pub margin: f64,
    /// Branches restarted below the on-track line.
    pub restarted: Vec<usize>,
}

impl IterationReport {
    /// A report of iteration `iteration` in which nothing was measured yet (statistics NaN).
    pub fn empty(iteration: u64, radius: f64) -> Self {
        let nan = SampleStats { n: 0, mean: f64::NAN, var: f64::NAN };
        Self {
            iteration,
            current: nan,
            current_shaped: nan,
            best_candidate: None,
            best_mean: f64::NAN,
            best_margin: f64::NAN,
            accepted: false,
            iteration_env_steps: 0,
            env_steps: 0,
            rollouts: 0,
            stop: None,
            failed_evaluations: 0,
            sim_warnings: 0,
            round_pending: false,
            confirmation_failed: false,
            verification: None,
            radius,
            rounds: 0,
            race: None,
        }
    }
}
