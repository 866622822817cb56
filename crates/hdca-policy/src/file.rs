//! The policy file: a self-describing JSON document that numpy can run in a few lines.
//!
//! ```json
//! { "format": "hdca-farm-policy", "version": 1, "task": "Hopper",
//!   "architecture": {"kind": "linear", "bias": false}, "obs_dim": 11, "act_dim": 3,
//!   "layers": [ {"weight": [[...11 numbers...], ...3 rows...], "bias": null} ],
//!   "obs_norm": {"mean": [...], "std": [...], "count": 123456} | null,
//!   "action_low": [-1, -1, -1], "action_high": [1, 1, 1] }
//! ```
//! A policy trained with changed `[task]` arguments also carries them (`task_options`).
//! Hidden layers (all but the last) are followed by tanh; `obs_norm.std` is the divisor actually
//! used (1 where the statistics gave none). Floats are written with enough digits to round-trip.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::{Architecture, Normalizer, PolicySpec};

/// The `format` field's value.
pub const POLICY_FORMAT: &str = "hdca-farm-policy";
/// The `version` field's value this build writes and reads.
pub const POLICY_FORMAT_VERSION: u32 = 1;

/// The largest policy file read (256 MiB: a 10-million-parameter policy, the run limit, is about
/// 250 MB of JSON).
pub const MAX_POLICY_FILE_BYTES: u64 = 256 << 20;

/// One affine layer.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyLayer {
    /// Row-major weight matrix, one row per output unit.
    pub weight: Vec<Vec<f64>>,
    /// Bias vector, or null.
    pub bias: Option<Vec<f64>>,
}

/// Stored observation normalisation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StoredNorm {
    /// Per-dimension mean.
    pub mean: Vec<f64>,
    /// Per-dimension divisor.
    pub std: Vec<f64>,
    /// Number of observations the statistics came from.
    pub count: u64,
}

/// The policy file document.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyFile {
    /// Always [`POLICY_FORMAT`].
    pub format: String,
    /// Always [`POLICY_FORMAT_VERSION`] for files this build writes.
    pub version: u32,
    /// Task name the policy was trained on (e.g. "Hopper").
    pub task: String,
    /// Shape of the policy.
    pub architecture: Architecture,
    /// Observation size.
    pub obs_dim: usize,
    /// Action size.
    pub act_dim: usize,
    /// Affine layers, input first.
    pub layers: Vec<PolicyLayer>,
    /// Observation normalisation, if the policy uses it.
    pub obs_norm: Option<StoredNorm>,
    /// Lower action bounds.
    pub action_low: Vec<f64>,
    /// Upper action bounds.
    pub action_high: Vec<f64>,
    /// A native task's `[task]` arguments that differ from Gymnasium's defaults, and its reset
    /// rule with them: `{"kwargs": {"xml_file": "/x/ant.xml", ...}, "reset": {...}}` (the forms
    /// Python workers read in a run's description). Absent when the policy was trained with the
    /// defaults, as in every file before this field.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub task_options: Option<serde_json::Value>,
}

/// Why a policy file could not be used.
#[derive(Debug, thiserror::Error)]
pub enum PolicyFileError {
    /// Reading or writing failed.
    #[error("policy file {path}")]
    Io {
        /// The file.
        path: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// Not valid JSON of the expected shape.
    #[error("policy file {path} is not a valid policy document: {why}")]
    Parse {
        /// The file.
        path: String,
        /// The parser's message.
        why: String,
    },
    /// Valid JSON whose contents are inconsistent or do not fit the task.
    #[error("policy file {path}: {why}")]
    Invalid {
        /// The file.
        path: String,
        /// What is wrong.
        why: String,
    },
}

impl PolicyFile {
    /// Build a document from a spec, its flat parameters and optional normalisation.
    pub fn from_params(task: &str, spec: &PolicySpec, params: &[f64], norm: Option<(&Normalizer, u64)>) -> Self {
        assert_eq!(params.len(), spec.num_params(), "parameter count");
        let rows = |flat: &[f64], r: usize, c: usize| (0..r).map(|i| flat[i * c..(i + 1) * c].to_vec()).collect();
        let (o, a) = (spec.obs_dim, spec.act_dim);
        let layers = match spec.arch {
            Architecture::Linear { bias } => {
                vec![PolicyLayer { weight: rows(&params[..a * o], a, o), bias: bias.then(|| params[a * o..].to_vec()) }]
            }
            Architecture::Mlp { hidden } => {
                let (w1, rest) = params.split_at(hidden * o);
                let (b1, rest) = rest.split_at(hidden);
                let (w2, b2) = rest.split_at(a * hidden);
                vec![
                    PolicyLayer { weight: rows(w1, hidden, o), bias: Some(b1.to_vec()) },
                    PolicyLayer { weight: rows(w2, a, hidden), bias: Some(b2.to_vec()) },
                ]
            }
        };
        PolicyFile {
            format: POLICY_FORMAT.into(),
            version: POLICY_FORMAT_VERSION,
            task: task.into(),
            architecture: spec.arch,
            obs_dim: o,
            act_dim: a,
            layers,
            obs_norm: norm.map(|(n, count)| StoredNorm { mean: n.mean.clone(), std: n.std.clone(), count }),
            action_low: spec.act_low.clone(),
            action_high: spec.act_high.clone(),
            task_options: None,
        }
    }

    /// The same document recording the task's changed arguments ([`Self::task_options`]).
    pub fn with_task_options(self, task_options: Option<serde_json::Value>) -> Self {
        PolicyFile { task_options, ..self }
    }

    /// Pretty JSON text.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("serialisable") + "\n"
    }

    /// Write atomically (temporary file, fsync, rename).
    pub fn write(&self, path: &Path) -> Result<(), PolicyFileError> {
        let io = |source| PolicyFileError::Io { path: path.display().to_string(), source };
        let tmp = path.with_extension("json.partial");
        {
            use std::io::Write;
            let mut f = std::fs::File::create(&tmp).map_err(io)?;
            f.write_all(self.to_json().as_bytes()).map_err(io)?;
            f.sync_all().map_err(io)?;
        }
        std::fs::rename(&tmp, path).map_err(io)
    }

    /// Read and structurally validate a policy file.
    pub fn read(path: &Path) -> Result<Self, PolicyFileError> {
        use std::io::Read;
        let p = path.display().to_string();
        let io = |source| PolicyFileError::Io { path: p.clone(), source };
        // A device, a FIFO or a socket is refused before it is opened (opening a FIFO would
        // block, and a device may never end); a huge file is refused after the limit, not loaded.
        let meta = std::fs::metadata(path).map_err(io)?;
        if !meta.is_file() {
            return Err(PolicyFileError::Invalid { path: p, why: "is not a regular file".into() });
        }
        let mut text = String::new();
        std::fs::File::open(path).map_err(io)?.take(MAX_POLICY_FILE_BYTES + 1).read_to_string(&mut text).map_err(io)?;
        if text.len() as u64 > MAX_POLICY_FILE_BYTES {
            return Err(PolicyFileError::Invalid {
                path: p,
                why: format!("is larger than the limit of {MAX_POLICY_FILE_BYTES} bytes"),
            });
        }
        let doc: PolicyFile =
            serde_json::from_str(&text).map_err(|e| PolicyFileError::Parse { path: p.clone(), why: e.to_string() })?;
        doc.check().map_err(|why| PolicyFileError::Invalid { path: p, why })?;
        Ok(doc)
    }

    /// Internal consistency: format, version, layer shapes, finite numbers.
    fn check(&self) -> Result<(), String> {
        if self.format != POLICY_FORMAT {
            return Err(format!("format is {:?}, expected {POLICY_FORMAT:?}", self.format));
        }
        if self.version != POLICY_FORMAT_VERSION {
            return Err(format!(
                "format version {} is not supported (this build reads {POLICY_FORMAT_VERSION})",
                self.version
            ));
        }
        let shapes: Vec<(usize, usize, bool)> = match self.architecture {
            Architecture::Linear { bias } => vec![(self.act_dim, self.obs_dim, bias)],
            Architecture::Mlp { hidden } => vec![(hidden, self.obs_dim, true), (self.act_dim, hidden, true)],
        };
        if self.layers.len() != shapes.len() {
            return Err(format!(
                "has {} layers, a {:?} policy has {}",
                self.layers.len(),
                self.architecture,
                shapes.len()
            ));
        }
        for (k, (layer, &(r, c, bias))) in self.layers.iter().zip(&shapes).enumerate() {
            if layer.weight.len() != r || layer.weight.iter().any(|row| row.len() != c) {
                let got_c = layer.weight.first().map_or(0, |row| row.len());
                return Err(format!("layer {k} weight is {}x{got_c}, expected {r}x{c}", layer.weight.len()));
            }
            match (&layer.bias, bias) {
                (Some(b), true) if b.len() != r => {
                    return Err(format!("layer {k} bias has {} entries, expected {r}", b.len()));
                }
                (Some(_), false) => return Err(format!("layer {k} has a bias but the architecture has none")),
                (None, true) => return Err(format!("layer {k} lacks its bias")),
                _ => {}
            }
            if layer.weight.iter().flatten().chain(layer.bias.iter().flatten()).any(|x| !x.is_finite()) {
                return Err(format!("layer {k} contains a non-finite number"));
            }
        }
        if self.action_low.len() != self.act_dim || self.action_high.len() != self.act_dim {
            return Err(format!("action bounds must have act_dim = {} entries", self.act_dim));
        }
        for (i, (lo, hi)) in self.action_low.iter().zip(&self.action_high).enumerate() {
            // Infinite bounds (an unbounded action) are allowed; NaN is not.
            if lo.is_nan() || hi.is_nan() || lo > hi {
                return Err(format!("action_low[{i}] = {lo} must not exceed action_high[{i}] = {hi}"));
            }
        }
        if let Some(n) = &self.obs_norm {
            if n.mean.len() != self.obs_dim || n.std.len() != self.obs_dim {
                return Err(format!("obs_norm must have obs_dim = {} entries", self.obs_dim));
            }
            if let Some(i) = n.mean.iter().position(|m| !m.is_finite()) {
                return Err(format!("obs_norm.mean[{i}] = {} is not finite", n.mean[i]));
            }
            if let Some(i) = n.std.iter().position(|s| !(s.is_finite() && *s > 0.0)) {
                return Err(format!("obs_norm.std[{i}] = {} must be positive and finite", n.std[i]));
            }
        }
        Ok(())
    }

    /// Check the policy fits a task of the given sizes; returns spec, flat params, normaliser.
    pub fn into_parts(
        self,
        obs_dim: usize,
        act_dim: usize,
    ) -> Result<(PolicySpec, Vec<f64>, Option<Normalizer>), String> {
        if self.obs_dim != obs_dim || self.act_dim != act_dim {
            return Err(format!(
                "policy has obs_dim {} and act_dim {}, the task needs {obs_dim} and {act_dim} (trained on {})",
                self.obs_dim, self.act_dim, self.task
            ));
        }
        let mut params = Vec::new();
        for layer in &self.layers {
            params.extend(layer.weight.iter().flatten());
            if let Some(b) = &layer.bias {
                params.extend(b);
            }
        }
        let spec = PolicySpec::new(self.architecture, obs_dim, act_dim, self.action_low, self.action_high);
        let norm = self.obs_norm.map(|n| Normalizer { mean: n.mean, std: n.std });
        Ok((spec, params, norm))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_bit_for_bit() {
        let spec = PolicySpec::new(Architecture::Mlp { hidden: 3 }, 2, 2, vec![-1.0; 2], vec![1.0; 2]);
        let params: Vec<f64> = (0..spec.num_params()).map(|i| (i as f64 * 0.7311).sin() / 3.0).collect();
        let norm = Normalizer { mean: vec![0.1, 1.0 / 3.0], std: vec![2.0, 0.7] };
        let doc = PolicyFile::from_params("X", &spec, &params, Some((&norm, 9)));
        let back: PolicyFile = serde_json::from_str(&doc.to_json()).unwrap();
        back.check().unwrap();
        let (spec2, params2, norm2) = back.into_parts(2, 2).unwrap();
        assert_eq!(spec2, spec);
        assert_eq!(
            params2.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
            params.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
        );
        assert_eq!(norm2.unwrap(), norm);
    }
}
