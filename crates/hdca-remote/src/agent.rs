//! A host agent: a Zenoh client that serves one head with a local worker pool. It forks and
//! supervises its workers exactly as the head does (the same [`LocalPool`]: pdeathsig, liveness,
//! hang deadlines, respawns), and relays between the head's batches and its workers.

use std::collections::{HashMap, HashSet, VecDeque};
use std::path::PathBuf;
use std::sync::mpsc::channel;
use std::time::{Duration, Instant};

use hdca_farm::pool::Waker;
use hdca_farm::{FarmOptions, Held, LocalPool};
use hdca_proto::frames::{decode_batch, encode_batch};
use hdca_proto::*;
use hdca_tasks::{TaskId, TaskRef};
use zenoh::Wait;
use zenoh::qos::CongestionControl;
use zenoh::sample::SampleKind;

use crate::RemoteError;
use crate::head::{Answer, Description, Hello};
use crate::link::{LEASE, Security, config, key};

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
    let task: TaskId = desc.task.parse()?;
    let arch = hdca_farm::worker::parse_arch(&desc.arch)
        .map_err(|e| RemoteError::Protocol(format!("the head's policy shape: {e}")))?;
    let spec = task.load(&hdca_tasks::models_dir())?.policy_spec(arch);
    let reference = crate::reference::reference_hash(task, &spec)?;
    if reference != desc.reference {
        return Err(RemoteError::Refused(format!(
            "this host's simulator gives different bits for the reference rollout (hash {reference:#018x}, the head's {:#018x}): \
             another CPU, libc or MuJoCo build would change the results; the head would refuse this host",
            desc.reference
        )));
    }
    // With TLS the default name is the certificate folder's (scripts/certs names it after the
    // host): a head that allows hosts by name lets each use only keys with its own name in them.
    let name = opts.name.clone().unwrap_or_else(|| match opts.security.tls_dir.as_ref().and_then(|d| d.file_name()) {
        Some(dir) => dir.to_string_lossy().into_owned(),
        None => format!("{}-{}", hostname(), std::process::id()),
    });
    if !crate::link::valid_name(&name) {
        return Err(RemoteError::Setting(format!(
            "host name {name:?}: letters, digits, '.', '_' and '-' only (--name)"
        )));
    }
    let pool_opts = FarmOptions {
        normalize: desc.normalize,
        depth: desc.depth,
        external: opts.external,
        ..FarmOptions::new(TaskRef::Native(task), spec, opts.workers, opts.exe.clone())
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
        task: task.to_string(),
        reference,
    };
    let mut stale: HashSet<u64> = HashSet::new();
    let mut served = Served::default();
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
                tracing::info!(results = served.results, from_attached_workers = served.attached, "served the run");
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

/// Results this agent sent to its head, and how many of them attached workers made.
#[derive(Default)]
struct Served {
    results: u64,
    attached: u64,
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
    let sid = hello.session;
    let me = format!("hosts/{}/{sid}", hello.name);
    let _token = session
        .liveliness()
        .declare_token(key(run, &me))
        .wait()
        .map_err(RemoteError::zenoh("declare this host's token"))?;
    let (tx, rx) = channel();
    let (tx2, w2) = (tx.clone(), waker.clone());
    let _inbox = session
        .declare_subscriber(key(run, &format!("{me}/in")))
        .callback(move |s| {
            let _ = tx2.send(Inbound::Batch(s.payload().to_bytes().into_owned()));
            w2.wake();
        })
        .wait()
        .map_err(RemoteError::zenoh("subscribe to this host's inbox"))?;
    let (tx3, w3) = (tx, waker.clone());
    let _head = session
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
    // When a beat last came, and when one last listed this session (the head's roster).
    let beat = std::sync::Arc::new(std::sync::Mutex::new((Instant::now(), Instant::now())));
    let heard = beat.clone();
    let _beat = session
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
    let replies = session
        .get(key(run, "join"))
        .payload(serde_json::to_string(hello).expect("plain data"))
        .timeout(Duration::from_secs(10))
        .wait()
        .map_err(RemoteError::zenoh("join"))?;
    let Some(answer) = replies
        .recv()
        .ok()
        .and_then(|r| r.result().ok().map(|s| s.payload().to_bytes().into_owned()))
        .and_then(|b| serde_json::from_slice::<Answer>(&b).ok())
    else {
        return Ok(Ended::LinkLost("it did not answer the join"));
    };
    if !answer.accepted {
        return Err(RemoteError::Refused(format!("refused by the head: {}", answer.why)));
    }
    tracing::info!(host = %hello.name, session = sid, run = %run, workers = hello.workers, task = %hello.task, "joined the head");
    // Admitted now: beats from before the answer did not list this session yet.
    beat.lock().expect("not poisoned").1 = Instant::now();

    let mut policy: Option<(InHeader, Vec<u64>)> = None;
    let mut queue: VecDeque<(InHeader, Vec<u64>)> = VecDeque::new();
    let mut held: HashMap<u64, InHeader> = HashMap::new();
    let mut last_check = Instant::now();
    let ended = loop {
        let mut ended = None;
        for msg in rx.try_iter() {
            let Inbound::Batch(bytes) = msg else {
                ended = Some(Ended::LinkLost("its liveliness token went"));
                break;
            };
            for (h, words) in decode_batch::<InHeader>(&bytes)? {
                match h.kind {
                    MSG_POLICY => policy = Some((h, words)),
                    MSG_JOB => {
                        held.insert(h.job_id, h);
                        queue.push_back((h, words));
                    }
                    MSG_SHUTDOWN => {
                        tracing::info!("the head ended the run");
                        return Ok(Ended::Shutdown);
                    }
                    MSG_REFUSE => {
                        return Err(RemoteError::Refused(format!(
                            "retired by the head: {}",
                            decode_text(h.n_seeds, &words)
                        )));
                    }
                    k => return Err(RemoteError::Protocol(format!("the head sent message kind {k}"))),
                }
            }
        }
        if let Some(e) = ended {
            break e;
        }
        let mut out: Vec<(OutHeader, Vec<u64>)> = Vec::new();
        let mut lost: Vec<Held> = Vec::new();
        while let Some((h, words)) = queue.front() {
            let Some((ph, pw)) = policy.as_ref().filter(|(p, _)| p.version == h.version) else {
                return Err(RemoteError::Protocol(format!(
                    "the head sent job {} for policy version {} without that policy",
                    h.job_id, h.version
                )));
            };
            if !pool.submit(h, words, (ph, pw), &mut lost)? {
                break;
            }
            queue.pop_front();
        }
        let mut failed = pool.pump(Duration::from_millis(100), &mut |job, r, attached| {
            if stale.remove(&job.job) {
                return Ok(()); // a job of a session the head has given up on
            }
            let h = held
                .remove(&job.job)
                .ok_or_else(|| format!("a result for job {}, which this host does not hold", job.job))?;
            let stats = r.stats.as_ref().map(|(c, m, m2)| (*c, m.as_slice(), m2.as_slice()));
            let header = OutHeader {
                protocol: PROTOCOL_VERSION,
                kind: MSG_RESULT,
                n_rollouts: r.returns.len() as u32,
                job_id: job.job,
                iteration: h.iteration,
                version: h.version,
                obs_dim: r.stats.as_ref().map_or(0, |(_, m, _)| m.len() as u32),
                sim_warnings: r.sim_warnings.min(u32::MAX as u64) as u32,
                ..Default::default()
            };
            out.push((header, encode_result(&r.returns, &r.steps, stats)));
            served.results += 1;
            served.attached += u64::from(attached);
            Ok(())
        })?;
        if last_check.elapsed() > Duration::from_millis(100) {
            // A client whose only link (to the head) closed has lost the head, whether or not
            // the head's token deletion reached it: a link closes when the head's host dies,
            // or after the lease when it is cut off or frozen.
            let info = session.info();
            if info.routers_zid().wait().count() + info.peers_zid().wait().count() == 0 {
                break Ended::LinkLost("its link closed");
            }
            let (heard, listed) = *beat.lock().expect("not poisoned");
            if heard.elapsed() > LEASE {
                break Ended::LinkLost("no heartbeat within the lease");
            }
            if listed.elapsed() > LEASE {
                break Ended::LinkLost("the head no longer serves this session");
            }
            let m = held.values().next().map_or(0, |h| h.n_seeds as usize);
            failed.extend(pool.check_children(m)?);
            last_check = Instant::now();
        }
        failed.extend(lost);
        // What a failed worker held goes back to the head, which decides where it runs next
        // (attempts are counted there, for every host alike).
        for f in failed {
            if stale.remove(&f.job) {
                continue;
            }
            let Some(h) = held.remove(&f.job) else { continue };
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
        if !out.is_empty() {
            outbox.put(encode_batch(&out)).wait().map_err(RemoteError::zenoh("send results"))?;
        }
    };
    // The jobs this session's workers still hold are the head's to re-queue now; their results
    // are dropped when they come. Jobs not yet given to a worker are simply forgotten.
    stale.extend(held.keys().filter(|j| !queue.iter().any(|(q, _)| q.job_id == **j)));
    Ok(ended)
}

/// A Zenoh client session to the head, retried until `wait` has passed.
fn open_session(connect: &str, security: &Security, wait: Duration) -> Result<zenoh::Session, RemoteError> {
    let deadline = Instant::now() + wait;
    loop {
        match zenoh::open(config("client", None, Some(connect), security)?).wait() {
            Ok(s) => return Ok(s),
            Err(source) if Instant::now() > deadline => {
                return Err(RemoteError::Unreachable { connect: connect.to_string(), wait, source });
            }
            Err(_) => std::thread::sleep(Duration::from_millis(500)),
        }
    }
}

/// The run this agent serves: the one run answering at the endpoint, or the one named.
fn describe(
    session: &zenoh::Session,
    connect: &str,
    run: Option<&str>,
    wait: Duration,
) -> Result<Description, RemoteError> {
    let deadline = Instant::now() + wait;
    let run = run.unwrap_or("*");
    loop {
        let replies = session
            .get(key(run, "describe"))
            .timeout(Duration::from_secs(2))
            .wait()
            .map_err(RemoteError::zenoh("ask the head for its run"))?;
        let mut runs: Vec<Description> = Vec::new();
        while let Ok(reply) = replies.recv() {
            if let Ok(sample) = reply.result() {
                match serde_json::from_slice::<Description>(&sample.payload().to_bytes()) {
                    Ok(d) if d.format == "hdca-farm-remote" => runs.push(d),
                    _ => tracing::warn!(key = %sample.key_expr(), "a reply that is not a farm's run description"),
                }
            }
        }
        match runs.len() {
            1 => return Ok(runs.remove(0)),
            0 if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(300)),
            0 => {
                return Err(RemoteError::NoRun(format!(
                    "no run answers at {connect} (is `hdca-farm start --listen` running there?)"
                )));
            }
            n => {
                let ids: Vec<&str> = runs.iter().map(|d| d.run_id.as_str()).collect();
                return Err(RemoteError::NoRun(format!(
                    "{n} runs answer at {connect}: {}; pick one with --run",
                    ids.join(", ")
                )));
            }
        }
    }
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
