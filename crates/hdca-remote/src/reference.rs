//! The reference rollout: two episodes of a fixed policy, hashed bit for bit. A head and an
//! agent whose simulators give different bits (another CPU, libc or MuJoCo build) would train
//! different policies from the same seeds, so an agent with a different hash is refused.

use hdca_policy::{PolicySpec, Workspace};
use hdca_tasks::TaskOptions;

use crate::RemoteError;

/// The hash of the reference rollouts of the task `options` describe (its arguments and model
/// file included: another model gives other bits) with a policy of shape `spec`.
pub fn reference_hash(options: &TaskOptions, spec: &PolicySpec) -> Result<u64, RemoteError> {
    let mut sim = options.task().load_with(&hdca_tasks::models_dir(), options)?;
    // A small fixed policy that moves every joint (zero actions would test less of the simulator).
    let params: Vec<f64> = (0..spec.num_params()).map(|i| 0.05 * (((i * 7919) % 13) as f64 - 6.0) / 6.0).collect();
    let mut ws = Workspace::new(spec);
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    let mut mix = |x: u64| {
        for b in x.to_le_bytes() {
            h = (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3);
        }
    };
    for seed in [11, 12] {
        let out = hdca_tasks::rollout(&mut sim, spec, &params, None, seed, None, &mut ws);
        mix(out.ret.to_bits());
        mix(out.steps as u64);
    }
    Ok(h)
}
