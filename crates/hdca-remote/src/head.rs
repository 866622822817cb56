//! The head's side: a Zenoh peer listening for host agents, answering their describe and join
//! queries, watching their liveliness, and carrying batches to and from them for the
//! dispatcher ([`hdca_farm::Remote`]).

use std::collections::{HashMap, HashSet};
use std::sync::mpsc::{Receiver, Sender, channel};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use hdca_farm::pool::Waker;
use hdca_farm::{HostId, Remote, RemoteEvent, SendError};
use hdca_policy::PolicySpec;
use hdca_proto::frames::{decode_batch, encode_batch};
use hdca_proto::*;
use hdca_tasks::TaskRef;
use serde::{Deserialize, Serialize};
use zenoh::Wait;
use zenoh::qos::CongestionControl;
use zenoh::sample::SampleKind;

use crate::RemoteError;
use crate::link::{BEAT, Security, config, key};

/// The most workers one host may declare in its hello (the agent's own limit, hdca-run's
/// `MAX_WORKER_SLOTS`): a host's credits are its workers times the remote depth, so an
/// unbounded count would let one hello claim every job of a run, or overflow the sums.
pub const MAX_HOST_WORKERS: usize = 256;

/// The most host sessions the head serves (or waits for the token of) at once: every hello
/// admitted costs a publisher, so an endless stream of hellos is refused past this.
pub const MAX_HOSTS: usize = 1024;

/// The largest hello or run description read, in bytes (the farm's own are a few hundred):
/// checked before any JSON is parsed.
pub const MAX_HANDSHAKE_BYTES: usize = 4096;

/// The largest queue depth a run's description may ask of an agent's workers.
pub const MAX_DEPTH: usize = 64;

/// How long an admitted hello waits for its host's liveliness token before it is forgotten.
const PENDING: Duration = Duration::from_secs(10);

/// How often, at most, the head warns about dropped messages (a flood is one line per interval).
const NOTE_EVERY: Duration = Duration::from_secs(10);

/// What the head serves.
pub struct HeadOptions {
    /// The run's id: its key space on Zenoh (the local pool's namespace id).
    pub run_id: String,
    /// The endpoint to listen on, e.g. `tcp/0.0.0.0:7447`.
    pub listen: String,
    /// TLS or not.
    pub security: Security,
    /// The run's task (native tasks only: a host must be able to compute the reference rollout).
    pub task: TaskRef,
    /// The policy shape.
    pub spec: PolicySpec,
    /// Whether results carry observation statistics.
    pub normalize: bool,
    /// Jobs queued per remote worker.
    pub depth: usize,
    /// Wakes the head's dispatcher when something arrives.
    pub waker: Waker,
}

/// The run as an agent reads it (`describe`).
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub(crate) struct Description {
    pub(crate) format: String,
    pub(crate) protocol: u32,
    pub(crate) run_id: String,
    pub(crate) task: String,
    pub(crate) arch: String,
    pub(crate) normalize: bool,
    pub(crate) depth: usize,
    pub(crate) reference: u64,
    /// The task's changed arguments ([`hdca_tasks::TaskOptions::changed_json`]); none from a
    /// head built before remote hosts took them.
    #[serde(default)]
    pub(crate) task_options: serde_json::Value,
    /// A Python-only (`gym:`) task as the head's probe described it; none for a native task.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub(crate) gym: Option<GymWire>,
}

/// A [`hdca_tasks::GymTask`] on the wire: JSON has no infinity, so an unbounded action end is
/// `null`.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub(crate) struct GymWire {
    pub(crate) obs_dim: usize,
    pub(crate) act_dim: usize,
    pub(crate) act_low: Vec<Option<f64>>,
    pub(crate) act_high: Vec<Option<f64>>,
    pub(crate) max_steps: u32,
    pub(crate) threshold: Option<f64>,
}

impl GymWire {
    pub(crate) fn of(g: &hdca_tasks::GymTask) -> GymWire {
        let wire = |v: &[f64]| v.iter().map(|&x| x.is_finite().then_some(x)).collect();
        GymWire {
            obs_dim: g.obs_dim,
            act_dim: g.act_dim,
            act_low: wire(&g.act_low),
            act_high: wire(&g.act_high),
            max_steps: g.max_steps,
            threshold: g.threshold,
        }
    }

    pub(crate) fn task(&self, env: &str) -> hdca_tasks::GymTask {
        let ends = |v: &[Option<f64>], inf: f64| v.iter().map(|x| x.unwrap_or(inf)).collect();
        hdca_tasks::GymTask {
            env: env.to_string(),
            obs_dim: self.obs_dim,
            act_dim: self.act_dim,
            act_low: ends(&self.act_low, f64::NEG_INFINITY),
            act_high: ends(&self.act_high, f64::INFINITY),
            max_steps: self.max_steps,
            threshold: self.threshold,
        }
    }
}

/// An agent's hello (`join`).
#[derive(Serialize, Deserialize, Debug, Clone)]
pub(crate) struct Hello {
    pub(crate) protocol: u32,
    pub(crate) session: u64,
    pub(crate) name: String,
    pub(crate) workers: usize,
    pub(crate) task: String,
    pub(crate) reference: u64,
}

/// The head's answer to a hello.
#[derive(Serialize, Deserialize, Debug, Clone)]
pub(crate) struct Answer {
    pub(crate) accepted: bool,
    pub(crate) why: String,
}

struct Host {
    name: String,
    /// Shared so that a put (which may block on a congested link) runs outside the lock.
    inbox: Arc<zenoh::pubsub::Publisher<'static>>,
}

/// A hello the head accepted whose host's liveliness token (`hosts/<name>/<session>`) it has
/// not seen yet: a host counts only once its token is there, and under access control a host
/// can declare tokens only under its own name, so a hello in another host's name never joins.
struct Pending {
    host: Host,
    workers: usize,
    since: Instant,
}

struct Shared {
    hosts: HashMap<HostId, Host>,
    pending: HashMap<HostId, Pending>,
    /// The hosts' tokens that are there now, as (name, session).
    alive: HashSet<(String, HostId)>,
    events: Sender<RemoteEvent>,
    waker: Waker,
    /// Batches on hosts' keys that were dropped (they do not decode, or name a session under
    /// another host's name), and those since the last warning, with when it was written.
    dropped: u64,
    dropped_note: (u64, Option<Instant>),
}

impl Shared {
    fn push(&self, e: RemoteEvent) {
        let _ = self.events.send(e);
        self.waker.wake();
    }

    /// Host `session` joins: its hello was accepted and its token is there.
    fn join(&mut self, session: HostId, p: Pending) {
        let name = p.host.name.clone();
        self.hosts.insert(session, p.host);
        self.push(RemoteEvent::Joined { host: session, name, workers: p.workers });
    }

    /// Count a dropped batch, with a warning at most once per [`NOTE_EVERY`].
    fn drop_batch(&mut self, key: &str, why: &str) {
        self.dropped += 1;
        self.dropped_note.0 += 1;
        if self.dropped_note.1.is_none_or(|t| t.elapsed() >= NOTE_EVERY) {
            tracing::warn!(
                key,
                dropped = self.dropped_note.0,
                total = self.dropped,
                "dropped a batch on a remote host's key ({why}); no host loses its place for it"
            );
            self.dropped_note = (0, Some(Instant::now()));
        }
    }
}

/// The head's Zenoh side, as the farm's [`Remote`].
pub struct Head {
    session: zenoh::Session,
    /// Stops the heartbeat thread when dropped.
    _beat: std::sync::mpsc::Sender<()>,
    shared: Arc<Mutex<Shared>>,
    events: Receiver<RemoteEvent>,
    _token: zenoh::liveliness::LivelinessToken,
    _describe: zenoh::query::Queryable<()>,
    _join: zenoh::query::Queryable<()>,
    _results: zenoh::pubsub::Subscriber<()>,
    _alive: zenoh::pubsub::Subscriber<()>,
}

impl Head {
    /// Listen for agents of this run.
    pub fn listen(opts: HeadOptions) -> Result<Head, RemoteError> {
        // Agents build the task from the description: a native task from its name and its
        // changed [task] arguments, with a model file at the same path on their host; a `gym:`
        // one with their own Python, which must describe it as the head's did. The reference
        // hash covers all of it, so an agent whose model file, simulator or Python environment
        // differs is refused.
        let task = opts.task.name();
        let (reference, task_options, gym) = match &opts.task {
            hdca_tasks::TaskRef::Native(t) => {
                (crate::reference::reference_hash(&t.options, &opts.spec)?, t.options.changed_json(), None)
            }
            hdca_tasks::TaskRef::Gym(g) => {
                (g.reference_hash(opts.spec.arch)?, serde_json::Value::Null, Some(GymWire::of(g)))
            }
        };
        let run = opts.run_id.clone();
        let max_inbound = crate::link::max_inbound_bytes(opts.spec.obs_dim);
        tracing::debug!(bytes = max_inbound, "the largest message the head's links take");
        let session = zenoh::open(config("peer", Some(&opts.listen), None, &opts.security, Some(max_inbound))?)
            .wait()
            .map_err(RemoteError::zenoh(format!("listen on {}", opts.listen)))?;
        let (tx, events) = channel();
        let shared = Arc::new(Mutex::new(Shared {
            hosts: HashMap::new(),
            pending: HashMap::new(),
            alive: HashSet::new(),
            events: tx,
            waker: opts.waker.clone(),
            dropped: 0,
            dropped_note: (0, None),
        }));
        let token = session
            .liveliness()
            .declare_token(key(&run, "head"))
            .wait()
            .map_err(RemoteError::zenoh("declare the head's token"))?;
        let description = Description {
            format: "hdca-farm-remote".into(),
            protocol: PROTOCOL_VERSION,
            run_id: run.clone(),
            task: task.to_string(),
            arch: hdca_farm::worker::arch_arg(opts.spec.arch),
            normalize: opts.normalize,
            depth: opts.depth,
            reference,
            task_options,
            gym,
        };
        let text = serde_json::to_string(&description).expect("plain data");
        if text.len() > MAX_HANDSHAKE_BYTES {
            return Err(RemoteError::Setting(format!(
                "{}'s [task] arguments make a run description of {} bytes; agents read at most {MAX_HANDSHAKE_BYTES}",
                opts.task,
                text.len()
            )));
        }
        let describe_key = key(&run, "describe");
        let reply_key = describe_key.clone();
        let describe = session
            .declare_queryable(&describe_key)
            .callback(move |q| {
                // On the run's own key, not the query's (`hdca/*/describe`): replies on one key
                // would be merged into one, and an agent would see one run where two answer.
                let _ = q.reply(reply_key.as_str(), text.clone()).wait();
            })
            .wait()
            .map_err(RemoteError::zenoh("declare the describe queryable"))?;
        let (s, sess, run_j, task_name) = (shared.clone(), session.clone(), run.clone(), task.to_string());
        let join_key = key(&run, "join");
        let join = session
            .declare_queryable(join_key.clone())
            .callback(move |q| {
                let hello = q.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
                let answer = admit(&s, &sess, &run_j, &task_name, reference, &hello);
                let _ = q.reply(join_key.as_str(), serde_json::to_string(&answer).expect("plain data")).wait();
            })
            .wait()
            .map_err(RemoteError::zenoh("declare the join queryable"))?;
        let s = shared.clone();
        let results = session
            .declare_subscriber(key(&run, "hosts/*/*/out"))
            .callback(move |sample| {
                // Nothing that arrives here costs a host its place: over plain TCP anybody who
                // reaches the head can put on any host's key. What does not decode, or names a
                // session under another name than its host's, is dropped and counted.
                let k = sample.key_expr().as_str();
                let decoded = decode_batch::<OutHeader>(&sample.payload().to_bytes());
                let mut shared = s.lock().expect("not poisoned");
                let Some((name, host)) = host_of(k) else {
                    return shared.drop_batch(k, "not a host's key");
                };
                if shared.hosts.get(&host).is_some_and(|h| h.name != name) {
                    return shared.drop_batch(k, "a session of another host");
                }
                match decoded {
                    Ok(messages) => shared.push(RemoteEvent::Messages { host, messages }),
                    Err(e) => shared.drop_batch(k, &format!("it does not decode: {}", e.0)),
                }
            })
            .wait()
            .map_err(RemoteError::zenoh("subscribe to results"))?;
        let s = shared.clone();
        let alive = session
            .liveliness()
            .declare_subscriber(key(&run, "hosts/*/*"))
            .callback(move |sample| {
                let Some((name, host)) = host_of(sample.key_expr().as_str()) else { return };
                let mut shared = s.lock().expect("not poisoned");
                if sample.kind() == SampleKind::Put {
                    shared.alive.insert((name.to_string(), host));
                    if shared.pending.get(&host).is_some_and(|p| p.host.name == name) {
                        let p = shared.pending.remove(&host).expect("just seen");
                        shared.join(host, p);
                    }
                    return;
                }
                shared.alive.remove(&(name.to_string(), host));
                if shared.pending.get(&host).is_some_and(|p| p.host.name == name) {
                    shared.pending.remove(&host);
                }
                // Only the token under the host's own name: another's token of the same session
                // number says nothing about this host.
                if shared.hosts.get(&host).is_some_and(|h| h.name == name)
                    && let Some(h) = shared.hosts.remove(&host)
                {
                    tracing::warn!(host = %h.name, "remote host's liveliness token is gone");
                    shared.push(RemoteEvent::Lost {
                        host,
                        why: "its liveliness token went (crashed, cut off or frozen)".into(),
                    });
                }
            })
            .wait()
            .map_err(RemoteError::zenoh("watch hosts' liveliness"))?;
        // A heartbeat for the agents: a client does not always notice a cut link within the
        // lease (a blocked send can hold its transport open for longer), but it always notices
        // that beats stopped coming. Each beat carries the roster (the sessions the head
        // serves), so an agent the head has forgotten while its link stayed up learns it and
        // joins again instead of waiting for jobs.
        let (beat, stop) = channel::<()>();
        let roster = shared.clone();
        let publisher = session
            .declare_publisher(key(&run, "beat"))
            .congestion_control(CongestionControl::Drop)
            .wait()
            .map_err(RemoteError::zenoh("declare the heartbeat"))?;
        std::thread::Builder::new()
            .name("hdca-beat".into())
            .spawn(move || {
                while let Err(std::sync::mpsc::RecvTimeoutError::Timeout) = stop.recv_timeout(BEAT) {
                    let sessions: Vec<u64> = roster.lock().expect("not poisoned").hosts.keys().copied().collect();
                    let _ = publisher.put(crate::link::encode_roster(&sessions)).wait();
                }
            })
            .map_err(|source| RemoteError::Thread { what: "heartbeat", source })?;
        tracing::info!(listen = %opts.listen, run = %run, "serving remote hosts: hdca-farm host-agent --connect {}", opts.listen);
        Ok(Head {
            session,
            _beat: beat,
            shared,
            events,
            _token: token,
            _describe: describe,
            _join: join,
            _results: results,
            _alive: alive,
        })
    }
}

/// The host name and session id in a `hdca/<run>/hosts/<name>/<session>[/...]` key.
fn host_of(k: &str) -> Option<(&str, HostId)> {
    let mut parts = k.split('/').skip(3);
    let name = parts.next()?;
    Some((name, parts.next()?.parse().ok()?))
}

/// Check a hello and, if it fits the run, admit its host.
fn admit(
    shared: &Mutex<Shared>,
    session: &zenoh::Session,
    run: &str,
    task: &str,
    reference: u64,
    hello: &[u8],
) -> Answer {
    let refuse = |why: String| {
        tracing::warn!("refused a remote host: {why}");
        Answer { accepted: false, why }
    };
    if hello.len() > MAX_HANDSHAKE_BYTES {
        return refuse(format!("a hello of {} bytes (at most {MAX_HANDSHAKE_BYTES})", hello.len()));
    }
    let hello: Hello = match serde_json::from_slice(hello) {
        Ok(h) => h,
        Err(e) => return refuse(format!("a hello that is not the farm's JSON: {e}")),
    };
    // The name first: every later refusal names the host.
    if !crate::link::valid_name(&hello.name) {
        return refuse(format!("{:?}: a host name is 1 to 64 letters, digits, '.', '_' and '-'", hello.name));
    }
    if hello.protocol != PROTOCOL_VERSION {
        return refuse(format!("{}: protocol {} (the head speaks {PROTOCOL_VERSION})", hello.name, hello.protocol));
    }
    if hello.task != task {
        return refuse(format!("{}: task {} (the run trains {task})", hello.name, hello.task));
    }
    if hello.reference != reference {
        return refuse(format!(
            "{}: its simulator gives different bits for the reference rollout (hash {:#018x}, the head's {reference:#018x}): \
             another CPU, libc or MuJoCo build would change the results",
            hello.name, hello.reference
        ));
    }
    if !(1..=MAX_HOST_WORKERS).contains(&hello.workers) {
        return refuse(format!("{}: {} workers (a host serves 1 to {MAX_HOST_WORKERS})", hello.name, hello.workers));
    }
    {
        let mut s = shared.lock().expect("not poisoned");
        s.pending.retain(|_, p| p.since.elapsed() < PENDING);
        if s.hosts.contains_key(&hello.session) || s.pending.contains_key(&hello.session) {
            return refuse(format!("{}: session {} is taken", hello.name, hello.session));
        }
        if s.hosts.len() + s.pending.len() >= MAX_HOSTS {
            return refuse(format!("{}: the head serves {MAX_HOSTS} host sessions already", hello.name));
        }
    }
    let inbox = match session
        .declare_publisher(key(run, &format!("hosts/{}/{}/in", hello.name, hello.session)))
        .congestion_control(CongestionControl::Block)
        .express(true)
        .wait()
    {
        Ok(p) => p,
        Err(e) => return refuse(format!("{}: cannot open its inbox: {e}", hello.name)),
    };
    let mut s = shared.lock().expect("not poisoned");
    if s.hosts.contains_key(&hello.session) || s.pending.contains_key(&hello.session) {
        return refuse(format!("{}: session {} is taken", hello.name, hello.session));
    }
    let p = Pending {
        host: Host { name: hello.name.clone(), inbox: Arc::new(inbox) },
        workers: hello.workers,
        since: Instant::now(),
    };
    // The agent declares its token before it says hello; if the token is not here yet, the host
    // joins when it comes (and never, if it never does).
    if s.alive.contains(&(hello.name.clone(), hello.session)) {
        s.join(hello.session, p);
    } else {
        s.pending.insert(hello.session, p);
    }
    Answer { accepted: true, why: String::new() }
}

impl Remote for Head {
    fn poll(&mut self) -> Vec<RemoteEvent> {
        self.events.try_iter().collect()
    }

    fn send(&mut self, host: HostId, messages: &[(InHeader, Vec<u64>)]) -> Result<(), SendError> {
        let inbox = self.shared.lock().expect("not poisoned").hosts.get(&host).map(|h| h.inbox.clone());
        inbox.ok_or("the host is gone")?.put(encode_batch(messages)).wait()
    }

    fn forget(&mut self, host: HostId) {
        // Gone from the heartbeat's roster: the agent, if it is still there, joins again.
        self.shared.lock().expect("not poisoned").hosts.remove(&host);
    }

    fn dropped(&self) -> u64 {
        self.shared.lock().expect("not poisoned").dropped
    }

    fn retire(&mut self, host: HostId, why: &str) {
        let mut shared = self.shared.lock().expect("not poisoned");
        if let Some(h) = shared.hosts.remove(&host) {
            let _ = h.inbox.put(encode_batch(&[refusal(why)])).wait();
        }
    }
}

/// A refusal message (`MSG_REFUSE` with the reason).
pub(crate) fn refusal(why: &str) -> (InHeader, Vec<u64>) {
    let (len, words) = encode_text(why);
    (InHeader { protocol: PROTOCOL_VERSION, kind: MSG_REFUSE, n_seeds: len, ..Default::default() }, words)
}

impl Drop for Head {
    /// Tell every host the run is over; the token goes with the session.
    fn drop(&mut self) {
        let shutdown = (InHeader { protocol: PROTOCOL_VERSION, kind: MSG_SHUTDOWN, ..Default::default() }, vec![]);
        if let Ok(shared) = self.shared.lock() {
            for h in shared.hosts.values() {
                let _ = h.inbox.put(encode_batch(std::slice::from_ref(&shutdown))).wait();
            }
        }
        let _ = self.session.close().wait();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_hosts_key_names_its_host_and_session() {
        assert_eq!(host_of("hdca/ab12/hosts/b/42"), Some(("b", 42)));
        assert_eq!(host_of("hdca/ab12/hosts/b/42/out"), Some(("b", 42)));
        assert_eq!(host_of("hdca/ab12/hosts/b/x/out"), None);
        assert_eq!(host_of("hdca/ab12/hosts/b"), None);
    }
}
