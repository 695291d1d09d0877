//! The base of every IIWA task: owns stepping, the frame skip and the control rate, the
//! OSC_POSE controller and the gripper. A [`Task`] adds the observation, the reward terms,
//! success and object placement. MuJoCo calls block: run environments on their own threads.
//!
//! Timing follows robosuite 1.2 exactly. Per physics step: the position and velocity stages
//! (`mj_step1`), the goal set from that fresh state on the first physics step of an action,
//! torques from it, then `mj_step2`. Observations are read right after the last physics
//! step with no extra forward pass, so body and site poses are those computed at the start
//! of that step, as robosuite reports them.
use std::sync::Arc;

use mujoco_rs::prelude::*;
use nalgebra::{Matrix3, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use super::gripper::{Gripper, SPEED_ROBOSUITE_1_2};
use super::osc::{ArmJacobian, ArmMatrix, ArmState, ArmVector, Osc, OscConfig};
use super::robot::{ARM_DOF, RobotIndex};
use crate::error::{Error, Result};

/// IIWA joint positions at reset, radians (robosuite's `init_qpos` for IIWA).
pub const IIWA_INIT_QPOS: [f64; ARM_DOF] = [0.0, 0.65, 0.0, -1.89, 0.0, 0.6, 0.0];
/// Robotiq 140 joint positions at reset (robosuite's `init_qpos` for the gripper).
pub const GRIPPER_INIT_QPOS: [f64; 6] = [0.012, 0.065, 0.065, -0.012, 0.065, 0.065];

/// Settings shared by every task. Defaults are the recording's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EnvConfig {
    /// Actions per second. Default 20 (with the 2 ms timestep: 25 physics steps per action).
    pub control_hz: f64,
    /// Actions per episode before truncation. Default 500 (evaluation and collection).
    pub horizon: usize,
    /// Standard deviation of the Gaussian noise added to each arm joint at reset, radians.
    /// Default 0.02 (robosuite's "default" initialisation noise).
    pub init_noise: f64,
    /// Gripper target increment per physics step. Default 0.01 (robosuite 1.2.0).
    pub gripper_speed: f64,
    pub osc: OscConfig,
}

impl Default for EnvConfig {
    fn default() -> Self {
        Self {
            control_hz: 20.0,
            horizon: 500,
            init_noise: 0.02,
            gripper_speed: SPEED_ROBOSUITE_1_2,
            osc: OscConfig::default(),
        }
    }
}

/// The reward as named terms (e.g. reach, grasp, lift); the reward is their sum.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RewardTerms(pub Vec<(&'static str, f64)>);

impl RewardTerms {
    pub fn total(&self) -> f64 {
        self.0.iter().map(|(_, v)| v).sum()
    }

    /// The value of one term, 0 when the task has no such term.
    pub fn get(&self, name: &str) -> f64 {
        self.0.iter().find(|(n, _)| *n == name).map_or(0.0, |(_, v)| *v)
    }
}

/// What a task adds to the base.
pub trait Task: Send + Sync {
    /// Length of the observation vector.
    fn observation_size(&self) -> usize;
    /// Writes the observation into `out` (length `observation_size`).
    fn observation(&self, data: &MjData<Arc<MjModel>>, robot: &RobotIndex, out: &mut [f64]);
    fn reward(&self, data: &MjData<Arc<MjModel>>, robot: &RobotIndex) -> RewardTerms;
    fn is_success(&self, data: &MjData<Arc<MjModel>>, robot: &RobotIndex) -> bool;
    /// Whether the gripper holds the task's current object (both finger pads touching it).
    fn is_grasping(&self, data: &MjData<Arc<MjModel>>, robot: &RobotIndex) -> bool;
    /// Places the task's objects for a new episode.
    fn place_objects(&self, data: &mut MjData<Arc<MjModel>>, rng: &mut ChaCha8Rng);
    /// Puts the task's objects where `observation` (one of this task's) says they are, at
    /// rest: for showing a recorded observation ([`Env::show_observation`]).
    fn pose_objects(&self, data: &mut MjData<Arc<MjModel>>, observation: &[f64]);
}

/// Length of the robot's part of every task's observation ([`write_proprio`]).
pub const PROPRIO_SIZE: usize = 40;

/// The robot's part of the observation, robosuite 1.2's `robot0_proprio-state` order:
/// 0:7 cos and 7:14 sin of the arm joints, 14:21 arm joint velocities, 21:24 eef_pos (grip
/// site), 24:28 eef_quat (right hand body, x y z w), 28:34 gripper joints, 34:40 their
/// velocities.
pub fn write_proprio(data: &MjData<Arc<MjModel>>, robot: &RobotIndex, out: &mut [f64]) {
    let (qpos, qvel) = (data.qpos(), data.qvel());
    for i in 0..ARM_DOF {
        let q = qpos[robot.arm_qpos[i]];
        out[i] = q.cos();
        out[7 + i] = q.sin();
        out[14 + i] = qvel[robot.arm_dof[i]];
    }
    out[21..24].copy_from_slice(&data.site_xpos()[robot.grip_site]);
    let hand = data.xquat()[robot.hand_body];
    out[24..28].copy_from_slice(&[hand[1], hand[2], hand[3], hand[0]]);
    for i in 0..6 {
        out[28 + i] = qpos[robot.gripper_qpos[i]];
        out[34 + i] = qvel[robot.gripper_dof[i]];
    }
}

/// The table every task stands on: read from the scene (body `table`, site `table_top`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Table {
    pub top_z: f64,
    pub center: [f64; 2],
}

impl Table {
    pub fn new(model: &MjModel) -> Result<Self> {
        let site = super::robot::id(model, MjtObjBase::mjOBJ_SITE, "table_top")?;
        let body = model.site_bodyid()[site] as usize;
        let [x, y, z] = model.body_pos()[body];
        Ok(Self { top_z: z + model.site_pos()[site][2], center: [x, y] })
    }
}

/// A free-floating box on the table, as robosuite's samplers place one.
#[derive(Debug, Clone, PartialEq)]
pub struct TableObject {
    pub body: usize,
    pub qpos: usize,
    /// Its free joint's first velocity address.
    pub dof: usize,
    pub geoms: Vec<usize>,
    pub half_size: [f64; 3],
}

impl TableObject {
    /// The BoxObject `name` of the scene (`NAME_main`, `NAME_joint0`, `NAME_g0`).
    pub fn new(model: &MjModel, name: &str) -> Result<Self> {
        let body = super::robot::id(model, MjtObjBase::mjOBJ_BODY, &format!("{name}_main"))?;
        let joint = super::robot::id(model, MjtObjBase::mjOBJ_JOINT, &format!("{name}_joint0"))?;
        let geom = super::robot::id(model, MjtObjBase::mjOBJ_GEOM, &format!("{name}_g0"))?;
        Ok(Self {
            body,
            qpos: model.jnt_qposadr()[joint] as usize,
            dof: model.jnt_dofadr()[joint] as usize,
            geoms: collision_geoms(model, body),
            half_size: model.geom_size()[geom],
        })
    }

    pub fn pos(&self, data: &MjData<Arc<MjModel>>) -> [f64; 3] {
        data.xpos()[self.body]
    }

    /// Its radius in the table plane (robosuite's `horizontal_radius`).
    pub fn horizontal_radius(&self) -> f64 {
        self.half_size[0].hypot(self.half_size[1])
    }

    /// Puts it at `pos` turned by `quat_xyzw` (an observation's order), at rest.
    pub fn set_pose(&self, data: &mut MjData<Arc<MjModel>>, pos: &[f64], quat_xyzw: &[f64]) {
        let [x, y, z, w] = [quat_xyzw[0], quat_xyzw[1], quat_xyzw[2], quat_xyzw[3]];
        let pose = [pos[0], pos[1], pos[2], w, x, y, z];
        data.qpos_mut()[self.qpos..self.qpos + 7].copy_from_slice(&pose);
        data.qvel_mut()[self.dof..self.dof + 6].fill(0.0);
    }

    /// Puts it at (x, y) resting 1 cm above the table (robosuite's z_offset), turned by `yaw`.
    pub fn place(&self, data: &mut MjData<Arc<MjModel>>, table: &Table, x: f64, y: f64, yaw: f64) {
        let z = table.top_z + self.half_size[2] + 0.01;
        data.qpos_mut()[self.qpos..self.qpos + 7].copy_from_slice(&[
            x,
            y,
            z,
            (yaw / 2.0).cos(),
            0.0,
            0.0,
            (yaw / 2.0).sin(),
        ]);
    }
}

/// Whether some contact joins a geom of `a` with a geom of `b`.
pub fn in_contact(data: &MjData<Arc<MjModel>>, a: &[usize], b: &[usize]) -> bool {
    data.contact().iter().any(|c| {
        let (g1, g2) = (c.geom[0] as usize, c.geom[1] as usize);
        (a.contains(&g1) && b.contains(&g2)) || (a.contains(&g2) && b.contains(&g1))
    })
}

/// robosuite's grasp check: both finger pads touch one of the object's geoms.
pub fn is_grasped(data: &MjData<Arc<MjModel>>, robot: &RobotIndex, object_geoms: &[usize]) -> bool {
    in_contact(data, &robot.finger_pads[..1], object_geoms)
        && in_contact(data, &robot.finger_pads[1..], object_geoms)
}

/// The collision geoms of a body (contype non-zero).
pub fn collision_geoms(model: &MjModel, body: usize) -> Vec<usize> {
    (0..model.ffi().ngeom as usize)
        .filter(|&g| model.geom_bodyid()[g] as usize == body && model.geom_contype()[g] != 0)
        .collect()
}

/// The outcome of one action.
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    pub observation: Vec<f64>,
    pub reward: RewardTerms,
    pub success: bool,
    pub grasping: bool,
    /// The horizon was reached (truncation, not termination).
    pub truncated: bool,
    /// Actions taken in this episode.
    pub steps: usize,
    /// Times the robot started touching the table this episode.
    pub table_touches: u32,
}

/// Everything that decides an environment's future: MuJoCo's integration state, the
/// controller's goal and posture, the gripper's target, the episode counters. Restoring it
/// continues the episode bit-identically (for exact resume of a training run).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EnvSnapshot {
    pub mujoco: Vec<f64>,
    /// Goal position, goal orientation (row-major), posture target.
    pub osc: Option<([f64; 3], [f64; 9], [f64; ARM_DOF])>,
    pub gripper_target: [f64; 2],
    pub steps: usize,
    pub touching_table: bool,
    pub table_touches: u32,
}

/// MuJoCo's state signature for everything integration depends on.
const INTEGRATION_STATE: u32 = MjtState::mjSTATE_INTEGRATION as u32;

/// One environment: a task on a compiled model shared with other environments.
pub struct Env {
    pub config: EnvConfig,
    pub task: Box<dyn Task>,
    /// Shared so that the stepping loop can hold it beside `&mut self` without a copy.
    robot: Arc<RobotIndex>,
    model: Arc<MjModel>,
    data: MjData<Arc<MjModel>>,
    table_geom: Option<usize>,
    physics_steps_per_action: usize,
    osc: Option<Osc>,
    gripper: Gripper,
    steps: usize,
    touching_table: bool,
    table_touches: u32,
    // Scratch buffers for the controller, reused every physics step.
    full_mass: Vec<f64>,
}

impl Env {
    pub fn new(model: Arc<MjModel>, task: Box<dyn Task>, config: EnvConfig) -> Result<Self> {
        let robot = Arc::new(RobotIndex::new(&model)?);
        let timestep = model.opt().timestep;
        let ratio = 1.0 / (config.control_hz * timestep);
        let physics_steps_per_action = ratio.round() as usize;
        if physics_steps_per_action == 0 || (ratio - ratio.round()).abs() > 1e-6 {
            return Err(Error::invalid(
                "control_hz",
                format!(
                    "{} Hz is not a whole number of {timestep} s physics steps",
                    config.control_hz
                ),
            ));
        }
        let table_geom = model.name_to_id(MjtObjBase::mjOBJ_GEOM, "table_collision");
        let nv = model.ffi().nv as usize;
        let data = MjData::new(model.clone());
        Ok(Self {
            config,
            task,
            robot,
            model,
            data,
            table_geom,
            physics_steps_per_action,
            osc: None,
            gripper: Gripper::new(config.gripper_speed),
            steps: 0,
            touching_table: false,
            table_touches: 0,
            full_mass: vec![0.0; nv * nv],
        })
    }

    pub fn robot(&self) -> &RobotIndex {
        &self.robot
    }

    pub fn data(&self) -> &MjData<Arc<MjModel>> {
        &self.data
    }

    /// The data for MuJoCo's renderer, which takes them mutably (`mjv_updateScene`) but only
    /// reads the state; nothing else may change them behind the environment's back.
    pub fn data_for_rendering(&mut self) -> &mut MjData<Arc<MjModel>> {
        &mut self.data
    }

    /// Poses the scene as a recorded observation of this task describes it, for showing it
    /// (a replay's picture): the arm's joints from their cos and sin and their velocities,
    /// the gripper's joints, the task's objects (at rest); then the kinematics of the moment
    /// the observation was taken (see `kinematics_before_last_step`). What the observation
    /// holds comes back from [`Env::observation`]; the episode counters and the controller
    /// are untouched.
    pub fn show_observation(&mut self, observation: &[f64]) -> Result<()> {
        let size = self.task.observation_size();
        if observation.len() != size {
            return Err(Error::invalid(
                "observation",
                format!("expected {size} numbers, got {}", observation.len()),
            ));
        }
        let p = size - PROPRIO_SIZE;
        let robot = self.robot.clone();
        self.data.reset();
        for i in 0..ARM_DOF {
            let (cos, sin) = (observation[p + i], observation[p + 7 + i]);
            self.data.qpos_mut()[robot.arm_qpos[i]] = sin.atan2(cos);
            self.data.qvel_mut()[robot.arm_dof[i]] = observation[p + 14 + i];
        }
        for i in 0..6 {
            self.data.qpos_mut()[robot.gripper_qpos[i]] = observation[p + 28 + i];
            self.data.qvel_mut()[robot.gripper_dof[i]] = observation[p + 34 + i];
        }
        self.task.pose_objects(&mut self.data, observation);
        // The whole forward pass first: kinematics alone leaves the cameras (mj_camlight)
        // unplaced after the reset, and a picture needs them.
        self.data.forward();
        self.kinematics_before_last_step();
        Ok(())
    }

    /// The observation of the current state.
    pub fn observation(&self) -> Vec<f64> {
        self.observe()
    }

    pub fn snapshot(&self) -> EnvSnapshot {
        EnvSnapshot {
            mujoco: self.data.state(INTEGRATION_STATE).into_vec(),
            osc: self.osc.as_ref().map(|o| {
                let ori: [f64; 9] = std::array::from_fn(|i| o.goal_ori[(i / 3, i % 3)]);
                (o.goal_pos.into(), ori, o.posture.into())
            }),
            gripper_target: self.gripper.target,
            steps: self.steps,
            touching_table: self.touching_table,
            table_touches: self.table_touches,
        }
    }

    /// Continues from a snapshot of an environment of the same compiled model.
    pub fn restore(&mut self, snapshot: &EnvSnapshot) -> Result<()> {
        self.data.set_state(&snapshot.mujoco, INTEGRATION_STATE).map_err(|e| {
            Error::FailedPrecondition(format!(
                "the environment snapshot does not fit this scene: {e}"
            ))
        })?;
        self.osc = snapshot.osc.map(|(pos, ori, posture)| Osc {
            config: self.config.osc,
            goal_pos: Vector3::from(pos),
            goal_ori: Matrix3::from_row_slice(&ori),
            posture: ArmVector::from(posture),
        });
        self.gripper =
            Gripper { speed: self.config.gripper_speed, target: snapshot.gripper_target };
        self.steps = snapshot.steps;
        self.touching_table = snapshot.touching_table;
        self.table_touches = snapshot.table_touches;
        Ok(())
    }

    /// The MuJoCo state as robosuite records it: [time, qpos, qvel].
    pub fn state(&self) -> Vec<f64> {
        let mut state = Vec::with_capacity(1 + self.data.qpos().len() + self.data.qvel().len());
        state.push(self.data.time());
        state.extend_from_slice(self.data.qpos());
        state.extend_from_slice(self.data.qvel());
        state
    }

    pub fn physics_steps_per_action(&self) -> usize {
        self.physics_steps_per_action
    }

    /// Starts a new episode: the model's default state, the arm at its initial joints plus
    /// Gaussian noise, the gripper open, the task's objects placed; the same seed gives a
    /// bit-identical episode.
    pub fn reset(&mut self, seed: u64) -> Vec<f64> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        self.data.reset();
        let noise =
            Normal::new(0.0, self.config.init_noise.max(0.0)).expect("finite standard deviation");
        let robot = self.robot.clone();
        let qpos = self.data.qpos_mut();
        for i in 0..ARM_DOF {
            qpos[robot.arm_qpos[i]] = IIWA_INIT_QPOS[i] + noise.sample(&mut rng);
        }
        for i in 0..6 {
            qpos[robot.gripper_qpos[i]] = GRIPPER_INIT_QPOS[i];
        }
        self.task.place_objects(&mut self.data, &mut rng);
        self.data.forward();
        self.start_episode(Gripper::new(self.config.gripper_speed));
        self.observe()
    }

    /// Starts from a recorded MuJoCo state `[time, qpos(nq), qvel(nv)]`, the layout of the
    /// robosuite `.sim.hdf5` files. The controller's goal and posture target start at the
    /// state's pose; the gripper target holds the fingers where they are (the recording
    /// does not store it).
    pub fn set_state(&mut self, state: &[f64]) -> Result<Vec<f64>> {
        let (qpos, qvel) = self.split_state(state)?;
        self.data.reset();
        self.data.set_time(state[0]);
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.data.forward();
        let finger = self.data.qpos()[self.robot.gripper_qpos[0]];
        self.start_episode(Gripper::holding(
            self.config.gripper_speed,
            finger,
            self.robot.gripper_ctrl_range[0],
        ));
        Ok(self.observe())
    }

    /// The observation robosuite recorded together with MuJoCo state `state`: joint values
    /// as they are, body and site poses as computed at the start of the physics step that
    /// produced the state. MuJoCo's Euler step sets qpos += dt * qvel with the new qvel, so
    /// moving qpos back by one timestep with the recorded qvel recovers that pose exactly.
    pub fn observe_recorded_state(&mut self, state: &[f64]) -> Result<Vec<f64>> {
        let (qpos, qvel) = self.split_state(state)?;
        self.data.set_time(state[0]);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.data.qpos_mut().copy_from_slice(qpos);
        self.kinematics_before_last_step();
        Ok(self.observe())
    }

    /// Body and site poses as the start of the physics step that led to the current qpos
    /// computed them (qpos moved back one timestep by qvel), qpos itself kept: the moment an
    /// observation records (robosuite's, and [`Env::step`]'s, after `mj_step`).
    fn kinematics_before_last_step(&mut self) {
        let qpos = self.data.qpos().to_vec();
        let mut previous = qpos.clone();
        self.model.integrate_pos(&mut previous, self.data.qvel(), -self.model.opt().timestep);
        self.data.qpos_mut().copy_from_slice(&previous);
        self.data.kinematics();
        self.data.qpos_mut().copy_from_slice(&qpos);
    }

    /// qpos and qvel of a recorded state `[time, qpos(nq), qvel(nv)]`, checked for length.
    fn split_state<'a>(&self, state: &'a [f64]) -> Result<(&'a [f64], &'a [f64])> {
        let (nq, nv) = (self.data.qpos().len(), self.data.qvel().len());
        if state.len() != 1 + nq + nv {
            return Err(Error::invalid(
                "state",
                format!(
                    "expected {} numbers [time, qpos({nq}), qvel({nv})], got {}",
                    1 + nq + nv,
                    state.len()
                ),
            ));
        }
        Ok((&state[1..1 + nq], &state[1 + nq..]))
    }

    fn start_episode(&mut self, gripper: Gripper) {
        let state = self.arm_state();
        self.osc = Some(Osc::new(self.config.osc, &state));
        self.gripper = gripper;
        self.steps = 0;
        self.touching_table = false;
        self.table_touches = 0;
    }

    /// Applies one action `[dx, dy, dz, droll, dpitch, dyaw, grip]` (each clipped to [-1, 1])
    /// for one control period.
    pub fn step(&mut self, action: &super::Action) -> Step {
        let arm_action: [f64; 6] = std::array::from_fn(|i| action[i].clamp(-1.0, 1.0));
        let grip = action[6].clamp(-1.0, 1.0);
        let robot = self.robot.clone();
        let mut touched = false;
        for physics_step in 0..self.physics_steps_per_action {
            self.data.step1();
            let state = self.arm_state();
            let osc = self.osc.get_or_insert_with(|| Osc::new(self.config.osc, &state));
            if physics_step == 0 {
                osc.set_goal(&arm_action, &state);
            }
            let torques = osc.torques(&state);
            let gripper_ctrl = self.gripper.step(grip, &robot.gripper_ctrl_range);
            let ctrl = self.data.ctrl_mut();
            for i in 0..ARM_DOF {
                let [low, high] = robot.arm_torque_limits[i];
                ctrl[robot.arm_actuators[i]] = torques[i].clamp(low, high);
            }
            ctrl[robot.gripper_actuators[0]] = gripper_ctrl[0];
            ctrl[robot.gripper_actuators[1]] = gripper_ctrl[1];
            self.data.step2();
            touched |= self.robot_touches_table();
        }
        self.steps += 1;
        if touched && !self.touching_table {
            self.table_touches += 1;
        }
        self.touching_table = touched;
        Step {
            observation: self.observe(),
            reward: self.task.reward(&self.data, &self.robot),
            success: self.task.is_success(&self.data, &self.robot),
            grasping: self.task.is_grasping(&self.data, &self.robot),
            truncated: self.steps >= self.config.horizon,
            steps: self.steps,
            table_touches: self.table_touches,
        }
    }

    /// The observation of the data as they are (no MuJoCo stage is run).
    fn observe(&self) -> Vec<f64> {
        let mut observation = vec![0.0; self.task.observation_size()];
        self.task.observation(&self.data, &self.robot, &mut observation);
        observation
    }

    fn robot_touches_table(&self) -> bool {
        let Some(table) = self.table_geom else { return false };
        self.data.contact().iter().any(|c| {
            let (a, b) = (c.geom[0] as usize, c.geom[1] as usize);
            (a == table && self.robot.robot_geoms[b]) || (b == table && self.robot.robot_geoms[a])
        })
    }

    /// Reads what OSC needs from the current position and velocity stages.
    fn arm_state(&mut self) -> ArmState {
        let robot = &self.robot;
        let nv = self.data.qvel().len();
        let (jacp, jacr) = self.data.jac_site(true, true, robot.grip_site);
        self.data.full_m(&mut self.full_mass).expect("scratch buffer holds nv * nv numbers");
        let qvel = self.data.qvel();
        let qpos = self.data.qpos();
        let ee_lin_vel = Vector3::from_fn(|r, _| (0..nv).map(|c| jacp[r * nv + c] * qvel[c]).sum());
        let ee_ang_vel = Vector3::from_fn(|r, _| (0..nv).map(|c| jacr[r * nv + c] * qvel[c]).sum());
        let dof = robot.arm_dof;
        ArmState {
            ee_pos: Vector3::from(self.data.site_xpos()[robot.grip_site]),
            ee_ori: Matrix3::from_row_slice(&self.data.site_xmat()[robot.grip_site]),
            ee_lin_vel,
            ee_ang_vel,
            q: ArmVector::from_fn(|i, _| qpos[robot.arm_qpos[i]]),
            qd: ArmVector::from_fn(|i, _| qvel[dof[i]]),
            j_pos: ArmJacobian::from_fn(|r, c| jacp[r * nv + dof[c]]),
            j_ori: ArmJacobian::from_fn(|r, c| jacr[r * nv + dof[c]]),
            mass: ArmMatrix::from_fn(|r, c| self.full_mass[dof[r] * nv + dof[c]]),
            bias: ArmVector::from_fn(|i, _| self.data.qfrc_bias()[dof[i]]),
        }
    }
}
