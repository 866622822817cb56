//! The hdca-farm binary end to end: training, eval, and clear errors for bad input.

use crate::common::*;

#[test]
fn hdca_improves_swimmer_from_zero_in_a_few_small_iterations() {
    let dir = tmp_dir!("swimmer");
    let o = run(bin()
        .args(["train", "--env", "Swimmer", "--max-iterations", "4", "--candidates", "8"])
        .arg("--run-dir")
        .arg(&dir));
    assert!(o.status.success(), "{}", stderr(&o));
    let m = metrics(&dir);
    assert_eq!(m.len(), 4);
    let first = m[0]["mean"].as_f64().unwrap();
    // The zero policy drifts a few units; any working HDCA gets far beyond that in 4 iterations.
    assert!(first.abs() < 20.0, "zero policy returned {first}");
    assert!(m.iter().filter(|r| r["accepted"].as_bool().unwrap()).count() >= 2);
    // Evaluate the trained policy independently with fresh episodes.
    let o = run(bin()
        .args(["eval", "--env", "Swimmer", "--episodes", "5", "--seed", "3", "--json", "--policy"])
        .arg(dir.join("policy.json")));
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let mean = v["mean"].as_f64().unwrap();
    assert!(mean > first + 50.0, "trained policy returns {mean}, zero policy {first}");
    assert_eq!(v["returns"].as_array().unwrap().len(), 5);
    for f in ["config.toml", "best.json", "status.json"] {
        assert!(dir.join(f).is_file(), "{f} missing");
    }
}

#[test]
fn same_seed_gives_same_policy_bytes() {
    let (a, b) = (tmp_dir!("det-a"), tmp_dir!("det-b"));
    for d in [&a, &b] {
        let o = run(bin()
            .args(["train", "--env", "Hopper", "--max-iterations", "2", "--candidates", "4"])
            .arg("--run-dir")
            .arg(d));
        assert!(o.status.success(), "{}", stderr(&o));
    }
    assert_eq!(std::fs::read(a.join("policy.json")).unwrap(), std::fs::read(b.join("policy.json")).unwrap());
}

/// `config` prints exactly the config.toml a run with the same flags writes (scripts/study's
/// `reuse` relies on it), and names a bad config key as `start` does.
#[test]
fn config_prints_what_a_run_writes() {
    let dir = tmp_dir!("config");
    let flags =
        ["--env", "Hopper", "--seed", "7", "--max-iterations", "1", "--candidates", "4", "--max-env-steps", "90000"];
    let o = run(bin().arg("train").args(flags).arg("--run-dir").arg(&dir));
    assert!(o.status.success(), "{}", stderr(&o));
    let o = run(bin().arg("config").args(flags));
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(String::from_utf8(o.stdout).unwrap(), std::fs::read_to_string(dir.join("config.toml")).unwrap());
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, "[hdca]\ncandidate = 3\n").unwrap();
    let o = run(bin().args(["config", "--env", "Hopper", "--config"]).arg(&bad));
    assert_user_error(&o, &["bad.toml", "candidate"]);
    // `--of` prints a run's config as `resume` reads it: here the file itself.
    let o = run(bin().args(["config", "--of"]).arg(&dir));
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(String::from_utf8(o.stdout).unwrap(), std::fs::read_to_string(dir.join("config.toml")).unwrap());
    assert_user_error(&run(bin().args(["config", "--of"]).arg(dir.join("nothing"))), &["is not a run directory"]);
    // An old spelling still reads, with a warning naming both spellings.
    let old = dir.join("old.toml");
    std::fs::write(&old, "[hdca]\nevaluation = \"chain-confirm\"\n[screen]\nchain-steps = 3\n").unwrap();
    let o = run(bin().args(["config", "--env", "Hopper", "--config"]).arg(&old));
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("`screen.chain-steps` is now spelled `chain.steps`"), "{}", stderr(&o));
    assert!(String::from_utf8(o.stdout).unwrap().contains("[chain]\nsteps = 3\n"));
    // --explain lists every key; with --env, the task's values.
    let o = run(bin().args(["config", "--explain", "--env", "Hopper"]));
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(String::from_utf8(o.stdout).unwrap().contains("| `hdca.candidates` | integer | `64` |"));
}

#[test]
fn unknown_task_is_named() {
    assert_user_error(&run(bin().args(["train", "--env", "Hoppper"])), &["unknown task", "Hoppper", "Hopper"]);
}

#[test]
fn rollouts_below_two_is_refused() {
    assert_user_error(&run(bin().args(["train", "--env", "Swimmer", "--rollouts", "1"])), &["rollouts", "at least 2"]);
}

#[test]
fn malformed_config_names_file_and_key() {
    let d = tmp_dir!("cfg");
    let f = d.join("bad.toml");
    std::fs::write(&f, "[hdca]\nblock-sise = 3\n").unwrap();
    assert_user_error(&run(bin().args(["train", "--env", "Swimmer", "--config"]).arg(&f)), &["bad.toml", "block-sise"]);
    std::fs::write(&f, "[hdca\n").unwrap();
    assert_user_error(&run(bin().args(["train", "--env", "Swimmer", "--config"]).arg(&f)), &["bad.toml"]);
}

#[test]
fn policy_of_wrong_dimensions_or_format_is_refused() {
    let dir = tmp_dir!("poldims");
    let o = run(bin()
        .args(["train", "--env", "Swimmer", "--max-iterations", "1", "--candidates", "2"])
        .arg("--run-dir")
        .arg(&dir));
    assert!(o.status.success(), "{}", stderr(&o));
    let pol = dir.join("policy.json");
    assert_user_error(&run(bin().args(["eval", "--env", "Hopper", "--policy"]).arg(&pol)), &["trained on Swimmer"]);
    // A file that claims the right task but has the wrong shape is refused for its shape.
    let mut doc: serde_json::Value = serde_json::from_slice(&std::fs::read(&pol).unwrap()).unwrap();
    doc["task"] = serde_json::json!("Hopper");
    let liar = dir.join("liar.json");
    std::fs::write(&liar, doc.to_string()).unwrap();
    assert_user_error(&run(bin().args(["eval", "--env", "Hopper", "--policy"]).arg(&liar)), &["obs_dim 8", "needs 11"]);
    let junk = dir.join("junk.json");
    std::fs::write(&junk, "{\"format\": \"something-else\"}").unwrap();
    assert_user_error(&run(bin().args(["eval", "--env", "Swimmer", "--policy"]).arg(&junk)), &["junk.json"]);
    let mut doc: serde_json::Value = serde_json::from_slice(&std::fs::read(&pol).unwrap()).unwrap();
    doc["layers"][0]["weight"][0].as_array_mut().unwrap().pop();
    std::fs::write(&junk, doc.to_string()).unwrap();
    assert_user_error(&run(bin().args(["eval", "--env", "Swimmer", "--policy"]).arg(&junk)), &["layer 0 weight"]);
}

/// `algo` improves Swimmer from a zero policy in 10 iterations. ARS's published Swimmer setting
/// (N = 1, b = 1) is too noisy for that; the test uses a test-sized N = 8, b = 4, 8 ES pairs and
/// 8 candidates. The rest is the default config. One test per method, so they run in parallel.
fn improves_swimmer_from_zero_in_a_test_sized_run(algo: &str) {
    let d = tmp_dir!(&format!("methods-{algo}"));
    let ars = d.join("ars.toml");
    std::fs::write(&ars, "[ars]\ndirections = 8\ntop = 4\nnoise = 0.03\nstep-size = 0.02\n[es]\npairs = 8\n").unwrap();
    let dir = d.join(algo);
    let mut c = bin();
    c.args(["--log-level", "warn", "train", "--env", "Swimmer", "--algo", algo, "--max-iterations", "10"]);
    c.args(["--candidates", "8", "--config"]).arg(&ars);
    let o = run(c.arg("--run-dir").arg(&dir));
    assert!(o.status.success(), "{algo}: {}", stderr(&o));
    let m = metrics(&dir);
    let (first, last) = (m[0]["mean"].as_f64().unwrap(), m.last().unwrap()["mean"].as_f64().unwrap());
    assert!(last > first + 20.0, "{algo}: Swimmer went from {first} to {last}");
}

#[test]
fn hdca_improves_swimmer_from_zero_in_a_test_sized_run() {
    improves_swimmer_from_zero_in_a_test_sized_run("hdca");
}

#[test]
fn abca_improves_swimmer_from_zero_in_a_test_sized_run() {
    improves_swimmer_from_zero_in_a_test_sized_run("abca");
}

#[test]
fn ars_improves_swimmer_from_zero_in_a_test_sized_run() {
    improves_swimmer_from_zero_in_a_test_sized_run("ars");
}

#[test]
fn es_improves_swimmer_from_zero_in_a_test_sized_run() {
    improves_swimmer_from_zero_in_a_test_sized_run("es");
}

#[test]
fn gld_improves_swimmer_from_zero_in_a_test_sized_run() {
    improves_swimmer_from_zero_in_a_test_sized_run("gld");
}

#[test]
fn cmaes_improves_swimmer_from_zero_in_a_test_sized_run() {
    improves_swimmer_from_zero_in_a_test_sized_run("cmaes");
}

#[test]
fn resume_of_a_missing_run_directory_is_refused_without_creating_it() {
    // Regression: the run lock used to create the directory before the error.
    let dir = std::env::temp_dir().join(format!("hdca-cli-no-such-run-{}", std::process::id()));
    assert_user_error(&run(bin().arg("resume").arg(&dir)), &["is not a run directory", "hdca-cli-no-such-run"]);
    assert!(!dir.exists(), "resume created {}", dir.display());
}

/// Every size and value a user sets, out of range: exit 2, a message that names it, and no run
/// directory left behind (nothing starts before the input is checked).
#[test]
fn out_of_range_flags_config_keys_and_policy_fields_are_refused_by_name() {
    let d = tmp_dir!("table");
    // (what, args after the subcommand's --env/--run-dir, config text, words the message must hold)
    let start = |extra: &[&str]| -> Vec<String> {
        ["start", "--env", "Swimmer"].iter().chain(extra).map(|s| s.to_string()).collect()
    };
    let cases: Vec<(&str, Vec<String>, &str, Vec<&str>)> = vec![
        ("workers", start(&["--workers", "100000"]), "", vec!["--workers", "256"]),
        ("external", start(&["--workers", "1", "--external", "20000"]), "", vec!["--external", "256"]),
        ("slots", start(&["--workers", "200", "--external", "100"]), "", vec!["--workers", "256"]),
        ("wait", start(&["--workers", "1", "--wait-workers", "5"]), "", vec!["--wait-workers"]),
        ("candidates", start(&["--candidates", "10000000"]), "", vec!["candidates", "100000"]),
        ("candidates-zero", start(&["--candidates", "0"]), "", vec!["candidates"]),
        ("rollouts", start(&["--rollouts", "1000000"]), "", vec!["rollouts", "10000"]),
        ("rollouts-one", start(&["--rollouts", "1"]), "", vec!["rollouts", "at least 2"]),
        ("per-round", start(&["--candidates", "90000", "--rollouts", "9000"]), "", vec!["candidates", "rollouts"]),
        ("iterations", start(&["--max-iterations", "0"]), "", vec!["max-iterations"]),
        (
            "hidden",
            start(&[]),
            "[policy]\nkind = \"mlp\"\nhidden = 18446744073709551615\n",
            // Beyond TOML's integers: the parser names the line and the value.
            vec!["hidden.toml", "line 3", "18446744073709551615", "too large"],
        ),
        ("hidden-big", start(&[]), "[policy]\nkind = \"mlp\"\nhidden = 10000000\n", vec!["parameters", "hidden"]),
        ("hidden-zero", start(&[]), "[policy]\nkind = \"mlp\"\nhidden = 0\n", vec!["policy.hidden"]),
        ("verify", start(&[]), "[verify]\nepisodes = 1000000\n", vec!["verify.episodes"]),
        ("screen", start(&[]), "[screen]\nrounds = 1000\n", vec!["screen.rounds"]),
        ("radii", start(&[]), "[geometry]\nradii = []\n", vec!["geometry.radii"]),
        ("alpha", start(&[]), "[hdca]\nalpha = 1.5\n", vec!["alpha"]),
        ("range", start(&[]), "[hdca]\nsearch-range = -1.0\n", vec!["search-range"]),
        ("block", start(&[]), "[hdca]\nblock-size = 99\n", vec!["block-size"]),
        ("ars", start(&["--algo", "ars"]), "[ars]\ndirections = 1000000\n", vec!["ars.directions"]),
        ("es", start(&["--algo", "es"]), "[es]\npairs = 1000000\n", vec!["es.pairs"]),
        ("key", start(&[]), "[hdca]\ncandidatez = 3\n", vec!["candidatez"]),
        ("algo", start(&["--algo", "sgd"]), "", vec!["sgd"]),
        (
            "log-level",
            vec!["--log-level".into(), "verbose".into(), "start".into(), "--env".into(), "Swimmer".into()],
            "",
            vec!["verbose", "--log-level"],
        ),
        ("env", vec!["start".into(), "--env".into(), "Hoper".into()], "", vec!["Hoper"]),
        (
            "eval-episodes",
            vec![
                "eval".into(),
                "--env".into(),
                "Swimmer".into(),
                "--episodes".into(),
                "100000000".into(),
                "--policy".into(),
                "x.json".into(),
            ],
            "",
            vec!["--episodes"],
        ),
    ];
    // A TMPDIR of its own: whatever namespace a refused run made would show in it.
    let tmpdir = d.join("tmp");
    std::fs::create_dir_all(&tmpdir).unwrap();
    for (name, args, config, words) in cases {
        let dir = d.join(format!("run-{name}"));
        let mut c = bin();
        c.env("TMPDIR", &tmpdir).args(&args);
        if args[0] != "eval" && args[0] != "--log-level" && name != "env" {
            c.arg("--run-dir").arg(&dir);
        }
        if !config.is_empty() {
            let f = d.join(format!("{name}.toml"));
            std::fs::write(&f, config).unwrap();
            c.arg("--config").arg(f);
        }
        let o = run(&mut c);
        let e = stderr(&o);
        assert_eq!(o.status.code(), Some(2), "{name}: {args:?} gave {:?}: {e}", o.status);
        for w in &words {
            assert!(e.contains(w), "{name}: the message does not name {w:?}: {e}");
        }
        assert!(!e.contains("panicked"), "{name}: {e}");
        assert!(!dir.exists(), "{name}: a refused run left {} behind", dir.display());
        let ns: Vec<_> =
            std::fs::read_dir(&tmpdir).unwrap().flatten().flat_map(|e| std::fs::read_dir(e.path())).flatten().collect();
        assert!(ns.is_empty(), "{name}: a refused run left a namespace behind: {ns:?}");
    }
    // A negative target is a number, not a flag (Pendulum's returns are negative).
    let dir = d.join("negative-target");
    let o = run(bin()
        .args(["train", "--env", "Swimmer", "--max-iterations", "1", "--candidates", "2", "--target", "-200"])
        .arg("--run-dir")
        .arg(&dir));
    assert!(o.status.success(), "{}", stderr(&o));
}

#[test]
fn every_field_of_a_policy_file_is_checked_and_the_task_compared() {
    let dir = tmp_dir!("polfields");
    let o = run(bin()
        .args(["train", "--env", "Swimmer", "--max-iterations", "1", "--candidates", "2"])
        .arg("--run-dir")
        .arg(&dir));
    assert!(o.status.success(), "{}", stderr(&o));
    let good: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("policy.json")).unwrap()).unwrap();
    let with_norm = |mut d: serde_json::Value| {
        d["obs_norm"] = serde_json::json!({"mean": vec![0.0; 8], "std": vec![1.0; 8], "count": 10});
        d
    };
    type Edit = fn(&mut serde_json::Value);
    let cases: [(&str, Edit, &str); 5] = [
        ("bounds", |d| d["action_low"][0] = serde_json::json!(2.0), "action_low[0]"),
        ("std-zero", |d| d["obs_norm"]["std"][3] = serde_json::json!(0.0), "obs_norm.std[3]"),
        ("std-negative", |d| d["obs_norm"]["std"][0] = serde_json::json!(-1.0), "obs_norm.std[0]"),
        ("task", |d| d["task"] = serde_json::json!("Walker2d"), "trained on Walker2d"),
        ("version", |d| d["version"] = serde_json::json!(99), "version 99"),
    ];
    for (name, edit, words) in cases {
        let mut doc = with_norm(good.clone());
        edit(&mut doc);
        let f = dir.join(format!("{name}.json"));
        std::fs::write(&f, doc.to_string()).unwrap();
        assert_user_error(
            &run(bin().args(["eval", "--env", "Swimmer", "--episodes", "1", "--policy"]).arg(&f)),
            &[words],
        );
    }
    // The Gymnasium twin of a native task is the same task.
    let mut doc = good.clone();
    doc["task"] = serde_json::json!("gym:Swimmer-v5");
    let f = dir.join("twin.json");
    std::fs::write(&f, doc.to_string()).unwrap();
    let o = run(bin().args(["eval", "--env", "Swimmer", "--episodes", "1", "--policy"]).arg(&f));
    assert!(o.status.success(), "{}", stderr(&o));
    // A file above the size limit is refused without being read whole.
    let big = dir.join("big.json");
    let f = std::fs::File::create(&big).unwrap();
    f.set_len(hdca_policy::MAX_POLICY_FILE_BYTES + 1).unwrap();
    assert_user_error(&run(bin().args(["eval", "--env", "Swimmer", "--policy"]).arg(&big)), &["big.json", "limit"]);
}
