//! robosuite's HDF5 layout of recorded demonstrations, as its collection tools write it:
//! group `data` with attributes `env` and `env_args` (JSON), and one group `demo_N` per
//! demonstration holding `actions` (T x 7), `states` and `next_states` (T x D), `rewards`
//! (T) and the attribute `model_file` (the scene MJCF). D is 50 for the gym observation
//! (`.obs.hdf5`) and 40 for the flattened MuJoCo state (`.sim.hdf5`).
use std::path::Path;

use hdf5_pure::{AttrValue, FileBuilder};

use super::Trajectory;
use super::dataset::Limits;
use super::hdf5::{self, Rows, Shape, Width};

use crate::error::{Error, Result};

/// A whole file.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedFile {
    /// robosuite environment name, e.g. `Lift`.
    pub env: String,
    /// The recording's environment arguments (robots, controller configuration, ...).
    pub env_args: serde_json::Value,
    /// In the file's natural order: demo_1, demo_2, ..., demo_10.
    pub demos: Vec<Trajectory>,
}

fn string_attr(value: &AttrValue) -> Option<String> {
    value
        .as_str()
        .map(str::to_owned)
        .or_else(|| value.as_strings().and_then(|s| s.first().cloned()))
}

/// Reads a robosuite HDF5 file within the default [`Limits`] (for local files: the CLI).
pub fn read(path: &Path) -> Result<RecordedFile> {
    read_with(path, &Limits::default(), None, &|| false).map_err(|e| match e {
        Error::InvalidArgument { field, reason } => {
            Error::InvalidArgument { field, reason: format!("{}: {reason}", path.display()) }
        }
        other => other,
    })
}

/// Reads a robosuite HDF5 file a stranger sent: every array's shape is checked against
/// `limits` before it is read (see [`hdf5`]); with `state_dim`, states must have exactly
/// that many numbers. `stop` is asked before each demo; when it says so the read ends with
/// CANCELLED. Errors name the key (`data/demo_3/states`) and not the file's path.
pub fn read_with(
    path: &Path,
    limits: &Limits,
    state_dim: Option<usize>,
    stop: &dyn Fn() -> bool,
) -> Result<RecordedFile> {
    let file = hdf5::open(path)?;
    let (data, groups) = hdf5::demos(&file)?;
    let attrs = hdf5::attrs(&data, "data")?;
    let env = attrs.get("env").and_then(string_attr).unwrap_or_default();
    let env_args = attrs
        .get("env_args")
        .or_else(|| attrs.get("env_info"))
        .and_then(string_attr)
        .map(|s| {
            serde_json::from_str(&s)
                .map_err(|e| hdf5::invalid(format!("data: env_args is not JSON ({e})")))
        })
        .transpose()?
        .unwrap_or(serde_json::Value::Null);
    let mut tally = hdf5::Tally::new(limits, stop, groups.len())?;
    let width = state_dim.map_or(Width::AtMost(hdf5::MAX_WIDTH), Width::Exactly);
    let mut demos = Vec::with_capacity(groups.len());
    for (name, group) in groups {
        let key = |field: &str| format!("data/{name}/{field}");
        let (actions, t) = tally.actions(&group, &key("actions"), crate::sim::ACTION_SIZE)?;
        let rows = Rows::Exactly(t);
        let (states, _, state_dim) =
            hdf5::read(&group, "states", &key("states"), Shape { rows, width, vector: false })?;
        let (next_states, _, _) = hdf5::read(
            &group,
            "next_states",
            &key("next_states"),
            Shape { rows, width: Width::Exactly(state_dim), vector: false },
        )?;
        let vector = Shape { rows, width: Width::Exactly(1), vector: true };
        let rewards =
            hdf5::read_optional(&group, "rewards", &key("rewards"), vector)?.unwrap_or_default();
        let labels = hdf5::read_optional(&group, "labels", &key("labels"), vector)?
            .map(|v| v.into_iter().map(|x| x != 0.0).collect());
        let model_file = hdf5::optional_attrs(&group, &format!("data/{name}"))?
            .get("model_file")
            .and_then(string_attr);
        let actions = actions
            .chunks_exact(crate::sim::ACTION_SIZE)
            .map(|c| std::array::from_fn(|i| c[i]))
            .collect();
        let demo =
            Trajectory::from_transitions("file", name, &states, &next_states, state_dim, actions)?;
        demos.push(demo.with_rewards(rewards).with_labels(labels).with_model_file(model_file));
    }
    Ok(RecordedFile { env, env_args, demos })
}

/// Writes `file` in robosuite's layout (`dones` as 0/1 bytes, `labels` where present).
/// The file appears complete or not at all: it is written beside `path` and renamed.
pub fn write(path: &Path, file: &RecordedFile) -> Result<()> {
    let mut builder = FileBuilder::new();
    let mut data = builder.create_group("data");
    data.set_attr("env", AttrValue::String(file.env.clone()));
    data.set_attr("env_args", AttrValue::String(file.env_args.to_string()));
    data.set_attr("repository_version", AttrValue::String(format!("ciql {}", crate::VERSION)));
    let mut total = 0u64;
    for demo in &file.demos {
        let t = demo.len() as u64;
        total += t;
        let d = demo.state_dim() as u64;
        let mut group = data.create_group(&demo.name);
        let actions: Vec<f64> = demo.actions().iter().flatten().copied().collect();
        group
            .create_dataset("actions")
            .with_f64_data(&actions)
            .with_shape(&[t, crate::sim::ACTION_SIZE as u64]);
        group.create_dataset("states").with_f64_data(demo.states()).with_shape(&[t, d]);
        group.create_dataset("next_states").with_f64_data(demo.next_states()).with_shape(&[t, d]);
        group.create_dataset("rewards").with_f64_data(&demo.rewards);
        let mut dones = vec![0u8; demo.len()];
        if let Some(last) = dones.last_mut() {
            *last = 1;
        }
        group.create_dataset("dones").with_u8_data(&dones);
        if let Some(labels) = &demo.labels {
            let labels: Vec<u8> = labels.iter().map(|&l| u8::from(l)).collect();
            group.create_dataset("labels").with_u8_data(&labels);
        }
        if let Some(model) = &demo.model_file {
            group.set_attr("model_file", AttrValue::String(model.clone()));
        }
        group.set_attr("num_samples", AttrValue::I64(t as i64));
        data.add_group(group.finish());
    }
    data.set_attr("total", AttrValue::I64(total as i64));
    builder.add_group(data.finish());
    let bytes = builder
        .finish()
        .map_err(|e| Error::Internal(anyhow::anyhow!("encoding {}: {e}", path.display())))?;
    let tmp = path.with_extension("hdf5.partial");
    std::fs::write(&tmp, bytes)
        .map_err(|e| Error::Internal(anyhow::anyhow!("writing {}: {e}", tmp.display())))?;
    std::fs::rename(&tmp, path)
        .map_err(|e| Error::Internal(anyhow::anyhow!("renaming {}: {e}", tmp.display())))?;
    Ok(())
}
