//! Shared helpers of the integration tests.

use std::ffi::OsStr;
use std::ops::Deref;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output};
use std::time::{Duration, Instant};

/// The hdca-farm binary under test.
pub fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_hdca-farm"))
}

/// The provisioned Python interpreter (scripts/test sets `HDCA_FARM_PYTHON`).
pub fn python() -> Command {
    Command::new(
        std::env::var_os("HDCA_FARM_PYTHON")
            .expect("HDCA_FARM_PYTHON is not set: run the tests through scripts/test (it provisions the venv)"),
    )
}

/// `python -m hdca_farm.worker`.
pub fn py_worker() -> Command {
    let mut c = python();
    c.args(["-m", "hdca_farm.worker"]);
    c
}

/// The repository root.
pub fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// A temporary directory for one test, removed when the test passes (kept when it fails, to
/// look at). Its name holds the test module, the name given and the process id, so parallel
/// tests never share one.
pub struct TempRun(PathBuf);

impl TempRun {
    pub fn new(module: &str, name: &str, create: bool) -> TempRun {
        let module = module.rsplit("::").next().unwrap_or(module);
        let d = std::env::temp_dir().join(format!("hdca-it-{module}-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        if create {
            std::fs::create_dir_all(&d).unwrap();
        }
        TempRun(d)
    }
}

impl Drop for TempRun {
    fn drop(&mut self) {
        if !std::thread::panicking() {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}

impl Deref for TempRun {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<Path> for TempRun {
    fn as_ref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<OsStr> for TempRun {
    fn as_ref(&self) -> &OsStr {
        self.0.as_os_str()
    }
}

/// A temporary run directory (not created: the binary makes it).
macro_rules! tmp {
    ($name:expr) => {
        $crate::common::TempRun::new(module_path!(), &$name, false)
    };
}

/// A temporary directory, created.
macro_rules! tmp_dir {
    ($name:expr) => {
        $crate::common::TempRun::new(module_path!(), &$name, true)
    };
}

/// Every line of a run's metrics.jsonl.
pub fn metrics(dir: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

/// The last line of a run's metrics.jsonl.
pub fn last_metrics(dir: &Path) -> serde_json::Value {
    metrics(dir).pop().expect("metrics.jsonl has a line")
}

/// Lines in metrics.jsonl so far (0 while it does not exist).
pub fn metrics_lines(dir: &Path) -> usize {
    std::fs::read_to_string(dir.join("metrics.jsonl")).map_or(0, |m| m.lines().count())
}

/// A JSON file.
pub fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// Wait (bounded at 60 s) until `ok` holds; a readiness signal, not a guess at a duration.
pub fn wait_for(what: &str, mut ok: impl FnMut() -> bool) {
    let deadline = Instant::now() + Duration::from_secs(60);
    while !ok() {
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Wait until a starting supervisor has written the run's live.json.
pub fn wait_for_live(dir: &Path) {
    wait_for("the supervisor's live.json", || dir.join("live.json").exists());
}

/// The run id (iceoryx2 namespace) a live supervisor recorded in live.json.
pub fn run_id(dir: &Path) -> String {
    json(&dir.join("live.json"))["run_id"].as_str().expect("live.json names its run").to_string()
}

/// Processes killed (and reaped) when dropped, so a failed assertion leaves none behind.
pub struct Reap(pub Vec<Child>);

impl Drop for Reap {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// SIGKILL `pid`.
pub fn kill9(pid: u32) {
    let _ = nix::sys::signal::kill(nix::unistd::Pid::from_raw(pid as i32), nix::sys::signal::Signal::SIGKILL);
}

/// CPU seconds (user + system) a process has used, from /proc/PID/stat (fields 14 and 15,
/// counted after the command name, which may hold spaces), in the kernel's clock ticks.
pub fn cpu_seconds(pid: u32) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    let fields: Vec<&str> = stat.rsplit_once(')').unwrap().1.split_whitespace().collect();
    let ticks: f64 = fields[11].parse::<f64>().unwrap() + fields[12].parse::<f64>().unwrap();
    // SAFETY: sysconf has no preconditions.
    ticks / unsafe { nix::libc::sysconf(nix::libc::_SC_CLK_TCK) } as f64
}

/// The output of `cmd` (a binary that could not start fails the test).
pub fn run(cmd: &mut Command) -> Output {
    cmd.output().expect("spawn hdca-farm")
}

/// A command's stderr as text.
pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// `o` is a user error: exit 2, and a message that mentions each of `needles`.
pub fn assert_user_error(o: &Output, needles: &[&str]) {
    assert_eq!(o.status.code(), Some(2), "expected exit 2, got {:?}: {}", o.status.code(), stderr(o));
    let e = stderr(o);
    for n in needles {
        assert!(e.contains(n), "error should mention {n:?}: {e}");
    }
}
