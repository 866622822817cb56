//! `hdca-farm eval`: run a saved policy for N episodes and report the returns.

use std::path::Path;

use hdca_core::draws::{derive, kind};
use hdca_policy::{PolicyFile, Workspace};
use hdca_tasks::{TaskId, models_dir, rollout};
use serde_json::json;

use crate::UserError;

/// Episode returns of a policy file on a task.
pub fn run(task: &str, policy: &Path, episodes: usize, seed: u64, as_json: bool) -> anyhow::Result<()> {
    let task_id: TaskId = task.parse().map_err(|e: hdca_tasks::TaskError| UserError(e.to_string()))?;
    if episodes == 0 {
        return Err(UserError("--episodes must be at least 1".into()).into());
    }
    let doc = PolicyFile::read(policy).map_err(|e| UserError(e.to_string()))?;
    let info = task_id.info();
    let (spec, params, norm) = doc
        .into_parts(info.obs_dim, info.act_dim)
        .map_err(|why| UserError(format!("policy file {}: {why}", policy.display())))?;
    let mut t = task_id.load(&models_dir())?;
    let mut ws = Workspace::new(&spec);
    let mut returns = Vec::with_capacity(episodes);
    let mut steps = Vec::with_capacity(episodes);
    for e in 0..episodes as u64 {
        let out = rollout(&mut t, &spec, &params, norm.as_ref(), derive(seed, &[kind::EVAL, e]), None, &mut ws);
        returns.push(out.ret);
        steps.push(out.steps);
    }
    let n = returns.len() as f64;
    let mean = returns.iter().sum::<f64>() / n;
    let std = if returns.len() > 1 {
        (returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
    } else {
        0.0
    };
    if as_json {
        let doc = json!({ "task": info.name, "policy": policy.display().to_string(), "episodes": episodes,
                          "seed": seed, "mean": mean, "std": std, "returns": returns, "steps": steps });
        println!("{doc}");
    } else {
        println!("{}: {episodes} episodes, return {mean:.3} ± {std:.3} (sample std)", info.name);
        for (i, (r, s)) in returns.iter().zip(&steps).enumerate() {
            println!("  episode {i:>3}: return {r:>10.3}  steps {s:>4}");
        }
    }
    Ok(())
}
