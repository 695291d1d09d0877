//! Turning a sweep request into its grid of jobs: algorithms x datasets x noise angles x
//! seeds, each cell planned as a job of its own (the preset follows the cell's algorithm).
use serde_json::json;

use super::plan::{self, JobRequest};
use crate::error::{Error, Result};
use crate::learn::confidence::ConfidenceParams;
use crate::learn::objectives::Algorithm;
use crate::learn::overrides::Overrides;
use crate::store::{NewJob, Store, SweepCell};

/// Jobs one sweep may make, at most.
pub const MAX_SWEEP_JOBS: usize = 1000;

/// A sweep request, its fields checked one by one (the grid's size and the datasets are
/// [`plan`]'s to check).
#[derive(Debug, Clone)]
pub struct SweepRequest {
    pub name: String,
    pub algorithms: Vec<Algorithm>,
    pub dataset_ids: Vec<i64>,
    /// At least one angle, in degrees.
    pub theta_n_deg: Vec<f64>,
    /// At least one seed.
    pub seeds: Vec<u64>,
    /// `None`: each dataset's own env.
    pub env: Option<String>,
    pub device: String,
    pub overrides: Overrides,
    /// Every cell's confidence parameters, its angle set to the cell's.
    pub confidence: ConfidenceParams,
    pub report_every: u64,
}

impl SweepRequest {
    /// The grid's axes and shared settings, as stored with the sweep.
    pub fn spec(&self) -> serde_json::Value {
        let algorithms: Vec<_> = self.algorithms.iter().map(|a| a.name()).collect();
        json!({
            "algorithms": algorithms,
            "dataset_ids": self.dataset_ids,
            "theta_n_deg": self.theta_n_deg,
            "seeds": self.seeds,
            "env": self.env.clone().unwrap_or_default(),
            "device": self.device,
        })
    }

    fn size(&self) -> usize {
        // Each list is bounded only by the message size: their product may not fit a usize.
        [self.algorithms.len(), self.dataset_ids.len(), self.theta_n_deg.len(), self.seeds.len()]
            .into_iter()
            .fold(1, usize::saturating_mul)
    }
}

/// Every job of the grid with its cell, in order (algorithm, dataset, angle, seed), each
/// checked as CreateJob checks a job. RESOURCE_EXHAUSTED past [`MAX_SWEEP_JOBS`].
pub async fn plan(
    store: &Store,
    max_job_memory_bytes: u64,
    r: &SweepRequest,
) -> Result<Vec<(SweepCell, NewJob)>> {
    let size = r.size();
    if size > MAX_SWEEP_JOBS {
        return Err(Error::ResourceExhausted(format!(
            "the grid has {size} jobs; a sweep makes at most {MAX_SWEEP_JOBS}"
        )));
    }
    let mut jobs = Vec::with_capacity(size);
    for &algorithm in &r.algorithms {
        for &dataset_id in &r.dataset_ids {
            for &theta_n_deg in &r.theta_n_deg {
                let confidence = ConfidenceParams { theta_n_deg, ..r.confidence };
                let config = r
                    .overrides
                    .apply(algorithm, confidence, r.seeds[0])
                    .map_err(|e| e.within("settings"))?;
                let cell = JobRequest {
                    name: format!("{}-{}-d{dataset_id}-t{theta_n_deg}", r.name, algorithm.name()),
                    algorithm,
                    dataset_ids: vec![dataset_id],
                    env: r.env.clone(),
                    device: r.device.clone(),
                    config,
                    report_every: r.report_every,
                    seeds: r.seeds.clone(),
                };
                let planned = plan::plan(store, max_job_memory_bytes, &cell).await?;
                for (job, &seed) in planned.into_iter().zip(&r.seeds) {
                    let algorithm = algorithm.name().to_owned();
                    jobs.push((SweepCell { algorithm, dataset_id, theta_n_deg, seed }, job));
                }
            }
        }
    }
    Ok(jobs)
}
