//! The gauges, set every [`EVERY`] from what the process holds (its leases, its policy
//! cache, its Control streams, its uploads, its database pool) and, in `serve`, from the
//! database (jobs by state, the queue, each running job's rates, whichever process runs it).
//! A gauge not set again for [`super::GAUGE_IDLE`] is dropped, so a job's go with it.
use std::sync::Arc;
use std::sync::atomic::{AtomicI64, Ordering};
use std::time::Duration;

use metrics::gauge;

use super::Role;
use crate::jobs::Scheduler;
use crate::store::Store;

/// How often the gauges are set.
pub const EVERY: Duration = Duration::from_secs(5);

/// Control streams open in this process ([`ControlStream`]), read by the sampler.
static CONTROL_STREAMS_OPEN: AtomicI64 = AtomicI64::new(0);

/// One open Control stream, counted in [`CONTROL_STREAMS_OPEN`] until dropped.
#[derive(Debug)]
pub struct ControlStream(());

impl ControlStream {
    pub fn opened() -> Self {
        CONTROL_STREAMS_OPEN.fetch_add(1, Ordering::Relaxed);
        Self(())
    }
}

impl Drop for ControlStream {
    fn drop(&mut self) {
        CONTROL_STREAMS_OPEN.fetch_sub(1, Ordering::Relaxed);
    }
}

/// Sets the gauges every [`EVERY`] until the runtime ends; `api` is `serve`'s handlers'
/// context (its policy cache and upload budget), None in a worker.
pub fn spawn(
    role: Role,
    store: Store,
    scheduler: Scheduler,
    api: Option<Arc<crate::api::Context>>,
) {
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(EVERY);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tick.tick().await;
            sample(role, &store, &scheduler, api.as_ref()).await;
        }
    });
}

async fn sample(
    role: Role,
    store: &Store,
    scheduler: &Scheduler,
    api: Option<&Arc<crate::api::Context>>,
) {
    gauge!(super::BUILD_INFO, "version" => crate::VERSION, "role" => role.name()).set(1.0);
    let pool = store.pool_stats();
    gauge!(super::DB_CONNECTIONS, "state" => "idle").set(f64::from(pool.idle));
    gauge!(super::DB_CONNECTIONS, "state" => "in_use")
        .set(f64::from(pool.open.saturating_sub(pool.idle)));
    gauge!(super::DB_MAX_CONNECTIONS).set(f64::from(pool.max));
    gauge!(super::WORKER_LEASES).set(scheduler.running_count() as f64);
    let Some(ctx) = api else { return };
    gauge!(super::CONTROL_STREAMS).set(CONTROL_STREAMS_OPEN.load(Ordering::Relaxed) as f64);
    gauge!(super::POLICY_CACHE_ENTRIES).set(ctx.policies.entries() as f64);
    let budget =
        ctx.limits.max_inflight_upload_bytes.min(tokio::sync::Semaphore::MAX_PERMITS as u64);
    let free = ctx.upload_budget.available_permits() as u64;
    gauge!(super::UPLOAD_BUDGET_BYTES).set(budget as f64);
    gauge!(super::UPLOAD_INFLIGHT_BYTES).set(budget.saturating_sub(free) as f64);
    match store.job_counts().await {
        Ok(counts) => {
            let mut by_state = [0i64; 5];
            let (mut queue, mut held) = (0, 0);
            for (state, is_held, n) in counts {
                let Some(i) = crate::jobs::JobState::ALL.iter().position(|s| s.as_str() == state)
                else {
                    continue;
                };
                by_state[i] += n;
                if state == "queued" && !is_held {
                    queue += n;
                }
                if is_held && (state == "queued" || state == "running") {
                    held += n;
                }
            }
            for (state, n) in crate::jobs::JobState::ALL.iter().zip(by_state) {
                gauge!(super::JOBS, "state" => state.as_str()).set(n as f64);
            }
            gauge!(super::JOBS_QUEUE_DEPTH).set(queue as f64);
            gauge!(super::JOBS_HELD).set(held as f64);
        }
        Err(e) => tracing::warn!(error = %e, "counting the jobs for the metrics"),
    }
    let running = crate::store::JobFilter {
        states: vec![crate::jobs::JobState::Running],
        limit: 1000,
        ..Default::default()
    };
    match store.jobs(&running).await {
        Ok(jobs) => {
            for job in jobs {
                let id = job.id.to_string();
                gauge!(super::JOB_STEP, "job" => id.clone()).set(job.step as f64);
                if let Some(rate) = job.updates_per_sec {
                    gauge!(super::JOB_UPDATES_PER_SECOND, "job" => id.clone()).set(rate);
                    let steps = job.config.env_steps_per_update as f64;
                    gauge!(super::JOB_ENV_STEPS_PER_SECOND, "job" => id.clone()).set(rate * steps);
                }
                if let Some(e) = job.last_evaluation {
                    gauge!(super::JOB_SCREENING_SUCCESS, "job" => id.clone(), "criterion" => "grasp")
                        .set(e.grasp_success_rate);
                    gauge!(super::JOB_SCREENING_SUCCESS, "job" => id, "criterion" => "lift")
                        .set(e.lift_success_rate);
                }
            }
        }
        Err(e) => tracing::warn!(error = %e, "reading the running jobs for the metrics"),
    }
}
