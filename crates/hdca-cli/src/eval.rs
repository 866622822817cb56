//! `hdca-farm eval`: run a saved policy for N episodes and report the returns. Native tasks run
//! in this process; a `gym:` task runs its episodes on one Python worker (a one-slot farm).
//! With `--video` the provisioned Python renders the same episodes (python/hdca_farm/video.py).

use std::path::{Path, PathBuf};

use hdca_core::draws::{derive, kind};
use hdca_core::{EvalRequest, Proposal};
use hdca_policy::{PolicyFile, Workspace};
use hdca_run::settings::TaskSection;
use hdca_tasks::{TaskRef, rollout};
use serde_json::json;

use hdca_run::UserError;

/// The policy file read and checked against the task `--env` names (or the run's, with the
/// run's `[task]` arguments).
fn checked(task: &TaskSection, policy: &Path, episodes: usize) -> anyhow::Result<(TaskRef, PolicyFile)> {
    let task_ref = hdca_run::settings::resolve_task_section(task)?;
    if episodes == 0 || episodes > hdca_core::config::limits::MAX_ROLLOUTS {
        let max = hdca_core::config::limits::MAX_ROLLOUTS;
        return Err(UserError(format!("--episodes must lie in 1..={max}, got {episodes}")).into());
    }
    let doc = PolicyFile::read(policy).map_err(|e| UserError(e.to_string()))?;
    if gym_name(&doc.task) != task_ref.gym_id() {
        return Err(UserError(format!(
            "policy file {} was trained on {}, not on {} (--env)",
            policy.display(),
            doc.task,
            task_ref.name()
        ))
        .into());
    }
    // A policy trained with changed [task] arguments (its own model, say) belongs to that task:
    // evaluated on another one it would score a different simulation, or not fit at all.
    if let Some(trained) = doc.task_options.as_ref().map(|o| o.get("kwargs").cloned().unwrap_or_default()) {
        let asked = task_ref.native_task().map(|t| t.options.changed_json()).unwrap_or_default();
        if trained != asked {
            return Err(UserError(format!(
                "policy file {} was trained with the [task] arguments {trained}, and this evaluation's task has {}: \
                 evaluate its run directory, or give the same arguments in a [task] table (--config)",
                policy.display(),
                if asked.as_object().is_some_and(|m| m.is_empty()) {
                    "Gymnasium's defaults".to_string()
                } else {
                    asked.to_string()
                }
            ))
            .into());
        }
    }
    Ok((task_ref, doc))
}

/// Episode returns of a policy file on a task.
pub fn run(task: &TaskSection, policy: &Path, episodes: usize, seed: u64, as_json: bool) -> anyhow::Result<()> {
    let (task_ref, doc) = checked(task, policy, episodes)?;
    let (spec, params, norm) = doc
        .into_parts(task_ref.obs_dim(), task_ref.act_dim())
        .map_err(|why| UserError(format!("policy file {}: {why}", policy.display())))?;
    let seeds: Vec<u64> = (0..episodes as u64).map(|e| derive(seed, &[kind::EVAL, e])).collect();
    let (returns, steps): (Vec<f64>, Vec<u64>) = match &task_ref {
        TaskRef::Native(native) => {
            let mut t = native.load()?;
            let mut ws = Workspace::new(&spec);
            seeds
                .iter()
                .map(|&s| {
                    let out = rollout(&mut t, &spec, &params, norm.as_ref(), s, None, &mut ws);
                    (out.ret, out.steps as u64)
                })
                .unzip()
        }
        TaskRef::Gym(_) => {
            // One Python worker (a gym: task has no Rust worker, so `exe` is not used).
            let mut farm = hdca_farm::Farm::start(hdca_farm::FarmOptions {
                depth: 1,
                ..hdca_farm::FarmOptions::new(task_ref.clone(), spec.clone(), 1, std::env::current_exe()?)
            })?;
            let evals = vec![EvalRequest { index: 0, deltas: vec![], seeds, noise: None, block: vec![] }];
            let p = Proposal { iteration: 0, block: vec![], evals, confirmation: false };
            let mut r = farm.evaluate(&p, &params, norm.as_ref())?;
            farm.shutdown();
            let r = r.remove(0);
            anyhow::ensure!(!r.failed, "the Python worker could not run the episodes (see the log above)");
            (r.returns, r.steps)
        }
    };
    let name = task_ref.name();
    let n = returns.len() as f64;
    let mean = returns.iter().sum::<f64>() / n;
    let std = if returns.len() > 1 {
        (returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
    } else {
        0.0
    };
    // A file can pass validation and still diverge (a normalisation std of 1e-320, a mean of
    // 1e308): its numbers are no evaluation, so none are printed and the exit code says so.
    if let Some((i, r)) = returns.iter().enumerate().find(|(_, r)| !r.is_finite()) {
        return Err(UserError(format!(
            "policy file {}: episode {i} gave a non-finite return ({r}): the policy's actions overflow \
             (check its obs_norm and weights); no evaluation to report",
            policy.display()
        ))
        .into());
    }
    if !(mean.is_finite() && std.is_finite()) {
        return Err(UserError(format!(
            "policy file {}: the returns' mean ± std overflow ({mean} ± {std}); no evaluation to report",
            policy.display()
        ))
        .into());
    }
    if as_json {
        let doc = json!({ "task": name, "policy": policy.display().to_string(), "episodes": episodes,
                          "seed": seed, "mean": mean, "std": std, "returns": returns, "steps": steps });
        println!("{doc}");
    } else {
        println!("{name}: {episodes} episodes, return {mean:.3} ± {std:.3} (sample std)");
        for (i, (r, s)) in returns.iter().zip(&steps).enumerate() {
            println!("  episode {i:>3}: return {r:>10.3}  steps {s:>4}");
        }
    }
    Ok(())
}

/// The Gymnasium id a task name stands for: a native task and its `gym:` twin ("Hopper" and
/// "gym:Hopper-v5") are one task, with the same dynamics and the same policy.
fn gym_name(name: &str) -> String {
    match name.parse::<hdca_tasks::TaskId>() {
        Ok(t) => t.info().gym_id.to_string(),
        Err(_) => name.strip_prefix("gym:").unwrap_or(name).to_string(),
    }
}

/// `eval --video`: where the frames go and their size.
pub struct Video {
    /// The video file.
    pub out: PathBuf,
    /// Frame width (MuJoCo tasks).
    pub width: Option<u32>,
    /// Frame height (MuJoCo tasks).
    pub height: Option<u32>,
}

/// The exit code of `python -m hdca_farm.video` when offscreen GL cannot start.
const NO_GL: i32 = 3;

/// Render eval's episodes into a video with the provisioned Python (python/hdca_farm/video.py),
/// which also prints eval's summary: the same episodes, initial states and actions, so the same
/// returns. MuJoCo renders through EGL, or OSMesa when EGL cannot start; a `MUJOCO_GL` the user
/// set is used alone.
pub fn run_video(
    task: &TaskSection,
    policy: &Path,
    episodes: usize,
    seed: u64,
    as_json: bool,
    v: &Video,
) -> anyhow::Result<()> {
    let (task_ref, _) = checked(task, policy, episodes)?;
    // The renderer builds the task with gymnasium.make: a native task's changed [task] arguments
    // go to it as keywords, and its reset rule (which arguments such as reset_noise_scale change)
    // as the Python workers of a run get it, so the episodes are eval's.
    let native = task_ref
        .native_task()
        .filter(|t| !t.options.is_default())
        .map(|t| (t.options.changed_json().to_string(), t.reset.to_string()));
    for (name, px) in [("--width", v.width), ("--height", v.height)] {
        if let Some(px) = px
            && (!(16..=4096).contains(&px) || px % 2 == 1)
        {
            return Err(UserError(format!("{name} {px}: frames must be 16..=4096 pixels and even (H.264)")).into());
        }
    }
    if let Some(dir) = v.out.parent().filter(|d| !d.as_os_str().is_empty())
        && !dir.is_dir()
    {
        return Err(UserError(format!("--video {}: no directory {}", v.out.display(), dir.display())).into());
    }
    let user_gl = std::env::var("MUJOCO_GL").ok().filter(|g| !g.is_empty());
    let tries: Vec<String> = match &user_gl {
        Some(g) => vec![g.clone()],
        None => vec!["egl".into(), "osmesa".into()],
    };
    let mut causes = Vec::new();
    for gl in &tries {
        let mut cmd = std::process::Command::new(hdca_tasks::python_exe());
        cmd.args(["-m", "hdca_farm.video", "--policy"]).arg(policy).arg("--out").arg(&v.out);
        cmd.args(["--episodes", &episodes.to_string(), "--seed", &seed.to_string()]);
        if let Some((kwargs, reset)) = &native {
            cmd.args(["--task-kwargs", kwargs, "--reset", reset]);
        }
        if let Some(w) = v.width {
            cmd.args(["--width", &w.to_string()]);
        }
        if let Some(h) = v.height {
            cmd.args(["--height", &h.to_string()]);
        }
        if as_json {
            cmd.arg("--json");
        }
        // Stdout (eval's summary) passes through; stderr is kept, so that a GL that cannot start
        // ends as one line of ours instead of a loader's warnings.
        cmd.env("MUJOCO_GL", gl).env("PYOPENGL_PLATFORM", gl).stderr(std::process::Stdio::piped());
        let out = cmd.output().map_err(|e| {
            UserError(format!(
                "cannot run {} ({e}); run scripts/provision or set HDCA_FARM_PYTHON",
                hdca_tasks::python_exe().display()
            ))
        })?;
        let err = String::from_utf8_lossy(&out.stderr);
        if out.status.code() != Some(NO_GL) {
            use std::io::Write;
            let _ = std::io::stdout().write_all(&out.stdout);
            eprint!("{err}");
        }
        match out.status.code() {
            Some(0) => return Ok(()),
            Some(NO_GL) => {
                let prefix = format!("cannot render offscreen with MUJOCO_GL={gl}: ");
                let why = err.lines().rev().find_map(|l| l.split_once(&prefix).map(|(_, w)| w.to_string()));
                causes.push(format!("{gl}: {}", why.unwrap_or_else(|| "no reason given".into())));
            }
            Some(2) => return Err(UserError("the video renderer refused its arguments (above)".into()).into()),
            _ => anyhow::bail!("the video renderer failed ({}; its messages are above)", out.status),
        }
    }
    anyhow::bail!(
        "cannot render offscreen (tried MUJOCO_GL={}): install Mesa's EGL (Debian: apt-get install libegl1 libgl1-mesa-dri) \
         or OSMesa (apt-get install libosmesa6) [{}]",
        tries.join(", then "),
        causes.join("; ")
    )
}
