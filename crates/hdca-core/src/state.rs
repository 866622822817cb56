//! The serialisable state of an optimizer: everything a checkpoint holds to continue a run
//! bit for bit. What every method shares is in flat fields; what one method carries is in
//! [`MethodState`], tagged by its kind.
//!
//! Layout version 1 kept every method's state in flat fields of its own (`adam`, `radius`,
//! `last_step`, `gradient`, `chain_offset`, `chain_scale`, `carried_returns`); such a state still
//! reads, and is moved into the tagged form by the config's method as it is read. Versions 1
//! and 2 kept the chain-confirm settings in `screen` (`chain_steps`, ...); they are read into
//! `chain` (version 3).

use serde::{Deserialize, Serialize};

use crate::ars::ArsState;
use crate::chain::ChainState;
use crate::cmaes::CmaesState;
use crate::config::{Algorithm, HdcaConfig};
use crate::es::{AdamState, EsState};
use crate::hdca::FixedState;
use crate::race::RaceState;
use crate::report::StopReason;
use crate::running::RunningStats;
use crate::screen::ScreenState;

pub use crate::hdca::Step;

/// Version of [`OptimizerState`]'s serialised layout; bump on any incompatible change. Versions
/// 1 (flat method fields) and 2 (chain settings in `screen`) are still read.
pub const STATE_VERSION: u32 = 3;

/// Everything needed to continue a run exactly: parameters, counters, observation statistics,
/// and the method's own state.
///
/// There is no generator state to save: random draws are keyed by (seed, iteration, ...).
/// Checkpoints are taken between iterations, so a resume re-runs an interrupted iteration's
/// rounds from its first, identically.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "Layout")]
pub struct OptimizerState {
    /// Layout version ([`STATE_VERSION`]).
    pub version: u32,
    /// Hyperparameters.
    pub config: HdcaConfig,
    /// Current policy parameters θ^i.
    #[serde(with = "crate::nonfinite::vec")]
    pub params: Vec<f64>,
    /// Iteration counter i.
    pub iteration: u64,
    /// Environment steps spent.
    pub env_steps: u64,
    /// Rollouts run.
    pub rollouts: u64,
    /// Accepted updates so far.
    pub accepted: u64,
    /// Observation statistics (present when the policy normalises observations).
    pub obs_stats: Option<RunningStats>,
    /// Set once the run has stopped.
    pub stopped: Option<StopReason>,
    /// Iteration of the latest verification (rate limit).
    #[serde(default)]
    pub last_verified: Option<u64>,
    /// Env steps spent on verifications so far (they count in `env_steps` too).
    #[serde(default)]
    pub verification_env_steps: u64,
    /// What the method carries between iterations.
    pub method: MethodState,
}

/// What one method carries between iterations, tagged by its kind (`{"kind": "chain-confirm",
/// ...}`). The kind follows from the config ([`MethodState::kind_of`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum MethodState {
    /// HDCA or ABCA with the fixed evaluation.
    Fixed(FixedState),
    /// HDCA with `evaluation = "screen-confirm"`.
    ScreenConfirm(ScreenState),
    /// HDCA with `evaluation = "chain-confirm"`.
    ChainConfirm(ChainState),
    /// HDCA's chain-confirm with racing branches (`race.branches` > 1).
    Race(RaceState),
    /// ARS: nothing, or with restarts θ^0.
    Ars(ArsState),
    /// ES: Adam's moments.
    Es(EsState),
    /// GLD: nothing.
    Gld,
    /// CMA-ES: σ, the evolution paths and the covariance.
    Cmaes(CmaesState),
}

impl MethodState {
    /// The kind of method `config` runs, as the tag names it.
    pub fn kind_of(config: &HdcaConfig) -> &'static str {
        match config.algorithm {
            Algorithm::Hdca if config.screening() => "screen-confirm",
            Algorithm::Hdca if config.racing() => "race",
            Algorithm::Hdca if config.chaining() => "chain-confirm",
            Algorithm::Hdca | Algorithm::Abca => "fixed",
            Algorithm::Ars => "ars",
            Algorithm::Es => "es",
            Algorithm::Gld => "gld",
            Algorithm::Cmaes => "cmaes",
        }
    }

    /// The state of a run of `config` that has not begun.
    pub fn fresh(config: &HdcaConfig) -> MethodState {
        MethodState::from_v1(config, V1Fields::default())
    }

    /// This state's tag.
    pub fn kind(&self) -> &'static str {
        match self {
            MethodState::Fixed(_) => "fixed",
            MethodState::ScreenConfirm(_) => "screen-confirm",
            MethodState::ChainConfirm(_) => "chain-confirm",
            MethodState::Race(_) => "race",
            MethodState::Ars(_) => "ars",
            MethodState::Es(_) => "es",
            MethodState::Gld => "gld",
            MethodState::Cmaes(_) => "cmaes",
        }
    }

    /// Version 1's flat fields, as the method of `config` reads them (the others were unused).
    fn from_v1(config: &HdcaConfig, v1: V1Fields) -> MethodState {
        let V1Fields { carried_returns, adam, radius, last_step, gradient, chain_offset, chain_scale } = v1;
        match MethodState::kind_of(config) {
            "screen-confirm" => MethodState::ScreenConfirm(ScreenState { radius, last_step, gradient }),
            // A chain never read `last_step` (its acceptances stored one with `momentum`).
            "chain-confirm" => MethodState::ChainConfirm(ChainState {
                offset: chain_offset,
                scale: chain_scale,
                radius,
                worse_streak: 0,
                cmaes: None,
            }),
            "race" => MethodState::Race(RaceState::default()),
            "fixed" => MethodState::Fixed(FixedState { radius, last_step, carried_returns }),
            "ars" => MethodState::Ars(ArsState::default()),
            "es" => MethodState::Es(EsState { adam }),
            "cmaes" => MethodState::Cmaes(CmaesState::default()),
            _ => MethodState::Gld,
        }
    }
}

/// Version 1's per-method fields, all at the top level of the state.
#[derive(Default, Deserialize)]
struct V1Fields {
    #[serde(default, with = "crate::nonfinite::option_vec")]
    carried_returns: Option<Vec<f64>>,
    #[serde(default)]
    adam: Option<AdamState>,
    #[serde(default, with = "crate::nonfinite::option")]
    radius: Option<f64>,
    #[serde(default)]
    last_step: Option<Step>,
    #[serde(default, with = "crate::nonfinite::option_vec")]
    gradient: Option<Vec<f64>>,
    #[serde(default, with = "crate::nonfinite::option_vec")]
    chain_offset: Option<Vec<f64>>,
    #[serde(default, with = "crate::nonfinite::option")]
    chain_scale: Option<f64>,
}

/// What is read: the current layout, or version 1's (its flat method fields instead of
/// `method`).
#[derive(Deserialize)]
struct Layout {
    version: u32,
    #[serde(deserialize_with = "config_of_any_version")]
    config: HdcaConfig,
    #[serde(with = "crate::nonfinite::vec")]
    params: Vec<f64>,
    iteration: u64,
    env_steps: u64,
    rollouts: u64,
    accepted: u64,
    obs_stats: Option<RunningStats>,
    stopped: Option<StopReason>,
    #[serde(default)]
    last_verified: Option<u64>,
    #[serde(default)]
    verification_env_steps: u64,
    #[serde(default)]
    method: Option<MethodState>,
    /// Version 1's flat method fields (absent in version 2).
    #[serde(flatten)]
    v1: V1Fields,
}

impl TryFrom<Layout> for OptimizerState {
    type Error = String;
    fn try_from(l: Layout) -> Result<Self, String> {
        let (version, method) = match (l.version, l.method) {
            (1, None) => (STATE_VERSION, MethodState::from_v1(&l.config, l.v1)),
            (1, Some(_)) => return Err("a version-1 state has no `method` field".into()),
            // Only the config's layout changed, and it was moved as it was read.
            (2, Some(m)) => (STATE_VERSION, m),
            // Another version is refused by name when it is restored ([`crate::Hdca::restore`]).
            (v, Some(m)) => (v, m),
            (v, None) => return Err(format!("a version-{v} state needs a `method` field")),
        };
        Ok(OptimizerState {
            version,
            config: l.config,
            params: l.params,
            iteration: l.iteration,
            env_steps: l.env_steps,
            rollouts: l.rollouts,
            accepted: l.accepted,
            obs_stats: l.obs_stats,
            stopped: l.stopped,
            last_verified: l.last_verified,
            verification_env_steps: l.verification_env_steps,
            method,
        })
    }
}

/// A state's config, of any version: the chain-confirm settings that versions 1 and 2 kept in
/// `screen` as `chain_steps`, `chain_carry`, ... move to `chain` (only where `chain` is absent,
/// so a version-3 config is read as written).
fn config_of_any_version<'de, D: serde::Deserializer<'de>>(d: D) -> Result<HdcaConfig, D::Error> {
    use serde::de::Error;
    let mut v = serde_json::Value::deserialize(d)?;
    if let Some(obj) = v.as_object_mut()
        && !obj.contains_key("chain")
        && let Some(serde_json::Value::Object(screen)) = obj.get_mut("screen")
    {
        let old: Vec<String> = screen.keys().filter(|k| k.starts_with("chain_")).cloned().collect();
        let chain: serde_json::Map<String, serde_json::Value> =
            old.iter().filter_map(|k| screen.remove(k).map(|x| (k["chain_".len()..].to_string(), x))).collect();
        obj.insert("chain".into(), serde_json::Value::Object(chain));
    }
    HdcaConfig::deserialize(v).map_err(D::Error::custom)
}
