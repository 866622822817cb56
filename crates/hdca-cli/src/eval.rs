//! `hdca-farm eval`: run a saved policy for N episodes and report the returns. Native tasks run
//! in this process; a `gym:` task runs its episodes on one Python worker (a one-slot farm).

use std::path::Path;

use hdca_core::draws::{derive, kind};
use hdca_core::{EvalRequest, Proposal};
use hdca_policy::{PolicyFile, Workspace};
use hdca_tasks::{TaskRef, models_dir, rollout};
use serde_json::json;

use hdca_run::UserError;

/// Episode returns of a policy file on a task.
pub fn run(task: &str, policy: &Path, episodes: usize, seed: u64, as_json: bool) -> anyhow::Result<()> {
    let task_ref = hdca_run::settings::resolve_task(task)?;
    if episodes == 0 || episodes > hdca_core::config::limits::MAX_ROLLOUTS {
        let max = hdca_core::config::limits::MAX_ROLLOUTS;
        return Err(UserError(format!("--episodes must lie in 1..={max}, got {episodes}")).into());
    }
    let doc = PolicyFile::read(policy).map_err(|e| UserError(e.to_string()))?;
    if gym_name(&doc.task) != task_ref.gym_id() {
        return Err(UserError(format!(
            "policy file {} was trained on {}, not on {} (--env)",
            policy.display(),
            doc.task,
            task_ref.name()
        ))
        .into());
    }
    let (spec, params, norm) = doc
        .into_parts(task_ref.obs_dim(), task_ref.act_dim())
        .map_err(|why| UserError(format!("policy file {}: {why}", policy.display())))?;
    let seeds: Vec<u64> = (0..episodes as u64).map(|e| derive(seed, &[kind::EVAL, e])).collect();
    let (returns, steps): (Vec<f64>, Vec<u64>) = match &task_ref {
        TaskRef::Native(task_id) => {
            let mut t = task_id.load(&models_dir())?;
            let mut ws = Workspace::new(&spec);
            seeds
                .iter()
                .map(|&s| {
                    let out = rollout(&mut t, &spec, &params, norm.as_ref(), s, None, &mut ws);
                    (out.ret, out.steps as u64)
                })
                .unzip()
        }
        TaskRef::Gym(_) => {
            // One Python worker (a gym: task has no Rust worker, so `exe` is not used).
            let mut farm = hdca_farm::Farm::start(hdca_farm::FarmOptions {
                depth: 1,
                ..hdca_farm::FarmOptions::new(task_ref.clone(), spec.clone(), 1, std::env::current_exe()?)
            })?;
            let evals = vec![EvalRequest { index: 0, deltas: vec![], seeds, noise: None, block: vec![] }];
            let p = Proposal { iteration: 0, block: vec![], evals, confirmation: false };
            let mut r = farm.evaluate(&p, &params, norm.as_ref())?;
            farm.shutdown();
            let r = r.remove(0);
            anyhow::ensure!(!r.failed, "the Python worker could not run the episodes (see the log above)");
            (r.returns, r.steps)
        }
    };
    let name = task_ref.name();
    let n = returns.len() as f64;
    let mean = returns.iter().sum::<f64>() / n;
    let std = if returns.len() > 1 {
        (returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
    } else {
        0.0
    };
    if as_json {
        let doc = json!({ "task": name, "policy": policy.display().to_string(), "episodes": episodes,
                          "seed": seed, "mean": mean, "std": std, "returns": returns, "steps": steps });
        println!("{doc}");
    } else {
        println!("{name}: {episodes} episodes, return {mean:.3} ± {std:.3} (sample std)");
        for (i, (r, s)) in returns.iter().zip(&steps).enumerate() {
            println!("  episode {i:>3}: return {r:>10.3}  steps {s:>4}");
        }
    }
    Ok(())
}

/// The Gymnasium id a task name stands for: a native task and its `gym:` twin ("Hopper" and
/// "gym:Hopper-v5") are one task, with the same dynamics and the same policy.
fn gym_name(name: &str) -> String {
    match name.parse::<hdca_tasks::TaskId>() {
        Ok(t) => t.info().gym_id.to_string(),
        Err(_) => name.strip_prefix("gym:").unwrap_or(name).to_string(),
    }
}
