"""Produce tests/data/welch_reference.json: Welch one-sided test values computed by scipy.

Run with the provisioned interpreter:  .deps/venv/bin/python tests/python/tools/gen_welch_reference.py
The Rust tests (crates/hdca-core/tests/welch_scipy.rs) compare against the committed output;
re-running this script must reproduce it byte for byte (same scipy version).

Cases are either raw samples (scipy.stats.ttest_ind, equal_var=False, alternative='greater')
or summary statistics (ttest_ind_from_stats, for huge sample sizes, i.e. huge df). The critical
value is scipy.stats.t.ppf(1 - alpha, df). A separate grid checks t.ppf alone over many df.
"""

import json
import pathlib

import numpy as np
import scipy
from scipy import stats

OUT = pathlib.Path(__file__).resolve().parents[2] / "data" / "welch_reference.json"


def sample_case(name, a, b, alpha):
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    r = stats.ttest_ind(a, b, equal_var=False, alternative="greater")
    df = float(r.df)
    crit = float(stats.t.ppf(1 - alpha, df)) if np.isfinite(df) else None
    return {
        "name": name,
        "candidate": a.tolist(),
        "current": b.tolist(),
        "alpha": alpha,
        "t": float(r.statistic),
        "df": df,
        "pvalue": float(r.pvalue),
        "critical": crit,
    }


def stats_case(name, m1, s1, n1, m2, s2, n2, alpha):
    r = stats.ttest_ind_from_stats(m1, s1, n1, m2, s2, n2, equal_var=False, alternative="greater")
    # ttest_ind_from_stats does not expose df; compute Welch-Satterthwaite the way scipy does.
    v1, v2 = s1 * s1 / n1, s2 * s2 / n2
    df = (v1 + v2) ** 2 / (v1 * v1 / (n1 - 1) + v2 * v2 / (n2 - 1))
    return {
        "name": name,
        "summary": {"mean1": m1, "std1": s1, "n1": n1, "mean2": m2, "std2": s2, "n2": n2},
        "alpha": alpha,
        "t": float(r.statistic),
        "df": float(df),
        "pvalue": float(r.pvalue),
        "critical": float(stats.t.ppf(1 - alpha, df)),
    }


def main():
    rng = np.random.default_rng(20261213)
    cases = []
    # Paper-sized samples (M = 2 .. 20) with equal and unequal variances.
    for m, sa, sb, shift, alpha in [
        (2, 1.0, 1.0, 0.5, 0.05),
        (2, 10.0, 0.1, 3.0, 0.05),  # tiny df: close to 1
        (3, 1.0, 5.0, 2.0, 0.1),
        (4, 0.01, 0.01, 0.001, 0.05),
        (5, 100.0, 1.0, 50.0, 0.05),
        (5, 1.0, 1.0, -1.0, 0.05),  # candidate worse
        (8, 2.0, 2.0, 0.0, 0.01),
        (10, 300.0, 30.0, 100.0, 0.05),  # Hopper-like return scales
        (10, 1.0, 1.0, 0.3, 0.2),
        (16, 5.0, 0.5, 1.0, 0.001),
        (20, 1.0, 3.0, 1.0, 0.05),
        (3, 1e-6, 1e3, 10.0, 0.05),
    ]:
        a = rng.normal(shift, sa, m)
        b = rng.normal(0.0, sb, m)
        cases.append(sample_case(f"normal M={m} sa={sa} sb={sb} shift={shift}", a, b, alpha))
    # Unequal sample sizes.
    cases.append(sample_case("unequal sizes 3 vs 12", rng.normal(1, 2, 3), rng.normal(0, 1, 12), 0.05))
    cases.append(sample_case("unequal sizes 30 vs 2", rng.normal(1, 1, 30), rng.normal(0, 4, 2), 0.05))
    # Zero variance on one side (deterministic current policy, noisy candidate and vice versa).
    cases.append(sample_case("zero variance current", [3.0, 4.0, 5.5], [2.0, 2.0, 2.0], 0.05))
    cases.append(sample_case("zero variance candidate", [7.0, 7.0, 7.0, 7.0], [6.0, 6.5, 5.0, 6.9], 0.05))
    cases.append(sample_case("zero variance candidate worse", [1.0, 1.0], [2.0, 3.0], 0.05))
    # Large offsets: returns around 1e6 with small spread.
    cases.append(sample_case("large offset", 1e6 + rng.normal(0.1, 0.01, 6), 1e6 + rng.normal(0, 0.01, 6), 0.05))
    # Huge df via summary statistics.
    cases.append(stats_case("huge df 1e6 samples", 1.001, 1.0, 1_000_000, 1.0, 1.0, 1_000_000, 0.05))
    cases.append(stats_case("huge df 1e9 samples", 0.5, 2.0, 1_000_000_000, 0.49999, 2.0, 1_000_000_000, 0.05))
    cases.append(stats_case("huge df 1e12 samples", 3.0, 1.0, 10**12, 3.0, 1.5, 10**12, 0.01))
    cases.append(stats_case("tiny df near 1", 5.0, 100.0, 2, 0.0, 0.001, 1000, 0.05))
    cases.append(stats_case("moderate df unequal", 10.0, 3.0, 7, 8.0, 0.5, 40, 0.1))

    grid = []
    for df in [1.0, 1.000001, 1.3, 2.0, 2.5, 3.0, 4.5, 7.0, 10.0, 19.0, 30.0, 60.0, 100.0, 250.0,
               1e3, 3e3, 1e4, 1e5, 1e6, 1e7, 1e8, 1e10, 1e14]:
        for p in [0.5001, 0.8, 0.9, 0.95, 0.99, 0.999, 0.99999]:
            grid.append({"df": df, "p": p, "q": float(stats.t.ppf(p, df))})

    OUT.write_text(json.dumps({"scipy": scipy.__version__, "cases": cases, "quantiles": grid}, indent=1) + "\n")
    print(f"wrote {len(cases)} cases and {len(grid)} quantiles to {OUT}")


if __name__ == "__main__":
    main()
