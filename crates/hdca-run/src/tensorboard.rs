//! TensorBoard scalars: each session appends an event file to `RUN/tensorboard/`, written with
//! the `tfrecord` crate's event writer (TFRecord framing and TensorBoard's Event protos), so
//! `tensorboard --logdir RUN` shows a run as Stable-Baselines3 users are used to. The values are
//! the metrics.jsonl line's own: one source, so the two never disagree.

use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

use serde_json::Value;
use tfrecord::protobuf::event::What;
use tfrecord::protobuf::session_log::SessionStatus;
use tfrecord::protobuf::{Event, SessionLog};
use tfrecord::{EventWriter, EventWriterConfig};

use crate::RunDir;

/// TensorBoard tag and the metrics.jsonl field (a JSON pointer) it shows.
pub const SCALARS: [(&str, &str); 16] = [
    ("return/mean", "/mean"),
    ("return/std", "/std"),
    ("return/mean_minus_std", "/mean_minus_std"),
    ("shaped_return/mean", "/shaped_mean"),
    ("shaped_return/std", "/shaped_std"),
    ("test/best_margin", "/best_margin"),
    ("test/accepted", "/accepted"),
    ("progress/env_steps", "/env_steps"),
    ("progress/rollouts_per_s", "/rollouts_per_s"),
    ("progress/env_steps_per_s", "/env_steps_per_s"),
    ("workers/ready", "/workers/ready"),
    ("workers/attached", "/workers/attached"),
    ("faults/worker_restarts", "/worker_restarts"),
    ("faults/jobs_requeued", "/jobs_requeued"),
    ("faults/failed_evaluations", "/failed_evaluations"),
    ("faults/sim_warnings", "/sim_warnings"),
];

/// A session's event file. A write error (a full disk) is logged once and ends the file, never
/// the run: metrics.jsonl stays the record.
pub struct Scalars {
    writer: Option<EventWriter<BufWriter<File>>>,
}

impl Scalars {
    /// A new event file in `RUN/tensorboard/` (TensorBoard's file naming: prefix, time, host, and
    /// the pid, so that two sessions in one second never share a file), for a session whose
    /// first iteration is `first_iteration`.
    ///
    /// The file opens with a session-start event at that step. A session that was killed wrote
    /// scalars for iterations its resume redoes (from the last checkpoint); on the start event
    /// TensorBoard drops those, as it does for a restarted TensorFlow job, so each step shows once.
    pub fn open(run_dir: &Path, first_iteration: u64) -> Scalars {
        let dir = RunDir::at(run_dir).tensorboard();
        let prefix = format!("{}/events.out.tfevents", dir.display());
        let writer = std::fs::create_dir_all(&dir).map_err(|e| e.to_string()).and_then(|_| {
            EventWriter::from_prefix(prefix, format!(".{}", std::process::id()), EventWriterConfig::default())
                .map_err(|e| e.to_string())
        });
        let writer = writer.and_then(|mut w| {
            let wall = now();
            let start =
                |what| Event { wall_time: wall, step: first_iteration as i64, what: Some(what), source_metadata: None };
            w.write_event(start(What::FileVersion("brain.Event:2".into())))
                .and_then(|_| {
                    let log = SessionLog { status: SessionStatus::Start as i32, ..Default::default() };
                    w.write_event(start(What::SessionLog(log)))
                })
                .map(|_| w)
                .map_err(|e| e.to_string())
        });
        match writer {
            Ok(w) => Scalars { writer: Some(w) },
            Err(e) => {
                tracing::warn!(
                    "no TensorBoard scalars for this session: cannot create an event file in {}: {e}",
                    dir.display()
                );
                Scalars { writer: None }
            }
        }
    }

    /// Write one iteration's scalars from its metrics line (booleans as 0/1; nulls skipped).
    pub fn write(&mut self, line: &Value) {
        let Some(w) = self.writer.as_mut() else { return };
        let step = line["iteration"].as_i64().unwrap_or(0);
        let wall = now();
        for (tag, pointer) in SCALARS {
            let value = match line.pointer(pointer) {
                Some(Value::Bool(b)) => f64::from(u8::from(*b)),
                Some(v) => match v.as_f64() {
                    Some(x) => x,
                    None => continue,
                },
                None => continue,
            };
            if let Err(e) = w.write_scalar(tag, (step, wall), value as f32) {
                tracing::warn!("TensorBoard scalars stop here: {e}");
                self.writer = None;
                return;
            }
        }
    }
}

/// Seconds since the epoch, as event files record wall time.
fn now() -> f64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64())
}
