//! Scenes: compiled MuJoCo models of the IIWA workcell.
//!
//! - [`compose_lift`] builds the Lift scene from the robosuite 1.5.2 assets that `make deps`
//!   installs, the way robosuite 1.2 assembled the one the human data were recorded in:
//!   table arena, IIWA (prefix `robot0_`) on its Rethink mount (`mount0_`), Robotiq 140
//!   (`gripper0_`) on the hand, and the cube, so every joint, actuator and site has the
//!   recording's name and the state vector the recording's layout.
//! - [`load_recorded`]: a dataset recorded in robosuite carries its scene as MJCF
//!   (`model_file`), with mesh and texture paths into the recording machine's robosuite
//!   install; this points them at the installed assets, so the data replay in the exact
//!   scene they were recorded in.
use std::path::{Path, PathBuf};

use mujoco_rs::prelude::*;

use crate::error::{Error, Result};

/// The parts of the workcell that are not in the robosuite 1.5.2 asset files, or differ
/// there from the robosuite 1.2 scene the data were recorded in. Defaults: the recording's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WorkcellConfig {
    /// Table full size x, y, thickness, metres. Default 0.8 x 0.8 x 0.05.
    pub table_full_size: [f64; 3],
    /// Height of the table top, metres. Default 0.8.
    pub table_top_z: f64,
    /// Table sliding, torsional and rolling friction. Default (1, 0.005, 0.0001).
    pub table_friction: [f64; 3],
    /// Position of the robot base in the world, metres (robosuite's offset for a table
    /// arena of this size). Default (-0.56, 0, 0.912).
    pub robot_base: [f64; 3],
}

impl Default for WorkcellConfig {
    fn default() -> Self {
        Self {
            table_full_size: [0.8, 0.8, 0.05],
            table_top_z: 0.8,
            table_friction: [1.0, 0.005, 0.0001],
            robot_base: [-0.56, 0.0, 0.912],
        }
    }
}

/// The Lift scene: the workcell and one cube.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LiftSceneConfig {
    pub workcell: WorkcellConfig,
    /// Half sizes of the cube, metres. robosuite samples each in [0.020, 0.022] once per
    /// environment instance; [`LiftSceneConfig::sampled`] does the same from a seed.
    pub cube_half_size: [f64; 3],
    /// Cube density, kg/m^3. Default 1000 (robosuite's BoxObject).
    pub cube_density: f64,
}

impl Default for LiftSceneConfig {
    fn default() -> Self {
        Self {
            workcell: WorkcellConfig::default(),
            cube_half_size: [0.021; 3],
            cube_density: 1000.0,
        }
    }
}

impl LiftSceneConfig {
    /// The default scene with the cube's half sizes drawn uniformly from [0.020, 0.022], as
    /// robosuite draws them when it builds an environment.
    pub fn sampled(seed: u64) -> Self {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        Self {
            cube_half_size: std::array::from_fn(|_| rng.random_range(0.020..=0.022)),
            ..Self::default()
        }
    }
}

/// Armature of the seven IIWA joints in the recording (robosuite 1.2 adds them to the robot
/// model; 1.5.2's robot.xml does not carry them).
const IIWA_ARMATURE: [f64; 7] = [5.0, 2.5, 1.66667, 1.25, 1.0, 0.833333, 0.714286];
/// Joint damping and friction loss of the IIWA joints in the recording.
const IIWA_DAMPING: f64 = 0.1;
const IIWA_FRICTIONLOSS: f64 = 0.1;
/// Inertia of the Robotiq 140 base link in the recording: robosuite 1.2 left it to MuJoCo 2
/// to compute from the meshes; MuJoCo 3 computes mesh inertia differently (0.56 kg instead
/// of 0.297), which would change the arm's dynamics, so the recording's values are fixed
/// here: mass (kg), centre of mass (m), principal axes (quaternion w x y z), diagonal (kg m^2).
const GRIPPER_BASE_MASS: f64 = 0.297142;
const GRIPPER_BASE_IPOS: [f64; 3] = [9.68303e-05, -1.03927e-07, -0.0974778];
const GRIPPER_BASE_IQUAT: [f64; 4] = [0.00846103, 0.707337, -0.706775, -0.00847087];
const GRIPPER_BASE_INERTIA: [f64; 3] = [0.000267099, 0.000233174, 0.000188562];
/// Where robosuite 1.2 put the mount's root under the robot base, and where 1.5.2's mount
/// file puts its own root (`base` at z = -0.922).
const MOUNT_OFFSET_Z: f64 = 0.01;
const MOUNT_FILE_BASE_Z: f64 = -0.922;

fn edit_error(what: &str) -> impl FnOnce(MjEditError) -> Error + '_ {
    move |e| Error::FailedPrecondition(format!("composing the Lift scene: {what}: {e}"))
}

/// Loads one asset file as a spec, with its mesh and texture paths made absolute (they are
/// relative to the file and its compiler's meshdir/texturedir, which attaching loses).
fn spec_from(assets: &Path, relative: &str) -> Result<MjSpec> {
    let path = assets.join(relative);
    if !path.exists() {
        return Err(Error::FailedPrecondition(format!(
            "{} is missing (run `make deps`)",
            path.display()
        )));
    }
    let mut spec = MjSpec::from_xml(&path).map_err(edit_error(relative))?;
    // robosuite merges every part into one model compiled with angle="radian"; a part file
    // without that attribute (the 1.5.2 Robotiq 140) would otherwise read its joint ranges
    // as degrees and lock the fingers.
    spec.compiler_mut().set_degree(false);
    let base = path.parent().unwrap_or(assets).to_path_buf();
    let mesh_dir = base.join(spec.compiler().meshdir());
    let texture_dir = base.join(spec.compiler().texturedir());
    let absolute =
        |dir: &Path, file: &str| normalize(&dir.join(file)).to_string_lossy().into_owned();
    for mesh in spec.mesh_iter_mut() {
        if !mesh.file().is_empty() {
            let file = absolute(&mesh_dir, mesh.file());
            mesh.set_file(&file);
        }
    }
    for texture in spec.texture_iter_mut() {
        if !texture.file().is_empty() {
            let file = absolute(&texture_dir, texture.file());
            texture.set_file(&file);
        }
    }
    Ok(spec)
}

/// Resolves `.` and `..` without touching the file system.
fn normalize(path: &Path) -> PathBuf {
    let mut out = PathBuf::new();
    for part in path.components() {
        match part {
            std::path::Component::ParentDir => {
                out.pop();
            }
            std::path::Component::CurDir => {}
            other => out.push(other),
        }
    }
    out
}

/// A compiled scene and its MJCF, portable: asset paths are written as a robosuite install
/// has them (`robosuite/models/assets/...`), which [`load_recorded`] maps back onto any
/// installed asset folder, so datasets carry their scene the way robosuite's do.
pub struct ComposedScene {
    pub model: MjModel,
    pub model_xml: String,
}

fn missing(what: &str) -> Error {
    Error::FailedPrecondition(format!("composing the Lift scene: the assets have no {what}"))
}

/// A robosuite BoxObject named `name` (bodies `NAME_main`, joint `NAME_joint0`, geoms
/// `NAME_g0` and `NAME_g0_vis`, site `NAME_default_site`), resting on the table.
#[derive(Debug, Clone)]
pub struct BoxObject {
    pub name: &'static str,
    /// Half sizes, metres.
    pub half_size: [f64; 3],
    pub rgba: [f64; 4],
    /// Texture in the assets' textures/ folder and the name robosuite gives it.
    pub texture: &'static str,
    pub texture_name: &'static str,
}

impl BoxObject {
    fn spec(&self, assets: &Path, config: &WorkcellConfig, density: f64) -> Result<MjSpec> {
        let [hx, hy, hz] = self.half_size;
        let [r, g, b, a] = self.rgba;
        // Names without the object's prefix: attaching with prefix `NAME_` gives robosuite's.
        let tex = self.texture_name;
        let xml = format!(
            r#"<mujoco><asset><texture type="cube" name="{tex}" file="{file}"/><material name="{tex}_mat" texture="{tex}" specular="0.4" shininess="0.1"/></asset>
<worldbody><body name="main" pos="0 0 {z}"><joint name="joint0" type="free"/>
<geom name="g0" type="box" size="{hx} {hy} {hz}" density="{density}" friction="1 0.005 0.0001" rgba="{r} {g} {b} {a}"/>
<geom name="g0_vis" type="box" size="{hx} {hy} {hz}" contype="0" conaffinity="0" group="1" mass="0" material="{tex}_mat"/>
<site name="default_site" size="0.002" rgba="1 0 0 1"/></body></worldbody></mujoco>"#,
            file = assets.join("textures").join(self.texture).display(),
            z = config.table_top_z + hz,
        );
        MjSpec::from_xml_string(&xml).map_err(edit_error(self.name))
    }
}

/// Sends MuJoCo's messages to the process's tracing log (target `mujoco`) instead of the
/// console and a `MUJOCO_LOG.TXT` in the working directory. Installed once, before this
/// process's first model: every use of MuJoCo starts by composing or loading one here, so no
/// other thread is using it yet (the handler must be installed while none is).
fn route_mujoco_log() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    // SAFETY: see above; `Once` makes concurrent first callers wait until it is installed.
    ONCE.call_once(|| unsafe { mujoco_rs::logging::set_log_handler(mujoco_message) });
}

/// One MuJoCo message as a tracing event; info and debug messages (MuJoCo's topics) are
/// trace.
fn mujoco_message(m: &MjLogMessage) {
    use mujoco_rs::wrappers::mj_logging::MjtLogLevel;
    let (subject, body) = (m.subject(), m.body().unwrap_or_default());
    match m.level() {
        MjtLogLevel::mjLOG_ERROR => tracing::error!(target: "mujoco", "{subject} {body}"),
        MjtLogLevel::mjLOG_WARNING => tracing::warn!(target: "mujoco", "{subject} {body}"),
        _ => tracing::trace!(target: "mujoco", "{subject} {body}"),
    }
}

/// Builds the Lift scene from the installed robosuite assets.
pub fn compose_lift(assets: &Path, config: &LiftSceneConfig) -> Result<ComposedScene> {
    route_mujoco_log();
    let cube = BoxObject {
        name: "cube",
        half_size: config.cube_half_size,
        rgba: [0.5, 0.0, 0.0, 1.0],
        texture: "red-wood.png",
        texture_name: "redwood",
    };
    compose(assets, &config.workcell, &[cube], config.cube_density)
}

/// Builds the Stack scene (robosuite `Stack`): the 4 cm red cube A and the 5 cm green cube B.
pub fn compose_stack(assets: &Path, config: &WorkcellConfig) -> Result<ComposedScene> {
    route_mujoco_log();
    let a = BoxObject {
        name: "cubeA",
        half_size: [0.02; 3],
        rgba: [0.5, 0.0, 0.0, 1.0],
        texture: "red-wood.png",
        texture_name: "redwood",
    };
    let b = BoxObject {
        name: "cubeB",
        half_size: [0.025; 3],
        rgba: [0.0, 0.5, 0.0, 1.0],
        texture: "green-wood.png",
        texture_name: "greenwood",
    };
    compose(assets, config, &[a, b], 1000.0)
}

/// The workcell (table arena, IIWA on its mount, Robotiq 140), then the objects, last so the
/// state vector is [arm, gripper, objects] as in the recordings.
fn compose(
    assets: &Path,
    config: &WorkcellConfig,
    objects: &[BoxObject],
    density: f64,
) -> Result<ComposedScene> {
    let mut world = spec_from(assets, "arenas/table_arena.xml")?;
    {
        // Physics options of the recording (robosuite 1.2's defaults for every task).
        let option = world.option_mut();
        option.timestep = 0.002;
        option.impratio = 20.0;
        option.density = 1.2;
        option.viscosity = 2e-5;
        option.cone = MjtCone::mjCONE_ELLIPTIC as i32;
    }
    // The table: robosuite's TableArena sizes the box and moves it so its top is at
    // table_top_z; the four legs reach from the top to the floor.
    let [sx, sy, sz] = config.table_full_size;
    let half = [sx / 2.0, sy / 2.0, sz / 2.0];
    *world.body_mut("table").ok_or_else(|| missing("table body"))?.pos_mut() =
        [0.0, 0.0, config.table_top_z - half[2]];
    for name in ["table_collision", "table_visual"] {
        *world.geom_mut(name).ok_or_else(|| missing(name))?.size_mut() = half;
    }
    *world.geom_mut("table_collision").ok_or_else(|| missing("table_collision"))?.friction_mut() =
        config.table_friction;
    *world.site_mut("table_top").ok_or_else(|| missing("table_top site"))?.pos_mut() =
        [0.0, 0.0, half[2]];
    let leg_half_length = (config.table_top_z - half[2]) / 2.0;
    for (i, (x, y)) in [(1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0)].into_iter().enumerate()
    {
        let leg = world
            .geom_mut(&format!("table_leg{}_visual", i + 1))
            .ok_or_else(|| missing("table legs"))?;
        *leg.pos_mut() = [x * (half[0] - 0.1), y * (half[1] - 0.1), -leg_half_length];
        *leg.size_mut() = [0.025, leg_half_length, 0.0];
    }

    let mut robot = spec_from(assets, "robots/iiwa/robot.xml")?;
    for (i, armature) in IIWA_ARMATURE.iter().enumerate() {
        let joint =
            robot.joint_mut(&format!("joint_{}", i + 1)).ok_or_else(|| missing("IIWA joint"))?;
        joint.set_armature(*armature);
        joint.set_frictionloss(IIWA_FRICTIONLOSS);
        joint.damping_mut()[0] = IIWA_DAMPING;
    }
    let base = world.world_body_mut().add_frame();
    *base.pos_mut() = config.robot_base;
    base.attach_by_deep_copy(&mut robot, "robot0_", "")
        .map_err(edit_error("attaching the IIWA"))?;

    // robosuite 1.2's hand frame: 1.5.2's robot.xml turns `right_hand` half a turn about z,
    // which would turn the gripper with it and change the observed eef_quat.
    let hand =
        world.body_mut("robot0_right_hand").ok_or_else(|| missing("IIWA right_hand body"))?;
    *hand.quat_mut() = [1.0, 0.0, 0.0, 0.0];
    // robosuite 1.2's end-effector marker sites on the hand.
    for (name, quat) in [
        ("ee_x", [0.707105, 0.707108, 0.0, 0.0]),
        ("ee_z", [0.707105, 0.0, 0.0, 0.707108]),
        ("ee_y", [0.707105, 0.0, 0.707108, 0.0]),
    ] {
        let site = hand.add_site();
        site.set_name(&format!("robot0_{name}")).map_err(edit_error("naming a site"))?;
        *site.quat_mut() = quat;
        site.set_type(MjtGeomBase::mjGEOM_CYLINDER);
        *site.size_mut() = [0.005, 0.1, 0.0];
        site.set_group(1);
        *site.rgba_mut() = [0.0; 4];
    }
    let ee = hand.add_site();
    ee.set_name("robot0_ee").map_err(edit_error("naming a site"))?;
    *ee.size_mut() = [0.01, 0.0, 0.0];
    ee.set_group(1);
    let mut gripper = spec_from(assets, "grippers/robotiq_gripper_140.xml")?;
    hand.add_frame()
        .attach_by_deep_copy(&mut gripper, "gripper0_", "")
        .map_err(edit_error("attaching the gripper"))?;
    let gripper_base = world
        .body_mut("gripper0_right_gripper")
        .ok_or_else(|| missing("gripper right_gripper body"))?;
    gripper_base.set_explicitinertial(true);
    gripper_base.set_mass(GRIPPER_BASE_MASS);
    *gripper_base.ipos_mut() = GRIPPER_BASE_IPOS;
    *gripper_base.iquat_mut() = GRIPPER_BASE_IQUAT;
    *gripper_base.inertia_mut() = GRIPPER_BASE_INERTIA;

    let mut mount = spec_from(assets, "bases/rethink_mount.xml")?;
    let mount_frame =
        world.body_mut("robot0_base").ok_or_else(|| missing("IIWA base body"))?.add_frame();
    *mount_frame.pos_mut() = [0.0, 0.0, MOUNT_OFFSET_Z - MOUNT_FILE_BASE_Z];
    mount_frame
        .attach_by_deep_copy(&mut mount, "mount0_", "")
        .map_err(edit_error("attaching the mount"))?;

    for object in objects {
        let mut spec = object.spec(assets, config, density)?;
        let prefix = format!("{}_", object.name);
        world
            .world_body_mut()
            .add_frame()
            .attach_by_deep_copy(&mut spec, &prefix, "")
            .map_err(edit_error(object.name))?;
    }
    let model = world.compile().map_err(edit_error("compiling"))?;
    let xml = world.save_xml_string(1 << 22).map_err(edit_error("writing the MJCF"))?;
    let installed = format!("{}/", normalize(assets).display());
    Ok(ComposedScene { model, model_xml: xml.replace(&installed, ROBOSUITE_ASSETS_MARKER) })
}

/// Where robosuite's model assets sit inside any robosuite install.
const ROBOSUITE_ASSETS_MARKER: &str = "robosuite/models/assets/";

/// The robosuite assets folder: `CIQL_ASSETS` at run time, else the checkout's
/// `.deps/robosuite/assets` this binary was built in.
pub fn assets_dir() -> PathBuf {
    std::env::var_os("CIQL_ASSETS")
        .map(PathBuf::from)
        .or_else(|| option_env!("CIQL_ASSETS").map(PathBuf::from))
        .unwrap_or_else(|| PathBuf::from(".deps/robosuite/assets"))
}

/// Rewrites every `file="..."` of a recorded robosuite MJCF to the installed assets.
/// robosuite 1.5 renamed the `mounts` folder to `bases`.
pub fn remap_asset_paths(xml: &str, assets: &Path) -> Result<String> {
    let mut out = String::with_capacity(xml.len() + 4096);
    let mut rest = xml;
    while let Some(start) = rest.find("file=\"") {
        let value_start = start + "file=\"".len();
        let value_len = rest[value_start..]
            .find('"')
            .ok_or_else(|| Error::invalid("model_file", "unterminated file attribute"))?;
        let original = &rest[value_start..value_start + value_len];
        let relative = original
            .find(ROBOSUITE_ASSETS_MARKER)
            .map(|i| &original[i + ROBOSUITE_ASSETS_MARKER.len()..])
            .ok_or_else(|| {
                Error::invalid(
                    "model_file",
                    format!("asset {original:?} is not inside a robosuite install"),
                )
            })?;
        let relative = match relative.strip_prefix("mounts/") {
            Some(tail) => format!("bases/{tail}"),
            None => relative.to_owned(),
        };
        let path = assets.join(&relative);
        if !path.exists() {
            return Err(Error::FailedPrecondition(format!(
                "asset {relative} of the recorded scene is missing from {} (run `make deps`)",
                assets.display()
            )));
        }
        out.push_str(&rest[..value_start]);
        out.push_str(&path.to_string_lossy());
        rest = &rest[value_start + value_len..];
    }
    out.push_str(rest);
    Ok(out)
}

/// Compiles a recorded robosuite scene against the installed assets.
pub fn load_recorded(model_xml: &str, assets: &Path) -> Result<MjModel> {
    route_mujoco_log();
    let xml = remap_asset_paths(model_xml, assets)?;
    MjModel::from_xml_string(&xml).map_err(|e| {
        Error::FailedPrecondition(format!(
            "the recorded scene does not compile in MuJoCo {}: {e}",
            mujoco_rs::mujoco_version()
        ))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mujoco_writes_no_log_file_into_the_working_directory() {
        // MuJoCo's own handler appends every warning to ./MUJOCO_LOG.TXT (a scene composed
        // with empty attach prefixes did, and two such files were committed). This test
        // process works in a folder of its own.
        let assets = assets_dir();
        let cwd = tempfile::tempdir().unwrap();
        std::env::set_current_dir(cwd.path()).unwrap();
        compose_lift(&assets, &LiftSceneConfig::sampled(0))
            .expect("the Lift scene compiles (run `make deps` for the assets)");
        mujoco_rs::wrappers::mj_logging::log_warning("a warning after the first scene");
        assert!(!cwd.path().join("MUJOCO_LOG.TXT").exists());
    }

    #[test]
    fn recorded_paths_point_into_the_installed_assets_and_mounts_become_bases() {
        let assets = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(assets.path().join("bases/meshes")).unwrap();
        std::fs::create_dir_all(assets.path().join("textures")).unwrap();
        std::fs::write(assets.path().join("bases/meshes/pedestal.stl"), b"").unwrap();
        std::fs::write(assets.path().join("textures/wood.png"), b"").unwrap();
        let xml = r#"<mesh file="/home/x/robosuite/models/assets/mounts/meshes/pedestal.stl"/><texture file="/opt/robosuite/models/assets/textures/wood.png"/>"#;
        let out = remap_asset_paths(xml, assets.path()).unwrap();
        let base = assets.path().display();
        assert_eq!(
            out,
            format!(
                r#"<mesh file="{base}/bases/meshes/pedestal.stl"/><texture file="{base}/textures/wood.png"/>"#
            )
        );
    }

    #[test]
    fn a_missing_asset_is_named() {
        let assets = tempfile::tempdir().unwrap();
        let xml = r#"<mesh file="/x/robosuite/models/assets/robots/iiwa/meshes/link_9.stl"/>"#;
        let err = remap_asset_paths(xml, assets.path()).unwrap_err();
        assert!(err.to_string().contains("robots/iiwa/meshes/link_9.stl"), "{err}");
    }
}
