//! One line of `metrics.jsonl`: [`MetricsLine`], the record each iteration appends (docs/formats.md,
//! "metrics.jsonl"). Its keys are declared here once. `tests/data/metrics_keys.json`, written from
//! this struct by a test, is what the Python readers (python/hdca_farm's `read_metrics` and the
//! research tooling) are checked against, as `proto_layout.json` is for the wire.

use serde::Serialize;

use hdca_core::{IterationReport, Verification};

/// An iteration's record. A float that is not finite (no measurement, or no test ran) is written
/// as `null`, so every line is valid JSON.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct MetricsLine {
    /// The iteration i (θ^i was measured).
    pub iteration: u64,
    /// Mean true return of the current policy's fresh rollouts.
    pub mean: Option<f64>,
    /// Their standard deviation.
    pub std: Option<f64>,
    /// mean − std: the paper's stop screen.
    pub mean_minus_std: Option<f64>,
    /// Mean of the same rollouts' training objective (the shaped return).
    pub shaped_mean: Option<f64>,
    /// Its standard deviation.
    pub shaped_std: Option<f64>,
    /// The base search radius of the iteration.
    pub radius: Option<f64>,
    /// Ask/tell rounds the iteration took.
    pub rounds: u32,
    /// The verification that ran in the iteration, passed or not.
    pub verification: Option<Verification>,
    /// θ moved.
    pub accepted: bool,
    /// The winning candidate's index.
    pub best_candidate: Option<u32>,
    /// Its mean true return.
    pub best_mean: Option<f64>,
    /// Its test margin (t statistic over the critical value's scale; method-specific).
    pub best_margin: Option<f64>,
    /// Env steps the iteration spent.
    pub iteration_env_steps: u64,
    /// Env steps of the run so far.
    pub env_steps: u64,
    /// Rollouts of the run so far.
    pub rollouts: u64,
    /// Wall-clock seconds of the run so far, over all sessions.
    pub elapsed_s: f64,
    /// This iteration's rollouts per second of evaluation.
    pub rollouts_per_s: f64,
    /// This iteration's env steps per second of evaluation.
    pub env_steps_per_s: f64,
    /// Worker processes restarted, over all sessions.
    pub worker_restarts: u64,
    /// Jobs re-queued, over all sessions.
    pub jobs_requeued: u64,
    /// Evaluations of the iteration that failed.
    pub failed_evaluations: u32,
    /// The farm's worker events of the session (null in process).
    pub workers: Option<hdca_farm::WorkerEvents>,
    /// MuJoCo instability warnings of the iteration.
    pub sim_warnings: u64,
    /// The confirmation round could not measure the winner or θ.
    pub confirmation_failed: bool,
    /// Racing branches (`race.branches` > 1): the branch advanced, the leader, the race and the
    /// restarts of the iteration (null without a race).
    pub race: Option<hdca_core::RaceReport>,
    /// Why the run stopped, on its last line.
    pub stop: Option<String>,
    /// The verified stop: its episodes and figures, `false` for a stop on the screen alone, null
    /// before the run stops there.
    pub verified: serde_json::Value,
}

/// `Some(x)` for a finite x.
pub fn finite(x: f64) -> Option<f64> {
    x.is_finite().then_some(x)
}

impl MetricsLine {
    /// The fields an iteration report gives; the caller fills in the rates, the session totals
    /// and the farm's events.
    pub fn of(report: &IterationReport, elapsed_s: f64) -> MetricsLine {
        let mean = report.current.mean;
        MetricsLine {
            iteration: report.iteration,
            mean: finite(mean),
            std: finite(report.current.std()),
            mean_minus_std: finite(mean - report.current.std()),
            shaped_mean: finite(report.current_shaped.mean),
            shaped_std: finite(report.current_shaped.std()),
            radius: finite(report.radius),
            rounds: report.rounds,
            verification: report.verification.clone(),
            accepted: report.accepted,
            best_candidate: report.best_candidate,
            best_mean: finite(report.best_mean),
            best_margin: finite(report.best_margin),
            iteration_env_steps: report.iteration_env_steps,
            env_steps: report.env_steps,
            rollouts: report.rollouts,
            elapsed_s,
            rollouts_per_s: 0.0,
            env_steps_per_s: 0.0,
            worker_restarts: 0,
            jobs_requeued: 0,
            failed_evaluations: report.failed_evaluations,
            workers: None,
            sim_warnings: report.sim_warnings,
            confirmation_failed: report.confirmation_failed,
            race: report.race.clone(),
            stop: report.stop.as_ref().map(|r| r.to_string()),
            verified: crate::train::verified_json(report.stop.as_ref()),
        }
    }

    /// Every key a line has, in the order it is written.
    pub fn keys() -> Vec<String> {
        let report = IterationReport::empty(0, 0.1);
        match serde_json::to_value(MetricsLine::of(&report, 0.0)) {
            Ok(serde_json::Value::Object(m)) => m.keys().cloned().collect(),
            _ => unreachable!("a struct serialises to an object"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The key list the Python readers are checked against is this struct's (regenerate with
    /// HDCA_REGEN_VECTORS=1 after adding a key, and document it in docs/formats.md).
    #[test]
    fn the_key_file_is_what_rust_writes() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/data/metrics_keys.json");
        let fresh = serde_json::json!({
            "what": "the keys of every metrics.jsonl line, in the order hdca-run writes them (crates/hdca-run/src/metrics.rs)",
            "keys": MetricsLine::keys(),
        });
        if std::env::var_os("HDCA_REGEN_VECTORS").is_some() {
            std::fs::write(path, format!("{fresh:#}\n")).unwrap();
        }
        let committed: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(path).expect("tests/data/metrics_keys.json")).unwrap();
        assert_eq!(
            committed, fresh,
            "metrics.jsonl's keys changed: regenerate tests/data/metrics_keys.json with HDCA_REGEN_VECTORS=1"
        );
    }

    #[test]
    fn a_line_without_a_measurement_is_valid_json_with_nulls() {
        let mut report = IterationReport::empty(3, 0.1);
        report.current.mean = f64::NAN;
        let text = serde_json::to_string(&MetricsLine::of(&report, 1.5)).unwrap();
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        assert!(v["mean"].is_null() && v["mean_minus_std"].is_null(), "{text}");
        assert_eq!(v["iteration"], 3);
    }
}
