//! The Lift task (robosuite `Lift`, reward shaping on, reward scale 1): lift the cube 4 cm
//! above the table. Facts: docs/method.md, section 8.
use std::sync::Arc;

use mujoco_rs::prelude::*;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::env::{RewardTerms, Table, TableObject, Task, is_grasped, write_proprio};
use super::robot::RobotIndex;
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

/// The Lift task on one compiled scene.
#[derive(Debug, Clone)]
pub struct LiftTask {
    pub table: Table,
    pub cube: TableObject,
}

impl LiftTask {
    pub fn new(model: &MjModel) -> Result<Self> {
        Ok(Self { table: Table::new(model)?, cube: TableObject::new(model, "cube")? })
    }
}

impl Task for LiftTask {
    fn observation_size(&self) -> usize {
        OBSERVATION_SIZE
    }

    /// 0:3 cube_pos, 3:7 cube_quat (x y z w), 7:10 gripper_to_cube_pos (eef - cube), then the
    /// robot's 40 numbers ([`write_proprio`]): 10:17 cos and 17:24 sin of the arm joints,
    /// 24:31 their velocities, 31:34 eef_pos, 34:38 eef_quat, 38:44 gripper joints, 44:50
    /// their velocities.
    fn observation(&self, data: &MjData<Arc<MjModel>>, robot: &RobotIndex, out: &mut [f64]) {
        let cube = self.cube.pos(data);
        let q = data.xquat()[self.cube.body];
        let eef = data.site_xpos()[robot.grip_site];
        out[0..3].copy_from_slice(&cube);
        out[3..7].copy_from_slice(&[q[1], q[2], q[3], q[0]]);
        for i in 0..3 {
            out[7 + i] = eef[i] - cube[i];
        }
        write_proprio(data, robot, &mut out[10..50]);
    }

    /// Success pays 1 (the `lift` term) and replaces the shaped terms; otherwise reaching
    /// 1 - tanh(10 d) and 0.25 while grasping, all divided by 2.25.
    fn reward(&self, data: &MjData<Arc<MjModel>>, robot: &RobotIndex) -> RewardTerms {
        if self.is_success(data, robot) {
            return RewardTerms(vec![("reach", 0.0), ("grasp", 0.0), ("lift", 1.0)]);
        }
        let cube = self.cube.pos(data);
        let eef = data.site_xpos()[robot.grip_site];
        let distance = (0..3).map(|i| (eef[i] - cube[i]).powi(2)).sum::<f64>().sqrt();
        let grasp = if self.is_grasping(data, robot) { GRASP_REWARD } else { 0.0 };
        RewardTerms(vec![
            ("reach", (1.0 - (10.0 * distance).tanh()) / SUCCESS_REWARD),
            ("grasp", grasp / SUCCESS_REWARD),
            ("lift", 0.0),
        ])
    }

    fn is_success(&self, data: &MjData<Arc<MjModel>>, _robot: &RobotIndex) -> bool {
        self.cube.pos(data)[2] > self.table.top_z + LIFT_HEIGHT
    }

    fn is_grasping(&self, data: &MjData<Arc<MjModel>>, robot: &RobotIndex) -> bool {
        is_grasped(data, robot, &self.cube.geoms)
    }

    /// robosuite's UniformRandomSampler for the cube: x, y uniform within 3 cm of the table
    /// centre, resting height plus 1 cm, uniformly random yaw.
    fn place_objects(&self, data: &mut MjData<Arc<MjModel>>, rng: &mut ChaCha8Rng) {
        let x = self.table.center[0] + rng.random_range(-PLACEMENT_RANGE..=PLACEMENT_RANGE);
        let y = self.table.center[1] + rng.random_range(-PLACEMENT_RANGE..=PLACEMENT_RANGE);
        let yaw = rng.random_range(0.0..std::f64::consts::TAU);
        self.cube.place(data, &self.table, x, y, yaw);
    }

    fn pose_objects(&self, data: &mut MjData<Arc<MjModel>>, observation: &[f64]) {
        self.cube.set_pose(data, &observation[0..3], &observation[3..7]);
    }
}
