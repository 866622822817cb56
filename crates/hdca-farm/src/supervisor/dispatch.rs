//! One proposal's evaluation on the farm: the queue of requests, handed out in request order
//! with `depth` jobs per worker, attempts per request, and results placed by request index.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use hdca_core::{EvalResult, Proposal, RunningStats};
use hdca_policy::Normalizer;
use hdca_proto::*;

use super::{Farm, MAX_ATTEMPTS};
use crate::pool::{Fault, Held, InFlight};
use crate::{FarmError, ipc, send_words};

impl Farm {
    /// Evaluate every request of `proposal` on the farm; results come back in request order.
    pub fn evaluate(
        &mut self,
        proposal: &Proposal,
        params: &[f64],
        norm: Option<&Normalizer>,
    ) -> Result<Vec<EvalResult>, FarmError> {
        let version = proposal.iteration;
        // Encoded only if some worker lacks this version (once per version, not per job).
        let mut policy_words: Option<Vec<u64>> = None;
        let policy_header = InHeader {
            protocol: PROTOCOL_VERSION,
            kind: MSG_POLICY,
            version,
            iteration: proposal.iteration,
            n_params: params.len() as u32,
            obs_dim: norm.map_or(0, |n| n.mean.len() as u32),
            ..Default::default()
        };
        let m = proposal.evals.first().map_or(0, |e| e.seeds.len());
        let opts = self.pool.options();
        let (obs_dim, normalize, depth) = (opts.spec.obs_dim, opts.normalize, opts.depth);
        // 0: a Gymnasium env without a time limit of its own (its worker picks one).
        let max_steps = match opts.task.max_steps() {
            0 => u64::MAX,
            m => m as u64,
        };
        self.pool.set_iteration(proposal.iteration);
        self.attempts = vec![0; proposal.evals.len()];
        let mut queue: VecDeque<usize> = (0..proposal.evals.len()).collect();
        let mut results: Vec<Option<EvalResult>> = vec![None; proposal.evals.len()];
        let mut remaining = proposal.evals.len();
        let mut last_check = Instant::now();
        let mut last_wait_note = Instant::now();
        while remaining > 0 {
            // Hand out work in request order: every worker keeps up to `depth` jobs queued so it
            // never waits for the supervisor, except near the end of the queue, where a second
            // queued job would leave another worker idle while this one still has work.
            let ready = self.pool.ready_workers();
            // Workers that could not be reached (an attached one that just left): theirs go back.
            let mut unreachable: Vec<(usize, String)> = Vec::new();
            for (si, slot) in self.pool.slots.iter_mut().enumerate().filter(|(_, s)| s.ready) {
                let depth = if queue.len() > ready { depth } else { 1 };
                let mut sent = false;
                if slot.in_flight.is_empty() && !queue.is_empty() {
                    slot.last_progress = Instant::now();
                }
                while slot.in_flight.len() < depth
                    && let Some(req) = queue.pop_front()
                {
                    if slot.version != Some(version) {
                        let words = policy_words.get_or_insert_with(|| {
                            encode_policy(params, norm.map(|n| (n.mean.as_slice(), n.std.as_slice())))
                        });
                        if let Err(e) = send_words(&slot.publisher, policy_header, words) {
                            queue.push_front(req);
                            unreachable.push((si, e.to_string()));
                            break;
                        }
                        slot.version = Some(version);
                        self.policies_sent += 1;
                    }
                    let e = &proposal.evals[req];
                    let block: &[u32] = e.block_in(proposal);
                    let job_id = self.next_job;
                    self.next_job += 1;
                    let (dense, words) = match &e.noise {
                        Some(n) => {
                            (if n.ball { JOB_BALL } else { JOB_GAUSSIAN }, encode_dense_job(n.seed, n.scale, &e.seeds))
                        }
                        None => (JOB_SPARSE, encode_job(block, &e.deltas, &e.seeds)),
                    };
                    let h = InHeader {
                        protocol: PROTOCOL_VERSION,
                        kind: MSG_JOB,
                        version,
                        job_id,
                        iteration: proposal.iteration,
                        n_params: params.len() as u32,
                        obs_dim: normalize as u32,
                        n_block: if e.noise.is_some() { 0 } else { block.len() as u32 },
                        n_seeds: e.seeds.len() as u32,
                        request: req as u32,
                        dense,
                    };
                    if let Err(e) = send_words(&slot.publisher, h, &words) {
                        queue.push_front(req);
                        unreachable.push((si, e.to_string()));
                        break;
                    }
                    slot.in_flight.push(InFlight { job: job_id, request: req });
                    self.jobs_sent += 1;
                    sent = true;
                }
                // Wake only a worker that got something: a result must not wake the whole farm.
                if sent && let Err(e) = slot.notifier.notify() {
                    unreachable.push((si, ipc("notify an inbox")(e).to_string()));
                }
            }
            if ready == 0 && !queue.is_empty() && last_wait_note.elapsed() > Duration::from_secs(10) {
                tracing::warn!(
                    iteration = proposal.iteration,
                    waiting = queue.len(),
                    run_id = %self.pool.run_id(),
                    "no worker is ready; waiting for one to attach (python -m hdca_farm.worker --run RUN_DIR)"
                );
                last_wait_note = Instant::now();
            }
            let mut lost = Vec::new();
            for (si, why) in unreachable {
                lost.extend(self.pool.replace_worker(si, Fault::Died(format!("unreachable: {why}")))?);
            }
            let mut attached_results = 0;
            let requeue = self.pool.pump(Duration::from_millis(100), &mut |job, r, attached| {
                let req = job.request;
                let want = proposal.evals[req].seeds.len();
                if r.returns.len() != want || r.steps.len() != want {
                    return Err(format!("{} rollouts for a job of {want}", r.returns.len()));
                }
                if let Some(s) = r.steps.iter().find(|&&s| s > max_steps) {
                    return Err(format!("an episode of {s} steps (the task's episodes end at {max_steps})"));
                }
                if results[req].is_some() {
                    return Err(format!("a second result for request {req}"));
                }
                let obs_stats = match (normalize, r.stats) {
                    (true, Some((count, mean, m2))) if mean.len() == obs_dim && m2.len() == obs_dim => {
                        Some(RunningStats { count, mean, m2 })
                    }
                    (false, None) => None,
                    _ => return Err("wrong observation statistics".into()),
                };
                results[req] = Some(EvalResult {
                    returns: r.returns,
                    steps: r.steps,
                    obs_stats,
                    sim_warnings: r.sim_warnings,
                    failed: false,
                });
                remaining -= 1;
                attached_results += u64::from(attached);
                Ok(())
            })?;
            self.attached_results += attached_results;
            if let Some(p) = self.progress.as_mut() {
                p(proposal.evals.len() - remaining, proposal.evals.len());
            }
            // Requeued requests go first, in request order; a result never depends on who ran it.
            let mut again = requeue;
            again.extend(lost);
            if last_check.elapsed() > Duration::from_millis(100) {
                again.extend(self.pool.check_children(m)?);
                last_check = Instant::now();
            }
            again.sort_unstable();
            for Held { request: r, was_running } in again.into_iter().rev() {
                if results[r].is_some() {
                    continue;
                }
                if was_running {
                    self.attempts[r] += 1;
                }
                if self.attempts[r] >= MAX_ATTEMPTS {
                    // The documented rule: a request that took down MAX_ATTEMPTS workers is a
                    // failed evaluation; the optimizer never accepts it, and the run goes on.
                    tracing::error!(
                        request = r,
                        attempts = self.attempts[r],
                        iteration = proposal.iteration,
                        "request failed on every worker that ran it; recorded as a failed evaluation"
                    );
                    results[r] = Some(EvalResult::failed());
                    remaining -= 1;
                    self.failed_evaluations += 1;
                } else {
                    queue.push_front(r);
                }
            }
        }
        Ok(results.into_iter().map(|r| r.expect("all filled")).collect())
    }
}
