//! MuJoCo locomotion tasks faithful to Gymnasium 1.4.0's v5 environments (Hopper, Swimmer,
//! HalfCheetah, Walker2d), and the rollout loop that runs a policy on them.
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

mod rollout;
mod task;

pub use rollout::{RolloutOutcome, Runner, rollout};
pub use task::{MujocoTask, StepOutcome, TaskError, TaskId, TaskInfo, models_dir};
