//! The one-sided Welch two-sample t-test HDCA uses to decide whether a candidate beats the
//! current policy (paper Eq. 7-10).
//!
//! Decisions taken where the paper is loose (see README "HDCA as implemented"):
//! - variances are the unbiased sample variances (divide by n-1), so every sample needs n >= 2;
//! - when both samples have zero variance the test degenerates; the comparison is then exact:
//!   a strictly larger mean is infinitely significant (`margin = +inf`), anything else is
//!   `margin = -inf`, and `df`/`critical` are NaN;
//! - when one side has zero variance, Welch–Satterthwaite reduces to the other side's n-1.

use statrs::distribution::{ContinuousCDF, StudentsT};

/// Mean, unbiased variance and size of one sample of returns.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SampleStats {
    /// Number of observations.
    pub n: usize,
    /// Sample mean.
    pub mean: f64,
    /// Unbiased sample variance (divisor n-1).
    pub var: f64,
}

impl SampleStats {
    /// Statistics of `xs` (two-pass, so the result does not depend on magnitude offsets).
    ///
    /// Panics if `xs` has fewer than two elements; callers validate M >= 2 up front.
    pub fn of(xs: &[f64]) -> Self {
        assert!(xs.len() >= 2, "a Welch sample needs at least 2 observations");
        let n = xs.len();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let ss: f64 = xs.iter().map(|x| (x - mean) * (x - mean)).sum();
        Self { n, mean, var: ss / (n - 1) as f64 }
    }

    /// Unbiased sample standard deviation.
    pub fn std(&self) -> f64 {
        self.var.sqrt()
    }
}

/// Outcome of testing "candidate mean > current mean".
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WelchOutcome {
    /// Welch statistic T (Eq. 7); ±inf in the zero-variance rule.
    pub t: f64,
    /// Welch–Satterthwaite degrees of freedom (Eq. 9); NaN when both variances are zero.
    pub df: f64,
    /// Critical value t(1-α, df); NaN when `df` is.
    pub critical: f64,
    /// `t - critical`: the paper's "diff"; the candidate is significant iff it is > 0.
    pub margin: f64,
}

/// Welch–Satterthwaite degrees of freedom for the two samples (NaN if both variances are 0).
pub fn welch_df(a: &SampleStats, b: &SampleStats) -> f64 {
    let va = a.var / a.n as f64;
    let vb = b.var / b.n as f64;
    let num = (va + vb) * (va + vb);
    let den = va * va / (a.n - 1) as f64 + vb * vb / (b.n - 1) as f64;
    if den == 0.0 { f64::NAN } else { num / den }
}

/// Quantile `p` of Student's t distribution with `df` degrees of freedom.
///
/// statrs inverts the regularised incomplete beta function and computes `1 - x` with x close to
/// 1 for large df, losing digits (and for df >~ 1e8 its inversion can fail to terminate). Against
/// scipy's `t.ppf` on a grid of df and p (tests/data/welch_reference.json) it is within 6e-8
/// relative below df = 1000, and the 4-term Cornish–Fisher expansion around the normal quantile
/// (Abramowitz & Stegun 26.7.5) is within 3e-13 from df = 1000 upward; so the switch is at 1000.
pub fn t_quantile(p: f64, df: f64) -> f64 {
    assert!(p > 0.0 && p < 1.0, "t_quantile: p={p} outside (0, 1)");
    assert!(df > 0.0, "t_quantile: df={df} must be positive");
    if df >= CORNISH_FISHER_MIN_DF {
        let z = normal_quantile(p);
        let z2 = z * z;
        let g1 = (z2 + 1.0) * z / 4.0;
        let g2 = ((5.0 * z2 + 16.0) * z2 + 3.0) * z / 96.0;
        let g3 = (((3.0 * z2 + 19.0) * z2 + 17.0) * z2 - 15.0) * z / 384.0;
        let g4 = ((((79.0 * z2 + 776.0) * z2 + 1482.0) * z2 - 1920.0) * z2 - 945.0) * z / 92160.0;
        return z + (g1 + (g2 + (g3 + g4 / df) / df) / df) / df;
    }
    StudentsT::new(0.0, 1.0, df).expect("valid t distribution").inverse_cdf(p)
}

/// Degrees of freedom from which [`t_quantile`] uses the Cornish–Fisher expansion.
pub const CORNISH_FISHER_MIN_DF: f64 = 1000.0;

/// Standard normal quantile (statrs' erf inverse).
fn normal_quantile(p: f64) -> f64 {
    std::f64::consts::SQRT_2 * statrs::function::erf::erf_inv(2.0 * p - 1.0)
}

/// One-sided Welch test of `candidate` against `current` at significance `alpha`.
pub fn welch_test(candidate: &SampleStats, current: &SampleStats, alpha: f64) -> WelchOutcome {
    let diff = candidate.mean - current.mean;
    let se2 = candidate.var / candidate.n as f64 + current.var / current.n as f64;
    one_sided(diff, se2, || welch_df(candidate, current), alpha)
}

/// T = diff / √se², its critical value and margin; zero se² is the exact-comparison rule.
fn one_sided(diff: f64, se2: f64, df: impl FnOnce() -> f64, alpha: f64) -> WelchOutcome {
    if se2 == 0.0 {
        let t = if diff > 0.0 { f64::INFINITY } else { f64::NEG_INFINITY };
        return WelchOutcome { t, df: f64::NAN, critical: f64::NAN, margin: t };
    }
    let t = diff / se2.sqrt();
    let df = df();
    let critical = t_quantile(1.0 - alpha, df);
    WelchOutcome { t, df, critical, margin: t - critical }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zero_variance_both_sides_is_an_exact_comparison() {
        let a = SampleStats { n: 3, mean: 2.0, var: 0.0 };
        let b = SampleStats { n: 3, mean: 1.0, var: 0.0 };
        assert_eq!(welch_test(&a, &b, 0.05).margin, f64::INFINITY);
        assert_eq!(welch_test(&b, &a, 0.05).margin, f64::NEG_INFINITY);
        assert_eq!(welch_test(&a, &a, 0.05).margin, f64::NEG_INFINITY);
    }

    #[test]
    fn quantile_branches_agree_at_the_switch() {
        let lo = t_quantile(0.95, CORNISH_FISHER_MIN_DF * (1.0 - 1e-9));
        let hi = t_quantile(0.95, CORNISH_FISHER_MIN_DF);
        assert!((lo - hi).abs() < 1e-10, "{lo} vs {hi}");
    }
}

/// One-sided paired t-test of "candidate > current" on returns from the same rollout seeds
/// (common random numbers): a one-sample t-test of the differences, df = M − 1. Zero variance of
/// the differences makes the comparison exact, as in [`welch_test`].
pub fn paired_test(candidate: &[f64], current: &[f64], alpha: f64) -> WelchOutcome {
    assert_eq!(candidate.len(), current.len(), "paired samples must have equal length");
    let d: Vec<f64> = candidate.iter().zip(current).map(|(c, u)| c - u).collect();
    let s = SampleStats::of(&d);
    one_sided(s.mean, s.var / s.n as f64, || (s.n - 1) as f64, alpha)
}

#[cfg(test)]
mod paired_tests {
    use super::*;

    #[test]
    fn paired_matches_a_hand_computation() {
        // d = [1, 2, 3]: mean 2, sd 1, t = 2 / (1 / sqrt 3) = 3.4641; t(0.95, 2) = 2.919986
        let out = paired_test(&[2.0, 4.0, 6.0], &[1.0, 2.0, 3.0], 0.05);
        assert!((out.t - 2.0 * 3f64.sqrt()).abs() < 1e-12);
        assert!((out.critical - 2.919_985_580_353_724).abs() < 1e-9);
        assert!(out.margin > 0.0);
    }
}
