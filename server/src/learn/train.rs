//! The online loop: the policy acts in the environment named by the dataset's env spec,
//! its transitions fill the agent buffer, and each update draws one expert and one agent
//! batch. Evaluation every N updates over K episodes keeps the best checkpoint by success.
use std::path::Path;
use std::sync::Mutex;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::Device;

use super::buffer::{ExpertBuffer, ReplayBuffer};
use super::checkpoint::{self, Manifest};
use super::confidence::{self, ConfidenceParams};
use super::learner::{Learner, LearnerConfig, Policy, UpdateMetrics};
use super::objectives::Algorithm;
use super::precision::{cpu_has_bf16, Precision, PrecisionSetting};
use crate::demos::robosuite_hdf5::RecordedDemo;
use crate::error::Result;
use crate::sim::env::EnvConfig;
use crate::sim::pool::EnvPool;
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

    /// The precision the updates run in on `device` (`auto` resolved on this CPU).
    pub fn resolved_precision(&self, device: Device) -> Precision {
        self.precision.resolve(device, cpu_has_bf16())
    }

    /// libtorch threads for the updates when the run may use `threads` cores: one fewer with
    /// overlap, whose environment thread takes one.
    pub fn update_threads(&self, threads: usize) -> usize {
        if self.overlap { threads.saturating_sub(1).max(1) } else { threads.max(1) }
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
            precision: PrecisionSetting::Auto,
            overlap: true,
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
    /// What the updates ran in (`auto` resolved).
    #[serde(default)]
    pub precision: Precision,
    /// Whether the environment stepped beside the update.
    #[serde(default)]
    pub overlap: bool,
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

/// Episodes evaluated at once: one batched actor forward per step for all of them, their
/// environments stepped in parallel. Fixed rather than taken from the thread count, so that an
/// evaluation's result does not depend on the machine (a row's numbers can depend on the
/// batch it is computed in).
pub const EVAL_SLOTS: usize = 16;

/// Evaluates `policy` on `episodes` episodes of seeds `seed_base..` with the mean action,
/// [`EVAL_SLOTS`] episodes at a time over `threads` threads.
pub fn evaluate(policy: &Policy, compiled: &CompiledEnv, episodes: usize, horizon: usize, seed_base: u64, threads: usize) -> Result<Evaluation> {
    evaluate_until(policy, compiled, episodes, horizon, seed_base, threads, &|| false)
}

/// One episode under evaluation.
struct Episode {
    seed_offset: usize,
    t: usize,
    obs: Vec<f64>,
    grasped_at: Option<usize>,
    lifted: bool,
    touches: u32,
}

/// [`evaluate`], asking `stop` every 50 steps: when it says so the evaluation ends with
/// CANCELLED (a caller that went away must not keep a core busy).
pub fn evaluate_until(policy: &Policy, compiled: &CompiledEnv, episodes: usize, horizon: usize, seed_base: u64, threads: usize, stop: &dyn Fn() -> bool) -> Result<Evaluation> {
    let slots = episodes.clamp(1, EVAL_SLOTS);
    let mut pool = EnvPool::new(compiled, slots, threads, EnvConfig { horizon, ..EnvConfig::default() })?;
    let act = policy.act_dim();
    let mut next = 0;
    let mut start = |pool: &mut EnvPool, slot: usize| -> Option<Episode> {
        (next < episodes).then(|| {
            let seed_offset = next;
            next += 1;
            let obs = pool.reset_one(slot, seed_base.wrapping_add(seed_offset as u64));
            Episode { seed_offset, t: 0, obs, grasped_at: None, lifted: false, touches: 0 }
        })
    };
    let mut running: Vec<Option<Episode>> = (0..slots).map(|slot| start(&mut pool, slot)).collect();
    let mut finished = Vec::with_capacity(episodes);
    let mut step = 0usize;
    loop {
        let active: Vec<usize> = (0..slots).filter(|&i| running[i].is_some()).collect();
        if active.is_empty() {
            break;
        }
        if step % 50 == 0 && stop() {
            return Err(crate::error::Error::Cancelled);
        }
        step += 1;
        let obs: Vec<f32> = active.iter().flat_map(|&i| to_f32(&running[i].as_ref().expect("active").obs)).collect();
        let actions = policy.act_mean(&obs);
        let mut wanted = vec![None; slots];
        for (k, &i) in active.iter().enumerate() {
            wanted[i] = Some(to_action(&actions[k * act..]));
        }
        let steps = pool.step_some(&wanted);
        for (i, step) in steps.into_iter().enumerate() {
            let (Some(step), Some(episode)) = (step, running[i].as_mut()) else { continue };
            episode.t += 1;
            // Grasping means a shaped reward of at least 0.45 (paper), or success itself.
            if episode.grasped_at.is_none() && (step.reward.total() >= 0.45 || step.success) {
                episode.grasped_at = Some(episode.t);
            }
            episode.lifted |= step.success;
            episode.touches = step.table_touches;
            episode.obs = step.observation;
            if episode.lifted || episode.t >= horizon {
                finished.push(running[i].take().expect("running"));
                running[i] = start(&mut pool, i);
            }
        }
    }
    finished.sort_by_key(|e| e.seed_offset);
    let grasps = finished.iter().filter(|e| e.grasped_at.is_some()).count();
    let lifts = finished.iter().filter(|e| e.lifted).count();
    let length: usize = finished.iter().map(|e| e.grasped_at.unwrap_or(horizon)).sum();
    let touches: u32 = finished.iter().map(|e| e.touches).sum();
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
    /// The acting policy's noise (absent in runs saved before it had its own stream).
    #[serde(default)]
    act_noise: Option<ChaCha8Rng>,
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

    fn push(&mut self, action: [f64; 7]) {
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

/// Runs a training from demonstrations; checkpoints go to `out/best` and `out/last`, the
/// whole run to `out/resume` every `checkpoint_every` updates and when cancelled. With
/// `resume`, a run saved there continues exactly where it stopped (same settings required).
///
/// `threads` is the number of cores the run may use. With `overlap`, each iteration samples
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
    demos: &[RecordedDemo],
    config: &TrainConfig,
    device: Device,
    out: &Path,
    resume: bool,
    threads: usize,
    mut progress: impl FnMut(&Progress) -> bool,
) -> Result<TrainOutcome> {
    config.validate()?;
    let threads = threads.max(1);
    let precision = config.resolved_precision(device);
    tch::set_num_threads(config.update_threads(threads) as i32);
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
    let mut learner = Learner::new(config.learner.clone(), compiled.spec.observation_size, compiled.spec.action_size, expert.mean_confidence, device, config.seed)?.with_precision(precision);
    let mut collector = Collector {
        env: compiled.instance(EnvConfig { horizon: config.train_horizon, ..EnvConfig::default() })?,
        agent: ReplayBuffer::new(config.agent_buffer.max(1), compiled.spec.observation_size),
        obs: Vec::new(),
        episode_seed: config.seed.wrapping_mul(1_000_003),
        policy: learner.policy(),
        noise: ChaCha8Rng::seed_from_u64(act_noise_seed(config.seed)),
    };
    let mut outcome = TrainOutcome {
        updates: 0,
        cancelled: false,
        last_metrics: UpdateMetrics::default(),
        evaluations: Vec::new(),
        best_grasp_success_rate: None,
        mean_confidence: expert.mean_confidence,
        precision,
        overlap: config.overlap,
    };
    let resume_dir = out.join("resume");
    let mut first_step = 1;
    if resume && resume_dir.join(RUN_STATE).exists() {
        let (state, tensors) = load_run(&resume_dir)?;
        if &state.config != config {
            return Err(crate::error::Error::FailedPrecondition(format!("the run saved in {} has other settings", resume_dir.display())));
        }
        learner.restore_state(&tensors)?;
        learner.noise = state.noise;
        learner.update_policy(&mut collector.policy);
        if let Some(noise) = state.act_noise {
            collector.noise = noise;
        }
        collector.agent = ReplayBuffer::from_tensors(&tensors)?;
        collector.env.restore(&state.env)?;
        collector.obs = state.obs;
        collector.episode_seed = state.episode_seed;
        rng = state.rng;
        outcome = TrainOutcome { precision, overlap: config.overlap, cancelled: false, ..state.outcome };
        first_step = state.step + 1;
    } else {
        collector.obs = collector.env.reset(collector.episode_seed);
        for _ in 0..config.warmup_steps.max(1) {
            collector.step_random(&mut rng);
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
            act_noise: Some(collector.noise.clone()),
        };
        save_run(&resume_dir, &state, learner, &collector.agent)
    };
    let env_steps = config.env_steps_per_update;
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
        for step in first_step..=config.updates {
            learner.set_lr_scale(lr_scale(step, config.updates, config.lr_end_factor));
            let metrics = if config.overlap {
                // The batches first: the steps' transitions are for the next update.
                let (expert_batch, agent_batch) = (expert.sample(&mut rng, b), lock().agent.sample(&mut rng, b, device));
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
                let (expert_batch, agent_batch) = (expert.sample(&mut rng, b), c.agent.sample(&mut rng, b, device));
                drop(c);
                learner.update(&expert_batch, &agent_batch)
            };
            learner.update_policy(&mut lock().policy);
            outcome.updates = step;
            outcome.last_metrics = metrics;
            if !progress(&Progress::Update { step, metrics }) {
                // Cancelled: keep the whole run so that it can resume from here.
                save(step, &outcome, &learner, &lock(), &rng)?;
                progress(&Progress::RunSaved { step });
                outcome.cancelled = true;
                break;
            }
            let due = (config.eval_every > 0 && step % config.eval_every == 0) || step == config.updates;
            if due && config.eval_episodes > 0 {
                // The batched forward of at most EVAL_SLOTS rows needs no libtorch team,
                // whose spinning threads would slow the environments stepping beside it.
                tch::set_num_threads(1);
                let evaluation = evaluate(&lock().policy, compiled, config.eval_episodes, config.eval_horizon, 1_000_000, threads);
                tch::set_num_threads(update_threads as i32);
                let evaluation = evaluation?;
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
                save(step, &outcome, &learner, &lock(), &rng)?;
                progress(&Progress::RunSaved { step });
            }
        }
        Ok(())
    })?;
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

    fn lift() -> CompiledEnv {
        CompiledEnv::build("iiwa-lift-v1", 0, &crate::sim::scene::assets_dir()).expect("the Lift scene compiles (run `make deps` for the assets)")
    }

    /// A short run's settings: small networks, a few updates, saves every 10.
    fn short(overlap: bool, precision: PrecisionSetting) -> TrainConfig {
        let mut c = TrainConfig::new(Algorithm::CiqlA);
        c.learner.hidden = vec![32, 32];
        c.learner.batch = 16;
        c.updates = 30;
        c.warmup_steps = 40;
        c.eval_episodes = 0;
        c.checkpoint_every = 10;
        c.overlap = overlap;
        c.precision = precision;
        c
    }

    #[test]
    fn a_resumed_run_ends_exactly_where_an_uninterrupted_one_does_with_and_without_overlap() {
        let compiled = lift();
        let demos: Vec<RecordedDemo> = crate::demos::scripted::generate_set(&compiled, crate::demos::scripted::Quality::Better, 2, 0).unwrap().0.into_iter().map(|d| d.obs).collect();
        for (overlap, precision) in [(true, PrecisionSetting::Fp32), (false, PrecisionSetting::Fp32), (true, PrecisionSetting::Bf16)] {
            let config = short(overlap, precision);
            let dir = tempfile::tempdir().unwrap();
            let whole = train(&compiled, &demos, &config, Device::Cpu, &dir.path().join("whole"), false, 2, |_| true).unwrap();
            // Stopped (as a cancel or a server stop does) after update 17, then resumed.
            let parts = dir.path().join("parts");
            let stopped = train(&compiled, &demos, &config, Device::Cpu, &parts, false, 2, |p| !matches!(p, Progress::Update { step: 17, .. })).unwrap();
            assert!(stopped.cancelled && stopped.updates == 17, "{stopped:?}");
            assert_eq!(saved_run_step(&parts), Some(17));
            let resumed = train(&compiled, &demos, &config, Device::Cpu, &parts, true, 2, |_| true).unwrap();
            assert_eq!(resumed.updates, 30);
            assert_eq!(resumed.last_metrics, whole.last_metrics, "overlap {overlap}, {precision:?}");
            for file in ["actor.safetensors", "critic.safetensors", "target.safetensors"] {
                let read = |run: &str| std::fs::read(dir.path().join(run).join("last").join(file)).unwrap();
                assert!(read("whole") == read("parts"), "overlap {overlap}, {precision:?}: {file} differs");
            }
            assert_eq!((resumed.overlap, resumed.precision), (overlap, precision.resolve(Device::Cpu, false)));
        }
    }

    #[test]
    fn overlap_changes_which_transitions_an_update_sees_and_nothing_else() {
        // With and without overlap the environment takes the same actions in the same order
        // (the policy after update t-1 acts either way); only the update that first samples
        // each transition moves, so the runs differ.
        let compiled = lift();
        let demos: Vec<RecordedDemo> = crate::demos::scripted::generate_set(&compiled, crate::demos::scripted::Quality::Better, 2, 1).unwrap().0.into_iter().map(|d| d.obs).collect();
        let dir = tempfile::tempdir().unwrap();
        let run = |overlap: bool| train(&compiled, &demos, &short(overlap, PrecisionSetting::Fp32), Device::Cpu, &dir.path().join(overlap.to_string()), false, 2, |_| true).unwrap();
        let (on, off) = (run(true), run(false));
        assert!(on.overlap && !off.overlap);
        assert_ne!(on.last_metrics, off.last_metrics);
        // Given one core, overlap steps on the training thread in the same order: same run.
        let one_core = train(&compiled, &demos, &short(true, PrecisionSetting::Fp32), Device::Cpu, &dir.path().join("one"), false, 1, |_| true).unwrap();
        assert_eq!(one_core.last_metrics, on.last_metrics);
    }

    #[test]
    fn an_evaluation_does_not_depend_on_its_threads() {
        let compiled = lift();
        tch::manual_seed(11);
        let learner = Learner::new(LearnerConfig { hidden: vec![32, 32], ..LearnerConfig::new(Algorithm::CiqlA) }, 50, 7, 0.5, Device::Cpu, 0).unwrap();
        let policy = learner.policy();
        // More episodes than EVAL_SLOTS, so that slots start new episodes as others end.
        let one = evaluate(&policy, &compiled, EVAL_SLOTS + 3, 40, 5, 1).unwrap();
        let two = evaluate(&policy, &compiled, EVAL_SLOTS + 3, 40, 5, 2).unwrap();
        assert_eq!(one, two);
        assert_eq!(one.episodes, EVAL_SLOTS + 3);
        assert!(one.mean_episode_length > 0.0 && one.mean_episode_length <= 40.0);
        match evaluate_until(&policy, &compiled, 4, 200, 5, 2, &|| true) {
            Err(crate::error::Error::Cancelled) => {}
            other => panic!("{other:?}"),
        }
    }
}
