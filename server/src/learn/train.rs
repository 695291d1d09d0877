//! The online loop: the policy acts in the environment named by the dataset's env spec,
//! its transitions fill the agent buffer, and each update draws one expert and one agent
//! batch. Evaluation every N updates over K episodes keeps the best checkpoint by success.
use std::path::Path;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::Device;

use super::buffer::{ExpertBuffer, ReplayBuffer};
use super::checkpoint::{self, Manifest};
use super::confidence::{self, ConfidenceParams};
use super::learner::{Learner, LearnerConfig, UpdateMetrics};
use super::objectives::Algorithm;
use crate::demos::robosuite_hdf5::RecordedDemo;
use crate::error::Result;
use crate::sim::env::EnvConfig;
use crate::sim::registry::CompiledEnv;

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
    /// Random-action steps before the first update. Default 2000 (paper).
    pub warmup_steps: usize,
    /// Agent buffer capacity, transitions. Default 50 000 (paper).
    pub agent_buffer: usize,
    /// Episode length while collecting. Default 200 (the reference training runs).
    pub train_horizon: usize,
    /// Evaluate every this many updates (0: only at the end). Default 5000.
    pub eval_every: usize,
    /// Evaluation episodes (seeds 0..K of the evaluation stream). Default 10.
    pub eval_episodes: usize,
    /// Evaluation episode length. Default 500 (paper).
    pub eval_horizon: usize,
    /// Seed of the run: networks, sampling, environment episodes.
    pub seed: u64,
    /// Save the whole run (for exact resume) every this many updates. Default 10 000.
    pub checkpoint_every: usize,
    /// Both learning rates fall linearly from the preset's values at the first update to
    /// this fraction of them at the last (PyTorch's `LinearLR` end_factor); 1 keeps them
    /// constant. Default 1.
    #[serde(default = "one")]
    pub lr_end_factor: f64,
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
        b::EVAL_EVERY.check(self.eval_every)?;
        b::EVAL_EPISODES.check(self.eval_episodes)?;
        b::EVAL_HORIZON.check(self.eval_horizon)?;
        b::CHECKPOINT_EVERY.check(self.checkpoint_every)?;
        b::LR_END_FACTOR.check(self.lr_end_factor)?;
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

    pub fn new(algorithm: Algorithm) -> Self {
        Self {
            learner: LearnerConfig::new(algorithm),
            confidence: ConfidenceParams::default(),
            updates: 50_000,
            env_steps_per_update: 1,
            warmup_steps: 2000,
            agent_buffer: 50_000,
            train_horizon: 200,
            eval_every: 5000,
            eval_episodes: 10,
            eval_horizon: 500,
            seed: 0,
            checkpoint_every: 10_000,
            lr_end_factor: 1.0,
        }
    }
}

/// Success over evaluation episodes with deterministic actions.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Evaluation {
    pub episodes: usize,
    /// The paper's criterion: a grasp (shaped reward >= 0.45), which ends the episode.
    pub grasp_success_rate: f64,
    /// robosuite's criterion: the cube lifted 4 cm.
    pub lift_success_rate: f64,
    /// Mean actions per episode under the grasp criterion.
    pub mean_episode_length: f64,
    /// Mean robot-table touches per episode.
    pub mean_table_touches: f64,
}

/// The 95% Wilson score interval of `successes` in `n` Bernoulli trials, (low, high):
/// centre (p + z^2/2n) / (1 + z^2/n), half-width z sqrt(p(1-p)/n + z^2/4n^2) / (1 + z^2/n),
/// z = 1.959964 (the 97.5% normal quantile). Unlike the normal approximation it stays in
/// [0, 1] and is not empty at 0 or n successes. (0, 1) for no trials.
pub fn wilson_ci95(successes: usize, n: usize) -> (f64, f64) {
    const Z: f64 = 1.959_963_984_540_054;
    if n == 0 {
        return (0.0, 1.0);
    }
    let (k, n) = (successes.min(n) as f64, n as f64);
    let p = k / n;
    let d = 1.0 + Z * Z / n;
    let centre = (p + Z * Z / (2.0 * n)) / d;
    let half = Z * (p * (1.0 - p) / n + Z * Z / (4.0 * n * n)).sqrt() / d;
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

impl Evaluation {
    /// Episodes that grasped (the rate times the episodes, which it was made from).
    pub fn grasps(&self) -> usize {
        (self.grasp_success_rate * self.episodes as f64).round() as usize
    }

    /// Episodes that lifted.
    pub fn lifts(&self) -> usize {
        (self.lift_success_rate * self.episodes as f64).round() as usize
    }

    /// The grasp success rate's 95% Wilson interval.
    pub fn grasp_ci95(&self) -> (f64, f64) {
        wilson_ci95(self.grasps(), self.episodes)
    }

    /// The lift success rate's 95% Wilson interval.
    pub fn lift_ci95(&self) -> (f64, f64) {
        wilson_ci95(self.lifts(), self.episodes)
    }

    /// `52% grasp [38, 65] of 50` style text: rate, interval, episodes.
    pub fn describe_grasp(&self) -> String {
        let (low, high) = self.grasp_ci95();
        format!("{:.0}% [{:.0}, {:.0}] of {}", 100.0 * self.grasp_success_rate, 100.0 * low, 100.0 * high, self.episodes)
    }

    /// The same for lifting.
    pub fn describe_lift(&self) -> String {
        let (low, high) = self.lift_ci95();
        format!("{:.0}% [{:.0}, {:.0}] of {}", 100.0 * self.lift_success_rate, 100.0 * low, 100.0 * high, self.episodes)
    }
}

/// Progress reported while training; the callback returns false to stop (cancellation).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Progress {
    Update { step: usize, metrics: UpdateMetrics },
    Evaluated { step: usize, evaluation: Evaluation },
    /// `out/best` (a new best evaluation) or, at the end, `out/last` was written.
    CheckpointSaved { step: usize, best: bool },
    /// The whole run was saved for resuming (`out/resume`).
    RunSaved { step: usize },
}

/// How a run ended.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainOutcome {
    pub updates: usize,
    pub cancelled: bool,
    pub last_metrics: UpdateMetrics,
    pub evaluations: Vec<(usize, Evaluation)>,
    pub best_grasp_success_rate: Option<f64>,
    pub mean_confidence: f64,
}

/// The learning-rate factor at update `step` of `updates` (1-based): 1 at the first, `end` at
/// the last, linear between.
fn lr_scale(step: usize, updates: usize, end: f64) -> f64 {
    if updates <= 1 {
        return 1.0;
    }
    let t = (step.saturating_sub(1)) as f64 / (updates - 1) as f64;
    1.0 + (end - 1.0) * t.min(1.0)
}

/// An observation as the networks take it.
fn to_f32(obs: &[f64]) -> Vec<f32> {
    obs.iter().map(|&v| v as f32).collect()
}

/// The first (only) action of a policy output, as the environment takes it.
fn to_action(a: &[f32]) -> [f64; 7] {
    std::array::from_fn(|i| f64::from(a[i]))
}

/// Evaluates `learner` on `episodes` episodes of seeds `seed_base..` with the mean action.
pub fn evaluate(learner: &Learner, compiled: &CompiledEnv, episodes: usize, horizon: usize, seed_base: u64) -> Result<Evaluation> {
    evaluate_until(learner, compiled, episodes, horizon, seed_base, &|| false)
}

/// [`evaluate`], asking `stop` every 50 steps: when it says so the evaluation ends with
/// CANCELLED (a caller that went away must not keep a core busy).
pub fn evaluate_until(learner: &Learner, compiled: &CompiledEnv, episodes: usize, horizon: usize, seed_base: u64, stop: &dyn Fn() -> bool) -> Result<Evaluation> {
    let mut env = compiled.instance(EnvConfig { horizon, ..EnvConfig::default() })?;
    let (mut grasps, mut lifts, mut length, mut touches) = (0usize, 0usize, 0usize, 0u32);
    for episode in 0..episodes {
        let mut obs = env.reset(seed_base.wrapping_add(episode as u64));
        let (mut grasped_at, mut lifted) = (None, false);
        let mut last_touches = 0;
        for t in 0..horizon {
            if t % 50 == 0 && stop() {
                return Err(crate::error::Error::Cancelled);
            }
            let action = to_action(&learner.act_mean(&to_f32(&obs)));
            let step = env.step(&action);
            // Grasping means a shaped reward of at least 0.45 (paper), or success itself.
            if grasped_at.is_none() && (step.reward.total() >= 0.45 || step.success) {
                grasped_at = Some(t + 1);
            }
            lifted |= step.success;
            last_touches = step.table_touches;
            obs = step.observation;
            if lifted {
                break;
            }
        }
        grasps += usize::from(grasped_at.is_some());
        lifts += usize::from(lifted);
        length += grasped_at.unwrap_or(horizon);
        touches += last_touches;
    }
    let n = episodes.max(1) as f64;
    Ok(Evaluation {
        episodes,
        grasp_success_rate: grasps as f64 / n,
        lift_success_rate: lifts as f64 / n,
        mean_episode_length: length as f64 / n,
        mean_table_touches: f64::from(touches) / n,
    })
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
}

const RUN_STATE: &str = "run.json";
const RUN_TENSORS: &str = "tensors.safetensors";

fn save_run(dir: &Path, state: &RunState, learner: &Learner, agent: &ReplayBuffer) -> Result<()> {
    let what = || format!("saving the run in {}", dir.display());
    let partial = dir.with_extension("partial");
    let _ = std::fs::remove_dir_all(&partial);
    let written = (|| {
        std::fs::create_dir_all(&partial).map_err(|e| crate::error::Error::io(what(), e))?;
        let mut tensors = learner.state_tensors();
        tensors.extend(agent.to_tensors());
        tch::Tensor::write_safetensors(&tensors, partial.join(RUN_TENSORS)).map_err(|e| crate::error::Error::native(what(), e))?;
        let json = serde_json::to_vec(state).map_err(|e| crate::error::Error::Internal(anyhow::anyhow!("{}: {e}", what())))?;
        std::fs::write(partial.join(RUN_STATE), json).map_err(|e| crate::error::Error::io(what(), e))?;
        let _ = std::fs::remove_dir_all(dir);
        std::fs::rename(&partial, dir).map_err(|e| crate::error::Error::io(what(), e))
    })();
    if written.is_err() {
        // A full disk must not keep a half-written save taking its space.
        let _ = std::fs::remove_dir_all(&partial);
    }
    written
}

/// Removes the half-written saves (`resume.partial`, `best.partial`, ...) under each job
/// folder of `jobs`: a process that died while saving leaves them; the whole save before
/// it is beside them.
pub fn remove_partial_saves(jobs: &Path) {
    let Ok(entries) = std::fs::read_dir(jobs) else { return };
    for job in entries.flatten() {
        let Ok(inner) = std::fs::read_dir(job.path()) else { continue };
        for entry in inner.flatten() {
            if entry.path().extension().is_some_and(|e| e == "partial") {
                let _ = std::fs::remove_dir_all(entry.path());
            }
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
    let err = |e: &dyn std::fmt::Display| crate::error::Error::FailedPrecondition(format!("the saved run in {} does not load: {e}", dir.display()));
    let state: RunState = serde_json::from_slice(&std::fs::read(dir.join(RUN_STATE)).map_err(|e| err(&e))?).map_err(|e| err(&e))?;
    let tensors = tch::Tensor::read_safetensors(dir.join(RUN_TENSORS)).map_err(|e| err(&e))?.into_iter().collect();
    Ok((state, tensors))
}

/// The agent's side of the loop: one environment and the buffer its transitions fill.
struct Collector {
    env: crate::sim::env::Env,
    agent: ReplayBuffer,
    obs: Vec<f64>,
    episode_seed: u64,
}

impl Collector {
    /// One environment step: a random action during warm-up, else a sample of the policy.
    fn step(&mut self, learner: Option<&mut Learner>, rng: &mut ChaCha8Rng) {
        let action: [f64; 7] = match learner {
            None => std::array::from_fn(|_| rng.random_range(-1.0..=1.0)),
            Some(l) => to_action(&l.act_sample(&to_f32(&self.obs))),
        };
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

/// Runs a training from demonstrations; checkpoints go to `out/best` and `out/last`, the
/// whole run to `out/resume` every `checkpoint_every` updates and when cancelled. With
/// `resume`, a run saved there continues exactly where it stopped (same settings required).
pub fn train(
    compiled: &CompiledEnv,
    demos: &[RecordedDemo],
    config: &TrainConfig,
    device: Device,
    out: &Path,
    resume: bool,
    mut progress: impl FnMut(&Progress) -> bool,
) -> Result<TrainOutcome> {
    config.validate()?;
    tch::manual_seed(config.seed as i64);
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
    let mut weights = confidence::score_demos(demos, &compiled.spec, &config.confidence)?;
    if config.learner.algorithm == Algorithm::IqLearnFilter {
        // The ablation's hard weights: 1 where theta <= theta_n (any w > 0), else 0.
        for w in weights.iter_mut().flatten() {
            *w = if *w > 0.0 { 1.0 } else { 0.0 };
        }
    }
    let expert = ExpertBuffer::new(demos, &weights, device)?;
    let mut learner = Learner::new(config.learner.clone(), compiled.spec.observation_size, compiled.spec.action_size, expert.mean_confidence, device, config.seed)?;
    let mut collector = Collector {
        env: compiled.instance(EnvConfig { horizon: config.train_horizon, ..EnvConfig::default() })?,
        agent: ReplayBuffer::new(config.agent_buffer.max(1), compiled.spec.observation_size),
        obs: Vec::new(),
        episode_seed: config.seed.wrapping_mul(1_000_003),
    };
    let mut outcome = TrainOutcome { updates: 0, cancelled: false, last_metrics: UpdateMetrics::default(), evaluations: Vec::new(), best_grasp_success_rate: None, mean_confidence: expert.mean_confidence };
    let resume_dir = out.join("resume");
    let mut first_step = 1;
    if resume && resume_dir.join(RUN_STATE).exists() {
        let (state, tensors) = load_run(&resume_dir)?;
        if &state.config != config {
            return Err(crate::error::Error::FailedPrecondition(format!("the run saved in {} has other settings", resume_dir.display())));
        }
        learner.restore_state(&tensors)?;
        learner.noise = state.noise;
        collector.agent = ReplayBuffer::from_tensors(&tensors)?;
        collector.env.restore(&state.env)?;
        collector.obs = state.obs;
        collector.episode_seed = state.episode_seed;
        rng = state.rng;
        outcome = state.outcome;
        outcome.cancelled = false;
        first_step = state.step + 1;
    } else {
        collector.obs = collector.env.reset(collector.episode_seed);
        for _ in 0..config.warmup_steps.max(1) {
            collector.step(None, &mut rng);
        }
    }

    let manifest = |updates: usize, success_rate: Option<f64>, learner: &Learner| Manifest {
        learner: learner.config.clone(),
        env: compiled.spec.clone(),
        mean_confidence: expert.mean_confidence,
        updates,
        success_rate,
    };
    let b = config.learner.batch;
    let save = |step: usize, outcome: &TrainOutcome, learner: &Learner, collector: &Collector, rng: &ChaCha8Rng| {
        let state = RunState {
            config: config.clone(),
            step,
            rng: rng.clone(),
            noise: learner.noise.clone(),
            env: collector.env.snapshot(),
            obs: collector.obs.clone(),
            episode_seed: collector.episode_seed,
            outcome: outcome.clone(),
        };
        save_run(&resume_dir, &state, learner, &collector.agent)
    };
    for step in first_step..=config.updates {
        learner.set_lr_scale(lr_scale(step, config.updates, config.lr_end_factor));
        for _ in 0..config.env_steps_per_update {
            collector.step(Some(&mut learner), &mut rng);
        }
        let metrics = learner.update(&expert.sample(&mut rng, b), &collector.agent.sample(&mut rng, b, device));
        outcome.updates = step;
        outcome.last_metrics = metrics;
        if !progress(&Progress::Update { step, metrics }) {
            // Cancelled: keep the whole run so that it can resume from here.
            save(step, &outcome, &learner, &collector, &rng)?;
            progress(&Progress::RunSaved { step });
            outcome.cancelled = true;
            break;
        }
        let due = (config.eval_every > 0 && step % config.eval_every == 0) || step == config.updates;
        if due && config.eval_episodes > 0 {
            let evaluation = evaluate(&learner, compiled, config.eval_episodes, config.eval_horizon, 1_000_000)?;
            outcome.evaluations.push((step, evaluation));
            progress(&Progress::Evaluated { step, evaluation });
            let best = outcome.best_grasp_success_rate.is_none_or(|b| evaluation.grasp_success_rate > b);
            if best {
                outcome.best_grasp_success_rate = Some(evaluation.grasp_success_rate);
                checkpoint::save(&learner, &manifest(step, Some(evaluation.grasp_success_rate), &learner), &out.join("best"))?;
                progress(&Progress::CheckpointSaved { step, best: true });
            }
        }
        if config.checkpoint_every > 0 && step % config.checkpoint_every == 0 && step < config.updates {
            save(step, &outcome, &learner, &collector, &rng)?;
            progress(&Progress::RunSaved { step });
        }
    }
    let last_rate = outcome.evaluations.last().map(|(_, e)| e.grasp_success_rate);
    checkpoint::save(&learner, &manifest(outcome.updates, last_rate, &learner), &out.join("last"))?;
    progress(&Progress::CheckpointSaved { step: outcome.updates, best: false });
    Ok(outcome)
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
    fn the_wilson_interval_matches_hand_computed_values() {
        // (p + z^2/2n) / (1 + z^2/n) -+ z sqrt(p(1-p)/n + z^2/4n^2) / (1 + z^2/n), z = 1.959964.
        let cases = [
            (32, 50, 0.501_410_168_761_127, 0.758_612_503_481_532_5),
            (0, 10, 0.0, 0.277_532_799_862_889_2),
            (10, 10, 0.722_467_200_137_110_7, 1.0),
            (7, 10, 0.396_778_147_461_145_37, 0.892_208_732_593_698_9),
            (1, 2, 0.094_531_205_734_230_74, 0.905_468_794_265_769_3),
        ];
        for (k, n, low, high) in cases {
            let (l, h) = wilson_ci95(k, n);
            assert!((l - low).abs() < 1e-12 && (h - high).abs() < 1e-12, "{k}/{n}: ({l}, {h})");
        }
        assert_eq!(wilson_ci95(0, 0), (0.0, 1.0));
        let e = Evaluation { episodes: 50, grasp_success_rate: 0.64, lift_success_rate: 0.36, ..Evaluation::default() };
        assert_eq!((e.grasps(), e.lifts()), (32, 18));
        assert_eq!(e.describe_grasp(), "64% [50, 76] of 50");
    }

    #[test]
    fn settings_out_of_range_name_their_field() {
        let base = || TrainConfig::new(Algorithm::CiqlA);
        let cases: Vec<(TrainConfig, &str)> = vec![
            (TrainConfig { updates: 0, ..base() }, "updates"),
            (TrainConfig { env_steps_per_update: 0, ..base() }, "env_steps_per_update"),
            (TrainConfig { agent_buffer: 1_000_000_000, ..base() }, "agent_buffer"),
            (TrainConfig { eval_horizon: usize::MAX, ..base() }, "eval_horizon"),
            (TrainConfig { eval_episodes: 100_000, ..base() }, "eval_episodes"),
            (TrainConfig { learner: LearnerConfig { batch: 4_294_967_295, ..LearnerConfig::new(Algorithm::CiqlA) }, ..base() }, "batch"),
            (TrainConfig { learner: LearnerConfig { hidden: vec![256, 1 << 20], ..LearnerConfig::new(Algorithm::CiqlA) }, ..base() }, "hidden[1]"),
            (TrainConfig { learner: LearnerConfig { hidden: vec![8; 9], ..LearnerConfig::new(Algorithm::CiqlA) }, ..base() }, "hidden"),
            (TrainConfig { learner: LearnerConfig { lambda_min: f64::NAN, ..LearnerConfig::new(Algorithm::CiqlA) }, ..base() }, "lambda_min"),
            (TrainConfig { learner: LearnerConfig { critic_lr: f64::INFINITY, ..LearnerConfig::new(Algorithm::CiqlA) }, ..base() }, "critic_lr"),
        ];
        for (config, want) in cases {
            match config.validate() {
                Err(crate::error::Error::InvalidArgument { field, .. }) => assert_eq!(field, want),
                other => panic!("{want}: {other:?}"),
            }
        }
    }

    #[test]
    fn the_memory_estimate_grows_with_the_buffer_and_the_batch() {
        let base = TrainConfig::new(Algorithm::CiqlA);
        let small = base.estimated_memory_bytes(50, 7, 20_000);
        // The default job on the human data: well under a gigabyte.
        assert!(small > 96 << 20 && small < 1 << 30, "{small}");
        let buffer = TrainConfig { agent_buffer: 10_000_000, ..base.clone() }.estimated_memory_bytes(50, 7, 20_000);
        // Two copies of 10 M rows of 108 float32s.
        assert!(buffer > 8_000_000_000, "{buffer}");
        let batch = TrainConfig { learner: LearnerConfig { batch: 8192, ..base.learner.clone() }, ..base.clone() }.estimated_memory_bytes(50, 7, 20_000);
        assert!(batch > small);
    }

    #[test]
    fn an_end_factor_outside_zero_to_one_names_the_field() {
        for bad in [0.0, -0.5, 1.5, f64::NAN] {
            let config = TrainConfig { lr_end_factor: bad, ..TrainConfig::new(Algorithm::CiqlA) };
            match config.validate() {
                Err(crate::error::Error::InvalidArgument { field, .. }) => assert_eq!(field, "lr_end_factor"),
                other => panic!("{bad}: {other:?}"),
            }
        }
        assert!(TrainConfig::new(Algorithm::CiqlA).validate().is_ok());
    }
}
