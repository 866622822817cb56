//! The Rust side of `scripts/bench --python-api`: the jobs a Python `hdca_farm.Farm.evaluate`
//! loop runs, run by `Farm::evaluate` straight from Rust, so the two rates compare one thing: what
//! the Python layer costs (python/hdca_farm/bench_api.py runs both in one invocation).

use std::path::Path;
use std::time::Instant;

use hdca_core::Proposal;
use hdca_farm::{Farm, FarmOptions};
use hdca_policy::Architecture;
use hdca_tasks::TaskRef;
use serde_json::json;

/// Start a farm of `workers` for `env` and a `hidden`-unit MLP (0: linear), read n × d policies
/// (float64, little-endian) from `thetas` and n × rollouts seeds (uint64) from `seeds`, evaluate
/// them `batches` times as `Farm.evaluate` does (full-block deltas from θ = 0) and print the env
/// steps and the seconds of the evaluations (the farm's start not included) as JSON.
pub fn run(
    exe: &Path,
    env: &str,
    workers: usize,
    hidden: usize,
    thetas: &Path,
    seeds: &Path,
    batches: usize,
) -> anyhow::Result<()> {
    let task = TaskRef::resolve(env)?;
    let arch = if hidden == 0 { Architecture::Linear { bias: false } } else { Architecture::Mlp { hidden } };
    let spec = task.policy_spec(arch);
    let d = spec.num_params();
    let values: Vec<f64> =
        std::fs::read(thetas)?.chunks_exact(8).map(|b| f64::from_le_bytes(b.try_into().unwrap())).collect();
    let seeds: Vec<u64> =
        std::fs::read(seeds)?.chunks_exact(8).map(|b| u64::from_le_bytes(b.try_into().unwrap())).collect();
    anyhow::ensure!(
        !values.is_empty() && values.len().is_multiple_of(d),
        "{} holds no whole {d}-parameter policies",
        thetas.display()
    );
    let n = values.len() / d;
    anyhow::ensure!(
        !seeds.is_empty() && seeds.len().is_multiple_of(n),
        "{} seeds do not split among {n} policies",
        seeds.len()
    );
    let opts = FarmOptions { min_ready: workers, ..FarmOptions::new(task, spec, workers, exe.to_path_buf()) };
    let mut farm = Farm::start(opts)?;
    farm.wait_for_workers()?;
    let (mut steps, start) = (0u64, Instant::now());
    for b in 0..batches {
        let p = Proposal::of_policies(b as u64, d, &values, &seeds);
        let results = farm.evaluate(&p, &vec![0.0; d], None)?;
        steps += results.iter().flat_map(|r| &r.steps).sum::<u64>();
    }
    let seconds = start.elapsed().as_secs_f64();
    farm.shutdown();
    println!("{}", json!({"env_steps": steps, "seconds": seconds}));
    Ok(())
}
