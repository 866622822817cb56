//! Hostile and clumsy local peers (SECURITY.md): a process of the same user forging messages on
//! every service of a live run, a namespace folder someone else prepared, a worker for a run it
//! cannot read. The run must survive with the bytes of an undisturbed run, and nothing innocent
//! may be killed or replaced.

use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use crate::common::*;

fn train_args(c: &mut Command, dir: &Path) {
    c.args(["--log-level", "warn", "start", "--env", "Swimmer", "--candidates", "8", "--max-iterations", "5"])
        .arg("--run-dir")
        .arg(dir);
}

#[test]
fn forged_messages_on_every_service_change_nothing_and_kill_nobody() {
    let reference = tmp!("reference");
    let mut c = bin();
    train_args(&mut c, &reference);
    let o = c.args(["--workers", "2"]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    // The run waits for a third worker in an external slot, so the forger is at work before
    // the first iteration and stays at work until the end. The forger holds the other external
    // slot and says hello there in the victim's name: believed, that hello would make the
    // victim's pid the slot's, to be signalled if the slot hung. Every other message, that hello
    // included, also carries the victim's pid in the sample header iceoryx2 writes (the forger
    // rewrites it in shared memory), so header and claim agree. The job deadline keeps its
    // default: a shortened one retired the honest worker, slowed by the flood on a loaded
    // machine (the forger's hello is dropped, so its slot never holds a job to hang on).
    let dir = tmp!("forged");
    let mut c = bin();
    train_args(&mut c, &dir);
    c.args(["--workers", "2", "--external", "2", "--wait-workers", "3"]).stdout(Stdio::null()).stderr(Stdio::piped());
    let victim = Command::new("sleep").arg("600").spawn().unwrap();
    let victim_pid = victim.id();
    let mut procs = Reap(vec![victim, c.spawn().unwrap()]);
    wait_for("live.json", || dir.join("live.json").exists());
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/python/tools/hostile_peer.py");
    let forger = python()
        .arg(&script)
        .arg(&dir)
        .arg(victim_pid.to_string())
        .args(["--claim", "--forge-sender"])
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    procs.0.push(forger);
    // The honest worker takes whichever external slot the forger left.
    let worker = python()
        .args(["-m", "hdca_farm.worker", "--run"])
        .arg(&dir)
        .env("PYTHONPATH", Path::new(env!("CARGO_MANIFEST_DIR")).join("../../python"))
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    procs.0.push(worker);
    let sup = procs.0.remove(1);
    let out = sup.wait_with_output().unwrap();
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "the run did not survive the forger: {log}");
    let forger = procs.0.remove(1).wait_with_output().unwrap();
    let report: serde_json::Value = serde_json::from_slice(&forger.stdout).expect("the forger's report");
    eprintln!("the forger's report: {report}");
    assert!(report["sent"].as_u64().unwrap() > 100, "the forger sent almost nothing: {report}");
    assert_eq!(report["refused_inboxes"], report["inboxes"], "an inbox admitted a second publisher: {report}");
    assert!(report["claimed"].is_u64(), "the forger could not hold an external slot: {report}");
    assert!(report["forged"].as_u64().unwrap() > 50, "the forger could not rewrite its sample headers: {report}");

    let m = last_metrics(&dir);
    assert_eq!(m["worker_restarts"], 0, "an honest worker was replaced: {m}");
    assert!(m["workers"]["dropped_messages"].as_u64().unwrap() > 0, "{m}");
    assert_eq!(m["workers"]["left"], 0, "the attached worker was retired: {m}");
    let victim = &mut procs.0[0];
    assert!(victim.try_wait().unwrap().is_none(), "the supervisor killed the pid a forged hello named");
    assert!(log.matches("dropped messages that no worker of this run sent").count() <= 20, "the flood filled the log");
    for f in ["policy.json", "best.json"] {
        assert!(std::fs::read(dir.join(f)).unwrap() == std::fs::read(reference.join(f)).unwrap(), "{f} differs");
    }
}

#[test]
fn a_namespace_folder_someone_else_prepared_is_refused_with_its_name() {
    // A private TMPDIR per case, so that the real namespace root of other tests is untouched.
    for (case, prepare) in [
        (
            "mode",
            &(|root: &Path| {
                std::fs::create_dir_all(root).unwrap();
                std::fs::set_permissions(root, std::fs::Permissions::from_mode(0o755)).unwrap();
            }) as &dyn Fn(&Path),
        ),
        ("symlink", &|root: &Path| {
            std::fs::create_dir_all(root.with_extension("target")).unwrap();
            std::os::unix::fs::symlink(root.with_extension("target"), root).unwrap();
        }),
        ("owner", &|root: &Path| {
            std::fs::create_dir_all(root).unwrap();
            std::fs::set_permissions(root, std::fs::Permissions::from_mode(0o700)).unwrap();
            // Root may hand it to another uid; anyone else cannot, and the case is skipped.
            let _ = nix::unistd::chown(root, Some(nix::unistd::Uid::from_raw(65534)), None);
        }),
    ] {
        let tmpdir = tmp!(&format!("ns-{case}"));
        std::fs::create_dir_all(&tmpdir).unwrap();
        let root = tmpdir.join(format!("hdca-farm-{}", nix::unistd::geteuid()));
        prepare(&root);
        if case == "owner"
            && std::fs::metadata(&root).map(|m| std::os::unix::fs::MetadataExt::uid(&m)).ok() != Some(65534)
        {
            eprintln!("skipping the owner case: not root, cannot create a folder owned by someone else");
            continue;
        }
        let dir = tmpdir.join("run");
        let o = bin()
            .env("TMPDIR", &tmpdir)
            .args(["start", "--env", "Swimmer", "--workers", "1", "--max-iterations", "1", "--run-dir"])
            .arg(&dir)
            .output()
            .unwrap();
        let e = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{case}: {e}");
        assert!(e.contains(&root.display().to_string()), "{case}: the message does not name the folder: {e}");
        assert!(!e.contains("panicked"), "{case}: {e}");
        // And a Python worker told to attach there says the same, without a traceback.
        let w = python()
            .env("TMPDIR", &tmpdir)
            .env("PYTHONPATH", Path::new(env!("CARGO_MANIFEST_DIR")).join("../../python"))
            .args(["-m", "hdca_farm.worker", "--run", "deadbeef"])
            .output()
            .unwrap();
        let we = String::from_utf8_lossy(&w.stderr);
        assert_ne!(w.status.code(), Some(0), "{case}: {we}");
        assert!(we.contains(&root.display().to_string()) && !we.contains("Traceback"), "{case}: {we}");
        let _ = std::fs::remove_dir_all(&tmpdir);
    }
}

/// A second Unix user on the machine (an unused uid, entered with setpriv: no account is
/// created, so nothing needs removing): it runs hdca-farm beside a live run of this user, and
/// cannot attach to, read or be mistaken for that run. Skipped with a reason when not root.
#[test]
fn a_second_unix_user_runs_beside_a_live_run_and_cannot_touch_it() {
    if !nix::unistd::geteuid().is_root() {
        eprintln!("skipping: entering another uid needs root");
        return;
    }
    if Command::new("setpriv").arg("--version").output().is_err() {
        eprintln!("skipping: setpriv (util-linux) is not installed");
        return;
    }
    const UID: u32 = 54_321;
    let as_other = |program: &std::ffi::OsStr| {
        let mut c = Command::new("setpriv");
        c.args([format!("--reuid={UID}"), format!("--regid={UID}"), "--clear-groups".into()]).arg(program);
        c.env("HOME", std::env::temp_dir()).env_remove("TMPDIR");
        c
    };
    let home = tmp!("second-user");
    std::fs::create_dir_all(&home).unwrap();
    nix::unistd::chown(&*home, Some(nix::unistd::Uid::from_raw(UID)), Some(nix::unistd::Gid::from_raw(UID))).unwrap();
    let other_root = PathBuf::from(format!("/tmp/hdca-farm-{UID}"));
    let _ = std::fs::remove_dir_all(&other_root);

    let mine = tmp!("first-user");
    let sup = bin()
        .args(["--log-level", "warn", "start", "--env", "Swimmer", "--workers", "1", "--max-iterations", "1000"])
        .arg("--run-dir")
        .arg(&mine)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut procs = Reap(vec![sup]);
    wait_for("the first user's live run", || {
        std::fs::read_to_string(mine.join("metrics.jsonl")).is_ok_and(|m| !m.is_empty())
    });

    // The second user trains on a farm of its own at the same time.
    let o = as_other(std::ffi::OsStr::new(env!("CARGO_BIN_EXE_hdca-farm")))
        .args(["--log-level", "warn", "start", "--env", "Swimmer", "--workers", "1", "--max-iterations", "2"])
        .arg("--run-dir")
        .arg(home.join("run"))
        .output()
        .unwrap();
    assert!(o.status.success(), "the second user cannot run hdca-farm: {}", String::from_utf8_lossy(&o.stderr));
    let meta = std::fs::symlink_metadata(&other_root).unwrap();
    assert_eq!(std::os::unix::fs::MetadataExt::uid(&meta), UID);
    assert_eq!(meta.permissions().mode() & 0o777, 0o700, "the second user's namespace root is not private");

    // It cannot attach a worker to the first user's run: one clear line, no traceback.
    let w = as_other(std::env::var_os("HDCA_FARM_PYTHON").unwrap().as_os_str())
        .args(["-m", "hdca_farm.worker", "--run"])
        .arg(&mine)
        .env("PYTHONPATH", Path::new(env!("CARGO_MANIFEST_DIR")).join("../../python"))
        .output()
        .unwrap();
    let we = String::from_utf8_lossy(&w.stderr);
    assert_ne!(w.status.code(), Some(0), "{we}");
    assert!(we.contains("uid 0") && !we.contains("Traceback"), "{we}");
    // Nor read it: status cannot tell whether it is live, and says so instead of "stopped".
    let s = as_other(std::ffi::OsStr::new(env!("CARGO_BIN_EXE_hdca-farm")))
        .args(["status", "--json"])
        .arg(&mine)
        .output()
        .unwrap();
    let v: serde_json::Value = serde_json::from_slice(&s.stdout).unwrap_or_default();
    assert_eq!(v["state"], "unknown", "{v} {}", String::from_utf8_lossy(&s.stderr));

    let sup = &mut procs.0[0];
    assert!(sup.try_wait().unwrap().is_none(), "the first user's run did not survive");
    let _ = std::fs::remove_dir_all(&other_root);
    let _ = std::fs::remove_dir_all(&home);
}

/// Issue 34: another Unix user (an unused uid entered with setpriv, as above) lists every
/// /dev/shm file of a live run, Rust and Python workers attached, and tries to open each one for
/// writing: every open is refused (the iceoryx2 global management segment, which iceoryx2 alone
/// would make mode 0666, included). The run then finishes with the bytes of an undisturbed one.
/// Skipped with a reason when not root.
#[test]
fn another_unix_user_can_open_none_of_a_live_runs_shared_memory() {
    if !nix::unistd::geteuid().is_root() {
        eprintln!("skipping: entering another uid needs root");
        return;
    }
    if Command::new("setpriv").arg("--version").output().is_err() {
        eprintln!("skipping: setpriv (util-linux) is not installed");
        return;
    }
    const UID: u32 = 54_322;
    let reference = tmp!("shm-reference");
    let mut c = bin();
    train_args(&mut c, &reference);
    let o = c.args(["--workers", "2"]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    // Two spawned Rust workers and two attached Python ones: the run starts its first iteration
    // only when the second Python worker is there, which the test sends after the other user's
    // look, so that look sees a live run with every kind of node in it.
    let dir = tmp!("shm-private");
    let mut c = bin();
    train_args(&mut c, &dir);
    c.args(["--workers", "2", "--external", "2", "--wait-workers", "4"]).stdout(Stdio::null()).stderr(Stdio::piped());
    let mut procs = Reap(vec![c.spawn().unwrap()]);
    wait_for_live(&dir);
    let run = run_id(&dir);
    let pythonpath = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../python");
    let mut first =
        py_worker().arg("--run").arg(&dir).env("PYTHONPATH", &pythonpath).stderr(Stdio::piped()).spawn().unwrap();
    // Its hello is sent once its node and ports exist (and its own checks passed); the rest of
    // what it says is drained, so that it never writes into a full or closed pipe.
    let (tx, rx) = std::sync::mpsc::channel();
    let stderr = first.stderr.take().unwrap();
    std::thread::spawn(move || {
        use std::io::BufRead;
        let mut said = String::new();
        for line in std::io::BufReader::new(stderr).lines().map_while(Result::ok) {
            said.push_str(&line);
            said.push('\n');
            if line.contains("hello sent") {
                let _ = tx.send(Ok(()));
            }
        }
        let _ = tx.send(Err(said));
    });
    procs.0.push(first);
    match rx.recv().unwrap() {
        Ok(()) => {}
        Err(said) => panic!("the first Python worker did not attach: {said}"),
    }

    let look = r#"
import errno, json, os, sys
prefix = sys.argv[1]
got = {}
for name in sorted(os.listdir("/dev/shm")):
    if name.startswith(prefix):
        try:
            os.close(os.open("/dev/shm/" + name, os.O_WRONLY))
            got[name] = "opened"
        except OSError as e:
            got[name] = errno.errorcode.get(e.errno, str(e.errno))
print(json.dumps(got))
"#;
    let mut c = Command::new("setpriv");
    c.args([format!("--reuid={UID}"), format!("--regid={UID}"), "--clear-groups".into()])
        .arg(std::env::var_os("HDCA_FARM_PYTHON").unwrap())
        .args(["-c", look, &hdca_proto::shm_prefix(&run)])
        .env("HOME", std::env::temp_dir())
        .env_remove("TMPDIR");
    let o = c.output().unwrap();
    assert!(o.status.success(), "the other user's look failed: {}", String::from_utf8_lossy(&o.stderr));
    let got: std::collections::BTreeMap<String, String> = serde_json::from_slice(&o.stdout).unwrap();
    let global = hdca_proto::shm::global_segment(&run);
    let global = global.file_name().unwrap().to_str().unwrap();
    assert_eq!(got.get(global).map(String::as_str), Some("EACCES"), "the global management segment: {got:#?}");
    // Rust nodes (supervisor, 2 workers) and a Python one, each with ports and connections.
    assert!(got.len() >= 20, "only {} files of run {run} in /dev/shm: {got:#?}", got.len());
    let open: Vec<_> = got.iter().filter(|(_, r)| r.as_str() != "EACCES").collect();
    assert!(open.is_empty(), "another user could open (or not be refused) these files of the run: {open:#?}");
    println!("another user was refused (EACCES) every one of the run's {} files in /dev/shm", got.len());

    // The second Python worker lets the run start; it must end as the undisturbed one did.
    procs
        .0
        .push(py_worker().arg("--run").arg(&dir).env("PYTHONPATH", &pythonpath).stderr(Stdio::null()).spawn().unwrap());
    let out = procs.0.remove(0).wait_with_output().unwrap();
    assert!(out.status.success(), "the run failed: {}", String::from_utf8_lossy(&out.stderr));
    let m = last_metrics(&dir);
    assert_eq!(m["worker_restarts"], 0, "{m}");
    assert_eq!(m["workers"]["left"], 0, "an attached worker was retired: {m}");
    for f in ["policy.json", "best.json"] {
        assert!(std::fs::read(dir.join(f)).unwrap() == std::fs::read(reference.join(f)).unwrap(), "{f} differs");
    }
}
