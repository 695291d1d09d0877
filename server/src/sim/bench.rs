//! `ciqld bench env`: environment steps per second with random actions, on one thread and
//! on several threads stepping their own environments over one compiled model.
use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use super::env::EnvConfig;
use super::registry::CompiledEnv;
use crate::error::Result;

/// The `ciqld bench env --json` object.
#[derive(Debug, Clone, Serialize)]
pub struct EnvBench {
    pub task: String,
    pub steps_per_sec_single: f64,
    /// Total over all threads.
    pub steps_per_sec_parallel: f64,
    pub threads: usize,
    /// Which scene was stepped.
    pub scene: String,
}

/// Steps `steps` random actions (episodes of the configured horizon, then reset) and
/// returns the rate.
fn steps_per_sec(compiled: &CompiledEnv, steps: usize, seed: u64) -> Result<f64> {
    let mut env = compiled.instance(EnvConfig::default())?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    env.reset(seed);
    let start = Instant::now();
    for _ in 0..steps {
        let action: super::Action = std::array::from_fn(|_| rng.random_range(-1.0..=1.0));
        if env.step(&action).truncated {
            env.reset(rng.random());
        }
    }
    Ok(steps as f64 / start.elapsed().as_secs_f64())
}

/// Measures one environment alone, then `threads` environments at once over the same model.
pub fn run(compiled: &CompiledEnv, scene: &str, steps: usize, threads: usize) -> Result<EnvBench> {
    steps_per_sec(compiled, steps.min(50), 0)?; // warm caches and page in the model
    let single = steps_per_sec(compiled, steps, 1)?;
    let rates: Vec<Result<f64>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..threads)
            .map(|i| s.spawn(move || steps_per_sec(compiled, steps, 100 + i as u64)))
            .collect();
        handles.into_iter().map(|h| h.join().expect("bench thread panicked")).collect()
    });
    let parallel = rates.into_iter().collect::<Result<Vec<_>>>()?.into_iter().sum();
    Ok(EnvBench {
        task: compiled.spec.id.clone(),
        steps_per_sec_single: single,
        steps_per_sec_parallel: parallel,
        threads,
        scene: scene.to_owned(),
    })
}
