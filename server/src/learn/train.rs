//! The online loop: the policy acts in the environment named by the dataset's env spec,
//! its transitions fill the agent buffer, and each update draws one expert and one agent
//! batch. Checkpoints are chosen as the authors' runs chose them (docs/method.md, section 10):
//! every `screen_every` updates a cheap screening evaluation (10 episodes of 200 steps, the
//! lift criterion); the `keep_top` best screened checkpoints are kept, and at the end each
//! of them and the last is re-tested on held-out episodes (`test_seeds` x `test_episodes`,
//! horizon 500, grasp and lift); `best` is the best re-tested one. Screening scores select,
//! so they are biased upwards; only the re-test's rates are reported as the policy's. With
//! `patience`, the updates end early once that many pass without a better screening.
use std::path::Path;
use std::sync::Mutex;
use std::sync::mpsc::{Receiver, SyncSender};

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::Device;

use super::buffer::{ExpertBuffer, ReplayBuffer};
use super::checkpoint::{self, Manifest};
use super::collect::{Collector, act_noise_seed};
use super::confidence;
pub use super::config::{
    DEFAULT_LR_DECAY_UPDATES, DEFAULT_LR_END_FACTOR, TrainConfig, WarmupPolicy,
};
pub use super::evaluate::{EVAL_SLOTS, Evaluation, evaluate, evaluate_until, wilson_ci95};
use super::learner::{Learner, UpdateMetrics};
use super::objectives::Algorithm;
use super::precision::Precision;
use super::protocol::{self, Test, choose_best, run_tests};
use super::run_state::{RUN_STATE, RunState, load_run, save_run};
pub use super::run_state::{remove_partial_saves_of, saved_run_step};
use crate::error::Result;
use crate::sim::env::EnvConfig;
use crate::sim::registry::CompiledEnv;
use crate::trajectory::Trajectory;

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
    /// Asked before every step of a re-test (nothing to record).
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

/// Where a run computes: the device its networks live on and the CPU cores it may use.
#[derive(Debug, Clone, Copy)]
pub struct Compute {
    pub device: Device,
    /// Cores for libtorch and the environments (at least 1).
    pub threads: usize,
}

/// What one training run is given (see [`train`]).
#[derive(Clone, Copy)]
pub struct Run<'a> {
    pub compiled: &'a CompiledEnv,
    pub demos: &'a [Trajectory],
    pub config: &'a TrainConfig,
    pub compute: Compute,
    /// The run's folder: `best/`, `last/`, `screened/`, `resume/`.
    pub out: &'a Path,
    /// Continue the run saved in `out/resume` exactly where it stopped (same settings).
    pub resume: bool,
}

/// A progress callback: false stops the run (cancellation).
type Report<'p> = dyn FnMut(&Progress) -> bool + 'p;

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
pub fn train(run: Run<'_>, mut progress: impl FnMut(&Progress) -> bool) -> Result<TrainOutcome> {
    run.config.validate()?;
    let (mut running, collector) = Running::start(&run)?;
    let collector = Mutex::new(collector);
    running.updates(&collector, &mut progress)?;
    running.finish(collector.into_inner().expect("the environment thread panicked"), &mut progress)
}

/// A run under way: everything the loop carries from update to update, but the collector
/// (which the environment thread borrows while an update runs).
struct Running<'a> {
    run: Run<'a>,
    threads: usize,
    precision: Precision,
    expert: ExpertBuffer,
    learner: Learner,
    rng: ChaCha8Rng,
    outcome: TrainOutcome,
    first_step: usize,
    /// The last update this call runs: the budget, or where a saved run that stopped early
    /// (resumed into its re-test) stopped. Decided once the run is started or resumed.
    last_update: usize,
}

impl<'a> Running<'a> {
    /// The learner and the collector, fresh (warmed up) or resumed from `out/resume`.
    fn start(run: &Run<'a>) -> Result<(Self, Collector)> {
        let _phase = crate::telemetry::traces::phase("warm-up").entered();
        let (config, compiled, device) = (run.config, run.compiled, run.compute.device);
        let threads = run.compute.threads.max(1);
        let precision = config.resolved_precision(device);
        tch::set_num_threads(config.update_threads(threads) as i32);
        let mut weights = confidence::score_demos(run.demos, &compiled.spec, &config.confidence)?;
        if config.learner.algorithm == Algorithm::IqLearnFilter {
            // The ablation's hard weights: 1 where theta <= theta_n (any w > 0), else 0, the
            // actuator stage's kept in the authors' form.
            for w in weights.iter_mut().flatten() {
                *w = config.learner.filter.hard_weight(*w);
            }
        }
        let expert = ExpertBuffer::new(run.demos, &weights, device)?;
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
        let mut running = Self {
            run: *run,
            threads,
            precision,
            outcome: TrainOutcome {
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
            },
            expert,
            learner,
            rng: ChaCha8Rng::seed_from_u64(config.seed),
            first_step: 1,
            last_update: config.updates,
        };
        let resume_dir = run.out.join("resume");
        if run.resume && resume_dir.join(RUN_STATE).exists() {
            running.resume_from(&resume_dir, &mut collector)?;
        } else {
            collector.obs = collector.env.reset(collector.episode_seed);
            for _ in 0..config.warmup_steps.max(1) {
                match config.warmup_policy {
                    WarmupPolicy::Initial => collector.step(),
                    WarmupPolicy::Random => collector.step_random(&mut running.rng),
                }
            }
        }
        // A run that stopped early and was saved (resumed into its re-test) runs no more.
        if running.outcome.stopped_early {
            running.last_update = running.outcome.updates;
        }
        // Screened checkpoints that the saved run no longer keeps (or, fresh, any left over).
        protocol::prune_screened(run.out, &running.outcome.kept);
        Ok((running, collector))
    }

    /// Continues the run saved in `dir`: the learner, the collector and the loop's state.
    fn resume_from(&mut self, dir: &Path, collector: &mut Collector) -> Result<()> {
        let (state, tensors) = load_run(dir)?;
        if &state.config != self.run.config {
            return Err(crate::error::Error::FailedPrecondition(format!(
                "the run saved in {} has other settings",
                dir.display()
            )));
        }
        self.learner.restore_state(&tensors)?;
        self.learner.noise = state.noise;
        self.learner.update_behaviour_policy(&mut collector.policy);
        if let Some(noise) = state.act_noise {
            collector.noise = noise;
        }
        collector.agent = ReplayBuffer::from_tensors(&tensors)?;
        collector.env.restore(&state.env)?;
        collector.obs = state.obs;
        collector.episode_seed = state.episode_seed;
        self.rng = state.rng;
        self.outcome = TrainOutcome {
            precision: self.precision,
            overlap: self.run.config.overlap,
            cancelled: false,
            ..state.outcome
        };
        self.first_step = state.step + 1;
        Ok(())
    }

    fn manifest(&self, updates: usize) -> Manifest {
        Manifest {
            learner: self.learner.config.clone(),
            env: self.run.compiled.spec.clone(),
            mean_confidence: self.expert.mean_confidence,
            updates,
            success_rate: None,
            tested: None,
        }
    }

    /// Saves the whole run at `step` and reports it (the caller publishes the save on
    /// [`Progress::RunSaved`]: one call does both, so that no save goes unreported).
    fn save(&self, step: usize, collector: &Collector, progress: &mut Report<'_>) -> Result<()> {
        self.save_with(step, &self.outcome, collector, progress)
    }

    /// [`Running::save`] with `outcome` in place of the run's own (while re-testing).
    fn save_with(
        &self,
        step: usize,
        outcome: &TrainOutcome,
        collector: &Collector,
        progress: &mut Report<'_>,
    ) -> Result<()> {
        let state = RunState {
            config: self.run.config.clone(),
            step,
            rng: self.rng.clone(),
            noise: self.learner.noise.clone(),
            env: collector.env.snapshot(),
            obs: collector.obs.clone(),
            episode_seed: collector.episode_seed,
            outcome: outcome.clone(),
            act_noise: Some(collector.noise.clone()),
        };
        save_run(&self.run.out.join("resume"), &state, &self.learner, &collector.agent)?;
        protocol::prune_screened(self.run.out, &outcome.kept);
        progress(&Progress::RunSaved { step });
        Ok(())
    }

    /// The updates from the first to the budget (or to a stop): each with its environment
    /// steps, a screening every `screen_every`, a save every `checkpoint_every`.
    fn updates(&mut self, collector: &Mutex<Collector>, progress: &mut Report<'_>) -> Result<()> {
        let _phase = crate::telemetry::traces::phase("updates").entered();
        let config = self.run.config;
        // Given one core, overlap keeps its order of work (batches sampled before the step)
        // but takes the steps on this thread: a second thread would only contend for it.
        let threaded = config.overlap && self.threads > 1;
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
            let beside = threaded.then_some((&go, &done));
            for step in self.first_step..=self.last_update {
                let metrics = self.update(step, collector, beside);
                if let Some((what, value)) = metrics.non_finite() {
                    return Err(crate::error::Error::Diverged(format!(
                        "training diverged at update {step}: {what} is {value} (the networks cannot recover; check the dataset's numbers and the learning rates)"
                    )));
                }
                self.learner.update_behaviour_policy(&mut lock().policy);
                self.outcome.updates = step;
                self.outcome.last_metrics = metrics;
                if !progress(&Progress::Update { step, metrics }) {
                    // Cancelled: keep the whole run so that it can resume from here.
                    self.save(step, &lock(), progress)?;
                    self.outcome.cancelled = true;
                    break;
                }
                if self.screen(step, progress)? {
                    break;
                }
                if config.checkpoint_every > 0
                    && step % config.checkpoint_every == 0
                    && step < config.updates
                {
                    self.save(step, &lock(), progress)?;
                }
            }
            Ok(())
        })
    }

    /// Update `step` with its environment steps: beside it on the environment thread
    /// (`beside`: its go and done channels), or on this one before (or after) it.
    fn update(
        &mut self,
        step: usize,
        collector: &Mutex<Collector>,
        beside: Option<(&SyncSender<usize>, &Receiver<()>)>,
    ) -> UpdateMetrics {
        let config = self.run.config;
        let (b, device) = (config.learner.batch, self.run.compute.device);
        let (env_steps, distinct) = (config.env_steps_per_update, config.distinct_agent_batches);
        let lock = || collector.lock().expect("the environment thread panicked");
        self.learner.set_lr_scale(config.lr_factor(step));
        if !config.overlap {
            let mut c = lock();
            (0..env_steps).for_each(|_| c.step());
            let (expert_batch, agent_batch) = (
                self.expert.sample(&mut self.rng, b),
                c.agent.sample(&mut self.rng, b, distinct, device),
            );
            drop(c);
            return self.learner.update(&expert_batch, &agent_batch);
        }
        // The batches first: the steps' transitions are for the next update.
        let (expert_batch, agent_batch) = (
            self.expert.sample(&mut self.rng, b),
            lock().agent.sample(&mut self.rng, b, distinct, device),
        );
        match beside {
            Some((go, done)) => {
                go.send(env_steps).expect("the environment thread runs");
                let metrics = self.learner.update(&expert_batch, &agent_batch);
                done.recv().expect("the environment thread panicked");
                metrics
            }
            None => {
                let mut c = lock();
                (0..env_steps).for_each(|_| c.step());
                drop(c);
                self.learner.update(&expert_batch, &agent_batch)
            }
        }
    }

    /// The screening due at `step`, if any: evaluates the served policy, keeps its
    /// checkpoint among the best, and says whether `patience` has run out (true: stop).
    fn screen(&mut self, step: usize, progress: &mut Report<'_>) -> Result<bool> {
        let config = self.run.config;
        if config.screen_every == 0
            || !step.is_multiple_of(config.screen_every)
            || config.screen_episodes == 0
        {
            return Ok(false);
        }
        let phase = crate::telemetry::traces::phase("screening");
        phase.record("ciql.step", step);
        let _phase = phase.entered();
        // The batched forward of at most EVAL_SLOTS rows needs no libtorch team, whose
        // spinning threads would slow the environments stepping beside it.
        tch::set_num_threads(1);
        // The served policy: the actor's average where the learner keeps one.
        let evaluation = evaluate(
            &self.learner.policy(),
            self.run.compiled,
            config.screen_episodes,
            config.screen_horizon,
            protocol::SCREEN_SEED_BASE,
            self.threads,
        );
        tch::set_num_threads(config.update_threads(self.threads) as i32);
        let evaluation = evaluation?;
        self.outcome.screenings.push((step, evaluation));
        let kept = protocol::keep(&mut self.outcome.kept, step, evaluation, config.keep_top);
        if kept {
            checkpoint::save(
                &self.learner,
                &self.manifest(step),
                &protocol::screened_dir(self.run.out, step),
            )?;
        }
        progress(&Progress::Screened { step, evaluation, kept });
        match protocol::patience_spent(&self.outcome.screenings, step, config.patience) {
            Some(best_step) => {
                self.outcome.stopped_early = true;
                progress(&Progress::StoppedEarly { step, best_step });
                Ok(true)
            }
            None => Ok(false),
        }
    }

    /// After the updates: `last`, the re-tests of the kept checkpoints and the last, `best`.
    fn finish(mut self, collector: Collector, progress: &mut Report<'_>) -> Result<TrainOutcome> {
        let (config, out) = (self.run.config, self.run.out);
        // `last` is written when training ends or is cancelled (a cancelled job keeps it as
        // its policy); a run resumed into its re-test writes the same again.
        let updates = self.outcome.updates;
        let last = checkpoint::save(&self.learner, &self.manifest(updates), &out.join("last"))?;
        self.outcome.checkpoints = vec![("last", last)];
        progress(&Progress::CheckpointSaved { step: updates, best: false });
        if self.outcome.cancelled {
            return Ok(self.outcome);
        }
        // With saves on, the whole run is saved when training ends and again after each
        // re-test, so that a server killed while re-testing resumes at the re-tests left, not
        // at the last periodic save (up to `checkpoint_every` updates and every re-test again).
        let saves = config.checkpoint_every > 0 && config.test_episodes > 0;
        if saves && self.first_step <= self.last_update {
            self.save(updates, &collector, progress)?;
        }
        let progress = std::cell::RefCell::new(progress);
        let stop = || !(progress.borrow_mut())(&Progress::Testing);
        let mut outcome = self.outcome.clone();
        let phase = crate::telemetry::traces::phase("re-test");
        let finished = phase.in_scope(|| {
            run_tests(
                self.run.compiled,
                config,
                out,
                &mut outcome,
                self.threads,
                &stop,
                &mut |test, outcome| {
                    // Reported first: killed between the two, the test runs again (and is
                    // reported twice) rather than being kept without its event.
                    if !(progress.borrow_mut())(&Progress::Tested(test.clone())) {
                        return Ok(false);
                    }
                    if saves {
                        let mut report = progress.borrow_mut();
                        self.save_with(outcome.updates, outcome, &collector, &mut **report)?;
                    }
                    Ok(true)
                },
            )
        })?;
        self.outcome = outcome;
        if !finished {
            // Stopped while re-testing: the whole run is saved at its last update, with the
            // tests done so far; resumed, it tests the rest.
            self.save(self.outcome.updates, &collector, &mut **progress.borrow_mut())?;
            self.outcome.cancelled = true;
            return Ok(self.outcome);
        }
        let best = choose_best(out, &mut self.outcome)?;
        (progress.borrow_mut())(&Progress::CheckpointSaved { step: best, best: true });
        Ok(self.outcome)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learn::precision::PrecisionSetting;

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
                Run {
                    compiled: &compiled,
                    demos: &demos,
                    config: &config,
                    compute: Compute { device: Device::Cpu, threads: 2 },
                    out: &dir.path().join("whole"),
                    resume: false,
                },
                |_| true,
            )
            .unwrap();
            // Stopped (as a cancel or a server stop does) after update 17, then resumed.
            let parts = dir.path().join("parts");
            let stopped = train(
                Run {
                    compiled: &compiled,
                    demos: &demos,
                    config: &config,
                    compute: Compute { device: Device::Cpu, threads: 2 },
                    out: &parts,
                    resume: false,
                },
                |p| !matches!(p, Progress::Update { step: 17, .. }),
            )
            .unwrap();
            assert!(stopped.cancelled && stopped.updates == 17, "{stopped:?}");
            assert_eq!(saved_run_step(&parts), Some(17));
            let resumed = train(
                Run {
                    compiled: &compiled,
                    demos: &demos,
                    config: &config,
                    compute: Compute { device: Device::Cpu, threads: 2 },
                    out: &parts,
                    resume: true,
                },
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
        let whole = train(
            Run {
                compiled: &compiled,
                demos: &demos,
                config: &config,
                compute,
                out: &dir.path().join("whole"),
                resume: false,
            },
            |p| {
                if let Progress::RunSaved { step: 30 } = p {
                    let copy = dir.path().join(format!("killed-{}", saves_after_training.len()));
                    copy_tree(&dir.path().join("whole"), &copy);
                    saves_after_training.push(copy);
                }
                true
            },
        )
        .unwrap();
        // Kept: 10, 20 and 30 (ties keep the later), 30 the last: tests at 10, 20 and the last,
        // the run saved when training ended and after each test.
        assert_eq!(whole.tests.len(), 3, "{:?}", whole.tests);
        assert_eq!(saves_after_training.len(), 4);
        for (done, killed) in saves_after_training.iter().enumerate() {
            assert_eq!(saved_run_step(killed), Some(30));
            let (mut updates, mut tested) = (0, Vec::new());
            let resumed = train(
                Run {
                    compiled: &compiled,
                    demos: &demos,
                    config: &config,
                    compute,
                    out: killed,
                    resume: true,
                },
                |p| {
                    match p {
                        Progress::Update { .. } => updates += 1,
                        Progress::Tested(t) => tested.push(t.step),
                        _ => {}
                    }
                    true
                },
            )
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
                Run {
                    compiled: &compiled,
                    demos: &demos,
                    config: &short(overlap, PrecisionSetting::Fp32),
                    compute: Compute { device: Device::Cpu, threads: 2 },
                    out: &dir.path().join(overlap.to_string()),
                    resume: false,
                },
                |_| true,
            )
            .unwrap()
        };
        let (on, off) = (run(true), run(false));
        assert!(on.overlap && !off.overlap);
        assert_ne!(on.last_metrics, off.last_metrics);
        // Given one core, overlap steps on the training thread in the same order: same run.
        let one_core = train(
            Run {
                compiled: &compiled,
                demos: &demos,
                config: &short(true, PrecisionSetting::Fp32),
                compute: Compute { device: Device::Cpu, threads: 1 },
                out: &dir.path().join("one"),
                resume: false,
            },
            |_| true,
        )
        .unwrap();
        assert_eq!(one_core.last_metrics, on.last_metrics);
    }
}
