//! Log lines to stderr and, once a run directory is known, to its `run.log` too.

use std::path::Path;

use anyhow::Context;

use crate::RunDir;

/// The run directory's log file, once a run directory is known.
static RUN_LOG: std::sync::OnceLock<std::sync::Mutex<std::fs::File>> = std::sync::OnceLock::new();

/// A writer for log lines (and the per-iteration progress lines): stderr, plus the run's
/// `run.log` after [`log_to_run_dir`].
pub struct Tee;

impl std::io::Write for Tee {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let _ = std::io::stderr().write_all(buf);
        if let Some(f) = RUN_LOG.get()
            && let Ok(mut f) = f.lock()
        {
            let _ = f.write_all(buf);
        }
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        std::io::stderr().flush()
    }
}

/// Start copying log lines to `dir/run.log` (appending, so a resumed run keeps its history).
pub fn log_to_run_dir(dir: &Path) -> anyhow::Result<()> {
    let log = RunDir::at(dir).log();
    let f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log)
        .with_context(|| format!("opening {}", log.display()))?;
    let _ = RUN_LOG.set(std::sync::Mutex::new(f));
    Ok(())
}
