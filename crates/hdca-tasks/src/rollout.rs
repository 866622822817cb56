use hdca_core::dense_noise;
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
    /// MuJoCo instability warnings during the episode (see [`MujocoTask::sim_warnings`]).
    pub sim_warnings: u64,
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
            return RolloutOutcome {
                ret,
                steps: task.steps(),
                terminated: out.terminated,
                sim_warnings: task.sim_warnings(),
            };
        }
    }
}

/// A task, a policy shape and scratch space: what a process needs to evaluate requests.
pub struct Runner {
    /// The loaded task.
    pub task: MujocoTask,
    /// The policy shape (with the task's action bounds).
    pub spec: PolicySpec,
    /// Whether to gather observation statistics (normalising policies).
    pub track_stats: bool,
    ws: Workspace,
}

impl Runner {
    /// A runner for `task` and `spec`.
    pub fn new(task: MujocoTask, spec: PolicySpec, track_stats: bool) -> Self {
        let ws = Workspace::new(&spec);
        Self { task, spec, track_stats, ws }
    }

    /// Evaluate one request: apply its sparse perturbation to `base` in place, run its rollouts in
    /// seed order, and restore `base` exactly (saved values, not a subtraction), so no copy of the
    /// whole parameter vector is made per job.
    pub fn evaluate_request(
        &mut self,
        base: &mut [f64],
        block: &[u32],
        req: &EvalRequest,
        norm: Option<&Normalizer>,
    ) -> EvalResult {
        let saved: Vec<f64> = block.iter().take(req.deltas.len()).map(|&b| base[b as usize]).collect();
        for (&b, &d) in block.iter().zip(&req.deltas) {
            base[b as usize] += d;
        }
        // A dense perturbation (baselines) is regenerated from its seed into a scratch vector:
        // O(d) work per job, but nothing dense ever travels.
        let dense: Option<Vec<f64>> = req.noise.as_ref().map(|n| {
            let delta = dense_noise(n, base.len());
            base.iter().zip(&delta).map(|(b, d)| b + d).collect()
        });
        let params: &[f64] = match &dense {
            Some(v) => v,
            None => base,
        };
        let dim = self.spec.obs_dim;
        let mut stats = self.track_stats.then(|| RunningStats::new(dim));
        let mut sim_warnings = 0;
        let mut returns = Vec::with_capacity(req.seeds.len());
        let mut steps = Vec::with_capacity(req.seeds.len());
        for &seed in &req.seeds {
            // Per-rollout statistics merged in seed order: the same floats however rollouts are batched.
            let mut one = self.track_stats.then(|| RunningStats::new(dim));
            let out = rollout(&mut self.task, &self.spec, params, norm, seed, one.as_mut(), &mut self.ws);
            if let (Some(all), Some(one)) = (stats.as_mut(), one.as_ref()) {
                all.merge(one);
            }
            returns.push(out.ret);
            steps.push(out.steps as u64);
            sim_warnings += out.sim_warnings;
        }
        for (&b, &v) in block.iter().zip(&saved) {
            base[b as usize] = v;
        }
        EvalResult { returns, steps, obs_stats: stats, sim_warnings, ..Default::default() }
    }

    /// Evaluate every request of `proposal` against base parameters `base`, in order.
    pub fn evaluate_proposal(
        &mut self,
        base: &mut [f64],
        proposal: &Proposal,
        norm: Option<&Normalizer>,
    ) -> Vec<EvalResult> {
        proposal.evals.iter().map(|req| self.evaluate_request(base, req.block_in(proposal), req, norm)).collect()
    }
}
