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
    /// Hidden layers named by a request (0: the preset's).
    pub const HIDDEN_LAYERS_OR_NONE: Bound<usize> = Bound::closed("hidden", 0, 8);
    /// Seeds of one job request (one job each).
    pub const SEEDS: Bound<usize> = Bound::closed("seeds", 1, 1000);
    /// One training seed: stored in the stores' signed 64-bit columns.
    pub const SEED: Bound<u64> = Bound::closed("seeds", 0, super::STORED_U64_MAX);
    /// Datasets one job trains on together.
    pub const DATASET_IDS: Bound<usize> = Bound::closed("dataset_ids", 1, 100);
    /// The rate of the actor's Polyak average per actor step (0: no average).
    pub const ACTOR_POLYAK: Bound<f64> = Bound::closed("actor_polyak", 0.0, 1.0);
    /// Critic updates per actor update.
    pub const ACTOR_EVERY: Bound<usize> = Bound::closed("actor_every", 1, 1000);
    /// beta of the confidence-weighted behaviour-cloning term (0: none).
    pub const BC_WEIGHT: Bound<f64> = Bound::closed("bc_weight", 0.0, 1000.0);
    /// lambda of the gradient penalty between expert and agent samples (0: none).
    pub const GRAD_PENALTY: Bound<f64> = Bound::closed("grad_penalty", 0.0, 1000.0);
    /// Weight of the chi-square term at the current policy's actions (0: none).
    pub const POLICY_CHI2: Bound<f64> = Bound::closed("policy_chi2", 0.0, 1000.0);
}

/// The largest unsigned number a request may store: the stores' integer columns are
/// signed 64-bit (SQLite INTEGER, PostgreSQL BIGINT).
pub const STORED_U64_MAX: u64 = i64::MAX as u64;

/// Listing jobs.
pub mod jobs {
    use super::Bound;

    /// States one List call filters by (none: every state).
    pub const LIST_STATES: Bound<usize> = Bound::closed("states", 0, 5);
    /// Jobs one List call returns (0: the default, 100).
    pub const LIST_LIMIT: Bound<u32> = Bound::closed("limit", 0, 10_000);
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
    /// First episode seed: episode i uses seed + i, which must not overflow (and stays
    /// within the stores' signed 64-bit range).
    pub const EVAL_SEED: Bound<u64> = Bound::closed("seed", 0, super::STORED_U64_MAX - 1000);
    /// Observations one Act call sends (its batch).
    pub const ACT_ROWS: Bound<usize> = Bound::closed("observations", 1, 16_384);
    /// Numbers one Act call sends: [`ACT_ROWS`] observations of at most
    /// [`crate::demos::hdf5::MAX_WIDTH`] numbers.
    pub const ACT_VALUES: Bound<usize> = Bound::closed("observations", 1, 16_384 * 512);
    /// Numbers of one Control observation.
    pub const CONTROL_VALUES: Bound<usize> = Bound::closed("values", 1, 512);
    /// Transitions one RecoverReward call sends.
    pub const REWARD_ROWS: Bound<usize> = Bound::closed("transitions.observations", 1, 65_536);
    /// Numbers of each of its arrays.
    pub const REWARD_VALUES: Bound<usize> =
        Bound::closed("transitions.observations", 1, 65_536 * 512);
    /// A Control stream's declared rate, ticks a second (0: not given).
    pub const CONTROL_RATE: Bound<f64> = Bound::closed("open.rate_hz", 0.0, 10_000.0);
    /// A Control stream's tick counter (echoed back).
    pub const TICK: Bound<u64> = Bound::closed("tick", 0, super::STORED_U64_MAX);
}

/// Datasets: generating, combining.
pub mod datasets {
    use super::Bound;

    /// Trajectories one Generate call may ask for.
    pub const GENERATE_COUNT: Bound<u32> = Bound::closed("count", 1, 1000);
    /// Generate's first episode seed: the demonstrator may draw up to 20 episodes per
    /// trajectory kept (plus 100), at seeds seed, seed + 1, ..., which must not overflow.
    pub const GENERATE_SEED: Bound<u64> =
        Bound::closed("seed", 0, super::STORED_U64_MAX - 20 * 1000 - 100);
    /// A combination's sampling seed (stored with it).
    pub const COMBINE_SEED: Bound<u64> = Bound::closed("seed", 0, super::STORED_U64_MAX);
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
    /// Values of one grid axis (algorithms, dataset_ids, theta_n_deg, seeds); the grid as a
    /// whole is bounded by [`crate::jobs::sweep::MAX_SWEEP_JOBS`].
    pub const AXIS: Bound<usize> = Bound::closed("axis", 1, 1000);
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

/// Every numeric or repeated field of every request message, by its full proto name, with
/// the bound that checks it (a test walks the proto descriptors and fails for a field this
/// table does not name, so a new field cannot arrive unbounded).
pub mod requests {
    use super::{Bound, datasets, jobs, policies, sweeps, train, video};
    use crate::bounds::confidence as conf;

    /// How one field is checked.
    #[derive(Debug, Clone, Copy)]
    pub enum Check {
        /// An id: looked up in the store (any other value is NOT_FOUND).
        Id,
        /// An enum: an unknown number is INVALID_ARGUMENT.
        Enum,
        /// A flag.
        Flag,
        /// A number in range.
        U64(Bound<u64>),
        U32(Bound<u32>),
        F64(Bound<f64>),
        F32(Bound<f32>),
        /// Each element of a repeated field of strings: a name from a fixed list.
        Name,
        /// A size in the request that must agree with something else (the policy's
        /// observation width, the dataset's trajectories, the limits of an upload) and is
        /// checked there; the message size bounds it first.
        Checked(&'static str),
    }

    /// One field: its element check and, for a repeated field, the bound on its count.
    #[derive(Debug, Clone, Copy)]
    pub struct Field {
        pub name: &'static str,
        pub check: Check,
        pub count: Option<Bound<usize>>,
    }

    const fn one(name: &'static str, check: Check) -> Field {
        Field { name, check, count: None }
    }

    const fn many(name: &'static str, check: Check, count: Bound<usize>) -> Field {
        Field { name, check, count: Some(count) }
    }

    /// Counts that the message size and the dataset limits bound (an upload's arrays are
    /// checked against `--max-trajectory-length` and the env's widths).
    const UPLOADED: Bound<usize> = Bound::closed("trajectories", 0, usize::MAX);

    use Check::*;
    pub const FIELDS: &[Field] = &[
        // Datasets
        one("ciql.v1.GetDatasetRequest.id", Id),
        one("ciql.v1.DeleteDatasetRequest.id", Id),
        one("ciql.v1.UploadHeader.format", Enum),
        many(
            "ciql.v1.Trajectory.observations",
            Checked("finite, within policies::OBSERVATION, T + 1 rows of the env's width"),
            UPLOADED,
        ),
        many(
            "ciql.v1.Trajectory.actions",
            Checked("finite, within policies::ACTION, T rows of the env's width"),
            UPLOADED,
        ),
        many("ciql.v1.Trajectory.rewards", Checked("finite, T of them"), UPLOADED),
        many("ciql.v1.Trajectory.labels", Flag, UPLOADED),
        one("ciql.v1.ScoreRequest.dataset_id", Id),
        one("ciql.v1.ScoreRequest.include_weights", Flag),
        many("ciql.v1.CombineRequest.dataset_ids", Id, datasets::COMBINE_PARTS),
        one("ciql.v1.CombineRequest.total", U32(datasets::COMBINE_TOTAL)),
        one("ciql.v1.CombineRequest.seed", U64(datasets::COMBINE_SEED)),
        one("ciql.v1.GenerateRequest.count", U32(datasets::GENERATE_COUNT)),
        one("ciql.v1.GenerateRequest.seed", U64(datasets::GENERATE_SEED)),
        one("ciql.v1.RenderDatasetRequest.dataset_id", Id),
        many(
            "ciql.v1.RenderDatasetRequest.trajectories",
            Checked("positions within the dataset, each once"),
            video::TRAJECTORIES,
        ),
        many("ciql.v1.VideoOptions.cameras", Name, video::CAMERAS),
        // Jobs
        many("ciql.v1.CreateJobRequest.dataset_ids", Id, train::DATASET_IDS),
        many("ciql.v1.CreateJobRequest.seeds", U64(train::SEED), train::SEEDS),
        one("ciql.v1.GetJobRequest.id", Id),
        one("ciql.v1.CancelJobRequest.id", Id),
        one("ciql.v1.HoldJobRequest.id", Id),
        one("ciql.v1.ReleaseJobRequest.id", Id),
        one("ciql.v1.WatchJobRequest.id", Id),
        one("ciql.v1.WatchJobRequest.after_seq", Checked("not negative")),
        many("ciql.v1.ListJobsRequest.states", Enum, jobs::LIST_STATES),
        one("ciql.v1.ListJobsRequest.dataset_id", Id),
        one("ciql.v1.ListJobsRequest.limit", U32(jobs::LIST_LIMIT)),
        // Training settings (TrainSettings, shared by jobs and sweeps)
        one("ciql.v1.TrainSettings.updates", Checked("train::UPDATES, as usize")),
        one("ciql.v1.TrainSettings.batch", Checked("train::BATCH, as usize")),
        many(
            "ciql.v1.TrainSettings.hidden",
            Checked("train::HIDDEN_WIDTH each"),
            train::HIDDEN_LAYERS_OR_NONE,
        ),
        one("ciql.v1.TrainSettings.critic_lr", F64(train::CRITIC_LR)),
        one("ciql.v1.TrainSettings.actor_lr", F64(train::ACTOR_LR)),
        one("ciql.v1.TrainSettings.alpha_ent", F64(train::ALPHA_ENT)),
        one("ciql.v1.TrainSettings.gamma", F64(train::GAMMA)),
        one("ciql.v1.TrainSettings.tau", F64(train::TAU)),
        one("ciql.v1.TrainSettings.learn_temperature", Flag),
        one("ciql.v1.TrainSettings.twin_critic", Flag),
        one("ciql.v1.TrainSettings.warmup_steps", Checked("train::WARMUP_STEPS, as usize")),
        one(
            "ciql.v1.TrainSettings.env_steps_per_update",
            Checked("train::ENV_STEPS_PER_UPDATE, as usize"),
        ),
        one("ciql.v1.TrainSettings.agent_buffer", Checked("train::AGENT_BUFFER, as usize")),
        one("ciql.v1.TrainSettings.train_horizon", Checked("train::TRAIN_HORIZON, as usize")),
        one("ciql.v1.TrainSettings.checkpoint_every", Checked("train::CHECKPOINT_EVERY, as usize")),
        one("ciql.v1.TrainSettings.report_every", U64(train::REPORT_EVERY)),
        one("ciql.v1.TrainSettings.lambda_min", F64(train::LAMBDA_MIN)),
        one("ciql.v1.TrainSettings.lr_end_factor", F64(train::LR_END_FACTOR)),
        one("ciql.v1.TrainSettings.overlap", Flag),
        one("ciql.v1.TrainSettings.screen_every", Checked("train::SCREEN_EVERY, as usize")),
        one("ciql.v1.TrainSettings.screen_episodes", Checked("train::SCREEN_EPISODES, as usize")),
        one("ciql.v1.TrainSettings.screen_horizon", Checked("train::SCREEN_HORIZON, as usize")),
        one("ciql.v1.TrainSettings.keep_top", Checked("train::KEEP_TOP, as usize")),
        one("ciql.v1.TrainSettings.test_episodes", Checked("train::TEST_EPISODES, as usize")),
        one("ciql.v1.TrainSettings.test_seeds", Checked("train::TEST_SEEDS, as usize")),
        one("ciql.v1.TrainSettings.test_horizon", Checked("train::TEST_HORIZON, as usize")),
        one("ciql.v1.TrainSettings.distinct_agent_batches", Flag),
        one("ciql.v1.TrainSettings.lr_decay_updates", Checked("train::LR_DECAY_UPDATES, as usize")),
        one("ciql.v1.TrainSettings.patience", Checked("train::PATIENCE, as usize")),
        one("ciql.v1.TrainSettings.actor_polyak", F64(train::ACTOR_POLYAK)),
        one("ciql.v1.TrainSettings.actor_every", Checked("train::ACTOR_EVERY, as usize")),
        one("ciql.v1.TrainSettings.bc_weight", F64(train::BC_WEIGHT)),
        one("ciql.v1.TrainSettings.grad_penalty", F64(train::GRAD_PENALTY)),
        one("ciql.v1.TrainSettings.policy_chi2", F64(train::POLICY_CHI2)),
        one("ciql.v1.TrainSettings.bounded_q", Flag),
        one("ciql.v1.TrainSettings.obs_norm", Flag),
        one("ciql.v1.ConfidenceParams.theta_n_deg", F64(conf::THETA_N_DEG)),
        one("ciql.v1.ConfidenceParams.mu", F64(conf::MU)),
        one("ciql.v1.ConfidenceParams.epsilon", F64(conf::EPSILON)),
        one("ciql.v1.ConfidenceParams.actuator_weight", F64(conf::ACTUATOR_WEIGHT)),
        one("ciql.v1.ConfidenceParams.actuator_radius", F64(conf::ACTUATOR_RADIUS)),
        // Sweeps
        many("ciql.v1.CreateSweepRequest.algorithms", Name, sweeps::AXIS),
        many("ciql.v1.CreateSweepRequest.dataset_ids", Id, sweeps::AXIS),
        many("ciql.v1.CreateSweepRequest.theta_n_deg", F64(conf::THETA_N_DEG), sweeps::AXIS),
        many("ciql.v1.CreateSweepRequest.seeds", U64(train::SEED), sweeps::AXIS),
        one("ciql.v1.GetSweepRequest.id", Id),
        many("ciql.v1.ReportSweepsRequest.ids", Id, sweeps::REPORT_SWEEPS),
        // Policies
        one("ciql.v1.GetPolicyRequest.id", Id),
        one("ciql.v1.ListPoliciesRequest.job_id", Id),
        one("ciql.v1.ActRequest.policy_id", Id),
        many("ciql.v1.ActRequest.observations", F32(policies::OBSERVATION), policies::ACT_VALUES),
        one("ciql.v1.ActRequest.sample", Flag),
        one("ciql.v1.ControlOpen.policy_id", Id),
        one("ciql.v1.ControlOpen.sample", Flag),
        one("ciql.v1.ControlOpen.rate_hz", F64(policies::CONTROL_RATE)),
        one("ciql.v1.ControlObservation.tick", U64(policies::TICK)),
        many(
            "ciql.v1.ControlObservation.values",
            F32(policies::OBSERVATION),
            policies::CONTROL_VALUES,
        ),
        one("ciql.v1.RecoverRewardRequest.policy_id", Id),
        one("ciql.v1.RecoverRewardRequest.dataset_id", Id),
        many(
            "ciql.v1.Transitions.observations",
            F32(policies::OBSERVATION),
            policies::REWARD_VALUES,
        ),
        many("ciql.v1.Transitions.actions", F32(policies::ACTION), policies::REWARD_VALUES),
        many(
            "ciql.v1.Transitions.next_observations",
            F32(policies::OBSERVATION),
            policies::REWARD_VALUES,
        ),
        one("ciql.v1.EvaluateRequest.policy_id", Id),
        one("ciql.v1.EvaluateRequest.episodes", U32(policies::EVAL_EPISODES)),
        one("ciql.v1.EvaluateRequest.seed", U64(policies::EVAL_SEED)),
        one("ciql.v1.EvaluateRequest.horizon", U32(policies::EVAL_HORIZON)),
        one("ciql.v1.ExportPolicyRequest.policy_id", Id),
        one("ciql.v1.ExportPolicyRequest.reward", Flag),
        one("ciql.v1.RenderPolicyRequest.policy_id", Id),
        one("ciql.v1.RenderPolicyRequest.episodes", U32(video::EPISODES)),
        one("ciql.v1.RenderPolicyRequest.seed", U64(policies::EVAL_SEED)),
        one("ciql.v1.RenderPolicyRequest.horizon", U32(video::HORIZON)),
    ];

    /// The entry for `name`, if the table has one.
    pub fn field(name: &str) -> Option<&'static Field> {
        FIELDS.iter().find(|f| f.name == name)
    }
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

    /// Every numeric or repeated field of every message a method takes (and of the
    /// messages inside them) is named in [`requests::FIELDS`], and every entry names a field
    /// that exists; unsigned bounds fit the stores' signed 64-bit columns.
    #[test]
    fn every_request_field_is_bounded_in_the_table() {
        use prost::Message as _;
        use prost_types::field_descriptor_proto::{Label, Type};
        let set = prost_types::FileDescriptorSet::decode(ciql_proto::v1::FILE_DESCRIPTOR_SET)
            .expect("the compiled descriptors decode");
        let mut messages = std::collections::HashMap::new();
        fn collect<'a>(
            prefix: &str,
            m: &'a prost_types::DescriptorProto,
            out: &mut std::collections::HashMap<String, &'a prost_types::DescriptorProto>,
        ) {
            let name = format!("{prefix}.{}", m.name());
            for n in &m.nested_type {
                collect(&name, n, out);
            }
            out.insert(name, m);
        }
        let mut inputs = Vec::new();
        for file in &set.file {
            for m in &file.message_type {
                collect(&format!(".{}", file.package()), m, &mut messages);
            }
            for s in &file.service {
                inputs.extend(s.method.iter().map(|m| m.input_type().to_owned()));
            }
        }
        let (mut seen, mut missing, mut named) = (Vec::new(), Vec::new(), Vec::new());
        while let Some(t) = inputs.pop() {
            if seen.contains(&t) {
                continue;
            }
            let Some(m) = messages.get(&t) else { continue };
            seen.push(t.clone());
            for f in &m.field {
                let full = format!("{}.{}", &t[1..], f.name());
                let repeated = f.label() == Label::Repeated;
                let scalar = !matches!(f.r#type(), Type::Message | Type::String | Type::Bytes);
                if f.r#type() == Type::Message {
                    inputs.push(f.type_name().to_owned());
                }
                if !(scalar || repeated) {
                    continue;
                }
                named.push(full.clone());
                match requests::field(&full) {
                    None => missing.push(full),
                    Some(entry) => assert_eq!(
                        entry.count.is_some(),
                        repeated,
                        "{full}: a repeated field has a count bound, a single one none"
                    ),
                }
            }
        }
        assert!(missing.is_empty(), "request fields the bounds table does not name: {missing:?}");
        for entry in requests::FIELDS {
            assert!(named.iter().any(|n| n == entry.name), "{} is not a request field", entry.name);
            if let requests::Check::U64(b) = entry.check {
                assert!(
                    b.max <= STORED_U64_MAX,
                    "{}: {} does not fit a signed column",
                    entry.name,
                    b
                );
            }
        }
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
