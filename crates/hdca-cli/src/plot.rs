//! `hdca-farm plot RUN_DIR...`: the runs' learning curves in one PNG or SVG file.

use std::path::{Path, PathBuf};

use hdca_run::UserError;
use hdca_run::curves::{self, XAxis};

/// Draw `run_dirs` into `out`, x axis `x` (one of [`XAxis::NAMES`]), seeds grouped with `group`.
pub fn run(run_dirs: &[PathBuf], out: &Path, x: &str, group: bool) -> anyhow::Result<()> {
    let x: XAxis = x.parse().map_err(UserError)?;
    let runs = run_dirs
        .iter()
        .map(|d| curves::read_run(d, x).map_err(|e| UserError(format!("{e:#}"))))
        .collect::<Result<Vec<_>, _>>()?;
    let chart = curves::chart(&runs, x, group);
    hdca_plot::render(&chart, out, curves::SIZE).map_err(|e| UserError(e.to_string()))?;
    eprintln!("wrote {} ({} run{})", out.display(), runs.len(), if runs.len() == 1 { "" } else { "s" });
    Ok(())
}
