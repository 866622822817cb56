//! What an optimizer asks to have evaluated and what it is told back: [`Proposal`]s of
//! [`EvalRequest`]s, answered by [`EvalResult`]s in the same order.

use serde::{Deserialize, Serialize};

use crate::dense::DenseNoise;
use crate::running::RunningStats;

/// One evaluation to run: a policy (current or candidate) and its rollout seeds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalRequest {
    /// 0 for the current policy, j for candidate j (1..=n).
    pub index: u32,
    /// Perturbation added to the proposal's block coordinates (empty for the current policy).
    pub deltas: Vec<f64>,
    /// One seed per rollout; derived from (run seed, iteration, index, rollout) only.
    pub seeds: Vec<u64>,
    /// A dense perturbation of all parameters, regenerated from its seed (baselines).
    #[serde(default)]
    pub noise: Option<DenseNoise>,
    /// This request's own block (a block drawn per candidate); empty: the proposal's block.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub block: Vec<u32>,
}

impl EvalRequest {
    /// The coordinates `deltas` apply to: the request's own block, else the proposal's.
    pub fn block_in<'a>(&'a self, proposal: &'a Proposal) -> &'a [u32] {
        if self.deltas.is_empty() {
            &[]
        } else if self.block.is_empty() {
            &proposal.block
        } else {
            &self.block
        }
    }
}

/// What one iteration needs evaluated.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Proposal {
    /// Iteration number i (θ^i is the policy being improved).
    pub iteration: u64,
    /// The block of coordinates shared by all candidates of this iteration.
    pub block: Vec<u32>,
    /// Evaluations in a fixed order: the current policy first (when measured), then candidates.
    pub evals: Vec<EvalRequest>,
    /// This is the confirmation round of the iteration (a fresh evaluation of its winner).
    #[serde(default)]
    pub confirmation: bool,
}

impl Proposal {
    /// The evaluation of whole policies rather than perturbations: policy k is `thetas[k·dim ..
    /// (k+1)·dim]`, rolled out on `seeds[k·r .. (k+1)·r]` (r = seeds per policy), as a full-block
    /// delta from θ = 0. Evaluate it with base parameters of zeros: 0 + x is x exactly, so the
    /// workers run the given parameters bit for bit (`hdca_farm.Farm`, `hdca-bench api-jobs`).
    /// Panics unless `thetas` holds whole policies and `seeds` splits evenly among them.
    pub fn of_policies(iteration: u64, dim: usize, thetas: &[f64], seeds: &[u64]) -> Proposal {
        assert!(dim > 0 && thetas.len().is_multiple_of(dim), "thetas must hold whole {dim}-parameter policies");
        let n = thetas.len() / dim;
        assert!(n > 0 && seeds.len().is_multiple_of(n), "seeds must split evenly among the policies");
        let r = seeds.len() / n;
        let evals = (0..n)
            .map(|k| EvalRequest {
                index: k as u32,
                deltas: thetas[k * dim..(k + 1) * dim].to_vec(),
                seeds: seeds[k * r..(k + 1) * r].to_vec(),
                noise: None,
                block: vec![],
            })
            .collect();
        Proposal { iteration, block: (0..dim as u32).collect(), evals, confirmation: false }
    }
}

/// The outcome of one [`EvalRequest`].
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EvalResult {
    /// Return of each rollout, in seed order.
    pub returns: Vec<f64>,
    /// Environment steps of each rollout, in seed order.
    pub steps: Vec<u64>,
    /// Observation statistics of these rollouts merged in seed order (when normalising).
    pub obs_stats: Option<RunningStats>,
    /// The evaluation could not be done (e.g. it killed every worker that tried it). A failed
    /// candidate is never accepted and never the best; a failed current-policy evaluation means
    /// the iteration makes no update. Its returns and steps are empty.
    #[serde(default)]
    pub failed: bool,
    /// Simulator instability warnings raised during these rollouts (MuJoCo's own recovery).
    #[serde(default)]
    pub sim_warnings: u64,
}

impl EvalResult {
    /// A failed evaluation.
    pub fn failed() -> Self {
        Self { failed: true, ..Default::default() }
    }
}

/// Returns as the training objective sees them: return − shift × steps.
/// Results with their returns on the training objective ([`shaped`]), the rest unchanged.
pub(crate) fn shaped_results(results: &[EvalResult], shift: f64) -> Vec<EvalResult> {
    results.iter().map(|r| EvalResult { returns: shaped(r, shift), ..r.clone() }).collect()
}

pub(crate) fn shaped(r: &EvalResult, shift: f64) -> Vec<f64> {
    if shift == 0.0 {
        return r.returns.clone();
    }
    r.returns.iter().zip(&r.steps).map(|(x, &s)| x - shift * s as f64).collect()
}

/// Parameters of evaluation `req` of `proposal` built from the base `params`
/// (the same float operations the optimizer applies when it accepts).
pub fn candidate_params(params: &[f64], proposal: &Proposal, req: &EvalRequest) -> Vec<f64> {
    let mut p = params.to_vec();
    for (&b, &d) in req.block_in(proposal).iter().zip(&req.deltas) {
        p[b as usize] += d;
    }
    if let Some(noise) = &req.noise {
        let delta = crate::dense::dense_noise(noise, p.len());
        p.iter_mut().zip(&delta).for_each(|(x, dv)| *x += dv);
    }
    p
}
