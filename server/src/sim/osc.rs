//! OSC_POSE, the operational-space pose controller the human data were recorded with
//! (robosuite 1.2 `OperationalSpaceController`, numbers from the recorded `env_args`; the
//! task's facts in docs/method.md, section 8). Pure math on one [`ArmState`]; reading MuJoCo is the caller's job.
//!
//! Per action, [`Osc::set_goal`] turns the 6 delta numbers into a goal pose; per physics step,
//! [`Osc::torques`] maps the pose error through the task-space inertia, position and
//! orientation uncoupled, adds the null-space posture term and gravity/Coriolis compensation.
use nalgebra::{Matrix3, Rotation3, SMatrix, SVector, Vector3};

use super::robot::ARM_DOF;

pub type ArmVector = SVector<f64, ARM_DOF>;
pub type ArmMatrix = SMatrix<f64, ARM_DOF, ARM_DOF>;
pub type ArmJacobian = SMatrix<f64, 3, ARM_DOF>;

/// Controller settings; the defaults are the recording's (`controller_configs` in the data).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OscConfig {
    /// Largest position step per action, metres, reached at input +-1. Default 0.05.
    pub max_delta_pos: f64,
    /// Largest rotation step per action, radians (axis-angle), at input +-1. Default 0.5.
    pub max_delta_rot: f64,
    /// Stiffness of the six pose axes (position x y z, then rotation). Default 150.
    pub kp: [f64; 6],
    /// Damping ratio; kd = 2 sqrt(kp) * ratio. Default 1 (critical).
    pub damping_ratio: f64,
    /// Null-space posture stiffness toward the joints at reset; damping 2 sqrt(kp). Default 10.
    pub nullspace_kp: f64,
}

impl Default for OscConfig {
    fn default() -> Self {
        Self {
            max_delta_pos: 0.05,
            max_delta_rot: 0.5,
            kp: [150.0; 6],
            damping_ratio: 1.0,
            nullspace_kp: 10.0,
        }
    }
}

/// What the controller reads at one physics step: the grip site's pose and velocity, the
/// arm joints, their Jacobians, the arm block of the mass matrix and the bias forces.
#[derive(Debug, Clone)]
pub struct ArmState {
    pub ee_pos: Vector3<f64>,
    pub ee_ori: Matrix3<f64>,
    pub ee_lin_vel: Vector3<f64>,
    pub ee_ang_vel: Vector3<f64>,
    pub q: ArmVector,
    pub qd: ArmVector,
    pub j_pos: ArmJacobian,
    pub j_ori: ArmJacobian,
    pub mass: ArmMatrix,
    /// Gravity, Coriolis and centrifugal forces on the arm joints (MuJoCo's qfrc_bias).
    pub bias: ArmVector,
}

/// The controller's memory between physics steps: the goal pose and the posture target.
#[derive(Debug, Clone)]
pub struct Osc {
    pub config: OscConfig,
    pub goal_pos: Vector3<f64>,
    pub goal_ori: Matrix3<f64>,
    /// Joint positions the null-space term pulls toward (the joints at reset).
    pub posture: ArmVector,
}

impl Osc {
    /// A controller holding the current pose, with the current joints as posture target
    /// (robosuite's reset: `update_initial_joints` then `reset_goal`).
    pub fn new(config: OscConfig, state: &ArmState) -> Self {
        Self { config, goal_pos: state.ee_pos, goal_ori: state.ee_ori, posture: state.q }
    }

    /// Sets the goal from one action's six numbers, each clipped to [-1, 1] and scaled to a
    /// delta from the current pose. As in robosuite, the orientation goal is only replaced
    /// when some rotation delta is non-zero; otherwise the previous goal orientation stays.
    pub fn set_goal(&mut self, action: &[f64; 6], state: &ArmState) {
        let scale =
            |i: usize| if i < 3 { self.config.max_delta_pos } else { self.config.max_delta_rot };
        let delta: [f64; 6] = std::array::from_fn(|i| action[i].clamp(-1.0, 1.0) * scale(i));
        let rotation = Vector3::new(delta[3], delta[4], delta[5]);
        if rotation.iter().any(|&r| r != 0.0) {
            self.goal_ori = Rotation3::new(rotation).matrix() * state.ee_ori;
        }
        self.goal_pos = state.ee_pos + Vector3::new(delta[0], delta[1], delta[2]);
    }

    /// Joint torques for this physics step, before clipping to the motors' limits.
    pub fn torques(&self, state: &ArmState) -> ArmVector {
        let kp = Vector3::from_row_slice(&self.config.kp[..3]);
        let kp_ori = Vector3::from_row_slice(&self.config.kp[3..]);
        let kd = kp.map(|k| 2.0 * k.sqrt() * self.config.damping_ratio);
        let kd_ori = kp_ori.map(|k| 2.0 * k.sqrt() * self.config.damping_ratio);

        let position_error = self.goal_pos - state.ee_pos;
        let orientation_error = orientation_error(&self.goal_ori, &state.ee_ori);
        let desired_force = kp.component_mul(&position_error) - kd.component_mul(&state.ee_lin_vel);
        let desired_torque =
            kp_ori.component_mul(&orientation_error) - kd_ori.component_mul(&state.ee_ang_vel);

        // Task-space inertia: Lambda = (J M^-1 J^T)^-1, per block (uncoupled position and
        // orientation), with a pseudo-inverse as robosuite uses.
        let mass_inv = state
            .mass
            .try_inverse()
            .unwrap_or_else(|| state.mass.pseudo_inverse(1e-12).unwrap_or(ArmMatrix::identity()));
        let lambda = |j: &ArmJacobian| pinv3(&(j * mass_inv * j.transpose()));
        let lambda_pos = lambda(&state.j_pos);
        let lambda_ori = lambda(&state.j_ori);
        let force = lambda_pos * desired_force;
        let moment = lambda_ori * desired_torque;
        let task_torques = state.j_pos.transpose() * force + state.j_ori.transpose() * moment;

        // Null space of the full Jacobian, with the dynamically consistent inverse.
        let j_full: SMatrix<f64, 6, ARM_DOF> = SMatrix::from_rows(&[
            state.j_pos.row(0),
            state.j_pos.row(1),
            state.j_pos.row(2),
            state.j_ori.row(0),
            state.j_ori.row(1),
            state.j_ori.row(2),
        ]);
        let lambda_full = (j_full * mass_inv * j_full.transpose())
            .pseudo_inverse(1e-15)
            .unwrap_or(SMatrix::<f64, 6, 6>::zeros());
        let j_bar = mass_inv * j_full.transpose() * lambda_full;
        let nullspace = ArmMatrix::identity() - j_bar * j_full;
        let kv_null = 2.0 * self.config.nullspace_kp.sqrt();
        let posture_torques =
            state.mass * (self.config.nullspace_kp * (self.posture - state.q) - kv_null * state.qd);

        task_torques + state.bias + nullspace.transpose() * posture_torques
    }
}

/// Rotation error as a 3-vector: half the sum of the column cross products, current x
/// desired (robosuite `orientation_error`); for small errors, the axis-angle between them.
pub fn orientation_error(desired: &Matrix3<f64>, current: &Matrix3<f64>) -> Vector3<f64> {
    0.5 * (0..3)
        .map(|i| current.column(i).cross(&desired.column(i)))
        .fold(Vector3::zeros(), |a, b| a + b)
}

/// Pseudo-inverse of a 3x3 matrix (singular values below 1e-15 of the largest dropped, as numpy's pinv).
fn pinv3(m: &Matrix3<f64>) -> Matrix3<f64> {
    let svd = m.svd(true, true);
    let cutoff = 1e-15 * svd.singular_values.max();
    svd.pseudo_inverse(cutoff).unwrap_or(Matrix3::zeros())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state() -> ArmState {
        let mut j_pos = ArmJacobian::zeros();
        let mut j_ori = ArmJacobian::zeros();
        for i in 0..3 {
            j_pos[(i, i)] = 1.0;
            j_ori[(i, i + 3)] = 1.0;
        }
        ArmState {
            ee_pos: Vector3::new(0.1, 0.2, 1.0),
            ee_ori: Matrix3::identity(),
            ee_lin_vel: Vector3::zeros(),
            ee_ang_vel: Vector3::zeros(),
            q: ArmVector::from_element(0.3),
            qd: ArmVector::zeros(),
            j_pos,
            j_ori,
            mass: ArmMatrix::identity() * 2.0,
            bias: ArmVector::from_element(0.5),
        }
    }

    #[test]
    fn at_the_goal_and_at_rest_only_the_bias_remains() {
        let s = state();
        let osc = Osc::new(OscConfig::default(), &s);
        let tau = osc.torques(&s);
        assert!((tau - s.bias).norm() < 1e-12, "{tau}");
    }

    #[test]
    fn a_full_step_moves_the_goal_by_the_output_limit_and_clips_the_input() {
        let s = state();
        let mut osc = Osc::new(OscConfig::default(), &s);
        osc.set_goal(&[1.0, -2.0, 0.5, 0.0, 0.0, 0.0], &s);
        assert!((osc.goal_pos - (s.ee_pos + Vector3::new(0.05, -0.05, 0.025))).norm() < 1e-15);
        assert_eq!(osc.goal_ori, s.ee_ori);
    }

    #[test]
    fn position_error_gives_kp_times_error_through_unit_inertia() {
        // M = 2 I and J picks joints 0..3, so Lambda_pos = (J M^-1 J^T)^-1 = 2 I.
        let s = state();
        let mut osc = Osc::new(OscConfig::default(), &s);
        osc.set_goal(&[1.0, 0.0, 0.0, 0.0, 0.0, 0.0], &s);
        let tau = osc.torques(&s) - s.bias;
        assert!((tau[0] - 2.0 * 150.0 * 0.05).abs() < 1e-9, "{tau}");
        assert!(tau.iter().skip(1).all(|t| t.abs() < 1e-9), "{tau}");
    }

    #[test]
    fn a_yaw_step_rotates_the_goal_and_the_error_is_its_axis_angle_for_small_angles() {
        let s = state();
        let mut osc = Osc::new(OscConfig::default(), &s);
        // 0.02 of the 0.5 rad range: a 0.01 rad yaw step.
        osc.set_goal(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.02], &s);
        let err = orientation_error(&osc.goal_ori, &s.ee_ori);
        assert!((err - Vector3::new(0.0, 0.0, (0.01f64).sin())).norm() < 1e-12, "{err}");
        // A zero rotation afterwards keeps the rotated goal.
        let before = osc.goal_ori;
        osc.set_goal(&[0.0; 6], &s);
        assert_eq!(osc.goal_ori, before);
    }

    #[test]
    fn posture_error_acts_only_in_the_null_space() {
        let mut s = state();
        let osc = Osc::new(OscConfig::default(), &s);
        s.q[6] += 0.1; // joint 7 is outside both Jacobians here: pure null-space motion.
        let tau = osc.torques(&s) - s.bias;
        assert!((tau[6] - 2.0 * 10.0 * -0.1).abs() < 1e-9, "{tau}");
        assert!(tau.iter().take(6).all(|t| t.abs() < 1e-9), "{tau}");
    }
}
