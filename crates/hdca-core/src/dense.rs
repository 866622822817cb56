//! Dense perturbations of every parameter, as the gradient-estimating baselines and the chains
//! of chain-confirm use them.
//!
//! Perturbations travel as (seed, scale) and are regenerated where they are applied
//! ([`dense_noise`]), never as dense vectors per job.

use serde::{Deserialize, Serialize};

use crate::draws::Stream;

/// A dense perturbation: `scale · δ`, with δ regenerated from `seed`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct DenseNoise {
    /// Stream key of δ.
    pub seed: u64,
    /// Multiplier (negative for the antithetic half).
    pub scale: f64,
    /// δ uniform in the unit ball (GLD) instead of standard normal (ARS, ES).
    #[serde(default)]
    pub ball: bool,
}

/// The perturbation vector `scale · δ` of dimension `dim`.
pub fn dense_noise(noise: &DenseNoise, dim: usize) -> Vec<f64> {
    let mut rng = Stream::from_key(noise.seed);
    let mut v: Vec<f64> = (0..dim).map(|_| rng.normal()).collect();
    if noise.ball {
        // Uniform in the unit ball: a uniform direction times a radius distributed as U^(1/d).
        let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt().max(f64::MIN_POSITIVE);
        let radius = rng.unit().powf(1.0 / dim as f64);
        v.iter_mut().for_each(|x| *x *= radius / norm);
    }
    v.iter_mut().for_each(|x| *x *= noise.scale);
    v
}
