//! Zenoh sessions as the farm opens them: explicit endpoints only (no multicast or gossip
//! scouting, so nothing on the network is found or announced by accident), a short lease so a
//! lost host is noticed in about two seconds, and mutual TLS when a certificate folder is given.

use std::path::PathBuf;
use std::time::Duration;

use crate::RemoteError;

/// The links' lease: a peer silent for this long is gone (its liveliness tokens go with it).
pub const LEASE: Duration = Duration::from_secs(2);

/// The head's heartbeat period: an agent that hears none for [`LEASE`] has lost its head.
pub(crate) const BEAT: Duration = Duration::from_millis(250);

/// Zenoh's runtime as the farm sets it: every Zenoh task on one thread. By default Zenoh keeps
/// runtimes of their own for receiving, sending, the network and accepting links, so each
/// message crosses threads on its way to a callback. On this project's 2-core machine one thread
/// cut the added round trip of a remote job from about +260 to +138 µs and raised 1 local + 1
/// remote worker from 0.934 to 0.965 of 2 local ones (docs/benchmarks.md).
pub const RUNTIME: &str =
    "(rx: (handover: app), acc: (handover: app), tx: (handover: app), net: (handover: app), app: (worker_threads: 1))";

/// The most bytes an agent puts in one batch of results (several batches when a round holds
/// more): with it, the head's link can refuse anything much larger ([`max_inbound_bytes`]).
pub(crate) const BATCH_BYTES: usize = 1 << 20;

/// Room for what Zenoh adds to a message (key, encoding, framing) and for the handshake queries.
const ZENOH_MARGIN: usize = 64 << 10;

/// The largest message a head accepts on its links (Zenoh's `transport/link/rx/max_message_size`,
/// 1 GiB by default): an agent's batch of results is at most [`BATCH_BYTES`], or one result alone
/// when that is larger, and a result of a run with `obs_dim` observations holds at most
/// [`hdca_core::config::limits::MAX_ROLLOUTS`] returns and step counts and its observation statistics.
/// Hellos and describe queries are far smaller ([`crate::MAX_HANDSHAKE_BYTES`]). A larger
/// message (anyone who reaches the head over plain TCP can put one on a host's key) is dropped
/// by Zenoh as it arrives, before it is whole, so it can make the head hold no more than this
/// per link. Agents keep Zenoh's default: they connect to the head alone, and what the head
/// forwards to them from other peers passed this bound on its way in.
pub fn max_inbound_bytes(obs_dim: usize) -> usize {
    use hdca_proto::frames::message_bytes;
    let result = message_bytes::<hdca_proto::OutHeader>(2 * hdca_core::config::limits::MAX_ROLLOUTS + 1 + 2 * obs_dim);
    8 + BATCH_BYTES.max(result) + ZENOH_MARGIN
}

/// Make [`RUNTIME`] Zenoh's runtime, unless the user set `ZENOH_RUNTIME` already. Zenoh reads
/// that variable when it first starts a runtime; call this at the start of `main`, before any
/// other thread exists.
pub fn init_runtime() {
    if std::env::var_os("ZENOH_RUNTIME").is_none() {
        // SAFETY: called at the start of main, before any other thread exists, so nothing reads
        // or writes the environment at the same time.
        unsafe { std::env::set_var("ZENOH_RUNTIME", RUNTIME) };
    }
}

/// How a session proves who it is.
#[derive(Clone, Debug, Default)]
pub struct Security {
    /// A folder with `ca.pem` (the cluster's CA), `host.pem` and `host.key` (this host's
    /// certificate and key, signed by that CA): TLS links with both sides authenticated. Use
    /// `tls/` endpoints with it. None: plain TCP (a trusted network only).
    pub tls_dir: Option<PathBuf>,
    /// The head only, with TLS: the hosts (certificate common names) that may join. Zenoh's
    /// access control then denies everything by default, and lets each of these hosts use only
    /// the run's shared keys and its own (`hosts/<name>/...`). Empty: any certificate of the CA.
    pub allow: Vec<String>,
    /// Zenoh's user/password authentication, with or without TLS. For the head, a dictionary
    /// file: one `user:password` per line, the hosts that may connect; each user is a host's
    /// name, and (unless `allow` names hosts by certificate) Zenoh's access control then lets
    /// each use only the run's shared keys and its own, as `allow` does. For an agent, a file
    /// whose one line is its own `user:password`. None: no password.
    pub auth_file: Option<PathBuf>,
}

/// A heartbeat's payload: the sessions the head serves, as little-endian u64s.
pub(crate) fn encode_roster(sessions: &[u64]) -> Vec<u8> {
    sessions.iter().flat_map(|s| s.to_le_bytes()).collect()
}

/// Whether a heartbeat's payload lists `session` (a payload that is not whole words lists none).
pub(crate) fn roster_has(payload: &[u8], session: u64) -> bool {
    payload.len().is_multiple_of(8)
        && payload.chunks_exact(8).any(|w| u64::from_le_bytes(w.try_into().expect("8 bytes")) == session)
}

/// Whether `name` can be a host's name: one key chunk, as certificate names usually are.
pub fn valid_name(name: &str) -> bool {
    !name.is_empty() && name.len() <= 64 && name.bytes().all(|b| b.is_ascii_alphanumeric() || b"._-".contains(&b))
}

/// The key of `rest` in run `run`'s key space.
pub(crate) fn key(run: &str, rest: &str) -> String {
    format!("hdca/{run}/{rest}")
}

/// A Zenoh configuration: `mode` ("peer" for the head, "client" for agents) with the given
/// endpoints, and for the head the largest message its links take ([`max_inbound_bytes`]).
pub(crate) fn config(
    mode: &str,
    listen: Option<&str>,
    connect: Option<&str>,
    security: &Security,
    max_inbound: Option<usize>,
) -> Result<zenoh::Config, RemoteError> {
    let mut c = zenoh::Config::default();
    let mut set = |k: &str, v: serde_json::Value| {
        c.insert_json5(k, &v.to_string()).map_err(RemoteError::zenoh(format!("setting {k} = {v}")))
    };
    set("mode", mode.into())?;
    for (k, endpoint) in [("listen/endpoints", listen), ("connect/endpoints", connect)] {
        if let Some(e) = endpoint {
            check_endpoint(e, security).map_err(RemoteError::Setting)?;
            set(k, serde_json::json!([e]))?;
        }
    }
    set("scouting/multicast/enabled", false.into())?;
    set("scouting/gossip/enabled", false.into())?;
    set("transport/link/tx/lease", (LEASE.as_millis() as u64).into())?;
    set("transport/link/tx/keep_alive", 4.into())?;
    if let Some(bytes) = max_inbound {
        set("transport/link/rx/max_message_size", bytes.into())?;
    }
    if let Some(dir) = &security.tls_dir {
        for f in ["ca.pem", "host.pem", "host.key"] {
            if !dir.join(f).is_file() {
                return Err(RemoteError::Setting(format!("{}: no {f} (make them with scripts/certs)", dir.display())));
            }
        }
        let p = |f: &str| serde_json::Value::from(dir.join(f).to_string_lossy().into_owned());
        set("transport/link/tls/root_ca_certificate", p("ca.pem"))?;
        set("transport/link/tls/listen_certificate", p("host.pem"))?;
        set("transport/link/tls/listen_private_key", p("host.key"))?;
        set("transport/link/tls/connect_certificate", p("host.pem"))?;
        set("transport/link/tls/connect_private_key", p("host.key"))?;
        set("transport/link/tls/enable_mtls", true.into())?;
    }
    if let Some(file) = &security.auth_file {
        let bad = |e: &dyn std::fmt::Display| RemoteError::Setting(format!("--auth-file {}: {e}", file.display()));
        let text = std::fs::read_to_string(file).map_err(|e| bad(&e))?;
        let entries = parse_auth(&text).map_err(|e| bad(&e))?;
        if mode == "client" {
            let [(user, password)] = entries.as_slice() else {
                return Err(RemoteError::Setting(format!(
                    "--auth-file {}: an agent's file holds one user:password line, this one {}",
                    file.display(),
                    entries.len()
                )));
            };
            set("transport/auth/usrpwd/user", user.as_str().into())?;
            set("transport/auth/usrpwd/password", password.as_str().into())?;
        } else {
            set("transport/auth/usrpwd/dictionary_file", file.to_string_lossy().into_owned().into())?;
            if let Some((bad, _)) = entries.iter().find(|(u, _)| !valid_name(u)) {
                return Err(bad_user(file, bad));
            }
            if security.allow.is_empty() {
                let users: Vec<String> = entries.iter().map(|(u, _)| u.clone()).collect();
                set("access_control", access_rules(&users, "usernames"))?;
            }
        }
    }
    if !security.allow.is_empty() {
        if security.tls_dir.is_none() {
            return Err(RemoteError::Setting(
                "--tls-allow names hosts by their certificates: it needs --tls-dir".into(),
            ));
        }
        if let Some(bad) = security.allow.iter().find(|n| !valid_name(n)) {
            return Err(RemoteError::Setting(format!(
                "--tls-allow {bad:?}: a host name is letters, digits, '.', '_' and '-'"
            )));
        }
        set("access_control", access_rules(&security.allow, "cert_common_names"))?;
    }
    Ok(c)
}

/// An auth file's user that cannot be a host's name.
fn bad_user(file: &std::path::Path, user: &str) -> RemoteError {
    RemoteError::Setting(format!(
        "--auth-file {}: user {user:?} is a host's name: 1 to 64 letters, digits, '.', '_' and '-'",
        file.display()
    ))
}

/// An agent's user (its auth file's one line), which is its host's name; None without a file.
pub(crate) fn auth_user(security: &Security) -> Result<Option<String>, RemoteError> {
    let Some(file) = &security.auth_file else { return Ok(None) };
    let text = std::fs::read_to_string(file)
        .map_err(|e| RemoteError::Setting(format!("--auth-file {}: {e}", file.display())))?;
    let entries =
        parse_auth(&text).map_err(|e| RemoteError::Setting(format!("--auth-file {}: {e}", file.display())))?;
    match entries.as_slice() {
        [(user, _)] if valid_name(user) => Ok(Some(user.clone())),
        [(user, _)] => Err(bad_user(file, user)),
        _ => Err(RemoteError::Setting(format!(
            "--auth-file {}: an agent's file holds one user:password line, this one {}",
            file.display(),
            entries.len()
        ))),
    }
}

/// The `user:password` lines of an auth file (blank lines skipped), or what is wrong with it.
fn parse_auth(text: &str) -> Result<Vec<(String, String)>, String> {
    let mut entries = Vec::new();
    for (i, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        match line.split_once(':') {
            Some((u, p)) if !u.trim().is_empty() && !p.trim().is_empty() => {
                entries.push((u.trim().to_string(), p.trim().to_string()));
            }
            _ => return Err(format!("line {}: expected user:password", i + 1)),
        }
    }
    if entries.is_empty() {
        return Err("no user:password line".into());
    }
    Ok(entries)
}

/// Whether `endpoint` and `security` make a configuration (the flags' check, before anything
/// starts): an error names what is wrong.
pub fn check(endpoint: &str, security: &Security) -> Result<(), RemoteError> {
    config("peer", Some(endpoint), None, security, None).map(|_| ())
}

/// [`check`] for an agent's `--connect` endpoint and its own credentials.
pub fn check_agent(endpoint: &str, security: &Security) -> Result<(), RemoteError> {
    config("client", None, Some(endpoint), security, None).map(|_| ())
}

/// Zenoh access control for the head: default deny; each allowed host may use the keys every
/// agent needs (the head's token and heartbeat, describe and join) and its own `hosts/<name>/**`,
/// nothing of another host's. Hosts are named by `attribute`: `cert_common_names` (their
/// certificates, `--tls-allow`) or `usernames` (their users, `--auth-file`). Keys are written
/// for any run (`hdca/*`): the rules are made before the run's id is known to this module, and
/// a host sees only the runs whose head it reaches.
fn access_rules(allow: &[String], attribute: &str) -> serde_json::Value {
    let all = [
        "put",
        "delete",
        "declare_subscriber",
        "query",
        "declare_queryable",
        "reply",
        "liveliness_token",
        "declare_liveliness_subscriber",
        "liveliness_query",
    ];
    let shared = ["hdca/*/head", "hdca/*/beat", "hdca/*/describe", "hdca/*/join"];
    let mut rules = vec![
        // What an agent sends about the shared keys: asks (describe, join) and subscribes
        // (heartbeat, the head's token); never puts there.
        serde_json::json!({"id": "shared-in", "flows": ["ingress"], "permission": "allow", "key_exprs": shared,
            "messages": ["query", "declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"]}),
        // What the head sends an agent about them: answers, beats, its token and declarations.
        serde_json::json!({"id": "shared-out", "flows": ["egress"], "permission": "allow", "key_exprs": shared,
            "messages": ["reply", "put", "liveliness_token", "declare_subscriber", "declare_queryable",
                "declare_liveliness_subscriber"]}),
        // The head's own interest in every host's results and token, so that an agent's puts
        // and token are routed to it (declarations only: no host's data goes to another).
        serde_json::json!({"id": "head-interest", "flows": ["egress"], "permission": "allow",
            "key_exprs": ["hdca/*/hosts/*/*/out", "hdca/*/hosts/*/*"],
            "messages": ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_token"]}),
    ];
    let (mut subjects, mut policies) = (Vec::new(), Vec::new());
    for (i, name) in allow.iter().enumerate() {
        rules.push(serde_json::json!({"id": format!("own-{i}"), "flows": ["ingress", "egress"], "permission": "allow",
            "messages": all, "key_exprs": [format!("hdca/*/hosts/{name}/**")]}));
        let mut subject = serde_json::json!({"id": format!("host-{i}")});
        subject[attribute] = serde_json::json!([name]);
        subjects.push(subject);
        policies.push(serde_json::json!({"rules": ["shared-in", "shared-out", "head-interest", format!("own-{i}")], "subjects": [format!("host-{i}")]}));
    }
    serde_json::json!({"enabled": true, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies})
}

/// An endpoint the farm can use: `tcp/HOST:PORT`, or `tls/HOST:PORT` with a certificate folder.
fn check_endpoint(e: &str, security: &Security) -> Result<(), String> {
    let (proto, addr) =
        e.split_once('/').ok_or_else(|| format!("endpoint {e:?}: expected tcp/HOST:PORT or tls/HOST:PORT"))?;
    if !addr.rsplit_once(':').is_some_and(|(h, p)| !h.is_empty() && p.parse::<u16>().is_ok()) {
        return Err(format!("endpoint {e:?}: expected HOST:PORT after {proto}/"));
    }
    match (proto, security.tls_dir.is_some()) {
        ("tcp", false) | ("tls", true) => Ok(()),
        ("tls", false) => Err(format!("endpoint {e:?} is TLS: give --tls-dir with ca.pem, host.pem and host.key")),
        ("tcp", true) => Err(format!("endpoint {e:?} is plain TCP, but --tls-dir was given: use tls/{addr}")),
        _ => Err(format!("endpoint {e:?}: the farm speaks tcp/ and tls/ only")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_heads_links_take_a_batch_or_one_whole_result_and_little_more() {
        use hdca_proto::frames::{encode_batch, encode_batches};
        let hopper = max_inbound_bytes(11);
        assert!(hopper < 2 << 20, "{hopper}");
        // The largest result a run may produce: the most rollouts and its statistics.
        let big = |obs: usize| {
            let n = hdca_core::config::limits::MAX_ROLLOUTS;
            let stats = (1, vec![0.0; obs], vec![0.0; obs]);
            let words = hdca_proto::encode_result(&vec![1.0; n], &vec![1; n], Some((stats.0, &stats.1, &stats.2)));
            (hdca_proto::OutHeader { n_rollouts: n as u32, obs_dim: obs as u32, ..Default::default() }, words)
        };
        for obs in [11, 348, 100_000] {
            let limit = max_inbound_bytes(obs);
            let round: Vec<_> =
                (0..3).map(|_| big(obs)).chain((0..5000).map(|_| (Default::default(), vec![0; 40]))).collect();
            assert!(encode_batch(&round).len() > limit, "the round must need splitting");
            for b in encode_batches(&round, BATCH_BYTES) {
                assert!(b.len() + ZENOH_MARGIN <= limit, "obs {obs}: a batch of {} bytes, limit {limit}", b.len());
            }
        }
        let c = config("peer", Some("tcp/10.0.0.1:7447"), None, &Security::default(), Some(hopper)).unwrap();
        assert_eq!(c.get_json("transport/link/rx/max_message_size").unwrap(), hopper.to_string());
    }

    #[test]
    fn endpoints_are_checked_before_zenoh_sees_them() {
        let plain = Security::default();
        assert!(config("peer", Some("tcp/10.0.0.1:7447"), None, &plain, None).is_ok());
        for (e, says) in [
            ("10.0.0.1:7447", "expected tcp/"),
            ("tcp/10.0.0.1", "HOST:PORT"),
            ("udp/10.0.0.1:7447", "tcp/ and tls/ only"),
            ("tls/10.0.0.1:7447", "--tls-dir"),
        ] {
            let err = config("peer", Some(e), None, &plain, None).unwrap_err().to_string();
            assert!(err.contains(says), "{e}: {err}");
        }
        let tls = Security { tls_dir: Some("/nonexistent".into()), ..Default::default() };
        let err = |e: &str, s: &Security| config("peer", Some(e), None, s, None).unwrap_err().to_string();
        assert!(err("tcp/10.0.0.1:7447", &tls).contains("use tls/"));
        assert!(err("tls/10.0.0.1:7447", &tls).contains("no ca.pem"));
        let allow = Security { allow: vec!["b".into()], ..Default::default() };
        assert!(err("tcp/10.0.0.1:7447", &allow).contains("needs --tls-dir"));
        assert!(valid_name("node-2.rack_1") && !valid_name("a/b") && !valid_name("*") && !valid_name(""));
    }

    #[test]
    fn auth_files_are_checked() {
        assert_eq!(
            parse_auth("b:secret\n\nc: pw \n").unwrap(),
            [("b".into(), "secret".into()), ("c".into(), "pw".into())]
        );
        assert!(parse_auth("b\n").unwrap_err().contains("line 1"));
        assert!(parse_auth("b:secret\n:pw\n").unwrap_err().contains("line 2"));
        assert!(parse_auth("\n").unwrap_err().contains("no user:password"));
        let dir = std::env::temp_dir().join(format!("hdca-auth-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let two = dir.join("two");
        std::fs::write(&two, "b:x\nc:y\n").unwrap();
        let s = Security { auth_file: Some(two), ..Default::default() };
        assert!(config("peer", Some("tcp/10.0.0.1:7447"), None, &s, None).is_ok(), "a head's dictionary");
        let err = config("client", None, Some("tcp/10.0.0.1:7447"), &s, None).unwrap_err().to_string();
        assert!(err.contains("one user:password line"), "{err}");
        let s = Security { auth_file: Some(dir.join("missing")), ..Default::default() };
        assert!(
            config("client", None, Some("tcp/10.0.0.1:7447"), &s, None).unwrap_err().to_string().contains("missing")
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_heads_users_are_hosts_each_with_its_own_keys() {
        let dir = std::env::temp_dir().join(format!("hdca-auth-acl-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = |name: &str, text: &str| {
            let p = dir.join(name);
            std::fs::write(&p, text).unwrap();
            Security { auth_file: Some(p), ..Default::default() }
        };
        let head = file("head", "b:x\nc:y\n");
        let c = config("peer", Some("tcp/10.0.0.1:7447"), None, &head, None).unwrap();
        let acl: serde_json::Value = serde_json::from_str(&c.get_json("access_control").unwrap()).unwrap();
        assert_eq!(acl["default_permission"], "deny", "{acl}");
        assert_eq!(acl["subjects"][1]["usernames"], serde_json::json!(["c"]), "{acl}");
        let own = acl["rules"].as_array().unwrap().iter().find(|r| r["id"] == "own-1").unwrap();
        assert_eq!(own["key_exprs"], serde_json::json!(["hdca/*/hosts/c/**"]), "{acl}");
        let err = config("peer", Some("tcp/10.0.0.1:7447"), None, &file("bad", "b:x\nc/d:y\n"), None).unwrap_err();
        assert!(err.to_string().contains("is a host's name"), "{err}");
        assert_eq!(auth_user(&file("agent", "b:x\n")).unwrap().as_deref(), Some("b"));
        assert!(auth_user(&file("star", "*:x\n")).unwrap_err().to_string().contains("is a host's name"));
        assert_eq!(auth_user(&Security::default()).unwrap(), None);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn the_roster_lists_exactly_its_sessions() {
        let r = encode_roster(&[7, u64::MAX >> 1]);
        assert!(roster_has(&r, 7) && roster_has(&r, u64::MAX >> 1) && !roster_has(&r, 8));
        assert!(!roster_has(&encode_roster(&[]), 7));
        assert!(!roster_has(&r[..12], 7), "a payload of a word and a half lists nothing");
    }
}
