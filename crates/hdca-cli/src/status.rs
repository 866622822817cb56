//! `hdca-farm status RUN_DIR`: where a run is, from its files alone (safe while it runs).

use std::path::Path;

use serde_json::{Value, json};

use hdca_run::checkpoint::RunLock;
use hdca_run::{RunDir, UserError};

fn read_json(path: &Path) -> Option<Value> {
    serde_json::from_str(&std::fs::read_to_string(path).ok()?).ok()
}

/// Print the status of `run_dir`.
pub fn run(run_dir: &Path, as_json: bool) -> anyhow::Result<()> {
    let (doc, held) = match describe(run_dir)? {
        Described::Run(doc, held) => (doc, held),
        Described::Unreadable(doc) => {
            if as_json {
                println!("{doc}");
            } else {
                println!(
                    "run         {}\nstate       unknown ({})",
                    run_dir.display(),
                    doc["state_unknown_because"].as_str().unwrap_or("?")
                );
            }
            return Ok(());
        }
    };
    let live = doc["live"] == true;
    let workers_alive = doc["workers_alive"].as_u64().unwrap_or(0);
    if as_json {
        println!("{doc}");
        return Ok(());
    }
    let f = |k: &str| match &doc[k] {
        Value::Null => "-".to_string(),
        Value::Number(n) => {
            n.as_f64().map_or(n.to_string(), |x| if x.fract() == 0.0 { format!("{x:.0}") } else { format!("{x:.3}") })
        }
        v => v.as_str().map_or(v.to_string(), str::to_string),
    };
    println!("run         {}", run_dir.display());
    println!(
        "state       {}{}",
        f("state"),
        if live {
            format!(" (supervisor pid {}, {} workers alive)", f("supervisor_pid"), workers_alive)
        } else if let Err(why) = &held {
            format!(" (whether a supervisor is live cannot be told: {why})")
        } else if doc["state"] == "unknown" {
            " (the last session ended without recording how: killed, or the machine went down)".to_string()
        } else {
            String::new()
        }
    );
    println!("iterations  {}", f("iterations_done"));
    println!("current     {} ± {}", f("current_mean"), f("current_std"));
    println!("best        mean - std {} at iteration {}", f("best_mean_minus_std"), f("best_iteration"));
    println!("env steps   {}", f("env_steps"));
    println!("restarts    {} worker restarts, {} jobs re-queued", f("worker_restarts"), f("jobs_requeued"));
    println!("elapsed     {} s", f("elapsed_s"));
    if !live && doc["state"] != "stopped" {
        println!("stopped     {}", doc["stop"].as_str().unwrap_or("-"));
    }
    Ok(())
}

/// What [`describe`] found.
pub enum Described {
    /// A run: its status document, and whether a live supervisor holds its lock.
    Run(Value, Result<bool, String>),
    /// Another user's run, or one this process cannot read: a document saying so.
    Unreadable(Value),
}

/// The status of a run directory as one JSON document (what `status --json` prints; `runs`
/// lists several). Reads files only, so it is safe while the run is live.
pub fn describe(run_dir: &Path) -> anyhow::Result<Described> {
    match std::fs::metadata(RunDir::at(run_dir).config()) {
        Ok(m) if m.is_file() => {}
        Err(e) if e.kind() == std::io::ErrorKind::PermissionDenied => {
            // Another user's run: whether it is live cannot be told from here, which is not
            // the same as "stopped".
            let owner = std::fs::metadata(run_dir).map(|m| std::os::unix::fs::MetadataExt::uid(&m)).ok();
            let why = format!("cannot read {}: {e} (it belongs to uid {owner:?})", run_dir.display());
            return Ok(Described::Unreadable(json!({"run_dir": run_dir.display().to_string(), "state": "unknown",
                                                   "state_unknown_because": why})));
        }
        _ => return Err(UserError(format!("{} is not a run directory (no config.toml)", run_dir.display())).into()),
    }
    // Streamed, line by line: a long run's metrics.jsonl is not held in memory to read three
    // records off it. Lines that do not parse (one cut short by a crash) are skipped.
    let (mut iterations_done, mut last, mut best) = (0usize, None::<Value>, None::<(f64, Value)>);
    if let Ok(file) = std::fs::File::open(RunDir::at(run_dir).metrics()) {
        use std::io::BufRead;
        for line in std::io::BufReader::new(file).lines() {
            let Ok(line) = line else { break };
            let Ok(m) = serde_json::from_str::<Value>(&line) else { continue };
            iterations_done += 1;
            if let Some(s) = m["mean_minus_std"].as_f64()
                && best.as_ref().is_none_or(|(b, _)| s >= *b)
            {
                best = Some((s, m.clone()));
            }
            last = Some(m);
        }
    }
    let last = last.as_ref();
    let best = best.as_ref().map(|(s, m)| (*s, m));
    // "Can't tell" is not "stopped": a lock we cannot test is reported as unknown.
    let held = RunLock::is_held(run_dir);
    let live = held == Ok(true);
    let live_doc = read_json(&RunDir::at(run_dir).live());
    let workers_alive = if live {
        live_doc
            .as_ref()
            .and_then(|d| d["worker_pids"].as_array().cloned())
            .unwrap_or_default()
            .iter()
            .filter_map(|p| p.as_u64())
            .filter(|p| Path::new(&format!("/proc/{p}")).exists())
            .count()
    } else {
        0
    };
    let status = read_json(&RunDir::at(run_dir).status());
    let cfg: Option<toml::Table> =
        std::fs::read_to_string(RunDir::at(run_dir).config()).ok().and_then(|t| toml::from_str(&t).ok());
    let cfg_str = |k: &str| cfg.as_ref().and_then(|c| c.get(k)).and_then(|v| v.as_str()).map(str::to_string);
    // `task` is a name, or a [task] table with its name and constructor arguments.
    let task = cfg_str("task").or_else(|| {
        cfg.as_ref()
            .and_then(|c| c.get("task"))
            .and_then(|t| t.get("name"))
            .and_then(|v| v.as_str())
            .map(str::to_string)
    });
    let doc = json!({
        "run_dir": run_dir.display().to_string(),
        "task": task,
        "algo": cfg_str("algo"),
        "live": live,
        "supervisor_pid": if live { live_doc.as_ref().map(|d| d["supervisor_pid"].clone()) } else { None },
        "workers_alive": workers_alive,
        "state": match &held {
            Ok(true) => json!("running"),
            // "running" with nobody holding the lock: the session ended without saying how.
            Ok(false) => match status.as_ref().map(|s| s["state"].clone()) {
                Some(s) if s == "running" => json!("unknown"),
                Some(s) => s,
                None => json!("stopped"),
            },
            Err(_) => json!("unknown"),
        },
        "state_unknown_because": held.as_ref().err(),
        "iterations_done": iterations_done,
        "current_mean": last.map(|m| m["mean"].clone()),
        "current_std": last.map(|m| m["std"].clone()),
        "best_mean_minus_std": best.map(|b| b.0),
        "best_iteration": best.map(|b| b.1["iteration"].clone()),
        "env_steps": last.map(|m| m["env_steps"].clone()),
        "worker_restarts": last.map(|m| m["worker_restarts"].clone()),
        "jobs_requeued": last.map(|m| m["jobs_requeued"].clone()),
        "elapsed_s": last.map(|m| m["elapsed_s"].clone()),
        "stop": status.as_ref().map(|s| s["stop"].clone()),
    });
    Ok(Described::Run(doc, held))
}
