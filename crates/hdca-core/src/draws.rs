//! Counter-based random streams.
//!
//! Every random draw in hdca-farm comes from a stream keyed by the run seed and a path of
//! integers (stream kind, iteration, candidate, rollout, ...). Nothing depends on which process
//! asks or in which order, so a run is a pure function of its config and seed whatever the
//! number of workers, and the "RNG state" of an optimizer is nothing more than its seed and
//! iteration counter.
//!
//! The float and integer transforms are written out here rather than taken from `rand`'s
//! distributions so that the bits cannot change under a dependency upgrade.

use rand::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// SplitMix64 finaliser: a bijective 64-bit mixer with good avalanche.
pub fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Derive a 64-bit key from a seed and a path; different paths give unrelated keys.
pub fn derive(seed: u64, path: &[u64]) -> u64 {
    let mut h = mix64(seed ^ 0x6864_6361_2d66_6172); // "hdca-far"
    for (i, &p) in path.iter().enumerate() {
        h = mix64(h ^ mix64(p.wrapping_add((i as u64 + 1).wrapping_mul(0xA24B_AED4_963E_E407))));
    }
    h
}

/// Stream kinds, the first element of every derivation path.
pub mod kind {
    /// Coordinates of the block perturbed at an iteration.
    pub const BLOCK: u64 = 1;
    /// Perturbation values of the candidates of an iteration.
    pub const PERTURB: u64 = 2;
    /// Seeds of rollouts (reset noise of the task).
    pub const ROLLOUT: u64 = 3;
    /// Initial policy parameters.
    pub const INIT: u64 = 4;
    /// Episodes of the `eval` command.
    pub const EVAL: u64 = 5;
    /// Fresh rollouts of an iteration's confirmation round.
    pub const CONFIRM: u64 = 6;
    /// Shared seeds of the screening rounds of a sequential (screen-confirm) iteration.
    pub const SCREEN: u64 = 7;
    /// Episodes of a verified stop: seeds no training rollout ever uses.
    pub const VERIFY: u64 = 8;
    /// Episodes of a verified stop of a chain's end (`chain.verify-end`), apart from θ's.
    pub const VERIFY_END: u64 = 9;
    /// Paired seeds of a race between branches (`race.branches`).
    pub const RACE: u64 = 10;
}

/// A deterministic random stream (ChaCha8 keyed by [`derive()`]).
#[derive(Clone, Debug)]
pub struct Stream {
    rng: ChaCha8Rng,
}

impl Stream {
    /// The stream for `seed` and `path`.
    pub fn new(seed: u64, path: &[u64]) -> Self {
        Self::from_key(derive(seed, path))
    }

    /// The stream for an already derived 64-bit key (e.g. a rollout seed).
    pub fn from_key(key: u64) -> Self {
        let mut bytes = [0u8; 32];
        let mut z = key;
        for chunk in bytes.chunks_exact_mut(8) {
            z = mix64(z);
            chunk.copy_from_slice(&z.to_le_bytes());
        }
        Self { rng: ChaCha8Rng::from_seed(bytes) }
    }

    /// Next raw 64-bit word.
    pub fn next_u64(&mut self) -> u64 {
        self.rng.next_u64()
    }

    /// Uniform in [0, 1) with 53 random bits.
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in [lo, hi).
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.unit()
    }

    /// Uniform integer in [0, n), unbiased (Lemire's widening multiply with rejection).
    pub fn below(&mut self, n: u64) -> u64 {
        assert!(n > 0, "below(0)");
        let threshold = n.wrapping_neg() % n;
        loop {
            let m = (self.next_u64() as u128) * (n as u128);
            if (m as u64) >= threshold {
                return (m >> 64) as u64;
            }
        }
    }

    /// Standard normal draw (Box–Muller, one value per call, no cached spare).
    pub fn normal(&mut self) -> f64 {
        // 1 - unit() lies in (0, 1], so the log is finite.
        let u1 = 1.0 - self.unit();
        let u2 = self.unit();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }

    /// `k` distinct indices out of `0..n`, in draw order (partial Fisher–Yates).
    pub fn choose_distinct(&mut self, n: usize, k: usize) -> Vec<u32> {
        assert!(k <= n, "choose_distinct: k={k} > n={n}");
        let mut pool: Vec<u32> = (0..n as u32).collect();
        for i in 0..k {
            let j = i + self.below((n - i) as u64) as usize;
            pool.swap(i, j);
        }
        pool.truncate(k);
        pool
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn derive_separates_paths() {
        assert_ne!(derive(1, &[1, 2]), derive(1, &[2, 1]));
        assert_ne!(derive(1, &[1]), derive(1, &[1, 0]));
        assert_ne!(derive(1, &[1]), derive(2, &[1]));
        assert_eq!(derive(7, &[3, 4, 5]), derive(7, &[3, 4, 5]));
    }

    #[test]
    fn stream_is_reproducible_and_in_range() {
        let mut a = Stream::new(42, &[kind::PERTURB, 3]);
        let mut b = Stream::new(42, &[kind::PERTURB, 3]);
        for _ in 0..1000 {
            let x = a.uniform(-0.5, 0.5);
            assert_eq!(x.to_bits(), b.uniform(-0.5, 0.5).to_bits());
            assert!((-0.5..0.5).contains(&x));
        }
    }

    #[test]
    fn choose_distinct_gives_distinct_indices_covering_range() {
        let mut s = Stream::new(9, &[kind::BLOCK]);
        let mut seen = vec![0u32; 10];
        for _ in 0..2000 {
            let mut v = s.choose_distinct(10, 3);
            for &i in &v {
                seen[i as usize] += 1;
            }
            v.sort();
            v.dedup();
            assert_eq!(v.len(), 3);
        }
        // Each index should be chosen about 600 times; a broken sampler skews far more.
        assert!(seen.iter().all(|&c| (450..750).contains(&c)), "{seen:?}");
    }

    #[test]
    fn normal_has_unit_moments() {
        let mut s = Stream::new(5, &[]);
        let n = 200_000;
        let xs: Vec<f64> = (0..n).map(|_| s.normal()).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
        assert!(mean.abs() < 0.01, "{mean}");
        assert!((var - 1.0).abs() < 0.02, "{var}");
    }
}
