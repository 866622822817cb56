//! Across hosts: a run's head supervisor serves host agents on other machines over Zenoh.
//!
//! Inside each host iceoryx2 stays as it is: an agent owns a local worker pool
//! ([`hdca_farm::LocalPool`], the same one the head uses) and relays the farm's own protocol
//! headers and words between Zenoh and its workers, several messages to a batch
//! ([`hdca_proto::frames`]). The head's dispatcher sees each host as one [`hdca_farm::Remote`]
//! host with `workers × depth` credits.
//!
//! ```text
//!  head: hdca-farm start --listen tcp/0.0.0.0:7447       agent: hdca-farm host-agent --connect tcp/HEAD:7447
//!   dispatcher ─ local pool (iceoryx2) ─ workers          Zenoh client ─ local pool (iceoryx2) ─ workers
//!       └──── Zenoh peer ◀──── hdca/<run>/hosts/<session>/{in,out} ────▶ ┘
//! ```
//!
//! Keys, all under `hdca/<run>/` (the head's run id, so two runs never mix):
//! - `head`: the head's liveliness token; an agent whose head is gone stops its workers and exits;
//! - `describe`: the head's queryable; the run an agent serves (task and its `[task]` arguments,
//!   policy shape, depth, the reference rollout's hash);
//! - `join`: the head's queryable; an agent's hello, answered with acceptance or the reason not;
//! - `beat`: the head's heartbeat, every 250 ms, listing the sessions it serves: an agent whose
//!   session it stops listing (the head gave it up: lost, unreachable, past its job deadline)
//!   joins again;
//! - `hosts/<name>/<session>`: the agent's liveliness token, declared with a lease (2 s): a hello
//!   counts only once it is there; when it goes, the head re-queues what the host held, and
//!   ignores that session from then on;
//! - `hosts/<name>/<session>/in` and `.../out`: batches to and from the agent.
//!
//! Jobs and results are sent reliably with blocking congestion control: Zenoh's default for puts
//! drops under congestion, which a farm must never do (only the heartbeat may be dropped). The
//! head's links take messages of a bounded size (`link::max_inbound_bytes`), and agents send
//! results in batches under it.

pub mod agent;
mod error;
pub mod head;
mod link;
mod reference;

pub use agent::{AgentOptions, run_agent};
pub use error::RemoteError;
pub use head::{Head, HeadOptions, MAX_DEPTH, MAX_HANDSHAKE_BYTES, MAX_HOST_WORKERS, MAX_HOSTS};
pub use link::{LEASE, RUNTIME, Security, check, check_agent, init_runtime};
/// The Zenoh this crate speaks, for tools and tests that talk to a farm's keys themselves (the
/// multi-host tests play rogue clients and silent hosts with it).
pub use zenoh;
