//! Learning curves from run directories: what `hdca-farm plot` draws and each run's own
//! `curve.png` (redrawn at most every [`CURVE_EVERY`] and at the end of a session).

use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{Context, bail};
use hdca_plot::{Chart, Curve, Point, Series};

use crate::RunDir;

/// The x axis of a chart.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum XAxis {
    /// Iteration numbers.
    Iterations,
    /// Environment steps, in millions.
    EnvSteps,
    /// Wall time of the run, over all its sessions.
    Seconds,
}

impl XAxis {
    /// The names `--x` takes.
    pub const NAMES: [&'static str; 3] = ["iterations", "env-steps", "seconds"];

    fn label(self) -> &'static str {
        match self {
            XAxis::Iterations => "iteration",
            XAxis::EnvSteps => "environment steps (millions)",
            XAxis::Seconds => "wall time (s)",
        }
    }
}

impl std::str::FromStr for XAxis {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "iterations" => Ok(XAxis::Iterations),
            "env-steps" => Ok(XAxis::EnvSteps),
            "seconds" => Ok(XAxis::Seconds),
            _ => Err(format!("unknown x axis {s:?}: expected one of {}", XAxis::NAMES.join(", "))),
        }
    }
}

/// Least time between two redraws of a run's curve.png: drawing is cheap, but not free on tasks
/// whose iterations take milliseconds.
pub const CURVE_EVERY: Duration = Duration::from_secs(10);

/// Pixel size of the charts.
pub const SIZE: (u32, u32) = (960, 600);

/// One run directory, read for plotting.
#[derive(Clone, Debug)]
pub struct RunCurve {
    /// The directory.
    pub dir: PathBuf,
    /// Its task, method and seed (config.toml).
    pub task: String,
    /// `algo`.
    pub algo: String,
    /// `seed`.
    pub seed: Option<i64>,
    /// `[stop] target`.
    pub target: Option<f64>,
    /// config.toml without its seed: runs with equal keys differ only by seed.
    pub setting: String,
    /// The curve (labelled by the directory's name).
    pub curve: Curve,
}

/// Read a run's config.toml and metrics.jsonl. A malformed metrics line is an error that names
/// its line (a run writes whole lines, so only a hand edit or a foreign file gives one); a final
/// line cut short by a crash is skipped.
pub fn read_run(dir: &Path, x: XAxis) -> anyhow::Result<RunCurve> {
    let rd = RunDir::at(dir);
    let cfg_path = rd.config();
    let text = std::fs::read_to_string(&cfg_path)
        .with_context(|| format!("{}: not a run directory (no readable config.toml)", dir.display()))?;
    let mut cfg: toml::Table = toml::from_str(&text).with_context(|| format!("parsing {}", cfg_path.display()))?;
    // `task` is a name, or a [task] table with its name and constructor arguments.
    let task = cfg.get("task").and_then(|v| v.as_str().or_else(|| v.get("name").and_then(|n| n.as_str())));
    let task = task.unwrap_or("?").to_string();
    let algo = cfg.get("algo").and_then(|v| v.as_str()).unwrap_or("?").to_string();
    let seed = cfg.remove("seed").and_then(|v| v.as_integer());
    let target = cfg.get("stop").and_then(|s| s.get("target")).and_then(|t| t.as_float());
    let setting = toml::to_string(&cfg).unwrap_or_default();
    let metrics_path = rd.metrics();
    // Streamed, a line at a time: a long run's file is never held whole (this runs after every
    // iteration, for the run's own curve.png).
    use std::io::BufRead;
    let mut reader: Box<dyn BufRead> = match std::fs::File::open(&metrics_path) {
        Ok(f) => Box::new(std::io::BufReader::new(f)),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Box::new(std::io::empty()),
        Err(e) => return Err(e).with_context(|| format!("reading {}", metrics_path.display())),
    };
    let mut points = Vec::new();
    let mut line = String::new();
    for i in 0.. {
        line.clear();
        if reader.read_line(&mut line).with_context(|| format!("reading {}", metrics_path.display()))? == 0 {
            break;
        }
        let v: serde_json::Value = match serde_json::from_str(&line) {
            Ok(v) => v,
            // Only the last line can lack its newline: cut short by a crash.
            Err(_) if !line.ends_with('\n') => break,
            Err(e) => bail!("{}:{}: not a metrics line: {e}", metrics_path.display(), i + 1),
        };
        let num = |k: &str| v.get(k).and_then(|x| x.as_f64());
        let (Some(mean), Some(xv)) = (
            num("mean"),
            match x {
                XAxis::Iterations => num("iteration"),
                XAxis::EnvSteps => num("env_steps").map(|s| s / 1e6),
                XAxis::Seconds => num("elapsed_s"),
            },
        ) else {
            bail!("{}:{}: a metrics line without `mean` or the x axis' field", metrics_path.display(), i + 1);
        };
        let accepted = v.get("accepted").and_then(|a| a.as_bool()).unwrap_or(false);
        points.push(Point { x: xv, mean, std: num("std").unwrap_or(0.0), accepted });
    }
    let label = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| dir.display().to_string());
    Ok(RunCurve { dir: dir.into(), task, algo, seed, target, setting, curve: Curve { label, points } })
}

/// A chart of several runs; with `group`, runs that differ only by seed become one band.
pub fn chart(runs: &[RunCurve], x: XAxis, group: bool) -> Chart {
    let mut tasks: Vec<&str> = runs.iter().map(|r| r.task.as_str()).collect();
    tasks.dedup();
    let title = match (tasks.as_slice(), runs) {
        ([task], [one]) => format!("{task}: {} ({})", one.algo, one.curve.label),
        ([task], _) => format!("{task}: learning curves"),
        _ => "learning curves".into(),
    };
    let mut targets: Vec<f64> = runs.iter().filter_map(|r| r.target).collect();
    targets.dedup();
    let series = if group {
        let mut groups: Vec<(&str, Vec<&RunCurve>)> = Vec::new();
        for r in runs {
            match groups.iter_mut().find(|(s, _)| *s == r.setting) {
                Some((_, members)) => members.push(r),
                None => groups.push((&r.setting, vec![r])),
            }
        }
        groups
            .into_iter()
            .map(|(_, members)| {
                let curves: Vec<Curve> = members.iter().map(|r| r.curve.clone()).collect();
                if let [one] = members.as_slice() {
                    return Series::Run(one.curve.clone());
                }
                let seeds: Vec<String> = members.iter().filter_map(|r| r.seed.map(|s| s.to_string())).collect();
                let label =
                    format!("{} {} (mean, min-max of seeds {})", members[0].task, members[0].algo, seeds.join(" "));
                Series::Group(hdca_plot::group(&label, &curves))
            })
            .collect()
    } else {
        runs.iter().map(|r| Series::Run(r.curve.clone())).collect()
    };
    Chart {
        title,
        x_label: x.label().into(),
        // One target line when the runs agree on it.
        target: if targets.len() == 1 { Some(targets[0]) } else { None },
        series,
    }
}

/// Redraw a run's curve.png (iterations on x).
pub fn write_run_curve(dir: &Path) -> anyhow::Result<()> {
    let run = read_run(dir, XAxis::Iterations)?;
    if run.curve.points.is_empty() {
        return Ok(());
    }
    hdca_plot::render(&chart(std::slice::from_ref(&run), XAxis::Iterations, false), &RunDir::at(dir).curve(), SIZE)?;
    Ok(())
}

/// Redraws a run's curve.png during a session: at most every [`CURVE_EVERY`], and when forced
/// (the session's end). A failure (no font, a full disk) is logged once and never stops a run.
#[derive(Debug, Default)]
pub struct CurveTicker {
    last: Option<std::time::Instant>,
    warned: bool,
}

impl CurveTicker {
    /// Redraw if due (or `force`).
    pub fn tick(&mut self, dir: &Path, force: bool) {
        if !force && self.last.is_some_and(|t| t.elapsed() < CURVE_EVERY) {
            return;
        }
        self.last = Some(std::time::Instant::now());
        if let Err(e) = write_run_curve(dir) {
            if !self.warned {
                tracing::warn!("cannot draw {}: {e:#} (training goes on)", RunDir::at(dir).curve().display());
            }
            self.warned = true;
        }
    }
}
