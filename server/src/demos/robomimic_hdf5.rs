//! robomimic's HDF5 layout of demonstrations: `data/demo_N/` holds `actions`, `rewards`,
//! `dones`, `states` (MuJoCo) and the observation split by key into the groups `obs/` and
//! `next_obs/` (`robot0_eef_pos`, `object`, ...). The env spec's slice names say how the keys
//! join into one observation: a slice is read from the key of its name (or `robot0_` and its
//! name); slices no key names, taken together, from `object` (robosuite's object state).
use std::path::Path;

use hdf5_pure::File;

use super::robosuite_hdf5::{RecordedDemo, RecordedFile};
use crate::error::{Error, Result};
use crate::sim::registry::EnvSpec;

fn bad(what: impl std::fmt::Display) -> Error {
    Error::invalid("chunk", what.to_string())
}

/// Whether `path` is in robomimic's layout (its first demo has an `obs` group).
pub fn is_robomimic(path: &Path) -> bool {
    let Ok(file) = File::open(path) else { return false };
    let Ok(data) = file.root().group("data") else { return false };
    let Ok(groups) = data.groups() else { return false };
    groups.iter().find(|g| g.starts_with("demo_")).is_some_and(|demo| data.group(&format!("{demo}/obs")).is_ok())
}

/// Which keys make the observation of `spec`, in order, with their widths.
fn layout(keys: &[(String, usize)], spec: &EnvSpec, demo: &str) -> Result<Vec<(String, usize)>> {
    let width = |k: &str| keys.iter().find(|(n, _)| n == k).map(|(_, w)| *w);
    let mut out = Vec::new();
    let mut missing: Vec<&str> = Vec::new();
    let mut missing_len = 0;
    let flush = |missing: &mut Vec<&str>, missing_len: &mut usize, out: &mut Vec<(String, usize)>| -> Result<()> {
        if missing.is_empty() {
            return Ok(());
        }
        match width("object") {
            Some(w) if w == *missing_len => out.push(("object".to_owned(), w)),
            found => {
                return Err(bad(format!(
                    "{demo}: obs has no key for {} (looked for each name, robot0_ and the name, and `object` of {missing_len} numbers; {})",
                    missing.join(", "),
                    found.map_or("there is no `object`".to_owned(), |w| format!("`object` has {w}"))
                )))
            }
        }
        missing.clear();
        *missing_len = 0;
        Ok(())
    };
    for slice in &spec.observation_slices {
        let key = [slice.name.clone(), format!("robot0_{}", slice.name)].into_iter().find(|k| width(k).is_some());
        match key {
            Some(k) => {
                flush(&mut missing, &mut missing_len, &mut out)?;
                let w = width(&k).expect("found");
                if w != slice.len {
                    return Err(Error::FailedPrecondition(format!("dataset and env disagree: {demo}: obs/{k} has {w} numbers, {} slice {} has {}", spec.id, slice.name, slice.len)));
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
pub fn read(path: &Path, spec: &EnvSpec) -> Result<RecordedFile> {
    let file = File::open(path).map_err(|e| bad(format!("not a readable HDF5 file ({e})")))?;
    let data = file.root().group("data").map_err(|_| bad("no group `data`"))?;
    let env_args = data
        .attrs()
        .ok()
        .and_then(|a| a.get("env_args").and_then(|v| v.as_str().map(str::to_owned)))
        .and_then(|s| serde_json::from_str(&s).ok())
        .unwrap_or(serde_json::Value::Null);
    let mut names: Vec<String> = data.groups().map_err(bad)?.into_iter().filter(|n| n.starts_with("demo_")).collect();
    names.sort_by_key(|n| (n.trim_start_matches("demo_").parse::<u64>().unwrap_or(u64::MAX), n.clone()));
    let mut demos = Vec::with_capacity(names.len());
    for name in names {
        let read = |p: &str| -> Result<(Vec<f64>, usize, usize)> {
            let ds = file.dataset(&format!("data/{name}/{p}")).map_err(|_| bad(format!("{name} has no `{p}`")))?;
            let shape = ds.shape().map_err(bad)?;
            let values = ds.read_f64().map_err(|e| bad(format!("{name}/{p}: {e}")))?;
            Ok((values, *shape.first().unwrap_or(&0) as usize, shape.get(1).copied().unwrap_or(1) as usize))
        };
        let (actions, t, a) = read("actions")?;
        if a != spec.action_size {
            return Err(Error::FailedPrecondition(format!("dataset and env disagree: {name}/actions has {a} columns, {} actions have {}", spec.id, spec.action_size)));
        }
        let mut keys = Vec::new();
        for key in data.group(&format!("{name}/obs")).map_err(bad)?.datasets().map_err(bad)? {
            let ds = file.dataset(&format!("data/{name}/obs/{key}")).map_err(bad)?;
            keys.push((key, ds.shape().map_err(bad)?.get(1).copied().unwrap_or(1) as usize));
        }
        let parts = layout(&keys, spec, &name)?;
        let join = |group: &str| -> Result<Vec<f64>> {
            let columns: Vec<(Vec<f64>, usize)> = parts
                .iter()
                .map(|(k, w)| {
                    let (v, rows, _) = read(&format!("{group}/{k}"))?;
                    if rows != t {
                        return Err(bad(format!("{name}/{group}/{k} has {rows} rows for {t} actions")));
                    }
                    Ok((v, *w))
                })
                .collect::<Result<_>>()?;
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
        let rewards = read("rewards").map(|r| r.0).unwrap_or_default();
        let labels = read("labels").ok().map(|(v, _, _)| v.into_iter().map(|x| x != 0.0).collect::<Vec<bool>>());
        if labels.as_ref().is_some_and(|l| l.len() != t) {
            return Err(bad(format!("{name}: labels disagree with the {t} actions in length")));
        }
        demos.push(RecordedDemo {
            name,
            actions: actions.chunks_exact(7).map(|c| std::array::from_fn(|i| c[i])).collect(),
            states,
            next_states,
            state_dim: spec.observation_size,
            rewards,
            model_file: None,
            labels,
        });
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
        let expected: Vec<f64> = (0..t).flat_map(|r| (0..50).map(move |c| (1000 * r + c) as f64)).collect();
        for group in ["obs", "next_obs"] {
            let mut g = demo.create_group(group);
            let mut keys: Vec<(String, usize, usize)> = vec![("object".into(), 0, 10)];
            for s in spec.observation_slices.iter().filter(|s| s.start >= 10) {
                keys.push((format!("robot0_{}", s.name), s.start, s.len));
            }
            keys.push(("robot0_eef_vel_lin".into(), 99, 3));
            keys.reverse();
            for (k, start, len) in keys {
                let values: Vec<f64> = (0..t).flat_map(|r| (0..len).map(move |c| (1000 * r + start + c) as f64)).collect();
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
        let file = read(&path, &spec).unwrap();
        let d = &file.demos[0];
        assert_eq!((d.len(), d.state_dim), (4, 50));
        assert_eq!(d.states, expected);
        assert_eq!(d.next_states, expected);
        // Stack needs keys this file lacks; the error names them.
        let stack = crate::sim::registry::spec("iiwa-stack-v1").unwrap();
        let e = read(&path, &stack).unwrap_err().to_string();
        assert!(e.contains("cubeA_pos"), "{e}");
    }
}
