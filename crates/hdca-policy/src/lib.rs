//! Policies for hdca-farm: a linear map or a one-hidden-layer tanh MLP over (optionally
//! normalised) observations, with actions clipped to the task's bounds, plus the JSON policy
//! file format and its export to ONNX ([`onnx`]).
//!
//! Parameters live in one flat `Vec<f64>` (that is what the optimizer perturbs). Layout, each
//! matrix row-major (row = output unit):
//! - linear: `W` (act × obs), then `b` (act) when the policy has a bias;
//! - mlp:    `W1` (hidden × obs), `b1` (hidden), `W2` (act × hidden), `b2` (act).
//!
//! Observation normalisation (ARS "V2"): `z = (o − mean) / std` with statistics frozen for an
//! iteration; entries whose std is undefined or below 1e-8 use std = 1.
//!
//! ```
//! use hdca_policy::{Architecture, PolicySpec, Workspace};
//! let spec = PolicySpec::new(Architecture::Linear { bias: false }, 3, 2, vec![-1.0; 2], vec![1.0; 2]);
//! let params = vec![0.5; spec.num_params()];
//! let mut ws = Workspace::new(&spec);
//! let mut action = [0.0; 2];
//! spec.act(&params, None, &[1.0, 2.0, -1.0], &mut ws, &mut action);
//! assert_eq!(action, [1.0, 1.0]); // 0.5·(1 + 2 − 1) = 1, clipped to the bound 1
//! ```

mod file;
pub mod onnx;

pub use file::{
    MAX_POLICY_FILE_BYTES, POLICY_FORMAT, POLICY_FORMAT_VERSION, PolicyFile, PolicyFileError, PolicyLayer, StoredNorm,
};

use hdca_core::RunningStats;
use hdca_core::draws::{Stream, kind};
use nalgebra::DMatrixView;
use serde::{Deserialize, Serialize};

/// Shape of the policy function.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum Architecture {
    /// a = W·z (+ b).
    Linear {
        /// Whether the policy has a bias vector.
        bias: bool,
    },
    /// a = W2·tanh(W1·z + b1) + b2.
    Mlp {
        /// Hidden units.
        hidden: usize,
    },
}

/// A policy's shape and action bounds; the parameters are kept apart (they are what is optimised).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PolicySpec {
    /// Linear or MLP.
    pub arch: Architecture,
    /// Observation size.
    pub obs_dim: usize,
    /// Action size.
    pub act_dim: usize,
    /// Lower action bounds (actions are clipped to them).
    pub act_low: Vec<f64>,
    /// Upper action bounds.
    pub act_high: Vec<f64>,
}

/// Normalisation applied to observations: `(o − mean) / std`.
#[derive(Clone, Debug, PartialEq)]
pub struct Normalizer {
    /// Per-dimension mean.
    pub mean: Vec<f64>,
    /// Per-dimension divisor (already 1 where the statistics give none).
    pub std: Vec<f64>,
}

impl Normalizer {
    /// Freeze running statistics into a normaliser.
    pub fn from_stats(stats: &RunningStats) -> Self {
        Self { mean: stats.mean.clone(), std: stats.std() }
    }
}

/// Scratch buffers so that stepping a policy allocates nothing.
#[derive(Clone, Debug)]
pub struct Workspace {
    z: Vec<f64>,
    h: Vec<f64>,
}

impl Workspace {
    /// Buffers sized for `spec`.
    pub fn new(spec: &PolicySpec) -> Self {
        let hidden = match spec.arch {
            Architecture::Mlp { hidden } => hidden,
            Architecture::Linear { .. } => 0,
        };
        Self { z: vec![0.0; spec.obs_dim], h: vec![0.0; hidden] }
    }
}

impl PolicySpec {
    /// A spec; panics if the bounds do not match `act_dim`.
    pub fn new(arch: Architecture, obs_dim: usize, act_dim: usize, act_low: Vec<f64>, act_high: Vec<f64>) -> Self {
        assert_eq!(act_low.len(), act_dim, "act_low length");
        assert_eq!(act_high.len(), act_dim, "act_high length");
        Self { arch, obs_dim, act_dim, act_low, act_high }
    }

    /// Number of parameters d.
    pub fn num_params(&self) -> usize {
        self.checked_num_params().expect("parameter count overflows usize: check it with checked_num_params first")
    }

    /// The parameter count, or None where it would overflow (a huge `hidden`).
    pub fn checked_num_params(&self) -> Option<usize> {
        let (o, a) = (self.obs_dim, self.act_dim);
        match self.arch {
            Architecture::Linear { bias } => a.checked_mul(o)?.checked_add(if bias { a } else { 0 }),
            // hidden·(obs + 1 + act) + act
            Architecture::Mlp { hidden } => hidden.checked_mul(o.checked_add(a)?.checked_add(1)?)?.checked_add(a),
        }
    }

    /// Initial parameters θ^0. Linear: all zero (the paper's and ARS's start). MLP: `W1` uniform
    /// in ±1/√obs_dim from the run seed, everything else zero, so the initial action is zero yet
    /// perturbing `W2` already changes it (an all-zero MLP would have no effective coordinates).
    pub fn initial_params(&self, seed: u64) -> Vec<f64> {
        let mut p = vec![0.0; self.num_params()];
        if let Architecture::Mlp { hidden } = self.arch {
            let bound = 1.0 / (self.obs_dim as f64).sqrt();
            let mut rng = Stream::new(seed, &[kind::INIT]);
            for w in &mut p[..hidden * self.obs_dim] {
                *w = rng.uniform(-bound, bound);
            }
        }
        p
    }

    /// Compute the action for `obs` into `out` (clipped to the bounds).
    pub fn act(&self, params: &[f64], norm: Option<&Normalizer>, obs: &[f64], ws: &mut Workspace, out: &mut [f64]) {
        debug_assert_eq!(params.len(), self.num_params());
        debug_assert_eq!(obs.len(), self.obs_dim);
        let (o, a) = (self.obs_dim, self.act_dim);
        match norm {
            Some(n) => {
                for (((z, x), m), sd) in ws.z.iter_mut().zip(obs).zip(&n.mean).zip(&n.std) {
                    *z = (x - m) / sd;
                }
            }
            None => ws.z.copy_from_slice(obs),
        }
        match self.arch {
            Architecture::Linear { bias } => {
                affine(&params[..a * o], bias.then(|| &params[a * o..a * o + a]), &ws.z, out);
            }
            Architecture::Mlp { hidden } => {
                let (w1, rest) = params.split_at(hidden * o);
                let (b1, rest) = rest.split_at(hidden);
                let (w2, b2) = rest.split_at(a * hidden);
                affine(w1, Some(b1), &ws.z, &mut ws.h);
                ws.h.iter_mut().for_each(|x| *x = x.tanh());
                affine(w2, Some(b2), &ws.h, out);
            }
        }
        for ((x, lo), hi) in out.iter_mut().zip(&self.act_low).zip(&self.act_high) {
            *x = x.clamp(*lo, *hi);
        }
    }
}

/// out = W·x (+ b) for a row-major W of shape (out.len() × x.len()).
///
/// Each output is summed in a fixed order (input 0 first, the bias last) rather than by a BLAS-
/// style kernel: the Python worker's exact forward pass (python/hdca_farm/policy.py) follows the
/// same order, so a Rust and a Python worker compute bit-identical actions and may share a run.
fn affine(w: &[f64], b: Option<&[f64]>, x: &[f64], out: &mut [f64]) {
    let (rows, cols) = (out.len(), x.len());
    // A row-major (rows × cols) matrix is the transpose of a column-major (cols × rows) one, so
    // column i of this view is row i of W.
    let wt = DMatrixView::from_slice(w, cols, rows);
    for (i, y) in out.iter_mut().enumerate() {
        let mut acc = 0.0;
        for (wij, xj) in wt.column(i).iter().zip(x) {
            acc += wij * xj;
        }
        if let Some(b) = b {
            acc += b[i];
        }
        *y = acc;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mlp_matches_a_hand_computation() {
        let spec = PolicySpec::new(Architecture::Mlp { hidden: 2 }, 2, 1, vec![-10.0], vec![10.0]);
        // W1 = [[1, 2], [3, 4]], b1 = [0.1, -0.1], W2 = [[0.5, -1]], b2 = [0.25]
        let params = [1.0, 2.0, 3.0, 4.0, 0.1, -0.1, 0.5, -1.0, 0.25];
        let mut ws = Workspace::new(&spec);
        let mut out = [0.0];
        spec.act(&params, None, &[0.3, -0.2], &mut ws, &mut out);
        let h = [(0.3f64 - 0.4 + 0.1).tanh(), (0.9f64 - 0.8 - 0.1).tanh()];
        let want = 0.5 * h[0] - h[1] + 0.25;
        assert!((out[0] - want).abs() < 1e-15, "{} vs {want}", out[0]);
    }

    #[test]
    fn normalisation_applies_before_the_weights() {
        let spec = PolicySpec::new(Architecture::Linear { bias: true }, 2, 1, vec![-100.0], vec![100.0]);
        let norm = Normalizer { mean: vec![1.0, 2.0], std: vec![2.0, 4.0] };
        let mut ws = Workspace::new(&spec);
        let mut out = [0.0];
        spec.act(&[1.0, 1.0, 0.5], Some(&norm), &[3.0, 6.0], &mut ws, &mut out);
        assert_eq!(out[0], 1.0 + 1.0 + 0.5);
    }

    #[test]
    fn param_counts() {
        let lin = PolicySpec::new(Architecture::Linear { bias: false }, 11, 3, vec![-1.0; 3], vec![1.0; 3]);
        assert_eq!(lin.num_params(), 33);
        let mlp = PolicySpec::new(Architecture::Mlp { hidden: 100 }, 8, 2, vec![-1.0; 2], vec![1.0; 2]);
        assert_eq!(mlp.num_params(), 1102);
    }
}
