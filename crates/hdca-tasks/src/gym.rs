//! Tasks that exist only in Python (`gym:<id>`): any registered Gymnasium id, or `module:Class`
//! for a user's own environment class. Their rollouts run in Python workers
//! (python/hdca_farm); the supervisor only needs their sizes and action bounds, which it asks
//! the provisioned Python for once (`python -m hdca_farm.probe ID`).

use std::path::PathBuf;
use std::process::Command;

use crate::{TaskError, TaskId};

/// A Python-only task as the probe described it.
#[derive(Clone, Debug, PartialEq)]
pub struct GymTask {
    /// The Gymnasium id or `module:Class` (without the `gym:` prefix).
    pub env: String,
    /// Observation size.
    pub obs_dim: usize,
    /// Action size.
    pub act_dim: usize,
    /// Lower action bounds (−∞ where the space has none).
    pub act_low: Vec<f64>,
    /// Upper action bounds (+∞ where the space has none).
    pub act_high: Vec<f64>,
    /// Episode step limit (the registration's `max_episode_steps`, else 1000).
    pub max_steps: u32,
    /// The registration's `reward_threshold`, if any.
    pub threshold: Option<f64>,
}

/// A task of a run: native (Rust + MuJoCo, also runnable by Python workers through its
/// Gymnasium id) or Python-only.
#[derive(Clone, Debug, PartialEq)]
pub enum TaskRef {
    /// One of the native MuJoCo tasks.
    Native(TaskId),
    /// A Python-only task.
    Gym(GymTask),
}

/// The Python interpreter of the provisioned environment: `$HDCA_FARM_PYTHON` at run time, else
/// the checkout's `.deps/venv/bin/python` as recorded at build time, else `python3`.
pub fn python_exe() -> PathBuf {
    if let Some(p) = std::env::var_os("HDCA_FARM_PYTHON") {
        return PathBuf::from(p);
    }
    PathBuf::from(option_env!("HDCA_FARM_PYTHON").unwrap_or("python3"))
}

impl GymTask {
    /// The shape of an `arch` policy for this task, with the probed action bounds.
    pub fn policy_spec(&self, arch: hdca_policy::Architecture) -> hdca_policy::PolicySpec {
        hdca_policy::PolicySpec::new(arch, self.obs_dim, self.act_dim, self.act_low.clone(), self.act_high.clone())
    }
}

impl TaskRef {
    /// Parse a task name: `gym:<id>` is probed through Python; anything else must be native.
    pub fn resolve(name: &str) -> Result<TaskRef, TaskError> {
        match name.trim().strip_prefix("gym:") {
            Some(env) => Ok(TaskRef::Gym(GymTask::probe(env)?)),
            None => Ok(TaskRef::Native(name.parse()?)),
        }
    }

    /// The name the run, its files and the handshake use ("Hopper", "gym:LunarLanderContinuous-v3").
    pub fn name(&self) -> String {
        match self {
            TaskRef::Native(t) => t.to_string(),
            TaskRef::Gym(g) => format!("gym:{}", g.env),
        }
    }

    /// The Gymnasium id a Python worker builds for this task.
    pub fn gym_id(&self) -> String {
        match self {
            TaskRef::Native(t) => t.info().gym_id.to_string(),
            TaskRef::Gym(g) => g.env.clone(),
        }
    }

    /// Observation size.
    pub fn obs_dim(&self) -> usize {
        match self {
            TaskRef::Native(t) => t.info().obs_dim,
            TaskRef::Gym(g) => g.obs_dim,
        }
    }

    /// Action size.
    pub fn act_dim(&self) -> usize {
        match self {
            TaskRef::Native(t) => t.info().act_dim,
            TaskRef::Gym(g) => g.act_dim,
        }
    }

    /// Episode step limit.
    pub fn max_steps(&self) -> u32 {
        match self {
            TaskRef::Native(t) => t.info().max_steps,
            TaskRef::Gym(g) => g.max_steps,
        }
    }

    /// The native task, if this is one.
    pub fn native(&self) -> Option<TaskId> {
        match self {
            TaskRef::Native(t) => Some(*t),
            TaskRef::Gym(_) => None,
        }
    }
}

impl std::fmt::Display for TaskRef {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.name())
    }
}

impl GymTask {
    /// Ask the provisioned Python what `env` is (`python -m hdca_farm.probe`).
    pub fn probe(env: &str) -> Result<GymTask, TaskError> {
        let py = python_exe();
        let bad = |why: String| TaskError::Gym { env: env.to_string(), why };
        let out = Command::new(&py).args(["-m", "hdca_farm.probe", env]).output().map_err(|e| {
            bad(format!("cannot run {} ({e}); run scripts/provision or set HDCA_FARM_PYTHON", py.display()))
        })?;
        if !out.status.success() {
            let msg = String::from_utf8_lossy(&out.stderr);
            let last = msg.lines().rev().find(|l| !l.trim().is_empty()).unwrap_or("probe failed");
            return Err(bad(last.trim().to_string()));
        }
        let doc: serde_json::Value =
            serde_json::from_slice(&out.stdout).map_err(|e| bad(format!("unreadable probe output: {e}")))?;
        let dim = |k: &str| doc[k].as_u64().map(|x| x as usize).ok_or_else(|| bad(format!("probe gave no {k}")));
        let bounds = |k: &str, inf: f64| -> Result<Vec<f64>, TaskError> {
            doc[k]
                .as_array()
                .ok_or_else(|| bad(format!("probe gave no {k}")))
                .map(|a| a.iter().map(|x| x.as_f64().unwrap_or(inf)).collect())
        };
        let (obs_dim, act_dim) = (dim("obs_dim")?, dim("act_dim")?);
        let (act_low, act_high) = (bounds("act_low", f64::NEG_INFINITY)?, bounds("act_high", f64::INFINITY)?);
        if act_low.len() != act_dim || act_high.len() != act_dim {
            return Err(bad("action bounds do not match the action size".into()));
        }
        Ok(GymTask {
            env: env.to_string(),
            obs_dim,
            act_dim,
            act_low,
            act_high,
            max_steps: doc["max_steps"].as_u64().map_or(1000, |x| x as u32),
            threshold: doc["reward_threshold"].as_f64(),
        })
    }
}
