//! robomimic's HDF5 layout of demonstrations: `data/demo_N/` holds `actions`, `rewards`,
//! `dones`, `states` (MuJoCo) and the observation split by key into the groups `obs/` and
//! `next_obs/` (`robot0_eef_pos`, `object`, ...). The env spec's slice names say how the keys
//! join into one observation: a slice is read from the key of its name (or `robot0_` and its
//! name); slices no key names, taken together, from `object` (robosuite's object state).
use std::path::Path;

use super::Trajectory;
use super::dataset::Limits;
use super::hdf5::{self, Rows, Shape, Width};
use super::robosuite_hdf5::RecordedFile;
use crate::error::{Error, Result};
use crate::sim::registry::EnvSpec;

fn bad(what: impl std::fmt::Display) -> Error {
    hdf5::invalid(what.to_string())
}

/// Whether `path` is in robomimic's layout (its first demo has an `obs` group).
pub fn is_robomimic(path: &Path) -> bool {
    let Ok(file) = hdf5::open(path) else { return false };
    let Ok((_, demos)) = hdf5::demos(&file) else { return false };
    demos.first().is_some_and(|(_, demo)| demo.group("obs").is_ok())
}

/// Which keys make the observation of `spec`, in order, with their widths.
fn layout(keys: &[(String, usize)], spec: &EnvSpec, demo: &str) -> Result<Vec<(String, usize)>> {
    let width = |k: &str| keys.iter().find(|(n, _)| n == k).map(|(_, w)| *w);
    let mut out = Vec::new();
    let mut missing: Vec<&str> = Vec::new();
    let mut missing_len = 0;
    let flush = |missing: &mut Vec<&str>,
                 missing_len: &mut usize,
                 out: &mut Vec<(String, usize)>|
     -> Result<()> {
        if missing.is_empty() {
            return Ok(());
        }
        match width("object") {
            Some(w) if w == *missing_len => out.push(("object".to_owned(), w)),
            found => {
                return Err(bad(format!(
                    "{demo}: obs has no key for {} (looked for each name, robot0_ and the name, and `object` of {missing_len} numbers; {})",
                    missing.join(", "),
                    found
                        .map_or("there is no `object`".to_owned(), |w| format!("`object` has {w}"))
                )));
            }
        }
        missing.clear();
        *missing_len = 0;
        Ok(())
    };
    for slice in &spec.observation_slices {
        let key = [slice.name.clone(), format!("robot0_{}", slice.name)]
            .into_iter()
            .find(|k| width(k).is_some());
        match key {
            Some(k) => {
                flush(&mut missing, &mut missing_len, &mut out)?;
                let w = width(&k).expect("found");
                if w != slice.len {
                    return Err(Error::FailedPrecondition(format!(
                        "dataset and env disagree: {demo}: obs/{k} has {w} numbers, {} slice {} has {}",
                        spec.id, slice.name, slice.len
                    )));
                }
                out.push((k, w));
            }
            None => {
                missing.push(&slice.name);
                missing_len += slice.len;
            }
        }
    }
    flush(&mut missing, &mut missing_len, &mut out)?;
    Ok(out)
}

/// Reads a robomimic file, joining each demo's observation keys into `spec`'s observation.
/// Every array's shape is checked against `limits` before it is read (see [`hdf5`]);
/// `next_obs` must have the keys and widths of `obs`. `stop` is asked before each demo.
/// Errors name the key (`data/demo_3/next_obs/object`).
pub fn read(
    path: &Path,
    spec: &EnvSpec,
    limits: &Limits,
    stop: &dyn Fn() -> bool,
) -> Result<RecordedFile> {
    let file = hdf5::open(path)?;
    let (data, groups) = hdf5::demos(&file)?;
    let env_args = hdf5::optional_attrs(&data, "data")?
        .get("env_args")
        .and_then(|v| v.as_str().map(str::to_owned))
        .and_then(|s| serde_json::from_str(&s).ok())
        .unwrap_or(serde_json::Value::Null);
    let mut tally = hdf5::Tally::new(limits, stop, groups.len())?;
    let mut demos = Vec::with_capacity(groups.len());
    for (name, group) in groups {
        let key = |field: &str| format!("data/{name}/{field}");
        let (actions, t) =
            tally.actions(&group, &key("actions"), spec.action_size).map_err(|e| match e {
                Error::InvalidArgument { reason, .. } if reason.contains("numbers per row") => {
                    Error::FailedPrecondition(format!(
                        "dataset and env disagree: {reason} ({} actions have {})",
                        spec.id, spec.action_size
                    ))
                }
                other => other,
            })?;
        let rows = Rows::Exactly(t);
        let obs = group.group("obs").map_err(|_| bad(format!("{} is missing", key("obs"))))?;
        let mut keys = Vec::new();
        for k in obs.datasets().map_err(|e| bad(format!("{}: unreadable ({e})", key("obs"))))? {
            let ds = obs
                .dataset(&k)
                .map_err(|e| bad(format!("{}: unreadable ({e})", key(&format!("obs/{k}")))))?;
            let (_, width) = hdf5::check(
                &ds,
                &key(&format!("obs/{k}")),
                Shape { rows, width: Width::AtMost(hdf5::MAX_WIDTH), vector: true },
            )?;
            keys.push((k, width));
        }
        let parts = layout(&keys, spec, &name)?;
        let join = |which: &str| -> Result<Vec<f64>> {
            let g = group.group(which).map_err(|_| bad(format!("{} is missing", key(which))))?;
            let mut columns = Vec::with_capacity(parts.len());
            for (k, w) in &parts {
                // The width obs has: next_obs must agree with it, key by key.
                let (v, _, _) = hdf5::read(
                    &g,
                    k,
                    &key(&format!("{which}/{k}")),
                    Shape { rows, width: Width::Exactly(*w), vector: true },
                )?;
                columns.push((v, *w));
            }
            let mut out = Vec::with_capacity(t * spec.observation_size);
            for row in 0..t {
                for (v, w) in &columns {
                    out.extend_from_slice(&v[row * w..(row + 1) * w]);
                }
            }
            Ok(out)
        };
        let states = join("obs")?;
        let next_states = join("next_obs")?;
        let vector = Shape { rows, width: Width::Exactly(1), vector: true };
        let rewards =
            hdf5::read_optional(&group, "rewards", &key("rewards"), vector)?.unwrap_or_default();
        let labels = hdf5::read_optional(&group, "labels", &key("labels"), vector)?
            .map(|v| v.into_iter().map(|x| x != 0.0).collect::<Vec<bool>>());
        let actions =
            actions.chunks_exact(spec.action_size).map(|c| std::array::from_fn(|i| c[i])).collect();
        let n = spec.observation_size;
        let demo = Trajectory::from_transitions("file", name, &states, &next_states, n, actions)?;
        demos.push(demo.with_rewards(rewards).with_labels(labels));
    }
    Ok(RecordedFile { env: String::new(), env_args, demos })
}

#[cfg(test)]
mod tests {
    use super::*;
    use hdf5_pure::FileBuilder;

    /// A robomimic-layout Lift file: `object` plus robot0_ keys, in a scrambled key order.
    fn write(path: &Path, t: usize) -> Vec<f64> {
        let spec = crate::sim::registry::spec("iiwa-lift-v1").unwrap();
        let mut builder = FileBuilder::new();
        let mut data = builder.create_group("data");
        let mut demo = data.create_group("demo_1");
        let actions = vec![0.25; t * 7];
        demo.create_dataset("actions").with_f64_data(&actions).with_shape(&[t as u64, 7]);
        demo.create_dataset("rewards").with_f64_data(&vec![0.0; t]);
        // Observation value = 1000 * row + column, so the joined order can be checked.
        let expected: Vec<f64> =
            (0..=t).flat_map(|r| (0..50).map(move |c| (1000 * r + c) as f64)).collect();
        // next_obs row r is obs row r + 1.
        for (group, shift) in [("obs", 0), ("next_obs", 1)] {
            let mut g = demo.create_group(group);
            let mut keys: Vec<(String, usize, usize)> = vec![("object".into(), 0, 10)];
            for s in spec.observation_slices.iter().filter(|s| s.start >= 10) {
                keys.push((format!("robot0_{}", s.name), s.start, s.len));
            }
            keys.push(("robot0_eef_vel_lin".into(), 99, 3));
            keys.reverse();
            for (k, start, len) in keys {
                let values: Vec<f64> = (shift..t + shift)
                    .flat_map(|r| (0..len).map(move |c| (1000 * r + start + c) as f64))
                    .collect();
                g.create_dataset(&k).with_f64_data(&values).with_shape(&[t as u64, len as u64]);
            }
            demo.add_group(g.finish());
        }
        data.add_group(demo.finish());
        builder.add_group(data.finish());
        std::fs::write(path, builder.finish().unwrap()).unwrap();
        expected
    }

    #[test]
    fn keys_join_into_the_env_observation() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("robomimic.hdf5");
        let expected = write(&path, 4);
        assert!(is_robomimic(&path));
        let spec = crate::sim::registry::spec("iiwa-lift-v1").unwrap();
        let file = read(&path, &spec, &Limits::default(), &|| false).unwrap();
        let d = &file.demos[0];
        assert_eq!((d.len(), d.state_dim()), (4, 50));
        assert_eq!(d.observations(), expected);
        // Stack needs keys this file lacks; the error names them.
        let stack = crate::sim::registry::spec("iiwa-stack-v1").unwrap();
        let e = read(&path, &stack, &Limits::default(), &|| false).unwrap_err().to_string();
        assert!(e.contains("cubeA_pos"), "{e}");
    }
}
