//! The run directory's layout: one place for its file names (README, "The run directory").

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::Context;

/// A run directory (borrowed path): where each of its files lives.
#[derive(Clone, Copy, Debug)]
pub struct RunDir<'a>(&'a Path);

impl<'a> RunDir<'a> {
    /// The run directory at `path`.
    pub fn at(path: &'a Path) -> Self {
        RunDir(path)
    }
    /// The directory itself.
    pub fn path(&self) -> &'a Path {
        self.0
    }
    /// `config.toml`: the resolved configuration (every key).
    pub fn config(&self) -> PathBuf {
        self.0.join("config.toml")
    }
    /// `metrics.jsonl`: one JSON object per iteration.
    pub fn metrics(&self) -> PathBuf {
        self.0.join("metrics.jsonl")
    }
    /// `policy.json`: the current policy.
    pub fn policy(&self) -> PathBuf {
        self.0.join("policy.json")
    }
    /// `best.json`: the best policy so far.
    pub fn best(&self) -> PathBuf {
        self.0.join("best.json")
    }
    /// `status.json`: the state of the latest session.
    pub fn status(&self) -> PathBuf {
        self.0.join("status.json")
    }
    /// `live.json`: who runs the directory now.
    pub fn live(&self) -> PathBuf {
        self.0.join("live.json")
    }
    /// `run.log`: the log lines of every session.
    pub fn log(&self) -> PathBuf {
        self.0.join("run.log")
    }
    /// `lock`: held by the live supervisor.
    pub fn lock(&self) -> PathBuf {
        self.0.join("lock")
    }
    /// `curve.png`: the run's learning curve, redrawn now and then and at the end.
    pub fn curve(&self) -> PathBuf {
        self.0.join("curve.png")
    }
    /// `tensorboard/`: one TensorBoard event file per session.
    pub fn tensorboard(&self) -> PathBuf {
        self.0.join("tensorboard")
    }
    /// `checkpoints/`: the last few checkpoints.
    pub fn checkpoints(&self) -> PathBuf {
        self.0.join("checkpoints")
    }
}

/// Write a file atomically: temporary file, fsync, rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".partial");
    let tmp = PathBuf::from(tmp);
    let written = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()
    })();
    if let Err(e) = written {
        // A full disk leaves a partial file that nobody will read: remove it, keep the old file.
        let _ = std::fs::remove_file(&tmp);
        return Err(e).with_context(|| format!("writing {}", tmp.display()));
    }
    std::fs::rename(&tmp, path).with_context(|| format!("renaming {} into {}", tmp.display(), path.display()))?;
    Ok(())
}
