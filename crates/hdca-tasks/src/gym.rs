//! Tasks that exist only in Python (`gym:<id>`): any registered Gymnasium id, or `module:Class`
//! for a user's own environment class. Their rollouts run in Python workers
//! (python/hdca_farm); the supervisor only needs their sizes and action bounds, which it asks
//! the provisioned Python for once (`python -m hdca_farm.probe ID`).

use std::path::PathBuf;
use std::process::Command;

use crate::{MujocoTask, TaskError, TaskId, TaskOptions, models_dir};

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

/// A native task as a run uses it: its arguments, and what its model gives (sizes, action
/// bounds, the reset rule Python workers copy), read once when the run's settings are resolved.
#[derive(Clone, Debug, PartialEq)]
pub struct NativeTask {
    /// The task's arguments (Gymnasium's defaults unless a `[task]` table changed them).
    pub options: TaskOptions,
    /// Observation size.
    pub obs_dim: usize,
    /// Action size.
    pub act_dim: usize,
    /// Lower action bounds.
    pub act_low: Vec<f64>,
    /// Upper action bounds.
    pub act_high: Vec<f64>,
    /// The reset rule ([`MujocoTask::reset_doc`]).
    pub reset: serde_json::Value,
}

impl NativeTask {
    /// Load the task's model (from the provisioned models folder unless `xml_file` is a path)
    /// to describe it; a model that does not fit the task is an error naming file and mismatch.
    pub fn describe(options: TaskOptions) -> Result<Self, TaskError> {
        let t = options.task().load_with(&models_dir(), &options)?;
        Ok(Self {
            obs_dim: t.obs_dim(),
            act_dim: t.act_dim(),
            act_low: t.act_low().to_vec(),
            act_high: t.act_high().to_vec(),
            reset: t.reset_doc(),
            options,
        })
    }

    /// Which task.
    pub fn id(&self) -> TaskId {
        self.options.task()
    }

    /// Load a simulation of it.
    pub fn load(&self) -> Result<MujocoTask, TaskError> {
        self.id().load_with(&models_dir(), &self.options)
    }
}

/// A task of a run: native (Rust + MuJoCo, also runnable by Python workers through its
/// Gymnasium id) or Python-only.
#[derive(Clone, Debug, PartialEq)]
pub enum TaskRef {
    /// One of the native MuJoCo tasks.
    Native(NativeTask),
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
            None => {
                let id: TaskId = name.parse()?;
                TaskRef::native_with(TaskOptions::defaults(id))
            }
        }
    }

    /// A native task with `options` (described by loading its model).
    pub fn native_with(options: TaskOptions) -> Result<TaskRef, TaskError> {
        Ok(TaskRef::Native(NativeTask::describe(options)?))
    }

    /// The name the run, its files and the handshake use ("Hopper", "gym:LunarLanderContinuous-v3").
    pub fn name(&self) -> String {
        match self {
            TaskRef::Native(t) => t.id().to_string(),
            TaskRef::Gym(g) => format!("gym:{}", g.env),
        }
    }

    /// The Gymnasium id a Python worker builds for this task.
    pub fn gym_id(&self) -> String {
        match self {
            TaskRef::Native(t) => t.id().info().gym_id.to_string(),
            TaskRef::Gym(g) => g.env.clone(),
        }
    }

    /// Observation size.
    pub fn obs_dim(&self) -> usize {
        match self {
            TaskRef::Native(t) => t.obs_dim,
            TaskRef::Gym(g) => g.obs_dim,
        }
    }

    /// Action size.
    pub fn act_dim(&self) -> usize {
        match self {
            TaskRef::Native(t) => t.act_dim,
            TaskRef::Gym(g) => g.act_dim,
        }
    }

    /// Episode step limit.
    pub fn max_steps(&self) -> u32 {
        match self {
            TaskRef::Native(t) => t.id().info().max_steps,
            TaskRef::Gym(g) => g.max_steps,
        }
    }

    /// Which native task, if this is one.
    pub fn native(&self) -> Option<TaskId> {
        self.native_task().map(NativeTask::id)
    }

    /// The native task, if this is one.
    pub fn native_task(&self) -> Option<&NativeTask> {
        match self {
            TaskRef::Native(t) => Some(t),
            TaskRef::Gym(_) => None,
        }
    }

    /// The shape of an `arch` policy for this task, with its action bounds.
    pub fn policy_spec(&self, arch: hdca_policy::Architecture) -> hdca_policy::PolicySpec {
        match self {
            TaskRef::Native(t) => {
                hdca_policy::PolicySpec::new(arch, t.obs_dim, t.act_dim, t.act_low.clone(), t.act_high.clone())
            }
            TaskRef::Gym(g) => g.policy_spec(arch),
        }
    }
}

impl std::fmt::Display for TaskRef {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.name())
    }
}

/// `python -m hdca_farm.probe env [more]`'s JSON; an error gives the probe's last line.
fn run_probe(env: &str, more: &[&str]) -> Result<serde_json::Value, TaskError> {
    let py = python_exe();
    let bad = |why: String| TaskError::Gym { env: env.to_string(), why };
    let out = Command::new(&py).args(["-m", "hdca_farm.probe", env]).args(more).output().map_err(|e| {
        bad(format!("cannot run {} ({e}); run scripts/provision or set HDCA_FARM_PYTHON", py.display()))
    })?;
    if !out.status.success() {
        let msg = String::from_utf8_lossy(&out.stderr);
        let last = msg.lines().rev().find(|l| !l.trim().is_empty()).unwrap_or("probe failed");
        return Err(bad(last.trim().to_string()));
    }
    serde_json::from_slice(&out.stdout).map_err(|e| bad(format!("unreadable probe output: {e}")))
}

impl GymTask {
    /// The hash of the task's reference rollouts with an `arch` policy, as this host's Python
    /// gives them (`python -m hdca_farm.probe ID --reference ARCH`): two episodes of a fixed
    /// policy. Hosts whose Gymnasium, NumPy or environment code differ give other bits.
    pub fn reference_hash(&self, arch: hdca_policy::Architecture) -> Result<u64, TaskError> {
        let bad = |why: String| TaskError::Gym { env: self.env.clone(), why };
        let arch = serde_json::to_string(&arch).map_err(|e| bad(format!("the policy shape: {e}")))?;
        let doc = run_probe(&self.env, &["--reference", &arch])?;
        doc["reference"]
            .as_str()
            .and_then(|h| u64::from_str_radix(h, 16).ok())
            .ok_or_else(|| bad("the probe gave no reference hash".into()))
    }

    /// Ask the provisioned Python what `env` is (`python -m hdca_farm.probe`).
    pub fn probe(env: &str) -> Result<GymTask, TaskError> {
        let bad = |why: String| TaskError::Gym { env: env.to_string(), why };
        let doc = run_probe(env, &[])?;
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
