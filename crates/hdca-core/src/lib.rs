//! The pure core of hdca-farm: the HDCA and ABCA optimizers (the paper's fixed evaluation, and the
//! screen-confirm and chain-confirm modes), the baselines ARS, ES, GLD and CMA-ES, the Welch and paired
//! tests they rest on, counter-based seeding and mergeable observation statistics.
//!
//! This crate does no IO, starts no processes and reads no clock; it knows nothing of MuJoCo or
//! iceoryx2. A driver (the in-process trainer, or the farm's supervisor) asks the optimizer what
//! to evaluate, evaluates it anywhere, and tells it the returns:
//!
//! ```
//! use hdca_core::{Algorithm, EvalResult, Hdca, HdcaConfig, Optimizer, Termination};
//! let config = HdcaConfig {
//!     algorithm: Algorithm::Hdca, search_range: 0.5, candidates: 4, block_size: 2,
//!     rollouts: 3, alpha: 0.05, seed: 7, reevaluate_current: true,
//!     termination: Termination { max_iterations: Some(2), ..Default::default() },
//!     ..Default::default()
//! };
//! let mut opt = Hdca::new(config, vec![0.0; 5], None).unwrap();
//! while let Ok(proposal) = opt.ask() {
//!     // A toy objective: the return is minus the squared distance of θ to 1, plus seed noise.
//!     let results: Vec<EvalResult> = proposal.evals.iter().map(|req| {
//!         let p = hdca_core::candidate_params(opt.params(), &proposal, req);
//!         let f: f64 = -p.iter().map(|x| (x - 1.0).powi(2)).sum::<f64>();
//!         EvalResult {
//!             returns: req.seeds.iter().map(|s| f + (*s % 100) as f64 * 1e-3).collect(),
//!             steps: vec![1; req.seeds.len()],
//!             ..Default::default()
//!         }
//!     }).collect();
//!     let report = opt.tell(&results).unwrap();
//!     if report.stop.is_some() { break; }
//! }
//! ```

// The modules form layers; each imports only from layers below it.
// 1. Shared types and numerics: what is configured, asked and told, and reported; seeding,
//    statistics, tests and dense perturbations.
pub mod config;
pub mod dense;
pub mod draws;
pub mod error;
pub mod keys;
pub mod nonfinite;
pub mod proposal;
pub mod report;
pub mod running;
pub mod synthetic;
pub mod welch;

// 2. The seam: what a method is asked to do, and the view of the run it gets.
mod method;

// 3. The methods, each with its settings and its state, and what groups of them share.
pub mod ars;
mod baseline;
pub mod chain;
pub mod cmaes;
pub mod confirm;
pub mod es;
pub mod gld;
pub mod hdca;
pub mod race;
pub mod screen;

// 4. What a checkpoint holds (the methods' states, tagged), the method a config runs, and the
//    driver over all of it.
mod methods;
pub mod optimizer;
pub mod state;

pub use ars::ArsState;
pub use chain::ChainState;
pub use cmaes::CmaesState;
pub use config::{
    Algorithm, ArsConfig, ChainConfig, CmaesConfig, Correction, Covariance, EsConfig, Evaluation, FirstLayer,
    Generator, Geometry, GldConfig, HdcaConfig, Objective, RaceConfig, RaceRestart, Screen, ScreenConfig, Termination,
    VerifyConfig,
};
pub use dense::{DenseNoise, dense_noise};
pub use error::CoreError;
pub use es::{AdamState, EsState};
pub use hdca::FixedState;
pub use optimizer::{Hdca, Optimizer};
pub use proposal::{EvalRequest, EvalResult, Proposal, candidate_params};
pub use race::{BranchState, RaceState};
pub use report::{IterationReport, RaceReport, StopReason, Verification};
pub use running::RunningStats;
pub use screen::ScreenState;
pub use state::{MethodState, OptimizerState, STATE_VERSION, Step};
pub use welch::{SampleStats, WelchOutcome, paired_test, t_quantile, welch_df, welch_test};
