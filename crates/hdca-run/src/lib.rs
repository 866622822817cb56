//! A training run, everything but the command line: settings resolved once from the task's
//! defaults, a config file and flags ([`settings`]); the run directory and its files
//! ([`run_dir`]); the training loop over any evaluator, in process or on the farm ([`train`]);
//! checkpoints and the run lock ([`checkpoint`]); the metrics.jsonl record ([`metrics`]); learning curves for plots ([`curves`]); TensorBoard scalars ([`tensorboard`]); and a session's life, fresh or resumed, with
//! the resume policy ([`session`]). The `hdca-farm` binary parses flags, sets up logging, calls
//! into here and maps errors to exit codes.

pub mod checkpoint;
pub mod curves;
pub mod error;
pub mod log;
pub mod metrics;
pub mod run_dir;
pub mod session;
pub mod settings;
pub mod task_section;
pub mod tensorboard;
pub mod train;

pub use error::UserError;
pub use run_dir::{RunDir, write_atomic};
pub use session::{MAX_WORKER_SLOTS, Shape};
