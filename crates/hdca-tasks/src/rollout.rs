use hdca_core::{EvalRequest, EvalResult, Proposal, RunningStats};
use hdca_policy::{Normalizer, PolicySpec, Workspace};

use crate::MujocoTask;

/// What one episode gave.
#[derive(Clone, Debug, PartialEq)]
pub struct RolloutOutcome {
    /// Sum of rewards.
    pub ret: f64,
    /// Environment steps taken.
    pub steps: u32,
    /// Whether the task's own termination ended it (rather than the step limit).
    pub terminated: bool,
}

/// Run one episode of `params` from `seed`'s initial state. Every observation the policy sees
/// (including the first) is pushed into `stats` when given, before normalisation.
pub fn rollout(
    task: &mut MujocoTask,
    spec: &PolicySpec,
    params: &[f64],
    norm: Option<&Normalizer>,
    seed: u64,
    mut stats: Option<&mut RunningStats>,
    ws: &mut Workspace,
) -> RolloutOutcome {
    let mut action = vec![0.0; spec.act_dim];
    task.reset(seed);
    let mut ret = 0.0;
    loop {
        if let Some(s) = stats.as_deref_mut() {
            s.push(task.obs());
        }
        spec.act(params, norm, task.obs(), ws, &mut action);
        let out = task.step(&action);
        ret += out.reward;
        if out.terminated || out.truncated {
            return RolloutOutcome { ret, steps: task.steps(), terminated: out.terminated };
        }
    }
}

/// Evaluate one request of a proposal: apply its sparse perturbation to `base` in place, run its
/// rollouts in seed order, and restore `base` exactly (saved values, not a subtraction), so no
/// copy of the whole parameter vector is made per job.
pub fn evaluate_request(
    task: &mut MujocoTask,
    spec: &PolicySpec,
    base: &mut [f64],
    proposal: &Proposal,
    req: &EvalRequest,
    norm: Option<&Normalizer>,
    track_stats: bool,
    ws: &mut Workspace,
) -> EvalResult {
    let saved: Vec<f64> = req.deltas.iter().zip(&proposal.block).map(|(_, &b)| base[b as usize]).collect();
    for (&b, &d) in proposal.block.iter().zip(&req.deltas) {
        base[b as usize] += d;
    }
    let mut stats = track_stats.then(|| RunningStats::new(spec.obs_dim));
    let mut returns = Vec::with_capacity(req.seeds.len());
    let mut steps = Vec::with_capacity(req.seeds.len());
    for &seed in &req.seeds {
        // Per-rollout statistics merged in seed order: the same floats however rollouts are batched.
        let mut one = track_stats.then(|| RunningStats::new(spec.obs_dim));
        let out = rollout(task, spec, base, norm, seed, one.as_mut(), ws);
        if let (Some(all), Some(one)) = (stats.as_mut(), one.as_ref()) {
            all.merge(one);
        }
        returns.push(out.ret);
        steps.push(out.steps as u64);
    }
    for (&b, &v) in proposal.block.iter().zip(&saved) {
        base[b as usize] = v;
    }
    EvalResult { returns, steps, obs_stats: stats }
}
