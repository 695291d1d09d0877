//! Environments by name and version. An [`EnvSpec`] is data: the rest of the system (the
//! confidence scorer, the learners, the API) reads sizes, slice names, the horizon and the
//! confidence features from it and never names a task itself. It also says, for a user who
//! drives a policy from their own loop, what every number means: each observation slice's
//! frame and unit and robosuite key, each action number's scale, and the conventions of the
//! robosuite version the environment follows ([`markdown`] renders it for the README).
use std::fmt::Write as _;
use std::ops::Range;
use std::path::Path;
use std::sync::Arc;

use mujoco_rs::prelude::*;
use serde::{Deserialize, Serialize};

use super::env::{Env, EnvConfig, Task};
use super::lift::LiftTask;
use super::osc::OscConfig;
use super::scene::{self, LiftSceneConfig, WorkcellConfig};
use super::stack::StackTask;
use crate::error::{Error, Result};

/// A named part of the observation vector.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ObservationSlice {
    pub name: String,
    pub start: usize,
    pub len: usize,
    /// What the numbers are, in words (e.g. "grip site minus cube centre").
    #[serde(default)]
    pub meaning: String,
    /// The frame they are expressed in: "world", or "joint" for joint coordinates.
    #[serde(default)]
    pub frame: String,
    /// Their unit: "m", "rad", "rad/s", "m/s", "1" (a cosine, a unit quaternion).
    #[serde(default)]
    pub unit: String,
    /// The key of robosuite's observation dictionary that holds them.
    #[serde(default)]
    pub robosuite_key: String,
}

/// One number of the action.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActionComponent {
    pub name: String,
    /// What it does, in words.
    pub meaning: String,
    /// The frame of the motion it commands ("world" for the pose deltas).
    pub frame: String,
    /// The unit of `scale`.
    pub unit: String,
    /// What input +1 commands, in `unit` (input -1 the opposite): a pose step per action, or
    /// the gripper target's increment per physics step.
    pub scale: f64,
}

/// What an environment is, as data.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvSpec {
    /// Name and version, e.g. `iiwa-lift-v1`.
    pub id: String,
    /// The task and scene in one sentence.
    #[serde(default)]
    pub description: String,
    /// Length of the observation.
    pub observation_size: usize,
    /// Its named slices, in order, covering it exactly.
    pub observation_slices: Vec<ObservationSlice>,
    /// Length of the action; each number in [-1, 1] (Act clips to it).
    pub action_size: usize,
    /// What each action number does.
    #[serde(default)]
    pub actions: Vec<ActionComponent>,
    /// Actions per episode (evaluation and collection).
    pub horizon: usize,
    /// Actions per second.
    pub control_hz: f64,
    /// The physics timestep, seconds.
    #[serde(default)]
    pub physics_timestep_s: f64,
    /// The controller and its settings, in words.
    #[serde(default)]
    pub controller: String,
    /// The robosuite version whose conventions the observation and the controller follow.
    #[serde(default)]
    pub robosuite_version: String,
    /// Where other robosuite versions differ, and other facts a caller must know.
    #[serde(default)]
    pub conventions: Vec<String>,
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

/// The physics timestep of every scene (robosuite's), seconds.
pub const PHYSICS_TIMESTEP_S: f64 = 0.002;

/// The robosuite version the human demonstrations were recorded with, whose observation
/// and controller conventions every environment here follows.
pub const ROBOSUITE_VERSION: &str = "1.2.0";

/// A slice as written in a table: name, length, meaning, frame, unit, robosuite key.
type SliceRow = (&'static str, usize, &'static str, &'static str, &'static str, &'static str);

const PROPRIO: [SliceRow; 7] = [
    ("joint_pos_cos", 7, "cos of the 7 arm joint angles", "joint", "1", "robot0_joint_pos_cos"),
    ("joint_pos_sin", 7, "sin of the 7 arm joint angles", "joint", "1", "robot0_joint_pos_sin"),
    ("joint_vel", 7, "the 7 arm joint velocities", "joint", "rad/s", "robot0_joint_vel"),
    ("eef_pos", 3, "position of site gripper0_grip_site", "world", "m", "robot0_eef_pos"),
    (
        "eef_quat",
        4,
        "orientation of body robot0_right_hand, quaternion x y z w",
        "world",
        "1",
        "robot0_eef_quat",
    ),
    (
        "gripper_qpos",
        6,
        "the 6 gripper joints: finger_joint, left_inner_finger, left_inner_knuckle, \
         right_outer_knuckle, right_inner_finger, right_inner_knuckle",
        "joint",
        "rad",
        "robot0_gripper_qpos",
    ),
    ("gripper_qvel", 6, "their velocities, same order", "joint", "rad/s", "robot0_gripper_qvel"),
];

const LIFT_OBJECT: [SliceRow; 3] = [
    ("cube_pos", 3, "centre of body cube_main", "world", "m", "cube_pos"),
    ("cube_quat", 4, "orientation of the cube, quaternion x y z w", "world", "1", "cube_quat"),
    (
        "gripper_to_cube_pos",
        3,
        "grip site minus cube centre (eef_pos - cube_pos)",
        "world",
        "m",
        "gripper_to_cube_pos",
    ),
];

const STACK_OBJECT: [SliceRow; 7] = [
    ("cubeA_pos", 3, "centre of cube A (red, the one to move)", "world", "m", "cubeA_pos"),
    ("cubeA_quat", 4, "orientation of cube A, quaternion x y z w", "world", "1", "cubeA_quat"),
    ("cubeB_pos", 3, "centre of cube B (green, the base)", "world", "m", "cubeB_pos"),
    ("cubeB_quat", 4, "orientation of cube B, quaternion x y z w", "world", "1", "cubeB_quat"),
    ("gripper_to_cubeA", 3, "cube A minus grip site", "world", "m", "gripper_to_cubeA"),
    ("gripper_to_cubeB", 3, "cube B minus grip site", "world", "m", "gripper_to_cubeB"),
    ("cubeA_to_cubeB", 3, "cube B minus cube A", "world", "m", "cubeA_to_cubeB"),
];

fn slices(parts: &[SliceRow]) -> Vec<ObservationSlice> {
    let mut start = 0;
    parts
        .iter()
        .chain(PROPRIO.iter())
        .map(|&(name, len, meaning, frame, unit, key)| {
            let s = ObservationSlice {
                name: name.to_owned(),
                start,
                len,
                meaning: meaning.to_owned(),
                frame: frame.to_owned(),
                unit: unit.to_owned(),
                robosuite_key: key.to_owned(),
            };
            start += len;
            s
        })
        .collect()
}

/// The action's seven numbers under `osc` and a gripper target moving `gripper_speed` per
/// physics step.
fn actions(osc: &OscConfig, gripper_speed: f64) -> Vec<ActionComponent> {
    let pose = |name: &str, meaning: &str, unit: &str, scale: f64| ActionComponent {
        name: name.to_owned(),
        meaning: meaning.to_owned(),
        frame: "world".to_owned(),
        unit: unit.to_owned(),
        scale,
    };
    let (p, r) = (osc.max_delta_pos, osc.max_delta_rot);
    let mut all = vec![
        pose("dx", "end-effector position step along x", "m", p),
        pose("dy", "end-effector position step along y", "m", p),
        pose("dz", "end-effector position step along z", "m", p),
        pose("droll", "end-effector rotation step about x (axis-angle)", "rad", r),
        pose("dpitch", "end-effector rotation step about y (axis-angle)", "rad", r),
        pose("dyaw", "end-effector rotation step about z (axis-angle)", "rad", r),
    ];
    all.push(ActionComponent {
        name: "grip".to_owned(),
        meaning: "> 0 closes, < 0 opens: the fingers' target moves toward closed or open by \
                  scale per physics step, clipped to the fingers' range"
            .to_owned(),
        frame: "gripper".to_owned(),
        unit: "target per physics step".to_owned(),
        scale: gripper_speed,
    });
    all
}

/// What robosuite 1.5 (what users install today) does otherwise, and how the observation is
/// read; each a fact measured against robosuite 1.5.2 or read off the recordings.
fn conventions(object: &str) -> Vec<String> {
    let mut all = vec![
        format!(
            "Poses (the {object} slices' positions and orientations, eef_pos, eef_quat) are read \
             right after mj_step, before a fresh forward pass, as robosuite does: they are the \
             kinematics of the state one physics step earlier than the joint slices'."
        ),
        "Quaternions are x y z w (robosuite's order), not MuJoCo's w x y z.".to_owned(),
        "robosuite 1.5's IIWA model turns body robot0_right_hand a half turn about its z axis \
         (quat 0 0 0 1): where 1.5 reports eef_quat (x, y, z, w), 1.2.0 and this environment \
         report (-y, x, -w, z)."
            .to_owned(),
        "The same half turn turns robosuite 1.5's Robotiq 140 round, left finger for right: \
         gripper_qpos here is 1.5's [right_outer_knuckle, right_inner_finger, \
         right_inner_knuckle, finger_joint, left_inner_finger, left_inner_knuckle] with both \
         outer knuckles negated (gripper_qvel alike)."
            .to_owned(),
        "Controller: robosuite 1.5 takes OSC_POSE deltas in the robot base's frame by default \
         (input_ref_frame base), re-aims the orientation goal at every action, and damps the \
         velocity relative to the base; 1.2.0 (and this environment) take world-frame deltas \
         and keep the orientation goal while an action's rotation part is zero."
            .to_owned(),
        "Gripper: 1.2.0 (and this environment) move the target 0.01 at every physics step, \
         0.25 an action; robosuite 1.5 moves it once per action by its gripper's speed \
         (0.2 for the Robotiq 140). The Python SDK's ciql.robosuite.make_env restores 1.2.0's \
         controller and gripper in robosuite 1.5 and ciql.robosuite.observation maps 1.5's \
         observation onto this one."
            .to_owned(),
    ];
    if object == "cube" {
        all.push(
            "robosuite 1.5 reports gripper_to_cube_pos as cube minus grip site, the opposite \
             sign of 1.2.0's (and of this environment's)."
                .to_owned(),
        );
    }
    all
}

/// The spec of environment `id`.
pub fn spec(id: &str) -> Result<EnvSpec> {
    let (object_parts, target, success, description, object): (&[SliceRow], _, _, _, _) = match id {
        "iiwa-lift-v1" => (
            &LIFT_OBJECT,
            "cube_pos",
            "the cube's centre more than 4 cm above the table top",
            "robosuite's Lift: a KUKA IIWA with a Robotiq 140 gripper lifts a 4 cm cube \
                 placed at random on a table",
            "cube",
        ),
        "iiwa-stack-v1" => (
            &STACK_OBJECT,
            "cubeA_pos",
            "cube A lifted, resting on cube B and released",
            "robosuite's Stack: the IIWA puts a red 4 cm cube on a green 5 cm cube",
            "cubeA and cubeB",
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
    let actions = actions(&defaults.osc, defaults.gripper_speed);
    let osc = defaults.osc;
    let physics_steps = (1.0 / (defaults.control_hz * PHYSICS_TIMESTEP_S)).round();
    Ok(EnvSpec {
        id: id.to_owned(),
        description: description.to_owned(),
        observation_size: observation_slices.iter().map(|s| s.len).sum(),
        observation_slices,
        action_size: actions.len(),
        actions,
        horizon: defaults.horizon,
        control_hz: defaults.control_hz,
        physics_timestep_s: PHYSICS_TIMESTEP_S,
        controller: format!(
            "OSC_POSE, deltas from the current end-effector pose in the world frame: kp {} on \
             all six axes, damping ratio {}, null-space posture kp {}, position and \
             orientation uncoupled, no interpolation; the goal is set once per action and \
             the torques recomputed at each of its {physics_steps} physics steps",
            osc.kp[0], osc.damping_ratio, osc.nullspace_kp
        ),
        robosuite_version: ROBOSUITE_VERSION.to_owned(),
        conventions: conventions(object),
        confidence_eef: "eef_pos".to_owned(),
        confidence_target: target.to_owned(),
        success: success.to_owned(),
    })
}

/// The spec as Markdown: a heading, the facts, a table of the observation's slices and one
/// of the action's numbers. The README's environment tables are this text (`ciqld envs
/// --markdown` prints it; a test keeps the README equal to it).
pub fn markdown(spec: &EnvSpec) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "### `{}`\n", spec.id);
    let _ = writeln!(s, "{}. Success: {}.\n", spec.description, spec.success);
    let _ = writeln!(
        s,
        "{} observation numbers, {} action numbers each in [-1, 1], {} Hz ({} s physics \
         steps), {} actions per episode; robosuite {} conventions. Controller: {}.\n",
        spec.observation_size,
        spec.action_size,
        spec.control_hz,
        spec.physics_timestep_s,
        spec.horizon,
        spec.robosuite_version,
        spec.controller
    );
    let _ = writeln!(s, "| slice | name | meaning | frame | unit | robosuite key |");
    let _ = writeln!(s, "|---|---|---|---|---|---|");
    for o in &spec.observation_slices {
        let _ = writeln!(
            s,
            "| {}:{} | `{}` | {} | {} | {} | `{}` |",
            o.start,
            o.start + o.len,
            o.name,
            o.meaning,
            o.frame,
            o.unit,
            o.robosuite_key
        );
    }
    let _ = writeln!(s, "\n| action | name | meaning | frame | +1 commands |");
    let _ = writeln!(s, "|---|---|---|---|---|");
    for (i, a) in spec.actions.iter().enumerate() {
        let _ = writeln!(
            s,
            "| {i} | `{}` | {} | {} | {} {} |",
            a.name, a.meaning, a.frame, a.scale, a.unit
        );
    }
    let _ = writeln!(s);
    for c in &spec.conventions {
        let _ = writeln!(s, "- {c}");
    }
    s
}
/// Several specs' Markdown, one after another: the README's section between its markers.
pub fn markdown_all(specs: &[EnvSpec]) -> String {
    specs.iter().map(markdown).collect::<Vec<_>>().join("\n")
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

    /// The README's "Environments" tables are the specs' own text (regenerate with
    /// `ciqld env describe --markdown`), so the two cannot drift apart.
    #[test]
    fn the_readme_describes_the_environments_as_the_code_does() {
        let readme =
            std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../README.md")).unwrap();
        let (begin, end) =
            ("<!-- envs:begin (ciqld env describe --markdown) -->\n", "<!-- envs:end -->");
        let start = readme.find(begin).expect("the README's envs:begin marker") + begin.len();
        let stop = readme[start..].find(end).expect("the README's envs:end marker") + start;
        let specs: Vec<EnvSpec> = ENV_IDS.iter().map(|id| spec(id).unwrap()).collect();
        assert_eq!(
            &readme[start..stop],
            markdown_all(&specs),
            "the README's environment tables differ from the code's: paste `ciqld env \
             describe --markdown` between the markers"
        );
    }

    #[test]
    fn every_slice_and_action_number_says_what_it_is() {
        for id in ENV_IDS {
            let s = spec(id).unwrap();
            for o in &s.observation_slices {
                for (what, v) in [("meaning", &o.meaning), ("frame", &o.frame), ("unit", &o.unit)] {
                    assert!(!v.is_empty(), "{id} {}: no {what}", o.name);
                }
                assert!(!o.robosuite_key.is_empty(), "{id} {}", o.name);
            }
            assert_eq!(s.actions.len(), s.action_size);
            assert_eq!(s.actions[0].scale, 0.05);
            assert_eq!(s.actions[6].scale, crate::sim::gripper::SPEED_ROBOSUITE_1_2);
            assert_eq!(s.control_hz * s.physics_timestep_s * 25.0, 1.0);
        }
    }

    #[test]
    fn an_unknown_env_is_refused_naming_the_field_and_the_known_ones() {
        let err = spec("iiwa-lift-v9").unwrap_err().to_string();
        assert!(err.starts_with("env: unknown env \"iiwa-lift-v9\""), "{err}");
        assert!(err.contains("iiwa-stack-v1"), "{err}");
    }
}
