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
pub(crate) struct Hosts {
    env: Vec<(String, String)>,
}

static NEXT: AtomicU32 = AtomicU32::new(0);

impl Hosts {
    /// Hosts `names` on a bridge of their own (None, with the reason printed, when this machine
    /// cannot make them).
    pub(crate) fn up(names: &[&str]) -> Option<Hosts> {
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

    pub(crate) fn script(&self, args: &[&str]) -> Command {
        let mut c = Command::new(root().join("tests/netns-hosts.sh"));
        c.args(args).envs(self.env.iter().map(|(k, v)| (k, v)));
        c
    }

    pub(crate) fn ip(&self, host: &str) -> String {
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
pub(crate) struct Shared(pub(crate) PathBuf);

impl Shared {
    pub(crate) fn new(name: &str) -> Shared {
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
    plain_policy_with(dir, iterations, &[])
}

/// [`plain_policy`] with `more` flags.
pub(crate) fn plain_policy_with(dir: &Path, iterations: &str, more: &[&str]) -> Vec<u8> {
    let out = bin()
        .args(["--log-level", "warn", "start", "--env", "Swimmer", "--workers", "2", "--max-iterations", iterations])
        .args(more)
        .arg("--run-dir")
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
pub(crate) fn has(tool: &str) -> bool {
    Command::new("sh").args(["-c", &format!("command -v {tool}")]).output().is_ok_and(|o| o.status.success())
}

pub(crate) fn log_of(p: &Path) -> String {
    std::fs::read_to_string(p).unwrap_or_default()
}

#[test]
fn remote_workers_give_the_bytes_of_a_single_host_run() {
    let Some(hosts) = Hosts::up(&["head", "b"]) else { return };
    let tmp = Shared::new("bytes");
    let plain = plain_policy(&tmp.0.join("plain"), "4");
    // The mixed run also changes [task] arguments, the model file among them: agents build the
    // task the head describes, reading the model at the head's path (here a folder both hosts
    // see; another host needs a copy there).
    let model = tmp.0.join("swimmer-viscous.xml");
    let xml = std::fs::read_to_string(hdca_tasks::models_dir().join("swimmer.xml")).unwrap();
    std::fs::write(&model, xml.replace("viscosity=\"0.1\"", "viscosity=\"0.2\"")).unwrap();
    let cfg = tmp.0.join("task.toml");
    let text =
        format!("[task]\nname = \"Swimmer\"\nxml_file = {:?}\nctrl_cost_weight = 0.5\n", model.to_str().unwrap());
    std::fs::write(&cfg, text).unwrap();
    let cfg = cfg.to_str().unwrap();
    let plain_args = plain_policy_with(&tmp.0.join("plain-args"), "4", &["--config", cfg]);
    assert_ne!(plain_args, plain, "the [task] arguments changed nothing");
    let listen = format!("tcp/{}:7447", hosts.ip("head"));
    // All workers remote, then a mix of local and remote ones.
    for (local, remote, more, expect) in [("0", "2", vec![], &plain), ("1", "1", vec!["--config", cfg], &plain_args)] {
        let run = tmp.0.join(format!("run-{local}-{remote}"));
        let (head_log, agent_log) = (tmp.0.join(format!("head-{local}.log")), tmp.0.join(format!("agent-{local}.log")));
        let mut flags = vec!["--wait-workers", "2", "--max-iterations", "4"];
        flags.extend(more);
        let mut head = hosts.head("head", &run, local, &listen, &flags, &head_log);
        let mut agent = hosts.agent("b", &listen, remote, &["--name", "b"], &agent_log);
        let st = wait_exit(&mut head, "the head", &head_log);
        assert!(st.success(), "head failed:\n{}\nagent:\n{}", log_of(&head_log), log_of(&agent_log));
        let st = wait_exit(&mut agent, "the agent", &agent_log);
        assert!(st.success(), "agent failed:\n{}", log_of(&agent_log));
        assert!(log_of(&agent_log).contains("the head ended the run"), "{}", log_of(&agent_log));
        assert!(std::fs::read(run.join("policy.json")).unwrap() == *expect, "{local} local + {remote} remote workers");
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
    // A listed user (d) may use only its own keys: its puts on b's results key never reach the
    // head, those on its own do (and are dropped: no such session), and a hello in b's name
    // never joins (its token under b's name is denied).
    let d_log = tmp.0.join("d.log");
    let _d = Reap(vec![hosts.client("c", "other-user", &listen, &[("HDCA_TEST_USER", "d:battery-staple")], &d_log)]);
    wait_showing("user d's puts and hello", &[head_log.as_path(), d_log.as_path()], || log_of(&d_log).contains("done"));
    let auth = file("b.auth", "b:right-horse\n");
    let mut agent = hosts.agent("b", &listen, "2", &["--auth-file", &auth], &agent_log);
    assert!(wait_exit(&mut head, "the head", &head_log).success(), "{}\n{}", log_of(&head_log), log_of(&agent_log));
    assert!(wait_exit(&mut agent, "the agent", &agent_log).success(), "{}", log_of(&agent_log));
    assert_eq!(std::fs::read(run.join("policy.json")).unwrap(), plain);
    let log = log_of(&head_log);
    assert_eq!(log.matches("remote host joined").count(), 1, "only b joined, not d in b's name:\n{log}");
    let dropped = last_metrics(&run)["workers"]["remote_dropped"].as_u64();
    assert_eq!(dropped, Some(5), "d's 5 puts on its own key, none of its 10 on b's:\n{log}");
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

/// A user's own Gymnasium class, for the `gym:module:Class` tests: a point mass pushed in the
/// plane, rewarded for staying near 0, cut off at 200 steps.
const POINT_ENV: &str = r#"
import gymnasium as gym
import numpy as np


class Point(gym.Env):
    def __init__(self):
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (4,), np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float64)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.v, self.t = self.np_random.uniform(-1, 1, 2), np.zeros(2), 0
        return np.concatenate([self.x, self.v]), {}

    def step(self, a):
        self.v = self.v + 0.1 * np.asarray(a, dtype=np.float64)
        self.x = self.x + 0.1 * self.v
        self.t += 1
        return np.concatenate([self.x, self.v]), -float(self.x @ self.x), False, self.t >= 200, {}
"#;

/// A Python-only task across hosts: the agent probes the head's `gym:` task with its own Python,
/// spawns Python workers for it, and the run gives the bytes of a single-host run with Python
/// workers: a registered Gymnasium id, and a user's `module:Class` that the agent's host has on
/// its PYTHONPATH. A host without that module is refused at join time, with exit 2 and a message
/// that names the task and the module, while the run goes on.
#[test]
fn a_gym_task_runs_on_an_agents_python_workers_with_the_single_host_bytes() {
    let Some(hosts) = Hosts::up(&["head", "b", "c"]) else { return };
    let tmp = Shared::new("gym");
    let modules = tmp.0.join("modules");
    std::fs::create_dir_all(&modules).unwrap();
    std::fs::write(modules.join("point_env.py"), POINT_ENV).unwrap();
    let pythonpath = match std::env::var("PYTHONPATH") {
        Ok(p) if !p.is_empty() => format!("{}:{p}", modules.display()),
        _ => modules.display().to_string(),
    };
    let with_path = format!("PYTHONPATH={pythonpath}");
    let exe = env!("CARGO_BIN_EXE_hdca-farm");
    for (k, env) in ["gym:LunarLanderContinuous-v3", "gym:point_env:Point"].into_iter().enumerate() {
        let plain_dir = tmp.0.join(format!("plain-{k}"));
        let out = bin()
            .env("PYTHONPATH", &pythonpath)
            .args([
                "--log-level",
                "warn",
                "start",
                "--env",
                env,
                "--workers",
                "2",
                "--max-iterations",
                "3",
                "--run-dir",
            ])
            .arg(&plain_dir)
            .output()
            .unwrap();
        assert!(out.status.success(), "plain {env}: {}", String::from_utf8_lossy(&out.stderr));
        let plain = std::fs::read(plain_dir.join("policy.json")).unwrap();
        let listen = format!("tcp/{}:{}", hosts.ip("head"), 7447 + k);
        let run = tmp.0.join(format!("run-{k}"));
        let (head_log, b_log, c_log) =
            (tmp.0.join(format!("head-{k}.log")), tmp.0.join(format!("b-{k}.log")), tmp.0.join(format!("c-{k}.log")));
        let run_s = run.to_str().unwrap();
        let head_args = [
            "env",
            &with_path,
            exe,
            "start",
            "--env",
            env,
            "--workers",
            "0",
            "--listen",
            &listen,
            "--wait-workers",
            "2",
            "--max-iterations",
            "3",
            "--run-dir",
            run_s,
        ];
        let mut head = hosts.farm_cmd("head", &head_args, &head_log);
        if env.contains("point_env") {
            // Host c lacks the module: refused before it joins, not left waiting.
            let mut c = hosts.farm_cmd("c", &[exe, "host-agent", "--connect", &listen, "--workers", "2"], &c_log);
            let st = wait_exit(&mut c, "the agent without the module", &c_log);
            let said = log_of(&c_log);
            assert_eq!(st.code(), Some(2), "{said}");
            assert!(said.contains("gym:point_env:Point cannot be made on this host"), "{said}");
            assert!(said.contains("No module named 'point_env'"), "the reason, from this host's Python: {said}");
            assert_eq!(metrics_lines(&run), 0, "nothing ran without workers");
        }
        let agent_args = ["env", &with_path, exe, "host-agent", "--connect", &listen, "--workers", "2"];
        let mut agent = hosts.farm_cmd("b", &agent_args, &b_log);
        assert!(wait_exit(&mut head, "the head", &head_log).success(), "{}\n{}", log_of(&head_log), log_of(&b_log));
        assert!(wait_exit(&mut agent, "the agent", &b_log).success(), "{}", log_of(&b_log));
        assert!(log_of(&b_log).contains(&format!("task={env}")), "{}", log_of(&b_log));
        assert_eq!(std::fs::read(run.join("policy.json")).unwrap(), plain, "{env}");
    }
}

impl Hosts {
    /// This test binary's [`zenoh_client`] inside `host`, playing `role` against the head at
    /// `connect`, with `vars` in its environment, its output to `log`.
    fn client(&self, host: &str, role: &str, connect: &str, vars: &[(&str, &str)], log: &Path) -> Child {
        let f = std::fs::File::create(log).unwrap();
        self.script(&["on", host])
            .arg(std::env::current_exe().unwrap())
            .args(["remote::zenoh_client", "--exact", "--nocapture", "--test-threads", "1"])
            .env("HDCA_TEST_CLIENT", role)
            .env("HDCA_TEST_CONNECT", connect)
            .envs(vars.iter().copied())
            .stdout(Stdio::from(f.try_clone().unwrap()))
            .stderr(Stdio::from(f))
            .spawn()
            .unwrap()
    }

    /// The pids of `host`'s worker processes (`hdca-farm worker ...`), leaving out its agent.
    fn workers(&self, host: &str) -> Vec<i32> {
        self.procs(host)
            .iter()
            .filter_map(|p| p.parse::<i32>().ok())
            .filter(|p| {
                let cmd = std::fs::read(format!("/proc/{p}/cmdline")).unwrap_or_default();
                cmd.split(|&b| b == 0).nth(1) == Some(b"worker".as_slice())
            })
            .collect()
    }
}

/// `key=N` from the last line of `log` that has it (what a [`zenoh_client`] reports).
fn reported(log: &Path, key: &str) -> Option<u64> {
    let text = log_of(log);
    let pat = format!("{key}=");
    text.lines()
        .rev()
        .find_map(|l| l.split_whitespace().find_map(|w| w.strip_prefix(pat.as_str())).and_then(|n| n.parse().ok()))
}

/// Not a test by itself: a Zenoh client that the tests below run inside a namespace host
/// ([`Hosts::client`]: this binary with `remote::zenoh_client --exact`, HDCA_TEST_CLIENT
/// naming its part), to play what no hdca-farm process does: a host that joins and never
/// answers, a rogue publisher, a second describe responder, a hello with unbounded numbers.
/// Without HDCA_TEST_CLIENT it does nothing.
#[test]
fn zenoh_client() {
    let Ok(role) = std::env::var("HDCA_TEST_CLIENT") else { return };
    client::run(&role);
}

mod client {
    use std::collections::BTreeSet;
    use std::io::Write;
    use std::sync::atomic::{AtomicU64, Ordering};
    use std::sync::{Arc, Mutex};
    use std::time::{Duration, Instant};

    use hdca_proto::frames::{decode_batch, encode_batch};
    use hdca_proto::*;
    use hdca_remote::zenoh::qos::CongestionControl;
    use hdca_remote::zenoh::query::ConsolidationMode;
    use hdca_remote::zenoh::{self, Wait};
    use serde_json::{Value, json};

    fn var(k: &str) -> String {
        std::env::var(k).unwrap_or_else(|_| panic!("{k} is not set"))
    }

    fn say(line: &str) {
        println!("{line}");
        let _ = std::io::stdout().flush();
    }

    /// A client session to the head (plain TCP, or HDCA_TEST_USER's `user:password`).
    fn open() -> zenoh::Session {
        let mut c = zenoh::Config::default();
        let mut set = |k: &str, v: Value| c.insert_json5(k, &v.to_string()).unwrap();
        set("mode", "client".into());
        set("connect/endpoints", json!([var("HDCA_TEST_CONNECT")]));
        set("scouting/multicast/enabled", false.into());
        set("scouting/gossip/enabled", false.into());
        if let Ok(up) = std::env::var("HDCA_TEST_USER") {
            let (u, p) = up.split_once(':').unwrap();
            set("transport/auth/usrpwd/user", u.into());
            set("transport/auth/usrpwd/password", p.into());
        }
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            match zenoh::open(c.clone()).wait() {
                Ok(s) => return s,
                Err(e) if Instant::now() > deadline => panic!("cannot reach the head: {e}"),
                Err(_) => std::thread::sleep(Duration::from_millis(200)),
            }
        }
    }

    /// The run's description, as the head answers `hdca/*/describe`.
    fn describe(s: &zenoh::Session) -> Value {
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            let replies = s
                .get("hdca/*/describe")
                .consolidation(ConsolidationMode::None)
                .timeout(Duration::from_secs(2))
                .wait()
                .unwrap();
            while let Ok(r) = replies.recv() {
                if let Ok(sample) = r.result()
                    && let Ok(d) = serde_json::from_slice::<Value>(&sample.payload().to_bytes())
                    && d["format"] == "hdca-farm-remote"
                {
                    return d;
                }
            }
            assert!(Instant::now() < deadline, "no run answers");
            std::thread::sleep(Duration::from_millis(200));
        }
    }

    /// The head's answer to `hello`.
    fn join(s: &zenoh::Session, run: &str, hello: &str) -> Value {
        let replies = s
            .get(format!("hdca/{run}/join"))
            .payload(hello.to_string())
            .consolidation(ConsolidationMode::None)
            .timeout(Duration::from_secs(10))
            .wait()
            .unwrap();
        let reply = replies.recv().expect("an answer to the join");
        serde_json::from_slice(&reply.result().expect("an answer").payload().to_bytes()).unwrap()
    }

    fn hello(d: &Value, name: &str, session: u64, workers: Value) -> Value {
        json!({"protocol": PROTOCOL_VERSION, "session": session, "name": name, "workers": workers,
            "task": d["task"], "reference": d["reference"]})
    }

    /// The (name, session) of every host token of `run` there now.
    fn hosts(s: &zenoh::Session, run: &str) -> Vec<(String, u64)> {
        let replies =
            s.liveliness().get(format!("hdca/{run}/hosts/*/*")).timeout(Duration::from_secs(2)).wait().unwrap();
        let mut out = Vec::new();
        while let Ok(r) = replies.recv() {
            if let Ok(sample) = r.result() {
                let parts: Vec<&str> = sample.key_expr().as_str().split('/').collect();
                if let (Some(n), Some(Ok(sid))) = (parts.get(3), parts.get(4).map(|p| p.parse())) {
                    out.push((n.to_string(), sid));
                }
            }
        }
        out
    }

    fn put(s: &zenoh::Session, key: &str, bytes: Vec<u8>) {
        s.put(key, bytes).congestion_control(CongestionControl::Block).wait().unwrap();
    }

    pub fn run(role: &str) {
        let s = open();
        let d = describe(&s);
        let run = d["run_id"].as_str().unwrap().to_string();
        say(&format!("run {run}"));
        match role {
            // Joins with two workers and a token that stays, takes every job, answers none.
            "silent" => {
                let sid = 4242 + std::process::id() as u64;
                let me = format!("hdca/{run}/hosts/silent/{sid}");
                let _token = s.liveliness().declare_token(&me).wait().unwrap();
                let jobs = Arc::new(AtomicU64::new(0));
                let j = jobs.clone();
                let _inbox = s
                    .declare_subscriber(format!("{me}/in"))
                    .callback(move |sample| {
                        let batch = decode_batch::<InHeader>(&sample.payload().to_bytes()).unwrap_or_default();
                        j.fetch_add(batch.iter().filter(|(h, _)| h.kind == MSG_JOB).count() as u64, Ordering::Relaxed);
                    })
                    .wait()
                    .unwrap();
                let answer = join(&s, &run, &hello(&d, "silent", sid, json!(2)).to_string());
                say(&format!("joined {answer}"));
                let mut said = 0;
                loop {
                    let n = jobs.load(Ordering::Relaxed);
                    if n != said {
                        say(&format!("swallowed jobs={n}"));
                        said = n;
                    }
                    std::thread::sleep(Duration::from_millis(100));
                }
            }
            // Hellos with numbers (and sizes) out of bounds; prints each answer.
            "hellos" => {
                let long = "x".repeat(65);
                let mut big = hello(&d, "big", 3, json!(2));
                big["padding"] = json!("p".repeat(5000));
                for (label, h) in [
                    ("max", hello(&d, "max", 1, json!(u64::MAX))),
                    ("zero", hello(&d, "zero", 2, json!(0))),
                    ("past-limit", hello(&d, "many", 4, json!(257))),
                    ("long-name", hello(&d, &long, 5, json!(2))),
                    ("big", big),
                    ("negative", hello(&d, "neg", 6, json!(-1))),
                ] {
                    let a = join(&s, &run, &h.to_string());
                    say(&format!("hello {label}: accepted={} why={}", a["accepted"], a["why"]));
                }
                // More than a u64 (serde_json's values cannot hold it: written out).
                let text = hello(&d, "huge", 7, json!(0)).to_string();
                let a = join(&s, &run, &text.replace("\"workers\":0", "\"workers\":18446744073709551616"));
                say(&format!("hello past-u64: accepted={} why={}", a["accepted"], a["why"]));
                say("done");
            }
            // Puts what is not the farm's on an honest host's keys: its results key (13 bytes,
            // a batch claiming 2^64-1 messages, bad messages for the very jobs it holds, read
            // off its inbox), its inbox (junk, jobs without their policy, unknown kinds),
            // another name's key with its session, and a token of its session under another
            // name, declared and dropped. HDCA_TEST_ROUNDS rounds (20).
            "rogue" => {
                let honest = loop {
                    if let Some(h) = hosts(&s, &run).into_iter().find(|(n, _)| n != "rogue") {
                        break h;
                    }
                    std::thread::sleep(Duration::from_millis(100));
                };
                let host = format!("hdca/{run}/hosts/{}/{}", honest.0, honest.1);
                say(&format!("honest host {host}"));
                let seen: Arc<Mutex<BTreeSet<(u64, u64)>>> = Arc::default();
                let seen2 = seen.clone();
                let _spy = s
                    .declare_subscriber(format!("{host}/in"))
                    .callback(move |sample| {
                        for (h, _) in decode_batch::<InHeader>(&sample.payload().to_bytes()).unwrap_or_default() {
                            if h.kind == MSG_JOB {
                                seen2.lock().unwrap().insert((h.job_id, h.iteration));
                            }
                        }
                    })
                    .wait()
                    .unwrap();
                // First, while the run is surely on: batches far past what the head's links take
                // (crates/hdca-remote, max_inbound_bytes), which Zenoh must drop as they arrive.
                let oversized = 2u64;
                for _ in 0..oversized {
                    put(&s, &format!("{host}/out"), vec![0xab; super::OVERSIZED_BYTES]);
                }
                say(&format!("oversized sent={oversized}"));
                let rounds: u64 = std::env::var("HDCA_TEST_ROUNDS").map_or(20, |r| r.parse().unwrap());
                let (mut junk, mut forged, mut inbox, mut other, mut tokens) = (0u64, 0u64, 0u64, 0u64, 0u64);
                for _ in 0..rounds {
                    put(&s, &format!("{host}/out"), b"not a batch!!".to_vec()); // 13 bytes
                    put(&s, &format!("{host}/out"), [u64::MAX.to_le_bytes(), [0; 8]].concat());
                    junk += 2;
                    let ids: Vec<(u64, u64)> = seen.lock().unwrap().iter().rev().take(16).copied().collect();
                    let base = OutHeader { protocol: PROTOCOL_VERSION, ..Default::default() };
                    let mut bad: Vec<(OutHeader, Vec<u64>)> = Vec::new();
                    for &(job_id, iteration) in &ids {
                        bad.push((OutHeader { kind: 99, job_id, iteration, ..base }, vec![]));
                        // A result whose words do not add up to its header's.
                        bad.push((OutHeader { kind: MSG_RESULT, job_id, iteration, n_rollouts: 3, ..base }, vec![1]));
                        // Another protocol.
                        bad.push((OutHeader { kind: MSG_RESULT, job_id, iteration, protocol: 9999, ..base }, vec![]));
                    }
                    if !bad.is_empty() {
                        forged += bad.len() as u64;
                        put(&s, &format!("{host}/out"), encode_batch(&bad));
                    }
                    let job = InHeader {
                        protocol: PROTOCOL_VERSION,
                        kind: MSG_JOB,
                        version: 999_999,
                        job_id: 1 << 40,
                        n_seeds: 1,
                        ..Default::default()
                    };
                    let odd = InHeader { protocol: PROTOCOL_VERSION, kind: 77, ..Default::default() };
                    let bad_policy = InHeader {
                        protocol: PROTOCOL_VERSION,
                        kind: MSG_POLICY,
                        version: 999_998,
                        n_params: 1,
                        ..Default::default()
                    };
                    put(&s, &format!("{host}/in"), b"not a batch!!".to_vec());
                    put(
                        &s,
                        &format!("{host}/in"),
                        encode_batch(&[(job, vec![7]), (odd, vec![]), (bad_policy, vec![0])]),
                    );
                    inbox += 4;
                    put(&s, &format!("hdca/{run}/hosts/rogue/{}/out", honest.1), b"not a batch!!".to_vec());
                    other += 1;
                    let t =
                        s.liveliness().declare_token(format!("hdca/{run}/hosts/rogue/{}", honest.1)).wait().unwrap();
                    std::thread::sleep(Duration::from_millis(50));
                    t.undeclare().wait().unwrap();
                    tokens += 1;
                    std::thread::sleep(Duration::from_millis(50));
                }
                say(&format!(
                    "done junk={junk} forged={forged} inbox={inbox} other_name={other} tokens={tokens} jobs_seen={}",
                    seen.lock().unwrap().len()
                ));
            }
            // With HDCA_TEST_USER: puts junk on host b's results key (which its user may not
            // use) and on its own, and says hello in b's name with a token under b's name.
            "other-user" => {
                let (me, _) =
                    var("HDCA_TEST_USER").split_once(':').map(|(u, p)| (u.to_string(), p.to_string())).unwrap();
                for _ in 0..10 {
                    put(&s, &format!("hdca/{run}/hosts/b/777/out"), b"not a batch!!".to_vec());
                }
                for _ in 0..5 {
                    put(&s, &format!("hdca/{run}/hosts/{me}/778/out"), b"not a batch!!".to_vec());
                }
                let _token = s.liveliness().declare_token(format!("hdca/{run}/hosts/b/779")).wait().unwrap();
                let a = join(&s, &run, &hello(&d, "b", 779, json!(2)).to_string());
                say(&format!("posing as b: {a}"));
                say("done others=10 own=5");
                loop {
                    std::thread::sleep(Duration::from_secs(1));
                }
            }
            // A second run answering describe: a copy of the real one's description, under run
            // id f00dfeed, on that run's key.
            "describe" => {
                let mut fake = d.clone();
                fake["run_id"] = json!("f00dfeed");
                let text = fake.to_string();
                let _q = s
                    .declare_queryable("hdca/f00dfeed/describe")
                    .callback(move |q| {
                        let _ = q.reply("hdca/f00dfeed/describe", text.clone()).wait();
                    })
                    .wait()
                    .unwrap();
                say("answering as f00dfeed");
                loop {
                    std::thread::sleep(Duration::from_secs(1));
                }
            }
            r => panic!("no client role {r}"),
        }
    }
}

/// The head with `HDCA_FARM_JOB_DEADLINE=secs` (a remote host's deadline is twice it).
fn head_with_deadline(
    hosts: &Hosts,
    run: &Path,
    local: &str,
    listen: &str,
    more: &[&str],
    secs: &str,
    log: &Path,
) -> Child {
    let run = run.to_str().unwrap();
    let mut args = vec![env!("CARGO_BIN_EXE_hdca-farm"), "start", "--env", "Swimmer", "--workers", local];
    args.extend(["--listen", listen, "--run-dir", run]);
    args.extend(more);
    let f = std::fs::File::create(log).unwrap();
    hosts
        .script(&["on", "head"])
        .args(&args)
        .env("HDCA_FARM_JOB_DEADLINE", secs)
        .stdout(Stdio::from(f.try_clone().unwrap()))
        .stderr(Stdio::from(f))
        .spawn()
        .unwrap()
}

/// A host that joins and then never answers, while its link and token stay up (a Zenoh client
/// of this test's own, [`zenoh_client`] "silent"), is given up on at its job deadline: its jobs
/// go to the other workers, and the run finishes with the single-host bytes.
#[test]
fn a_host_that_joins_and_never_answers_is_given_up() {
    let Some(hosts) = Hosts::up(&["head", "b", "c"]) else { return };
    let tmp = Shared::new("silent");
    let plain = plain_policy(&tmp.0.join("plain"), "6");
    let listen = format!("tcp/{}:7447", hosts.ip("head"));
    let run = tmp.0.join("run");
    let (head_log, agent_log, silent_log) = (tmp.0.join("head.log"), tmp.0.join("b.log"), tmp.0.join("silent.log"));
    // 1 local worker, 1 on b, 2 claimed by the silent host: the first iteration waits for all.
    let mut head = head_with_deadline(
        &hosts,
        &run,
        "1",
        &listen,
        &["--wait-workers", "4", "--max-iterations", "6"],
        "3",
        &head_log,
    );
    let _silent = Reap(vec![hosts.client("c", "silent", &listen, &[], &silent_log)]);
    let _agent = Reap(vec![hosts.agent("b", &listen, "1", &[], &agent_log)]);
    let logs = [head_log.as_path(), agent_log.as_path(), silent_log.as_path()];
    wait_showing("the silent host to be given up on", &logs, || {
        log_of(&head_log).contains("no answer within the job deadline")
    });
    let st = wait_exit(&mut head, "the head", &head_log);
    let log = log_of(&head_log);
    assert!(st.success(), "head failed:\n{log}");
    assert_eq!(std::fs::read(run.join("policy.json")).unwrap(), plain, "the silent host changed the result");
    let last = last_metrics(&run);
    assert_eq!(last["failed_evaluations"], 0, "{last}");
    let swallowed = reported(&silent_log, "jobs").unwrap_or(0);
    assert!(swallowed > 0, "the silent host was sent jobs:\n{}", log_of(&silent_log));
    let given_up = log.lines().find(|l| l.contains("remote host lost") && l.contains("host=silent"));
    let given_up = given_up.unwrap_or_else(|| panic!("the silent host is given up on:\n{log}"));
    assert!(given_up.contains("no answer within the job deadline"), "{given_up}");
    eprintln!("the silent host swallowed {swallowed} jobs; they were re-queued and the bytes matched\n{given_up}");
}

/// The head gives up on a host whose link stays up (its workers stopped, SIGSTOP, past twice the
/// job deadline): the agent learns it from the head's roster, joins again with a new session,
/// and once its workers go on the run finishes with the single-host bytes.
#[test]
fn a_host_the_head_gives_up_on_learns_it_and_rejoins() {
    let Some(hosts) = Hosts::up(&["head", "b"]) else { return };
    let tmp = Shared::new("forgot");
    let iterations = "60";
    let plain = plain_policy(&tmp.0.join("plain"), iterations);
    let listen = format!("tcp/{}:7447", hosts.ip("head"));
    let run = tmp.0.join("run");
    let (head_log, agent_log) = (tmp.0.join("head.log"), tmp.0.join("agent.log"));
    let mut head = head_with_deadline(
        &hosts,
        &run,
        "1",
        &listen,
        &["--wait-workers", "3", "--max-iterations", iterations],
        "3",
        &head_log,
    );
    let _agent = Reap(vec![hosts.agent("b", &listen, "2", &[], &agent_log)]);
    let logs = [head_log.as_path(), agent_log.as_path()];
    wait_showing("two iterations", &logs, || metrics_lines(&run) >= 2);
    let workers = hosts.workers("b");
    assert_eq!(workers.len(), 2, "host b's workers: {workers:?} of {:?}", hosts.procs("b"));
    let signal = |s| {
        for &p in &workers {
            nix::sys::signal::kill(nix::unistd::Pid::from_raw(p), s).unwrap();
        }
    };
    signal(nix::sys::signal::Signal::SIGSTOP);
    wait_showing("the head to give up on host b", &logs, || {
        log_of(&head_log).contains("no answer within the job deadline")
    });
    wait_showing("host b to rejoin", &logs, || log_of(&head_log).matches("remote host joined").count() >= 2);
    signal(nix::sys::signal::Signal::SIGCONT);
    let st = wait_exit(&mut head, "the head", &head_log);
    assert!(st.success(), "head failed:\n{}", log_of(&head_log));
    assert_eq!(std::fs::read(run.join("policy.json")).unwrap(), plain, "the result changed");
    assert_eq!(last_metrics(&run)["failed_evaluations"], 0);
    let agent = log_of(&agent_log);
    assert!(agent.contains("the head no longer serves this session"), "{agent}");
}

/// The rogue's batches past the head's limit: 192 MiB each, which a head holding them whole
/// (Zenoh's default limit is 1 GiB) would show in its peak memory at least once, and twice with
/// the copy it decodes.
const OVERSIZED_BYTES: usize = 192 << 20;

/// The peak resident memory (VmHWM, KiB) of the hdca-farm process below `child` (a namespace
/// host's nsenter, whose child it is), while it runs.
fn farm_peak_kib(child: &Child) -> Option<u64> {
    let mut pid = child.id();
    for _ in 0..3 {
        let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
        if status.lines().next().is_some_and(|l| l.contains("hdca-farm")) {
            return status
                .lines()
                .find_map(|l| l.strip_prefix("VmHWM:"))
                .and_then(|v| v.split_whitespace().next()?.parse().ok());
        }
        let kids = std::fs::read_to_string(format!("/proc/{pid}/task/{pid}/children")).ok()?;
        pid = kids.split_whitespace().next()?.parse().ok()?;
    }
    None
}

/// A rogue client on the network puts what is not the farm's on an honest host's keys: junk and
/// bad messages for the very jobs the host holds on its results key, junk on its inbox, its
/// session under another name, a token of its session under another name, and batches far past
/// the head's message limit. Every one is dropped (and counted, those that arrive whole); the
/// oversized ones never make the head hold them; the host keeps its place, and the run gives the
/// single-host bytes.
#[test]
fn rogue_messages_on_a_hosts_keys_cost_it_nothing() {
    let Some(hosts) = Hosts::up(&["head", "b", "c"]) else { return };
    let tmp = Shared::new("rogue");
    let iterations = "30";
    let plain = plain_policy(&tmp.0.join("plain"), iterations);
    let listen = format!("tcp/{}:7447", hosts.ip("head"));
    let run = tmp.0.join("run");
    let (head_log, agent_log, rogue_log) = (tmp.0.join("head.log"), tmp.0.join("b.log"), tmp.0.join("rogue.log"));
    let mut head =
        hosts.head("head", &run, "0", &listen, &["--wait-workers", "2", "--max-iterations", iterations], &head_log);
    let mut agent = hosts.agent("b", &listen, "2", &[], &agent_log);
    let logs = [head_log.as_path(), agent_log.as_path(), rogue_log.as_path()];
    wait_showing("an iteration", &logs, || metrics_lines(&run) >= 1);
    let mut rogue = hosts.client("c", "rogue", &listen, &[], &rogue_log);
    // The head's peak memory, read until the rogue is done (VmHWM only grows).
    let mut head_peak = None;
    while rogue.try_wait().unwrap().is_none() {
        head_peak = farm_peak_kib(&head).or(head_peak);
        std::thread::sleep(Duration::from_millis(100));
    }
    let st = wait_exit(&mut rogue, "the rogue client", &rogue_log);
    assert!(st.success(), "{}", log_of(&rogue_log));
    let during = head.try_wait().unwrap().is_none();
    let st = wait_exit(&mut head, "the head", &head_log);
    let log = log_of(&head_log);
    assert!(st.success(), "head failed:\n{log}");
    assert!(wait_exit(&mut agent, "the agent", &agent_log).success(), "{}", log_of(&agent_log));
    assert_eq!(std::fs::read(run.join("policy.json")).unwrap(), plain, "the rogue changed the result");
    assert!(!log.contains("remote host lost"), "the honest host lost its place:\n{log}");
    assert_eq!(log.matches("remote host joined").count(), 1, "{log}");
    let last = last_metrics(&run);
    assert_eq!(last["failed_evaluations"], 0, "{last}");
    let n = |k| reported(&rogue_log, k).unwrap_or_else(|| panic!("{k}:\n{}", log_of(&rogue_log)));
    let (junk, forged, inbox, other) = (n("junk"), n("forged"), n("inbox"), n("other_name"));
    let dropped = last["workers"]["remote_dropped"].as_u64().unwrap();
    let agent_dropped = reported(&agent_log, "dropped").unwrap_or(0);
    eprintln!(
        "injected: {junk} junk batches, {forged} bad messages for held jobs, {inbox} on the inbox, {other} under another \
         name, {} tokens; the head dropped {dropped}, the agent {agent_dropped}; bytes matched",
        n("tokens")
    );
    // The oversized batches came first, while the run was on (an iteration had passed and 30
    // are asked for): had the head held one whole, its peak would be past 192 MiB.
    let peak = head_peak.expect("the head's peak memory was read while it ran");
    eprintln!("{} oversized batches of {} MiB; the head's peak RSS {peak} KiB", n("sent"), OVERSIZED_BYTES >> 20);
    assert!(peak < (OVERSIZED_BYTES as u64 >> 10) / 2, "the head held an oversized batch: peak RSS {peak} KiB");
    if during {
        // Everything came while the run was on: each junk batch and each one under another
        // name is counted (a bad message for a job answered since is stale, not counted).
        assert!(dropped >= junk + other, "{dropped} dropped of {junk} + {other}:\n{log}");
        assert!(agent_dropped >= inbox, "the agent dropped {agent_dropped} of {inbox}:\n{}", log_of(&agent_log));
    } else {
        eprintln!("the run ended before the rogue did: its counts are not checked");
    }
}

/// A hello whose numbers are out of bounds (2^64-1 workers, 0, past the agents' limit, more than
/// a u64, negative), or whose name or size is, is refused with the reason.
#[test]
fn a_hello_with_unbounded_numbers_is_refused() {
    let Some(hosts) = Hosts::up(&["head", "c"]) else { return };
    let tmp = Shared::new("hello");
    let listen = format!("tcp/{}:7447", hosts.ip("head"));
    let (head_log, client_log) = (tmp.0.join("head.log"), tmp.0.join("hellos.log"));
    let _head = Reap(vec![hosts.head("head", &tmp.0.join("run"), "0", &listen, &["--wait-workers", "1"], &head_log)]);
    let mut c = hosts.client("c", "hellos", &listen, &[], &client_log);
    assert!(wait_exit(&mut c, "the client", &client_log).success(), "{}", log_of(&client_log));
    let out = log_of(&client_log);
    eprintln!("{}", out.lines().filter(|l| l.starts_with("hello ")).collect::<Vec<_>>().join("\n"));
    for (label, says) in [
        ("max", "18446744073709551615 workers (a host serves 1 to 256)"),
        ("zero", "0 workers"),
        ("past-limit", "257 workers"),
        ("long-name", "a host name is 1 to 64"),
        ("big", "(at most 4096)"),
        ("negative", "not the farm's JSON"),
        ("past-u64", "not the farm's JSON"),
    ] {
        let line = out
            .lines()
            .find(|l| l.starts_with(&format!("hello {label}:")))
            .unwrap_or_else(|| panic!("{label}:\n{out}"));
        assert!(line.contains("accepted=false") && line.contains(says), "{label}: {line}");
    }
    let log = log_of(&head_log);
    assert!(!log.contains("remote host joined"), "{log}");
}

/// Two runs answer describe at the endpoint (the head's and a second responder's): an agent
/// without --run refuses, naming both (exit 2); with --run it joins the one named, and the run
/// gives the single-host bytes.
#[test]
fn an_agent_joins_only_the_run_it_is_pointed_at() {
    let Some(hosts) = Hosts::up(&["head", "b", "c"]) else { return };
    let tmp = Shared::new("describe");
    let plain = plain_policy(&tmp.0.join("plain"), "4");
    let listen = format!("tcp/{}:7447", hosts.ip("head"));
    let run = tmp.0.join("run");
    let (head_log, rogue_log) = (tmp.0.join("head.log"), tmp.0.join("describe.log"));
    let mut head = hosts.head("head", &run, "0", &listen, &["--wait-workers", "2", "--max-iterations", "4"], &head_log);
    let _rogue = Reap(vec![hosts.client("c", "describe", &listen, &[], &rogue_log)]);
    wait_showing("the second responder", &[rogue_log.as_path()], || {
        log_of(&rogue_log).contains("answering as f00dfeed")
    });
    wait_for_live(&run);
    let id = run_id(&run);
    let lost = tmp.0.join("b-no-run.log");
    let mut agent = hosts.agent("b", &listen, "2", &[], &lost);
    let st = wait_exit(&mut agent, "the agent without --run", &lost);
    let said = log_of(&lost);
    assert_eq!(st.code(), Some(2), "{said}");
    assert!(said.contains("2 runs answer") && said.contains(&id) && said.contains("f00dfeed"), "{said}");
    let agent_log = tmp.0.join("b.log");
    let mut agent = hosts.agent("b", &listen, "2", &["--run", &id], &agent_log);
    assert!(wait_exit(&mut head, "the head", &head_log).success(), "{}", log_of(&head_log));
    assert!(wait_exit(&mut agent, "the agent", &agent_log).success(), "{}", log_of(&agent_log));
    assert_eq!(std::fs::read(run.join("policy.json")).unwrap(), plain);
}
