//! Settings resolved once. Every key is declared once, with its type, default and doc: the
//! optimizer's in hdca-core's config sections, the policy's here ([`PolicyConfig`]). The layers
//! (the built-in defaults ← the task's config, configs/TASK.toml, embedded in the binary ← an
//! optional `--config` file ← flags) are TOML tables, each checked on its own (so an error names
//! its file) and merged key by key; the merged table is read once into a complete
//! [`RunConfig`]. Later code sees only the immutable [`Settings`].
//!
//! A config file's layout differs from the core's structs in three fixed ways: keys are
//! kebab-case, the method is `algo` and the termination `[stop]`, and the optimizer's scalar
//! settings sit in `[hdca]`. [`schema`] is that mapping, derived from the declarations; it
//! drives the unknown-key check, the complete config.toml, `hdca-farm config --explain`, and the
//! warnings about keys the chosen method does not read.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use anyhow::Context;
use hdca_core::keys::{Key, Section};
use hdca_core::{Algorithm, HdcaConfig};
use hdca_policy::{Architecture, PolicySpec};
use hdca_tasks::TaskRef;
use serde::{Deserialize, Serialize};

use crate::UserError;
pub use crate::task_section::{TaskSection, resolve_task, resolve_task_section};

/// The per-task default configs: the values that differ from the declared defaults. A native
/// task's comes from the task registry (`configs/<task>.toml`).
fn default_config_text(task: &TaskRef) -> &'static str {
    match task {
        TaskRef::Native(t) => t.id().default_config(),
        TaskRef::Gym(g) if g.env == "LunarLanderContinuous-v3" => include_str!("../../../configs/lunarlander.toml"),
        TaskRef::Gym(_) => include_str!("../../../configs/gym.toml"),
    }
}

/// Policy kinds a config can name.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PolicyKind {
    /// Linear.
    Linear,
    /// One tanh hidden layer.
    Mlp,
}

hdca_core::section! {
    /// `[policy]`: the policy the methods search over.
    #[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
    #[serde(default)]
    pub struct PolicyConfig {
        /// linear | mlp (one tanh hidden layer).
        pub kind: PolicyKind = PolicyKind::Linear,
        /// Linear policies: add a bias vector.
        pub bias: bool = false,
        /// mlp: hidden units.
        pub hidden: usize = 64,
        /// Observation normalisation by running mean and std of training rollouts (ARS V2).
        pub normalize: bool = false,
    }
}

hdca_core::section! {
    /// The `[hdca]` keys the run turns into optimizer settings of another form.
    #[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
    #[serde(default)]
    pub struct HdcaRunKeys {
        /// HDCA/ABCA: when the observation statistics move, rewrite the first layer so that the
        /// policy's function is unchanged (a linear policy needs `policy.bias = true`).
        pub reexpress: bool = false,
    }
}

/// Keys spelled another way before; a layer that uses the old spelling is read as if it used
/// the new one (with a warning for a user's file). Where a layer has both, the new one wins.
const RENAMED: [(&str, &str); 7] = [
    ("policy.normalize-until", "hdca.normalize-until"),
    ("policy.reexpress", "hdca.reexpress"),
    ("screen.chain-steps", "chain.steps"),
    ("screen.chain-carry", "chain.carry"),
    ("screen.chain-carry-worse", "chain.carry-worse"),
    ("screen.chain-merge-stats", "chain.merge-stats"),
    ("screen.chain-shrink", "chain.shrink"),
];

/// A key as a config file spells it.
#[derive(Clone, Debug)]
pub struct FileKey {
    /// Its dotted path in the file (`hdca.search-range`; `algo` at the top).
    pub path: String,
    /// Its declaration.
    pub key: &'static Key,
    /// The optimizer setting it is, as a field path of [`HdcaConfig`] (None: a policy key,
    /// which every method reads).
    pub core: Option<String>,
}

impl FileKey {
    /// The table it sits in ("" for the top level).
    pub fn table(&self) -> &str {
        self.path.rsplit_once('.').map_or("", |(t, _)| t)
    }

    /// Its name within that table.
    pub fn name(&self) -> &str {
        self.path.rsplit_once('.').map_or(&self.path, |(_, k)| k)
    }
}

fn kebab(s: &str) -> String {
    s.replace('_', "-")
}

fn snake(s: &str) -> String {
    s.replace('-', "_")
}

/// The core's name of a top-level file key or table.
fn core_name(file: &str) -> String {
    match file {
        "algo" => "algorithm".into(),
        "stop" => "termination".into(),
        k => snake(k),
    }
}

/// The file's name of a top-level core field.
fn file_name(core: &str) -> String {
    match core {
        "algorithm" => "algo".into(),
        "termination" => "stop".into(),
        k => kebab(k),
    }
}

/// Every key a config file may set, in the order a complete config writes them: `algo` and
/// `seed`, `[policy]`, `[hdca]`, then the optimizer's sections in their declared order. (`task`
/// is apart: its keys are the task's constructor arguments.)
pub fn schema() -> &'static [FileKey] {
    static SCHEMA: OnceLock<Vec<FileKey>> = OnceLock::new();
    SCHEMA.get_or_init(|| {
        let top = |k: &Key| k.section.is_none() && !k.derived && matches!(k.field, "algorithm" | "seed");
        let scalar = |k: &Key| k.section.is_none() && !k.derived && !top(k);
        let mut out: Vec<FileKey> = HdcaConfig::KEYS
            .iter()
            .filter(|k| top(k))
            .map(|k| FileKey { path: file_name(k.field), key: k, core: Some(k.field.into()) })
            .collect();
        out.extend(PolicyConfig::KEYS.iter().map(|k| FileKey {
            path: format!("policy.{}", kebab(k.field)),
            key: k,
            core: None,
        }));
        out.extend(HdcaConfig::KEYS.iter().filter(|k| scalar(k)).map(|k| FileKey {
            path: format!("hdca.{}", kebab(k.field)),
            key: k,
            core: Some(k.field.into()),
        }));
        // `hdca.reexpress` decides the core's derived `reexpress` (the first layer to rewrite).
        out.extend(HdcaRunKeys::KEYS.iter().map(|k| FileKey {
            path: format!("hdca.{}", kebab(k.field)),
            key: k,
            core: Some(k.field.into()),
        }));
        for k in HdcaConfig::KEYS {
            if let Some(sub) = k.section {
                out.extend(sub.iter().map(|s| FileKey {
                    path: format!("{}.{}", file_name(k.field), kebab(s.field)),
                    key: s,
                    core: Some(format!("{}.{}", k.field, s.field)),
                }));
            }
        }
        out
    })
}

/// The tables of a config file, in the order a complete config writes them.
fn tables() -> Vec<&'static str> {
    let mut out: Vec<&str> = Vec::new();
    for k in schema() {
        let t = k.table();
        if !t.is_empty() && !out.contains(&t) {
            out.push(t);
        }
    }
    out
}

/// The largest config file read (a complete one is a few KiB).
pub const MAX_CONFIG_BYTES: u64 = 1 << 20;

/// The dotted key of the first non-finite float in a TOML value, if any.
fn non_finite_key(v: &toml::Value, at: &str) -> Option<String> {
    match v {
        // A range's end among a task's constructor arguments may be infinite (Humanoid's
        // contact_cost_range is (-inf, 10)); NaN never is.
        toml::Value::Float(x) if x.is_infinite() && at.starts_with("task.") => None,
        toml::Value::Float(x) if !x.is_finite() => Some(at.to_string()),
        toml::Value::Table(t) => {
            t.iter().find_map(|(k, v)| non_finite_key(v, &if at.is_empty() { k.clone() } else { format!("{at}.{k}") }))
        }
        toml::Value::Array(a) => a.iter().enumerate().find_map(|(i, v)| non_finite_key(v, &format!("{at}[{i}]"))),
        _ => None,
    }
}

/// One layer of settings: a config file's task, and its other keys as a file spells them,
/// checked against the declarations.
#[derive(Clone, Debug, Default)]
pub struct Layer {
    /// Its `task` (name, arguments).
    pub task: Option<TaskSection>,
    /// Every other key, in the file's layout (renamed keys already moved).
    table: toml::Table,
    /// The old spellings it used, as (old, new).
    pub renamed: Vec<(&'static str, &'static str)>,
}

impl Layer {
    /// Parse TOML text; `origin` names the file in errors.
    pub fn parse(text: &str, origin: &str) -> Result<Self, UserError> {
        // TOML has nan and inf; no setting means them, and a NaN would pass every `x > 0` check.
        // (A value TOML's own integers cannot hold, such as 2^64 − 1, fails to parse and is
        // named by the parser.)
        let table: toml::Table = toml::from_str(text)
            .map_err(|e| UserError(format!("config file {origin}: {}", e.to_string().trim_end())))?;
        Self::from_table(table, origin)
    }

    /// Read and parse a config file, refusing one over [`MAX_CONFIG_BYTES`] before it is read
    /// whole (a device such as /dev/zero has no size to check, so the read itself is bounded).
    pub fn read(path: &Path) -> Result<Self, UserError> {
        use std::io::Read;
        let cannot = |e: std::io::Error| UserError(format!("cannot read config file {}: {e}", path.display()));
        let file = std::fs::File::open(path).map_err(cannot)?;
        let mut bytes = Vec::new();
        file.take(MAX_CONFIG_BYTES + 1).read_to_end(&mut bytes).map_err(cannot)?;
        if bytes.len() as u64 > MAX_CONFIG_BYTES {
            return Err(UserError(format!(
                "config file {} is larger than the limit of {} KiB; is it the right file?",
                path.display(),
                MAX_CONFIG_BYTES / 1024
            )));
        }
        let text = String::from_utf8(bytes)
            .map_err(|_| UserError(format!("config file {} is not UTF-8 text", path.display())))?;
        Self::parse(&text, &path.display().to_string())
    }

    /// Check a parsed table: finite numbers, old spellings moved, no unknown key, every value of
    /// its key's type.
    fn from_table(mut table: toml::Table, origin: &str) -> Result<Self, UserError> {
        let err = |m: String| UserError(format!("config file {origin}: {m}"));
        if let Some(key) = non_finite_key(&toml::Value::Table(table.clone()), "") {
            return Err(err(format!("`{key}` must be a finite number")));
        }
        let task = match table.remove("task") {
            Some(v) => Some(TaskSection::deserialize(v).map_err(|e| err(format!("`task`: {}", e.message())))?),
            None => None,
        };
        let mut renamed = Vec::new();
        for (old, new) in RENAMED {
            if let Some(v) = take(&mut table, old) {
                renamed.push((old, new));
                if get(&table, new).is_none() {
                    put(&mut table, new, v);
                }
            }
        }
        for (name, v) in &table {
            let known_table = tables().contains(&name.as_str());
            match v {
                toml::Value::Table(t) if known_table => {
                    for k in t.keys() {
                        let path = format!("{name}.{k}");
                        if !schema().iter().any(|f| f.path == path) {
                            let names: Vec<&str> =
                                schema().iter().filter(|f| f.table() == name).map(|f| f.name()).collect();
                            return Err(err(format!("unknown key `{path}`; [{name}] has {}", names.join(", "))));
                        }
                    }
                }
                _ if known_table => return Err(err(format!("`{name}` must be a table ([{name}])"))),
                toml::Value::Table(_) => {
                    return Err(err(format!("unknown table [{name}]; the tables are [{}]", tables().join("], ["))));
                }
                _ if schema().iter().any(|f| f.path == *name) => {}
                _ => {
                    let top: Vec<&str> = schema().iter().filter(|f| f.table().is_empty()).map(|f| f.name()).collect();
                    return Err(err(format!(
                        "unknown key `{name}`; the top level has task, {}, and the tables [{}]",
                        top.join(", "),
                        tables().join("], [")
                    )));
                }
            }
        }
        // Each value alone over the defaults, so that a wrong type names its key.
        for f in schema() {
            if let Some(v) = get(&table, &f.path) {
                let mut one = toml::Table::new();
                put(&mut one, &f.path, v.clone());
                RunConfig::from_file_table(&one, TaskSection::default())
                    .map_err(|e| err(format!("`{}`: {e}", f.path)))?;
            }
        }
        Ok(Self { task, table, renamed })
    }

    /// The flags as a layer.
    fn flags(o: &Overrides) -> Self {
        let mut table = toml::Table::new();
        let mut set = |path: &str, v: Option<toml::Value>| {
            if let Some(v) = v {
                put(&mut table, path, v);
            }
        };
        let int = |n: u64| toml::Value::Integer(i64::try_from(n).unwrap_or(i64::MAX));
        set("algo", o.algo.map(|a| toml::Value::String(a.name().into())));
        set("seed", o.seed.map(int));
        set("stop.max-iterations", o.max_iterations.map(int));
        set("stop.max-env-steps", o.max_env_steps.map(int));
        set("stop.target", o.target.map(toml::Value::Float));
        set("hdca.candidates", o.candidates.map(|n| int(n as u64)));
        set("hdca.rollouts", o.rollouts.map(|n| int(n as u64)));
        Self { task: None, table, renamed: Vec::new() }
    }

    /// `other`'s keys over this layer's: a key `other` sets replaces this one's; a task's
    /// arguments are merged, its name replaced.
    fn overlay(&mut self, other: &Layer) {
        for (name, v) in &other.table {
            match (self.table.get_mut(name), v) {
                (Some(toml::Value::Table(mine)), toml::Value::Table(theirs)) => {
                    mine.extend(theirs.iter().map(|(k, v)| (k.clone(), v.clone())));
                }
                _ => {
                    self.table.insert(name.clone(), v.clone());
                }
            }
        }
        if let Some(t) = &other.task {
            let mine = self.task.get_or_insert_with(Default::default);
            if t.name.is_some() {
                mine.name = t.name.clone();
            }
            mine.args.extend(t.args.iter().map(|(k, v)| (k.clone(), v.clone())));
        }
    }

    /// The dotted paths of the keys this layer sets.
    fn paths(&self) -> impl Iterator<Item = &'static FileKey> + '_ {
        schema().iter().filter(|f| get(&self.table, &f.path).is_some())
    }

    /// Warn about the old spellings this layer used.
    fn warn_renamed(&self, origin: &str) {
        for (old, new) in &self.renamed {
            tracing::warn!("config file {origin}: `{old}` is now spelled `{new}`; the old spelling still works");
        }
    }
}

/// The value at a dotted path of at most two levels.
fn get<'a>(t: &'a toml::Table, path: &str) -> Option<&'a toml::Value> {
    match path.split_once('.') {
        Some((table, key)) => t.get(table)?.as_table()?.get(key),
        None => t.get(path),
    }
}

/// Remove the value at a dotted path (and its table, if that leaves it empty).
fn take(t: &mut toml::Table, path: &str) -> Option<toml::Value> {
    match path.split_once('.') {
        Some((table, key)) => {
            let sub = t.get_mut(table)?.as_table_mut()?;
            let v = sub.remove(key);
            if sub.is_empty() {
                t.remove(table);
            }
            v
        }
        None => t.remove(path),
    }
}

/// Set the value at a dotted path, making its table if needed.
fn put(t: &mut toml::Table, path: &str, v: toml::Value) {
    match path.split_once('.') {
        Some((table, key)) => {
            let sub = t.entry(table).or_insert_with(|| toml::Value::Table(toml::Table::new()));
            if let Some(sub) = sub.as_table_mut() {
                sub.insert(key.into(), v);
            }
        }
        None => {
            t.insert(path.into(), v);
        }
    }
}

/// A struct of settings as a TOML table.
fn to_table<T: Serialize>(x: &T) -> toml::Table {
    match toml::Value::try_from(x) {
        Ok(toml::Value::Table(t)) => t,
        other => unreachable!("settings serialise to a table, not {other:?}"),
    }
}

/// A complete run configuration: every key has a value (its declared default where no layer
/// set it). It is what a run directory's config.toml and a checkpoint hold.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RunConfig {
    /// The task.
    pub task: TaskSection,
    /// `[policy]`.
    pub policy: PolicyConfig,
    /// The `[hdca]` keys the run turns into optimizer settings.
    pub run_keys: HdcaRunKeys,
    /// Everything else: the optimizer's settings. Its `reexpress` is derived from
    /// `run_keys.reexpress` and the policy when [`Settings`] are built.
    pub optimizer: HdcaConfig,
}

impl RunConfig {
    /// Read a table in the file's layout (checked by [`Layer`]) into the declared structs.
    fn from_file_table(t: &toml::Table, task: TaskSection) -> Result<Self, String> {
        let mut core = toml::Table::new();
        let mut policy = toml::Table::new();
        let mut run_keys = toml::Table::new();
        let snake_keys = |t: &toml::Table| t.iter().map(|(k, v)| (snake(k), v.clone())).collect::<toml::Table>();
        for (name, v) in t {
            match (name.as_str(), v) {
                ("policy", toml::Value::Table(p)) => policy = snake_keys(p),
                ("hdca", toml::Value::Table(h)) => {
                    for (k, v) in snake_keys(h) {
                        let own = HdcaRunKeys::KEYS.iter().any(|r| r.field == k);
                        if own { &mut run_keys } else { &mut core }.insert(k, v);
                    }
                }
                (name, toml::Value::Table(s)) => {
                    core.insert(core_name(name), toml::Value::Table(snake_keys(s)));
                }
                (name, v) => {
                    core.insert(core_name(name), v.clone());
                }
            }
        }
        let msg = |e: toml::de::Error| e.message().trim_end().to_string();
        Ok(Self {
            task,
            policy: toml::Value::Table(policy).try_into().map_err(msg)?,
            run_keys: toml::Value::Table(run_keys).try_into().map_err(msg)?,
            optimizer: toml::Value::Table(core).try_into().map_err(msg)?,
        })
    }

    /// The keys in the file's layout (`task` apart), each table in [`schema`] order. A key
    /// without a value (an unset optional limit) is absent.
    fn to_file_table(&self) -> toml::Table {
        let core = to_table(&self.optimizer);
        let policy = to_table(&self.policy);
        let run_keys = to_table(&self.run_keys);
        let mut out = toml::Table::new();
        for f in schema() {
            let field = f.key.field;
            let v = match (f.table(), &f.core) {
                ("policy", _) => policy.get(field),
                (_, Some(c)) if HdcaRunKeys::KEYS.iter().any(|r| r.field == c.as_str()) => run_keys.get(field),
                (_, Some(c)) => match c.split_once('.') {
                    Some((section, _)) => core.get(section).and_then(|s| s.as_table()).and_then(|s| s.get(field)),
                    None => core.get(field),
                },
                (_, None) => None,
            };
            if let Some(v) = v {
                put(&mut out, &f.path, v.clone());
            }
        }
        out
    }

    /// Read a complete config, as a run directory or a checkpoint holds it: what it lacks (a
    /// key added since it was written) takes its declared default, as the older build behaved;
    /// old spellings are read silently.
    pub fn read(path: &Path) -> Result<Self, UserError> {
        let layer = Layer::read(path)?;
        Self::from_layer(&layer, &path.display().to_string())
    }

    fn from_layer(layer: &Layer, origin: &str) -> Result<Self, UserError> {
        Self::from_file_table(&layer.table, layer.task.clone().unwrap_or_default())
            .map_err(|e| UserError(format!("config file {origin}: {e}")))
    }

    /// This config as TOML, every declared key in [`schema`] order (an unset optional one as a
    /// comment), then, for a native task, its constructor arguments as comments with their
    /// resolved values (a `[task]` table sets them; the config itself holds those that differ
    /// from Gymnasium's defaults).
    pub fn to_toml(&self, task: Option<&TaskRef>) -> String {
        let table = self.to_file_table();
        let mut out = String::from("# Resolved configuration of this run (defaults <- --config file <- flags).\n");
        #[derive(Serialize)]
        struct Task<'a> {
            task: &'a TaskSection,
        }
        let task_text = toml::to_string(&Task { task: &self.task }).expect("serialisable");
        let task_is_table = !self.task.args.is_empty();
        if !task_is_table {
            out += &task_text;
        }
        let line = |f: &FileKey, t: &toml::Table| match get(t, &f.path) {
            Some(v) => format!("{} = {v}\n", f.name()),
            None => format!("# {} is not set\n", f.name()),
        };
        for f in schema().iter().filter(|f| f.table().is_empty()) {
            out += &line(f, &table);
        }
        if task_is_table {
            out += &format!("\n{task_text}");
        }
        for t in tables() {
            out += &format!("\n[{t}]\n");
            for f in schema().iter().filter(|f| f.table() == t) {
                out += &line(f, &table);
            }
        }
        if let Some(t) = task.and_then(TaskRef::native_task) {
            out += &format!(
                "\n# {}'s constructor arguments (Gymnasium's keywords) as resolved; a [task] table sets them:\n",
                t.id()
            );
            for (k, v) in t.options.iter() {
                let value = toml::Value::try_from(v.to_arg()).map(|v| v.to_string()).unwrap_or_default();
                let at = match k {
                    "xml_file" => format!(
                        "   # {}",
                        hdca_tasks::model_path(t.options.xml_file(), &hdca_tasks::models_dir()).display()
                    ),
                    _ => String::new(),
                };
                out += &format!("#   {k} = {value}{at}\n");
            }
        }
        out
    }

    /// The same config without its termination (what `resume` may change).
    pub fn without_stop(&self) -> Self {
        let mut c = self.clone();
        c.optimizer.termination = Default::default();
        c
    }
}

/// In a checkpoint, a config is the same table as config.toml, as JSON.
impl Serialize for RunConfig {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut t = self.to_file_table();
        t.insert("task".into(), toml::Value::try_from(&self.task).map_err(serde::ser::Error::custom)?);
        t.serialize(s)
    }
}

impl<'de> Deserialize<'de> for RunConfig {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        use serde::de::Error;
        // Older checkpoints wrote an unset key as null, which TOML has no word for.
        fn strip_nulls(v: &mut serde_json::Value) {
            match v {
                serde_json::Value::Object(m) => {
                    m.retain(|_, x| !x.is_null());
                    m.values_mut().for_each(strip_nulls);
                }
                serde_json::Value::Array(a) => a.iter_mut().for_each(strip_nulls),
                _ => {}
            }
        }
        let mut v = serde_json::Value::deserialize(d)?;
        strip_nulls(&mut v);
        let table = match toml::Value::try_from(v).map_err(D::Error::custom)? {
            toml::Value::Table(t) => t,
            _ => return Err(D::Error::custom("a config must be a table")),
        };
        let layer = Layer::from_table(table, "in the checkpoint").map_err(|e| D::Error::custom(e.0))?;
        RunConfig::from_layer(&layer, "in the checkpoint").map_err(|e| D::Error::custom(e.0))
    }
}

/// Flags that override config values.
#[derive(Clone, Debug, Default)]
pub struct Overrides {
    /// --env.
    pub env: Option<String>,
    /// --config.
    pub config: Option<PathBuf>,
    /// --seed.
    pub seed: Option<u64>,
    /// --algo.
    pub algo: Option<Algorithm>,
    /// --max-iterations.
    pub max_iterations: Option<u64>,
    /// --max-env-steps.
    pub max_env_steps: Option<u64>,
    /// --target.
    pub target: Option<f64>,
    /// --candidates.
    pub candidates: Option<usize>,
    /// --rollouts.
    pub rollouts: Option<usize>,
}

/// Fully resolved run settings.
#[derive(Clone, Debug, PartialEq)]
pub struct Settings {
    /// The task.
    pub task: TaskRef,
    /// Optimizer configuration (includes seed and termination).
    pub hdca: HdcaConfig,
    /// Policy architecture.
    pub arch: Architecture,
    /// Observation normalisation.
    pub normalize: bool,
    /// The resolved config (written to the run directory).
    pub resolved: RunConfig,
}

impl Settings {
    /// Resolve defaults ← the task's config ← config file ← flags.
    pub fn resolve(o: &Overrides) -> anyhow::Result<Settings> {
        let user = o.config.as_deref().map(Layer::read).transpose()?;
        if let (Some(u), Some(path)) = (&user, &o.config) {
            u.warn_renamed(&path.display().to_string());
        }
        // The task: --env names it, else the config file; its arguments come from the file's
        // [task] table, model paths taken relative to the file.
        let mut section = user.as_ref().and_then(|u| u.task.clone()).unwrap_or_default();
        if let Some(env) = &o.env {
            section.name = Some(env.clone());
        }
        if let Some(dir) = o.config.as_deref().and_then(Path::parent) {
            section.anchor_paths(dir);
        }
        let task = resolve_task_section(&section)?;
        let mut layers = Layer::parse(default_config_text(&task), &format!("configs/{task} (built in)"))
            .context("built-in default config")?;
        if let TaskRef::Gym(g) = &task
            && let Some(t) = g.threshold
            && get(&layers.table, "stop.target").is_none()
        {
            put(&mut layers.table, "stop.target", toml::Value::Float(t));
        }
        let flags = Layer::flags(o);
        let below = RunConfig::from_layer(&layers, "(built in)")?.to_file_table();
        if let Some(u) = &user {
            layers.overlay(u);
        }
        layers.overlay(&flags);
        let mut cfg = RunConfig::from_layer(&layers, "(merged)")?;
        cfg.task = TaskSection::of(&task);
        let settings = Self::from_run_config(task, cfg)?;
        let unread = unread(&settings.hdca, user.as_ref(), &flags, &below);
        if !unread.is_empty() {
            tracing::warn!("{} does not read {}: they have no effect", method_name(&settings.hdca), unread.join(", "));
        }
        Ok(settings)
    }

    /// Build settings from a complete config (as a run directory holds it).
    pub fn from_run_config(task: TaskRef, cfg: RunConfig) -> anyhow::Result<Settings> {
        let p = &cfg.policy;
        let arch = match p.kind {
            PolicyKind::Linear => Architecture::Linear { bias: p.bias },
            PolicyKind::Mlp if p.hidden == 0 => {
                return Err(UserError("policy.hidden must be at least 1".into()).into());
            }
            PolicyKind::Mlp => Architecture::Mlp { hidden: p.hidden },
        };
        let mut hdca = cfg.optimizer.clone();
        hdca.reexpress = match (cfg.run_keys.reexpress && p.normalize, arch) {
            (false, _) => None,
            (true, Architecture::Linear { bias: false }) => {
                return Err(UserError(
                    "hdca.reexpress needs a bias to absorb the mean's shift: set [policy] bias = true".into(),
                )
                .into());
            }
            (true, Architecture::Linear { bias: true }) => {
                Some(hdca_core::FirstLayer { rows: task.act_dim(), cols: task.obs_dim() })
            }
            (true, Architecture::Mlp { hidden }) => Some(hdca_core::FirstLayer { rows: hidden, cols: task.obs_dim() }),
        };
        let settings = Settings { task, hdca, arch, normalize: p.normalize, resolved: cfg };
        let spec = settings.policy_spec_unbounded();
        let max = hdca_core::config::limits::MAX_PARAMS;
        let n = match spec.checked_num_params() {
            Some(n) if n <= max => n,
            n => {
                let n = n.map_or("more than usize can count".to_string(), |n| n.to_string());
                return Err(UserError(format!(
                    "policy: {arch:?} on {} has {n} parameters; the limit is {max} (policy.hidden is too large)",
                    settings.task
                ))
                .into());
            }
        };
        settings.hdca.validate(n).map_err(|e| UserError(e.to_string()))?;
        Ok(settings)
    }

    /// The policy spec without action bounds (those come from the loaded model).
    fn policy_spec_unbounded(&self) -> PolicySpec {
        let (o, a) = (self.task.obs_dim(), self.task.act_dim());
        PolicySpec::new(self.arch, o, a, vec![-1.0; a], vec![1.0; a])
    }

    /// The resolved config as TOML text, every key in it ([`RunConfig::to_toml`]).
    pub fn resolved_toml(&self) -> String {
        self.resolved.to_toml(Some(&self.task))
    }
}

/// The keys a user set, in the `--config` file or by flag, to another value than the task's
/// defaults (`below`, a complete config's table), that the method of `hdca` does not read. They
/// are named in a warning, not refused: one file may serve several modes (`hdca.evaluation`).
/// The tables of another method (`[ars]` for HDCA's fixed evaluation, `[hdca]` for ES) are left
/// out: one file serves every `--algo`, as the task defaults do.
fn unread(hdca: &HdcaConfig, user: Option<&Layer>, flags: &Layer, below: &toml::Table) -> Vec<String> {
    let owner = |table: &str| match table {
        "ars" => Some(Algorithm::Ars),
        "es" => Some(Algorithm::Es),
        "gld" => Some(Algorithm::Gld),
        "cmaes" => Some(Algorithm::Cmaes),
        "hdca" | "screen" | "chain" | "geometry" => Some(Algorithm::Hdca),
        _ => None,
    };
    let family = if hdca.algorithm == Algorithm::Abca { Algorithm::Hdca } else { hdca.algorithm };
    let others = |f: &FileKey| owner(f.table()).is_some_and(|o| o != family);
    let flag = |f: &FileKey| match f.path.as_str() {
        "hdca.candidates" => "--candidates".to_string(),
        "hdca.rollouts" => "--rollouts".to_string(),
        p => p.to_string(),
    };
    let changed = |l: &Layer, f: &FileKey| get(&l.table, &f.path) != get(below, &f.path);
    let user = user.into_iter().flat_map(|u| u.paths().filter(|f| changed(u, f)).map(|f| (f, f.path.clone())));
    user.chain(flags.paths().filter(|f| changed(flags, f)).map(|f| (f, flag(f))))
        .filter(|(f, _)| !others(f) && f.core.as_deref().is_some_and(|c| !hdca.reads_path(c)))
        .map(|(_, name)| name)
        .collect()
}

/// How a warning names the method of a config.
fn method_name(c: &HdcaConfig) -> String {
    match c.algorithm {
        Algorithm::Hdca => format!("algo = \"hdca\" with hdca.evaluation = \"{}\"", c.evaluation.name()),
        a => format!("algo = \"{a}\""),
    }
}

/// A declared type as a config file writes it.
fn user_type(k: &Key) -> String {
    let base = |t: &str| match t {
        "f64" => "number".to_string(),
        "usize" | "u64" => "integer".to_string(),
        "bool" => "bool".to_string(),
        "Vec<f64>" => "list of numbers".to_string(),
        _ => "string".to_string(),
    };
    let t = k.type_name();
    match t.strip_prefix("Option<").and_then(|t| t.strip_suffix('>')) {
        Some(inner) => format!("{}, optional", base(inner)),
        None => base(&t),
    }
}

/// `hdca-farm config --explain`: every key a config file may set, as a Markdown table of its
/// type, its value and its doc's first sentence. The value is the declared default, or with a
/// task the task's own ([`Settings::resolve`] of `o`).
pub fn explain(o: Option<&Overrides>) -> anyhow::Result<String> {
    let cfg = match o {
        Some(o) => Settings::resolve(o)?.resolved,
        None => RunConfig::default(),
    };
    let table = cfg.to_file_table();
    let mut out = String::from("| key | type | value | meaning |\n|---|---|---|---|\n");
    out += "| `task` | string or table | | the task's name, or a `[task]` table with its `name` and a native task's Gymnasium constructor arguments |\n";
    for f in schema() {
        let value = get(&table, &f.path).map_or("(not set)".to_string(), |v| format!("`{v}`"));
        out +=
            &format!("| `{}` | {} | {value} | {} |\n", f.path, user_type(f.key), f.key.summary().replace('|', "\\|"));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use hdca_tasks::TaskId;

    #[test]
    fn every_default_config_resolves() {
        for task in TaskId::ALL {
            let s = Settings::resolve(&Overrides { env: Some(task.to_string()), ..Default::default() }).unwrap();
            assert_eq!(s.task.native(), Some(task));
            assert_eq!(s.hdca.termination.target, Some(task.info().threshold), "{task} target");
        }
    }

    /// The Python-only tasks' defaults (gym.toml, lunarlander.toml) and every LunarLander preset
    /// in configs/ resolve, for every method, without Python (a described task stands in for the
    /// probe).
    #[test]
    fn the_gym_defaults_and_the_lunarlander_presets_resolve() {
        let gym = |env: &str| {
            TaskRef::Gym(hdca_tasks::GymTask {
                env: env.into(),
                obs_dim: 8,
                act_dim: 2,
                act_low: vec![-1.0; 2],
                act_high: vec![1.0; 2],
                max_steps: 1000,
                threshold: Some(200.0),
            })
        };
        let configs = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs");
        for (task, presets) in [
            (gym("Pendulum-v1"), vec![]),
            (
                gym("LunarLanderContinuous-v3"),
                vec![
                    "lunarlander-ars-n32.toml",
                    "lunarlander-ars-n5000-scaled.toml",
                    "lunarlander-crn-confirm.toml",
                    "lunarlander-es-n32.toml",
                    "lunarlander-linear.toml",
                ],
            ),
        ] {
            for preset in std::iter::once(None).chain(presets.into_iter().map(Some)) {
                for algo in Algorithm::ALL {
                    let mut layers = Layer::parse(default_config_text(&task), "built in").unwrap();
                    if let Some(p) = preset {
                        let l = Layer::read(&Path::new(configs).join(p)).unwrap();
                        assert!(l.renamed.is_empty(), "{p} uses old spellings: {:?}", l.renamed);
                        layers.overlay(&l);
                    }
                    layers.overlay(&Layer::flags(&Overrides { algo: Some(algo), ..Default::default() }));
                    let cfg = RunConfig::from_layer(&layers, "merged").unwrap();
                    let s = Settings::from_run_config(task.clone(), cfg)
                        .unwrap_or_else(|e| panic!("{} {preset:?} {algo}: {e:#}", task.name()));
                    assert_eq!(s.hdca.algorithm, algo);
                }
            }
        }
    }

    /// The task defaults use today's spellings (a renamed key in them would warn every user).
    #[test]
    fn the_task_defaults_use_no_old_spelling() {
        let configs = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs");
        let mut paths: Vec<PathBuf> = std::fs::read_dir(configs).unwrap().map(|e| e.unwrap().path()).collect();
        paths.extend(std::fs::read_dir(Path::new(configs).join("paper")).unwrap().map(|e| e.unwrap().path()));
        for p in paths.iter().filter(|p| p.extension().is_some_and(|e| e == "toml")) {
            let l = Layer::read(p).unwrap();
            assert!(l.renamed.is_empty(), "{}: {:?}", p.display(), l.renamed);
        }
    }

    #[test]
    fn chain_confirm_names_the_settings_it_does_not_read() {
        let user = Layer::parse(
            "[hdca]\nevaluation = \"chain-confirm\"\nsearch-range = 0.3\nalpha = 0.2\n[geometry]\nmomentum = true\n\
             [chain]\nsteps = 4\n[screen]\nrounds = 2\nconfirm-rollouts = 6\n",
            "mine.toml",
        )
        .unwrap();
        let flags = Layer::flags(&Overrides { candidates: Some(16), seed: Some(3), ..Default::default() });
        let chained = HdcaConfig { evaluation: hdca_core::Evaluation::ChainConfirm, ..Default::default() };
        let below = RunConfig::default().to_file_table();
        assert_eq!(
            unread(&chained, Some(&user), &flags, &below),
            ["hdca.search-range", "screen.rounds", "geometry.momentum", "--candidates"]
        );
        // The task defaults alone (no file, no flag) warn about nothing.
        assert!(unread(&chained, None, &Layer::flags(&Overrides::default()), &below).is_empty());
        // Nor does a key set to the value below it (a complete file serving every method).
        let same = Layer::parse("[hdca]\nsearch-range = 0.1\n[screen]\nrounds = 2\n", "same.toml").unwrap();
        assert_eq!(unread(&chained, Some(&same), &flags, &below), ["screen.rounds", "--candidates"]);
        // Fixed evaluation reads the candidate settings, not the chain's or the rounds.
        let fixed = HdcaConfig { evaluation: hdca_core::Evaluation::Fixed, ..chained.clone() };
        assert_eq!(
            unread(&fixed, Some(&user), &flags, &below),
            ["screen.rounds", "screen.confirm-rollouts", "chain.steps"]
        );
        // ARS reads none of HDCA's tables, and they are HDCA's: no warning (one file serves
        // every --algo).
        let ars = HdcaConfig { algorithm: Algorithm::Ars, ..chained };
        assert!(unread(&ars, Some(&user), &flags, &below).is_empty());
    }

    #[test]
    fn other_modes_do_not_read_the_chain_settings() {
        let mut c = HdcaConfig { evaluation: hdca_core::Evaluation::ScreenConfirm, ..Default::default() };
        assert!(
            !c.reads_path("chain.steps") && c.reads_path("screen.rounds") && c.reads_path("geometry.gradient_memory")
        );
        c.evaluation = hdca_core::Evaluation::Fixed;
        assert!(
            !c.reads_path("chain.shrink")
                && !c.reads_path("screen.rounds")
                && !c.reads_path("geometry.gradient_memory")
        );
        c.algorithm = Algorithm::Ars;
        assert!(
            c.reads_path("ars.noise")
                && !c.reads_path("hdca.alpha")
                && !c.reads_path("alpha")
                && c.reads_path("verify.episodes")
        );
    }

    /// Every setting a method says it reads is a declared one.
    #[test]
    fn what_the_methods_read_is_declared() {
        let paths: Vec<&str> = schema().iter().filter_map(|f| f.core.as_deref()).collect();
        for algorithm in Algorithm::ALL {
            for evaluation in [
                hdca_core::Evaluation::Fixed,
                hdca_core::Evaluation::ScreenConfirm,
                hdca_core::Evaluation::ChainConfirm,
            ] {
                let c = HdcaConfig { algorithm, evaluation, ..Default::default() };
                for r in c.reads() {
                    assert!(
                        paths.iter().any(|p| *p == r || p.starts_with(&format!("{r}."))),
                        "{algorithm} {evaluation:?} reads {r}, which no key declares"
                    );
                }
            }
        }
    }

    /// Every declared optimizer key is read by some method: a key added without saying which
    /// method reads it would be named "not read" for every one.
    #[test]
    fn every_declared_key_is_read_by_some_method() {
        let evaluations =
            [hdca_core::Evaluation::Fixed, hdca_core::Evaluation::ScreenConfirm, hdca_core::Evaluation::ChainConfirm];
        let mut configs: Vec<HdcaConfig> = Algorithm::ALL
            .into_iter()
            .flat_map(|algorithm| {
                evaluations.map(|evaluation| HdcaConfig { algorithm, evaluation, ..Default::default() })
            })
            .collect();
        // The race's own keys are read once there is a race.
        let mut racing = HdcaConfig { evaluation: hdca_core::Evaluation::ChainConfirm, ..Default::default() };
        racing.race.branches = 2;
        configs.push(racing);
        for f in schema() {
            if let Some(core) = &f.core {
                assert!(
                    configs.iter().any(|c| c.reads_path(core)),
                    "no method reads `{}`: add it to a method's READS",
                    f.path
                );
            }
        }
    }

    #[test]
    fn old_spellings_are_read_as_the_new_ones() {
        let l =
            Layer::parse("[screen]\nchain-steps = 3\nrounds = 2\n[policy]\nnormalize-until = 7\n", "old.toml").unwrap();
        assert_eq!(
            l.renamed,
            [("policy.normalize-until", "hdca.normalize-until"), ("screen.chain-steps", "chain.steps")]
        );
        let c = RunConfig::from_layer(&l, "old.toml").unwrap();
        assert_eq!((c.optimizer.chain.steps, c.optimizer.screen.rounds, c.optimizer.normalize_until), (3, 2, Some(7)));
        // Both spellings in one layer: the new one wins.
        let l = Layer::parse("[screen]\nchain-steps = 3\n[chain]\nsteps = 5\n", "both.toml").unwrap();
        assert_eq!(RunConfig::from_layer(&l, "both.toml").unwrap().optimizer.chain.steps, 5);
    }

    /// A complete config reads back as itself, through config.toml and through a checkpoint's
    /// JSON, and holds every declared key (an unset optional one as a comment).
    #[test]
    fn a_complete_config_round_trips_and_holds_every_key() {
        let s = Settings::resolve(&Overrides { env: Some("Hopper".into()), ..Default::default() }).unwrap();
        let text = s.resolved.to_toml(Some(&s.task));
        let back = RunConfig::from_layer(&Layer::parse(&text, "config.toml").unwrap(), "config.toml").unwrap();
        assert_eq!(back, s.resolved);
        let json = serde_json::to_string(&s.resolved).unwrap();
        assert_eq!(serde_json::from_str::<RunConfig>(&json).unwrap(), s.resolved);
        let table: toml::Table = toml::from_str(&text).unwrap();
        for f in schema() {
            let written = get(&table, &f.path).is_some() || text.contains(&format!("# {} is not set", f.name()));
            assert!(written, "{} missing from\n{text}", f.path);
        }
    }

    #[test]
    fn non_finite_numbers_are_refused_with_their_key() {
        for (text, key) in [
            ("[hdca]\nalpha = nan\n", "hdca.alpha"),
            ("[stop]\ntarget = inf\n", "stop.target"),
            ("[geometry]\nradii = [1.0, -inf]\n", "geometry.radii[1]"),
        ] {
            let e = Layer::parse(text, "x.toml").unwrap_err().to_string();
            assert!(e.contains(&format!("`{key}` must be a finite number")), "{e}");
        }
    }

    #[test]
    fn an_endless_config_file_is_refused_after_a_bounded_read() {
        let e = Layer::read(Path::new("/dev/zero")).unwrap_err().to_string();
        assert!(e.contains("/dev/zero is larger than the limit of 1024 KiB"), "{e}");
    }

    #[test]
    fn unknown_keys_and_wrong_types_are_named_with_the_file() {
        for (text, want) in [
            ("[hdca]\ncandidate = 3\n", "unknown key `hdca.candidate`; [hdca] has search-range, candidates"),
            ("[hdcaa]\ncandidates = 3\n", "unknown table [hdcaa]"),
            ("algorithm = \"ars\"\n", "unknown key `algorithm`; the top level has task, algo, seed"),
            ("hdca = 3\n", "`hdca` must be a table"),
            ("[hdca]\ncandidates = \"many\"\n", "`hdca.candidates`: invalid type: string \"many\""),
            ("[chain]\ncarry = 1\n", "`chain.carry`: invalid type: integer"),
            ("algo = \"sgd\"\n", "`algo`: unknown variant `sgd`"),
        ] {
            let e = Layer::parse(text, "my.toml").unwrap_err().0;
            assert!(e.starts_with("config file my.toml: ") && e.contains(want), "{text:?}: {e}");
        }
    }

    #[test]
    fn flags_override_files() {
        let s = Settings::resolve(&Overrides {
            env: Some("swimmer".into()),
            seed: Some(99),
            max_iterations: Some(3),
            ..Default::default()
        })
        .unwrap();
        assert_eq!(s.hdca.seed, 99);
        assert_eq!(s.hdca.termination.max_iterations, Some(3));
    }

    /// The explanation lists every key once, with the declared default.
    #[test]
    fn explain_lists_every_key() {
        let text = explain(None).unwrap();
        for f in schema() {
            assert_eq!(text.matches(&format!("| `{}` |", f.path)).count(), 1, "{}", f.path);
        }
        assert!(
            text.contains("| `chain.generator` | string | `\"ars\"` | What moves the chain: \"ars\" (ARS V2-t steps"),
            "{text}"
        );
    }

    /// docs/formats.md's table of keys is `explain`'s (`HDCA_REGEN_VECTORS=1` rewrites it).
    #[test]
    fn the_docs_list_the_declared_keys() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../docs/formats.md");
        let doc = std::fs::read_to_string(path).unwrap();
        let (begin, end) = ("<!-- config-keys:begin -->\n", "<!-- config-keys:end -->");
        let (a, b) = (doc.find(begin).expect("begin marker") + begin.len(), doc.find(end).expect("end marker"));
        let want = explain(None).unwrap();
        if std::env::var_os("HDCA_REGEN_VECTORS").is_some() {
            std::fs::write(path, format!("{}{want}{}", &doc[..a], &doc[b..])).unwrap();
        } else {
            assert!(
                doc[a..b] == want,
                "docs/formats.md's key table is stale: run HDCA_REGEN_VECTORS=1 cargo test -p hdca-run"
            );
        }
    }
}
