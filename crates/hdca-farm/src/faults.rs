//! The test-only fault injector's grammar (`HDCA_FARM_FAULT`), one for Rust and Python workers.
//!
//! Rust workers carry faults out only in a build with the `fault-injection` feature (scripts/test
//! turns it on); any other build refuses a run with `HDCA_FARM_FAULT` set, by name, rather than
//! ignoring it.
//!
//! Comma-separated `KIND@SELECTOR` rules. Selectors:
//! - `job=N`: the run's job N (once: a re-queued job gets a new id);
//! - `nth=K`: the K-th job this worker process gets, counted from 0;
//! - `iter=I:req=R`: request R of iteration I, on every attempt (a poisoned request);
//! - `start`: before the handshake (a crash loop).
//!
//! Kinds are what a worker can do wrong; each implementation supports its own ([`RUST_KINDS`],
//! and `PYTHON_KINDS` in python/hdca_farm/worker.py) and refuses the others with a message,
//! so a rule is never silently ignored. `tests/data/fault_rules.json`, written from this parser,
//! is what python/hdca_farm's parser is checked against.

/// What a Rust worker can be told to do wrong.
pub const RUST_KINDS: &[&str] = &["segv", "abort", "kill", "hang", "nan", "wrongjob", "short", "protocol", "exit"];

/// When a rule fires.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Selector {
    /// The run's job with this id.
    Job(u64),
    /// The K-th job this process gets (from 0).
    Nth(u64),
    /// Request R of iteration I, every attempt.
    IterReq(u64, u32),
    /// Before the handshake.
    Start,
}

/// One rule: a kind of fault and when it fires.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct FaultRule {
    /// What goes wrong (`segv`, `nan`, ...).
    pub kind: String,
    /// When.
    pub selector: Selector,
}

impl FaultRule {
    /// Whether the rule fires for a job (`nth` counts this process's jobs from 0).
    pub fn fires(&self, job: u64, nth: u64, iteration: u64, request: u32) -> bool {
        match self.selector {
            Selector::Job(j) => j == job,
            Selector::Nth(k) => k == nth,
            Selector::IterReq(i, r) => (i, r) == (iteration, request),
            Selector::Start => false,
        }
    }
}

/// Parse a spec; an error names the rule that does not parse.
pub fn parse(spec: &str) -> Result<Vec<FaultRule>, String> {
    let bad = |rule: &str, why: &str| format!("HDCA_FARM_FAULT rule {rule:?}: {why}");
    spec.split(',')
        .map(str::trim)
        .filter(|r| !r.is_empty())
        .map(|rule| {
            let (kind, sel) = rule.split_once('@').ok_or_else(|| bad(rule, "expected KIND@SELECTOR"))?;
            if kind.is_empty() || !kind.bytes().all(|b| b.is_ascii_lowercase()) {
                return Err(bad(rule, "the kind must be a lowercase word"));
            }
            let num = |s: &str| s.parse::<u64>().map_err(|_| bad(rule, &format!("{s:?} is not a number")));
            let selector = if sel == "start" {
                Selector::Start
            } else if let Some(n) = sel.strip_prefix("job=") {
                Selector::Job(num(n)?)
            } else if let Some(n) = sel.strip_prefix("nth=") {
                Selector::Nth(num(n)?)
            } else if let Some(rest) = sel.strip_prefix("iter=") {
                let (i, r) = rest.split_once(":req=").ok_or_else(|| bad(rule, "expected iter=I:req=R"))?;
                let r = u32::try_from(num(r)?).map_err(|_| bad(rule, "the request index is too large"))?;
                Selector::IterReq(num(i)?, r)
            } else {
                return Err(bad(rule, "the selector must be job=N, nth=K, iter=I:req=R or start"));
            };
            Ok(FaultRule { kind: kind.to_string(), selector })
        })
        .collect()
}

/// The rules of `HDCA_FARM_FAULT` for a worker that supports `kinds`: none when it is unset, an
/// error for a rule that does not parse or that this worker cannot carry out.
pub fn from_env(kinds: &[&str], who: &str) -> Result<Vec<FaultRule>, String> {
    let Ok(spec) = std::env::var("HDCA_FARM_FAULT") else { return Ok(Vec::new()) };
    if !cfg!(feature = "fault-injection") {
        return Err(format!(
            "HDCA_FARM_FAULT is set ({spec:?}), but this build has no fault injector: it is a test-only \
             feature (`cargo build -p hdca-cli --features fault-injection`); unset HDCA_FARM_FAULT"
        ));
    }
    let rules = parse(&spec)?;
    if let Some(r) = rules.iter().find(|r| !kinds.contains(&r.kind.as_str())) {
        return Err(format!(
            "HDCA_FARM_FAULT kind {:?} is not one {who} can inject (it can: {})",
            r.kind,
            kinds.join(", ")
        ));
    }
    Ok(rules)
}

/// `HDCA_FARM_SIMULATE_ROLLOUT_US`: each rollout costs this many microseconds of sleep instead
/// of physics, and its "return" is the time it ended (the head-at-scale benchmark: hdca-bench
/// `head-scale`). Test-only like the faults, and refused the same way by any other build: a
/// worker that skipped physics must never be mistaken for one that did not.
pub fn simulated_rollout() -> Result<Option<std::time::Duration>, String> {
    let Ok(v) = std::env::var("HDCA_FARM_SIMULATE_ROLLOUT_US") else { return Ok(None) };
    if !cfg!(feature = "fault-injection") {
        return Err(format!(
            "HDCA_FARM_SIMULATE_ROLLOUT_US is set ({v:?}), but simulated rollouts are a test-only feature of builds \
             with `--features fault-injection`; unset it"
        ));
    }
    let us: u64 =
        v.trim().parse().map_err(|_| format!("HDCA_FARM_SIMULATE_ROLLOUT_US={v:?}: not a number of microseconds"))?;
    Ok(Some(std::time::Duration::from_micros(us)))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The specs of the shared golden file and what they parse to (or that they are refused).
    fn golden() -> serde_json::Value {
        let specs = [
            "segv@job=3,abort@job=11,kill@job=20",
            "nan@job=4, wrongjob@job=9 ,short@job=15,protocol@job=22",
            "segv@iter=1:req=2",
            "exit@start",
            "raise@nth=5,kill@nth=3",
            "hang@job=5",
            "",
            "segv",
            "segv@job=x",
            "segv@iter=1",
            "segv@sometime",
            "Segv@job=1",
            "nan@iter=1:req=99999999999",
        ];
        let cases: Vec<serde_json::Value> = specs
            .iter()
            .map(|s| match parse(s) {
                Ok(rules) => serde_json::json!({"spec": s, "rules": rules.iter().map(|r| {
                    let sel = match r.selector {
                        Selector::Job(j) => serde_json::json!({"job": j}),
                        Selector::Nth(k) => serde_json::json!({"nth": k}),
                        Selector::IterReq(i, q) => serde_json::json!({"iter": i, "req": q}),
                        Selector::Start => serde_json::json!("start"),
                    };
                    serde_json::json!({"kind": r.kind, "selector": sel})
                }).collect::<Vec<_>>()}),
                Err(_) => serde_json::json!({"spec": s, "error": true}),
            })
            .collect();
        serde_json::json!({"note": "made by crates/hdca-farm/src/faults.rs (HDCA_REGEN_VECTORS=1); checked by tests/python/test_hdca_farm.py", "cases": cases})
    }

    #[test]
    fn the_golden_grammar_file_is_what_this_parser_says() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/data/fault_rules.json");
        let fresh = golden();
        if std::env::var_os("HDCA_REGEN_VECTORS").is_some() {
            std::fs::write(path, serde_json::to_string_pretty(&fresh).unwrap() + "\n").unwrap();
        }
        let committed: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
        assert_eq!(committed, fresh, "regenerate tests/data/fault_rules.json with HDCA_REGEN_VECTORS=1");
    }

    #[test]
    fn rules_fire_on_their_selector_only() {
        let r = parse("nan@job=4,kill@nth=2,segv@iter=3:req=1").unwrap();
        assert!(r[0].fires(4, 0, 0, 0) && !r[0].fires(5, 4, 0, 0));
        assert!(r[1].fires(9, 2, 0, 0) && !r[1].fires(2, 1, 0, 0));
        assert!(r[2].fires(0, 0, 3, 1) && !r[2].fires(0, 0, 3, 2));
    }
}
