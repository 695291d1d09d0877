//! `ciqld bench update`: updates per second of one full CIQL-A update (critic, actor,
//! target) on random batches of the Lift sizes, for timing beside
//! ../shared/bench/torch_ciql_update.py with the same batch, width and threads.
use std::time::Instant;

use serde::Serialize;
use tch::Device;

use super::learner::{random_batch, Learner, LearnerConfig};
use super::objectives::Algorithm;
use super::precision::{cpu_has_bf16, PrecisionSetting};
use crate::error::Result;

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
pub fn run(batch: usize, hidden: i64, threads: usize, updates: usize, precision: PrecisionSetting, device: Device) -> Result<UpdateBench> {
    if threads > 0 {
        tch::set_num_threads(threads as i32);
    }
    tch::manual_seed(0);
    let config = LearnerConfig { hidden: vec![hidden, hidden], batch, ..LearnerConfig::new(Algorithm::CiqlA) };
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
    Ok(UpdateBench { updates_per_sec, batch, hidden, threads: if threads > 0 { threads } else { tch::get_num_threads() as usize }, precision: precision.name().to_owned() })
}
