//! The configuration of a run's optimizer: the method, its hyperparameters (one struct per
//! method), the training objective, the stopping rule and the verified stop.

use serde::{Deserialize, Serialize};

use crate::error::CoreError;
use crate::section;

/// The update rule.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Algorithm {
    /// Hypothesis-test Driven Coordinate Ascent: accept the most significant candidate by a
    /// one-sided Welch test, only if it is significant (Algorithm 3).
    Hdca,
    /// Approximate Block Coordinate Ascent: move to the candidate of highest mean (Algorithm 2).
    Abca,
    /// Augmented Random Search (baseline).
    Ars,
    /// OpenAI evolution strategies (baseline).
    Es,
    /// Gradientless descent with ball sampling (baseline).
    Gld,
    /// CMA-ES, the covariance matrix adaptation evolution strategy (baseline).
    Cmaes,
}

impl Algorithm {
    /// Every method, in the order the help lists them.
    pub const ALL: [Algorithm; 6] =
        [Algorithm::Hdca, Algorithm::Abca, Algorithm::Ars, Algorithm::Es, Algorithm::Gld, Algorithm::Cmaes];

    /// One of the comparison methods rather than HDCA/ABCA.
    pub fn is_baseline(self) -> bool {
        matches!(self, Algorithm::Ars | Algorithm::Es | Algorithm::Gld | Algorithm::Cmaes)
    }

    /// The name configs, flags and run-directory names use (the serde name; a test checks).
    pub fn name(self) -> &'static str {
        match self {
            Algorithm::Hdca => "hdca",
            Algorithm::Abca => "abca",
            Algorithm::Ars => "ars",
            Algorithm::Es => "es",
            Algorithm::Gld => "gld",
            Algorithm::Cmaes => "cmaes",
        }
    }
}

impl std::fmt::Display for Algorithm {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Algorithm {
    type Err = String;
    /// A name as [`Algorithm::name`] writes it, in any case.
    fn from_str(s: &str) -> Result<Self, String> {
        let names = || Self::ALL.map(Algorithm::name).join(", ");
        Self::ALL
            .into_iter()
            .find(|a| a.name().eq_ignore_ascii_case(s))
            .ok_or_else(|| format!("unknown algorithm {s:?}; expected one of {}", names()))
    }
}

#[cfg(test)]
mod algorithm_names {
    use super::Algorithm;

    #[test]
    fn the_names_are_the_serde_names_and_parse_back() {
        for a in Algorithm::ALL {
            assert_eq!(serde_json::to_value(a).unwrap(), serde_json::json!(a.name()));
            assert_eq!(a.name().parse::<Algorithm>(), Ok(a));
            assert_eq!(a.name().to_uppercase().parse::<Algorithm>(), Ok(a));
        }
        assert!("sgd".parse::<Algorithm>().is_err());
    }
}

section! {
    /// `[stop]`: when to stop; whichever limit is reached first ends the run.
    #[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
    #[serde(default)]
    pub struct Termination {
        /// Stop when mean − std of the current policy's returns reaches this (the paper's rule;
        /// with `verify.episodes` it is the screen before the verification).
        pub target: Option<f64> = None,
        /// Stop after this many iterations.
        pub max_iterations: Option<u64> = None,
        /// Stop once this many environment steps have been spent.
        pub max_env_steps: Option<u64> = None,
    }
}

section! {
    /// Hyperparameters of a run. A config file writes the method as `algo`, the termination as
    /// `[stop]` and the scalars below (HDCA/ABCA's own) in `[hdca]`; the other sections under their
    /// own names.
    #[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
    #[serde(default)]
    pub struct HdcaConfig {
        /// The method: hdca | abca | ars | es | gld | cmaes.
        pub algorithm: Algorithm = Algorithm::Hdca,
        /// Search range s: perturbations are drawn from Uniform(−s, s).
        pub search_range: f64 = 0.1,
        /// Candidates per iteration n.
        pub candidates: usize = 32,
        /// Coordinates per block c (drawn without replacement).
        pub block_size: usize = 4,
        /// Rollouts per evaluation M (>= 2: the Welch test needs a sample variance).
        pub rollouts: usize = 4,
        /// Significance level α of the one-sided test.
        pub alpha: f64 = 0.05,
        /// Run seed; every random draw derives from it.
        pub seed: u64 = 1,
        /// Re-measure the current policy with fresh rollouts every iteration. When false, an
        /// accepted candidate's own scores are carried over as the current policy's, which is
        /// biased upward (winner's curse); offered only to reproduce that variant.
        pub reevaluate_current: bool = true,
        /// Stopping rule.
        @nested pub termination: Termination = Termination::default(),
        /// Multiple-comparison correction across the n tests of an iteration: none | bonferroni.
        pub correction: Correction = Correction::None,
        /// Common random numbers: every candidate and the current policy use the iteration's same
        /// rollout seeds, and HDCA compares them with a paired test.
        pub common_random_numbers: bool = false,
        /// Confirmation: before accepting, re-evaluate the winner with fresh rollouts and accept
        /// only if that fresh sample is also significantly better (one test at α).
        pub confirm: bool = false,
        /// ARS's hyperparameters (`algo = "ars"`, and chain-confirm's steps).
        @nested pub ars: ArsConfig = ArsConfig::default(),
        /// ES's hyperparameters (`algo = "es"`).
        @nested pub es: EsConfig = EsConfig::default(),
        /// GLD's hyperparameters (`algo = "gld"`; its candidates and rollouts are `[hdca]`'s).
        @nested pub gld: GldConfig = GldConfig::default(),
        /// CMA-ES's hyperparameters (`algo = "cmaes"`).
        @nested pub cmaes: CmaesConfig = CmaesConfig::default(),
        /// How HDCA evaluates an iteration's candidates: fixed (the paper's) | screen-confirm |
        /// chain-confirm.
        pub evaluation: Evaluation = Evaluation::Fixed,
        /// Sequential evaluation settings (`evaluation = "screen-confirm"`).
        @nested pub screen: ScreenConfig = ScreenConfig::default(),
        /// Chain settings (`evaluation = "chain-confirm"`).
        @nested pub chain: ChainConfig = ChainConfig::default(),
        /// Racing branches of chain-confirm (`race.branches` > 1).
        @nested pub race: RaceConfig = RaceConfig::default(),
        /// Where HDCA/ABCA candidates are drawn (the defaults are the paper's).
        @nested pub geometry: Geometry = Geometry::default(),
        /// The training objective, as opposed to the reported return (every method).
        @nested pub objective: Objective = Objective::default(),
        /// The verified stop (every method).
        @nested pub verify: VerifyConfig = VerifyConfig::default(),
        /// HDCA/ABCA: observation statistics stop changing once this many iterations have ended
        /// (a warm-up), so the incumbent's behaviour no longer moves under the test; 0 or unset:
        /// they never freeze. The baselines ignore it (ARS V2 updates its statistics throughout).
        #[serde(deserialize_with = "crate::keys::zero_is_none")]
        pub normalize_until: Option<u64> = None,
        /// HDCA/ABCA: when the observation statistics move, re-express the policy's first layer so
        /// that its function is unchanged (see [`FirstLayer`]). None: the statistics change the
        /// incumbent. The baselines ignore it. Derived from `[hdca] reexpress` and the policy.
        @derived pub reexpress: Option<FirstLayer> = None,
    }
}

/// Where the first layer sits in the flat parameter vector: `W` (rows × cols, row-major) at
/// offset 0, then its bias (rows). With z = (o − μ)/s, new statistics (μ′, s′) keep W·z + b
/// unchanged under W′ = W·diag(s′/s) and b′ = b + W·((μ′ − μ)/s); without a bias the shift of
/// the mean could not be absorbed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct FirstLayer {
    /// Output units of the first layer (actions of a linear policy, hidden units of an MLP).
    pub rows: usize,
    /// Observation size.
    pub cols: usize,
}

/// How an HDCA iteration evaluates its candidates.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Evaluation {
    /// Every candidate gets M rollouts and one test against the current policy (Algorithm 3).
    #[default]
    Fixed,
    /// Screen every candidate cheaply on shared seeds, halve the survivors over a few rounds,
    /// and accept the winner only if a paired test on fresh confirmation seeds passes
    /// (see [`crate::screen`]).
    ScreenConfirm,
    /// One candidate per iteration, the end of `chain.steps` ARS steps from θ (`[ars]`
    /// settings), accepted only if a paired test on fresh confirmation seeds passes (see
    /// [`crate::chain`]).
    ChainConfirm,
}

impl Evaluation {
    /// The name configs use (the serde name).
    pub fn name(self) -> &'static str {
        match self {
            Evaluation::Fixed => "fixed",
            Evaluation::ScreenConfirm => "screen-confirm",
            Evaluation::ChainConfirm => "chain-confirm",
        }
    }
}

section! {
    /// `[screen]`: the rounds of `evaluation = "screen-confirm"`, and the confirmation of both
    /// screen-confirm and chain-confirm.
    #[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
    #[serde(default)]
    pub struct ScreenConfig {
        /// Rollouts per survivor per screening round, on seeds shared by the whole round.
        pub rollouts: usize = 1,
        /// Screening rounds; after each but the last the better half survives.
        pub rounds: usize = 3,
        /// Paired rollouts of the winner and the current policy on fresh seeds (>= 2).
        pub confirm_rollouts: usize = 4,
    }
}

section! {
    /// `[chain]`: `evaluation = "chain-confirm"`, whose one candidate per iteration is the end of
    /// a chain of ARS steps (`[ars]`) from θ.
    #[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
    #[serde(default)]
    pub struct ChainConfig {
        /// Steps chained into the iteration's candidate (ARS steps, or CMA-ES generations with
        /// `generator = "cmaes"`).
        pub steps: usize = 8,
        /// What moves the chain: "ars" (ARS V2-t steps on mirrored pairs, `[ars]`) or "cmaes"
        /// (CMA-ES generations around the chain's mean θ + o, `[cmaes]`: population, σ₀,
        /// covariance and rollouts). A CMA-ES chain keeps its σ, paths and covariance across
        /// iterations and through acceptances (the mean is the chain's end either way); θ still
        /// moves only on the confirmation test.
        pub generator: Generator = Generator::Ars,
        /// A chain the confirmation rejects is not thrown away. The next iteration's chain
        /// continues from where it ended (θ + o_K), unless the rejected candidate was
        /// significantly worse than θ (the mirror test at α), or failed; then it starts from θ
        /// again. θ still changes only when the test says the candidate is better.
        pub carry: bool = false,
        /// With `carry`: a chain that tested significantly worse than θ goes on too, as ARS's own
        /// iterate would, instead of starting again from θ. θ still changes only when the test
        /// says the candidate is better; what changes is the search, which may pass through
        /// worse policies to reach better ones (a failed candidate still ends the chain).
        pub carry_worse: bool = false,
        /// Merge each round's observation statistics into the run's as soon as the round is
        /// answered, as ARS does after each step, so the next chain round and the confirmation
        /// run under the newest normalisation. Off: an iteration's rounds all run under the
        /// statistics it began with, merged when it ends.
        pub merge_stats: bool = false,
        /// After a chain the confirmation finds significantly worse than θ (the mirror test at
        /// α), the next chains' ARS step size is multiplied by this; after an acceptance it is
        /// divided by it again, never above `ars.step-size`, never below 1/20 of it. 1 keeps the
        /// step size fixed. The test's verdict is the trust signal ARS itself lacks: a step that
        /// made things worse was too long for where θ is.
        pub shrink: f64 = 1.0,
        /// With `carry-worse`: after this many chains in a row that tested significantly worse
        /// than θ, the next chain starts from θ again (0: never). A chain that has wandered
        /// into a basin worse than θ's is given up on by the test's own verdicts, as a restart.
        pub reset_after: u64 = 0,
        /// The verified stop screens the chain's end as well as θ: when a rejected candidate's
        /// confirmation rollouts pass `verify.screen`'s rule, it gets `verify.episodes` fresh
        /// episodes, and if they average the target the run stops with the chain's end as its
        /// policy. θ's and the ends' verifications share `verify.interval`. Needs
        /// `verify.episodes` > 0. ARS's verified stop checks its iterate; this checks the
        /// chain, HDCA's counterpart of that iterate, under the same 100-episode rule.
        pub verify_end: bool = false,
    }
}

section! {
    /// `[race]`: several chain-confirm branches, each with a certified θ of its own, raced by
    /// paired tests on fresh seeds (see [`crate::race`]). One branch (the default) is plain
    /// chain-confirm.
    #[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
    #[serde(default)]
    pub struct RaceConfig {
        /// Branches B; iteration i advances branch i mod B. 1: no race.
        pub branches: usize = 1,
        /// A race every this many iterations: the leader (whose θ is the run's) against the other
        /// branch that measured best, on fresh paired seeds; the challenger takes over only if
        /// the one-sided paired test at `alpha` says it is better.
        pub every: u64 = 4,
        /// Paired rollouts of the leader and the challenger in a race (>= 2).
        pub rollouts: usize = 8,
        /// At each race, a branch other than the leader whose latest measured mean is below
        /// on-track × target × (its age / `stop.max-env-steps`) is restarted (its age: the run's
        /// env steps since the branch began). 0: never.
        /// Needs a positive target and an env-step budget. `--algo ars` takes the same rule as
        /// the control: every `every` iterations, below the line, it restarts from θ^0.
        pub on_track: f64 = 0.0,
        /// Where a restarted branch begins: `scratch` (θ^0) | `incumbent` (the leader's θ).
        pub restart: RaceRestart = RaceRestart::Scratch,
    }
}

/// Where a restarted branch begins ([`RaceConfig::restart`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RaceRestart {
    /// The run's initial policy θ^0.
    #[default]
    Scratch,
    /// The leader's θ, the best certified policy.
    Incumbent,
}

section! {
    /// `[geometry]`: where HDCA/ABCA candidates are drawn. The default is the paper's: one radius,
    /// one block shared by every candidate of an iteration, no momentum.
    #[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
    #[serde(default)]
    pub struct Geometry {
        /// Radius multipliers: candidate j draws from Uniform(−r·m, r·m) with m = radii[(j−1) mod
        /// K] and r the current base radius (initially `search_range`).
        pub radii: Vec<f64> = vec![1.0],
        /// After an acceptance the base radius moves halfway (geometrically) toward the winner's;
        /// after an iteration whose screen found nothing better it is multiplied by `shrink`. It
        /// stays within [search_range / 20, search_range · 20].
        pub adapt_radius: bool = false,
        /// Factor applied to the base radius after an iteration without a better candidate (1 =
        /// none).
        pub shrink: f64 = 1.0,
        /// Each candidate draws its own block instead of sharing the iteration's.
        pub block_per_candidate: bool = false,
        /// The last accepted step is offered again as candidate n + 1.
        pub momentum: bool = false,
        /// Candidates come in mirrored pairs θ + δ, θ − δ (2k−1 and 2k share block and |δ|): when
        /// every direction is uphill on one side only, one of each pair improves.
        pub antithetic: bool = false,
        /// Screen-confirm with mirrored pairs: after the first screening round, one more
        /// candidate is built from it, a step along Σ_k (d⁺_k − d⁻_k)·δ_k (the pairs' paired
        /// differences, as ARS would combine them) with the norm of a radius-1 candidate. It
        /// joins the race in the second round and must pass the same confirmation; nothing is
        /// accepted untested.
        pub gradient_candidate: bool = false,
        /// The step lengths tried along that direction, in multiples of a radius-1 candidate's
        /// norm: one candidate per entry (a line search whose points are tested like the rest).
        pub gradient_scales: Vec<f64> = vec![1.0],
        /// β in [0, 1): the direction of those candidates is G_t = β·G_{t−1} + ĝ_t, where ĝ_t is
        /// this iteration's pairs' step divided by the spread of their slopes (ARS's σ_R), so
        /// every iteration counts alike. While candidates are rejected θ stays put and G averages
        /// the noise of the iterations' estimates away; 0 uses ĝ_t alone.
        pub gradient_memory: f64 = 0.0,
    }
}

section! {
    /// `[ars]`: Augmented Random Search (Mania et al. 2018).
    #[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
    #[serde(default)]
    pub struct ArsConfig {
        /// Step size α.
        pub step_size: f64 = 0.02,
        /// Exploration noise ν.
        pub noise: f64 = 0.03,
        /// Directions per iteration N.
        pub directions: usize = 8,
        /// Top directions b (b = N is V1/V2 without "-t").
        pub top: usize = 4,
        /// Reward shift per step (1 for Hopper in the paper, removing the survival bonus).
        pub reward_shift: f64 = 0.0,
    }
}

section! {
    /// `[es]`: OpenAI evolution strategies (Salimans et al. 2017).
    #[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
    #[serde(default)]
    pub struct EsConfig {
        /// Noise σ.
        pub sigma: f64 = 0.02,
        /// Antithetic pairs per iteration P.
        pub pairs: usize = 16,
        /// Adam learning rate.
        pub learning_rate: f64 = 0.01,
        /// L2 weight decay coefficient.
        pub weight_decay: f64 = 0.005,
        /// Reward shift per step before ranking (earlier versions took ARS's `reward-shift`).
        pub reward_shift: f64 = 0.0,
    }
}

section! {
    /// `[gld]`: gradientless descent with ball sampling (Golovin et al. 2019); its candidates and
    /// rollouts are `[hdca]`'s.
    #[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
    #[serde(default)]
    pub struct GldConfig {
        /// Largest ball radius R.
        pub max_radius: f64 = 1.0,
        /// Number of radii K (R, R/2, ..., R/2^(K−1)).
        pub radii: usize = 5,
    }
}

section! {
    /// `[cmaes]`: CMA-ES (Hansen 2016's tutorial defaults; [`crate::cmaes`]).
    #[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
    #[serde(default)]
    pub struct CmaesConfig {
        /// The initial step size σ₀: the first candidates are θ + σ₀·N(0, I).
        pub sigma: f64 = 0.1,
        /// Candidates per iteration λ; 0: the default 4 + ⌊3 ln d⌋ for d parameters.
        pub population: usize = 0,
        /// full (d² entries, an eigendecomposition every few iterations; at most 2,000
        /// parameters) | diagonal (separable CMA-ES, Ros and Hansen 2008: d entries, for large
        /// policies such as Humanoid's).
        pub covariance: Covariance = Covariance::Full,
        /// Rollouts per candidate, averaged into its fitness.
        pub rollouts: usize = 1,
    }
}

/// What moves a chain-confirm chain ([`ChainConfig::generator`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Generator {
    /// ARS V2-t steps on mirrored pairs.
    #[default]
    Ars,
    /// CMA-ES generations.
    Cmaes,
}

/// The covariance CMA-ES learns ([`CmaesConfig::covariance`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Covariance {
    /// A full d × d matrix.
    #[default]
    Full,
    /// Its diagonal only (separable CMA-ES).
    Diagonal,
}

impl CmaesConfig {
    /// The population λ for `d` parameters.
    pub fn population_for(&self, d: usize) -> usize {
        if self.population > 0 { self.population } else { 4 + (3.0 * (d.max(1) as f64).ln()) as usize }
    }
}

section! {
    /// `[objective]`: the training objective, what tests and updates see. Reports always use the
    /// true return.
    #[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
    #[serde(default)]
    pub struct Objective {
        /// Subtracted per environment step (e.g. Hopper's survival bonus of 1): shaped return =
        /// return − shift × steps. ARS's own `reward-shift` applies on top of it.
        pub shift_per_step: f64 = 0.0,
    }
}

section! {
    /// `[verify]`: the verified stop. When mean − std of the current policy's fresh rollouts
    /// reaches the target (the screen), run `episodes` more episodes on seeds no training rollout
    /// uses and stop only if their mean reaches the target.
    #[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
    #[serde(default)]
    pub struct VerifyConfig {
        /// Verification episodes V; 0 stops on the screen alone (the paper's rule).
        pub episodes: usize = 0,
        /// At most one verification per this many iterations.
        pub interval: u64 = 5,
        /// What starts a verification: `mean-minus-std` of the current policy's rollouts
        /// reaching the target (the paper's stop rule), or their `mean`. The mean is for tasks
        /// whose episodes differ by their draw, as Reacher's random goals do: there a policy whose
        /// mean is at the target has a mean − std below it, so the screen waits for a better one
        /// than the verification asks for (on Reacher itself it changed nothing: reacher-tuning).
        pub screen: Screen = Screen::MeanMinusStd,
    }
}

/// What the verified stop screens on ([`VerifyConfig::screen`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Screen {
    /// Mean − std of the current policy's rollouts (the paper's rule).
    #[default]
    MeanMinusStd,
    /// Their mean (only with `verify.episodes` > 0: the verification then decides).
    Mean,
}

/// Multiple-comparison correction.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Correction {
    /// None: each of the n candidates is tested at α (the paper's HDCA).
    #[default]
    None,
    /// Bonferroni: each test at α / n, so the chance of accepting any candidate that is not
    /// better is at most α per iteration (family-wise). Holm's step-down would reject the same
    /// smallest p-value first, so for "is any candidate significant" it decides identically.
    Bonferroni,
}

impl HdcaConfig {
    /// This run uses the screen-confirm mode: HDCA with `evaluation = "screen-confirm"`. The
    /// other methods ignore the mode and its settings, so one task config serves every `--algo`.
    pub fn screening(&self) -> bool {
        self.evaluation == Evaluation::ScreenConfirm && self.algorithm == Algorithm::Hdca
    }

    /// This run uses the chain-confirm mode (HDCA with `evaluation = "chain-confirm"`).
    pub fn chaining(&self) -> bool {
        self.evaluation == Evaluation::ChainConfirm && self.algorithm == Algorithm::Hdca
    }

    /// This run races chain-confirm branches (`race.branches` > 1).
    pub fn racing(&self) -> bool {
        self.chaining() && self.race.branches > 1
    }

    /// `race.on-track` and `race.every`, for racing branches and for ARS's restarts.
    fn validate_on_track(&self) -> Result<(), CoreError> {
        let bad = |key: &'static str, why: String| Err(CoreError::Config { key, why });
        let r = &self.race;
        if r.every == 0 {
            return bad("race.every", "must be at least 1".into());
        }
        if !(r.on_track.is_finite() && r.on_track >= 0.0) {
            return bad("race.on-track", format!("must be a finite number >= 0, got {}", r.on_track));
        }
        let t = &self.termination;
        if r.on_track > 0.0 && !(t.target.is_some_and(|x| x > 0.0) && t.max_env_steps.is_some_and(|b| b > 0)) {
            return bad(
                "race.on-track",
                "the on-track line is a share of the target by the budget spent: it needs a positive stop.target and \
                 stop.max-env-steps"
                    .into(),
            );
        }
        Ok(())
    }

    /// Check the hyperparameters against a policy of `dim` parameters.
    pub fn validate(&self, dim: usize) -> Result<(), CoreError> {
        let bad = |key: &'static str, why: String| Err(CoreError::Config { key, why });
        if self.rollouts < 2 {
            return bad(
                "rollouts",
                format!("must be at least 2 (the Welch test needs a sample variance), got {}", self.rollouts),
            );
        }
        if self.candidates == 0 {
            return bad("candidates", "must be at least 1".into());
        }
        if dim == 0 {
            return bad("policy", "has no parameters".into());
        }
        if !self.algorithm.is_baseline() && (self.block_size == 0 || self.block_size > dim) {
            return bad(
                "block-size",
                format!("must be in 1..={dim} (the policy's parameter count), got {}", self.block_size),
            );
        }
        if !(self.search_range.is_finite() && self.search_range > 0.0) {
            return bad("search-range", format!("must be a positive number, got {}", self.search_range));
        }
        if !(self.alpha > 0.0 && self.alpha < 1.0) {
            return bad("alpha", format!("must lie strictly between 0 and 1, got {}", self.alpha));
        }
        let (a, e, g) = (&self.ars, &self.es, &self.gld);
        if self.algorithm == Algorithm::Ars && (a.directions == 0 || a.top == 0 || a.top > a.directions) {
            return bad("ars.top", format!("needs 1 <= top <= directions, got top {} of {}", a.top, a.directions));
        }
        if self.algorithm == Algorithm::Es && (e.pairs == 0 || e.sigma <= 0.0) {
            return bad("es.pairs", "ES needs at least one pair and sigma > 0".into());
        }
        if self.algorithm == Algorithm::Gld && (g.radii == 0 || g.max_radius <= 0.0) {
            return bad("gld.radii", "GLD needs at least one radius and max-radius > 0".into());
        }
        let cm = &self.cmaes;
        if self.algorithm == Algorithm::Cmaes || (self.chaining() && self.chain.generator == Generator::Cmaes) {
            if !(cm.sigma.is_finite() && cm.sigma > 0.0) {
                return bad("cmaes.sigma", format!("must be a positive number, got {}", cm.sigma));
            }
            if cm.population_for(dim) < 2 {
                return bad("cmaes.population", "must be at least 2 (the best half is recombined)".into());
            }
            if cm.rollouts == 0 {
                return bad("cmaes.rollouts", "must be at least 1".into());
            }
            if cm.covariance == Covariance::Full && dim > limits::MAX_FULL_COVARIANCE {
                return bad(
                    "cmaes.covariance",
                    format!(
                        "\"full\" keeps a {dim} × {dim} matrix for this policy; the limit is {} parameters: \
                         use covariance = \"diagonal\" (separable CMA-ES)",
                        limits::MAX_FULL_COVARIANCE
                    ),
                );
            }
        }
        // Screen-confirm and its geometry are HDCA's; the other methods ignore them, so one task
        // config serves every `--algo`.
        let screening = self.screening();
        if screening && (self.screen.rollouts == 0 || self.screen.rounds == 0) {
            return bad("screen.rollouts", "screening needs at least 1 rollout and 1 round".into());
        }
        if (screening || self.chaining()) && self.screen.confirm_rollouts < 2 {
            return bad(
                "screen.confirm-rollouts",
                format!("must be at least 2 (the paired test needs a variance), got {}", self.screen.confirm_rollouts),
            );
        }
        if self.algorithm == Algorithm::Ars && self.race.on_track != 0.0 {
            // ARS's restarts (the control for racing branches) take the same on-track rule.
            self.validate_on_track()?;
        }
        if self.chaining() {
            if self.chain.steps == 0 || self.chain.steps > limits::MAX_CHAIN_STEPS {
                return bad(
                    "chain.steps",
                    format!("must be in 1..={}, got {}", limits::MAX_CHAIN_STEPS, self.chain.steps),
                );
            }
            let by_ars = self.chain.generator == Generator::Ars;
            if by_ars
                && (a.directions == 0 || a.top == 0 || a.top > a.directions || !(a.noise > 0.0 && a.step_size > 0.0))
            {
                return bad(
                    "ars",
                    format!(
                        "chain-confirm steps by ARS: needs 1 <= top <= directions and positive noise and step-size, \
                         got top {} of {}, noise {}, step-size {}",
                        a.top, a.directions, a.noise, a.step_size
                    ),
                );
            }
            if !self.reevaluate_current {
                return bad("evaluation", "chain-confirm needs reevaluate-current = true".into());
            }
            let shrink = self.chain.shrink;
            if !(shrink > 0.0 && shrink <= 1.0) {
                return bad("chain.shrink", format!("must be in (0, 1], got {shrink}"));
            }
            if !by_ars && shrink < 1.0 {
                return bad("chain.shrink", "shortens ARS steps; a CMA-ES chain adapts its own σ: use 1".into());
            }
            if !by_ars && self.reexpress.is_some() {
                return bad(
                    "chain.generator",
                    "a CMA-ES chain's covariance is not re-expressed when the statistics move: \
                     it needs hdca.reexpress = false"
                        .into(),
                );
            }
            if self.chain.carry_worse && !self.chain.carry {
                return bad("chain.carry-worse", "continues carried chains: it needs chain.carry = true".into());
            }
            if self.chain.reset_after > 0 && !self.chain.carry_worse {
                return bad(
                    "chain.reset-after",
                    "resets chains that go on after testing worse: it needs chain.carry-worse = true".into(),
                );
            }
            let r = &self.race;
            if r.branches == 0 || r.branches > limits::MAX_BRANCHES {
                return bad("race.branches", format!("must be in 1..={}, got {}", limits::MAX_BRANCHES, r.branches));
            }
            if r.branches > 1 {
                if r.every == 0 {
                    return bad("race.every", "must be at least 1".into());
                }
                if r.rollouts < 2 || r.rollouts > limits::MAX_ROLLOUTS {
                    return bad(
                        "race.rollouts",
                        format!(
                            "must be in 2..={} (the paired test needs a variance), got {}",
                            limits::MAX_ROLLOUTS,
                            r.rollouts
                        ),
                    );
                }
                self.validate_on_track()?;
            }
            if self.chain.verify_end && self.verify.episodes == 0 {
                return bad(
                    "chain.verify-end",
                    "a chain's end stops the run only after a verification: it needs verify.episodes > 0".into(),
                );
            }
        }
        let g = &self.geometry;
        if screening && g.gradient_candidate && !(g.antithetic && self.screen.rounds >= 2) {
            return bad("geometry.gradient-candidate", "needs antithetic = true and screen.rounds >= 2".into());
        }
        if g.gradient_candidate
            && (g.gradient_scales.is_empty()
                || g.gradient_scales.len() > limits::MAX_RADII
                || g.gradient_scales.iter().any(|m| !(m.is_finite() && *m > 0.0)))
        {
            return bad(
                "geometry.gradient-scales",
                format!("needs 1 to {} positive finite entries, got {:?}", limits::MAX_RADII, g.gradient_scales),
            );
        }
        if !(0.0..1.0).contains(&g.gradient_memory) {
            return bad("geometry.gradient-memory", format!("must be in [0, 1), got {}", g.gradient_memory));
        }
        if g.gradient_memory > 0.0 && !g.gradient_candidate {
            return bad("geometry.gradient-memory", "needs gradient-candidate = true".into());
        }
        if screening && !self.reevaluate_current {
            return bad(
                "evaluation",
                "screen-confirm pairs every candidate with a fresh measurement: needs reevaluate-current = true".into(),
            );
        }
        if g.radii.is_empty() || g.radii.iter().any(|m| !(m.is_finite() && *m > 0.0)) {
            return bad("geometry.radii", format!("must be a non-empty list of positive numbers, got {:?}", g.radii));
        }
        if let Some(f) = self.reexpress
            && f.rows * (f.cols + 1) > dim
        {
            return bad(
                "reexpress",
                format!("a {}×{} first layer with bias does not fit {dim} parameters", f.rows, f.cols),
            );
        }
        if !(g.shrink > 0.0 && g.shrink <= 1.0) {
            return bad("geometry.shrink", format!("must lie in (0, 1], got {}", g.shrink));
        }
        if !(self.objective.shift_per_step.is_finite()) {
            return bad("objective.shift-per-step", "must be finite".into());
        }
        if self.objective.shift_per_step != 0.0 && !self.reevaluate_current {
            return bad(
                "objective.shift-per-step",
                "needs reevaluate-current = true (carried returns have no step counts to shape)".into(),
            );
        }
        if self.verify.episodes > 0 && self.verify.episodes < 2 {
            return bad("verify.episodes", "must be 0 (no verification) or at least 2".into());
        }
        if self.verify.screen == Screen::Mean && self.verify.episodes == 0 {
            return bad(
                "verify.screen",
                "\"mean\" needs verify.episodes > 0: without a verification a mean alone would stop the run".into(),
            );
        }
        if self.verify.episodes > 0 && !self.reevaluate_current {
            return bad("verify.episodes", "needs reevaluate-current = true (it verifies a fresh measurement)".into());
        }
        if self.common_random_numbers && !self.reevaluate_current {
            return bad(
                "common-random-numbers",
                "needs reevaluate-current = true (the paired test compares each candidate with the current policy on the same seeds)".into(),
            );
        }
        if let Some(t) = self.termination.target
            && !t.is_finite()
        {
            return bad("target", format!("must be finite, got {t}"));
        }
        if self.termination.max_iterations == Some(0) {
            return bad("max-iterations", "must be at least 1 (leave it out for no limit)".into());
        }
        self.check_sizes()
    }

    /// Every size a user sets, against the documented [`limits`]: refused with the key's name
    /// before a run starts, rather than an allocation failure or an overflow inside one.
    fn check_sizes(&self) -> Result<(), CoreError> {
        use limits::*;
        let sizes: [(&'static str, usize, usize); 13] = [
            ("candidates", self.candidates, MAX_CANDIDATES),
            ("rollouts", self.rollouts, MAX_ROLLOUTS),
            ("screen.rollouts", self.screen.rollouts, MAX_ROLLOUTS),
            ("screen.rounds", self.screen.rounds, MAX_ROUNDS),
            ("screen.confirm-rollouts", self.screen.confirm_rollouts, MAX_ROLLOUTS),
            ("verify.episodes", self.verify.episodes, MAX_ROLLOUTS),
            ("geometry.radii", self.geometry.radii.len(), MAX_RADII),
            ("ars.directions", self.ars.directions, MAX_CANDIDATES),
            ("es.pairs", self.es.pairs, MAX_CANDIDATES),
            ("gld.radii", self.gld.radii, MAX_RADII),
            ("cmaes.population", self.cmaes.population, MAX_CANDIDATES),
            ("cmaes.rollouts", self.cmaes.rollouts, MAX_ROLLOUTS),
            ("block-size", self.block_size, MAX_PARAMS),
        ];
        for (key, value, max) in sizes {
            if value > max {
                return Err(CoreError::Config { key, why: format!("must be at most {max}, got {value}") });
            }
        }
        // The rollouts of one iteration's largest round, which the supervisor holds at once.
        let per_round = [
            self.candidates.saturating_add(1).saturating_mul(self.rollouts),
            self.ars.directions.saturating_mul(2).saturating_mul(self.rollouts),
            self.es.pairs.saturating_mul(2).saturating_mul(self.rollouts),
            self.cmaes.population.saturating_mul(self.cmaes.rollouts),
        ];
        if let Some(&n) = per_round.iter().find(|&&n| n > MAX_ROLLOUTS_PER_ITERATION) {
            return Err(CoreError::Config {
                key: "candidates",
                why: format!(
                    "candidates × rollouts asks for {n} rollouts in one round; the limit is {MAX_ROLLOUTS_PER_ITERATION}"
                ),
            });
        }
        Ok(())
    }
}

/// Upper bounds on what a config may ask for (documented in the README's config section). They
/// are far above any published setting (the paper's largest is 5,000 perturbations), and low
/// enough that one iteration's bookkeeping fits in memory.
pub mod limits {
    /// Candidates (and ARS directions, ES pairs) per iteration.
    pub const MAX_CANDIDATES: usize = 100_000;
    /// Rollouts per evaluation (also screening, confirmation and verification episodes).
    pub const MAX_ROLLOUTS: usize = 10_000;
    /// Screening rounds.
    pub const MAX_ROUNDS: usize = 64;
    /// ARS steps chained into one chain-confirm candidate.
    pub const MAX_CHAIN_STEPS: usize = 1_000;
    /// Racing branches (each holds a policy's parameters).
    pub const MAX_BRANCHES: usize = 64;
    /// Radii (geometry.radii entries, gld.radii).
    pub const MAX_RADII: usize = 64;
    /// Rollouts of one round of one iteration.
    pub const MAX_ROLLOUTS_PER_ITERATION: usize = 10_000_000;
    /// Policy parameters.
    pub const MAX_PARAMS: usize = 10_000_000;
    /// Policy parameters of CMA-ES with a full covariance (its matrix and the decomposed copy a
    /// checkpoint holds are d² numbers; 2,000 parameters make 4 million).
    pub const MAX_FULL_COVARIANCE: usize = 2_000;
}
