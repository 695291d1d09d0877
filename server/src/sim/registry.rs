//! Environments by name and version. An [`EnvSpec`] is data: the rest of the system (the
//! confidence scorer, the learners, the API) reads sizes, slice names, the horizon and the
//! confidence features from it and never names a task itself.
use std::ops::Range;
use std::path::Path;
use std::sync::Arc;

use mujoco_rs::prelude::*;
use serde::{Deserialize, Serialize};

use super::env::{Env, EnvConfig, Task};
use super::lift::LiftTask;
use super::scene::{self, LiftSceneConfig, WorkcellConfig};
use super::stack::StackTask;
use crate::error::{Error, Result};

/// A named part of the observation vector.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ObservationSlice {
    pub name: String,
    pub start: usize,
    pub len: usize,
}

/// What an environment is, as data.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvSpec {
    /// Name and version, e.g. `iiwa-lift-v1`.
    pub id: String,
    /// Length of the observation.
    pub observation_size: usize,
    /// Its named slices, in order, covering it exactly.
    pub observation_slices: Vec<ObservationSlice>,
    /// Length of the action; each number in [-1, 1].
    pub action_size: usize,
    /// What each action number does.
    pub action_meaning: Vec<String>,
    /// Actions per episode (evaluation and collection).
    pub horizon: usize,
    /// Actions per second.
    pub control_hz: f64,
    /// Slice holding the end-effector position p for the confidence angle.
    pub confidence_eef: String,
    /// Slice holding the target position o for the confidence angle.
    pub confidence_target: String,
    /// What success means, in words.
    pub success: String,
}

impl EnvSpec {
    /// The index range of a named slice.
    pub fn slice(&self, name: &str) -> Option<Range<usize>> {
        self.observation_slices.iter().find(|s| s.name == name).map(|s| s.start..s.start + s.len)
    }
}

/// Every environment this build knows.
pub const ENV_IDS: [&str; 2] = ["iiwa-lift-v1", "iiwa-stack-v1"];

const ACTION_MEANING: [&str; super::ACTION_SIZE] = [
    "dx: end-effector x step, +-0.05 m",
    "dy: end-effector y step, +-0.05 m",
    "dz: end-effector z step, +-0.05 m",
    "droll: rotation about world x, +-0.5 rad",
    "dpitch: rotation about world y, +-0.5 rad",
    "dyaw: rotation about world z, +-0.5 rad",
    "grip: > 0 closes, < 0 opens the gripper",
];

const PROPRIO: [(&str, usize); 7] = [
    ("joint_pos_cos", 7),
    ("joint_pos_sin", 7),
    ("joint_vel", 7),
    ("eef_pos", 3),
    ("eef_quat", 4),
    ("gripper_qpos", 6),
    ("gripper_qvel", 6),
];

fn slices(parts: &[(&str, usize)]) -> Vec<ObservationSlice> {
    let mut start = 0;
    parts
        .iter()
        .chain(PROPRIO.iter())
        .map(|&(name, len)| {
            let s = ObservationSlice { name: name.to_owned(), start, len };
            start += len;
            s
        })
        .collect()
}

/// The spec of environment `id`.
pub fn spec(id: &str) -> Result<EnvSpec> {
    let (object_parts, target, success): (&[(&str, usize)], &str, &str) = match id {
        "iiwa-lift-v1" => (
            &[("cube_pos", 3), ("cube_quat", 4), ("gripper_to_cube_pos", 3)],
            "cube_pos",
            "the cube's centre more than 4 cm above the table top",
        ),
        "iiwa-stack-v1" => (
            &[
                ("cubeA_pos", 3),
                ("cubeA_quat", 4),
                ("cubeB_pos", 3),
                ("cubeB_quat", 4),
                ("gripper_to_cubeA", 3),
                ("gripper_to_cubeB", 3),
                ("cubeA_to_cubeB", 3),
            ],
            "cubeA_pos",
            "cube A lifted, resting on cube B and released",
        ),
        other => {
            return Err(Error::invalid(
                "env",
                format!(
                    "unknown env {}; known: {}",
                    crate::error::quote(other),
                    ENV_IDS.join(", ")
                ),
            ));
        }
    };
    let observation_slices = slices(object_parts);
    let defaults = EnvConfig::default();
    Ok(EnvSpec {
        id: id.to_owned(),
        observation_size: observation_slices.iter().map(|s| s.len).sum(),
        observation_slices,
        action_size: ACTION_MEANING.len(),
        action_meaning: ACTION_MEANING.iter().map(|s| (*s).to_owned()).collect(),
        horizon: defaults.horizon,
        control_hz: defaults.control_hz,
        confidence_eef: "eef_pos".to_owned(),
        confidence_target: target.to_owned(),
        success: success.to_owned(),
    })
}

/// One compiled scene of an environment, shared by as many [`Env`]s as there are threads.
#[derive(Clone)]
pub struct CompiledEnv {
    pub spec: EnvSpec,
    pub model: Arc<MjModel>,
    /// The scene's MJCF, portable (robosuite-relative asset paths), for datasets to carry.
    pub model_xml: String,
}

impl CompiledEnv {
    /// Composes and compiles the scene of `id` from the installed assets. `scene_seed`
    /// draws what robosuite draws once per environment instance (Lift's cube size).
    pub fn build(id: &str, scene_seed: u64, assets: &Path) -> Result<Self> {
        let spec = spec(id)?;
        let composed = match id {
            "iiwa-lift-v1" => scene::compose_lift(assets, &LiftSceneConfig::sampled(scene_seed))?,
            _ => scene::compose_stack(assets, &WorkcellConfig::default())?,
        };
        Ok(Self { spec, model: Arc::new(composed.model), model_xml: composed.model_xml })
    }

    /// A scene recorded in a dataset, run as environment `id` (for replaying data in the
    /// exact scene they were recorded in).
    pub fn recorded(id: &str, model_xml: &str, assets: &Path) -> Result<Self> {
        Ok(Self {
            spec: spec(id)?,
            model: Arc::new(scene::load_recorded(model_xml, assets)?),
            model_xml: model_xml.to_owned(),
        })
    }

    fn task(&self) -> Result<Box<dyn Task>> {
        Ok(match self.spec.id.as_str() {
            "iiwa-stack-v1" => Box::new(StackTask::new(&self.model)?),
            _ => Box::new(LiftTask::new(&self.model)?),
        })
    }

    /// A new environment over this compiled model (`config.horizon` may differ from the
    /// spec's, e.g. 200 for training as in the paper's runs).
    pub fn instance(&self, config: EnvConfig) -> Result<Env> {
        let env = Env::new(self.model.clone(), self.task()?, config)?;
        debug_assert_eq!(env.task.observation_size(), self.spec.observation_size);
        Ok(env)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slices_cover_the_observation_in_order_and_name_the_confidence_features() {
        for id in ENV_IDS {
            let s = spec(id).unwrap();
            let mut next = 0;
            for slice in &s.observation_slices {
                assert_eq!(slice.start, next, "{id}: {slice:?}");
                next += slice.len;
            }
            assert_eq!(next, s.observation_size);
            assert_eq!(s.slice(&s.confidence_eef).unwrap().len(), 3);
            assert_eq!(s.slice(&s.confidence_target).unwrap().len(), 3);
        }
        assert_eq!(spec("iiwa-lift-v1").unwrap().observation_size, 50);
        assert_eq!(spec("iiwa-lift-v1").unwrap().slice("eef_pos"), Some(31..34));
        assert_eq!(spec("iiwa-stack-v1").unwrap().observation_size, 63);
        assert_eq!(spec("iiwa-stack-v1").unwrap().slice("eef_pos"), Some(44..47));
    }

    #[test]
    fn an_unknown_env_is_refused_naming_the_field_and_the_known_ones() {
        let err = spec("iiwa-lift-v9").unwrap_err().to_string();
        assert!(err.starts_with("env: unknown env \"iiwa-lift-v9\""), "{err}");
        assert!(err.contains("iiwa-stack-v1"), "{err}");
    }
}
