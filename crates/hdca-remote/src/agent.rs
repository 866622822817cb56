//! A host agent: a Zenoh client that serves one head with a local worker pool. It forks and
//! supervises its workers exactly as the head does (the same [`LocalPool`]: pdeathsig, liveness,
//! hang deadlines, respawns), and relays between the head's batches and its workers.

use std::collections::{BTreeMap, HashMap, HashSet, VecDeque};
use std::path::PathBuf;
use std::sync::mpsc::channel;
use std::time::{Duration, Instant};

use hdca_farm::pool::Waker;
use hdca_farm::{FarmOptions, Held, LocalPool};
use hdca_proto::frames::{decode_batch, encode_batches};
use hdca_proto::*;
use hdca_tasks::{TaskId, TaskOptions, TaskRef};
use zenoh::Wait;
use zenoh::qos::CongestionControl;
use zenoh::query::ConsolidationMode;
use zenoh::sample::SampleKind;

use crate::RemoteError;
use crate::head::{Answer, Description, Hello, MAX_DEPTH, MAX_HANDSHAKE_BYTES};
use crate::link::{BATCH_BYTES, LEASE, Security, config, key};

/// The most rollouts one job from the head may ask for (what a config may ask for): a job past
/// it is dropped here rather than given to a worker.
const MAX_JOB_ROLLOUTS: u32 = hdca_core::config::limits::MAX_ROLLOUTS as u32;

/// How to run an agent.
pub struct AgentOptions {
    /// The head's endpoint, e.g. `tcp/10.0.0.1:7447`.
    pub connect: String,
    /// Worker processes to fork here.
    pub workers: usize,
    /// Slots kept for Python workers that attach on this host on their own
    /// (`python -m hdca_farm.worker --run LOCAL_ID`, the id the agent logs).
    pub external: usize,
    /// This host's name in the head's log (default: the hostname and the agent's pid).
    pub name: Option<String>,
    /// TLS or not.
    pub security: Security,
    /// The run to serve, when the endpoint reaches more than one.
    pub run: Option<String>,
    /// How long to keep trying to reach the head at the start.
    pub wait: Duration,
    /// How long to keep trying to rejoin after the link to the head is lost, while the head's
    /// address answers without the run (its process is gone: the port refuses, or another run
    /// answers there).
    pub rejoin: Duration,
    /// How long to keep trying while the head's address does not answer at all (a cut cable, a
    /// partition, a frozen or powered-off head host): a network that heals within this is
    /// rejoined.
    pub unreachable: Duration,
    /// The executable workers are started from (normally this binary).
    pub exe: PathBuf,
}

enum Inbound {
    Batch(Vec<u8>),
    HeadGone,
}

/// Serve the head until it says stop or goes away. Errors name what went wrong (no head, a
/// refusal with the head's reason, a crash loop of local workers).
///
/// A lost link (the head's host died, or the network between cut it off past the lease) is not
/// the end at once: the agent tries to join the same run again, with a new session, its workers
/// and their models kept, for `opts.rejoin` while the head's address refuses and for
/// `opts.unreachable` while it does not answer at all. Results of the old session's jobs are dropped
/// when they come (the head re-queued those jobs when it lost the host).
pub fn run_agent(opts: AgentOptions) -> Result<(), RemoteError> {
    let session = open_session(&opts.connect, &opts.security, opts.wait)?;
    let desc = describe(&session, &opts.connect, opts.run.as_deref(), opts.wait)?;
    if desc.protocol != PROTOCOL_VERSION {
        return Err(RemoteError::Refused(format!(
            "the head speaks protocol {}, this agent {PROTOCOL_VERSION}: use the same build on every host",
            desc.protocol
        )));
    }
    let arch = hdca_farm::worker::parse_arch(&desc.arch)
        .map_err(|e| RemoteError::Protocol(format!("the head's policy shape: {e}")))?;
    let (task, spec, reference) = match desc.task.strip_prefix("gym:") {
        Some(env) => gym_task(env, &desc, arch)?,
        None => native_task(&desc, arch)?,
    };
    // A head that knows hosts by name (their users with --auth-file, their certificates with
    // --tls-allow) lets each use only keys with its own name in them. With a password the
    // default name is its user; with TLS the certificate folder's (scripts/certs names it after
    // the host).
    let user = crate::link::auth_user(&opts.security)?;
    if let (Some(user), Some(name)) = (&user, &opts.name)
        && user != name
    {
        return Err(RemoteError::Setting(format!(
            "--name {name}: with --auth-file a host's name is its user ({user}), the only name whose keys the head lets it use"
        )));
    }
    let name = opts.name.clone().or(user).unwrap_or_else(|| {
        match opts.security.tls_dir.as_ref().and_then(|d| d.file_name()) {
            Some(dir) => dir.to_string_lossy().into_owned(),
            None => format!("{}-{}", hostname(), std::process::id()),
        }
    });
    if !crate::link::valid_name(&name) {
        return Err(RemoteError::Setting(format!(
            "host name {name:?}: letters, digits, '.', '_' and '-' only (--name)"
        )));
    }
    let mut served = Served { num_params: spec.num_params(), obs_dim: spec.obs_dim, ..Served::default() };
    let pool_opts = FarmOptions {
        normalize: desc.normalize,
        depth: desc.depth,
        external: opts.external,
        ..FarmOptions::new(task.clone(), spec, opts.workers, opts.exe.clone())
    };
    let mut pool = LocalPool::start(pool_opts)?;
    if opts.external > 0 {
        tracing::info!(
            slots = opts.external,
            "Python workers can attach on this host: python -m hdca_farm.worker --run {}",
            pool.run_id()
        );
    }
    let waker = pool.waker()?;
    let hello = |session: u64| Hello {
        protocol: PROTOCOL_VERSION,
        session,
        name: name.clone(),
        // Slots for attaching workers count too: until one attaches, their jobs wait here for
        // a spawned worker, so the head's credits are never lost, only slower to come back.
        workers: opts.workers + opts.external,
        task: task.name(),
        reference,
    };
    let mut stale: HashSet<u64> = HashSet::new();
    let mut session = Some(session);
    loop {
        let s = match session.take() {
            Some(s) => s,
            None => match rejoin(&opts, &desc.run_id) {
                Ok(s) => s,
                Err(why) => {
                    tracing::warn!("{why}; stopping this host's workers");
                    return Ok(());
                }
            },
        };
        match serve(&s, &desc.run_id, &hello(session_id()), &mut pool, &waker, &mut stale, &mut served)? {
            Ended::Shutdown => {
                tracing::info!(
                    results = served.results,
                    from_attached_workers = served.attached,
                    dropped = served.dropped,
                    "served the run"
                );
                return Ok(());
            }
            Ended::LinkLost(why) => {
                tracing::warn!(
                    "the head is gone ({why}); trying to rejoin for {:?} ({:?} while its address does not answer)",
                    opts.rejoin,
                    opts.unreachable
                );
                let _ = s.close().wait();
            }
        }
    }
}

/// Results this agent sent to its head, how many of them attached workers made, and what it
/// dropped of what came on its inbox; with the policy's sizes, to check what comes.
#[derive(Default)]
struct Served {
    results: u64,
    attached: u64,
    num_params: usize,
    obs_dim: usize,
    /// Messages on this host's inbox that were dropped (they do not decode, are not the farm's,
    /// or would make a worker fail), and those since the last warning, with when it was written.
    dropped: u64,
    dropped_note: (u64, Option<Instant>),
}

impl Served {
    /// Count a dropped message, with a warning at most once per 10 s: anybody who reaches the
    /// head over plain TCP can put on a host's inbox, and what is not the head's must neither
    /// stop this host nor reach its workers (a worker refuses a malformed job by exiting).
    fn drop_message(&mut self, why: &str) {
        self.dropped += 1;
        self.dropped_note.0 += 1;
        if self.dropped_note.1.is_none_or(|t| t.elapsed() >= Duration::from_secs(10)) {
            tracing::warn!(
                dropped = self.dropped_note.0,
                total = self.dropped,
                "dropped a message on this host's inbox ({why})"
            );
            self.dropped_note = (0, Some(Instant::now()));
        }
    }

    /// What is wrong with a message from the head before any worker sees it, if anything.
    fn check(&self, h: &InHeader, words: &[u64]) -> Result<(), String> {
        if h.protocol != PROTOCOL_VERSION {
            return Err(format!("protocol {}", h.protocol));
        }
        match h.kind {
            MSG_POLICY => {
                decode_policy(h, words).map_err(|e| e.0)?;
                if h.n_params as usize != self.num_params || ![0, self.obs_dim].contains(&(h.obs_dim as usize)) {
                    return Err(format!(
                        "a policy of {} parameters and {} observations (the run's: {} and {})",
                        h.n_params, h.obs_dim, self.num_params, self.obs_dim
                    ));
                }
            }
            MSG_JOB => {
                if !(1..=MAX_JOB_ROLLOUTS).contains(&h.n_seeds) {
                    return Err(format!("job {} of {} rollouts (1 to {MAX_JOB_ROLLOUTS})", h.job_id, h.n_seeds));
                }
                decode_job(h, words, self.num_params).map_err(|e| e.0)?;
            }
            _ => {}
        }
        Ok(())
    }
}

/// How a session with the head ended (other than by an error).
enum Ended {
    /// The head ended the run.
    Shutdown,
    /// The link to the head is gone.
    LinkLost(&'static str),
}

/// A new session to the head of run `run`, or why there is none. The head's address is probed
/// first: a port that refuses (or a session on which the run does not answer) means the head's
/// process is gone, and the agent gives up after `opts.rejoin`; an address that does not answer
/// at all may be a network that heals, which is waited for up to `opts.unreachable`.
fn rejoin(opts: &AgentOptions, run: &str) -> Result<zenoh::Session, String> {
    let lost = Instant::now();
    let mut said = false;
    loop {
        let gone = match probe(&opts.connect) {
            Reach::Listening => {
                match open_session(&opts.connect, &opts.security, Duration::ZERO)
                    .and_then(|s| describe(&s, &opts.connect, Some(run), Duration::from_secs(1)).map(|_| s))
                {
                    Ok(s) => return Ok(s),
                    Err(e) => {
                        tracing::debug!("not rejoined yet: {e}");
                        true
                    }
                }
            }
            Reach::Refused => true,
            Reach::Unreachable(why) => {
                if !said {
                    tracing::warn!("the head's address does not answer ({why}); waiting for the network");
                    said = true;
                }
                false
            }
        };
        let (limit, what) = if gone {
            (opts.rejoin, "the head did not come back within")
        } else {
            (opts.unreachable, "the head's address did not answer within")
        };
        if lost.elapsed() >= limit {
            return Err(format!("{what} {limit:?}"));
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// What a TCP connect to the head's endpoint says.
enum Reach {
    /// Something listens there.
    Listening,
    /// The host answers, and nothing listens on the port: the head's process is gone.
    Refused,
    /// No answer (a timeout, no route, a name that does not resolve).
    Unreachable(String),
}

/// Probe the endpoint's `HOST:PORT` with a plain TCP connect (TLS endpoints listen on TCP too).
fn probe(connect: &str) -> Reach {
    use std::net::ToSocketAddrs;
    let addr = connect.split_once('/').map_or(connect, |(_, a)| a);
    let addr = addr.split(['#', '?']).next().unwrap_or(addr);
    let addrs = match addr.to_socket_addrs() {
        Ok(a) => a.collect::<Vec<_>>(),
        Err(e) => return Reach::Unreachable(format!("{addr}: {e}")),
    };
    let mut why = format!("{addr}: no address");
    for a in addrs {
        match std::net::TcpStream::connect_timeout(&a, Duration::from_millis(500)) {
            Ok(_) => return Reach::Listening,
            Err(e) if e.kind() == std::io::ErrorKind::ConnectionRefused => return Reach::Refused,
            Err(e) => why = format!("{a}: {e}"),
        }
    }
    Reach::Unreachable(why)
}

/// What a session declares on the head's run: this host's liveliness token, its inbox (batches
/// go to `rx`), a watch on the head's token, its heartbeat, and the outbox for results. They
/// live as long as the session: dropping them undeclares them.
struct Links {
    _token: zenoh::liveliness::LivelinessToken,
    _inbox: zenoh::pubsub::Subscriber<()>,
    _head: zenoh::pubsub::Subscriber<()>,
    _beat: zenoh::pubsub::Subscriber<()>,
    rx: std::sync::mpsc::Receiver<Inbound>,
    /// When a beat last came, and when one last listed this session (the head's roster).
    beat: std::sync::Arc<std::sync::Mutex<(Instant, Instant)>>,
    outbox: zenoh::pubsub::Publisher<'static>,
}

impl Links {
    fn declare(session: &zenoh::Session, run: &str, hello: &Hello, waker: &Waker) -> Result<Self, RemoteError> {
        let sid = hello.session;
        let me = format!("hosts/{}/{sid}", hello.name);
        let token = session
            .liveliness()
            .declare_token(key(run, &me))
            .wait()
            .map_err(RemoteError::zenoh("declare this host's token"))?;
        let (tx, rx) = channel();
        let (tx2, w2) = (tx.clone(), waker.clone());
        let inbox = session
            .declare_subscriber(key(run, &format!("{me}/in")))
            .callback(move |s| {
                let _ = tx2.send(Inbound::Batch(s.payload().to_bytes().into_owned()));
                w2.wake();
            })
            .wait()
            .map_err(RemoteError::zenoh("subscribe to this host's inbox"))?;
        let (tx3, w3) = (tx, waker.clone());
        let head = session
            .liveliness()
            .declare_subscriber(key(run, "head"))
            .callback(move |s| {
                if s.kind() == SampleKind::Delete {
                    let _ = tx3.send(Inbound::HeadGone);
                    w3.wake();
                }
            })
            .wait()
            .map_err(RemoteError::zenoh("watch the head"))?;
        let beat = std::sync::Arc::new(std::sync::Mutex::new((Instant::now(), Instant::now())));
        let heard = beat.clone();
        let beats = session
            .declare_subscriber(key(run, "beat"))
            .callback(move |s| {
                let listed = crate::link::roster_has(&s.payload().to_bytes(), sid);
                let mut b = heard.lock().expect("not poisoned");
                b.0 = Instant::now();
                if listed {
                    b.1 = b.0;
                }
            })
            .wait()
            .map_err(RemoteError::zenoh("listen to the head's heartbeat"))?;
        let outbox = session
            .declare_publisher(key(run, &format!("{me}/out")))
            .congestion_control(CongestionControl::Block)
            .express(true)
            .wait()
            .map_err(RemoteError::zenoh("open this host's outbox"))?;
        Ok(Links { _token: token, _inbox: inbox, _head: head, _beat: beats, rx, beat, outbox })
    }

    /// Why the session has ended, if it has: a client whose only link (to the head) closed has
    /// lost the head, whether or not the head's token deletion reached it (a link closes when
    /// the head's host dies, or after the lease when it is cut off or frozen); and so has one
    /// that hears no heartbeat, or none that lists it, within the lease.
    fn ended(&self, session: &zenoh::Session) -> Option<Ended> {
        let info = session.info();
        if info.routers_zid().wait().count() + info.peers_zid().wait().count() == 0 {
            return Some(Ended::LinkLost("its link closed"));
        }
        let (heard, listed) = *self.beat.lock().expect("not poisoned");
        if heard.elapsed() > LEASE {
            return Some(Ended::LinkLost("no heartbeat within the lease"));
        }
        if listed.elapsed() > LEASE {
            return Some(Ended::LinkLost("the head no longer serves this session"));
        }
        None
    }
}

/// Ask the head to admit this host: the first answer that is one (on the run's own key, small,
/// the farm's JSON), or None when nothing answered.
fn join(session: &zenoh::Session, run: &str, hello: &Hello) -> Result<Option<Answer>, RemoteError> {
    let join_key = key(run, "join");
    let replies = session
        .get(&join_key)
        .payload(serde_json::to_string(hello).expect("plain data"))
        .consolidation(ConsolidationMode::None)
        .timeout(Duration::from_secs(10))
        .wait()
        .map_err(RemoteError::zenoh("join"))?;
    Ok(std::iter::from_fn(|| replies.recv().ok()).find_map(|r| {
        let s = r.result().ok()?;
        let b = s.payload().to_bytes();
        (s.key_expr().as_str() == join_key && b.len() <= MAX_HANDSHAKE_BYTES)
            .then(|| serde_json::from_slice::<Answer>(&b).ok())
            .flatten()
    }))
}

/// The jobs of one session: the latest policy, the jobs waiting for a worker, and every job
/// this host holds (waiting or running), by id.
#[derive(Default)]
struct Relay {
    policy: Option<(InHeader, Vec<u64>)>,
    queue: VecDeque<(InHeader, Vec<u64>)>,
    held: HashMap<u64, InHeader>,
}

impl Relay {
    /// Take in one batch from the inbox. A message that is not a sound one is dropped and
    /// counted; `Some` when the head ended the run; an error when it retired this host.
    fn take(&mut self, bytes: &[u8], stale: &HashSet<u64>, served: &mut Served) -> Result<Option<Ended>, RemoteError> {
        let batch = match decode_batch::<InHeader>(bytes) {
            Ok(b) => b,
            Err(e) => {
                served.drop_message(&format!("a batch that does not decode: {}", e.0));
                return Ok(None);
            }
        };
        for (h, words) in batch {
            if let Err(why) = served.check(&h, &words) {
                served.drop_message(&why);
                continue;
            }
            match h.kind {
                MSG_POLICY => self.policy = Some((h, words)),
                MSG_JOB if self.held.contains_key(&h.job_id) || stale.contains(&h.job_id) => {
                    served.drop_message(&format!("a second job {}", h.job_id));
                }
                MSG_JOB if self.policy.as_ref().is_none_or(|(p, _)| p.version != h.version) => {
                    served.drop_message(&format!(
                        "job {} for policy version {}, which came before it",
                        h.job_id, h.version
                    ));
                }
                MSG_JOB => {
                    self.held.insert(h.job_id, h);
                    self.queue.push_back((h, words));
                }
                MSG_SHUTDOWN => {
                    tracing::info!("the head ended the run");
                    return Ok(Some(Ended::Shutdown));
                }
                MSG_REFUSE => {
                    let why = decode_text(h.n_seeds, &words);
                    return Err(RemoteError::Refused(format!("retired by the head: {why}")));
                }
                k => served.drop_message(&format!("message kind {k}")),
            }
        }
        Ok(None)
    }

    /// Give waiting jobs to the local workers while they have room. Each job's policy came
    /// before it, but a later one may have replaced it since (a new round's, or one put on the
    /// inbox by someone else): then the job is dropped, and the head re-queues it when this host
    /// misses its deadline.
    fn submit(&mut self, pool: &mut LocalPool, served: &mut Served, lost: &mut Vec<Held>) -> Result<(), RemoteError> {
        while let Some((h, words)) = self.queue.front() {
            let Some((ph, pw)) = self.policy.as_ref().filter(|(p, _)| p.version == h.version) else {
                let (h, _) = self.queue.pop_front().expect("looked at");
                self.held.remove(&h.job_id);
                served.drop_message(&format!("job {}: its policy version {} was replaced", h.job_id, h.version));
                continue;
            };
            if !pool.submit(h, words, (ph, pw), lost)? {
                break;
            }
            self.queue.pop_front();
        }
        Ok(())
    }

    /// The result message for a local worker's answer to `job`.
    fn result(&mut self, job: u64, r: &JobResult) -> Result<(OutHeader, Vec<u64>), String> {
        let h =
            self.held.remove(&job).ok_or_else(|| format!("a result for job {job}, which this host does not hold"))?;
        let stats = r.stats.as_ref().map(|(c, m, m2)| (*c, m.as_slice(), m2.as_slice()));
        let header = OutHeader {
            protocol: PROTOCOL_VERSION,
            kind: MSG_RESULT,
            n_rollouts: r.returns.len() as u32,
            job_id: job,
            iteration: h.iteration,
            version: h.version,
            obs_dim: r.stats.as_ref().map_or(0, |(_, m, _)| m.len() as u32),
            sim_warnings: r.sim_warnings.min(u32::MAX as u64) as u32,
            ..Default::default()
        };
        Ok((header, encode_result(&r.returns, &r.steps, stats)))
    }

    /// What failed workers held goes back to the head, which decides where it runs next
    /// (attempts are counted there, for every host alike): an error for a job that was running,
    /// a return for one that was only queued.
    fn returned(&mut self, failed: Vec<Held>, stale: &mut HashSet<u64>, out: &mut Vec<(OutHeader, Vec<u64>)>) {
        for f in failed {
            if stale.remove(&f.job) {
                continue;
            }
            let Some(h) = self.held.remove(&f.job) else { continue };
            let kind = if f.was_running { MSG_ERROR } else { MSG_RETURNED };
            let (len, words) = encode_text("the host's worker running it failed");
            let header = OutHeader {
                protocol: PROTOCOL_VERSION,
                kind,
                n_rollouts: if kind == MSG_ERROR { len } else { 0 },
                job_id: f.job,
                iteration: h.iteration,
                version: h.version,
                ..Default::default()
            };
            out.push((header, if kind == MSG_ERROR { words } else { vec![] }));
        }
    }
}

/// One session with the head: declare this host, join, then relay until the session ends.
fn serve(
    session: &zenoh::Session,
    run: &str,
    hello: &Hello,
    pool: &mut LocalPool,
    waker: &Waker,
    stale: &mut HashSet<u64>,
    served: &mut Served,
) -> Result<Ended, RemoteError> {
    let links = Links::declare(session, run, hello, waker)?;
    let Some(answer) = join(session, run, hello)? else {
        return Ok(Ended::LinkLost("it did not answer the join"));
    };
    if !answer.accepted {
        return Err(RemoteError::Refused(format!("refused by the head: {}", answer.why)));
    }
    tracing::info!(host = %hello.name, session = hello.session, run = %run, workers = hello.workers, task = %hello.task, "joined the head");
    // Admitted now: beats from before the answer did not list this session yet.
    links.beat.lock().expect("not poisoned").1 = Instant::now();

    let mut relay = Relay::default();
    let mut last_check = Instant::now();
    let ended = 'session: loop {
        for msg in links.rx.try_iter() {
            let Inbound::Batch(bytes) = msg else {
                break 'session Ended::LinkLost("its liveliness token went");
            };
            if let Some(ended) = relay.take(&bytes, stale, served)? {
                return Ok(ended);
            }
        }
        let mut lost: Vec<Held> = Vec::new();
        relay.submit(pool, served, &mut lost)?;
        let mut out: Vec<(OutHeader, Vec<u64>)> = Vec::new();
        let mut failed = pool.pump(Duration::from_millis(100), &mut |job, r, attached| {
            if stale.remove(&job.job) {
                return Ok(()); // a job of a session the head has given up on
            }
            out.push(relay.result(job.job, &r)?);
            served.results += 1;
            served.attached += u64::from(attached);
            Ok(())
        })?;
        if last_check.elapsed() > Duration::from_millis(100) {
            if let Some(ended) = links.ended(session) {
                // What came before the link closed still counts: the head's shutdown is the last
                // thing it sends before it exits, and may have arrived during the pump above.
                for msg in links.rx.try_iter() {
                    if let Inbound::Batch(bytes) = msg
                        && let Some(shutdown) = relay.take(&bytes, stale, served)?
                    {
                        return Ok(shutdown);
                    }
                }
                break ended;
            }
            let m = relay.held.values().next().map_or(0, |h| h.n_seeds as usize);
            failed.extend(pool.check_children(m)?);
            last_check = Instant::now();
        }
        failed.extend(lost);
        relay.returned(failed, stale, &mut out);
        // In batches the head's link accepts (crate::link::max_inbound_bytes).
        for batch in encode_batches(&out, BATCH_BYTES) {
            links.outbox.put(batch).wait().map_err(RemoteError::zenoh("send results"))?;
        }
    };
    // The jobs this session's workers still hold are the head's to re-queue now; their results
    // are dropped when they come. Jobs not yet given to a worker are simply forgotten.
    stale.extend(relay.held.keys().filter(|j| !relay.queue.iter().any(|(q, _)| q.job_id == **j)));
    Ok(ended)
}

/// A Zenoh client session to the head, retried until `wait` has passed.
fn open_session(connect: &str, security: &Security, wait: Duration) -> Result<zenoh::Session, RemoteError> {
    let deadline = Instant::now() + wait;
    loop {
        match zenoh::open(config("client", None, Some(connect), security, None)?).wait() {
            Ok(s) => return Ok(s),
            Err(source) if Instant::now() > deadline => {
                return Err(RemoteError::Unreachable { connect: connect.to_string(), wait, source });
            }
            Err(_) => std::thread::sleep(Duration::from_millis(500)),
        }
    }
}

/// The run this agent serves: the one run answering at the endpoint, or the one named. Every
/// reply is read (none merged into another), and only a description of the farm's on its run's
/// own key counts. More than one run answering, with none named, is an error naming them all:
/// an agent joins only the run it was pointed at, never whichever answered first. Two different
/// descriptions of one run are an error too.
fn describe(
    session: &zenoh::Session,
    connect: &str,
    run: Option<&str>,
    wait: Duration,
) -> Result<Description, RemoteError> {
    let deadline = Instant::now() + wait;
    loop {
        let replies = session
            .get(key(run.unwrap_or("*"), "describe"))
            .consolidation(ConsolidationMode::None)
            .timeout(Duration::from_secs(2))
            .wait()
            .map_err(RemoteError::zenoh("ask the head for its run"))?;
        let mut runs: BTreeMap<String, Vec<Description>> = BTreeMap::new();
        while let Ok(reply) = replies.recv() {
            let Ok(sample) = reply.result() else { continue };
            match read_description(sample.key_expr().as_str(), &sample.payload().to_bytes()) {
                Ok(d) if run.is_none_or(|r| r == d.run_id) => {
                    let same = runs.entry(d.run_id.clone()).or_default();
                    if !same.contains(&d) {
                        same.push(d);
                    }
                }
                Ok(d) => {
                    tracing::warn!(key = %sample.key_expr(), "a description of run {}, not of the one asked for", d.run_id)
                }
                Err(why) => {
                    tracing::warn!(key = %sample.key_expr(), "a reply that is not a farm's run description: {why}")
                }
            }
        }
        match runs.len() {
            1 => {
                let (id, mut descriptions) = runs.pop_first().expect("one");
                if descriptions.len() > 1 {
                    return Err(RemoteError::NoRun(format!(
                        "{} different descriptions of run {id} answer at {connect} (something else answers in its name); \
                         not joining",
                        descriptions.len()
                    )));
                }
                return Ok(descriptions.remove(0));
            }
            0 if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(300)),
            0 => {
                return Err(RemoteError::NoRun(match run {
                    Some(r) => format!(
                        "run {r} does not answer at {connect} (is its `hdca-farm start --listen` running there?)"
                    ),
                    None => format!("no run answers at {connect} (is `hdca-farm start --listen` running there?)"),
                }));
            }
            n => {
                let ids: Vec<&str> = runs.keys().map(String::as_str).collect();
                return Err(RemoteError::NoRun(format!(
                    "{n} runs answer at {connect}: {}; this agent joins only the run it is pointed at: pick one with --run",
                    ids.join(", ")
                )));
            }
        }
    }
}

/// The head's native task as this host builds it: its [task] arguments and this host's model
/// and simulator, which must give the head's reference bits. Returns the task, the policy shape
/// and the reference hash.
fn native_task(
    desc: &Description,
    arch: hdca_policy::Architecture,
) -> Result<(TaskRef, hdca_policy::PolicySpec, u64), RemoteError> {
    let task: TaskId = desc.task.parse()?;
    let options = task_options(task, &desc.task_options)?;
    let spec = task.load_with(&hdca_tasks::models_dir(), &options)?.policy_spec(arch);
    let reference = crate::reference::reference_hash(&options, &spec)?;
    if reference != desc.reference {
        let model = match options.changed().any(|(k, _)| k == "xml_file") {
            true => format!("the model file {} differs from the head's, or ", options.xml_file()),
            false => String::new(),
        };
        return Err(RemoteError::Refused(format!(
            "this host's simulator gives different bits for the reference rollout (hash {reference:#018x}, the head's {:#018x}): \
             {model}another CPU, libc or MuJoCo build would change the results; the head would refuse this host",
            desc.reference
        )));
    }
    Ok((TaskRef::native_with(options)?, spec, reference))
}

/// The head's `gym:` task on this host: this host's Python must make `env` (a Gymnasium id, or a
/// user's `module:Class` importable here), describe it as the head's probe did and give the
/// head's reference bits. Its workers are then Python ones, spawned here.
fn gym_task(
    env: &str,
    desc: &Description,
    arch: hdca_policy::Architecture,
) -> Result<(TaskRef, hdca_policy::PolicySpec, u64), RemoteError> {
    let theirs = desc
        .gym
        .as_ref()
        .ok_or_else(|| RemoteError::Protocol(format!("the head describes gym:{env} without its sizes")))?
        .task(env);
    let python = hdca_tasks::python_exe();
    let mine = hdca_tasks::GymTask::probe(env).map_err(|e| {
        RemoteError::Refused(format!(
            "the head's task gym:{env} cannot be made on this host ({}): {e}; install the environment (for module:Class, \
             its module on this host's PYTHONPATH) or set HDCA_FARM_PYTHON",
            python.display()
        ))
    })?;
    if mine != theirs {
        return Err(RemoteError::Refused(format!(
            "gym:{env} on this host is not the head's: here observations {}, actions {} in [{:?}, {:?}], {} steps; the head's \
             {}, {} in [{:?}, {:?}], {} steps",
            mine.obs_dim,
            mine.act_dim,
            mine.act_low,
            mine.act_high,
            mine.max_steps,
            theirs.obs_dim,
            theirs.act_dim,
            theirs.act_low,
            theirs.act_high,
            theirs.max_steps
        )));
    }
    let spec = theirs.policy_spec(arch);
    let reference = theirs.reference_hash(arch)?;
    if reference != desc.reference {
        return Err(RemoteError::Refused(format!(
            "this host's Python gives different bits for gym:{env}'s reference rollout (hash {reference:#018x}, the head's \
             {:#018x}): another Gymnasium, NumPy or environment code would change the results; the head would refuse this host",
            desc.reference
        )));
    }
    Ok((TaskRef::Gym(theirs), spec, reference))
}

/// The head's [task] arguments as this host reads them: the same keys and values, and a model
/// file (`xml_file`) at the same path, which must be here.
fn task_options(task: TaskId, doc: &serde_json::Value) -> Result<TaskOptions, RemoteError> {
    let options = match doc {
        serde_json::Value::Null => TaskOptions::defaults(task),
        doc => TaskOptions::from_json(task, doc)
            .map_err(|e| RemoteError::Protocol(format!("the head's [task] arguments: {e}")))?,
    };
    if options.changed().any(|(k, _)| k == "xml_file") {
        let path = hdca_tasks::model_path(options.xml_file(), &hdca_tasks::models_dir());
        if !path.is_file() {
            return Err(RemoteError::Setting(format!(
                "the head's [task] xml_file {} is not on this host: an agent reads the model at the head's path (copy it there)",
                path.display()
            )));
        }
    }
    Ok(options)
}

/// A run's description from a reply on key `k`, or what is wrong with it: small, the farm's
/// JSON, a run id that is one key chunk, on that run's own `describe` key, with a depth in
/// bounds.
fn read_description(k: &str, bytes: &[u8]) -> Result<Description, String> {
    if bytes.len() > MAX_HANDSHAKE_BYTES {
        return Err(format!("{} bytes (at most {MAX_HANDSHAKE_BYTES})", bytes.len()));
    }
    let d: Description = serde_json::from_slice(bytes).map_err(|e| e.to_string())?;
    if d.format != "hdca-farm-remote" {
        return Err(format!("format {:?}", d.format));
    }
    if !crate::link::valid_name(&d.run_id) {
        return Err(format!("run id {:?} (letters, digits, '.', '_' and '-')", d.run_id));
    }
    if k != key(&d.run_id, "describe") {
        return Err(format!("run {} described on another run's key", d.run_id));
    }
    if !(1..=MAX_DEPTH).contains(&d.depth) {
        return Err(format!("a depth of {} (1 to {MAX_DEPTH})", d.depth));
    }
    Ok(d)
}

fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname").map(|h| h.trim().to_string()).unwrap_or_else(|_| "host".into())
}

/// A session id no other session of the run has (time and pid mixed).
fn session_id() -> u64 {
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64);
    let mut x = nanos ^ ((std::process::id() as u64) << 40);
    // splitmix64's finaliser: nearby times and pids give unrelated ids.
    x = (x ^ (x >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    (x ^ (x >> 31)) >> 1 // kept below 2^63: it travels through JSON
}

#[cfg(test)]
mod tests {
    use super::*;

    fn description(run: &str, depth: usize) -> Vec<u8> {
        let d = Description {
            format: "hdca-farm-remote".into(),
            protocol: PROTOCOL_VERSION,
            run_id: run.into(),
            task: "Swimmer".into(),
            arch: "linear".into(),
            normalize: true,
            depth,
            reference: 7,
            task_options: serde_json::Value::Null,
            gym: None,
        };
        serde_json::to_vec(&d).unwrap()
    }

    #[test]
    fn a_description_counts_only_on_its_runs_key_and_in_bounds() {
        assert_eq!(read_description("hdca/ab12/describe", &description("ab12", 2)).unwrap().run_id, "ab12");
        for (k, bytes, says) in [
            ("hdca/other/describe", description("ab12", 2), "another run's key"),
            ("hdca/*/describe", description("*", 2), "run id"),
            ("hdca/ab12/describe", description("ab12", 0), "depth of 0"),
            ("hdca/ab12/describe", description("ab12", MAX_DEPTH + 1), "depth"),
            ("hdca/ab12/describe", vec![b' '; MAX_HANDSHAKE_BYTES + 1], "at most"),
            ("hdca/ab12/describe", b"{}".to_vec(), "missing field"),
        ] {
            let err = read_description(k, &bytes).unwrap_err();
            assert!(err.contains(says), "{k}: {err}");
        }
    }

    #[test]
    fn what_would_make_a_worker_fail_is_stopped_at_the_agent() {
        let served = Served { num_params: 4, obs_dim: 2, ..Served::default() };
        let base = InHeader { protocol: PROTOCOL_VERSION, ..Default::default() };
        let policy = InHeader { kind: MSG_POLICY, n_params: 4, obs_dim: 2, ..base };
        assert!(served.check(&policy, &[0; 8]).is_ok());
        assert!(served.check(&InHeader { obs_dim: 0, ..policy }, &[0; 4]).is_ok());
        assert!(
            served
                .check(&InHeader { n_params: 3, obs_dim: 0, ..policy }, &[0; 3])
                .unwrap_err()
                .contains("3 parameters")
        );
        assert!(served.check(&policy, &[0; 7]).is_err(), "words that do not add up");
        let job = InHeader { kind: MSG_JOB, n_block: 1, n_seeds: 1, ..base };
        assert!(served.check(&job, &[3, 0, 9]).is_ok());
        assert!(served.check(&job, &[4, 0, 9]).unwrap_err().contains("coordinate 4"));
        assert!(served.check(&InHeader { n_seeds: 0, n_block: 0, ..job }, &[]).unwrap_err().contains("0 rollouts"));
        let many = InHeader { n_seeds: MAX_JOB_ROLLOUTS + 1, n_block: 0, ..job };
        assert!(served.check(&many, &[]).unwrap_err().contains("rollouts"));
        assert!(served.check(&InHeader { protocol: 99, ..job }, &[3, 0, 9]).unwrap_err().contains("protocol 99"));
    }
}
