//! The native half of `hdca_farm.Farm` (python/hdca_farm/farm.py): a live farm, the same
//! supervisor and worker processes as `hdca-farm start`, as an evaluator that any optimizer in
//! Python can call. It evaluates policy parameter vectors on given rollout seeds and returns the
//! true returns and step counts; faults are re-queued as in training, and the results do not
//! depend on the worker count.
//!
//! The Python wrapper checks shapes and types and converts to numpy; this module checks again
//! what would otherwise corrupt a run (sizes, non-finite parameters) and maps every error to a
//! Python exception. Parameters travel in as little-endian float64 bytes (one copy, no per-element
//! conversion), results out as flat lists.

use std::path::PathBuf;

use hdca_core::{Proposal, RunningStats};
use hdca_farm::{Farm as NativeFarm, FarmError, FarmOptions};
use hdca_policy::{Architecture, Normalizer, PolicyFile, PolicySpec};
use hdca_tasks::{TaskId, TaskOptions, TaskRef};
use pyo3::exceptions::{PyKeyboardInterrupt, PyRuntimeError, PyValueError};
use pyo3::prelude::*;

/// A farm of worker processes for one task and one policy shape.
#[pyclass(unsendable, module = "hdca_farm_native")]
struct Farm {
    farm: Option<NativeFarm>,
    task: TaskRef,
    spec: PolicySpec,
    /// "off", "frozen" or "update" (see `evaluate`).
    normalize: String,
    /// The statistics the next evaluation normalises with (None: normalisation off).
    stats: Option<RunningStats>,
    /// A normaliser set exactly (`set_obs_stats`, e.g. a policy file's): used as it is, until an
    /// "update" evaluation merges new statistics into `stats` (rebuilt from it).
    exact: Option<Normalizer>,
    /// `[task]` arguments and reset rule, for the policy files this farm writes.
    task_options: Option<serde_json::Value>,
    /// Evaluations so far: each is one "iteration" of the farm's protocol.
    calls: u64,
}

fn value_error(e: impl std::fmt::Display) -> PyErr {
    PyValueError::new_err(e.to_string())
}

fn farm_error(e: FarmError) -> PyErr {
    match e {
        FarmError::Interrupted => {
            PyKeyboardInterrupt::new_err("the farm's evaluation was interrupted (SIGINT or SIGTERM)")
        }
        other => PyRuntimeError::new_err(other.to_string()),
    }
}

#[pymethods]
impl Farm {
    /// Start `workers` processes of `binary` (hdca-farm's executable, whose `worker` subcommand
    /// serves a slot) for `task` and a `policy` ("linear" or "mlp") policy; returns once every
    /// worker is ready. `task_kwargs_json` is a JSON object of Gymnasium constructor arguments
    /// (native tasks only).
    #[new]
    #[pyo3(signature = (task, workers, policy, hidden, bias, normalize, task_kwargs_json, binary))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        task: &str,
        workers: usize,
        policy: &str,
        hidden: usize,
        bias: bool,
        normalize: &str,
        task_kwargs_json: Option<&str>,
        binary: PathBuf,
    ) -> PyResult<Self> {
        if !(1..=MAX_WORKERS).contains(&workers) {
            return Err(value_error(format!("workers must be in 1..={MAX_WORKERS}, got {workers}")));
        }
        if !matches!(normalize, "off" | "frozen" | "update") {
            return Err(value_error(format!("normalize must be \"off\", \"frozen\" or \"update\", got {normalize:?}")));
        }
        let arch = match policy {
            "linear" => Architecture::Linear { bias },
            "mlp" if hidden > 0 => Architecture::Mlp { hidden },
            "mlp" => return Err(value_error("hidden must be at least 1")),
            other => return Err(value_error(format!("policy must be \"linear\" or \"mlp\", got {other:?}"))),
        };
        let (task_ref, task_options) = match task_kwargs_json {
            Some(json) if !task.starts_with("gym:") => {
                let id: TaskId = task.parse().map_err(value_error)?;
                let doc: serde_json::Value = serde_json::from_str(json).map_err(value_error)?;
                let options = TaskOptions::from_json(id, &doc).map_err(value_error)?;
                let changed = (!options.is_default()).then(|| options.changed_json());
                let task_ref = TaskRef::native_with(options).map_err(value_error)?;
                let reset = task_ref.native_task().map(|t| t.reset.clone());
                (task_ref, changed.map(|kwargs| serde_json::json!({"kwargs": kwargs, "reset": reset})))
            }
            Some(_) => return Err(value_error("task_kwargs apply to native tasks; a gym: task takes none here")),
            None => (TaskRef::resolve(task).map_err(value_error)?, None),
        };
        let spec = task_ref.policy_spec(arch);
        if spec.checked_num_params().is_none_or(|n| n > hdca_core::config::limits::MAX_PARAMS) {
            return Err(value_error(format!(
                "a {policy} policy on {task} would have more than {} parameters",
                hdca_core::config::limits::MAX_PARAMS
            )));
        }
        if !binary.is_file() {
            return Err(value_error(format!("the hdca-farm binary {} does not exist", binary.display())));
        }
        let normalizing = normalize != "off";
        let opts = FarmOptions {
            normalize: normalizing,
            min_ready: workers,
            ..FarmOptions::new(task_ref.clone(), spec.clone(), workers, binary)
        };
        let mut farm = NativeFarm::start(opts).map_err(farm_error)?;
        farm.wait_for_workers().map_err(farm_error)?;
        let stats = normalizing.then(|| RunningStats::new(spec.obs_dim));
        Ok(Farm {
            farm: Some(farm),
            task: task_ref,
            spec,
            normalize: normalize.into(),
            stats,
            exact: None,
            task_options,
            calls: 0,
        })
    }

    /// Parameters per policy.
    #[getter]
    fn dim(&self) -> usize {
        self.spec.num_params()
    }

    #[getter]
    fn obs_dim(&self) -> usize {
        self.spec.obs_dim
    }

    #[getter]
    fn act_dim(&self) -> usize {
        self.spec.act_dim
    }

    /// The task's name as hdca-farm writes it.
    #[getter]
    fn task(&self) -> String {
        self.task.name()
    }

    /// Live worker processes.
    #[getter]
    fn workers(&self) -> usize {
        self.farm.as_ref().map_or(0, NativeFarm::ready_workers)
    }

    /// The live workers' process ids.
    #[getter]
    fn worker_pids(&self) -> Vec<u32> {
        self.farm.as_ref().map_or(vec![], NativeFarm::worker_pids)
    }

    /// The prefix of this farm's files in /dev/shm (none is left once it is closed).
    #[getter]
    fn shm_prefix(&self) -> Option<String> {
        self.farm.as_ref().map(|f| hdca_proto::shm_prefix(f.run_id()))
    }

    /// Worker processes restarted after a crash so far.
    #[getter]
    fn worker_restarts(&self) -> u64 {
        self.farm.as_ref().map_or(0, NativeFarm::worker_restarts)
    }

    /// The normalisation the next evaluation uses: (mean, std, count), or None when off.
    #[getter]
    fn obs_stats(&self) -> Option<(Vec<f64>, Vec<f64>, u64)> {
        let s = self.stats.as_ref()?;
        Some(match &self.exact {
            Some(n) => (n.mean.clone(), n.std.clone(), s.count),
            None => (s.mean.clone(), s.std(), s.count),
        })
    }

    /// Evaluate `n` policies: `thetas` holds n × dim float64 (little-endian, row by row) and
    /// `seeds` n × rollouts seeds. Returns (returns, steps, failed) as flat lists, row by row.
    /// With normalize = "update" the rollouts' observation statistics are merged, in candidate
    /// order, after the evaluation (ARS V2's rule); "frozen" keeps them as they are.
    fn evaluate(&mut self, thetas: &[u8], n: usize, seeds: Vec<u64>) -> PyResult<(Vec<f64>, Vec<u64>, Vec<bool>)> {
        let d = self.spec.num_params();
        if thetas.len() != n * d * 8 {
            return Err(value_error(format!(
                "thetas has {} bytes; {n} policies of {d} float64 need {}",
                thetas.len(),
                n * d * 8
            )));
        }
        if n == 0 || seeds.is_empty() || !seeds.len().is_multiple_of(n) {
            return Err(value_error(format!("{} seeds cannot be split among {n} policies", seeds.len())));
        }
        let rollouts = seeds.len() / n;
        let values: Vec<f64> =
            thetas.chunks_exact(8).map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes"))).collect();
        if let Some(i) = values.iter().position(|x| !x.is_finite()) {
            return Err(value_error(format!(
                "thetas[{}, {}] is {}: parameters must be finite",
                i / d,
                i % d,
                values[i]
            )));
        }
        let norm = self.normalizer();
        let farm = self.farm.as_mut().ok_or_else(|| PyRuntimeError::new_err("the farm is closed"))?;
        let proposal = Proposal::of_policies(self.calls, d, &values, &seeds);
        self.calls += 1;
        let results = farm.evaluate(&proposal, &vec![0.0; d], norm.as_ref()).map_err(farm_error)?;
        if self.normalize == "update"
            && let Some(own) = self.stats.as_mut()
        {
            self.exact = None;
            for r in results.iter().filter(|r| !r.failed) {
                if let Some(s) = &r.obs_stats {
                    own.merge(s);
                }
            }
        }
        let mut returns = Vec::with_capacity(n * rollouts);
        let mut steps = Vec::with_capacity(n * rollouts);
        let mut failed = Vec::with_capacity(n);
        for r in &results {
            failed.push(r.failed);
            if r.failed {
                returns.extend(std::iter::repeat_n(f64::NAN, rollouts));
                steps.extend(std::iter::repeat_n(0, rollouts));
            } else {
                returns.extend_from_slice(&r.returns);
                steps.extend_from_slice(&r.steps);
            }
        }
        Ok((returns, steps, failed))
    }

    /// Set the normalisation to (mean, std, count), as a policy file or an earlier run holds it:
    /// the next evaluations divide by exactly this `std`. With "update", the first merge goes on
    /// from running statistics with this mean, std and count.
    fn set_obs_stats(&mut self, mean: Vec<f64>, std: Vec<f64>, count: u64) -> PyResult<()> {
        let o = self.spec.obs_dim;
        if self.stats.is_none() {
            return Err(value_error("normalize is \"off\": there are no statistics to set"));
        }
        if mean.len() != o || std.len() != o {
            return Err(value_error(format!("mean and std need {o} entries, got {} and {}", mean.len(), std.len())));
        }
        if mean.iter().chain(&std).any(|x| !x.is_finite()) || std.iter().any(|s| *s <= 0.0) || count < 2 {
            return Err(value_error("mean and std must be finite, std positive, and count at least 2"));
        }
        // Running statistics whose std() gives back `std` up to rounding: m2 = std² · (count − 1).
        let m2 = std.iter().map(|s| s * s * (count - 1) as f64).collect();
        self.exact = Some(Normalizer { mean: mean.clone(), std });
        self.stats = Some(RunningStats { count, mean, m2 });
        Ok(())
    }

    /// Write `theta` (dim float64, little-endian) with the current normalisation as a policy
    /// file that `hdca-farm eval` reads.
    fn write_policy(&self, theta: &[u8], path: PathBuf) -> PyResult<()> {
        let d = self.spec.num_params();
        if theta.len() != d * 8 {
            return Err(value_error(format!("theta has {} bytes; {d} float64 need {}", theta.len(), d * 8)));
        }
        let params: Vec<f64> =
            theta.chunks_exact(8).map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes"))).collect();
        if params.iter().any(|x| !x.is_finite()) {
            return Err(value_error("theta must be finite"));
        }
        let norm = self.normalizer().zip(self.stats.as_ref().map(|s| s.count));
        let doc = PolicyFile::from_params(&self.task.name(), &self.spec, &params, norm.as_ref().map(|(n, c)| (n, *c)))
            .with_task_options(self.task_options.clone());
        doc.write(&path).map_err(|e| PyRuntimeError::new_err(e.to_string()))
    }

    /// Stop the workers and remove the farm's shared memory. Idempotent.
    fn close(&mut self) {
        if let Some(f) = self.farm.take() {
            f.shutdown();
        }
    }

    /// Whether `close` has run.
    #[getter]
    fn closed(&self) -> bool {
        self.farm.is_none()
    }
}

impl Farm {
    /// The normaliser of the next evaluation.
    fn normalizer(&self) -> Option<Normalizer> {
        self.exact.clone().or_else(|| self.stats.as_ref().map(Normalizer::from_stats))
    }
}

impl Drop for Farm {
    fn drop(&mut self) {
        self.close();
    }
}

/// The most worker processes one farm starts (`hdca-farm start`'s limit, hdca-run's
/// `MAX_WORKER_SLOTS`, which this crate does not otherwise need).
const MAX_WORKERS: usize = 256;

#[pymodule]
fn hdca_farm_native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Farm>()?;
    Ok(())
}
