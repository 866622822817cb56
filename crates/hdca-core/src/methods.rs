//! The method a config runs, one variant per kind of [`MethodState`]: built from the config and a
//! state of its kind, and a [`Method`] itself by delegation, so the driver holds one value of
//! one type whatever the method.

use crate::ars::Ars;
use crate::chain::ChainConfirm;
use crate::cmaes::Cmaes;
use crate::config::{Algorithm, HdcaConfig};
use crate::error::CoreError;
use crate::es::Es;
use crate::gld::Gld;
use crate::hdca::{Fixed, Search};
use crate::method::{Ctx, FirstRound, Method, Next};
use crate::proposal::{EvalResult, Proposal};
use crate::race::Race;
use crate::screen::ScreenConfirm;
use crate::state::MethodState;

/// The method a config runs, one variant per kind of [`MethodState`].
#[derive(Clone, Debug)]
pub(crate) enum AnyMethod {
    Fixed(Fixed),
    ScreenConfirm(ScreenConfirm),
    ChainConfirm(ChainConfirm),
    Race(Box<Race>),
    Ars(Ars),
    Es(Es),
    Gld(Gld),
    Cmaes(Cmaes),
}

/// `$body` with `$m` bound to the method, whichever it is.
macro_rules! each {
    ($any:expr, $m:ident => $body:expr) => {
        match $any {
            AnyMethod::Fixed($m) => $body,
            AnyMethod::ScreenConfirm($m) => $body,
            AnyMethod::ChainConfirm($m) => $body,
            AnyMethod::Race($m) => $body,
            AnyMethod::Ars($m) => $body,
            AnyMethod::Es($m) => $body,
            AnyMethod::Gld($m) => $body,
            AnyMethod::Cmaes($m) => $body,
        }
    };
}

impl AnyMethod {
    /// The method of `config`, continuing from `state` (which must be of its kind).
    pub(crate) fn new(config: &HdcaConfig, state: MethodState) -> Result<Self, CoreError> {
        Ok(match state {
            MethodState::Fixed(s) if MethodState::kind_of(config) == "fixed" => AnyMethod::Fixed(Fixed::new(config, s)),
            MethodState::ScreenConfirm(s) if config.screening() => {
                AnyMethod::ScreenConfirm(ScreenConfirm::new(config, s))
            }
            MethodState::ChainConfirm(s) if config.chaining() && !config.racing() => {
                AnyMethod::ChainConfirm(ChainConfirm::new(config, s))
            }
            MethodState::Race(s) if config.racing() => AnyMethod::Race(Box::new(Race::new(config, s))),
            MethodState::Ars(s) if config.algorithm == Algorithm::Ars => AnyMethod::Ars(Ars::new(config, s)),
            MethodState::Es(s) if config.algorithm == Algorithm::Es => AnyMethod::Es(Es::new(config, s)),
            MethodState::Gld if config.algorithm == Algorithm::Gld => AnyMethod::Gld(Gld::new(config)),
            MethodState::Cmaes(s) if config.algorithm == Algorithm::Cmaes => AnyMethod::Cmaes(Cmaes::new(config, s)),
            other => {
                return Err(CoreError::State(format!(
                    "the state holds a {} method's state, and its config runs {}",
                    other.kind(),
                    MethodState::kind_of(config)
                )));
            }
        })
    }
}

impl HdcaConfig {
    /// The settings every method reads: the seed, the rollouts per evaluation (the stop rule's
    /// measurement of the current policy), the stopping rule, the objective and the verified
    /// stop.
    const COMMON_READS: &'static [&'static str] =
        &["algorithm", "seed", "rollouts", "termination", "objective", "verify"];

    /// The settings the method of this config reads, as field paths (`"screen.rollouts"`; a
    /// section's name stands for all of its keys). A setting outside them has no effect on
    /// the run, which the run layer says when a user sets one.
    pub fn reads(&self) -> Vec<&'static str> {
        let own: &[&[&'static str]] = match self.algorithm {
            Algorithm::Ars => &[Ars::READS],
            Algorithm::Es => &[Es::READS],
            Algorithm::Gld => &[Gld::READS],
            Algorithm::Cmaes => &[Cmaes::READS],
            Algorithm::Abca => &[Search::READS, Fixed::READS],
            Algorithm::Hdca if self.screening() => &[Search::READS, ScreenConfirm::READS],
            Algorithm::Hdca if self.chaining() => {
                let generator = ChainConfirm::generator_reads(self);
                if self.racing() {
                    &[ChainConfirm::READS, generator, Race::READS]
                } else {
                    &[ChainConfirm::READS, generator]
                }
            }
            Algorithm::Hdca => &[Search::READS, Fixed::READS, Fixed::TEST_READS],
        };
        Self::COMMON_READS.iter().chain(own.iter().copied().flatten()).copied().collect()
    }

    /// Whether the method of this config reads the setting at `path` (a field path).
    pub fn reads_path(&self, path: &str) -> bool {
        self.reads().iter().any(|r| path == *r || path.strip_prefix(r).is_some_and(|rest| rest.starts_with('.')))
    }
}

impl Method for AnyMethod {
    type State = MethodState;

    fn propose(&self, ctx: &Ctx) -> Proposal {
        each!(self, m => m.propose(ctx))
    }

    fn first_round(&mut self, ctx: &mut Ctx, first: FirstRound) -> Next {
        each!(self, m => m.first_round(ctx, first))
    }

    fn next_round(&mut self, ctx: &mut Ctx, proposal: &Proposal, results: &[EvalResult]) -> Next {
        each!(self, m => m.next_round(ctx, proposal, results))
    }

    fn carried_current(&self) -> Option<&[f64]> {
        each!(self, m => m.carried_current())
    }

    fn radius(&self) -> Option<f64> {
        each!(self, m => m.radius())
    }

    fn merges_round_stats(&self) -> bool {
        each!(self, m => m.merges_round_stats())
    }

    fn reexpress(&mut self, f: &dyn Fn(&mut [f64])) {
        each!(self, m => m.reexpress(f))
    }

    fn end_accepted(&mut self) {
        each!(self, m => m.end_accepted())
    }

    fn state(&self) -> MethodState {
        match self {
            AnyMethod::Fixed(m) => MethodState::Fixed(m.state()),
            AnyMethod::ScreenConfirm(m) => MethodState::ScreenConfirm(m.state()),
            AnyMethod::ChainConfirm(m) => MethodState::ChainConfirm(m.state()),
            AnyMethod::Race(m) => MethodState::Race(m.state()),
            AnyMethod::Ars(m) => MethodState::Ars(m.state()),
            AnyMethod::Es(m) => MethodState::Es(m.state()),
            AnyMethod::Gld(_) => MethodState::Gld,
            AnyMethod::Cmaes(m) => MethodState::Cmaes(m.state()),
        }
    }
}
