//! The head's side: a Zenoh peer listening for host agents, answering their describe and join
//! queries, watching their liveliness, and carrying batches to and from them for the
//! dispatcher ([`hdca_farm::Remote`]).

use std::collections::HashMap;
use std::sync::mpsc::{Receiver, Sender, channel};
use std::sync::{Arc, Mutex};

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
#[derive(Serialize, Deserialize, Debug, Clone)]
pub(crate) struct Description {
    pub(crate) format: String,
    pub(crate) protocol: u32,
    pub(crate) run_id: String,
    pub(crate) task: String,
    pub(crate) arch: String,
    pub(crate) normalize: bool,
    pub(crate) depth: usize,
    pub(crate) reference: u64,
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

struct Shared {
    hosts: HashMap<HostId, Host>,
    events: Sender<RemoteEvent>,
    waker: Waker,
}

impl Shared {
    fn push(&self, e: RemoteEvent) {
        let _ = self.events.send(e);
        self.waker.wake();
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
        let Some(task) = opts.task.native() else {
            return Err(RemoteError::Setting(format!(
                "{} runs on Python workers: remote hosts serve native tasks only (Hopper, Swimmer, HalfCheetah, Walker2d)",
                opts.task
            )));
        };
        let reference = crate::reference::reference_hash(task, &opts.spec)?;
        let run = opts.run_id.clone();
        let session = zenoh::open(config("peer", Some(&opts.listen), None, &opts.security)?)
            .wait()
            .map_err(RemoteError::zenoh(format!("listen on {}", opts.listen)))?;
        let (tx, events) = channel();
        let shared = Arc::new(Mutex::new(Shared { hosts: HashMap::new(), events: tx, waker: opts.waker.clone() }));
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
        };
        let text = serde_json::to_string(&description).expect("plain data");
        let describe_key = key(&run, "describe");
        let describe = session
            .declare_queryable(&describe_key)
            .callback(move |q| {
                let _ = q.reply(q.key_expr().clone(), text.clone()).wait();
            })
            .wait()
            .map_err(RemoteError::zenoh("declare the describe queryable"))?;
        let (s, sess, run_j, task_name) = (shared.clone(), session.clone(), run.clone(), task.to_string());
        let join = session
            .declare_queryable(key(&run, "join"))
            .callback(move |q| {
                let hello = q.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
                let answer = admit(&s, &sess, &run_j, &task_name, reference, &hello);
                let _ = q.reply(q.key_expr().clone(), serde_json::to_string(&answer).expect("plain data")).wait();
            })
            .wait()
            .map_err(RemoteError::zenoh("declare the join queryable"))?;
        let s = shared.clone();
        let results = session
            .declare_subscriber(key(&run, "hosts/*/*/out"))
            .callback(move |sample| {
                let Some(host) = session_of(sample.key_expr().as_str()) else { return };
                let bytes = sample.payload().to_bytes();
                let shared = s.lock().expect("not poisoned");
                match decode_batch::<OutHeader>(&bytes) {
                    Ok(messages) => shared.push(RemoteEvent::Messages { host, messages }),
                    Err(e) if shared.hosts.contains_key(&host) => shared
                        .push(RemoteEvent::Lost { host, why: format!("sent a batch that does not decode: {}", e.0) }),
                    Err(_) => {}
                }
            })
            .wait()
            .map_err(RemoteError::zenoh("subscribe to results"))?;
        let s = shared.clone();
        let alive = session
            .liveliness()
            .declare_subscriber(key(&run, "hosts/*/*"))
            .callback(move |sample| {
                if sample.kind() != SampleKind::Delete {
                    return;
                }
                let Some(host) = session_of(sample.key_expr().as_str()) else { return };
                let mut shared = s.lock().expect("not poisoned");
                if let Some(h) = shared.hosts.remove(&host) {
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

/// The session id in a `hdca/<run>/hosts/<name>/<session>[/...]` key.
fn session_of(k: &str) -> Option<HostId> {
    k.split('/').nth(4)?.parse().ok()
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
    let hello: Hello = match serde_json::from_slice(hello) {
        Ok(h) => h,
        Err(e) => return refuse(format!("a hello that is not the farm's JSON: {e}")),
    };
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
    if hello.workers == 0 {
        return refuse(format!("{}: a host with no workers", hello.name));
    }
    if !crate::link::valid_name(&hello.name) {
        return refuse(format!("{:?}: a host name is letters, digits, '.', '_' and '-'", hello.name));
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
    if s.hosts.contains_key(&hello.session) {
        return refuse(format!("{}: session {} is taken", hello.name, hello.session));
    }
    s.hosts.insert(hello.session, Host { name: hello.name.clone(), inbox: Arc::new(inbox) });
    s.push(RemoteEvent::Joined { host: hello.session, name: hello.name.clone(), workers: hello.workers });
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
