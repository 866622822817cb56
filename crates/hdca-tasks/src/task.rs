use std::path::{Path, PathBuf};
use std::sync::Arc;

use hdca_core::draws::Stream;
use mujoco_rs::prelude::*;

/// The tasks this build implements natively.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum TaskId {
    /// Hopper-v5.
    Hopper,
    /// Swimmer-v5.
    Swimmer,
    /// HalfCheetah-v5.
    HalfCheetah,
    /// Walker2d-v5.
    Walker2d,
}

/// Static facts of a task.
#[derive(Clone, Debug, PartialEq)]
pub struct TaskInfo {
    /// Canonical name ("Hopper").
    pub name: &'static str,
    /// Gymnasium id this task reproduces.
    pub gym_id: &'static str,
    /// Model file in the provisioned models folder.
    pub model_file: &'static str,
    /// MuJoCo steps per environment step.
    pub frame_skip: usize,
    /// Observation size.
    pub obs_dim: usize,
    /// Action size.
    pub act_dim: usize,
    /// Episode length limit (gymnasium's TimeLimit).
    pub max_steps: u32,
    /// Solve threshold on mean − std of returns (paper Table 2; Walker2d from ARS, Mania et al.).
    pub threshold: f64,
    /// Reset noise (gymnasium's `reset_noise_scale`): qpos gets Uniform(−s, s) added, and qvel
    /// the same, or s·N(0, 1) when `reset_qvel_normal` (HalfCheetah). Python workers read it
    /// from the run description (`farm.json` `reset`), so there is one source.
    pub reset_scale: f64,
    /// Whether qvel's reset noise is normal rather than uniform.
    pub reset_qvel_normal: bool,
}

/// Errors loading or using a task.
#[derive(Debug, thiserror::Error)]
pub enum TaskError {
    /// The task name is not one of ours.
    #[error(
        "unknown task {0:?}; native tasks: Hopper, Swimmer, HalfCheetah, Walker2d; Python-only ones: gym:<Gymnasium id> or gym:module:Class"
    )]
    Unknown(String),
    /// The models folder or file is missing.
    #[error(
        "model file {0} not found; run scripts/provision (or set HDCA_FARM_MODELS to the folder of Gymnasium's MuJoCo XMLs)"
    )]
    MissingModel(PathBuf),
    /// MuJoCo refused the model.
    #[error("MuJoCo could not load {path}: {why}")]
    Load {
        /// The model file.
        path: PathBuf,
        /// MuJoCo's message.
        why: String,
    },
    /// A Python-only (`gym:`) task could not be described.
    #[error("environment gym:{env}: {why}")]
    Gym {
        /// The Gymnasium id or module:Class.
        env: String,
        /// What went wrong.
        why: String,
    },
    /// A state of the wrong size was given to `reset_to`.
    #[error("state size mismatch: {0}")]
    State(String),
}

impl std::str::FromStr for TaskId {
    type Err = TaskError;
    fn from_str(s: &str) -> Result<Self, TaskError> {
        // Accept the Gymnasium ids too, case-insensitively.
        let key = s.trim().to_ascii_lowercase();
        let key = key.strip_suffix("-v5").unwrap_or(&key);
        Ok(match key {
            "hopper" => TaskId::Hopper,
            "swimmer" => TaskId::Swimmer,
            "halfcheetah" | "half_cheetah" | "half-cheetah" => TaskId::HalfCheetah,
            "walker2d" | "walker" => TaskId::Walker2d,
            _ => return Err(TaskError::Unknown(s.to_string())),
        })
    }
}

impl std::fmt::Display for TaskId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.info().name)
    }
}

impl TaskId {
    /// All native tasks.
    pub const ALL: [TaskId; 4] = [TaskId::Hopper, TaskId::Swimmer, TaskId::HalfCheetah, TaskId::Walker2d];

    /// Static facts.
    pub fn info(self) -> TaskInfo {
        let t = |name, gym_id, model_file, frame_skip, obs_dim, act_dim, threshold, reset: (f64, bool)| TaskInfo {
            name,
            gym_id,
            model_file,
            frame_skip,
            obs_dim,
            act_dim,
            max_steps: 1000,
            threshold,
            reset_scale: reset.0,
            reset_qvel_normal: reset.1,
        };
        match self {
            TaskId::Hopper => t("Hopper", "Hopper-v5", "hopper.xml", 4, 11, 3, 3120.0, (5e-3, false)),
            TaskId::Swimmer => t("Swimmer", "Swimmer-v5", "swimmer.xml", 4, 8, 2, 325.0, (0.1, false)),
            TaskId::HalfCheetah => {
                t("HalfCheetah", "HalfCheetah-v5", "half_cheetah.xml", 5, 17, 6, 3430.0, (0.1, true))
            }
            TaskId::Walker2d => t("Walker2d", "Walker2d-v5", "walker2d_v5.xml", 4, 17, 6, 4390.0, (5e-3, false)),
        }
    }

    /// Load the task's model from `models` (the folder of Gymnasium's XMLs).
    pub fn load(self, models: &Path) -> Result<MujocoTask, TaskError> {
        MujocoTask::load(self, models)
    }
}

/// The provisioned models folder: `$HDCA_FARM_MODELS` at run time, else the checkout's
/// `.deps/models` as recorded at build time (.cargo/config.toml), else `.deps/models`.
pub fn models_dir() -> PathBuf {
    if let Some(p) = std::env::var_os("HDCA_FARM_MODELS") {
        return PathBuf::from(p);
    }
    PathBuf::from(option_env!("HDCA_FARM_MODELS").unwrap_or(".deps/models"))
}

/// Result of one environment step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepOutcome {
    /// Reward of the step.
    pub reward: f64,
    /// The episode ended by the task's own rule (Hopper/Walker2d unhealthy).
    pub terminated: bool,
    /// The episode hit the step limit.
    pub truncated: bool,
}

/// A loaded task: one model and its simulation state, reused across episodes.
pub struct MujocoTask {
    id: TaskId,
    info: TaskInfo,
    data: MjData<Arc<MjModel>>,
    init_qpos: Vec<f64>,
    init_qvel: Vec<f64>,
    dt: f64,
    obs: Vec<f64>,
    steps: u32,
    act_low: Vec<f64>,
    act_high: Vec<f64>,
    /// Sum of MuJoCo's bad-qpos/qvel/qacc warning counters after the last step.
    warn_seen: i64,
    /// Instability warnings in the current episode.
    sim_warnings: u64,
}

/// MuJoCo warnings that mean the simulation blew up (it then resets mjData itself).
const INSTABILITY: [MjtWarning; 3] =
    [MjtWarning::mjWARN_BADQPOS, MjtWarning::mjWARN_BADQVEL, MjtWarning::mjWARN_BADQACC];

impl MujocoTask {
    fn load(id: TaskId, models: &Path) -> Result<Self, TaskError> {
        let info = id.info();
        let path = models.join(info.model_file);
        if !path.is_file() {
            return Err(TaskError::MissingModel(path));
        }
        let model = MjModel::from_xml(&path).map_err(|e| TaskError::Load { path: path.clone(), why: e.to_string() })?;
        let model = Arc::new(model);
        let (nq, nv, nu) = (model.ffi().nq as usize, model.ffi().nv as usize, model.ffi().nu as usize);
        let dt = model.ffi().opt.timestep * info.frame_skip as f64;
        let ctrlrange = model.actuator_ctrlrange();
        let act_low = ctrlrange.iter().map(|r| r[0]).collect();
        let act_high = ctrlrange.iter().map(|r| r[1]).collect();
        let data = MjData::new(Arc::clone(&model));
        let (init_qpos, init_qvel) = (data.qpos().to_vec(), data.qvel().to_vec());
        assert_eq!(nu, info.act_dim, "{} model has {nu} actuators", info.name);
        assert_eq!(init_qpos.len(), nq);
        assert_eq!(init_qvel.len(), nv);
        let mut task = Self {
            id,
            info,
            data,
            init_qpos,
            init_qvel,
            dt,
            obs: Vec::new(),
            steps: 0,
            act_low,
            act_high,
            warn_seen: 0,
            sim_warnings: 0,
        };
        task.obs = vec![0.0; task.info.obs_dim];
        task.write_obs();
        Ok(task)
    }

    /// Which task this is.
    pub fn id(&self) -> TaskId {
        self.id
    }

    /// Static facts.
    pub fn info(&self) -> &TaskInfo {
        &self.info
    }

    /// Lower action bounds (the actuators' ctrlrange).
    pub fn act_low(&self) -> &[f64] {
        &self.act_low
    }

    /// Upper action bounds.
    pub fn act_high(&self) -> &[f64] {
        &self.act_high
    }

    /// The shape of an `arch` policy for this task, with the model's action bounds.
    pub fn policy_spec(&self, arch: hdca_policy::Architecture) -> hdca_policy::PolicySpec {
        let i = self.id.info();
        hdca_policy::PolicySpec::new(arch, i.obs_dim, i.act_dim, self.act_low.clone(), self.act_high.clone())
    }

    /// The current observation.
    pub fn obs(&self) -> &[f64] {
        &self.obs
    }

    /// Steps taken in the current episode.
    pub fn steps(&self) -> u32 {
        self.steps
    }

    /// Current qpos (for tests and diagnostics).
    pub fn qpos(&self) -> &[f64] {
        self.data.qpos()
    }

    /// Start an episode with reset noise drawn from `seed`'s stream (gymnasium's reset_model
    /// distributions: Hopper, Swimmer, Walker2d uniform on qpos and qvel; HalfCheetah uniform on
    /// qpos and scaled standard normal on qvel). All qpos draws come before the qvel draws.
    pub fn reset(&mut self, seed: u64) -> &[f64] {
        let mut rng = Stream::from_key(seed);
        let info = self.id.info();
        let (qpos_scale, qvel_normal) = (info.reset_scale, info.reset_qvel_normal);
        let qpos: Vec<f64> = self.init_qpos.iter().map(|q| q + rng.uniform(-qpos_scale, qpos_scale)).collect();
        let qvel: Vec<f64> = if qvel_normal {
            self.init_qvel.iter().map(|v| v + qpos_scale * rng.normal()).collect()
        } else {
            self.init_qvel.iter().map(|v| v + rng.uniform(-qpos_scale, qpos_scale)).collect()
        };
        self.reset_to(&qpos, &qvel).expect("sizes match by construction")
    }

    /// Start an episode from an exact initial state (gymnasium's mj_resetData then set_state).
    pub fn reset_to(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<&[f64], TaskError> {
        if qpos.len() != self.init_qpos.len() || qvel.len() != self.init_qvel.len() {
            return Err(TaskError::State(format!(
                "{} needs qpos of {} and qvel of {}, got {} and {}",
                self.info.name,
                self.init_qpos.len(),
                self.init_qvel.len(),
                qpos.len(),
                qvel.len()
            )));
        }
        self.data.reset();
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.data.forward();
        self.steps = 0;
        self.sim_warnings = 0;
        self.warn_seen = self.instability_count();
        self.write_obs();
        Ok(&self.obs)
    }

    /// One environment step with `action` (unclipped, as gymnasium does).
    pub fn step(&mut self, action: &[f64]) -> StepOutcome {
        debug_assert_eq!(action.len(), self.info.act_dim);
        let x_before = self.data.qpos()[0];
        self.data.ctrl_mut().copy_from_slice(action);
        for _ in 0..self.info.frame_skip {
            self.data.step();
        }
        self.data.rne_post_constraint();
        self.steps += 1;
        // MuJoCo zeroes the counters when it auto-resets and then counts the event, so a drop
        // followed by a positive value is a new event too.
        let now = self.instability_count();
        if now > self.warn_seen {
            self.sim_warnings += (now - self.warn_seen) as u64;
        } else if now < self.warn_seen && now > 0 {
            self.sim_warnings += now as u64;
        }
        self.warn_seen = now;
        let qpos = self.data.qpos();
        let x_velocity = (qpos[0] - x_before) / self.dt;
        // Swimmer computes an xy velocity, but only x enters the reward.
        // np.sum(np.square(action)) over < 8 elements is a left-to-right loop.
        let sq: f64 = action.iter().fold(0.0, |acc, a| acc + a * a);
        let (reward, terminated) = match self.id {
            TaskId::Hopper | TaskId::Walker2d => {
                let healthy = self.is_healthy();
                let healthy_reward = if healthy { 1.0 } else { 0.0 };
                (1.0 * x_velocity + healthy_reward - 1e-3 * sq, !healthy)
            }
            TaskId::Swimmer => (1.0 * x_velocity - 1e-4 * sq, false),
            TaskId::HalfCheetah => (1.0 * x_velocity - 0.1 * sq, false),
        };
        self.write_obs();
        StepOutcome { reward, terminated, truncated: self.steps >= self.info.max_steps }
    }

    /// Instability warnings (MuJoCo's bad qpos/qvel/qacc) raised in the current episode.
    ///
    /// The rule, the same as Gymnasium's: MuJoCo's own recovery stands (it resets mjData and the
    /// episode goes on from there), so returns stay comparable with Gymnasium's; the events are
    /// counted and reported per job and per iteration (`sim_warnings` in metrics.jsonl).
    pub fn sim_warnings(&self) -> u64 {
        self.sim_warnings
    }

    fn instability_count(&self) -> i64 {
        let w = self.data.warning();
        INSTABILITY.iter().map(|&k| w[k as usize].number as i64).sum()
    }

    fn is_healthy(&self) -> bool {
        let qpos = self.data.qpos();
        let (z, angle) = (qpos[1], qpos[2]);
        match self.id {
            TaskId::Hopper => {
                let in_state = |s: &f64| -100.0 < *s && *s < 100.0;
                let healthy_state = qpos[2..].iter().all(in_state) && self.data.qvel().iter().all(in_state);
                healthy_state && 0.7 < z && z < f64::INFINITY && -0.2 < angle && angle < 0.2
            }
            TaskId::Walker2d => 0.8 < z && z < 2.0 && -1.0 < angle && angle < 1.0,
            _ => true,
        }
    }

    fn write_obs(&mut self) {
        let (qpos, qvel) = (self.data.qpos(), self.data.qvel());
        let skip = if self.id == TaskId::Swimmer { 2 } else { 1 };
        let clip = matches!(self.id, TaskId::Hopper | TaskId::Walker2d);
        let np = qpos.len() - skip;
        self.obs[..np].copy_from_slice(&qpos[skip..]);
        for (o, v) in self.obs[np..].iter_mut().zip(qvel) {
            *o = if clip { v.clamp(-10.0, 10.0) } else { *v };
        }
    }
}
