//! Checkpoints of a run and the run-directory lock.
//!
//! After every iteration the supervisor writes `checkpoints/iter-NNNNNNNN.json` (the state
//! *before* iteration NNNNNNNN) atomically: a `.partial` file, fsync, rename, fsync of the folder.
//! The last [`KEEP`] are kept. A checkpoint holds everything needed to continue bit for bit: the
//! optimizer state (parameters, counters, observation statistics; there is no generator state),
//! the resolved config, and the run's bookkeeping.
//!
//! Resume takes the newest checkpoint that parses; a truncated or corrupt one is reported by name
//! and skipped. A checkpoint of another format version, or whose config differs from the run
//! directory's `config.toml`, is refused (the config check can be overridden).

use std::fs::File;
use std::path::{Path, PathBuf};

use anyhow::Context;

use crate::RunDir;
use hdca_core::OptimizerState;
use nix::fcntl::{Flock, FlockArg};
use serde::{Deserialize, Serialize};

use crate::UserError;
use crate::settings::RunConfig;

/// `format` of checkpoint files.
pub const CHECKPOINT_FORMAT: &str = "hdca-farm-checkpoint";
/// Checkpoint layout version.
pub const CHECKPOINT_VERSION: u32 = 1;
/// Checkpoints kept.
pub const KEEP: usize = 3;
/// The largest checkpoint file read: the parameter vectors a state can hold (θ, two Adam
/// moments, the gradient memory, the chain offset), each at the parameter limit and about 25
/// bytes a float, plus room for the rest. A larger file is not one this build wrote.
pub const MAX_CHECKPOINT_BYTES: u64 = 5 * hdca_core::config::limits::MAX_PARAMS as u64 * 25 + (64 << 20);

/// A checkpoint document.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Checkpoint {
    /// [`CHECKPOINT_FORMAT`].
    pub format: String,
    /// [`CHECKPOINT_VERSION`].
    pub version: u32,
    /// The resolved config the run was started with.
    pub config: RunConfig,
    /// Optimizer state before the next iteration.
    pub optimizer: OptimizerState,
    /// Best mean − std seen so far (None before the first iteration).
    #[serde(with = "hdca_core::nonfinite::option")]
    pub best_score: Option<f64>,
    /// Wall time spent in earlier sessions of this run.
    #[serde(with = "hdca_core::nonfinite::float")]
    pub elapsed_s: f64,
    /// Worker processes replaced so far.
    pub worker_restarts: u64,
    /// Jobs re-queued so far.
    pub jobs_requeued: u64,
}

/// Only the fields needed to decide whether a file is a checkpoint of a version we read.
#[derive(Deserialize)]
struct Probe {
    format: String,
    version: u32,
}

fn dir(run_dir: &Path) -> PathBuf {
    RunDir::at(run_dir).checkpoints()
}

/// Write `ckpt` atomically and prune old ones.
pub fn write(run_dir: &Path, ckpt: &Checkpoint) -> anyhow::Result<PathBuf> {
    let d = dir(run_dir);
    std::fs::create_dir_all(&d).with_context(|| format!("creating {}", d.display()))?;
    let path = d.join(format!("iter-{:08}.json", ckpt.optimizer.iteration));
    crate::write_atomic(&path, serde_json::to_string(ckpt)?.as_bytes())?;
    // Make the rename itself durable.
    File::open(&d).and_then(|f| f.sync_all()).ok();
    let mut all = list(run_dir);
    while all.len() > KEEP {
        let old = all.remove(0);
        std::fs::remove_file(&old).ok();
    }
    Ok(path)
}

/// Checkpoint files, oldest first.
pub fn list(run_dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir(run_dir))
        .map(|rd| {
            rd.flatten()
                .map(|e| e.path())
                .filter(|p| {
                    p.file_name().is_some_and(|n| {
                        let n = n.to_string_lossy();
                        n.starts_with("iter-") && n.ends_with(".json")
                    })
                })
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

/// The newest usable checkpoint. Corrupt files are reported (warnings) and skipped; a file of
/// another format version is an error.
pub fn newest(run_dir: &Path) -> anyhow::Result<(PathBuf, Checkpoint)> {
    let files = list(run_dir);
    if files.is_empty() {
        return Err(UserError(format!("{} holds no checkpoint (is it a run directory?)", run_dir.display())).into());
    }
    // Every newer file passed over, with why: a resume from an older checkpoint says so.
    let mut skipped: Vec<String> = Vec::new();
    let mut skip = |path: &Path, why: String| {
        tracing::warn!(checkpoint = %path.display(), "checkpoint skipped: {why}");
        skipped.push(format!("{} ({why})", path.file_name().unwrap_or_default().to_string_lossy()));
    };
    for path in files.iter().rev() {
        match std::fs::metadata(path) {
            Ok(m) if m.len() > MAX_CHECKPOINT_BYTES => {
                skip(path, format!("{} bytes, above the limit of {MAX_CHECKPOINT_BYTES}", m.len()));
                continue;
            }
            _ => {}
        }
        let text = match std::fs::read_to_string(path) {
            Ok(t) => t,
            Err(e) => {
                skip(path, format!("unreadable: {e}"));
                continue;
            }
        };
        match serde_json::from_str::<Probe>(&text) {
            Ok(p) if p.format != CHECKPOINT_FORMAT => {
                skip(path, format!("not a checkpoint (format {:?})", p.format));
                continue;
            }
            Ok(p) if p.version != CHECKPOINT_VERSION => {
                return Err(UserError(format!(
                    "checkpoint {} has format version {}, this build reads version {CHECKPOINT_VERSION}; \
                     resume it with the hdca-farm version that wrote it",
                    path.display(),
                    p.version
                ))
                .into());
            }
            Ok(_) => {}
            Err(e) => {
                skip(path, format!("corrupt or truncated: {e}"));
                continue;
            }
        }
        match parse(&text) {
            Ok(c) => {
                if !skipped.is_empty() {
                    tracing::warn!(
                        "resuming from {} (before iteration {}), not from the newest checkpoint: skipped {}",
                        path.display(),
                        c.optimizer.iteration,
                        skipped.join("; ")
                    );
                }
                return Ok((path.clone(), c));
            }
            Err(e) => skip(path, format!("corrupt: {e}")),
        }
    }
    Err(UserError(format!("no usable checkpoint in {}: {}", dir(run_dir).display(), skipped.join("; "))).into())
}

/// A checkpoint document from its text. Only a document with the old flat baseline section
/// goes through a JSON value to be migrated: a value cannot hold the non-finite floats of the
/// state's encoding ([`hdca_core::nonfinite`]), and such old files never had them.
fn parse(text: &str) -> serde_json::Result<Checkpoint> {
    #[derive(Deserialize)]
    struct Old {
        optimizer: OldOptimizer,
    }
    #[derive(Deserialize)]
    struct OldOptimizer {
        config: OldConfig,
    }
    #[derive(Deserialize)]
    struct OldConfig {
        baseline: Option<serde::de::IgnoredAny>,
    }
    let old = serde_json::from_str::<Old>(text).is_ok_and(|o| o.optimizer.config.baseline.is_some());
    if old {
        serde_json::from_str::<serde_json::Value>(text).map(migrate_flat_baseline).and_then(serde_json::from_value)
    } else {
        serde_json::from_str(text)
    }
}

/// Checkpoints written before the optimizer config had one section per method keep the
/// baselines' settings flat in `optimizer.config.baseline` (`ars_step_size`, `es_sigma`, ...):
/// move them into `ars`, `es` and `gld`. ES then took ARS's reward shift, so it gets that too.
fn migrate_flat_baseline(mut doc: serde_json::Value) -> serde_json::Value {
    let Some(config) = doc.pointer_mut("/optimizer/config").and_then(|c| c.as_object_mut()) else {
        return doc;
    };
    let Some(serde_json::Value::Object(flat)) = config.remove("baseline") else {
        return doc;
    };
    let mut sections: [(&str, serde_json::Map<String, serde_json::Value>); 3] =
        [("ars", Default::default()), ("es", Default::default()), ("gld", Default::default())];
    for (key, value) in &flat {
        for (prefix, section) in sections.iter_mut() {
            if let Some(field) = key.strip_prefix(&format!("{prefix}_")) {
                section.insert(field.to_string(), value.clone());
            }
        }
    }
    if let Some(shift) = flat.get("ars_reward_shift") {
        sections[1].1.insert("reward_shift".into(), shift.clone());
    }
    for (prefix, section) in sections {
        config.insert(prefix.to_string(), serde_json::Value::Object(section));
    }
    doc
}

/// An exclusive lock on a run directory, held while a supervisor owns it. The kernel releases it
/// when the process dies, so a crash never leaves it stuck.
pub struct RunLock {
    _lock: Flock<File>,
}

impl RunLock {
    /// Take the lock or fail naming the directory.
    pub fn acquire(run_dir: &Path) -> anyhow::Result<RunLock> {
        std::fs::create_dir_all(run_dir).with_context(|| format!("creating {}", run_dir.display()))?;
        let lock = RunDir::at(run_dir).lock();
        let f = File::options()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&lock)
            .with_context(|| format!("opening {}", lock.display()))?;
        match Flock::lock(f, FlockArg::LockExclusiveNonblock) {
            Ok(l) => {
                // Files half-written by a session that was killed mid-write are never read
                // (every write goes to NAME.partial, then is renamed): remove them now.
                for dir in [run_dir.to_path_buf(), RunDir::at(run_dir).checkpoints()] {
                    for e in std::fs::read_dir(&dir).into_iter().flatten().flatten() {
                        if e.file_name().to_string_lossy().ends_with(".partial") {
                            let _ = std::fs::remove_file(e.path());
                        }
                    }
                }
                Ok(RunLock { _lock: l })
            }
            Err((_, _)) => Err(UserError(format!(
                "{} is in use by another live hdca-farm supervisor (see `hdca-farm status {}`)",
                run_dir.display(),
                run_dir.display()
            ))
            .into()),
        }
    }

    /// Whether some live process holds the lock: `Ok(false)` when there is no lock file (no
    /// session ever ran) or nobody holds it, and an error naming the file when this caller
    /// cannot tell (it may not open the file: a run of another user).
    pub fn is_held(run_dir: &Path) -> Result<bool, String> {
        let path = RunDir::at(run_dir).lock();
        // Read access is enough for flock, so a reader of the run can tell too.
        let f = match File::options().read(true).open(&path) {
            Ok(f) => f,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(false),
            Err(e) => return Err(format!("cannot open {}: {e}", path.display())),
        };
        match Flock::lock(f, FlockArg::LockExclusiveNonblock) {
            Ok(_) => Ok(false),
            Err((_, nix::errno::Errno::EWOULDBLOCK)) => Ok(true),
            Err((_, e)) => Err(format!("cannot test the lock on {}: {e}", path.display())),
        }
    }
}

#[cfg(test)]
mod migration_tests {
    use super::*;

    #[test]
    fn flat_baseline_settings_of_older_checkpoints_move_into_their_sections() {
        let old = serde_json::json!({"optimizer": {"config": {"algorithm": "es", "baseline": {
            "ars_step_size": 0.01, "ars_reward_shift": 1.0, "es_sigma": 0.05, "gld_radii": 3}}}});
        let new = migrate_flat_baseline(old);
        let c = &new["optimizer"]["config"];
        assert!(c.get("baseline").is_none());
        assert_eq!(c["ars"]["step_size"], 0.01);
        assert_eq!(c["es"]["sigma"], 0.05);
        assert_eq!(c["es"]["reward_shift"], 1.0, "ES took ARS's shift then");
        assert_eq!(c["gld"]["radii"], 3);
        let cfg: hdca_core::HdcaConfig = serde_json::from_value(serde_json::json!({
            "algorithm": "es", "search_range": 0.1, "candidates": 2, "block_size": 1, "rollouts": 2,
            "alpha": 0.05, "seed": 1, "reevaluate_current": true, "termination": {},
            "ars": c["ars"], "es": c["es"], "gld": c["gld"]}))
        .unwrap();
        assert_eq!(cfg.es.reward_shift, 1.0);
        assert_eq!(cfg.ars.directions, hdca_core::ArsConfig::default().directions);
    }
}

#[cfg(test)]
mod non_finite_tests {
    use super::*;
    use hdca_core::{Hdca, HdcaConfig, Optimizer};

    #[test]
    fn a_checkpoint_with_non_finite_values_reads_back_what_was_written() {
        let run = std::env::temp_dir().join(format!("hdca-ckpt-nonfinite-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&run);
        let config = HdcaConfig { rollouts: 2, candidates: 2, block_size: 1, ..Default::default() };
        let mut optimizer = Hdca::new(config, vec![0.0; 4], Some(3)).unwrap().state();
        optimizer.params = vec![f64::NAN, f64::INFINITY, f64::NEG_INFINITY, 1e308];
        let stats = optimizer.obs_stats.as_mut().unwrap();
        stats.count = 7;
        stats.mean = vec![f64::NAN, 1e308, -0.0];
        stats.m2 = vec![f64::INFINITY, 5e-324, 2.5];
        optimizer.iteration = 5;
        let ckpt = Checkpoint {
            format: CHECKPOINT_FORMAT.into(),
            version: CHECKPOINT_VERSION,
            config: RunConfig::default(),
            optimizer,
            best_score: Some(f64::NEG_INFINITY),
            elapsed_s: 1.5,
            worker_restarts: 0,
            jobs_requeued: 0,
        };
        let path = write(&run, &ckpt).unwrap();
        let (read_path, back) = newest(&run).unwrap();
        assert_eq!(read_path, path);
        let bits = |v: &[f64]| v.iter().map(|x| if x.is_nan() { u64::MAX } else { x.to_bits() }).collect::<Vec<_>>();
        assert_eq!(bits(&back.optimizer.params), bits(&ckpt.optimizer.params));
        let (a, b) = (back.optimizer.obs_stats.unwrap(), ckpt.optimizer.obs_stats.unwrap());
        assert_eq!((bits(&a.mean), bits(&a.m2), a.count), (bits(&b.mean), bits(&b.m2), b.count));
        assert_eq!(back.best_score, Some(f64::NEG_INFINITY));
        std::fs::remove_dir_all(&run).unwrap();
    }
}
