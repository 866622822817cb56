//! MuJoCo locomotion tasks faithful to Gymnasium 1.4.0's v5 environments (Hopper, Swimmer,
//! HalfCheetah, Walker2d), and the rollout loop that runs a policy on them; plus the description
//! of Python-only tasks (`gym:<id>`, [`TaskRef`]), whose rollouts run in Python workers.
//!
//! Each task loads its model XML (provisioned from the gymnasium wheel into `.deps/models`) once
//! and keeps the `MjModel`/`MjData` pair for the life of the process. A step is exactly
//! gymnasium's: `data.ctrl = action` (no clipping by the task; the model clamps through
//! ctrlrange), `mj_step` × frame_skip, `mj_rnePostConstraint`, then observation, reward and
//! termination with the same floating-point operations in the same order. The parity test
//! (tests/gym_parity.rs) runs the Python package side by side.
//!
//! Reset noise is drawn from the rollout seed's own stream ([`hdca_core::draws::Stream`]), not
//! numpy's, so episodes are reproducible from the seed alone; to compare with gymnasium, use
//! [`MujocoTask::reset_to`] with the initial state gymnasium drew.

mod gym;
mod rollout;
mod task;

pub use gym::{GymTask, TaskRef, python_exe};
pub use rollout::{RolloutOutcome, Runner, rollout};
pub use task::{MujocoTask, StepOutcome, TaskError, TaskId, TaskInfo, models_dir};

/// Send MuJoCo's own messages to `tracing` (target `mujoco`) instead of raw stderr. Warnings go
/// to debug level: the ones a run meets are the model's deprecated `settotalmass` attribute
/// (present in Gymnasium's half_cheetah.xml, harmless) and instability warnings, which are
/// counted and reported per iteration anyway ([`MujocoTask::sim_warnings`]). Errors stay errors.
///
/// Call once at process start, before any other thread uses MuJoCo.
pub fn route_mujoco_logs() {
    use mujoco_rs::prelude::{MjLogMessage, set_log_handler};
    fn handler(m: &MjLogMessage) {
        let subject = m.subject();
        let body = m.body().unwrap_or("");
        match m.level() {
            mujoco_rs::mujoco_c::mjtLogLevel::mjLOG_ERROR => tracing::error!(target: "mujoco", "{subject} {body}"),
            _ => tracing::debug!(target: "mujoco", "{subject} {body}"),
        }
    }
    // SAFETY: called at start-up, before any other thread uses MuJoCo.
    unsafe { set_log_handler(handler) };
}
