//! A training run's settings ([`TrainConfig`]): the presets, every setting's bound, the
//! learning-rate schedule and the memory estimate.
use serde::{Deserialize, Serialize};
use tch::Device;

use super::confidence::ConfidenceParams;
use super::learner::LearnerConfig;
use super::objectives::Algorithm;
use super::precision::{Precision, PrecisionSetting, cpu_has_bf16};
use crate::error::Result;

/// The default preset's learning rates fall linearly to this fraction of theirs by
/// [`DEFAULT_LR_DECAY_UPDATES`] (the last update of a shorter run). Measured on human
/// Better(30), CIQL-A, 60 000 updates, the authors' protocol (docs/study.md, section 4.2):
/// re-tested best 50.5% and 70.5% on training seeds 1 and 2
/// against 47.0% and 45.5% at a constant rate in the same wall time, and better last
/// checkpoints (38.5% and 70.5% against 14.0% and 41.0%).
pub const DEFAULT_LR_END_FACTOR: f64 = 0.1;

/// The default preset's decay ends here and holds its floor after it in a longer run.
/// Measured on human data, CIQL-A, 250 000 updates, the authors' protocol (docs/study.md,
/// section 4.2), against the decay over the whole run on the same seed: Better(30)
/// 71.5% against 38.5% (seed 0) and 56.5% against 48.5% (seed 1), Better-Worse(30) 71.0%
/// against 55.0%, Worse(30) 53.5% against 71.0%: higher on three cells of four, by 10
/// points on the mean.
pub const DEFAULT_LR_DECAY_UPDATES: usize = 60_000;

/// A training run's settings. Defaults start from the paper's where they cost nothing and
/// from IQ-Learn's MuJoCo settings for the optimiser (see [`LearnerConfig`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    pub learner: LearnerConfig,
    pub confidence: ConfidenceParams,
    /// Updates to run (the budget). Paper: 5e5.
    pub updates: usize,
    /// Environment steps per update. Default 1 (paper).
    pub env_steps_per_update: usize,
    /// Environment steps before the first update. Default 2000 (paper).
    pub warmup_steps: usize,
    /// Who takes the warm-up steps. Default the initial policy (the authors' runs: "no
    /// seeding for imitation learning"); settings stored before it existed ran random.
    #[serde(default = "WarmupPolicy::legacy")]
    pub warmup_policy: WarmupPolicy,
    /// Agent buffer capacity, transitions. Default 50 000 (paper).
    pub agent_buffer: usize,
    /// Agent batches without replacement (the authors' runs). Default true; settings stored
    /// before it existed drew with replacement.
    #[serde(default)]
    pub distinct_agent_batches: bool,
    /// Episode length while collecting. Default 200 (the reference training runs).
    pub train_horizon: usize,
    /// Screen every this many updates (0: never; then only the last checkpoint is tested).
    /// Default 1000 (the authors' runs).
    #[serde(default = "ScreenDefaults::every")]
    pub screen_every: usize,
    /// Screening episodes (the same seeds every time, apart from the test's). Default 10.
    #[serde(default = "ScreenDefaults::episodes")]
    pub screen_episodes: usize,
    /// Screening episode length; the score is the lift criterion. Default 200.
    #[serde(default = "ScreenDefaults::horizon")]
    pub screen_horizon: usize,
    /// Screened checkpoints kept, by score (then grasp, then the later). Default 5.
    #[serde(default = "ScreenDefaults::keep_top")]
    pub keep_top: usize,
    /// Stop the updates once this many have passed since the best screening so far without a
    /// better one ([`protocol::patience_spent`]); the kept checkpoints and the last are then
    /// re-tested as at the end of the budget. 0: run every update. Default 0 (every preset:
    /// the Table I cells share their budget).
    #[serde(default)]
    pub patience: usize,
    /// Re-test episodes per test seed (0: no re-test; `best` is then the best screened).
    /// Default 100.
    #[serde(default = "ScreenDefaults::test_episodes")]
    pub test_episodes: usize,
    /// Test seeds: independent streams of `test_episodes` episodes each. Default 2 (the
    /// paper: 10).
    #[serde(default = "ScreenDefaults::test_seeds")]
    pub test_seeds: usize,
    /// Re-test episode length, grasp and lift criteria. Default 500 (paper).
    #[serde(default = "ScreenDefaults::test_horizon")]
    pub test_horizon: usize,
    /// Seed of the run: networks, sampling, environment episodes.
    pub seed: u64,
    /// Save the whole run (for exact resume) every this many updates, when training ends and
    /// after each re-test; 0: only when stopped (cancelled, or the server stopping). Default
    /// 10 000.
    pub checkpoint_every: usize,
    /// Both learning rates fall linearly from the preset's values at the first update to
    /// this fraction of them at update `lr_decay_updates` (PyTorch's `LinearLR` end_factor)
    /// and stay there; 1 keeps them constant. Default 0.1 (the default preset; `paper` and
    /// `iq-learn`: 1).
    #[serde(default = "one")]
    pub lr_end_factor: f64,
    /// The update at which the decay reaches `lr_end_factor` (a floor after it), or the last
    /// update where the run is shorter; 0: the last update. Default 60 000 (the default
    /// preset, [`DEFAULT_LR_DECAY_UPDATES`]); 0 in the others, where the rates are constant.
    #[serde(default)]
    pub lr_decay_updates: usize,
    /// The update's matmuls: auto (bf16 where the CPU multiplies it natively), fp32 or bf16
    /// ([`crate::learn::precision`]). Default auto.
    #[serde(default)]
    pub precision: PrecisionSetting,
    /// Step the environment on its own thread while the update runs (see [`train`]): each
    /// step's transition reaches the batches one update later. Default true.
    #[serde(default = "yes")]
    pub overlap: bool,
}

fn yes() -> bool {
    true
}

/// Who acts during the warm-up steps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum WarmupPolicy {
    /// The initial (untrained) policy, sampling as it will later: the authors' runs.
    Initial,
    /// Uniform-random actions in [-1, 1].
    Random,
}

impl WarmupPolicy {
    fn legacy() -> Self {
        Self::Random
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Initial => "initial",
            Self::Random => "random",
        }
    }

    pub fn parse(s: &str) -> Result<Self> {
        match s {
            "initial" => Ok(Self::Initial),
            "random" => Ok(Self::Random),
            other => Err(crate::error::Error::invalid(
                "warmup_policy",
                format!("{} is not one of initial, random", crate::error::quote(other)),
            )),
        }
    }
}

/// The protocol's defaults, for settings stored before it existed too.
struct ScreenDefaults;

impl ScreenDefaults {
    fn every() -> usize {
        1000
    }
    fn episodes() -> usize {
        10
    }
    fn horizon() -> usize {
        200
    }
    fn keep_top() -> usize {
        5
    }
    fn test_episodes() -> usize {
        100
    }
    fn test_seeds() -> usize {
        2
    }
    fn test_horizon() -> usize {
        500
    }
}

fn one() -> f64 {
    1.0
}

impl TrainConfig {
    /// Checks every setting against its bound in [`crate::bounds::train`] (the learner's
    /// and the confidence parameters' included).
    pub fn validate(&self) -> Result<()> {
        use crate::bounds::train as b;
        b::UPDATES.check(self.updates)?;
        b::ENV_STEPS_PER_UPDATE.check(self.env_steps_per_update)?;
        b::WARMUP_STEPS.check(self.warmup_steps)?;
        b::AGENT_BUFFER.check(self.agent_buffer)?;
        b::TRAIN_HORIZON.check(self.train_horizon)?;
        b::SCREEN_EVERY.check(self.screen_every)?;
        b::SCREEN_EPISODES.check(self.screen_episodes)?;
        b::SCREEN_HORIZON.check(self.screen_horizon)?;
        b::KEEP_TOP.check(self.keep_top)?;
        b::PATIENCE.check(self.patience)?;
        if self.patience > 0 && (self.screen_every == 0 || self.screen_episodes == 0) {
            return Err(crate::error::Error::invalid(
                "patience",
                "counts updates since the best screening: it needs screen_every and \
                 screen_episodes above 0",
            ));
        }
        b::TEST_EPISODES.check(self.test_episodes)?;
        b::TEST_SEEDS.check(self.test_seeds)?;
        b::TEST_HORIZON.check(self.test_horizon)?;
        b::CHECKPOINT_EVERY.check(self.checkpoint_every)?;
        b::LR_END_FACTOR.check(self.lr_end_factor)?;
        b::LR_DECAY_UPDATES.check(self.lr_decay_updates)?;
        self.learner.validate()?;
        self.confidence.validate().map_err(|e| e.within("confidence"))
    }

    /// Bytes a job with these settings holds at its peak, for `expert_transitions` of
    /// demonstrations of `obs`-number observations and `act`-number actions. An estimate
    /// from the parts that grow with the settings, each counted at its largest:
    /// - the demonstrations as read from the store (float64) and the expert buffer
    ///   (float32 tensors: obs, act, next_obs, done, weight);
    /// - the agent buffer (float32 obs, act, next_obs, done), twice: saving the run copies
    ///   it into tensors;
    /// - the networks: weights, gradients and two Adam moments of every parameter, and the
    ///   critic's target copy;
    /// - one update's activations: the critic sees expert and agent observations and next
    ///   observations, the actor both batches (pre-activations, activations and their
    ///   gradients of every hidden layer);
    /// - a fixed part for the simulation (the compiled scene, its data) and libtorch.
    pub fn estimated_memory_bytes(&self, obs: usize, act: usize, expert_transitions: usize) -> u64 {
        const F32: u64 = 4;
        const F64: u64 = 8;
        const FIXED: u64 = 96 << 20;
        let (o, a) = (obs as u64, act as u64);
        let row = 2 * o + a + 1;
        let demos = expert_transitions as u64 * (row * F64 + (row + 1) * F32);
        let agent = 2 * self.agent_buffer as u64 * row * F32;
        let networks = 5 * self.learner.parameter_count(obs, act) * F32;
        let widths: u64 = self.learner.hidden.iter().map(|&h| h.max(0) as u64).sum::<u64>() + o + a;
        let activations = 6 * 2 * self.learner.batch as u64 * widths * 3 * F32;
        demos + agent + networks + activations + FIXED
    }

    /// The learning-rate factor at update `step` (1-based): the decay to `lr_end_factor` over
    /// `lr_decay_updates` updates (0, or more than the run has: the whole run), held after it.
    pub fn lr_factor(&self, step: usize) -> f64 {
        let horizon = match self.lr_decay_updates {
            0 => self.updates,
            n => n.min(self.updates),
        };
        lr_scale(step, horizon, self.lr_end_factor)
    }

    /// The precision the updates run in on `device` (`auto` resolved on this CPU).
    pub fn resolved_precision(&self, device: Device) -> Precision {
        self.precision.resolve(device, cpu_has_bf16())
    }

    /// libtorch threads for the updates when the run may use `threads` cores: one fewer with
    /// overlap, whose environment thread takes one.
    pub fn update_threads(&self, threads: usize) -> usize {
        if self.overlap { threads.saturating_sub(1).max(1) } else { threads.max(1) }
    }

    /// A named preset ([`crate::learn::learner::PRESETS`]). `paper` is everything the
    /// authors' runs did: their learner ([`LearnerConfig::paper`]: batch 1024, lr 5e-6, one
    /// Q network), 500 000 updates, warm-up by the initial policy, agent batches without
    /// replacement, screening every 1000 updates and the re-test on 10 test seeds x 100
    /// episodes. `default` lowers both learning rates linearly to [`DEFAULT_LR_END_FACTOR`]
    /// of theirs over the run's first [`DEFAULT_LR_DECAY_UPDATES`] and holds them there;
    /// `iq-learn` keeps them constant. Both share the rest of
    /// [`TrainConfig::new`].
    pub fn preset(name: &str, algorithm: Algorithm) -> Result<Self> {
        let learner = LearnerConfig::preset(name, algorithm)?;
        let base = Self { learner, ..Self::new(algorithm) };
        Ok(match name {
            "paper" => Self { updates: 500_000, test_seeds: 10, ..base },
            "" | "default" => Self {
                lr_end_factor: DEFAULT_LR_END_FACTOR,
                lr_decay_updates: DEFAULT_LR_DECAY_UPDATES,
                ..base
            },
            _ => base,
        })
    }

    pub fn new(algorithm: Algorithm) -> Self {
        Self {
            learner: LearnerConfig::new(algorithm),
            confidence: ConfidenceParams::default(),
            updates: 50_000,
            env_steps_per_update: 1,
            warmup_steps: 2000,
            warmup_policy: WarmupPolicy::Initial,
            agent_buffer: 50_000,
            distinct_agent_batches: true,
            train_horizon: 200,
            screen_every: ScreenDefaults::every(),
            screen_episodes: ScreenDefaults::episodes(),
            screen_horizon: ScreenDefaults::horizon(),
            keep_top: ScreenDefaults::keep_top(),
            patience: 0,
            test_episodes: ScreenDefaults::test_episodes(),
            test_seeds: ScreenDefaults::test_seeds(),
            test_horizon: ScreenDefaults::test_horizon(),
            seed: 0,
            checkpoint_every: 10_000,
            lr_end_factor: 1.0,
            lr_decay_updates: 0,
            precision: PrecisionSetting::Auto,
            overlap: true,
        }
    }
}

/// The learning-rate factor at update `step` (1-based) of a decay that lasts `horizon`
/// updates: 1 at the first, `end` at update `horizon`, linear between, `end` after.
fn lr_scale(step: usize, horizon: usize, end: f64) -> f64 {
    if horizon <= 1 {
        return if step > 1 { end } else { 1.0 };
    }
    let t = (step.saturating_sub(1)) as f64 / (horizon - 1) as f64;
    1.0 + (end - 1.0) * t.min(1.0)
}

#[cfg(test)]
mod tests {
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use crate::learn::learner::{Learner, UpdateMetrics};

    #[test]
    fn the_learning_rate_falls_linearly_from_the_first_update_to_the_last() {
        assert_eq!(lr_scale(1, 101, 0.1), 1.0);
        assert!((lr_scale(51, 101, 0.1) - 0.55).abs() < 1e-12);
        assert!((lr_scale(101, 101, 0.1) - 0.1).abs() < 1e-12);
        assert_eq!(lr_scale(40, 101, 1.0), 1.0);
        assert_eq!(lr_scale(1, 1, 0.1), 1.0);
    }

    #[test]
    fn a_shorter_decay_holds_its_end_factor_after_it() {
        // Over 61 updates to 0.1: 1 - 0.9 * 30/60 = 0.55 at update 31, 0.1 from 61 on.
        assert!((lr_scale(31, 61, 0.1) - 0.55).abs() < 1e-12);
        assert!((lr_scale(61, 61, 0.1) - 0.1).abs() < 1e-12);
        assert!((lr_scale(250_000, 61, 0.1) - 0.1).abs() < 1e-12);
        // A one-update decay: the first update at the full rate, the floor from the second.
        assert_eq!(lr_scale(2, 1, 0.25), 0.25);
        // A run's factor: over the whole run when lr_decay_updates is 0, else over its own.
        let run =
            TrainConfig { updates: 101, lr_end_factor: 0.1, ..TrainConfig::new(Algorithm::CiqlA) };
        assert!((run.lr_factor(51) - 0.55).abs() < 1e-12);
        assert!((run.lr_factor(101) - 0.1).abs() < 1e-12);
        let floor = TrainConfig { lr_decay_updates: 61, ..run.clone() };
        assert!((floor.lr_factor(31) - 0.55).abs() < 1e-12);
        assert!((floor.lr_factor(51) - 0.1 - 0.9 * 10.0 / 60.0).abs() < 1e-12);
        assert!((floor.lr_factor(101) - 0.1).abs() < 1e-12);
        // A decay longer than the run ends with it: the default preset's 60 000 in a short run.
        let past_the_end = TrainConfig { lr_decay_updates: 60_000, ..run.clone() };
        for step in [1, 51, 101] {
            assert_eq!(past_the_end.lr_factor(step), run.lr_factor(step), "update {step}");
        }
    }

    #[test]
    fn settings_out_of_range_name_their_field() {
        let base = || TrainConfig::new(Algorithm::CiqlA);
        let cases: Vec<(TrainConfig, &str)> = vec![
            (TrainConfig { updates: 0, ..base() }, "updates"),
            (TrainConfig { env_steps_per_update: 0, ..base() }, "env_steps_per_update"),
            (TrainConfig { agent_buffer: 1_000_000_000, ..base() }, "agent_buffer"),
            (TrainConfig { test_horizon: usize::MAX, ..base() }, "test_horizon"),
            (TrainConfig { screen_episodes: 100_000, ..base() }, "screen_episodes"),
            (TrainConfig { test_seeds: 0, ..base() }, "test_seeds"),
            (TrainConfig { keep_top: 101, ..base() }, "keep_top"),
            (TrainConfig { patience: 100_000_001, ..base() }, "patience"),
            // Patience counts from screenings: none, and it could never end the run.
            (TrainConfig { patience: 1000, screen_every: 0, ..base() }, "patience"),
            (TrainConfig { patience: 1000, screen_episodes: 0, ..base() }, "patience"),
            (
                TrainConfig {
                    learner: LearnerConfig {
                        batch: 4_294_967_295,
                        ..LearnerConfig::new(Algorithm::CiqlA)
                    },
                    ..base()
                },
                "batch",
            ),
            (
                TrainConfig {
                    learner: LearnerConfig {
                        hidden: vec![256, 1 << 20],
                        ..LearnerConfig::new(Algorithm::CiqlA)
                    },
                    ..base()
                },
                "hidden[1]",
            ),
            (
                TrainConfig {
                    learner: LearnerConfig {
                        hidden: vec![8; 9],
                        ..LearnerConfig::new(Algorithm::CiqlA)
                    },
                    ..base()
                },
                "hidden",
            ),
            (
                TrainConfig {
                    learner: LearnerConfig {
                        lambda_min: f64::NAN,
                        ..LearnerConfig::new(Algorithm::CiqlA)
                    },
                    ..base()
                },
                "lambda_min",
            ),
            (
                TrainConfig {
                    learner: LearnerConfig {
                        critic_lr: f64::INFINITY,
                        ..LearnerConfig::new(Algorithm::CiqlA)
                    },
                    ..base()
                },
                "critic_lr",
            ),
        ];
        for (config, want) in cases {
            match config.validate() {
                Err(crate::error::Error::InvalidArgument { field, .. }) => assert_eq!(field, want),
                other => panic!("{want}: {other:?}"),
            }
        }
    }

    #[test]
    fn settings_stored_before_the_authors_details_load_as_what_they_ran() {
        let mut stored = serde_json::to_value(TrainConfig::new(Algorithm::CiqlE)).unwrap();
        for key in [
            "warmup_policy",
            "distinct_agent_batches",
            "screen_every",
            "screen_episodes",
            "screen_horizon",
            "keep_top",
            "test_episodes",
            "test_seeds",
            "test_horizon",
        ] {
            stored.as_object_mut().unwrap().remove(key).unwrap();
        }
        for key in ["init", "ciqle_chi2", "filter"] {
            stored["learner"].as_object_mut().unwrap().remove(key).unwrap();
        }
        stored["eval_every"] = 5000.into();
        let old: TrainConfig = serde_json::from_value(stored).unwrap();
        assert_eq!((old.warmup_policy, old.distinct_agent_batches), (WarmupPolicy::Random, false));
        use crate::learn::learner::{FilterForm, Init};
        use crate::learn::objectives::Chi2Weighting;
        assert_eq!(
            (old.learner.init, old.learner.ciqle_chi2, old.learner.filter),
            (Init::TorchDefault, Chi2Weighting::Linear, FilterForm::Binary)
        );
        // The protocol itself applies to them as to new jobs.
        let new = TrainConfig::new(Algorithm::CiqlE);
        assert_eq!(
            (old.screen_every, old.keep_top, old.test_episodes, old.test_seeds),
            (new.screen_every, new.keep_top, new.test_episodes, new.test_seeds)
        );
        assert_eq!((new.warmup_policy, new.distinct_agent_batches), (WarmupPolicy::Initial, true));
        assert_eq!(
            (new.learner.init, new.learner.ciqle_chi2, new.learner.filter),
            (Init::Orthogonal, Chi2Weighting::Squared, FilterForm::Authors)
        );
    }

    #[test]
    fn the_paper_preset_sets_what_the_authors_runs_did() {
        let p = TrainConfig::preset("paper", Algorithm::CiqlA).unwrap();
        assert_eq!(
            (p.learner.batch, p.learner.critic_lr, p.learner.actor_lr, p.learner.twin_critic),
            (1024, 5e-6, 5e-6, false)
        );
        assert_eq!(
            (
                p.updates,
                p.test_seeds,
                p.test_episodes,
                p.screen_every,
                p.screen_episodes,
                p.screen_horizon
            ),
            (500_000, 10, 100, 1000, 10, 200)
        );
        assert_eq!(
            (p.warmup_steps, p.warmup_policy, p.agent_buffer, p.distinct_agent_batches),
            (2000, WarmupPolicy::Initial, 50_000, true)
        );
        let d = TrainConfig::preset("default", Algorithm::CiqlA).unwrap();
        assert_eq!((d.learner.batch, d.updates, d.test_seeds), (256, 50_000, 2));
        // Only the default decays its learning rates (docs/study.md, section 4.2, measured it).
        assert_eq!(d.lr_end_factor, DEFAULT_LR_END_FACTOR);
        assert_eq!((d.lr_decay_updates, p.lr_decay_updates), (DEFAULT_LR_DECAY_UPDATES, 0));
        assert_eq!(TrainConfig::preset("", Algorithm::CiqlA).unwrap(), d);
        assert_eq!(p.lr_end_factor, 1.0);
        assert_eq!(TrainConfig::preset("iq-learn", Algorithm::CiqlA).unwrap().lr_end_factor, 1.0);
        assert!(TrainConfig::preset("fast", Algorithm::CiqlA).is_err());
    }

    #[test]
    fn the_filters_hard_weights_keep_the_actuator_stage_in_the_authors_form() {
        use crate::learn::learner::FilterForm;
        let w = [0.0, 0.0067, 0.5, 0.993, 1.0, 1.5];
        assert_eq!(w.map(|w| FilterForm::Authors.hard_weight(w)), [0.0, 1.0, 1.0, 1.0, 1.0, 1.5]);
        assert_eq!(w.map(|w| FilterForm::Binary.hard_weight(w)), [0.0, 1.0, 1.0, 1.0, 1.0, 1.0]);
        // lambda: 1 in the authors' form, the mean weight otherwise.
        let lambda = |filter| {
            Learner::new(
                LearnerConfig {
                    filter,
                    hidden: vec![8],
                    ..LearnerConfig::new(Algorithm::IqLearnFilter)
                },
                50,
                7,
                0.4,
                Device::Cpu,
                0,
            )
            .unwrap()
            .lambda
        };
        assert_eq!((lambda(FilterForm::Authors), lambda(FilterForm::Binary)), (1.0, 0.4));
    }

    #[test]
    fn the_memory_estimate_grows_with_the_buffer_and_the_batch() {
        let base = TrainConfig::new(Algorithm::CiqlA);
        let small = base.estimated_memory_bytes(50, 7, 20_000);
        // The default job on the human data: well under a gigabyte.
        assert!(small > 96 << 20 && small < 1 << 30, "{small}");
        let buffer = TrainConfig { agent_buffer: 10_000_000, ..base.clone() }
            .estimated_memory_bytes(50, 7, 20_000);
        // Two copies of 10 M rows of 108 float32s.
        assert!(buffer > 8_000_000_000, "{buffer}");
        let batch = TrainConfig {
            learner: LearnerConfig { batch: 8192, ..base.learner.clone() },
            ..base.clone()
        }
        .estimated_memory_bytes(50, 7, 20_000);
        assert!(batch > small);
    }

    /// A saved run's JSON (`run.json`: the environment's state, the observation, the
    /// outcome's metrics and rates) must read back bit for bit, or a resumed run is not the
    /// run: serde_json's default parser rounds some 17-digit numbers to a neighbour (this one,
    /// a critic loss of a bf16 run on an AVX512-BF16 machine, read back 1 ulp off before
    /// the workspace turned on its `float_roundtrip`).
    #[test]
    fn a_saved_runs_numbers_read_back_bit_for_bit() {
        let metrics =
            UpdateMetrics { critic_loss: 0.015140984207391739, ..UpdateMetrics::default() };
        let back: UpdateMetrics =
            serde_json::from_slice(&serde_json::to_vec(&metrics).unwrap()).unwrap();
        assert_eq!(back.critic_loss.to_bits(), metrics.critic_loss.to_bits());
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let values: Vec<f64> = (0..20_000)
            .map(|_| rng.random::<f64>() * 10f64.powi(rng.random_range(-8..8)))
            .collect();
        let back: Vec<f64> = serde_json::from_slice(&serde_json::to_vec(&values).unwrap()).unwrap();
        let off = values.iter().zip(&back).filter(|(a, b)| a.to_bits() != b.to_bits()).count();
        assert_eq!(off, 0, "{off} of {} numbers read back changed", values.len());
    }

    #[test]
    fn an_end_factor_outside_zero_to_one_names_the_field() {
        for bad in [0.0, -0.5, 1.5, f64::NAN] {
            let config = TrainConfig { lr_end_factor: bad, ..TrainConfig::new(Algorithm::CiqlA) };
            match config.validate() {
                Err(crate::error::Error::InvalidArgument { field, .. }) => {
                    assert_eq!(field, "lr_end_factor")
                }
                other => panic!("{bad}: {other:?}"),
            }
        }
        assert!(TrainConfig::new(Algorithm::CiqlA).validate().is_ok());
        let long =
            TrainConfig { lr_decay_updates: 100_000_001, ..TrainConfig::new(Algorithm::CiqlA) };
        match long.validate() {
            Err(crate::error::Error::InvalidArgument { field, .. }) => {
                assert_eq!(field, "lr_decay_updates")
            }
            other => panic!("{other:?}"),
        }
    }
}
