//! Seeing results: each run's curve.png, `plot`, `runs`, TensorBoard scalars and the Python API.

use std::path::Path;
use std::process::Output;

use crate::common::*;

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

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
