//! Seeing results: each run's curve.png, `plot`, `runs`, TensorBoard scalars and the Python API.

use std::path::Path;
use std::process::Output;

use crate::common::*;

/// Width and height from a PNG's header.
fn png_size(path: &Path) -> (u32, u32) {
    let b = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert_eq!(&b[..8], b"\x89PNG\r\n\x1a\n", "{} is not a PNG", path.display());
    let be = |i: usize| u32::from_be_bytes(b[i..i + 4].try_into().unwrap());
    (be(16), be(20))
}

/// A small in-process Swimmer run.
fn swimmer(dir: &Path, seed: &str) {
    let o = bin()
        .args(["train", "--env", "Swimmer", "--max-iterations", "4", "--candidates", "8", "--seed", seed, "--run-dir"])
        .arg(dir)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
}

#[test]
fn every_run_draws_its_curve_and_plot_groups_seeds() {
    let (a, b) = (tmp_dir!("curve-a"), tmp_dir!("curve-b"));
    swimmer(&a, "1");
    swimmer(&b, "2");
    for d in [&a, &b] {
        assert_eq!(png_size(&d.join("curve.png")), (960, 600));
    }
    let out = tmp_dir!("plots");
    let svg = out.join("both.svg");
    let o = bin().arg("plot").arg(&*a).arg(&*b).args(["--group", "--x", "env-steps", "-o"]).arg(&svg).output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let text = std::fs::read_to_string(&svg).unwrap();
    assert!(text.contains("Swimmer hdca (mean, min-max of seeds 1 2)"), "{text}");
    assert!(text.contains("environment steps (millions)") && text.contains("target 325"), "{text}");
    // Ungrouped: one legend entry per run directory.
    let svg2 = out.join("each.svg");
    let o = bin().arg("plot").arg(&*a).arg(&*b).arg("-o").arg(&svg2).output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let text = std::fs::read_to_string(&svg2).unwrap();
    for d in [&a, &b] {
        assert!(text.contains(&*d.file_name().unwrap().to_string_lossy()), "{text}");
    }
    let png = out.join("one.png");
    let o = bin().arg("plot").arg(&*a).args(["--x", "seconds", "-o"]).arg(&png).output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(png_size(&png), (960, 600));
}

#[test]
fn plot_names_what_is_wrong() {
    let a = tmp_dir!("plot-bad");
    swimmer(&a, "1");
    let out = tmp_dir!("plot-bad-out");
    let check = |o: Output, needle: &str| {
        assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
        assert!(stderr(&o).contains(needle), "expected {needle:?} in: {}", stderr(&o));
    };
    check(bin().arg("plot").arg(&*a).arg("-o").arg(out.join("x.jpg")).output().unwrap(), "must end in .png or .svg");
    check(bin().arg("plot").arg(out.join("nope")).output().unwrap(), "not a run directory");
    check(bin().arg("plot").arg(&*a).args(["--x", "hours"]).output().unwrap(), "hours");
    let m = a.join("metrics.jsonl");
    let mut text = std::fs::read_to_string(&m).unwrap();
    text.insert_str(0, "{not json\n");
    std::fs::write(&m, text).unwrap();
    check(bin().arg("plot").arg(&*a).arg("-o").arg(out.join("x.png")).output().unwrap(), "metrics.jsonl:1");
}

#[test]
fn tensorboard_reads_the_scalars_of_metrics_jsonl() {
    let dir = tmp_dir!("tensorboard");
    swimmer(&dir, "1");
    // As after a kill: the newest checkpoints are gone, so the resume redoes iterations 2 and 3,
    // whose scalars the first event file already holds. The resumed session adds its own file,
    // and TensorBoard must show every iteration once.
    let mut ckpts: Vec<_> = std::fs::read_dir(dir.join("checkpoints")).unwrap().map(|e| e.unwrap().path()).collect();
    ckpts.sort();
    assert!(ckpts.last().unwrap().ends_with("iter-00000004.json"), "{ckpts:?}");
    for c in &ckpts[ckpts.len() - 2..] {
        std::fs::remove_file(c).unwrap();
    }
    let o = bin().arg("resume").arg(&*dir).args(["--max-iterations", "6"]).output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let files = std::fs::read_dir(dir.join("tensorboard")).unwrap().count();
    assert_eq!(files, 2, "one event file per session");
    let o = python()
        .arg(root().join("tests/python/tools/read_tensorboard.py"))
        .arg(dir.join("tensorboard"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let tb: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let m = metrics(&dir);
    assert_eq!(m.len(), 6);
    for (tag, field) in [("return/mean", "mean"), ("return/std", "std"), ("progress/env_steps", "env_steps")] {
        let series = tb[tag].as_array().unwrap_or_else(|| panic!("{tag} missing: {tb}"));
        assert_eq!(series.len(), m.len(), "{tag}: {series:?}");
        for (point, line) in series.iter().zip(&m) {
            assert_eq!(point[0], line["iteration"], "{tag}");
            // Event files hold 32-bit floats.
            let (got, want) = (point[1].as_f64().unwrap(), line[field].as_f64().unwrap());
            assert!((got - want).abs() <= 1e-6 * want.abs().max(1.0), "{tag} at {}: {got} vs {want}", point[0]);
        }
    }
    let accepted: Vec<f64> = tb["test/accepted"].as_array().unwrap().iter().map(|p| p[1].as_f64().unwrap()).collect();
    let want: Vec<f64> = m.iter().map(|l| if l["accepted"].as_bool().unwrap() { 1.0 } else { 0.0 }).collect();
    assert_eq!(accepted, want);
}

#[test]
fn start_ends_with_a_summary_and_runs_lists_every_run() {
    let root_dir = tmp_dir!("runs-list");
    let a = root_dir.join("a");
    let o = bin()
        .args(["train", "--env", "Swimmer", "--max-iterations", "3", "--candidates", "8", "--run-dir"])
        .arg(&a)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    // Stdout is data only: one JSON line. The person's summary and the time to budget are on stderr.
    let out = String::from_utf8(o.stdout.clone()).unwrap();
    assert_eq!(out.lines().count(), 1, "{out}");
    serde_json::from_str::<serde_json::Value>(&out).unwrap();
    let err = stderr(&o);
    for needle in [
        "budget spent in ≤",
        "finished: iteration limit reached",
        "best         mean − std",
        "curve.png",
        "tensorboard --logdir",
    ] {
        assert!(err.contains(needle), "{needle:?} missing from: {err}");
    }
    let b = root_dir.join("nested").join("b");
    swimmer(&b, "2");
    // A session that was interrupted says so in status.json.
    let st = b.join("status.json");
    let mut doc = json(&st);
    doc["state"] = "interrupted".into();
    std::fs::write(&st, doc.to_string()).unwrap();
    std::fs::create_dir_all(root_dir.join("not-a-run")).unwrap();

    let o = bin().arg("runs").arg(&*root_dir).output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let table = String::from_utf8(o.stdout).unwrap();
    let lines: Vec<&str> = table.lines().collect();
    assert_eq!(lines.len(), 3, "{table}");
    assert!(lines[0].starts_with("RUN") && lines[0].contains("BEST MEAN-STD"), "{table}");
    let cells = |l: &str| l.split_whitespace().map(str::to_string).collect::<Vec<_>>();
    assert_eq!(cells(lines[1])[..5], ["a", "Swimmer", "hdca", "finished", "3"], "{table}");
    assert_eq!(cells(lines[2])[..5], ["nested/b", "Swimmer", "hdca", "interrupted", "4"], "{table}");

    let o = bin().arg("runs").arg(&*root_dir).arg("--json").output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let docs: Vec<serde_json::Value> =
        String::from_utf8(o.stdout).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(docs.len(), 2);
    assert_eq!(docs[0]["iterations_done"], 3);
    assert!(docs[0]["best_mean_minus_std"].as_f64().is_some() && docs[0]["age_s"].as_f64().unwrap() >= 0.0);

    let o = bin().arg("runs").arg(root_dir.join("missing")).output().unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("is not a directory"), "{}", stderr(&o));
}

#[test]
fn the_python_api_example_gets_the_returns_of_eval() {
    let dir = tmp_dir!("py-api");
    swimmer(&dir, "3");
    let o = bin().arg("eval").arg(&*dir).args(["--episodes", "3", "--seed", "4", "--json"]).output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let eval: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let o = python()
        .arg(root().join("python/examples/evaluate_in_gymnasium.py"))
        .arg(&*dir)
        .args(["--episodes", "3", "--seed", "4", "--json"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let py: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    // Bit for bit: the same episodes from the same initial states with the same actions.
    assert_eq!(py["returns"], eval["returns"], "python {py}\neval {eval}");
    assert_eq!(py["steps"], eval["steps"]);
    assert!(eval["returns"].as_array().unwrap().iter().any(|r| r.as_f64().unwrap().abs() > 1.0), "{eval}");
}

#[test]
fn eval_renders_a_video_of_its_episodes() {
    let dir = tmp_dir!("video");
    let o = bin()
        .args(["train", "--env", "Hopper", "--max-iterations", "1", "--candidates", "4", "--run-dir"])
        .arg(&*dir)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let mp4 = dir.join("hop.mp4");
    let o = bin()
        .arg("eval")
        .arg(&*dir)
        .args(["--json", "--width", "64", "--height", "48", "--video"])
        .arg(&mp4)
        .env_remove("MUJOCO_GL")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let doc: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    // The episode is eval's own: the same return as without the video.
    let plain = bin().arg("eval").arg(&*dir).args(["--episodes", "1", "--json"]).output().unwrap();
    let plain: serde_json::Value = serde_json::from_slice(&plain.stdout).unwrap();
    assert_eq!(doc["returns"], plain["returns"], "{doc}\n{plain}");
    let steps = doc["steps"][0].as_u64().unwrap();
    let o = python().arg(root().join("tests/python/tools/video_frames.py")).arg(&mp4).output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    // The initial state, then one frame per step.
    assert_eq!(v["frames"].as_u64().unwrap(), steps + 1, "{v}");
    assert_eq!((v["width"].as_u64().unwrap(), v["height"].as_u64().unwrap()), (64, 48), "{v}");
    assert!(v["distinct"].as_u64().unwrap() > steps / 2, "the frames hardly change: {v}");

    // A run with changed [task] arguments (another reset noise, which the renderer's reset must
    // follow, and another cost): the video's episodes are still eval's.
    let args = dir.join("args.toml");
    std::fs::write(&args, "[task]\nname = \"Hopper\"\nreset_noise_scale = 0.05\nctrl_cost_weight = 0.01\n").unwrap();
    let run2 = dir.join("args-run");
    let o = bin()
        .args(["train", "--env", "Hopper", "--max-iterations", "1", "--candidates", "4", "--config"])
        .arg(&args)
        .arg("--run-dir")
        .arg(&run2)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let o = bin()
        .arg("eval")
        .arg(&run2)
        .args(["--json", "--episodes", "2", "--width", "32", "--height", "32", "--video"])
        .arg(dir.join("args.mp4"))
        .env_remove("MUJOCO_GL")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let video: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let o = bin().arg("eval").arg(&run2).args(["--json", "--episodes", "2"]).output().unwrap();
    let plain2: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(video["returns"], plain2["returns"], "{video}\n{plain2}");
    assert_ne!(plain2["returns"], plain["returns"], "the arguments changed nothing");

    // No usable GL: exit 1 and one line saying what to install.
    let o = bin()
        .arg("eval")
        .arg(&*dir)
        .arg("--video")
        .arg(dir.join("x.mp4"))
        .env("MUJOCO_GL", "glfw")
        .env("DISPLAY", ":12345")
        .env_remove("WAYLAND_DISPLAY")
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("cannot render offscreen (tried MUJOCO_GL=glfw)") && stderr(&o).contains("apt-get install"),
        "{}",
        stderr(&o)
    );
    assert_eq!(stderr(&o).trim_end().lines().count(), 1, "{}", stderr(&o));
    // Bad sizes are refused before anything runs.
    let o = bin().arg("eval").arg(&*dir).args(["--width", "63", "--video"]).arg(dir.join("y.mp4")).output().unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("--width 63"), "{}", stderr(&o));
}
