//! The online loop: the policy acts in the environment named by the dataset's env spec,
//! its transitions fill the agent buffer, and each update draws one expert and one agent
//! batch. Checkpoints are chosen as the authors' runs chose them (../shared/ref/CIQL.md):
//! every `screen_every` updates a cheap screening evaluation (10 episodes of 200 steps, the
//! lift criterion); the `keep_top` best screened checkpoints are kept, and at the end each
//! of them and the last is re-tested on held-out episodes (`test_seeds` x `test_episodes`,
//! horizon 500, grasp and lift); `best` is the best re-tested one. Screening scores select,
//! so they are biased upwards; only the re-test's rates are reported as the policy's. With
//! `patience`, the updates end early once that many pass without a better screening.
use std::path::Path;
use std::sync::Mutex;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::Device;

use super::buffer::{ExpertBuffer, ReplayBuffer};
use super::checkpoint::{self, Manifest};
use super::confidence::{self, ConfidenceParams};
pub use super::evaluate::{EVAL_SLOTS, Evaluation, evaluate, evaluate_until, wilson_ci95};
use super::evaluate::{to_action, to_f32};
use super::learner::{Learner, LearnerConfig, Policy, UpdateMetrics};
use super::objectives::Algorithm;
use super::precision::{Precision, PrecisionSetting, cpu_has_bf16};
use super::protocol::{self, Test};
use crate::demos::Trajectory;
use crate::error::Result;
use crate::sim::env::EnvConfig;
use crate::sim::registry::CompiledEnv;

/// The default preset's learning rates fall linearly to this fraction of theirs by
/// [`DEFAULT_LR_DECAY_UPDATES`] (the last update of a shorter run). Measured on human Better(30), CIQL-A, 60 000 updates, the authors' protocol
/// (docs/results.md, 2026-12-17): re-tested best 50.5% and 70.5% on training seeds 1 and 2
/// against 47.0% and 45.5% at a constant rate in the same wall time, and better last
/// checkpoints (38.5% and 70.5% against 14.0% and 41.0%).
pub const DEFAULT_LR_END_FACTOR: f64 = 0.1;

/// The default preset's decay ends here and holds its floor after it in a longer run.
/// Measured on human data, CIQL-A, 250 000 updates, the authors' protocol (docs/results.md,
/// 2026-12-17/18), against the decay over the whole run on the same seed: Better(30)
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

/// Progress reported while training; the callback returns false to stop (cancellation)
/// after an update and while re-testing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Progress {
    Update {
        step: usize,
        metrics: UpdateMetrics,
    },
    /// A screening evaluation; `kept`: its checkpoint is among the `keep_top` so far.
    Screened {
        step: usize,
        evaluation: Evaluation,
        kept: bool,
    },
    /// The updates stopped at `step`, `patience` past the best screening (`best_step`)
    /// without a better one; the re-tests follow.
    StoppedEarly {
        step: usize,
        best_step: usize,
    },
    /// A kept checkpoint (or the last) re-tested.
    Tested(Test),
    /// Asked every 50 steps of a re-test (nothing to record).
    Testing,
    /// `out/last`, then `out/best` (the best re-tested checkpoint), were written.
    CheckpointSaved {
        step: usize,
        best: bool,
    },
    /// The whole run was saved for resuming (`out/resume`).
    RunSaved {
        step: usize,
    },
}

/// How a run ended.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainOutcome {
    pub updates: usize,
    pub cancelled: bool,
    /// The updates stopped before the budget (`patience`); `updates` is the last one run.
    #[serde(default)]
    pub stopped_early: bool,
    pub last_metrics: UpdateMetrics,
    /// Every screening, in order.
    #[serde(alias = "evaluations")]
    pub screenings: Vec<(usize, Evaluation)>,
    /// The kept checkpoints (`out/screened/STEP`) with their screening, best first.
    #[serde(default)]
    pub kept: Vec<(usize, Evaluation)>,
    /// The re-tests done, in the order run.
    #[serde(default)]
    pub tests: Vec<Test>,
    /// The update `out/best` was taken at, and its grasp success rate: re-tested, or the
    /// screening's where nothing was re-tested.
    #[serde(default)]
    pub best_step: Option<usize>,
    pub best_grasp_success_rate: Option<f64>,
    pub mean_confidence: f64,
    /// What the updates ran in (`auto` resolved).
    #[serde(default)]
    pub precision: Precision,
    /// Whether the environment stepped beside the update.
    #[serde(default)]
    pub overlap: bool,
    /// The checkpoints this call wrote for a policy, by kind: `best` (once re-tested) then
    /// `last`, each with its digest.
    #[serde(skip)]
    pub checkpoints: Vec<(&'static str, checkpoint::Saved)>,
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

/// What, beside the learner's tensors and the replay buffer, a resumed run needs.
#[derive(Serialize, Deserialize)]
struct RunState {
    config: TrainConfig,
    step: usize,
    rng: ChaCha8Rng,
    noise: ChaCha8Rng,
    env: crate::sim::env::EnvSnapshot,
    obs: Vec<f64>,
    episode_seed: u64,
    outcome: TrainOutcome,
    /// The acting policy's noise (absent in runs saved before it had its own stream).
    #[serde(default)]
    act_noise: Option<ChaCha8Rng>,
}

const RUN_STATE: &str = "run.json";
const RUN_TENSORS: &str = "tensors.safetensors";

fn save_run(dir: &Path, state: &RunState, learner: &Learner, agent: &ReplayBuffer) -> Result<()> {
    let what = || format!("saving the run in {}", dir.display());
    checkpoint::write_folder(dir, "the saved run", |partial| {
        let mut tensors = learner.state_tensors();
        tensors.extend(agent.to_tensors());
        tch::Tensor::write_safetensors(&tensors, partial.join(RUN_TENSORS))
            .map_err(|e| crate::error::Error::native(what(), e))?;
        let json = serde_json::to_vec(state)
            .map_err(|e| crate::error::Error::Internal(anyhow::anyhow!("{}: {e}", what())))?;
        std::fs::write(partial.join(RUN_STATE), json)
            .map_err(|e| crate::error::Error::io(what(), e))
    })
}

/// Removes the half-written saves (`resume.partial`, `best.partial`, ...) in the job folder
/// `out`: a process that died while saving leaves them; the whole save before it is beside
/// them. Only the worker that holds the job calls it (another may share the folder).
pub fn remove_partial_saves_of(out: &Path) {
    let Ok(entries) = std::fs::read_dir(out) else { return };
    for entry in entries.flatten() {
        if entry.path().extension().is_some_and(|e| e == "partial") {
            let _ = std::fs::remove_dir_all(entry.path());
        }
    }
}

/// The update a run saved in `out/resume` stopped at, if one is saved there.
pub fn saved_run_step(out: &Path) -> Option<usize> {
    let bytes = std::fs::read(out.join("resume").join(RUN_STATE)).ok()?;
    let value: serde_json::Value = serde_json::from_slice(&bytes).ok()?;
    value["step"].as_u64().map(|s| s as usize)
}

fn load_run(dir: &Path) -> Result<(RunState, std::collections::HashMap<String, tch::Tensor>)> {
    let err = |e: &dyn std::fmt::Display| {
        crate::error::Error::FailedPrecondition(format!(
            "the saved run in {} does not load: {e}",
            dir.display()
        ))
    };
    let state: RunState =
        serde_json::from_slice(&std::fs::read(dir.join(RUN_STATE)).map_err(|e| err(&e))?)
            .map_err(|e| err(&e))?;
    let tensors = tch::Tensor::read_safetensors(dir.join(RUN_TENSORS))
        .map_err(|e| err(&e))?
        .into_iter()
        .collect();
    Ok((state, tensors))
}

/// The agent's side of the loop: one environment, the buffer its transitions fill, and the
/// policy it acts with (a copy of the learner's actor with a noise stream of its own, so
/// that it can step on its own thread while the learner updates).
struct Collector {
    env: crate::sim::env::Env,
    agent: ReplayBuffer,
    obs: Vec<f64>,
    episode_seed: u64,
    policy: Policy,
    noise: ChaCha8Rng,
}

impl Collector {
    /// One environment step with the policy's sampled action.
    fn step(&mut self) {
        let action = to_action(&self.policy.act_sample(&to_f32(&self.obs), &mut self.noise));
        self.push(action);
    }

    /// One environment step with a uniform-random action (warm-up).
    fn step_random(&mut self, rng: &mut ChaCha8Rng) {
        self.push(std::array::from_fn(|_| rng.random_range(-1.0..=1.0)));
    }

    fn push(&mut self, action: crate::sim::Action) {
        let step = self.env.step(&action);
        // Episodes end by truncation only: the stored transition is not terminal.
        self.agent.push(&self.obs, &action, &step.observation, false);
        if step.truncated {
            self.episode_seed += 1;
            self.obs = self.env.reset(self.episode_seed);
        } else {
            self.obs = step.observation;
        }
    }
}

/// The seed of the acting policy's noise stream, apart from the learner's.
fn act_noise_seed(seed: u64) -> u64 {
    seed ^ 0x5eed_ac75
}

/// Where a run computes: the device its networks live on and the CPU cores it may use.
#[derive(Debug, Clone, Copy)]
pub struct Compute {
    pub device: Device,
    /// Cores for libtorch and the environments (at least 1).
    pub threads: usize,
}

/// Runs a training from demonstrations; checkpoints go to `out/best` and `out/last`, the
/// whole run to `out/resume` every `checkpoint_every` updates, when training ends, after each
/// re-test (those three with `checkpoint_every` > 0) and when cancelled. With `resume`, a run
/// saved there continues exactly where it stopped (same settings required).
///
/// `compute.threads` is the number of cores the run may use. With `overlap`, each iteration samples
/// the batches, then runs update t on this thread while the environment takes its steps on
/// another (with the policy after update t-1: the one it would have used anyway); the steps'
/// transitions enter the buffer after both finish, so update t+1 is the first to see them
/// (one update later than without overlap), and the environment thread takes one of the
/// cores from libtorch (given one core, the steps run on this thread in the same order, so
/// results do not depend on the core count). Every iteration ends with nothing in flight,
/// so saves and exact resume are unchanged. Evaluations step their environments over all
/// `threads`.
pub fn train(
    compiled: &CompiledEnv,
    demos: &[Trajectory],
    config: &TrainConfig,
    compute: Compute,
    out: &Path,
    resume: bool,
    mut progress: impl FnMut(&Progress) -> bool,
) -> Result<TrainOutcome> {
    config.validate()?;
    let Compute { device, threads } = compute;
    let threads = threads.max(1);
    let precision = config.resolved_precision(device);
    tch::set_num_threads(config.update_threads(threads) as i32);
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
    let mut weights = confidence::score_demos(demos, &compiled.spec, &config.confidence)?;
    if config.learner.algorithm == Algorithm::IqLearnFilter {
        // The ablation's hard weights: 1 where theta <= theta_n (any w > 0), else 0, the
        // actuator stage's kept in the authors' form.
        for w in weights.iter_mut().flatten() {
            *w = config.learner.filter.hard_weight(*w);
        }
    }
    let expert = ExpertBuffer::new(demos, &weights, device)?;
    let mut learner = Learner::new(
        config.learner.clone(),
        compiled.spec.observation_size,
        compiled.spec.action_size,
        expert.mean_confidence,
        device,
        config.seed,
    )?
    .with_precision(precision);
    learner.set_obs_norm(expert.obs_norm());
    let mut collector = Collector {
        env: compiled
            .instance(EnvConfig { horizon: config.train_horizon, ..EnvConfig::default() })?,
        agent: ReplayBuffer::new(config.agent_buffer.max(1), compiled.spec.observation_size),
        obs: Vec::new(),
        episode_seed: config.seed.wrapping_mul(1_000_003),
        policy: learner.behaviour_policy(),
        noise: ChaCha8Rng::seed_from_u64(act_noise_seed(config.seed)),
    };
    let mut outcome = TrainOutcome {
        updates: 0,
        cancelled: false,
        stopped_early: false,
        last_metrics: UpdateMetrics::default(),
        screenings: Vec::new(),
        kept: Vec::new(),
        tests: Vec::new(),
        best_step: None,
        best_grasp_success_rate: None,
        mean_confidence: expert.mean_confidence,
        precision,
        overlap: config.overlap,
        checkpoints: Vec::new(),
    };
    let resume_dir = out.join("resume");
    let mut first_step = 1;
    if resume && resume_dir.join(RUN_STATE).exists() {
        let (state, tensors) = load_run(&resume_dir)?;
        if &state.config != config {
            return Err(crate::error::Error::FailedPrecondition(format!(
                "the run saved in {} has other settings",
                resume_dir.display()
            )));
        }
        learner.restore_state(&tensors)?;
        learner.noise = state.noise;
        learner.update_behaviour_policy(&mut collector.policy);
        if let Some(noise) = state.act_noise {
            collector.noise = noise;
        }
        collector.agent = ReplayBuffer::from_tensors(&tensors)?;
        collector.env.restore(&state.env)?;
        collector.obs = state.obs;
        collector.episode_seed = state.episode_seed;
        rng = state.rng;
        outcome =
            TrainOutcome { precision, overlap: config.overlap, cancelled: false, ..state.outcome };
        first_step = state.step + 1;
    } else {
        collector.obs = collector.env.reset(collector.episode_seed);
        for _ in 0..config.warmup_steps.max(1) {
            match config.warmup_policy {
                WarmupPolicy::Initial => collector.step(),
                WarmupPolicy::Random => collector.step_random(&mut rng),
            }
        }
    }
    // Screened checkpoints that the saved run no longer keeps (or, fresh, any left over).
    protocol::prune_screened(out, &outcome.kept);

    let manifest = |updates: usize, learner: &Learner| Manifest {
        learner: learner.config.clone(),
        env: compiled.spec.clone(),
        mean_confidence: expert.mean_confidence,
        updates,
        success_rate: None,
        tested: None,
    };
    let b = config.learner.batch;
    // Saves the whole run at `step` and reports it (the caller publishes the save on
    // [`Progress::RunSaved`]: one call does both, so that no save goes unreported).
    let save = |step: usize,
                outcome: &TrainOutcome,
                learner: &Learner,
                collector: &Collector,
                rng: &ChaCha8Rng,
                progress: &mut dyn FnMut(&Progress) -> bool| {
        let state = RunState {
            config: config.clone(),
            step,
            rng: rng.clone(),
            noise: learner.noise.clone(),
            env: collector.env.snapshot(),
            obs: collector.obs.clone(),
            episode_seed: collector.episode_seed,
            outcome: outcome.clone(),
            act_noise: Some(collector.noise.clone()),
        };
        save_run(&resume_dir, &state, learner, &collector.agent)?;
        protocol::prune_screened(out, &outcome.kept);
        progress(&Progress::RunSaved { step });
        Ok::<(), crate::error::Error>(())
    };
    // A run that stopped early and was saved (resumed into its re-test) runs no more updates.
    let last_update = if outcome.stopped_early { outcome.updates } else { config.updates };
    let env_steps = config.env_steps_per_update;
    let distinct = config.distinct_agent_batches;
    let update_threads = config.update_threads(threads);
    // Given one core, overlap keeps its order of work (batches sampled before the step) but
    // takes the steps on this thread: a second thread would only contend for the core.
    let threaded = config.overlap && threads > 1;
    let collector = Mutex::new(collector);
    let lock = || collector.lock().expect("the environment thread panicked");
    std::thread::scope(|s| -> Result<()> {
        // With overlap, one thread for the whole run steps the environment when told to (a
        // thread of its own, so libtorch's per-thread state is set up once); `done` says
        // the steps are taken. Dropping `go` (the end of the run, or an error) ends it.
        let (go, steps_asked) = std::sync::mpsc::sync_channel::<usize>(1);
        let (done_tx, done) = std::sync::mpsc::sync_channel::<()>(1);
        if threaded {
            let lock = &lock;
            s.spawn(move || {
                // One observation at a time: no libtorch thread team for it.
                tch::set_num_threads(1);
                for n in steps_asked {
                    let mut c = lock();
                    (0..n).for_each(|_| c.step());
                    drop(c);
                    if done_tx.send(()).is_err() {
                        break;
                    }
                }
            });
        }
        for step in first_step..=last_update {
            learner.set_lr_scale(config.lr_factor(step));
            let metrics = if config.overlap {
                // The batches first: the steps' transitions are for the next update.
                let (expert_batch, agent_batch) = (
                    expert.sample(&mut rng, b),
                    lock().agent.sample(&mut rng, b, distinct, device),
                );
                if threaded {
                    go.send(env_steps).expect("the environment thread runs");
                    let metrics = learner.update(&expert_batch, &agent_batch);
                    done.recv().expect("the environment thread panicked");
                    metrics
                } else {
                    let mut c = lock();
                    (0..env_steps).for_each(|_| c.step());
                    drop(c);
                    learner.update(&expert_batch, &agent_batch)
                }
            } else {
                let mut c = lock();
                (0..env_steps).for_each(|_| c.step());
                let (expert_batch, agent_batch) =
                    (expert.sample(&mut rng, b), c.agent.sample(&mut rng, b, distinct, device));
                drop(c);
                learner.update(&expert_batch, &agent_batch)
            };
            if let Some((what, value)) = metrics.non_finite() {
                return Err(crate::error::Error::Diverged(format!(
                    "training diverged at update {step}: {what} is {value} (the networks cannot recover; check the dataset's numbers and the learning rates)"
                )));
            }
            learner.update_behaviour_policy(&mut lock().policy);
            outcome.updates = step;
            outcome.last_metrics = metrics;
            if !progress(&Progress::Update { step, metrics }) {
                // Cancelled: keep the whole run so that it can resume from here.
                save(step, &outcome, &learner, &lock(), &rng, &mut progress)?;
                outcome.cancelled = true;
                break;
            }
            if config.screen_every > 0
                && step % config.screen_every == 0
                && config.screen_episodes > 0
            {
                // The batched forward of at most EVAL_SLOTS rows needs no libtorch team,
                // whose spinning threads would slow the environments stepping beside it.
                tch::set_num_threads(1);
                // The served policy: the actor's average where the learner keeps one.
                let evaluation = evaluate(
                    &learner.policy(),
                    compiled,
                    config.screen_episodes,
                    config.screen_horizon,
                    protocol::SCREEN_SEED_BASE,
                    threads,
                );
                tch::set_num_threads(update_threads as i32);
                let evaluation = evaluation?;
                outcome.screenings.push((step, evaluation));
                let kept = protocol::keep(&mut outcome.kept, step, evaluation, config.keep_top);
                if kept {
                    checkpoint::save(
                        &learner,
                        &manifest(step, &learner),
                        &protocol::screened_dir(out, step),
                    )?;
                }
                progress(&Progress::Screened { step, evaluation, kept });
                if let Some(best_step) =
                    protocol::patience_spent(&outcome.screenings, step, config.patience)
                {
                    outcome.stopped_early = true;
                    progress(&Progress::StoppedEarly { step, best_step });
                    break;
                }
            }
            if config.checkpoint_every > 0
                && step % config.checkpoint_every == 0
                && step < config.updates
            {
                save(step, &outcome, &learner, &lock(), &rng, &mut progress)?;
            }
        }
        Ok(())
    })?;
    // `last` is written when training ends or is cancelled (a cancelled job keeps it as its
    // policy); a run resumed into its re-test writes the same again.
    let last = checkpoint::save(&learner, &manifest(outcome.updates, &learner), &out.join("last"))?;
    outcome.checkpoints = vec![("last", last)];
    progress(&Progress::CheckpointSaved { step: outcome.updates, best: false });
    if outcome.cancelled {
        return Ok(outcome);
    }
    // With saves on, the whole run is saved when training ends and again after each re-test,
    // so that a server killed while re-testing resumes at the re-tests left, not at the last
    // periodic save (up to `checkpoint_every` updates and every re-test again).
    let saves = config.checkpoint_every > 0 && config.test_episodes > 0;
    if saves && first_step <= last_update {
        save(outcome.updates, &outcome, &learner, &lock(), &rng, &mut progress)?;
    }
    let progress = std::cell::RefCell::new(progress);
    let stop = || !(progress.borrow_mut())(&Progress::Testing);
    let finished =
        run_tests(compiled, config, out, &mut outcome, threads, &stop, &mut |test, outcome| {
            // Reported first: killed between the two, the test runs again (and is reported
            // twice) rather than being kept without its event.
            if !(progress.borrow_mut())(&Progress::Tested(test.clone())) {
                return Ok(false);
            }
            if saves {
                save(
                    outcome.updates,
                    outcome,
                    &learner,
                    &lock(),
                    &rng,
                    &mut *progress.borrow_mut(),
                )?;
            }
            Ok(true)
        })?;
    if !finished {
        // Stopped while re-testing: the whole run is saved at its last update, with the
        // tests done so far; resumed, it tests the rest.
        save(outcome.updates, &outcome, &learner, &lock(), &rng, &mut *progress.borrow_mut())?;
        outcome.cancelled = true;
        return Ok(outcome);
    }
    let best = choose_best(out, &mut outcome)?;
    (progress.borrow_mut())(&Progress::CheckpointSaved { step: best, best: true });
    Ok(outcome)
}

/// Re-tests each kept checkpoint (oldest first) and the last, skipping those `outcome`
/// already holds; `report` is given each test once `outcome` holds it. False when `stop` or
/// `report` asked to stop.
fn run_tests(
    compiled: &CompiledEnv,
    config: &TrainConfig,
    out: &Path,
    outcome: &mut TrainOutcome,
    threads: usize,
    stop: &dyn Fn() -> bool,
    report: &mut dyn FnMut(&Test, &TrainOutcome) -> Result<bool>,
) -> Result<bool> {
    if config.test_episodes == 0 {
        return Ok(true);
    }
    let mut todo: Vec<(usize, bool)> = outcome
        .kept
        .iter()
        .filter(|(s, _)| *s != outcome.updates)
        .map(|(s, _)| (*s, false))
        .collect();
    todo.sort_unstable();
    todo.push((outcome.updates, true));
    // One observation row per episode: no libtorch team (see the screening).
    tch::set_num_threads(1);
    for (step, last) in todo {
        if outcome.tests.iter().any(|t| t.step == step && t.last == last) {
            continue;
        }
        let dir = if last { out.join("last") } else { protocol::screened_dir(out, step) };
        let (learner, _) = checkpoint::load(&dir, Device::Cpu)?;
        let policy = learner.policy();
        let mut seeds = Vec::with_capacity(config.test_seeds);
        for s in 0..config.test_seeds {
            match evaluate_until(
                &policy,
                compiled,
                config.test_episodes,
                config.test_horizon,
                protocol::test_seed_base(s),
                threads,
                stop,
            ) {
                Ok(e) => seeds.push(e),
                Err(crate::error::Error::Cancelled) => return Ok(false),
                Err(e) => return Err(e),
            }
        }
        let test = Test { step, last, evaluation: Evaluation::pooled(&seeds), seeds };
        outcome.tests.push(test.clone());
        if !report(&test, outcome)? {
            return Ok(false);
        }
    }
    Ok(true)
}

/// Writes `out/best`: the best re-tested checkpoint, or without a re-test the best screened
/// one (else the last); returns its update.
fn choose_best(out: &Path, outcome: &mut TrainOutcome) -> Result<usize> {
    let (step, last, rate, tested) = match protocol::best_test(&outcome.tests) {
        Some(t) => (t.step, t.last, Some(t.evaluation.grasp_success_rate), Some(t.evaluation)),
        None => match outcome.kept.first() {
            Some((step, e)) => (*step, *step == outcome.updates, Some(e.grasp_success_rate), None),
            None => (outcome.updates, true, None, None),
        },
    };
    let source = if last { out.join("last") } else { protocol::screened_dir(out, step) };
    let best = checkpoint::copy_as(&source, &out.join("best"), |m| {
        m.success_rate = rate;
        m.tested = tested;
    })?;
    outcome.checkpoints.insert(0, ("best", best));
    // The last checkpoint's manifest carries its own re-test.
    if let Some(t) = outcome.tests.iter().find(|t| t.last) {
        let e = t.evaluation;
        let last = checkpoint::annotate(&out.join("last"), |m| {
            m.success_rate = Some(e.grasp_success_rate);
            m.tested = Some(e);
        })?;
        outcome.checkpoints.retain(|(kind, _)| *kind != "last");
        outcome.checkpoints.push(("last", last));
    }
    outcome.best_step = Some(step);
    outcome.best_grasp_success_rate = rate;
    Ok(step)
}

#[cfg(test)]
mod tests {
    use super::*;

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
        // Only the default decays its learning rates (docs/results.md measured it).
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

    fn lift() -> CompiledEnv {
        CompiledEnv::build("iiwa-lift-v1", 0, &crate::sim::scene::assets_dir())
            .expect("the Lift scene compiles (run `make deps` for the assets)")
    }

    /// Two scripted Better demonstrations (seed `seed`) to train on.
    fn two_scripted_demos(compiled: &CompiledEnv, seed: u64) -> Vec<Trajectory> {
        use crate::demos::scripted::{Quality, generate_set};
        generate_set(compiled, Quality::Better, 2, seed)
            .unwrap()
            .0
            .into_iter()
            .map(|d| d.obs)
            .collect()
    }

    /// A short run's settings: small networks, a few updates, saves every 10.
    fn short(overlap: bool, precision: PrecisionSetting) -> TrainConfig {
        let mut c = TrainConfig::new(Algorithm::CiqlA);
        c.learner.hidden = vec![32, 32];
        c.learner.batch = 16;
        c.updates = 30;
        c.warmup_steps = 40;
        c.screen_episodes = 0;
        c.test_episodes = 0;
        c.checkpoint_every = 10;
        c.overlap = overlap;
        c.precision = precision;
        c
    }

    #[test]
    fn a_resumed_run_ends_exactly_where_an_uninterrupted_one_does_with_and_without_overlap() {
        let compiled = lift();
        let demos = two_scripted_demos(&compiled, 0);
        for (overlap, precision) in [
            (true, PrecisionSetting::Fp32),
            (false, PrecisionSetting::Fp32),
            (true, PrecisionSetting::Bf16),
        ] {
            let config = short(overlap, precision);
            let dir = tempfile::tempdir().unwrap();
            let whole = train(
                &compiled,
                &demos,
                &config,
                Compute { device: Device::Cpu, threads: 2 },
                &dir.path().join("whole"),
                false,
                |_| true,
            )
            .unwrap();
            // Stopped (as a cancel or a server stop does) after update 17, then resumed.
            let parts = dir.path().join("parts");
            let stopped = train(
                &compiled,
                &demos,
                &config,
                Compute { device: Device::Cpu, threads: 2 },
                &parts,
                false,
                |p| !matches!(p, Progress::Update { step: 17, .. }),
            )
            .unwrap();
            assert!(stopped.cancelled && stopped.updates == 17, "{stopped:?}");
            assert_eq!(saved_run_step(&parts), Some(17));
            let resumed = train(
                &compiled,
                &demos,
                &config,
                Compute { device: Device::Cpu, threads: 2 },
                &parts,
                true,
                |_| true,
            )
            .unwrap();
            assert_eq!(resumed.updates, 30);
            assert_eq!(
                resumed.last_metrics, whole.last_metrics,
                "overlap {overlap}, {precision:?}"
            );
            for file in ["actor.safetensors", "critic.safetensors", "target.safetensors"] {
                let read = |run: &str| {
                    std::fs::read(dir.path().join(run).join("last").join(file)).unwrap()
                };
                assert!(
                    read("whole") == read("parts"),
                    "overlap {overlap}, {precision:?}: {file} differs"
                );
            }
            assert_eq!(
                (resumed.overlap, resumed.precision),
                (overlap, precision.resolve(Device::Cpu, false))
            );
        }
    }

    /// Copies folder `from` to `to` (files and folders), as a killed process leaves it.
    fn copy_tree(from: &Path, to: &Path) {
        std::fs::create_dir_all(to).unwrap();
        for entry in std::fs::read_dir(from).unwrap() {
            let entry = entry.unwrap();
            let target = to.join(entry.file_name());
            if entry.file_type().unwrap().is_dir() {
                copy_tree(&entry.path(), &target);
            } else {
                std::fs::copy(entry.path(), target).unwrap();
            }
        }
    }

    #[test]
    fn a_run_killed_while_re_testing_resumes_at_the_re_tests_it_had_left() {
        let compiled = lift();
        let demos = two_scripted_demos(&compiled, 0);
        let mut config = short(true, PrecisionSetting::Fp32);
        (config.screen_every, config.screen_episodes, config.screen_horizon) = (10, 1, 20);
        (config.keep_top, config.test_episodes, config.test_seeds, config.test_horizon) =
            (3, 1, 2, 20);
        let compute = Compute { device: Device::Cpu, threads: 2 };
        let dir = tempfile::tempdir().unwrap();
        // The whole run, its folder copied at each save after training: what a kill (no
        // chance to save) right after that save would leave.
        let mut saves_after_training = Vec::new();
        let whole =
            train(&compiled, &demos, &config, compute, &dir.path().join("whole"), false, |p| {
                if let Progress::RunSaved { step: 30 } = p {
                    let copy = dir.path().join(format!("killed-{}", saves_after_training.len()));
                    copy_tree(&dir.path().join("whole"), &copy);
                    saves_after_training.push(copy);
                }
                true
            })
            .unwrap();
        // Kept: 10, 20 and 30 (ties keep the later), 30 the last: tests at 10, 20 and the last,
        // the run saved when training ended and after each test.
        assert_eq!(whole.tests.len(), 3, "{:?}", whole.tests);
        assert_eq!(saves_after_training.len(), 4);
        for (done, killed) in saves_after_training.iter().enumerate() {
            assert_eq!(saved_run_step(killed), Some(30));
            let (mut updates, mut tested) = (0, Vec::new());
            let resumed = train(&compiled, &demos, &config, compute, killed, true, |p| {
                match p {
                    Progress::Update { .. } => updates += 1,
                    Progress::Tested(t) => tested.push(t.step),
                    _ => {}
                }
                true
            })
            .unwrap();
            // No update runs again, and only the tests not yet done, in the same order.
            let left: Vec<usize> = whole.tests[done..].iter().map(|t| t.step).collect();
            assert_eq!((updates, &tested), (0, &left), "killed after {done} tests");
            assert_eq!(resumed.tests, whole.tests, "killed after {done} tests");
            assert_eq!(resumed.best_step, whole.best_step);
            assert!(!resumed.cancelled);
        }
    }

    #[test]
    fn overlap_changes_which_transitions_an_update_sees_and_nothing_else() {
        // With and without overlap the environment takes the same actions in the same order
        // (the policy after update t-1 acts either way); only the update that first samples
        // each transition moves, so the runs differ.
        let compiled = lift();
        let demos = two_scripted_demos(&compiled, 1);
        let dir = tempfile::tempdir().unwrap();
        let run = |overlap: bool| {
            train(
                &compiled,
                &demos,
                &short(overlap, PrecisionSetting::Fp32),
                Compute { device: Device::Cpu, threads: 2 },
                &dir.path().join(overlap.to_string()),
                false,
                |_| true,
            )
            .unwrap()
        };
        let (on, off) = (run(true), run(false));
        assert!(on.overlap && !off.overlap);
        assert_ne!(on.last_metrics, off.last_metrics);
        // Given one core, overlap steps on the training thread in the same order: same run.
        let one_core = train(
            &compiled,
            &demos,
            &short(true, PrecisionSetting::Fp32),
            Compute { device: Device::Cpu, threads: 1 },
            &dir.path().join("one"),
            false,
            |_| true,
        )
        .unwrap();
        assert_eq!(one_core.last_metrics, on.last_metrics);
    }
}
