//! The Robotiq 140 gripper command as robosuite applies it: every physics step the target
//! moves toward closed (+1) or open (-1) by `speed` times the sign of the command, opposite
//! signs for the two fingers, clipped to [-1, 1], then mapped linearly onto the two finger
//! actuators' control ranges (robosuite `Robotiq140Gripper.format_action`, `grip_action`).

/// Target increment per physics step in robosuite 1.2.0, the version the human data were
/// recorded with (1.5.2 uses 0.2; see docs/method.md, section 8).
pub const SPEED_ROBOSUITE_1_2: f64 = 0.01;

/// The gripper's command state, which MuJoCo's state vector does not hold.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gripper {
    /// Per physics step increment of the normalised target.
    pub speed: f64,
    /// Normalised targets of the two finger actuators, each in [-1, 1].
    pub target: [f64; 2],
}

impl Gripper {
    /// A gripper whose target is mid-range, as robosuite's is when the model is built.
    pub fn new(speed: f64) -> Self {
        Self { speed, target: [0.0, 0.0] }
    }

    /// A gripper whose target holds finger 1 where it is now: for starting from a recorded
    /// state, whose command history is unknown (`finger_position` in radians, `range` the
    /// finger_1 actuator's control range).
    pub fn holding(speed: f64, finger_position: f64, range: [f64; 2]) -> Self {
        let bias = 0.5 * (range[0] + range[1]);
        let weight = 0.5 * (range[1] - range[0]);
        let t = ((finger_position - bias) / weight).clamp(-1.0, 1.0);
        Self { speed, target: [t, -t] }
    }

    /// Advances the target by one physics step for `command` (> 0 closes, < 0 opens, 0
    /// holds) and returns the two actuator controls for the given control ranges.
    pub fn step(&mut self, command: f64, ranges: &[[f64; 2]; 2]) -> [f64; 2] {
        let sign = if command > 0.0 {
            1.0
        } else if command < 0.0 {
            -1.0
        } else {
            0.0
        };
        self.target[0] = (self.target[0] + self.speed * sign).clamp(-1.0, 1.0);
        self.target[1] = (self.target[1] - self.speed * sign).clamp(-1.0, 1.0);
        std::array::from_fn(|i| {
            let [low, high] = ranges[i];
            0.5 * (high + low) + 0.5 * (high - low) * self.target[i]
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const RANGES: [[f64; 2]; 2] = [[0.0, 0.7], [-0.7, 0.0]];

    #[test]
    fn closing_moves_both_fingers_toward_their_closed_ends_by_speed() {
        let mut g = Gripper::new(0.01);
        let ctrl = g.step(1.0, &RANGES);
        assert_eq!(g.target, [0.01, -0.01]);
        assert!((ctrl[0] - (0.35 + 0.35 * 0.01)).abs() < 1e-15);
        assert!((ctrl[1] - (-0.35 - 0.35 * 0.01)).abs() < 1e-15);
    }

    #[test]
    fn the_target_saturates_and_the_magnitude_of_the_command_does_not_matter() {
        let mut g = Gripper::new(0.2);
        for _ in 0..10 {
            g.step(0.3, &RANGES);
        }
        assert_eq!(g.target, [1.0, -1.0]);
        assert_eq!(g.step(0.0, &RANGES), [0.7, -0.7]);
        assert_eq!(g.step(-5.0, &RANGES)[0], 0.35 + 0.35 * 0.8);
    }

    #[test]
    fn holding_maps_the_finger_position_back_to_its_target() {
        let g = Gripper::holding(0.01, 0.525, RANGES[0]);
        assert!((g.target[0] - 0.5).abs() < 1e-12 && (g.target[1] + 0.5).abs() < 1e-12);
    }
}
