//! The Lift task (robosuite `Lift`, reward shaping on, reward scale 1): lift the cube 4 cm
//! above the table. Facts: ../shared/ref/LIFT-ENV.md.
use std::sync::Arc;

use mujoco_rs::prelude::*;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::env::{RewardTerms, Task};
use super::robot::{id, RobotIndex};
use crate::error::Result;

/// Length of the observation (robosuite 1.2 GymWrapper order; see [`LiftTask::observation`]).
pub const OBSERVATION_SIZE: usize = 50;
/// The cube counts as lifted when its centre is this far above the table top, metres.
pub const LIFT_HEIGHT: f64 = 0.04;
/// Reward for success before scaling; the reward is divided by it, so success = 1.
const SUCCESS_REWARD: f64 = 2.25;
/// Added while both finger pads touch the cube, before scaling.
const GRASP_REWARD: f64 = 0.25;
/// Cube placement: uniform in x and y within this distance of the table centre, metres.
const PLACEMENT_RANGE: f64 = 0.03;
/// robosuite places objects this far above their resting height, metres.
const PLACEMENT_Z_OFFSET: f64 = 0.01;

/// The Lift task on one compiled scene.
#[derive(Debug, Clone)]
pub struct LiftTask {
    cube_body: usize,
    cube_qpos: usize,
    cube_geoms: Vec<usize>,
    /// Height of the table top, metres.
    table_top_z: f64,
    table_center: [f64; 2],
    /// Half the cube's height, metres (its centre rests this far above the table).
    cube_half_height: f64,
}

impl LiftTask {
    pub fn new(model: &MjModel) -> Result<Self> {
        let cube_body = id(model, MjtObjBase::mjOBJ_BODY, "cube_main")?;
        let cube_joint = id(model, MjtObjBase::mjOBJ_JOINT, "cube_joint0")?;
        let cube_geoms: Vec<usize> = (0..model.ffi().ngeom as usize)
            .filter(|&g| model.geom_bodyid()[g] as usize == cube_body && model.geom_contype()[g] != 0)
            .collect();
        let collision = id(model, MjtObjBase::mjOBJ_GEOM, "cube_g0")?;
        let table_top = id(model, MjtObjBase::mjOBJ_SITE, "table_top")?;
        // Site positions in the model are relative to their body; the table body sits at the
        // world origin's x, y, so its top is the body z plus the site z.
        let table_body = model.site_bodyid()[table_top] as usize;
        let table_top_z = model.body_pos()[table_body][2] + model.site_pos()[table_top][2];
        let table_center = [model.body_pos()[table_body][0], model.body_pos()[table_body][1]];
        Ok(Self {
            cube_body,
            cube_qpos: model.jnt_qposadr()[cube_joint] as usize,
            cube_geoms,
            table_top_z,
            table_center,
            cube_half_height: model.geom_size()[collision][2],
        })
    }

    pub fn table_top_z(&self) -> f64 {
        self.table_top_z
    }

    fn cube_pos(&self, data: &MjData<Arc<MjModel>>) -> [f64; 3] {
        data.xpos()[self.cube_body]
    }
}

impl Task for LiftTask {
    fn observation_size(&self) -> usize {
        OBSERVATION_SIZE
    }

    /// 0:3 cube_pos, 3:7 cube_quat (x y z w), 7:10 gripper_to_cube_pos, 10:17 cos and
    /// 17:24 sin of the arm joints, 24:31 arm joint velocities, 31:34 eef_pos (grip site),
    /// 34:38 eef_quat (right hand body, x y z w), 38:44 gripper joints, 44:50 their velocities.
    fn observation(&self, data: &MjData<Arc<MjModel>>, robot: &RobotIndex, out: &mut [f64]) {
        let cube = self.cube_pos(data);
        let cube_quat = data.xquat()[self.cube_body];
        let eef = data.site_xpos()[robot.grip_site];
        let hand_quat = data.xquat()[robot.hand_body];
        let (qpos, qvel) = (data.qpos(), data.qvel());
        out[0..3].copy_from_slice(&cube);
        out[3..7].copy_from_slice(&[cube_quat[1], cube_quat[2], cube_quat[3], cube_quat[0]]);
        for i in 0..3 {
            out[7 + i] = eef[i] - cube[i];
        }
        for i in 0..7 {
            let q = qpos[robot.arm_qpos[i]];
            out[10 + i] = q.cos();
            out[17 + i] = q.sin();
            out[24 + i] = qvel[robot.arm_dof[i]];
        }
        out[31..34].copy_from_slice(&eef);
        out[34..38].copy_from_slice(&[hand_quat[1], hand_quat[2], hand_quat[3], hand_quat[0]]);
        for i in 0..6 {
            out[38 + i] = qpos[robot.gripper_qpos[i]];
            out[44 + i] = qvel[robot.gripper_dof[i]];
        }
    }

    /// Success pays 1 (the `lift` term) and replaces the shaped terms; otherwise reaching
    /// 1 - tanh(10 d) and 0.25 while grasping, all divided by 2.25.
    fn reward(&self, data: &MjData<Arc<MjModel>>, robot: &RobotIndex) -> RewardTerms {
        if self.is_success(data) {
            return RewardTerms { reach: 0.0, grasp: 0.0, lift: 1.0 };
        }
        let cube = self.cube_pos(data);
        let eef = data.site_xpos()[robot.grip_site];
        let distance = (0..3).map(|i| (eef[i] - cube[i]).powi(2)).sum::<f64>().sqrt();
        let grasp = if self.is_grasping(data, robot) { GRASP_REWARD } else { 0.0 };
        RewardTerms { reach: (1.0 - (10.0 * distance).tanh()) / SUCCESS_REWARD, grasp: grasp / SUCCESS_REWARD, lift: 0.0 }
    }

    fn is_success(&self, data: &MjData<Arc<MjModel>>) -> bool {
        self.cube_pos(data)[2] > self.table_top_z + LIFT_HEIGHT
    }

    fn is_grasping(&self, data: &MjData<Arc<MjModel>>, robot: &RobotIndex) -> bool {
        let touches = |pad: usize| {
            data.contact().iter().any(|c| {
                let (a, b) = (c.geom[0] as usize, c.geom[1] as usize);
                (a == pad && self.cube_geoms.contains(&b)) || (b == pad && self.cube_geoms.contains(&a))
            })
        };
        touches(robot.finger_pads[0]) && touches(robot.finger_pads[1])
    }

    /// robosuite's UniformRandomSampler for the cube: x, y uniform within 3 cm of the table
    /// centre, resting height plus 1 cm, uniformly random yaw.
    fn place_objects(&self, data: &mut MjData<Arc<MjModel>>, rng: &mut ChaCha8Rng) {
        let x = self.table_center[0] + rng.random_range(-PLACEMENT_RANGE..=PLACEMENT_RANGE);
        let y = self.table_center[1] + rng.random_range(-PLACEMENT_RANGE..=PLACEMENT_RANGE);
        let z = self.table_top_z + self.cube_half_height + PLACEMENT_Z_OFFSET;
        let yaw: f64 = rng.random_range(0.0..std::f64::consts::TAU);
        let q = &mut data.qpos_mut()[self.cube_qpos..self.cube_qpos + 7];
        q.copy_from_slice(&[x, y, z, (yaw / 2.0).cos(), 0.0, 0.0, (yaw / 2.0).sin()]);
    }
}
