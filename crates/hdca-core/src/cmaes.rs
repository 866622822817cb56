//! CMA-ES (Hansen 2016, "The CMA Evolution Strategy: A Tutorial", with its default settings),
//! as a baseline on the same farm; with `covariance = "diagonal"` the separable variant of Ros and
//! Hansen (2008), whose covariance is a diagonal with learning rates scaled by (d + 2)/3.
//!
//! Each iteration samples λ candidates x_k = m + σ·B·D·z_k (z_k standard normal, drawn from the
//! run's counter-based streams), ranks them by their mean shaped return, moves the mean θ = m to
//! the weighted mean of the best μ = ⌊λ/2⌋, and adapts σ by cumulative step-size adaptation and C
//! by the rank-one and rank-μ updates. Candidates travel to the workers as full-block deltas
//! σ·B·D·z_k: unlike ARS's isotropic noise they cannot be regenerated from a seed alone.
//!
//! The eigendecomposition C = B·D²·Bᵀ is renewed lazily, as the tutorial does, once
//! 1 / ((c₁ + c_μ)·d·10) iterations have passed since the last one. The state therefore keeps the
//! covariance as of that decomposition beside the current one, and a restored run decomposes it
//! again to the same B and D: the decomposition is a pure function of its input.

use std::cell::OnceCell;

use nalgebra::{DMatrix, DVector, SymmetricEigen};
use serde::{Deserialize, Serialize};

use crate::baseline::{baseline_round, current_request, mean};
use crate::config::HdcaConfig;
pub use crate::config::{CmaesConfig, Covariance};
use crate::draws::{Stream, derive, kind};
use crate::method::{Ctx, FirstRound, Method, Next};
use crate::proposal::{EvalRequest, EvalResult, Proposal};
use crate::report::IterationReport;

/// CMA-ES under the driver: its `[cmaes]` settings, its state, and the decomposition of the
/// state's covariance (rebuilt from the state, never saved).
#[derive(Clone, Debug)]
pub(crate) struct Cmaes {
    cfg: CmaesConfig,
    /// Rollouts of the current policy's measurement (reports and the stop rule only).
    rollouts: usize,
    state: CmaesState,
    /// B and D of the state's decomposed covariance, computed once per decomposition: propose and
    /// update of an iteration share them, and a full one is renewed only every few iterations.
    eig: OnceCell<Eigen>,
}

/// What CMA-ES carries between iterations. Empty vectors stand for the initial values (zero
/// paths, C = I), so a fresh state needs no dimension.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct CmaesState {
    /// Updates made (g).
    pub generation: u64,
    /// The step size σ (None: `cmaes.sigma`, before the first update).
    #[serde(default, with = "crate::nonfinite::option")]
    pub sigma: Option<f64>,
    /// The evolution path of σ, p_σ.
    #[serde(default, with = "crate::nonfinite::vec")]
    pub path_sigma: Vec<f64>,
    /// The evolution path of C, p_c.
    #[serde(default, with = "crate::nonfinite::vec")]
    pub path_c: Vec<f64>,
    /// C: its upper triangle row by row (full), or its diagonal (diagonal).
    #[serde(default, with = "crate::nonfinite::vec")]
    pub cov: Vec<f64>,
    /// Full covariance: C as of the last eigendecomposition (upper triangle), which B and D come
    /// from; empty: the identity.
    #[serde(default, with = "crate::nonfinite::vec")]
    pub decomposed: Vec<f64>,
    /// The generation of that decomposition.
    #[serde(default)]
    pub decomposed_at: u64,
}

/// C = B·diag(D)²·Bᵀ (diagonal covariance: B = I and `b` is None).
#[derive(Clone, Debug)]
struct Eigen {
    b: Option<DMatrix<f64>>,
    d: DVector<f64>,
}

/// The strategy parameters of dimension d and population λ (the tutorial's Table 1).
struct Params {
    lambda: usize,
    weights: Vec<f64>,
    mu_eff: f64,
    c_sigma: f64,
    d_sigma: f64,
    c_c: f64,
    c_1: f64,
    c_mu: f64,
    chi_n: f64,
}

impl Params {
    fn new(cfg: &CmaesConfig, d: usize) -> Self {
        let n = d as f64;
        let lambda = cfg.population_for(d);
        let mu = lambda / 2;
        let raw: Vec<f64> = (1..=mu).map(|i| ((lambda as f64 + 1.0) / 2.0).ln() - (i as f64).ln()).collect();
        let sum: f64 = raw.iter().sum();
        let weights: Vec<f64> = raw.iter().map(|w| w / sum).collect();
        let mu_eff = 1.0 / weights.iter().map(|w| w * w).sum::<f64>();
        let c_sigma = (mu_eff + 2.0) / (n + mu_eff + 5.0);
        let d_sigma = 1.0 + 2.0 * (((mu_eff - 1.0) / (n + 1.0)).sqrt() - 1.0).max(0.0) + c_sigma;
        let c_c = (4.0 + mu_eff / n) / (n + 4.0 + 2.0 * mu_eff / n);
        let mut c_1 = 2.0 / ((n + 1.3).powi(2) + mu_eff);
        let mut c_mu = (1.0 - c_1).min(2.0 * (mu_eff - 2.0 + 1.0 / mu_eff) / ((n + 2.0).powi(2) + mu_eff));
        if cfg.covariance == Covariance::Diagonal {
            // Ros and Hansen (2008): a diagonal has d, not d², entries to learn.
            c_1 *= (n + 2.0) / 3.0;
            c_mu = (1.0 - c_1).min(c_mu * (n + 2.0) / 3.0);
        }
        let chi_n = n.sqrt() * (1.0 - 1.0 / (4.0 * n) + 1.0 / (21.0 * n * n));
        Params { lambda, weights, mu_eff, c_sigma, d_sigma, c_c, c_1, c_mu, chi_n }
    }
}

impl Cmaes {
    pub(crate) fn new(cfg: &HdcaConfig, state: CmaesState) -> Self {
        Self { cfg: cfg.cmaes.clone(), rollouts: cfg.rollouts, state, eig: OnceCell::new() }
    }

    /// The settings CMA-ES reads, beside those every method reads ([`HdcaConfig::reads`]).
    pub(crate) const READS: &'static [&'static str] = &["cmaes"];

    /// Rollouts per candidate (`cmaes.rollouts`).
    pub(crate) fn rollouts_per_candidate(&self) -> usize {
        self.cfg.rollouts
    }

    fn sigma(&self) -> f64 {
        self.state.sigma.unwrap_or(self.cfg.sigma)
    }

    /// B and D of the state's decomposed covariance.
    fn eigen(&self, d: usize) -> &Eigen {
        self.eig.get_or_init(|| match self.cfg.covariance {
            Covariance::Diagonal if self.state.cov.is_empty() => Eigen { b: None, d: DVector::from_element(d, 1.0) },
            Covariance::Diagonal => {
                Eigen { b: None, d: DVector::from_iterator(d, self.state.cov.iter().map(|c| c.sqrt())) }
            }
            Covariance::Full if self.state.decomposed.is_empty() => {
                Eigen { b: Some(DMatrix::identity(d, d)), d: DVector::from_element(d, 1.0) }
            }
            Covariance::Full => decompose(&unpack(&self.state.decomposed, d)),
        })
    }

    /// y = B·D·z for candidate `k` of the generation keyed by `generation` (σ not applied): the
    /// run's iteration i for the baseline, (i, round) for a chain's generation.
    fn direction(&self, eig: &Eigen, seed: u64, generation: &[u64], k: u64) -> DVector<f64> {
        let path: Vec<u64> = [kind::PERTURB].iter().chain(generation).chain([&k]).copied().collect();
        let mut rng = Stream::from_key(derive(seed, &path));
        let dz = DVector::from_iterator(eig.d.len(), eig.d.iter().map(|d| d * rng.normal()));
        match &eig.b {
            Some(b) => b * dz,
            None => dz,
        }
    }
}

impl Method for Cmaes {
    type State = CmaesState;

    fn propose(&self, ctx: &Ctx) -> Proposal {
        let (d, i) = (ctx.dim(), ctx.iteration);
        let block: Vec<u32> = (0..d as u32).collect();
        let mut evals = vec![current_request(ctx, self.rollouts)];
        for (k, deltas) in self.candidates(d, ctx.seed, &[i]).into_iter().enumerate() {
            let k = k as u64;
            evals.push(EvalRequest {
                index: k as u32 + 1,
                deltas,
                seeds: ctx.rollout_seeds(k + 1, 0..self.cfg.rollouts as u64),
                noise: None,
                block: vec![],
            });
        }
        Proposal { iteration: i, block, evals, confirmation: false }
    }

    fn first_round(&mut self, ctx: &mut Ctx, first: FirstRound) -> Next {
        Next::Done(baseline_round(ctx, first, |ctx, proposal, results, report| {
            self.update(ctx, proposal, results, report)
        }))
    }

    /// σ, reported as the run's radius.
    fn radius(&self) -> Option<f64> {
        Some(self.sigma())
    }

    fn state(&self) -> CmaesState {
        self.state.clone()
    }
}

impl Cmaes {
    /// The baseline's iteration: one generation around θ, keyed by the iteration.
    fn update(&mut self, ctx: &mut Ctx, proposal: &Proposal, results: &[EvalResult], report: &mut IterationReport) {
        let (order, step) = self.tell(ctx.dim(), ctx.seed, &[proposal.iteration], &results[1..]);
        let best = order[0];
        let fitness = fitness(&results[1 + best]);
        report.best_candidate = Some(proposal.evals[1 + best].index);
        report.best_mean = fitness;
        report.best_margin = fitness - mean(&results[0].returns);
        if let Some(step) = step {
            ctx.accept_dense(&step);
            report.accepted = true;
        }
    }

    /// The λ candidates of the generation keyed by `generation`, as steps σ·B·D·z_k from the
    /// mean (every coordinate).
    pub(crate) fn candidates(&self, d: usize, seed: u64, generation: &[u64]) -> Vec<Vec<f64>> {
        let eig = self.eigen(d);
        let sigma = self.sigma();
        (0..self.cfg.population_for(d) as u64)
            .map(|k| self.direction(eig, seed, generation, k).iter().map(|y| sigma * y).collect())
            .collect()
    }

    /// Tell a generation its candidates' results (`results[k]`: candidate k, on the training
    /// objective) and adapt σ and C. Returns the ranking, best first, and the mean's step σ·y_w;
    /// no step and no update when one of the best μ failed, rather than recombining failures.
    pub(crate) fn tell(
        &mut self,
        d: usize,
        seed: u64,
        generation: &[u64],
        results: &[EvalResult],
    ) -> (Vec<usize>, Option<Vec<f64>>) {
        let p = Params::new(&self.cfg, d);
        let mu = p.weights.len();
        // Rank by mean shaped return, best first; a failed candidate ranks last. Ties go to the
        // lower index, so the order is a function of the returns alone.
        let mut order: Vec<usize> = (0..p.lambda).collect();
        order.sort_by(|&a, &b| fitness(&results[b]).total_cmp(&fitness(&results[a])).then(a.cmp(&b)));
        if order[..mu].iter().any(|&k| results[k].failed) {
            return (order, None);
        }
        let eig = self.eigen(d);
        let sigma = self.sigma();
        let ys: Vec<DVector<f64>> =
            order[..mu].iter().map(|&k| self.direction(eig, seed, generation, k as u64)).collect();
        let y_w: DVector<f64> = ys.iter().zip(&p.weights).fold(DVector::zeros(d), |acc, (y, w)| acc + y * *w);
        let mean_step = (&y_w * sigma).as_slice().to_vec();

        // C^(-1/2)·y_w = B·D⁻¹·Bᵀ·y_w.
        let whitened = match &eig.b {
            Some(b) => b * (b.transpose() * &y_w).component_div(&eig.d),
            None => y_w.component_div(&eig.d),
        };
        let st = &mut self.state;
        let g = st.generation;
        let grow = |v: &mut Vec<f64>| {
            if v.is_empty() {
                *v = vec![0.0; d];
            }
        };
        grow(&mut st.path_sigma);
        grow(&mut st.path_c);
        let ps_rate = (p.c_sigma * (2.0 - p.c_sigma) * p.mu_eff).sqrt();
        for (ps, w) in st.path_sigma.iter_mut().zip(whitened.iter()) {
            *ps = (1.0 - p.c_sigma) * *ps + ps_rate * w;
        }
        let ps_norm = st.path_sigma.iter().map(|x| x * x).sum::<f64>().sqrt();
        let h_sigma = ps_norm / (1.0 - (1.0 - p.c_sigma).powf(2.0 * (g + 1) as f64)).sqrt() / p.chi_n
            < 1.4 + 2.0 / (d as f64 + 1.0);
        let pc_rate = if h_sigma { (p.c_c * (2.0 - p.c_c) * p.mu_eff).sqrt() } else { 0.0 };
        for (pc, y) in st.path_c.iter_mut().zip(y_w.iter()) {
            *pc = (1.0 - p.c_c) * *pc + pc_rate * y;
        }
        let lost = if h_sigma { 0.0 } else { p.c_1 * p.c_c * (2.0 - p.c_c) };
        let keep = 1.0 - p.c_1 - p.c_mu + lost;
        match self.cfg.covariance {
            Covariance::Diagonal => {
                if st.cov.is_empty() {
                    st.cov = vec![1.0; d];
                }
                for (j, c) in st.cov.iter_mut().enumerate() {
                    let rank_mu: f64 = ys.iter().zip(&p.weights).map(|(y, w)| w * y[j] * y[j]).sum();
                    *c = keep * *c + p.c_1 * st.path_c[j] * st.path_c[j] + p.c_mu * rank_mu;
                }
            }
            Covariance::Full => {
                if st.cov.is_empty() {
                    st.cov = pack(&DMatrix::identity(d, d));
                }
                let mut at = 0;
                for r in 0..d {
                    for c in r..d {
                        let rank_mu: f64 = ys.iter().zip(&p.weights).map(|(y, w)| w * y[r] * y[c]).sum();
                        st.cov[at] = keep * st.cov[at] + p.c_1 * st.path_c[r] * st.path_c[c] + p.c_mu * rank_mu;
                        at += 1;
                    }
                }
            }
        }
        let step = (p.c_sigma / p.d_sigma) * (ps_norm / p.chi_n - 1.0);
        st.sigma = Some(sigma * step.exp());
        st.generation = g + 1;
        match self.cfg.covariance {
            // D is the square root of C's diagonal, which changed.
            Covariance::Diagonal => self.eig = OnceCell::new(),
            Covariance::Full => {
                let since = (st.generation - st.decomposed_at) as f64;
                if since > 1.0 / ((p.c_1 + p.c_mu) * d as f64 * 10.0) {
                    st.decomposed = st.cov.clone();
                    st.decomposed_at = st.generation;
                    self.eig = OnceCell::new();
                }
            }
        }
        (order, Some(mean_step))
    }
}

/// A candidate's fitness: its mean return on the training objective (a failed one ranks last).
fn fitness(r: &EvalResult) -> f64 {
    if r.failed { f64::NEG_INFINITY } else { mean(&r.returns) }
}

/// The upper triangle of a symmetric matrix, row by row.
fn pack(m: &DMatrix<f64>) -> Vec<f64> {
    let d = m.nrows();
    (0..d).flat_map(|r| (r..d).map(move |c| (r, c))).map(|(r, c)| m[(r, c)]).collect()
}

/// The symmetric matrix of an upper triangle.
fn unpack(upper: &[f64], d: usize) -> DMatrix<f64> {
    let mut m = DMatrix::zeros(d, d);
    let mut at = 0;
    for r in 0..d {
        for c in r..d {
            m[(r, c)] = upper[at];
            m[(c, r)] = upper[at];
            at += 1;
        }
    }
    m
}

/// B and D of C = B·D²·Bᵀ. Eigenvalues below 1e-20 of the largest are raised to it: rounding can
/// leave a tiny negative one, and its square root must exist.
fn decompose(c: &DMatrix<f64>) -> Eigen {
    let e = SymmetricEigen::new(c.clone());
    let top = e.eigenvalues.iter().copied().fold(0.0f64, f64::max).max(f64::MIN_POSITIVE);
    let d = e.eigenvalues.map(|v| v.max(top * 1e-20).sqrt());
    Eigen { b: Some(e.eigenvectors), d }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_packed_triangle_unpacks_to_its_matrix_and_decomposes_back() {
        let m = DMatrix::from_row_slice(3, 3, &[4.0, 1.0, 0.5, 1.0, 3.0, 0.2, 0.5, 0.2, 2.0]);
        assert_eq!(unpack(&pack(&m), 3), m);
        let e = decompose(&m);
        let b = e.b.unwrap();
        let back = &b * DMatrix::from_diagonal(&e.d.map(|x| x * x)) * b.transpose();
        assert!((back - m).abs().max() < 1e-12);
    }

    #[test]
    fn the_default_population_is_4_plus_3_ln_d() {
        let cfg = CmaesConfig::default();
        assert_eq!(cfg.population_for(33), 4 + (3.0 * 33f64.ln()) as usize);
        assert_eq!(cfg.population_for(33), 14);
        assert_eq!(cfg.population_for(5916), 30);
        let p = Params::new(&cfg, 10);
        assert!((p.weights.iter().sum::<f64>() - 1.0).abs() < 1e-15);
        assert!(p.weights.windows(2).all(|w| w[0] > w[1]));
    }
}
