//! Runs that span hosts (the `remote` build only): a head and host agents in "hosts" made of
//! Linux namespaces on this machine (tests/netns-hosts.sh: own network, PID, mount and IPC
//! namespaces, private /dev/shm and /tmp, joined by veth pairs on a private bridge). Only
//! addresses inside those namespaces are used. Needs root, `ip`, `unshare`, `nsenter` and
//! `pgrep`; without them each test says why it skipped.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

use crate::common::*;

/// A set of namespace hosts, removed when dropped.
struct Hosts {
    env: Vec<(String, String)>,
}

static NEXT: AtomicU32 = AtomicU32::new(0);

impl Hosts {
    /// Hosts `names` on a bridge of their own (None, with the reason printed, when this machine
    /// cannot make them).
    fn up(names: &[&str]) -> Option<Hosts> {
        if !nix::unistd::geteuid().is_root() {
            eprintln!("skipped: multi-host tests make network namespaces, which needs root");
            return None;
        }
        for tool in ["ip", "unshare", "nsenter", "pgrep"] {
            if !has(tool) {
                eprintln!("skipped: {tool} is not installed (apt-get install iproute2 util-linux procps)");
                return None;
            }
        }
        // A prefix per test process and test: parallel tests never share a bridge or a name.
        let prefix = format!("h{:x}{}", std::process::id() % 0xfff, NEXT.fetch_add(1, Ordering::Relaxed));
        let hosts = Hosts { env: vec![("HF_NS".into(), prefix), ("HF_HOSTS".into(), names.join(" "))] };
        let out = hosts.script(&["up"]).output().unwrap();
        assert!(out.status.success(), "netns-hosts.sh up: {}", String::from_utf8_lossy(&out.stderr));
        Some(hosts)
    }

    fn script(&self, args: &[&str]) -> Command {
        let mut c = Command::new(root().join("tests/netns-hosts.sh"));
        c.args(args).envs(self.env.iter().map(|(k, v)| (k, v)));
        c
    }

    fn ip(&self, host: &str) -> String {
        let out = self.script(&["ip", host]).output().unwrap();
        String::from_utf8(out.stdout).unwrap().trim().to_string()
    }

    /// hdca-farm with `args` inside `host`, its output to `log`.
    fn farm(&self, host: &str, args: &[&str], log: &Path) -> Child {
        let mut cmd = vec![env!("CARGO_BIN_EXE_hdca-farm")];
        cmd.extend(args);
        self.farm_cmd(host, &cmd, log)
    }

    /// The command `cmd` inside `host`, its output to `log`.
    fn farm_cmd(&self, host: &str, cmd: &[&str], log: &Path) -> Child {
        let f = std::fs::File::create(log).unwrap();
        self.script(&["on", host])
            .args(cmd)
            .stdout(Stdio::from(f.try_clone().unwrap()))
            .stderr(Stdio::from(f))
            .spawn()
            .unwrap()
    }

    /// `start` of a Swimmer run in `host` with `local` workers, serving agents on `listen`, run
    /// folder `run`, then `more` flags.
    fn head(&self, host: &str, run: &Path, local: &str, listen: &str, more: &[&str], log: &Path) -> Child {
        let run = run.to_str().unwrap();
        let mut args = vec!["start", "--env", "Swimmer", "--workers", local, "--listen", listen, "--run-dir", run];
        args.extend(more);
        self.farm(host, &args, log)
    }

    /// A host agent in `host` with `workers` workers, connecting to `connect`, then `more` flags.
    fn agent(&self, host: &str, connect: &str, workers: &str, more: &[&str], log: &Path) -> Child {
        let mut args = vec!["host-agent", "--connect", connect, "--workers", workers];
        args.extend(more);
        self.farm(host, &args, log)
    }

    fn fault(&self, kind: &str, host: &str) {
        assert!(self.script(&["fault", kind, host]).status().unwrap().success(), "fault {kind} {host}");
    }

    /// The processes of `host` other than its init.
    fn procs(&self, host: &str) -> Vec<String> {
        let out = self.script(&["procs", host]).output().unwrap();
        String::from_utf8(out.stdout).unwrap().split_whitespace().map(String::from).collect()
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        let _ = self.script(&["down"]).status();
    }
}

/// A folder every host sees (the tests' temporary folder is under /tmp, which each host has its
/// own of), removed when the test passes.
struct Shared(PathBuf);

impl Shared {
    fn new(name: &str) -> Shared {
        let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("remote-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        Shared(d)
    }
}

impl Drop for Shared {
    fn drop(&mut self) {
        if !std::thread::panicking() {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}

/// [`wait_for`], with the tails of `logs` in the message when it times out: a multi-host
/// failure is only understood from what each side logged.
fn wait_showing(what: &str, logs: &[&Path], mut ok: impl FnMut() -> bool) {
    let deadline = Instant::now() + Duration::from_secs(60);
    while !ok() {
        if Instant::now() > deadline {
            let tails: Vec<String> = logs
                .iter()
                .map(|l| {
                    let text = log_of(l);
                    let lines: Vec<&str> = text.lines().collect();
                    format!(
                        "--- {} (last 40 lines)\n{}",
                        l.display(),
                        lines[lines.len().saturating_sub(40)..].join("\n")
                    )
                })
                .collect();
            panic!("timed out waiting for {what}\n{}", tails.join("\n"));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// A plain single-host run's policy bytes: what every spread of the same run must give.
fn plain_policy(dir: &Path, iterations: &str) -> Vec<u8> {
    let out = bin()
        .args([
            "--log-level",
            "warn",
            "start",
            "--env",
            "Swimmer",
            "--workers",
            "2",
            "--max-iterations",
            iterations,
            "--run-dir",
        ])
        .arg(dir)
        .output()
        .unwrap();
    assert!(out.status.success(), "plain run: {}", String::from_utf8_lossy(&out.stderr));
    std::fs::read(dir.join("policy.json")).unwrap()
}

fn wait_exit(child: &mut Child, what: &str, log: &Path) -> std::process::ExitStatus {
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        if let Some(s) = child.try_wait().unwrap() {
            return s;
        }
        assert!(
            Instant::now() < deadline,
            "{what} did not end; its log:\n{}",
            std::fs::read_to_string(log).unwrap_or_default()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// When the first log line containing `what` was written (tracing's RFC 3339 UTC stamp).
fn log_time(log: &str, what: &str) -> Option<std::time::SystemTime> {
    let line = log.lines().find(|l| l.contains(what))?;
    let stamp = line.split_whitespace().next()?; // 2026-12-15T06:25:51.229393Z
    let (date, time) = stamp.strip_suffix('Z')?.split_once('T')?;
    let d: Vec<i64> = date.split('-').map(|x| x.parse().ok()).collect::<Option<_>>()?;
    let (hms, frac) = time.split_once('.')?;
    let t: Vec<i64> = hms.split(':').map(|x| x.parse().ok()).collect::<Option<_>>()?;
    // Days since 1970-01-01 of a proleptic Gregorian date (Howard Hinnant's days_from_civil).
    let (y, m) = if d[1] <= 2 { (d[0] - 1, d[1] + 9) } else { (d[0], d[1] - 3) };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let doy = (153 * m + 2) / 5 + d[2] - 1;
    let days = era * 146_097 + yoe * 365 + yoe / 4 - yoe / 100 + doy - 719_468;
    let secs = days * 86_400 + t[0] * 3600 + t[1] * 60 + t[2];
    let nanos: u32 = format!("{frac:0<9}")[..9].parse().ok()?;
    Some(std::time::UNIX_EPOCH + Duration::new(secs as u64, nanos))
}

/// Whether `tool` is installed.
fn has(tool: &str) -> bool {
    Command::new("sh").args(["-c", &format!("command -v {tool}")]).output().is_ok_and(|o| o.status.success())
}

fn log_of(p: &Path) -> String {
    std::fs::read_to_string(p).unwrap_or_default()
}

#[test]
fn remote_workers_give_the_bytes_of_a_single_host_run() {
    let Some(hosts) = Hosts::up(&["head", "b"]) else { return };
    let tmp = Shared::new("bytes");
    let plain = plain_policy(&tmp.0.join("plain"), "4");
    let listen = format!("tcp/{}:7447", hosts.ip("head"));
    // All workers remote, then a mix of local and remote ones.
    for (local, remote) in [("0", "2"), ("1", "1")] {
        let run = tmp.0.join(format!("run-{local}-{remote}"));
        let (head_log, agent_log) = (tmp.0.join(format!("head-{local}.log")), tmp.0.join(format!("agent-{local}.log")));
        let mut head =
            hosts.head("head", &run, local, &listen, &["--wait-workers", "2", "--max-iterations", "4"], &head_log);
        let mut agent = hosts.agent("b", &listen, remote, &["--name", "b"], &agent_log);
        let st = wait_exit(&mut head, "the head", &head_log);
        assert!(st.success(), "head failed:\n{}\nagent:\n{}", log_of(&head_log), log_of(&agent_log));
        let st = wait_exit(&mut agent, "the agent", &agent_log);
        assert!(st.success(), "agent failed:\n{}", log_of(&agent_log));
        assert!(log_of(&agent_log).contains("the head ended the run"), "{}", log_of(&agent_log));
        assert_eq!(std::fs::read(run.join("policy.json")).unwrap(), plain, "{local} local + {remote} remote workers");
        assert!(hosts.procs("b").is_empty(), "host b keeps processes: {:?}", hosts.procs("b"));
    }
}

#[test]
fn a_host_that_crashes_mid_run_loses_nothing() {
    let Some(hosts) = Hosts::up(&["head", "b"]) else { return };
    let tmp = Shared::new("crash");
    let plain = plain_policy(&tmp.0.join("plain"), "8");
    let listen = format!("tcp/{}:7447", hosts.ip("head"));
    let run = tmp.0.join("run");
    let (head_log, agent_log) = (tmp.0.join("head.log"), tmp.0.join("agent.log"));
    let mut head = hosts.head("head", &run, "1", &listen, &["--wait-workers", "3", "--max-iterations", "8"], &head_log);
    let _agent = Reap(vec![hosts.agent("b", &listen, "2", &[], &agent_log)]);
    wait_for("two iterations", || metrics_lines(&run) >= 2);
    // Every process of host b dies at once (SIGKILL of its PID namespace's init).
    let crashed = std::time::SystemTime::now();
    hosts.fault("crash", "b");
    let st = wait_exit(&mut head, "the head", &head_log);
    assert!(st.success(), "head failed:\n{}", log_of(&head_log));
    let log = log_of(&head_log);
    assert!(log.contains("remote host lost"), "the loss is logged:\n{log}");
    if let Some(seen) = log_time(&log, "remote host lost") {
        // A figure for the closing note and docs/benchmarks.md, not a bound: machines are noisy.
        eprintln!("a crashed host was seen lost after {:?}", seen.duration_since(crashed).unwrap_or_default());
    }
    assert_eq!(std::fs::read(run.join("policy.json")).unwrap(), plain, "the crash changed the result");
    let last = last_metrics(&run);
    assert_eq!(last["failed_evaluations"], 0, "a lost host is not a failed evaluation: {last}");
}

/// The head's host dies whole (the supervisor SIGKILLed with it): its agent stops its workers
/// and exits, leaving nothing behind; `resume` on another host continues the run with a new
/// agent, bit-identically.
#[test]
fn agents_leave_with_their_head_and_a_resume_continues() {
    let Some(hosts) = Hosts::up(&["head", "b", "h2"]) else { return };
    let tmp = Shared::new("leave");
    let plain = plain_policy(&tmp.0.join("plain"), "12");
    let listen = format!("tcp/{}:7447", hosts.ip("head"));
    let run = tmp.0.join("run");
    let (head_log, agent_log) = (tmp.0.join("head.log"), tmp.0.join("agent.log"));
    let _head = Reap(vec![hosts.head("head", &run, "0", &listen, &["--max-iterations", "12"], &head_log)]);
    let _agent = Reap(vec![hosts.agent("b", &listen, "2", &[], &agent_log)]);
    wait_for("an iteration on the remote workers", || metrics_lines(&run) >= 1);
    assert!(hosts.procs("b").len() >= 3, "the agent and its 2 workers run on b: {:?}", hosts.procs("b"));
    // Nobody tells the agent: it sees the link close (or the heartbeat stop) and the head not
    // come back within --rejoin (3 s).
    let crashed = Instant::now();
    hosts.fault("crash", "head");
    wait_for("host b to have no process left", || hosts.procs("b").is_empty());
    eprintln!("host b had no process left {:?} after its head's host died", crashed.elapsed());
    assert!(log_of(&agent_log).contains("the head is gone"), "{}", log_of(&agent_log));
    let done = metrics_lines(&run);
    assert!(done < 12, "the run ended before the crash ({done} iterations)");
    // The run goes on from its checkpoint on another host, with a new agent.
    let listen2 = format!("tcp/{}:7447", hosts.ip("h2"));
    let log2 = tmp.0.join("resume.log");
    let mut head2 = hosts.farm("h2", &["resume", run.to_str().unwrap(), "--workers", "0", "--listen", &listen2], &log2);
    let _agent2 = Reap(vec![hosts.agent("b", &listen2, "2", &[], &tmp.0.join("agent2.log"))]);
    assert!(wait_exit(&mut head2, "the resumed head", &log2).success(), "{}", log_of(&log2));
    assert_eq!(std::fs::read(run.join("policy.json")).unwrap(), plain, "resumed after {done} iterations");
}

#[test]
fn two_runs_on_one_network_do_not_mix() {
    let Some(hosts) = Hosts::up(&["h1", "a1", "h2", "a2"]) else { return };
    let tmp = Shared::new("two");
    let plain = plain_policy(&tmp.0.join("plain"), "4");
    let mut heads = Vec::new();
    let mut agents = Reap(vec![]);
    for (h, a) in [("h1", "a1"), ("h2", "a2")] {
        let listen = format!("tcp/{}:7447", hosts.ip(h));
        let run = tmp.0.join(format!("run-{h}"));
        let log = tmp.0.join(format!("{h}.log"));
        let child = hosts.head(h, &run, "0", &listen, &["--wait-workers", "2", "--max-iterations", "4"], &log);
        heads.push((child, run, log));
        agents.0.push(hosts.agent(a, &listen, "2", &[], &tmp.0.join(format!("{a}.log"))));
    }
    for (mut child, run, log) in heads {
        assert!(wait_exit(&mut child, "a head", &log).success(), "{}", log_of(&log));
        assert_eq!(std::fs::read(run.join("policy.json")).unwrap(), plain);
        let stale = log_of(&log);
        assert!(!stale.contains("refused a remote host"), "{stale}");
    }
}

/// A host cut off (cable out, every packet dropped) or frozen (SIGSTOP) is given up on after the
/// lease and its jobs re-queued; once healed it rejoins with a new session, the old session's
/// late results are dropped, nothing is retired or failed, and the result is the same.
#[test]
fn a_cut_off_or_frozen_host_is_given_up_then_rejoins() {
    let Some(hosts) = Hosts::up(&["head", "b"]) else { return };
    let tmp = Shared::new("heal");
    // Long enough that the head, going on with its one local worker, is still running when the
    // healed host comes back.
    let iterations = "60";
    let plain = plain_policy(&tmp.0.join("plain"), iterations);
    let listen = format!("tcp/{}:7447", hosts.ip("head"));
    for fault in ["drop", "down", "freeze"] {
        if fault == "drop" && !has("nft") {
            eprintln!("skipped the drop case: nft is not installed (apt-get install nftables)");
            continue;
        }
        let run = tmp.0.join(format!("run-{fault}"));
        let (head_log, agent_log) = (tmp.0.join(format!("head-{fault}.log")), tmp.0.join(format!("agent-{fault}.log")));
        let mut head =
            hosts.head("head", &run, "1", &listen, &["--wait-workers", "3", "--max-iterations", iterations], &head_log);
        let _agent = Reap(vec![hosts.agent("b", &listen, "2", &[], &agent_log)]);
        let logs = [head_log.as_path(), agent_log.as_path()];
        wait_showing("two iterations", &logs, || metrics_lines(&run) >= 2);
        let cut = std::time::SystemTime::now();
        hosts.fault(fault, "b");
        wait_showing(&format!("{fault}: the head to give up on host b"), &logs, || {
            log_of(&head_log).contains("remote host lost")
        });
        let lost = log_time(&log_of(&head_log), "remote host lost");
        if fault == "drop" {
            // Silent for longer than the agent's --rejoin (3 s): an address that does not answer
            // is a network that may heal, and the agent waits for it (--unreachable, 60 s).
            std::thread::sleep(Duration::from_secs(5));
        }
        hosts.script(&["heal", "b"]).status().unwrap();
        let healed = std::time::SystemTime::now();
        wait_showing(&format!("{fault}: host b to rejoin"), &logs, || {
            log_of(&head_log).matches("remote host joined").count() >= 2
        });
        let rejoined = log_of(&head_log)
            .lines()
            .filter(|l| l.contains("remote host joined"))
            .nth(1)
            .and_then(|l| log_time(l, "joined"));
        let st = wait_exit(&mut head, "the head", &head_log);
        let log = log_of(&head_log);
        assert!(st.success(), "head failed:\n{log}");
        assert_eq!(std::fs::read(run.join("policy.json")).unwrap(), plain, "{fault}: the result changed");
        let last = last_metrics(&run);
        assert_eq!(last["failed_evaluations"], 0, "{fault}: {last}");
        assert_eq!(last["worker_restarts"], 0, "{fault}: nothing is retired: {last}");
        let agent = log_of(&agent_log);
        assert!(
            !agent.contains("bad message") && !agent.contains("replacement"),
            "{fault}: the agent retired a worker:\n{agent}"
        );
        let since = |t: Option<std::time::SystemTime>, from| t.and_then(|t| t.duration_since(from).ok());
        eprintln!(
            "{fault}: given up on after {:?}; rejoined {:?} after healing",
            since(lost, cut).unwrap_or_default(),
            since(rejoined, healed).unwrap_or_default()
        );
    }
}

/// A one-worker agent `name` on host c, connecting to `connect` with `args`, does not get in: it
/// exits with an error, and its log (in `dir`) says `says`.
fn stranger_is_refused(hosts: &Hosts, dir: &Path, name: &str, connect: &str, args: &[String], says: &str) {
    let log = dir.join(format!("{name}.log"));
    let mut a: Vec<&str> = vec!["host-agent", "--connect", connect, "--workers", "1", "--wait", "3"];
    a.extend(args.iter().map(String::as_str));
    let mut stranger = hosts.farm("c", &a, &log);
    let st = wait_exit(&mut stranger, name, &log);
    assert!(!st.success(), "{name} got in:\n{}", log_of(&log));
    assert!(log_of(&log).contains(says), "{name}:\n{}", log_of(&log));
}

/// Mutual TLS (scripts/certs) and access control: an allowed agent with a certificate of the
/// cluster's CA trains the same bytes; one whose certificate another CA signed, or with no TLS
/// at all, cannot connect; one with a cluster certificate outside `--tls-allow` (under its own
/// name or another's) connects but gets no data through.
#[test]
fn tls_admits_the_cluster_and_refuses_other_certificates() {
    let Some(hosts) = Hosts::up(&["head", "b", "c"]) else { return };
    if !has("openssl") {
        eprintln!("skipped: openssl is not installed (apt-get install openssl)");
        return;
    }
    let tmp = Shared::new("tls");
    let certs = |dir: &str, args: &[&str]| {
        let st = Command::new(root().join("scripts/certs")).arg(tmp.0.join(dir)).args(args).output().unwrap();
        assert!(st.status.success(), "scripts/certs {args:?}: {}", String::from_utf8_lossy(&st.stderr));
    };
    let ip = hosts.ip("head");
    certs("cluster", &["ca"]);
    certs("cluster", &["host", "head", &ip]);
    certs("cluster", &["host", "b"]);
    certs("cluster", &["host", "c"]);
    certs("other", &["ca"]);
    certs("other", &["host", "c"]);
    let dir = |p: &str| tmp.0.join(p).to_str().unwrap().to_string();
    let plain = plain_policy(&tmp.0.join("plain"), "4");
    let listen = format!("tls/{ip}:7447");
    let run = tmp.0.join("run");
    let (head_log, agent_log) = (tmp.0.join("head.log"), tmp.0.join("b.log"));
    let mut head = hosts.head(
        "head",
        &run,
        "0",
        &listen,
        &["--tls-dir", &dir("cluster/head"), "--tls-allow", "b", "--wait-workers", "2", "--max-iterations", "4"],
        &head_log,
    );
    // Strangers first, while the head waits for its workers: none gets in.
    for (name, args) in [
        ("c-other-ca", vec!["--tls-dir".to_string(), dir("other/c")]),
        ("c-not-allowed", vec!["--tls-dir".to_string(), dir("cluster/c")]),
        ("c-posing-as-b", vec!["--tls-dir".to_string(), dir("cluster/c"), "--name".into(), "b".into()]),
        ("c-no-tls", vec![]),
    ] {
        let connect = if args.is_empty() { format!("tcp/{ip}:7447") } else { listen.clone() };
        // Outside the access rules: connected, but not even the run's description comes back.
        let says = if name.starts_with("c-not") || name.starts_with("c-posing") {
            "no run answers"
        } else {
            "cannot reach the head"
        };
        stranger_is_refused(&hosts, &tmp.0, name, &connect, &args, says);
    }
    assert_eq!(metrics_lines(&run), 0, "no iteration ran on the strangers");
    let mut agent = hosts.agent("b", &listen, "2", &["--tls-dir", &dir("cluster/b")], &agent_log);
    assert!(wait_exit(&mut head, "the head", &head_log).success(), "{}\n{}", log_of(&head_log), log_of(&agent_log));
    assert!(wait_exit(&mut agent, "the agent", &agent_log).success(), "{}", log_of(&agent_log));
    assert_eq!(std::fs::read(run.join("policy.json")).unwrap(), plain);
}

/// User/password (`--auth-file`): an agent with its line of the head's dictionary trains the
/// same bytes; a wrong password, a user the head does not know, or no password at all cannot
/// connect.
#[test]
fn a_password_admits_its_host_and_refuses_others() {
    let Some(hosts) = Hosts::up(&["head", "b", "c"]) else { return };
    let tmp = Shared::new("auth");
    let file = |name: &str, text: &str| {
        let p = tmp.0.join(name);
        std::fs::write(&p, text).unwrap();
        p.to_str().unwrap().to_string()
    };
    let dictionary = file("head.auth", "b:right-horse\nd:battery-staple\n");
    let plain = plain_policy(&tmp.0.join("plain"), "4");
    let listen = format!("tcp/{}:7447", hosts.ip("head"));
    let run = tmp.0.join("run");
    let (head_log, agent_log) = (tmp.0.join("head.log"), tmp.0.join("b.log"));
    let mut head = hosts.head(
        "head",
        &run,
        "0",
        &listen,
        &["--auth-file", &dictionary, "--wait-workers", "2", "--max-iterations", "4"],
        &head_log,
    );
    for (name, auth) in [
        ("wrong-password", Some(file("wrong.auth", "b:wrong-horse\n"))),
        ("unknown-user", Some(file("unknown.auth", "e:right-horse\n"))),
        ("no-password", None),
    ] {
        let args: Vec<String> = auth.into_iter().flat_map(|f| ["--auth-file".to_string(), f]).collect();
        stranger_is_refused(&hosts, &tmp.0, name, &listen, &args, "cannot reach the head");
    }
    assert_eq!(metrics_lines(&run), 0, "no iteration ran on the strangers");
    let auth = file("b.auth", "b:right-horse\n");
    let mut agent = hosts.agent("b", &listen, "2", &["--auth-file", &auth], &agent_log);
    assert!(wait_exit(&mut head, "the head", &head_log).success(), "{}\n{}", log_of(&head_log), log_of(&agent_log));
    assert!(wait_exit(&mut agent, "the agent", &agent_log).success(), "{}", log_of(&agent_log));
    assert_eq!(std::fs::read(run.join("policy.json")).unwrap(), plain);
}

/// 2% of host b's packets dropped (nft): TCP and Zenoh's reliability redo them; no job is lost,
/// no host is given up on, and the result is the same.
#[test]
fn two_percent_packet_loss_loses_no_job() {
    let Some(hosts) = Hosts::up(&["head", "b"]) else { return };
    if !has("nft") {
        eprintln!("skipped: nft is not installed (apt-get install nftables)");
        return;
    }
    let tmp = Shared::new("loss");
    let plain = plain_policy(&tmp.0.join("plain"), "20");
    let listen = format!("tcp/{}:7447", hosts.ip("head"));
    let run = tmp.0.join("run");
    let (head_log, agent_log) = (tmp.0.join("head.log"), tmp.0.join("agent.log"));
    hosts.script(&["fault", "loss", "b", "2"]).status().unwrap();
    let mut head =
        hosts.head("head", &run, "0", &listen, &["--wait-workers", "2", "--max-iterations", "20"], &head_log);
    let _agent = Reap(vec![hosts.agent("b", &listen, "2", &[], &agent_log)]);
    assert!(wait_exit(&mut head, "the head", &head_log).success(), "{}", log_of(&head_log));
    assert_eq!(std::fs::read(run.join("policy.json")).unwrap(), plain);
    let log = log_of(&head_log);
    assert!(!log.contains("remote host lost"), "{log}");
    let last = last_metrics(&run);
    assert_eq!((last["failed_evaluations"].as_u64(), last["jobs_requeued"].as_u64()), (Some(0), Some(0)), "{last}");
}

/// An agent and its workers waiting for work use almost no CPU (< 0.2 CPU-seconds in 2 s).
#[test]
fn an_idle_agent_and_its_workers_use_almost_no_cpu() {
    let Some(hosts) = Hosts::up(&["head", "b"]) else { return };
    let tmp = Shared::new("idle");
    let listen = format!("tcp/{}:7447", hosts.ip("head"));
    let (head_log, agent_log) = (tmp.0.join("head.log"), tmp.0.join("agent.log"));
    // The head waits for a third worker that never comes: the agent's two stay idle.
    let _head = Reap(vec![hosts.head("head", &tmp.0.join("run"), "0", &listen, &["--wait-workers", "3"], &head_log)]);
    let _agent = Reap(vec![hosts.agent("b", &listen, "2", &[], &agent_log)]);
    wait_for("the agent to join", || log_of(&head_log).contains("remote host joined"));
    std::thread::sleep(Duration::from_millis(500)); // past the start-up work
    let pids: Vec<u32> = hosts.procs("b").iter().filter_map(|p| p.parse().ok()).collect();
    assert!(pids.len() >= 3, "the agent and its 2 workers: {pids:?}");
    let used = |pids: &[u32]| pids.iter().map(|&p| cpu_seconds(p)).sum::<f64>();
    let before = used(&pids);
    std::thread::sleep(Duration::from_secs(2));
    let cpu = used(&pids) - before;
    eprintln!("idle agent and workers: {cpu:.3} CPU-seconds in 2 s");
    assert!(cpu < 0.2, "{cpu:.3} CPU-seconds in 2 s");
}

/// A Python worker attaches on an agent's host as it would on a head (`--external` slots, the
/// local id the agent logs) and takes part, bit for bit.
#[test]
fn a_python_worker_attaches_on_an_agents_host() {
    let Some(hosts) = Hosts::up(&["head", "b"]) else { return };
    let tmp = Shared::new("attach");
    let plain = plain_policy(&tmp.0.join("plain"), "6");
    let listen = format!("tcp/{}:7447", hosts.ip("head"));
    let run = tmp.0.join("run");
    let (head_log, agent_log, py_log) = (tmp.0.join("head.log"), tmp.0.join("agent.log"), tmp.0.join("py.log"));
    let mut head = hosts.head("head", &run, "0", &listen, &["--wait-workers", "2", "--max-iterations", "6"], &head_log);
    let mut agent = hosts.agent("b", &listen, "1", &["--external", "1"], &agent_log);
    wait_for("the agent's local run id", || log_of(&agent_log).contains("hdca_farm.worker --run "));
    let log = log_of(&agent_log);
    let id = log.split("hdca_farm.worker --run ").nth(1).and_then(|r| r.split_whitespace().next()).unwrap().to_string();
    let py = std::env::var("HDCA_FARM_PYTHON").expect("HDCA_FARM_PYTHON (scripts/test sets it)");
    let _py = Reap(vec![hosts.farm_cmd("b", &[&py, "-m", "hdca_farm.worker", "--run", &id], &py_log)]);
    assert!(wait_exit(&mut head, "the head", &head_log).success(), "{}", log_of(&head_log));
    assert!(wait_exit(&mut agent, "the agent", &agent_log).success(), "{}", log_of(&agent_log));
    assert_eq!(std::fs::read(run.join("policy.json")).unwrap(), plain);
    let log = log_of(&agent_log);
    let attached: u64 = log
        .split("from_attached_workers=")
        .nth(1)
        .and_then(|r| r.split_whitespace().next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("the agent reports what it served:\n{log}"));
    assert!(attached > 0, "the attached Python worker took part:\n{log}\n{}", log_of(&py_log));
}
