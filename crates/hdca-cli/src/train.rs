//! The training loop shared by every way of evaluating (in process now, the farm later): ask the
//! optimizer, evaluate, tell, record. It owns the run directory:
//!
//! - `config.toml`   the resolved configuration;
//! - `metrics.jsonl` one JSON object per iteration (see README "metrics.jsonl");
//! - `policy.json`   the current policy after the latest iteration (policy file format);
//! - `best.json`     the policy whose fresh evaluation had the highest mean − std so far;
//! - `status.json`   where the run stopped and why.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use hdca_core::{EvalResult, Hdca, IterationReport, Optimizer, Proposal};
use hdca_policy::{Normalizer, PolicyFile, PolicySpec};
use hdca_tasks::{MujocoTask, Runner};
use serde_json::json;

use crate::settings::Settings;

/// Something that evaluates a proposal's requests against base parameters θ^i.
pub trait Evaluator {
    /// One result per request of `proposal`, in order.
    fn evaluate(
        &mut self,
        proposal: &Proposal,
        params: &[f64],
        norm: Option<&Normalizer>,
    ) -> anyhow::Result<Vec<EvalResult>>;
}

/// Evaluation in this process, one rollout after another.
pub struct InProcess {
    runner: Runner,
    base: Vec<f64>,
}

impl InProcess {
    /// An evaluator over a loaded task.
    pub fn new(task: MujocoTask, spec: PolicySpec, track_stats: bool) -> Self {
        Self { base: vec![0.0; spec.num_params()], runner: Runner::new(task, spec, track_stats) }
    }
}

impl Evaluator for InProcess {
    fn evaluate(
        &mut self,
        proposal: &Proposal,
        params: &[f64],
        norm: Option<&Normalizer>,
    ) -> anyhow::Result<Vec<EvalResult>> {
        self.base.copy_from_slice(params);
        Ok(self.runner.evaluate_proposal(&mut self.base, proposal, norm))
    }
}

/// Evaluation on a farm of worker processes.
pub struct OnFarm(pub hdca_farm::Farm);

impl Evaluator for OnFarm {
    fn evaluate(
        &mut self,
        proposal: &Proposal,
        params: &[f64],
        norm: Option<&Normalizer>,
    ) -> anyhow::Result<Vec<EvalResult>> {
        Ok(self.0.evaluate(proposal, params, norm)?)
    }
}

/// The policy spec of a run, with the loaded model's action bounds.
pub fn policy_spec(settings: &Settings, task: &MujocoTask) -> PolicySpec {
    let info = task.info();
    PolicySpec::new(settings.arch, info.obs_dim, info.act_dim, task.act_low().to_vec(), task.act_high().to_vec())
}

/// How a training run ended.
pub struct Summary {
    /// Final iteration counter.
    pub iterations: u64,
    /// Last report.
    pub last: Option<IterationReport>,
    /// Run directory.
    pub run_dir: PathBuf,
}

/// Train from scratch into `run_dir`, evaluating with `evaluator`.
pub fn train(
    settings: &Settings,
    spec: &PolicySpec,
    run_dir: &Path,
    evaluator: &mut dyn Evaluator,
) -> anyhow::Result<Summary> {
    std::fs::create_dir_all(run_dir).with_context(|| format!("creating run directory {}", run_dir.display()))?;
    write_atomic(&run_dir.join("config.toml"), settings.resolved_toml().as_bytes())?;
    let obs_dim = settings.normalize.then_some(spec.obs_dim);
    let mut opt = Hdca::new(settings.hdca.clone(), spec.initial_params(settings.hdca.seed), obs_dim)
        .map_err(|e| crate::UserError(e.to_string()))?;
    let metrics_path = run_dir.join("metrics.jsonl");
    let mut metrics =
        std::fs::File::create(&metrics_path).with_context(|| format!("creating {}", metrics_path.display()))?;
    let task_name = settings.task.to_string();
    let started = Instant::now();
    let mut best_score = f64::NEG_INFINITY;
    let mut last = None;
    PolicyFile::from_params(&task_name, spec, opt.params(), None).write(&run_dir.join("policy.json"))?;
    tracing::info!(task = %task_name, algo = %settings.hdca.algorithm, params = spec.num_params(), run_dir = %run_dir.display(), "training");

    while let Ok(proposal) = opt.ask() {
        let norm = opt.obs_stats().map(Normalizer::from_stats);
        let params_before = opt.params().to_vec();
        let count_before = opt.obs_stats().map_or(0, |s| s.count);
        let t0 = Instant::now();
        let results = match evaluator.evaluate(&proposal, &params_before, norm.as_ref()) {
            Ok(r) => r,
            Err(e) => {
                let interrupted = e
                    .downcast_ref::<hdca_farm::FarmError>()
                    .is_some_and(|f| matches!(f, hdca_farm::FarmError::Interrupted));
                let status = json!({
                    "state": if interrupted { "interrupted" } else { "failed" },
                    "iteration": opt.iteration(),
                    "note": "stopped during this iteration; policy.json holds the policy it started from",
                    "error": format!("{e:#}"),
                    "elapsed_s": started.elapsed().as_secs_f64(),
                });
                write_atomic(&run_dir.join("status.json"), format!("{status:#}\n").as_bytes())?;
                return Err(e);
            }
        };
        let eval_secs = t0.elapsed().as_secs_f64();
        let report = opt.tell(&results).context("optimizer rejected the results")?;
        let elapsed = started.elapsed().as_secs_f64();
        let score = report.current.mean - report.current.std();
        // θ^i (the policy just measured) is what the score belongs to.
        if score > best_score {
            best_score = score;
            PolicyFile::from_params(&task_name, spec, &params_before, norm.as_ref().map(|n| (n, count_before)))
                .write(&run_dir.join("best.json"))?;
        }
        let norm_after = opt.obs_stats().map(Normalizer::from_stats);
        let count_after = opt.obs_stats().map_or(0, |s| s.count);
        PolicyFile::from_params(&task_name, spec, opt.params(), norm_after.as_ref().map(|n| (n, count_after)))
            .write(&run_dir.join("policy.json"))?;
        let rollouts_this = (proposal.evals.len() * settings.hdca.rollouts) as f64;
        let line = json!({
            "iteration": report.iteration,
            "mean": report.current.mean,
            "std": report.current.std(),
            "mean_minus_std": score,
            "accepted": report.accepted,
            "best_candidate": report.best_candidate,
            "best_mean": finite_or_null(report.best_mean),
            "best_margin": finite_or_null(report.best_margin),
            "iteration_env_steps": report.iteration_env_steps,
            "env_steps": report.env_steps,
            "rollouts": report.rollouts,
            "elapsed_s": elapsed,
            "rollouts_per_s": rollouts_this / eval_secs.max(1e-9),
            "env_steps_per_s": report.iteration_env_steps as f64 / eval_secs.max(1e-9),
            "stop": report.stop.as_ref().map(|s| s.to_string()),
        });
        writeln!(metrics, "{line}")?;
        metrics.flush()?;
        let _ = writeln!(
            crate::Tee,
            "iter {:>4} | return {:>9.2} ± {:<8.2} | {} | margin {:>+8.3} | {:>6.2}M steps | {:>7.0} rollouts/s | {}",
            report.iteration,
            report.current.mean,
            report.current.std(),
            if report.accepted { "accepted" } else { "kept    " },
            report.best_margin,
            report.env_steps as f64 / 1e6,
            rollouts_this / eval_secs.max(1e-9),
            hms(elapsed),
        );
        let stop = report.stop.clone();
        last = Some(report);
        if let Some(reason) = stop {
            tracing::info!(%reason, "run finished");
            break;
        }
    }
    let status = json!({
        "state": "finished",
        "iteration": opt.iteration(),
        "stop": opt.stopped().map(|s| s.to_string()),
        "elapsed_s": started.elapsed().as_secs_f64(),
    });
    write_atomic(&run_dir.join("status.json"), format!("{status:#}\n").as_bytes())?;
    Ok(Summary { iterations: opt.iteration(), last, run_dir: run_dir.to_path_buf() })
}

fn finite_or_null(x: f64) -> serde_json::Value {
    if x.is_finite() { json!(x) } else { serde_json::Value::Null }
}

/// `HH:MM:SS`.
pub fn hms(secs: f64) -> String {
    let s = secs as u64;
    format!("{:02}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
}

/// Write a file atomically: temporary file, fsync, rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    let tmp = path.with_extension("partial");
    let mut f = std::fs::File::create(&tmp).with_context(|| format!("writing {}", tmp.display()))?;
    f.write_all(bytes)?;
    f.sync_all()?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming into {}", path.display()))?;
    Ok(())
}
