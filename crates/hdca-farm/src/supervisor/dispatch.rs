//! One proposal's evaluation on the farm: the queue of requests, handed out in request order
//! with `depth` jobs per local worker and `workers × REMOTE_DEPTH` credits per remote host, attempts
//! per request, and results placed by request index (so no result depends on who ran it).

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use hdca_core::{EvalResult, Proposal, RunningStats};
use hdca_policy::Normalizer;
use hdca_proto::*;
use hdca_tasks::Runner;

use super::Farm;
use super::remote::{HostId, MAX_HOST_LOSSES, REMOTE_DEPTH, RemoteEvent, RemoteHost, remote_job_deadline};
use crate::options::MAX_ATTEMPTS;
use crate::pool::{Fault, Held, InFlight};
use crate::{FarmError, ipc, send_words};

/// What a proposal's results must look like, to check each one as it arrives.
struct Expect {
    normalize: bool,
    obs_dim: usize,
    max_steps: u64,
}

impl Expect {
    /// A checked result for request `req`, or what is wrong with it.
    fn check(
        &self,
        proposal: &Proposal,
        results: &[Option<EvalResult>],
        req: usize,
        r: JobResult,
    ) -> Result<EvalResult, String> {
        let want = proposal.evals[req].seeds.len();
        if r.returns.len() != want || r.steps.len() != want {
            return Err(format!("{} rollouts for a job of {want}", r.returns.len()));
        }
        if let Some(s) = r.steps.iter().find(|&&s| s > self.max_steps) {
            return Err(format!("an episode of {s} steps (the task's episodes end at {})", self.max_steps));
        }
        if results[req].is_some() {
            return Err(format!("a second result for request {req}"));
        }
        let obs_stats = match (self.normalize, r.stats) {
            (true, Some((count, mean, m2))) if mean.len() == self.obs_dim && m2.len() == self.obs_dim => {
                let stats = RunningStats { count, mean, m2 };
                check_obs_stats(&stats, &r.steps).map_err(|e| format!("{e}, in its result for request {req}"))?;
                Some(stats)
            }
            (false, None) => None,
            _ => return Err("wrong observation statistics".into()),
        };
        Ok(EvalResult { returns: r.returns, steps: r.steps, obs_stats, sim_warnings: r.sim_warnings, failed: false })
    }
}

/// What is wrong with a result's observation statistics, if anything. Workers refuse every
/// observation that is not finite or beyond [`Runner::OBS_LIMIT`] before it reaches their
/// statistics (a failed job, reported as such), so statistics that break these bounds did not
/// come from sound rollouts: the result is a bad one (its sender is retired, the request re-queued)
/// and never merged into the run's normalisation. Within them no merge can overflow (see
/// [`Runner::OBS_LIMIT`]). Every observation a policy sees is counted, one per step, so the
/// count must be the result's total steps.
fn check_obs_stats(s: &RunningStats, steps: &[u64]) -> Result<(), String> {
    let limit = Runner::OBS_LIMIT;
    let total = steps.iter().try_fold(0u64, |a, &b| a.checked_add(b));
    if total != Some(s.count) {
        return Err(format!(
            "observation statistics of {} observations for rollouts of {} steps",
            s.count,
            steps.iter().map(u64::to_string).collect::<Vec<_>>().join("+")
        ));
    }
    if let Some((i, x)) = s.mean.iter().enumerate().find(|(_, x)| !(x.is_finite() && x.abs() <= limit)) {
        return Err(format!("observation statistics with mean[{i}] = {x:e} (means must be finite, within ±{limit:e})"));
    }
    // M2 sums squared deviations from the mean, each at most (2 * limit)²; twice that per
    // observation leaves room for rounding.
    let m2_limit = s.count as f64 * 8.0 * limit * limit;
    if let Some((i, x)) = s.m2.iter().enumerate().find(|(_, x)| !(x.is_finite() && (0.0..=m2_limit).contains(*x))) {
        return Err(format!(
            "observation statistics with m2[{i}] = {x:e} (sums of squared deviations must be finite, in [0, {m2_limit:e}])"
        ));
    }
    Ok(())
}

/// The job message for request `req` of `proposal`.
fn job_message(
    proposal: &Proposal,
    req: usize,
    job: (u64, u64),
    n_params: usize,
    normalize: bool,
) -> (InHeader, Vec<u64>) {
    let (job_id, version) = job;
    let e = &proposal.evals[req];
    let block: &[u32] = e.block_in(proposal);
    let (dense, words) = match &e.noise {
        Some(n) => (if n.ball { JOB_BALL } else { JOB_GAUSSIAN }, encode_dense_job(n.seed, n.scale, &e.seeds)),
        None => (JOB_SPARSE, encode_job(block, &e.deltas, &e.seeds)),
    };
    let h = InHeader {
        protocol: PROTOCOL_VERSION,
        kind: MSG_JOB,
        version,
        job_id,
        iteration: proposal.iteration,
        n_params: n_params as u32,
        obs_dim: normalize as u32,
        n_block: if e.noise.is_some() { 0 } else { block.len() as u32 },
        n_seeds: e.seeds.len() as u32,
        request: req as u32,
        dense,
    };
    (h, words)
}

/// One proposal's evaluation under way: what to send, what is queued, what has come back.
struct Round<'a> {
    proposal: &'a Proposal,
    params: &'a [f64],
    norm: Option<&'a Normalizer>,
    /// The policy's version ([`Farm::policy_version`]) and its message header.
    version: u64,
    policy_header: InHeader,
    /// The policy message, encoded only if some worker or host lacks this version (once per
    /// version, not per job).
    policy_words: Option<Vec<u64>>,
    expect: Expect,
    normalize: bool,
    /// Jobs queued per local worker.
    depth: usize,
    /// Rollouts per job (the deadlines scale with it).
    m: usize,
    queue: VecDeque<usize>,
    results: Vec<Option<EvalResult>>,
    remaining: usize,
}

impl<'a> Round<'a> {
    fn new(
        proposal: &'a Proposal,
        params: &'a [f64],
        norm: Option<&'a Normalizer>,
        version: u64,
        opts: &crate::FarmOptions,
    ) -> Self {
        let n = proposal.evals.len();
        Round {
            proposal,
            params,
            norm,
            version,
            policy_header: InHeader {
                protocol: PROTOCOL_VERSION,
                kind: MSG_POLICY,
                version,
                iteration: proposal.iteration,
                n_params: params.len() as u32,
                obs_dim: norm.map_or(0, |n| n.mean.len() as u32),
                ..Default::default()
            },
            policy_words: None,
            expect: Expect {
                normalize: opts.normalize,
                obs_dim: opts.spec.obs_dim,
                // 0: a Gymnasium env without a time limit of its own (its worker picks one).
                max_steps: match opts.task.max_steps() {
                    0 => u64::MAX,
                    m => m as u64,
                },
            },
            normalize: opts.normalize,
            depth: opts.depth,
            m: proposal.evals.first().map_or(0, |e| e.seeds.len()),
            queue: (0..n).collect(),
            results: vec![None; n],
            remaining: n,
        }
    }

    fn policy_words(&mut self) -> &Vec<u64> {
        let (params, norm) = (self.params, self.norm);
        self.policy_words
            .get_or_insert_with(|| encode_policy(params, norm.map(|n| (n.mean.as_slice(), n.std.as_slice()))))
    }

    /// The job message for request `req` as job `job_id`.
    fn job(&self, req: usize, job_id: u64) -> (InHeader, Vec<u64>) {
        job_message(self.proposal, req, (job_id, self.version), self.params.len(), self.normalize)
    }

    /// Record request `r` as a failed evaluation.
    fn fail(&mut self, r: usize) {
        self.results[r] = Some(EvalResult::failed());
        self.remaining -= 1;
    }
}

impl Farm {
    /// The version workers know the policy of a round by (θ and its normalisation): a new one
    /// whenever the iteration, θ or the normalisation changes, so a worker never evaluates a
    /// round's jobs with an earlier round's policy. The rounds of an iteration usually share
    /// both; with `chain.merge-stats` the statistics move between them.
    fn policy_version(&mut self, iteration: u64, params: &[f64], norm: Option<&Normalizer>) -> u64 {
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<u64>>();
        let key = (iteration, bits(params), norm.map(|n| (bits(&n.mean), bits(&n.std))));
        if self.policy_key.as_ref() != Some(&key) {
            self.policy_key = Some(key);
            self.policy_version += 1;
        }
        self.policy_version
    }

    /// Evaluate every request of `proposal` on the farm; results come back in request order.
    /// Each pass hands out work (to local workers, then to remote hosts), gives up on hosts past
    /// their deadline, takes in what arrived, and puts what must be redone back at the front of
    /// the queue, in request order.
    pub fn evaluate(
        &mut self,
        proposal: &Proposal,
        params: &[f64],
        norm: Option<&Normalizer>,
    ) -> Result<Vec<EvalResult>, FarmError> {
        let version = self.policy_version(proposal.iteration, params, norm);
        let mut round = Round::new(proposal, params, norm, version, self.pool.options());
        self.pool.set_iteration(Some(proposal.iteration));
        self.attempts = vec![0; proposal.evals.len()];
        self.host_losses = vec![0; proposal.evals.len()];
        let mut last_check = Instant::now();
        let mut last_wait_note = Instant::now();
        while round.remaining > 0 {
            let ready = self.pool.ready_workers() + self.hosts.iter().map(|h| h.workers).sum::<usize>();
            let unreachable = self.send_local(&mut round, ready);
            let mut lost_hosts = self.send_remote(&mut round, ready);
            lost_hosts.extend(self.overdue_hosts(round.m));
            if ready == 0 && !round.queue.is_empty() && last_wait_note.elapsed() > Duration::from_secs(10) {
                tracing::warn!(
                    iteration = proposal.iteration,
                    waiting = round.queue.len(),
                    run_id = %self.pool.run_id(),
                    "no worker is ready; waiting for one to attach (python -m hdca_farm.worker --run RUN_DIR) or a host to join"
                );
                last_wait_note = Instant::now();
            }
            let mut again = Vec::new();
            for (si, why) in unreachable {
                again.extend(self.pool.replace_worker(si, Fault::Died(format!("unreachable: {why}")))?);
            }
            let mut attached_results = 0;
            again.extend(self.pool.pump(Duration::from_millis(100), &mut |job, r, attached| {
                let req = job.request;
                round.results[req] = Some(round.expect.check(proposal, &round.results, req, r)?);
                round.remaining -= 1;
                attached_results += u64::from(attached);
                Ok(())
            })?);
            self.attached_results += attached_results;
            // Remote arrivals (the pump woke for them, or timed out).
            let mut host_requeue: Vec<usize> = Vec::new();
            for (host, why) in lost_hosts {
                host_requeue.extend(self.drop_host(host, &why));
            }
            self.remote_arrivals(&mut round, &mut again, &mut host_requeue);
            again.extend(self.after_host_losses(&mut round, host_requeue));
            if let Some(p) = self.progress.as_mut() {
                p(proposal.evals.len() - round.remaining, proposal.evals.len());
            }
            if last_check.elapsed() > Duration::from_millis(100) {
                again.extend(self.pool.check_children(round.m)?);
                last_check = Instant::now();
            }
            self.requeue(&mut round, again);
        }
        Ok(round.results.into_iter().map(|r| r.expect("all filled")).collect())
    }

    /// Hand out work in request order: every worker keeps up to `depth` jobs queued so it never
    /// waits for the supervisor, except near the end of the queue, where a second queued job
    /// would leave another worker idle while this one still has work. Returns the workers that
    /// could not be reached (an attached one that just left), whose jobs went back to the queue.
    fn send_local(&mut self, round: &mut Round, ready: usize) -> Vec<(usize, String)> {
        let mut unreachable: Vec<(usize, String)> = Vec::new();
        for (si, slot) in self.pool.slots.iter_mut().enumerate().filter(|(_, s)| s.ready) {
            let depth = if round.queue.len() > ready { round.depth } else { 1 };
            let mut sent = false;
            if slot.in_flight.is_empty() && !round.queue.is_empty() {
                slot.last_progress = Instant::now();
            }
            while slot.in_flight.len() < depth
                && let Some(req) = round.queue.pop_front()
            {
                if slot.version != Some(round.version) {
                    if let Err(e) = send_words(&slot.publisher, round.policy_header, round.policy_words()) {
                        round.queue.push_front(req);
                        unreachable.push((si, e.to_string()));
                        break;
                    }
                    slot.version = Some(round.version);
                    self.policies_sent += 1;
                }
                let job_id = self.next_job;
                self.next_job += 1;
                let (h, words) = round.job(req, job_id);
                if let Err(e) = send_words(&slot.publisher, h, &words) {
                    round.queue.push_front(req);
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
        unreachable
    }

    /// Remote hosts: the same order, one batch per host, at most workers × REMOTE_DEPTH in
    /// flight, and never more than the host's share (by workers) of what is left, queued or in
    /// flight anywhere. The deep credits hide the network's round trip while the queue is long;
    /// near its end they would leave a backlog waiting on one host while the other workers, done,
    /// stand idle (1 local + 1 remote worker lost about a tenth of their env steps/s to that tail
    /// at 64 jobs an iteration). Returns the hosts that could not be reached.
    fn send_remote(&mut self, round: &mut Round, ready: usize) -> Vec<(HostId, String)> {
        let mut lost_hosts: Vec<(HostId, String)> = Vec::new();
        let Some(remote) = self.remote.as_mut() else { return lost_hosts };
        if self.hosts.is_empty() {
            return lost_hosts;
        }
        let left = round.queue.len()
            + self.pool.slots.iter().map(|s| s.in_flight.len()).sum::<usize>()
            + self.hosts.iter().map(|h| h.in_flight.len()).sum::<usize>();
        for host in &mut self.hosts {
            let share = (left * host.workers).div_ceil(ready.max(1));
            let credits = (host.workers * REMOTE_DEPTH).min(share).max(host.workers);
            // Refill in batches: one put (and one wake of the agent) per job would cost both
            // hosts CPU for every result. A host that still holds a job per worker and half its
            // credits has work queued past the next round trip.
            if host.in_flight.len() >= host.workers && host.in_flight.len() * 2 > credits {
                continue;
            }
            let mut batch: Vec<(InHeader, Vec<u64>)> = Vec::new();
            let mut placed = Vec::new();
            while host.in_flight.len() + placed.len() < credits
                && let Some(req) = round.queue.pop_front()
            {
                if host.version != Some(round.version) && batch.is_empty() {
                    batch.push((round.policy_header, round.policy_words().clone()));
                }
                let job_id = self.next_job;
                self.next_job += 1;
                batch.push(round.job(req, job_id));
                placed.push(InFlight { job: job_id, request: req });
            }
            if batch.is_empty() {
                continue;
            }
            match remote.send(host.id, &batch) {
                Ok(()) => {
                    if host.version != Some(round.version) {
                        host.version = Some(round.version);
                        self.policies_sent += 1;
                    }
                    self.jobs_sent += placed.len() as u64;
                    if host.in_flight.is_empty() {
                        host.last_progress = Instant::now(); // its deadline starts now
                    }
                    host.in_flight.extend(placed);
                }
                Err(why) => {
                    // Not sent: back to the front, in order; the host is given up on.
                    for j in placed.into_iter().rev() {
                        round.queue.push_front(j.request);
                    }
                    lost_hosts.push((host.id, format!("cannot be reached: {why}")));
                }
            }
        }
        lost_hosts
    }

    /// The hosts that hold jobs and answered none within the deadline of a job of `m` rollouts:
    /// they are given up on, as a hung local worker is (a link may be up, its token there,
    /// while nothing comes).
    fn overdue_hosts(&self, m: usize) -> Vec<(HostId, String)> {
        let deadline = remote_job_deadline(m);
        self.hosts
            .iter()
            .filter(|h| !h.in_flight.is_empty() && h.last_progress.elapsed() > deadline)
            .map(|h| {
                let why =
                    format!("no answer within the job deadline of {deadline:?}, holding {} jobs", h.in_flight.len());
                (h.id, why)
            })
            .collect()
    }

    /// The requests that lost hosts held: each goes back to the queue, unless it has now been
    /// on [`MAX_HOST_LOSSES`] lost hosts, when it is recorded as a failed evaluation.
    fn after_host_losses(&mut self, round: &mut Round, host_requeue: Vec<usize>) -> Vec<Held> {
        let mut again = Vec::new();
        for r in host_requeue {
            if round.results[r].is_some() {
                continue;
            }
            self.host_losses[r] += 1;
            if self.host_losses[r] >= MAX_HOST_LOSSES {
                tracing::error!(
                    request = r,
                    losses = self.host_losses[r],
                    "request was on {MAX_HOST_LOSSES} hosts that were lost; recorded as a failed evaluation"
                );
                round.fail(r);
                self.failed_evaluations += 1;
            } else {
                again.push(Held { request: r, was_running: false, job: 0 });
            }
        }
        again
    }

    /// Requeued requests go first, in request order (a result never depends on who ran it); one
    /// that was running when its worker failed counts an attempt, and one that took down
    /// [`MAX_ATTEMPTS`] workers is a failed evaluation (the documented rule: the optimizer never
    /// accepts it, and the run goes on).
    fn requeue(&mut self, round: &mut Round, mut again: Vec<Held>) {
        again.sort_unstable();
        for Held { request: r, was_running, .. } in again.into_iter().rev() {
            if round.results[r].is_some() {
                continue;
            }
            if was_running {
                self.attempts[r] += 1;
            }
            if self.attempts[r] >= MAX_ATTEMPTS {
                tracing::error!(
                    request = r,
                    attempts = self.attempts[r],
                    iteration = round.proposal.iteration,
                    "request failed on every worker that ran it; recorded as a failed evaluation"
                );
                round.fail(r);
                self.failed_evaluations += 1;
            } else {
                round.queue.push_front(r);
            }
        }
    }

    /// What remote hosts sent since the last look (the pump woke for it, or timed out): results
    /// are checked and placed by request index; failed and returned jobs go to `again`; the
    /// requests of a host lost go to `host_requeue`. A bad message (one that is not a valid
    /// answer to the job it names) is dropped and counted, and the job stays where it is: over a
    /// link that does not prove who sent it, anybody could have put it on the host's key, and
    /// the host's own answer may still come. A host that never gives one meets its deadline.
    fn remote_arrivals(&mut self, round: &mut Round, again: &mut Vec<Held>, host_requeue: &mut Vec<usize>) {
        let proposal = round.proposal;
        for event in self.remote.as_mut().map_or_else(Vec::new, |r| r.poll()) {
            match event {
                RemoteEvent::Messages { host, messages } => {
                    let Some(hi) = self.hosts.iter().position(|h| h.id == host) else {
                        self.stale_results += messages.len() as u64; // a session given up on
                        continue;
                    };
                    for (h, words) in messages {
                        let Some(pos) = self.hosts[hi].in_flight.iter().position(|j| j.job == h.job_id) else {
                            self.stale_results += 1; // answered already, or re-queued since
                            continue;
                        };
                        let req = self.hosts[hi].in_flight[pos].request;
                        let outcome = match h.kind {
                            _ if h.protocol != PROTOCOL_VERSION => Err(format!("protocol {}", h.protocol)),
                            MSG_RESULT => decode_result(&h, &words)
                                .map_err(|e| e.0)
                                .and_then(|r| {
                                    if h.iteration != proposal.iteration {
                                        Err(format!(
                                            "a result for iteration {} during {}",
                                            h.iteration, proposal.iteration
                                        ))
                                    } else {
                                        Ok(r)
                                    }
                                })
                                .map(Some),
                            MSG_ERROR => {
                                // Its worker failed running it (crashed, or the env raised).
                                tracing::warn!(host = %self.hosts[hi].name, request = req, "a remote job failed: {}", decode_text(h.n_rollouts, &words));
                                again.push(Held { request: req, was_running: true, job: h.job_id });
                                self.remote_requeued += 1;
                                Ok(None)
                            }
                            MSG_RETURNED => {
                                again.push(Held { request: req, was_running: false, job: h.job_id });
                                self.remote_requeued += 1;
                                Ok(None)
                            }
                            k => Err(format!("message kind {k}")),
                        };
                        let outcome = outcome.and_then(|r| match r {
                            Some(r) if r.returns.iter().any(|x| !x.is_finite()) => {
                                // As on a local worker: redone elsewhere, an attempt.
                                again.push(Held { request: req, was_running: true, job: h.job_id });
                                self.remote_requeued += 1;
                                Ok(())
                            }
                            Some(r) => {
                                round.results[req] = Some(round.expect.check(proposal, &round.results, req, r)?);
                                round.remaining -= 1;
                                self.remote_results += 1;
                                Ok(())
                            }
                            None => Ok(()),
                        });
                        match outcome {
                            Ok(()) => {
                                let host = &mut self.hosts[hi];
                                host.in_flight.remove(pos);
                                host.last_progress = Instant::now();
                            }
                            Err(why) => {
                                let name = self.hosts[hi].name.clone();
                                self.note_dropped(&name, &format!("for job {} (request {req}): {why}", h.job_id));
                            }
                        }
                    }
                }
                other => host_requeue.extend(self.host_event(other)),
            }
        }
    }

    /// A host joined or was lost; returns the requests a lost host held.
    pub(super) fn host_event(&mut self, event: RemoteEvent) -> Vec<usize> {
        match event {
            RemoteEvent::Joined { host, name, workers } => {
                tracing::info!(host = %name, workers, "remote host joined");
                self.hosts.push(RemoteHost {
                    id: host,
                    name,
                    workers,
                    version: None,
                    in_flight: Vec::new(),
                    last_progress: Instant::now(),
                });
                vec![]
            }
            RemoteEvent::Lost { host, why } => self.drop_host(host, &why),
            RemoteEvent::Messages { messages, .. } => {
                // Between iterations nothing is in flight: whatever came is stale.
                self.stale_results += messages.len() as u64;
                vec![]
            }
        }
    }

    /// Forget host session `host` (lost, unreachable, or past its deadline) and return the
    /// requests it held. The link forgets it too: it leaves the roster the head's heartbeat
    /// carries, so an agent still there learns it was dropped and joins again.
    fn drop_host(&mut self, host: HostId, why: &str) -> Vec<usize> {
        if let Some(r) = self.remote.as_mut() {
            r.forget(host);
        }
        let Some(hi) = self.hosts.iter().position(|h| h.id == host) else { return vec![] };
        let h = self.hosts.remove(hi);
        self.hosts_lost += 1;
        self.remote_requeued += h.in_flight.len() as u64;
        tracing::warn!(host = %h.name, jobs = h.in_flight.len(), "remote host lost ({why}); re-queueing its jobs");
        h.in_flight.into_iter().map(|j| j.request).collect()
    }

    /// Count a bad message from remote host `name`, with a warning at most once per 10 s.
    fn note_dropped(&mut self, name: &str, why: &str) {
        self.remote_dropped += 1;
        self.remote_dropped_note.0 += 1;
        if self.remote_dropped_note.1.is_none_or(|t| t.elapsed() >= Duration::from_secs(10)) {
            tracing::warn!(
                host = %name,
                dropped = self.remote_dropped_note.0,
                total = self.remote_dropped,
                "dropped a bad message on a remote host's keys ({why}); the host keeps its jobs and its place"
            );
            self.remote_dropped_note = (0, Some(Instant::now()));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn observation_statistics_out_of_bounds_are_refused_by_name() {
        let ok = |count, mean: f64, m2: f64| RunningStats { count, mean: vec![0.5, mean], m2: vec![1.0, m2] };
        assert_eq!(check_obs_stats(&ok(30, -2.0, 4.0), &[10, 20]), Ok(()));
        assert_eq!(check_obs_stats(&ok(30, Runner::OBS_LIMIT, 0.0), &[30]), Ok(()));
        let refused = |s: RunningStats, steps: &[u64], want: &str| {
            let why = check_obs_stats(&s, steps).expect_err(want);
            assert!(why.contains(want), "{why} (wanted {want:?})");
        };
        refused(ok(30, f64::NAN, 4.0), &[30], "mean[1] = NaN");
        refused(ok(30, 1e308, 4.0), &[30], "mean[1] = 1e308");
        refused(ok(30, 0.0, f64::INFINITY), &[30], "m2[1] = inf");
        refused(ok(30, 0.0, -1.0), &[30], "m2[1] = -1e0");
        refused(ok(30, 0.0, 1e300), &[30], "m2[1] = 1e300");
        refused(ok(31, 0.0, 1.0), &[10, 20], "of 31 observations for rollouts of 10+20 steps");
        refused(ok(0, 0.0, 1.0), &[u64::MAX, 1], "rollouts of");
    }
}
