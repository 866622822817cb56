//! `hdca-farm runs [DIR]`: one line per run directory under DIR (default `runs`), from the
//! runs' files alone, as `status` reads them.

use std::path::{Path, PathBuf};
use std::time::SystemTime;

use serde_json::Value;

use crate::status::{Described, describe};
use hdca_run::{RunDir, UserError};

/// How deep below DIR run directories are looked for (studies nest task/variant/seed).
const MAX_DEPTH: usize = 6;

/// Run directories under `dir`: folders with a config.toml, not descended into.
fn find(dir: &Path, depth: usize, out: &mut Vec<PathBuf>) {
    if RunDir::at(dir).config().is_file() {
        out.push(dir.to_path_buf());
        return;
    }
    if depth == MAX_DEPTH {
        return;
    }
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    let mut subs: Vec<PathBuf> =
        entries.filter_map(|e| e.ok()).filter(|e| e.file_type().is_ok_and(|t| t.is_dir())).map(|e| e.path()).collect();
    subs.sort();
    for s in subs {
        find(&s, depth + 1, out);
    }
}

/// Seconds since the run last wrote its metrics (or its config, before any iteration).
fn age_s(run_dir: &Path) -> Option<f64> {
    let rd = RunDir::at(run_dir);
    let m = std::fs::metadata(rd.metrics()).or_else(|_| std::fs::metadata(rd.config())).ok()?;
    SystemTime::now().duration_since(m.modified().ok()?).ok().map(|d| d.as_secs_f64())
}

fn fmt_age(s: Option<f64>) -> String {
    match s {
        None => "-".into(),
        Some(s) if s < 120.0 => format!("{s:.0}s"),
        Some(s) if s < 7200.0 => format!("{:.0}m", s / 60.0),
        Some(s) if s < 172_800.0 => format!("{:.0}h", s / 3600.0),
        Some(s) => format!("{:.0}d", s / 86400.0),
    }
}

/// The states `runs` shows: a held lock is "live"; the rest is status.json's word.
fn state(doc: &Value) -> String {
    match doc["state"].as_str() {
        Some("running") => "live".into(),
        Some(s) => s.into(),
        None => "unknown".into(),
    }
}

/// List the runs under `dir`.
pub fn run(dir: &Path, as_json: bool) -> anyhow::Result<()> {
    if !dir.is_dir() {
        return Err(UserError(format!("{} is not a directory", dir.display())).into());
    }
    let mut found = Vec::new();
    find(dir, 0, &mut found);
    let mut rows = Vec::new();
    for run_dir in &found {
        let mut doc = match describe(run_dir) {
            Ok(Described::Run(doc, _)) | Ok(Described::Unreadable(doc)) => doc,
            Err(e) => serde_json::json!({"run_dir": run_dir.display().to_string(), "state": "unknown",
                                         "state_unknown_because": format!("{e:#}")}),
        };
        doc["age_s"] = age_s(run_dir).into();
        doc["state"] = state(&doc).into();
        rows.push(doc);
    }
    if as_json {
        for r in &rows {
            println!("{r}");
        }
        return Ok(());
    }
    if rows.is_empty() {
        eprintln!("no run directories under {}", dir.display());
        return Ok(());
    }
    let show = |r: &Value| {
        let p = PathBuf::from(r["run_dir"].as_str().unwrap_or("?"));
        p.strip_prefix(dir).map_or(p.clone(), Path::to_path_buf).display().to_string()
    };
    let width = rows.iter().map(|r| show(r).len()).max().unwrap_or(3).max(3);
    println!(
        "{:<width$}  {:<24}  {:<5}  {:<11}  {:>6}  {:>14}  {:>10}  {:>4}",
        "RUN", "TASK", "ALGO", "STATE", "ITERS", "BEST MEAN-STD", "ENV STEPS", "AGE"
    );
    for r in &rows {
        let s = |k: &str| r[k].as_str().unwrap_or("-").to_string();
        let best = r["best_mean_minus_std"].as_f64().map_or("-".into(), |b| format!("{b:.1}"));
        let steps = r["env_steps"].as_f64().map_or("-".into(), |n| format!("{:.2}M", n / 1e6));
        println!(
            "{:<width$}  {:<24}  {:<5}  {:<11}  {:>6}  {:>14}  {:>10}  {:>4}",
            show(r),
            s("task"),
            s("algo"),
            s("state"),
            r["iterations_done"].as_u64().map_or("-".into(), |n| n.to_string()),
            best,
            steps,
            fmt_age(r["age_s"].as_f64()),
        );
    }
    Ok(())
}
