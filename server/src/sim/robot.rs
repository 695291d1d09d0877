//! Where the IIWA arm and its Robotiq 140 gripper live inside a compiled MuJoCo model:
//! the qpos/qvel addresses, actuators, sites and bodies the controller and the tasks read.
//! Looked up once by name, so a recorded scene and a composed one are used the same way.
use mujoco_rs::prelude::*;

use crate::error::{Error, Result};

/// Number of arm joints.
pub const ARM_DOF: usize = 7;

/// Arm joint names, base to flange.
pub const ARM_JOINTS: [&str; ARM_DOF] = [
    "robot0_joint_1",
    "robot0_joint_2",
    "robot0_joint_3",
    "robot0_joint_4",
    "robot0_joint_5",
    "robot0_joint_6",
    "robot0_joint_7",
];
/// Arm torque motors, in joint order.
pub const ARM_ACTUATORS: [&str; ARM_DOF] = [
    "robot0_torq_j1",
    "robot0_torq_j2",
    "robot0_torq_j3",
    "robot0_torq_j4",
    "robot0_torq_j5",
    "robot0_torq_j6",
    "robot0_torq_j7",
];
/// The six Robotiq 140 joints, in the order robosuite reports gripper_qpos.
pub const GRIPPER_JOINTS: [&str; 6] = [
    "gripper0_finger_joint",
    "gripper0_left_inner_finger_joint",
    "gripper0_left_inner_knuckle_joint",
    "gripper0_right_outer_knuckle_joint",
    "gripper0_right_inner_finger_joint",
    "gripper0_right_inner_knuckle_joint",
];
/// The gripper's two position-style actuators.
pub const GRIPPER_ACTUATORS: [&str; 2] = ["gripper0_finger_1", "gripper0_finger_2"];
/// Site the OSC_POSE controller drives (robosuite's `grip_site`).
pub const GRIP_SITE: &str = "gripper0_grip_site";
/// Body whose orientation is the observation's eef_quat.
pub const HAND_BODY: &str = "robot0_right_hand";
/// Finger-pad collision geoms: a grasp is both of them touching the object.
pub const FINGER_PADS: [&str; 2] =
    ["gripper0_left_fingerpad_collision", "gripper0_right_fingerpad_collision"];

/// Indices of the robot's parts in one compiled model.
#[derive(Debug, Clone)]
pub struct RobotIndex {
    pub arm_qpos: [usize; ARM_DOF],
    pub arm_dof: [usize; ARM_DOF],
    pub arm_actuators: [usize; ARM_DOF],
    /// Torque limits of the arm motors (ctrlrange), in joint order.
    pub arm_torque_limits: [[f64; 2]; ARM_DOF],
    pub gripper_qpos: [usize; 6],
    pub gripper_dof: [usize; 6],
    pub gripper_actuators: [usize; 2],
    pub gripper_ctrl_range: [[f64; 2]; 2],
    pub grip_site: usize,
    pub hand_body: usize,
    pub finger_pads: [usize; 2],
    /// Geoms that belong to the robot (arm or gripper bodies), for table-contact counting.
    pub robot_geoms: Vec<bool>,
}

pub(crate) fn id(model: &MjModel, kind: MjtObjBase, name: &str) -> Result<usize> {
    model.name_to_id(kind, name).ok_or_else(|| {
        Error::FailedPrecondition(format!("the scene has no {kind:?} named {name:?}"))
    })
}

impl RobotIndex {
    pub fn new(model: &MjModel) -> Result<Self> {
        let joint = |name: &str| id(model, MjtObjBase::mjOBJ_JOINT, name);
        let actuator = |name: &str| id(model, MjtObjBase::mjOBJ_ACTUATOR, name);
        let range = |a: usize| model.actuator_ctrlrange()[a];
        let qposadr = |j: usize| model.jnt_qposadr()[j] as usize;
        let dofadr = |j: usize| model.jnt_dofadr()[j] as usize;

        let mut arm_qpos = [0; ARM_DOF];
        let mut arm_dof = [0; ARM_DOF];
        let mut arm_actuators = [0; ARM_DOF];
        let mut arm_torque_limits = [[0.0; 2]; ARM_DOF];
        for i in 0..ARM_DOF {
            let j = joint(ARM_JOINTS[i])?;
            arm_qpos[i] = qposadr(j);
            arm_dof[i] = dofadr(j);
            arm_actuators[i] = actuator(ARM_ACTUATORS[i])?;
            arm_torque_limits[i] = range(arm_actuators[i]);
        }
        let mut gripper_qpos = [0; 6];
        let mut gripper_dof = [0; 6];
        for i in 0..6 {
            let j = joint(GRIPPER_JOINTS[i])?;
            gripper_qpos[i] = qposadr(j);
            gripper_dof[i] = dofadr(j);
        }
        let gripper_actuators = [actuator(GRIPPER_ACTUATORS[0])?, actuator(GRIPPER_ACTUATORS[1])?];
        let gripper_ctrl_range = [range(gripper_actuators[0]), range(gripper_actuators[1])];

        let robot_geoms = model
            .geom_bodyid()
            .iter()
            .map(|&body| {
                let name = model.id_to_name(MjtObjBase::mjOBJ_BODY, body as usize).unwrap_or("");
                name.starts_with("robot0_") || name.starts_with("gripper0_")
            })
            .collect();
        Ok(Self {
            arm_qpos,
            arm_dof,
            arm_actuators,
            arm_torque_limits,
            gripper_qpos,
            gripper_dof,
            gripper_actuators,
            gripper_ctrl_range,
            grip_site: id(model, MjtObjBase::mjOBJ_SITE, GRIP_SITE)?,
            hand_body: id(model, MjtObjBase::mjOBJ_BODY, HAND_BODY)?,
            finger_pads: [
                id(model, MjtObjBase::mjOBJ_GEOM, FINGER_PADS[0])?,
                id(model, MjtObjBase::mjOBJ_GEOM, FINGER_PADS[1])?,
            ],
            robot_geoms,
        })
    }
}
