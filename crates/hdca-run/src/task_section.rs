//! The config's `task`: a task's name, or a `[task]` table with its name and the Gymnasium v5
//! constructor arguments of a native task, resolved into a [`TaskRef`].

use std::collections::BTreeMap;
use std::path::Path;

use hdca_tasks::{TaskArg, TaskId, TaskOptions, TaskRef};
use serde::{Deserialize, Serialize};

use crate::UserError;

/// Resolve a task name (a `gym:` one is described by the provisioned Python), as a user error.
pub fn resolve_task(name: &str) -> Result<TaskRef, UserError> {
    TaskRef::resolve(name).map_err(|e| UserError(e.to_string()))
}

/// Resolve a config's `task` (its name and, for a native task, its arguments), as a user error:
/// an unknown key or a bad value names it, a model file that does not fit names the file and
/// the mismatch.
pub fn resolve_task_section(section: &TaskSection) -> anyhow::Result<TaskRef> {
    let name = section
        .name
        .as_deref()
        .ok_or_else(|| UserError("no task given: pass --env TASK or set `task` in the config file".into()))?;
    let user = |e: hdca_tasks::TaskError| UserError(e.to_string());
    if name.trim().starts_with("gym:") {
        if let Some(key) = section.args.keys().next() {
            return Err(UserError(format!(
                "[task] `{key}`: constructor arguments are read for the native tasks ({}) only, not for {name}",
                TaskId::names().join(", ")
            ))
            .into());
        }
        return Ok(resolve_task(name)?);
    }
    let id: TaskId = name.parse().map_err(user)?;
    let options = TaskOptions::from_args(id, section.args.iter().map(|(k, v)| (k.as_str(), v))).map_err(user)?;
    let own_model = options.xml_file() != id.info().model_file;
    TaskRef::native_with(options).map_err(|e| match e {
        // A provisioned model that is missing or refused is the installation's problem.
        hdca_tasks::TaskError::MissingModel(_) | hdca_tasks::TaskError::Load { .. } if !own_model => e.into(),
        e => user(e).into(),
    })
}

/// `task`: the task's name (`task = "Ant"`), or a `[task]` table with its `name` and the
/// Gymnasium v5 constructor arguments of a native task under Gymnasium's own names:
///
/// ```toml
/// [task]
/// name = "Ant"
/// xml_file = "models/my_ant.xml"   # relative to the config file; a bare name is a provisioned model
/// ctrl_cost_weight = 0.1
/// healthy_z_range = [0.3, "inf"]   # an infinite end as "inf" / "-inf" (or TOML's inf)
/// ```
///
/// A resolved config writes the name alone while every argument has Gymnasium's default (so
/// run directories of default tasks look as they always did), else the table with the
/// arguments that differ.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TaskSection {
    /// The task's name ("Ant", "gym:LunarLanderContinuous-v3").
    pub name: Option<String>,
    /// Constructor arguments by Gymnasium keyword.
    pub args: BTreeMap<String, TaskArg>,
}

impl TaskSection {
    /// Just a name.
    pub fn named(name: impl Into<String>) -> Self {
        Self { name: Some(name.into()), args: BTreeMap::new() }
    }

    /// A resolved task as a config writes it: its name and the arguments that differ from
    /// Gymnasium's defaults.
    pub fn of(task: &TaskRef) -> Self {
        let args = match task.native_task() {
            Some(t) => t.options.changed().map(|(k, v)| (k.to_string(), v.to_arg())).collect(),
            None => BTreeMap::new(),
        };
        Self { name: Some(task.name()), args }
    }

    /// Make a model path in `xml_file` relative to `dir` (the config file's folder) absolute;
    /// a bare file name stays a provisioned model's name.
    pub(crate) fn anchor_paths(&mut self, dir: &Path) {
        if let Some(TaskArg::Str(f)) = self.args.get_mut("xml_file") {
            let p = Path::new(f.as_str());
            if !hdca_tasks::is_model_name(f) && p.is_relative() {
                let abs = std::path::absolute(dir.join(p)).unwrap_or_else(|_| dir.join(p));
                *f = abs.display().to_string();
            }
        }
    }
}

impl Serialize for TaskSection {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeMap;
        match (&self.name, self.args.is_empty()) {
            (Some(n), true) => s.serialize_str(n),
            _ => {
                let mut m = s.serialize_map(Some(self.args.len() + 1))?;
                if let Some(n) = &self.name {
                    m.serialize_entry("name", n)?;
                }
                for (k, v) in &self.args {
                    m.serialize_entry(k, v)?;
                }
                m.end()
            }
        }
    }
}

impl<'de> Deserialize<'de> for TaskSection {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> serde::de::Visitor<'de> for V {
            type Value = TaskSection;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a task name, or a [task] table with `name` and the task's constructor arguments")
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<TaskSection, E> {
                Ok(TaskSection::named(v))
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(self, mut map: A) -> Result<TaskSection, A::Error> {
                let mut out = TaskSection::default();
                while let Some(key) = map.next_key::<String>()? {
                    if key == "name" {
                        out.name = Some(map.next_value()?);
                    } else {
                        let v: TaskArg = map.next_value()?;
                        out.args.insert(key, v);
                    }
                }
                Ok(out)
            }
        }
        d.deserialize_any(V)
    }
}
