//! `ciqld bench update`: updates per second of one full CIQL-A update (critic, actor,
//! target) on random batches of the Lift sizes, for timing beside an eager PyTorch script
//! of the same update with the same batch, width and threads (docs/study.md).
//! `ciqld bench train`: a real training run's loop, evaluation included.
use std::time::Instant;

use serde::Serialize;
use tch::Device;

use super::learner::{Learner, LearnerConfig, random_batch};
use super::objectives::Algorithm;
use super::precision::{PrecisionSetting, cpu_has_bf16};
use super::train::{Compute, Progress, TrainConfig};
use crate::error::Result;
use crate::sim::registry::CompiledEnv;
use crate::trajectory::Trajectory;

/// The `ciqld bench update --json` object.
#[derive(Debug, Clone, Serialize)]
pub struct UpdateBench {
    pub updates_per_sec: f64,
    /// Expert and agent batch size each.
    pub batch: usize,
    pub hidden: i64,
    pub threads: usize,
    /// The precision that ran (`auto` resolved).
    pub precision: String,
}

/// Times `updates` updates after 20 of warm-up (the peer script's protocol).
pub fn run(
    batch: usize,
    hidden: i64,
    threads: usize,
    updates: usize,
    precision: PrecisionSetting,
    device: Device,
) -> Result<UpdateBench> {
    if threads > 0 {
        tch::set_num_threads(threads as i32);
    }
    tch::manual_seed(0);
    let config = LearnerConfig {
        hidden: vec![hidden, hidden],
        batch,
        ..LearnerConfig::new(Algorithm::CiqlA)
    };
    // 50 observations and 7 actions: iiwa-lift-v1.
    let precision = precision.resolve(device, cpu_has_bf16());
    let mut learner = Learner::new(config, 50, 7, 0.5, device, 0)?.with_precision(precision);
    let (expert, agent) = (random_batch(batch, 50, 7, device), random_batch(batch, 50, 7, device));
    for _ in 0..20 {
        learner.update(&expert, &agent);
    }
    let start = Instant::now();
    for _ in 0..updates {
        learner.update(&expert, &agent);
    }
    let updates_per_sec = updates as f64 / start.elapsed().as_secs_f64();
    Ok(UpdateBench {
        updates_per_sec,
        batch,
        hidden,
        threads: if threads > 0 { threads } else { tch::get_num_threads() as usize },
        precision: precision.name().to_owned(),
    })
}

/// The `ciqld bench train --json` object.
#[derive(Debug, Clone, Serialize)]
pub struct TrainBench {
    /// Updates per second of the training loop (environment steps, batches and updates;
    /// between the first and the last update, screening evaluations excluded).
    pub updates_per_sec: f64,
    /// Environment steps per second taken in that loop.
    pub env_steps_per_sec: f64,
    /// Evaluation episodes per second of the run's re-test (of the last checkpoint only,
    /// 10 episodes, horizon 500).
    pub eval_episodes_per_sec: f64,
    pub precision: String,
    pub overlap: bool,
    /// Cores the run used: libtorch's threads for the updates, plus the environment's with
    /// overlap (evaluations step over all of them).
    pub threads: usize,
    pub updates: usize,
}

/// A real training run of `updates` updates with the default settings (CIQL-A, the default
/// preset, warm-up, screening) on `demos`, in a temporary folder; its re-test only of the
/// last checkpoint on 10 episodes (keep_top 0), which is timed.
pub fn train(
    compiled: &CompiledEnv,
    demos: &[Trajectory],
    updates: usize,
    precision: PrecisionSetting,
    overlap: bool,
    threads: usize,
    device: Device,
) -> Result<TrainBench> {
    let config = TrainConfig {
        updates,
        precision,
        overlap,
        keep_top: 0,
        test_seeds: 1,
        test_episodes: 10,
        ..TrainConfig::new(Algorithm::CiqlA)
    };
    let out = tempfile::tempdir()
        .map_err(|e| crate::error::Error::io("a temporary folder for the run", e))?;
    let (mut first, mut last, mut updated, mut last_saved, mut tested) =
        (None, None, None, None, None);
    let mut screening = std::time::Duration::ZERO;
    let outcome = super::train::train(
        super::train::Run {
            compiled,
            demos,
            config: &config,
            compute: Compute { device, threads },
            out: out.path(),
            resume: false,
        },
        |progress| {
            let now = Instant::now();
            match progress {
                Progress::Update { step, .. } => {
                    if *step == 1 {
                        first = Some(now);
                    }
                    if *step == updates {
                        last = Some(now);
                    }
                    updated = Some(now);
                }
                // A screening follows its update's report at once (the last one is outside the loop timed).
                Progress::Screened { step, .. } if *step < updates => {
                    screening += now - updated.expect("an update before a screening")
                }
                Progress::CheckpointSaved { best: false, .. } => last_saved = Some(now),
                Progress::Tested(_) => tested = Some(now),
                _ => {}
            }
            true
        },
    )?;
    let (first, last) =
        (first.expect("the first update reports"), last.expect("the last update reports"));
    let loop_seconds = ((last - first).saturating_sub(screening)).as_secs_f64().max(1e-9);
    let updates_per_sec = updates.saturating_sub(1) as f64 / loop_seconds;
    let test_seconds = match (last_saved, tested) {
        (Some(a), Some(b)) => (b - a).as_secs_f64(),
        _ => f64::NAN,
    };
    Ok(TrainBench {
        updates_per_sec,
        env_steps_per_sec: updates_per_sec * config.env_steps_per_update as f64,
        eval_episodes_per_sec: (config.test_seeds * config.test_episodes) as f64 / test_seconds,
        precision: outcome.precision.name().to_owned(),
        overlap,
        threads,
        updates,
    })
}
