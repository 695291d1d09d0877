//! Turning a training request into jobs: the datasets checked against the store and the
//! env, the memory a job would need against the server's limit, one job per seed.
use crate::error::{Error, Result};
use crate::learn::objectives::Algorithm;
use crate::learn::train::TrainConfig;
use crate::sim::registry;
use crate::store::{NewJob, Store};

/// A training request, its settings already applied to the preset.
#[derive(Debug, Clone)]
pub struct JobRequest {
    /// The jobs' name (`-sSEED` appended where there are several seeds); empty: the
    /// algorithm's name.
    pub name: String,
    pub algorithm: Algorithm,
    /// The datasets it learns from, in order (their demonstrations are concatenated).
    pub dataset_ids: Vec<i64>,
    /// The env it trains in; `None`: the first dataset's.
    pub env: Option<String>,
    pub device: String,
    /// The settings; each job gets its own seed in place of this one's.
    pub config: TrainConfig,
    /// Updates between progress events.
    pub report_every: u64,
    /// One job per seed, in order (at least one).
    pub seeds: Vec<u64>,
}

/// The jobs `r` makes, checked: every dataset exists and was recorded in the env, and a
/// job's estimated memory is within `max_job_memory_bytes` (RESOURCE_EXHAUSTED otherwise).
pub async fn plan(store: &Store, max_job_memory_bytes: u64, r: &JobRequest) -> Result<Vec<NewJob>> {
    if r.dataset_ids.is_empty() {
        return Err(Error::invalid("dataset_ids", "name at least one dataset to learn from"));
    }
    let mut datasets = Vec::new();
    for &id in &r.dataset_ids {
        datasets.push(store.dataset(id).await?);
    }
    let env = r.env.clone().unwrap_or_else(|| datasets[0].env.clone());
    if let Some(d) = datasets.iter().find(|d| d.env != env) {
        return Err(Error::FailedPrecondition(format!(
            "dataset and env disagree: dataset {} was recorded in {}, the job trains in {env}",
            d.id, d.env
        )));
    }
    let spec = registry::spec(&env)?;
    let expert_transitions: usize = datasets.iter().map(|d| d.lengths.iter().sum::<usize>()).sum();
    let config = &r.config;
    let need =
        config.estimated_memory_bytes(spec.observation_size, spec.action_size, expert_transitions);
    if need > max_job_memory_bytes {
        return Err(Error::ResourceExhausted(format!(
            "settings: the job would need about {} MiB (agent_buffer {}, batch {}, hidden {:?}, {expert_transitions} demonstration transitions), over the server's limit of {} MiB per job (--max-job-memory)",
            need >> 20,
            config.agent_buffer,
            config.learner.batch,
            config.learner.hidden,
            max_job_memory_bytes >> 20
        )));
    }
    let name = if r.name.is_empty() { r.algorithm.name().to_owned() } else { r.name.clone() };
    Ok(r.seeds
        .iter()
        .map(|&seed| NewJob {
            name: if r.seeds.len() > 1 { format!("{name}-s{seed}") } else { name.clone() },
            algorithm: r.algorithm.name().to_owned(),
            env: env.clone(),
            seed,
            device: r.device.clone(),
            updates: config.updates as u64,
            config: TrainConfig { seed, ..config.clone() },
            report_every: r.report_every,
            dataset_ids: r.dataset_ids.clone(),
            trace_parent: crate::telemetry::traces::current_traceparent(),
        })
        .collect())
}
