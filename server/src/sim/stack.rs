//! The Stack task (robosuite `Stack`, reward shaping on, reward scale 1): place the 4 cm red
//! cube A on the 5 cm green cube B. The paper's second task.
use std::sync::Arc;

use mujoco_rs::prelude::*;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::env::{RewardTerms, Table, TableObject, Task, in_contact, is_grasped, write_proprio};
use super::robot::RobotIndex;
use crate::error::Result;

/// Length of the observation: 23 object numbers, then the robot's 40.
pub const OBSERVATION_SIZE: usize = 63;
/// Cube A counts as lifted when its centre is this far above the table top, metres.
const LIFT_HEIGHT: f64 = 0.04;
/// The largest staged reward (stacking) before scaling; the reward is divided by it.
const STACK_REWARD: f64 = 2.0;
/// Placement: both cubes uniform in x and y within this distance of the table centre.
const PLACEMENT_RANGE: f64 = 0.08;
/// Attempts at a placement where the cubes do not overlap before giving up on separation.
const PLACEMENT_TRIES: usize = 5000;

#[derive(Debug, Clone)]
pub struct StackTask {
    pub table: Table,
    pub cube_a: TableObject,
    pub cube_b: TableObject,
}

impl StackTask {
    pub fn new(model: &MjModel) -> Result<Self> {
        Ok(Self {
            table: Table::new(model)?,
            cube_a: TableObject::new(model, "cubeA")?,
            cube_b: TableObject::new(model, "cubeB")?,
        })
    }

    /// robosuite's staged rewards (reach, lift, stack), before scaling; `reach` includes
    /// the grasp bonus, returned apart as the second number.
    fn stages(&self, data: &MjData<Arc<MjModel>>, robot: &RobotIndex) -> (f64, f64, f64, f64) {
        let a = self.cube_a.pos(data);
        let b = self.cube_b.pos(data);
        let eef = data.site_xpos()[robot.grip_site];
        let distance = (0..3).map(|i| (eef[i] - a[i]).powi(2)).sum::<f64>().sqrt();
        let reach = 0.25 * (1.0 - (10.0 * distance).tanh());
        let grasping = is_grasped(data, robot, &self.cube_a.geoms);
        let grasp = if grasping { 0.25 } else { 0.0 };
        let lifted = a[2] > self.table.top_z + LIFT_HEIGHT;
        let lift =
            if lifted { 1.0 + 0.5 * (1.0 - (a[0] - b[0]).hypot(a[1] - b[1]).tanh()) } else { 0.0 };
        let stack =
            if !grasping && lifted && in_contact(data, &self.cube_a.geoms, &self.cube_b.geoms) {
                STACK_REWARD
            } else {
                0.0
            };
        (reach, grasp, lift, stack)
    }
}

impl Task for StackTask {
    fn observation_size(&self) -> usize {
        OBSERVATION_SIZE
    }

    /// 0:3 cubeA_pos, 3:7 cubeA_quat (x y z w), 7:10 cubeB_pos, 10:14 cubeB_quat,
    /// 14:17 gripper_to_cubeA (A - eef), 17:20 gripper_to_cubeB (B - eef), 20:23 cubeA_to_cubeB
    /// (B - A), then the robot's 40 numbers from 23 (eef_pos at 44:47).
    fn observation(&self, data: &MjData<Arc<MjModel>>, robot: &RobotIndex, out: &mut [f64]) {
        let a = self.cube_a.pos(data);
        let b = self.cube_b.pos(data);
        let qa = data.xquat()[self.cube_a.body];
        let qb = data.xquat()[self.cube_b.body];
        let eef = data.site_xpos()[robot.grip_site];
        out[0..3].copy_from_slice(&a);
        out[3..7].copy_from_slice(&[qa[1], qa[2], qa[3], qa[0]]);
        out[7..10].copy_from_slice(&b);
        out[10..14].copy_from_slice(&[qb[1], qb[2], qb[3], qb[0]]);
        for i in 0..3 {
            out[14 + i] = a[i] - eef[i];
            out[17 + i] = b[i] - eef[i];
            out[20 + i] = b[i] - a[i];
        }
        write_proprio(data, robot, &mut out[23..63]);
    }

    /// robosuite's max over the stages, divided by 2: only the winning stage's terms are
    /// non-zero, so the terms still add up to the reward.
    fn reward(&self, data: &MjData<Arc<MjModel>>, robot: &RobotIndex) -> RewardTerms {
        let (reach, grasp, lift, stack) = self.stages(data, robot);
        let s = STACK_REWARD;
        let terms = if stack >= lift && stack >= reach + grasp && stack > 0.0 {
            [0.0, 0.0, 0.0, stack / s]
        } else if lift >= reach + grasp && lift > 0.0 {
            [0.0, 0.0, lift / s, 0.0]
        } else {
            [reach / s, grasp / s, 0.0, 0.0]
        };
        RewardTerms(vec![
            ("reach", terms[0]),
            ("grasp", terms[1]),
            ("lift", terms[2]),
            ("stack", terms[3]),
        ])
    }

    /// Stacked: cube A lifted, touching cube B, and released (robosuite's `_check_success`).
    fn is_success(&self, data: &MjData<Arc<MjModel>>, robot: &RobotIndex) -> bool {
        self.stages(data, robot).3 > 0.0
    }

    fn is_grasping(&self, data: &MjData<Arc<MjModel>>, robot: &RobotIndex) -> bool {
        is_grasped(data, robot, &self.cube_a.geoms)
    }

    /// Both cubes uniform within 8 cm of the table centre with random yaw, re-drawn until
    /// their footprints do not overlap (robosuite's `ensure_valid_placement`).
    fn place_objects(&self, data: &mut MjData<Arc<MjModel>>, rng: &mut ChaCha8Rng) {
        let [cx, cy] = self.table.center;
        let draw = |rng: &mut ChaCha8Rng| {
            (
                cx + rng.random_range(-PLACEMENT_RANGE..=PLACEMENT_RANGE),
                cy + rng.random_range(-PLACEMENT_RANGE..=PLACEMENT_RANGE),
            )
        };
        let a = draw(rng);
        let min_gap = self.cube_a.horizontal_radius() + self.cube_b.horizontal_radius();
        let mut b = draw(rng);
        for _ in 0..PLACEMENT_TRIES {
            if (a.0 - b.0).hypot(a.1 - b.1) > min_gap {
                break;
            }
            b = draw(rng);
        }
        self.cube_a.place(
            data,
            &self.table,
            a.0,
            a.1,
            rng.random_range(0.0..std::f64::consts::TAU),
        );
        self.cube_b.place(
            data,
            &self.table,
            b.0,
            b.1,
            rng.random_range(0.0..std::f64::consts::TAU),
        );
    }

    fn pose_objects(&self, data: &mut MjData<Arc<MjModel>>, observation: &[f64]) {
        self.cube_a.set_pose(data, &observation[0..3], &observation[3..7]);
        self.cube_b.set_pose(data, &observation[7..10], &observation[10..14]);
    }
}
