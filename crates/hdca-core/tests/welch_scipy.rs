//! The Welch statistic, Welch–Satterthwaite df and critical value against scipy.stats.
//!
//! Reference values: tests/data/welch_reference.json, produced by
//! tests/python/tools/gen_welch_reference.py (scipy's ttest_ind / ttest_ind_from_stats with
//! equal_var=False, alternative='greater', and t.ppf).

use hdca_core::{SampleStats, t_quantile, welch_test};
use serde_json::Value;

fn reference() -> Value {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/data/welch_reference.json");
    serde_json::from_str(&std::fs::read_to_string(path).expect("reference file")).expect("valid JSON")
}

fn rel(a: f64, b: f64) -> f64 {
    if a == b { 0.0 } else { (a - b).abs() / b.abs().max(1e-300) }
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()
}

#[test]
fn welch_matches_scipy_on_every_reference_case() {
    let r = reference();
    let cases = r["cases"].as_array().unwrap();
    assert!(cases.len() >= 20, "need at least 20 reference cases, have {}", cases.len());
    let mut worst = (0.0f64, 0.0f64, 0.0f64);
    for c in cases {
        let name = c["name"].as_str().unwrap();
        let (cand, cur) = if let Some(s) = c.get("summary") {
            let st = |m: &str, sd: &str, n: &str| SampleStats {
                n: s[n].as_u64().unwrap() as usize,
                mean: s[m].as_f64().unwrap(),
                var: s[sd].as_f64().unwrap().powi(2),
            };
            (st("mean1", "std1", "n1"), st("mean2", "std2", "n2"))
        } else {
            (SampleStats::of(&floats(&c["candidate"])), SampleStats::of(&floats(&c["current"])))
        };
        let alpha = c["alpha"].as_f64().unwrap();
        let out = welch_test(&cand, &cur, alpha);
        let (t, df, crit) = (c["t"].as_f64().unwrap(), c["df"].as_f64().unwrap(), c["critical"].as_f64().unwrap());
        // T and df are closed forms: only rounding separates us from scipy.
        let et = if t == 0.0 { out.t.abs() } else { rel(out.t, t) };
        assert!(et < 1e-9, "{name}: T {} vs scipy {t}", out.t);
        assert!(rel(out.df, df) < 1e-9, "{name}: df {} vs scipy {df}", out.df);
        assert!(rel(out.critical, crit) < 1e-9, "{name}: critical {} vs scipy {crit}", out.critical);
        assert_eq!(out.margin > 0.0, t - crit > 0.0, "{name}: decision differs from scipy's");
        worst = (worst.0.max(et), worst.1.max(rel(out.df, df)), worst.2.max(rel(out.critical, crit)));
    }
    eprintln!(
        "worst relative error over {} cases: T {:.1e}, df {:.1e}, critical {:.1e}",
        cases.len(),
        worst.0,
        worst.1,
        worst.2
    );
}

#[test]
fn t_quantile_matches_scipy_over_the_df_grid() {
    let r = reference();
    let mut worst = 0.0f64;
    for q in r["quantiles"].as_array().unwrap() {
        let (df, p, want) = (q["df"].as_f64().unwrap(), q["p"].as_f64().unwrap(), q["q"].as_f64().unwrap());
        let got = t_quantile(p, df);
        // p = 0.5001 puts the quantile near 0, where relative error is the harsh measure.
        let tol = if p < 0.51 { 1e-7 } else { 1e-9 };
        assert!(rel(got, want) < tol, "t.ppf({p}, {df}): {got} vs scipy {want}");
        worst = worst.max(rel(got, want));
    }
    eprintln!("worst relative quantile error: {worst:.1e}");
}
