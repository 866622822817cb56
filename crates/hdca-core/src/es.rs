//! OpenAI evolution strategies (Salimans et al. 2017), as a baseline on the same farm.
//!
//! P antithetic pairs θ ± σ·ε_k (paired initial states), centred ranks of all 2P returns, the
//! gradient Σ(c⁺_k − c⁻_k)·ε_k / (P·σ) minus weight decay, and an Adam step.

use serde::{Deserialize, Serialize};

use crate::baseline::{Pairs, antithetic_proposal, baseline_round, complete_pairs};
pub use crate::config::EsConfig;
use crate::config::HdcaConfig;
use crate::dense::dense_noise;
use crate::method::{Ctx, FirstRound, Method, Next};
use crate::proposal::{EvalResult, Proposal};
use crate::report::IterationReport;

/// ES under the driver: its `[es]` settings and its Adam moments.
#[derive(Clone, Debug)]
pub(crate) struct Es {
    cfg: EsConfig,
    /// Rollouts of the current policy's measurement (reports and the stop rule only).
    rollouts: usize,
    state: EsState,
}

/// What ES carries between iterations.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EsState {
    /// Adam's moments (None before the first step).
    #[serde(default)]
    pub adam: Option<AdamState>,
}

impl Es {
    pub(crate) fn new(cfg: &HdcaConfig, state: EsState) -> Self {
        Self { cfg: cfg.es.clone(), rollouts: cfg.rollouts, state }
    }
}

impl Es {
    /// The settings ES reads, beside those every method reads ([`HdcaConfig::reads`]).
    pub(crate) const READS: &'static [&'static str] = &["es"];
}

impl Method for Es {
    type State = EsState;

    fn propose(&self, ctx: &Ctx) -> Proposal {
        antithetic_proposal(ctx, self.rollouts, self.cfg.pairs, self.cfg.sigma)
    }

    fn first_round(&mut self, ctx: &mut Ctx, first: FirstRound) -> Next {
        let (cfg, adam) = (&self.cfg, &mut self.state.adam);
        Next::Done(baseline_round(ctx, first, |ctx, proposal, results, report| {
            update(cfg, adam, ctx, proposal, results, report)
        }))
    }

    fn state(&self) -> EsState {
        self.state.clone()
    }
}

/// Adam moments of ES.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AdamState {
    /// First moment.
    #[serde(with = "crate::nonfinite::vec")]
    pub m: Vec<f64>,
    /// Second moment.
    #[serde(with = "crate::nonfinite::vec")]
    pub v: Vec<f64>,
    /// Steps taken.
    pub t: u64,
}

fn update(
    e: &EsConfig,
    adam: &mut Option<AdamState>,
    ctx: &mut Ctx,
    proposal: &Proposal,
    results: &[EvalResult],
    report: &mut IterationReport,
) {
    let d = ctx.dim();
    let Pairs { ok, plus: rp, minus: rm } = complete_pairs(results, e.reward_shift);
    if ok.is_empty() {
        return;
    }
    let noise = |k: usize| dense_noise(&proposal.evals[k].noise.expect("ES requests carry noise"), d);
    let mut step = vec![0.0; d];
    // Centred ranks over all 2P returns, in [-0.5, 0.5].
    let all: Vec<f64> = rp.iter().chain(&rm).copied().collect();
    let mut idx: Vec<usize> = (0..all.len()).collect();
    idx.sort_by(|&x, &y| all[x].partial_cmp(&all[y]).unwrap().then(x.cmp(&y)));
    let mut rank = vec![0.0; all.len()];
    let denom = (all.len() - 1).max(1) as f64;
    for (r, &x) in idx.iter().enumerate() {
        rank[x] = r as f64 / denom - 0.5;
    }
    let n = ok.len();
    for (x, &k) in ok.iter().enumerate() {
        let eps = noise(1 + 2 * k);
        let w = (rank[x] - rank[n + x]) / e.sigma; // eps carries sigma: unit ε = eps / σ
        step.iter_mut().zip(&eps).for_each(|(s, ev)| *s += w * ev / e.sigma);
    }
    let g: Vec<f64> = step.iter().zip(ctx.params.iter()).map(|(s, p)| s / n as f64 - e.weight_decay * p).collect();
    let adam = adam.get_or_insert_with(|| AdamState { m: vec![0.0; d], v: vec![0.0; d], t: 0 });
    let (b1, b2) = (0.9f64, 0.999f64);
    adam.t += 1;
    let lr = e.learning_rate * (1.0 - b2.powi(adam.t as i32)).sqrt() / (1.0 - b1.powi(adam.t as i32));
    for (((p, m), v), gk) in ctx.params.iter_mut().zip(&mut adam.m).zip(&mut adam.v).zip(&g) {
        *m = b1 * *m + (1.0 - b1) * gk;
        *v = b2 * *v + (1.0 - b2) * gk * gk;
        *p += lr * *m / (v.sqrt() + 1e-8);
    }
    report.accepted = true;
    *ctx.accepted += 1;
}
