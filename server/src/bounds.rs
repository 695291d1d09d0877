//! The range of every number a request may set, in one table. Requests become domain values
//! in `api::convert` and the handlers; the domain types check themselves against these
//! bounds (`TrainConfig::validate`, `ConfidenceParams::validate`, ...), so a value out of
//! range is refused the same way wherever it comes from (gRPC, `ciqld train`, a stored job).
//!
//! The bounds are what the product supports, not what one machine can afford: memory is
//! checked separately (`TrainConfig::estimated_memory_bytes` against `--max-job-memory`).
//! README.md's "Limits" table lists them; keep the two in step.
use std::fmt;

use crate::error::{Error, Result};

/// The allowed values of one numeric setting: `min..=max`, either end possibly open.
/// NaN is outside every bound (every comparison with it is false).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bound<T> {
    /// The setting's name as the request spells it (e.g. `batch`); errors name it.
    pub field: &'static str,
    pub min: T,
    pub max: T,
    /// `min` itself is excluded: (min, max].
    pub min_open: bool,
    /// `max` itself is excluded: [min, max).
    pub max_open: bool,
}

impl<T: Copy + PartialOrd + fmt::Display> Bound<T> {
    /// [min, max].
    pub const fn closed(field: &'static str, min: T, max: T) -> Self {
        Self { field, min, max, min_open: false, max_open: false }
    }

    /// (min, max]: for rates and factors that must be positive.
    pub const fn above(field: &'static str, min: T, max: T) -> Self {
        Self { field, min, max, min_open: true, max_open: false }
    }

    /// [min, max).
    pub const fn below(field: &'static str, min: T, max: T) -> Self {
        Self { field, min, max, min_open: false, max_open: true }
    }

    pub fn contains(&self, v: T) -> bool {
        let low = if self.min_open { v > self.min } else { v >= self.min };
        let high = if self.max_open { v < self.max } else { v <= self.max };
        low && high
    }

    /// `v` if it is inside, else INVALID_ARGUMENT naming the field and the range.
    pub fn check(&self, v: T) -> Result<T> {
        self.check_as(self.field, v)
    }

    /// The same check with another field path (an element, `hidden[2]`).
    pub fn check_as(&self, field: &str, v: T) -> Result<T> {
        if self.contains(v) {
            Ok(v)
        } else {
            Err(Error::invalid(field, format!("{v} is outside {self}")))
        }
    }
}

impl<T: fmt::Display> fmt::Display for Bound<T> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let (open, close) =
            (if self.min_open { '(' } else { '[' }, if self.max_open { ')' } else { ']' });
        write!(f, "{open}{}, {}{close}", self.min, self.max)
    }
}

/// A training job's settings (`TrainSettings`, `ciqld train`).
pub mod train {
    use super::Bound;

    /// Transitions per batch, expert and agent each (the paper: 1024).
    pub const BATCH: Bound<usize> = Bound::closed("batch", 1, 8192);
    /// Hidden layers of the actor and the critic.
    pub const HIDDEN_LAYERS: Bound<usize> = Bound::closed("hidden", 1, 8);
    /// Units in each hidden layer.
    pub const HIDDEN_WIDTH: Bound<i64> = Bound::closed("hidden", 1, 4096);
    pub const CRITIC_LR: Bound<f64> = Bound::above("critic_lr", 0.0, 1.0);
    pub const ACTOR_LR: Bound<f64> = Bound::above("actor_lr", 0.0, 1.0);
    /// The entropy temperature (its initial value when learned).
    pub const ALPHA_ENT: Bound<f64> = Bound::above("alpha_ent", 0.0, 100.0);
    pub const GAMMA: Bound<f64> = Bound::below("gamma", 0.0, 1.0);
    pub const TAU: Bound<f64> = Bound::above("tau", 0.0, 1.0);
    /// CIQL-A's floor on lambda, the mean confidence.
    pub const LAMBDA_MIN: Bound<f64> = Bound::closed("lambda_min", 0.0, 1.0);
    /// Each end of the actor's log standard deviation.
    pub const LOG_STD: Bound<f64> = Bound::closed("log_std_bounds", -20.0, 5.0);
    /// The budget (the paper: 500 000).
    pub const UPDATES: Bound<usize> = Bound::closed("updates", 1, 100_000_000);
    pub const ENV_STEPS_PER_UPDATE: Bound<usize> = Bound::closed("env_steps_per_update", 1, 1000);
    pub const WARMUP_STEPS: Bound<usize> = Bound::closed("warmup_steps", 0, 10_000_000);
    /// Agent buffer capacity, transitions (the paper: 50 000).
    pub const AGENT_BUFFER: Bound<usize> = Bound::closed("agent_buffer", 1, 10_000_000);
    /// Episode length while collecting, actions.
    pub const TRAIN_HORIZON: Bound<usize> = Bound::closed("train_horizon", 1, 100_000);
    /// 0: no screening (only the last checkpoint is tested).
    pub const SCREEN_EVERY: Bound<usize> = Bound::closed("screen_every", 0, 100_000_000);
    /// 0: no screening.
    pub const SCREEN_EPISODES: Bound<usize> = Bound::closed("screen_episodes", 0, 1000);
    pub const SCREEN_HORIZON: Bound<usize> = Bound::closed("screen_horizon", 1, 10_000);
    /// Checkpoints kept by screening score (0: none, only the last).
    pub const KEEP_TOP: Bound<usize> = Bound::closed("keep_top", 0, 100);
    /// Updates without a better screening before the run stops early (0: never).
    pub const PATIENCE: Bound<usize> = Bound::closed("patience", 0, 100_000_000);
    /// Re-test episodes per test seed (0: no re-test).
    pub const TEST_EPISODES: Bound<usize> = Bound::closed("test_episodes", 0, 10_000);
    pub const TEST_SEEDS: Bound<usize> = Bound::closed("test_seeds", 1, 100);
    pub const TEST_HORIZON: Bound<usize> = Bound::closed("test_horizon", 1, 10_000);
    /// 0: save the whole run only when stopped.
    pub const CHECKPOINT_EVERY: Bound<usize> = Bound::closed("checkpoint_every", 0, 100_000_000);
    pub const REPORT_EVERY: Bound<u64> = Bound::closed("report_every", 1, 100_000_000);
    pub const LR_END_FACTOR: Bound<f64> = Bound::above("lr_end_factor", 0.0, 1.0);
    /// 0: the decay lasts the whole run.
    pub const LR_DECAY_UPDATES: Bound<usize> = Bound::closed("lr_decay_updates", 0, 100_000_000);
    /// Seeds of one job request (one job each).
    pub const SEEDS: Bound<usize> = Bound::closed("seeds", 1, 1000);
}

/// Confidence scoring (`ConfidenceParams`).
pub mod confidence {
    use super::Bound;

    /// The noise angle theta_n, degrees.
    pub const THETA_N_DEG: Bound<f64> = Bound::above("theta_n_deg", 0.0, 180.0);
    /// The sigmoid's sharpness mu.
    pub const MU: Bound<f64> = Bound::above("mu", 0.0, 1000.0);
    /// The sigmoid's value at half the noise angle (another way to give mu).
    pub const EPSILON: Bound<f64> =
        Bound { field: "epsilon", min: 0.5, max: 1.0, min_open: true, max_open: true };
    /// The actuator stage's weights.
    pub const ACTUATOR_WEIGHT: Bound<f64> = Bound::closed("actuator_weight", 1.0, 2.0);
    /// The distance rule's radius, metres.
    pub const ACTUATOR_RADIUS: Bound<f64> = Bound::above("actuator_radius", 0.0, 10.0);
}

/// Policies: acting, evaluating.
pub mod policies {
    use super::Bound;

    /// Every number of an observation sent to Act, Control or RecoverReward. The Lift
    /// observation is positions (metres), quaternions, joint angles (radians) and gripper
    /// widths: all within a few units; far larger values are a caller's bug and would
    /// overflow the networks' float32 arithmetic.
    pub const OBSERVATION: Bound<f32> = Bound::closed("observations", -1.0e6, 1.0e6);
    /// Actions of RecoverReward's transitions (the controller takes [-1, 1]).
    pub const ACTION: Bound<f32> = Bound::closed("actions", -1.0e6, 1.0e6);
    pub const EVAL_EPISODES: Bound<u32> = Bound::closed("episodes", 1, 1000);
    /// Evaluation episode length, actions.
    pub const EVAL_HORIZON: Bound<u32> = Bound::closed("horizon", 1, 10_000);
    /// First episode seed: episode i uses seed + i, which must not overflow.
    pub const EVAL_SEED: Bound<u64> = Bound::closed("seed", 0, u64::MAX - 1000);
}

/// Datasets: generating, combining.
pub mod datasets {
    use super::Bound;

    /// Trajectories one Generate call may ask for.
    pub const GENERATE_COUNT: Bound<u32> = Bound::closed("count", 1, 1000);
    /// Generate's first episode seed: the demonstrator may draw up to 20 episodes per
    /// trajectory kept (plus 100), at seeds seed, seed + 1, ..., which must not overflow.
    pub const GENERATE_SEED: Bound<u64> = Bound::closed("seed", 0, u64::MAX - 20 * 1000 - 100);
    /// Trajectories a combination takes (0: every trajectory of every part).
    pub const COMBINE_TOTAL: Bound<u32> = Bound::closed("total", 0, 100_000);
    /// Datasets one combination names.
    pub const COMBINE_PARTS: Bound<usize> = Bound::closed("dataset_ids", 1, 100);
}

/// Sweeps: their reports.
pub mod sweeps {
    use super::Bound;

    /// Sweeps one report pools (their jobs together at most
    /// [`crate::jobs::sweep::MAX_SWEEP_JOBS`]).
    pub const REPORT_SWEEPS: Bound<usize> = Bound::closed("ids", 1, 20);
}

/// Videos: a policy's rollouts, a dataset's replays.
pub mod video {
    use super::Bound;

    /// Episodes one Render call records (each is rendered, a few seconds of CPU a second of
    /// video with Mesa's software renderer).
    pub const EPISODES: Bound<u32> = Bound::closed("episodes", 1, 20);
    /// Actions per recorded episode.
    pub const HORIZON: Bound<u32> = Bound::closed("horizon", 1, 1000);
    /// Trajectories one dataset Render call replays.
    pub const TRAJECTORIES: Bound<usize> = Bound::closed("trajectories", 1, 20);
    /// Cameras side by side.
    pub const CAMERAS: Bound<usize> = Bound::closed("cameras", 1, 2);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ends_are_open_or_closed_and_nan_is_outside() {
        let b = Bound::above("x", 0.0, 1.0);
        assert!(
            !b.contains(0.0) && b.contains(1e-12) && b.contains(1.0) && !b.contains(1.0 + 1e-12)
        );
        assert!(!b.contains(f64::NAN) && !b.contains(f64::INFINITY));
        let g = Bound::below("gamma", 0.0, 1.0);
        assert!(g.contains(0.0) && !g.contains(1.0));
        assert_eq!(g.to_string(), "[0, 1)");
        assert_eq!(b.to_string(), "(0, 1]");
    }

    #[test]
    fn out_of_range_names_the_field_and_the_range() {
        match train::BATCH.check(4_294_967_295) {
            Err(Error::InvalidArgument { field, reason }) => {
                assert_eq!(field, "batch");
                assert_eq!(reason, "4294967295 is outside [1, 8192]");
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(train::BATCH.check(256).unwrap(), 256);
        assert!(
            matches!(train::HIDDEN_WIDTH.check_as("hidden[1]", 0), Err(Error::InvalidArgument { field, .. }) if field == "hidden[1]")
        );
    }

    #[test]
    fn seed_bounds_leave_room_for_the_episodes_after_them() {
        assert!(
            policies::EVAL_SEED.max.checked_add(u64::from(policies::EVAL_EPISODES.max)).is_some()
        );
        let draws = 20 * u64::from(datasets::GENERATE_COUNT.max) + 100;
        assert!(datasets::GENERATE_SEED.max.checked_add(draws).is_some());
    }
}
