//! Training jobs, their datasets and their events. An event is appended with the job's
//! progress in one statement group, so the row and the stream never disagree.
use sqlx::types::Json;

use super::{Dialect, Store, on_pool};
use crate::error::{Error, Result};
use crate::jobs::{Event, JobState};
use crate::learn::evaluate::Evaluation;
use crate::learn::train::TrainConfig;

/// A stored job, as [`JOB_COLUMNS`] selects it.
#[derive(Debug, Clone, PartialEq, sqlx::FromRow)]
pub struct JobRow {
    pub id: i64,
    pub name: String,
    pub state: JobState,
    pub algorithm: String,
    pub env: String,
    #[sqlx(try_from = "i64")]
    pub seed: u64,
    pub device: String,
    #[sqlx(json)]
    pub config: TrainConfig,
    #[sqlx(try_from = "i64")]
    pub report_every: u64,
    #[sqlx(try_from = "i64")]
    pub updates: u64,
    #[sqlx(try_from = "i64")]
    pub step: u64,
    #[sqlx(try_from = "i64")]
    pub attempts: u32,
    pub cancel_requested: bool,
    /// The newest evaluation.
    #[sqlx(json(nullable))]
    pub last_evaluation: Option<Evaluation>,
    pub best_success: Option<f64>,
    /// The update of the checkpoint served as `best`, and its re-test.
    #[sqlx(try_from = "super::NullableBigint")]
    pub best_step: Option<u64>,
    #[sqlx(json(nullable))]
    pub best_tested: Option<Evaluation>,
    pub message: String,
    pub created_at: String,
    pub started_at: Option<String>,
    pub finished_at: Option<String>,
    #[sqlx(json)]
    pub dataset_ids: Vec<i64>,
    pub policy_id: Option<i64>,
    pub last_seq: i64,
}

/// A job to queue.
#[derive(Debug, Clone)]
pub struct NewJob {
    pub name: String,
    pub algorithm: String,
    pub env: String,
    pub seed: u64,
    pub device: String,
    pub config: TrainConfig,
    pub report_every: u64,
    pub updates: u64,
    pub dataset_ids: Vec<i64>,
}

/// One stored event.
#[derive(Debug, Clone, PartialEq, sqlx::FromRow)]
pub struct EventRow {
    pub job_id: i64,
    pub seq: i64,
    pub at: String,
    #[sqlx(json)]
    pub body: Event,
}

/// What an event changes on the job row besides appending it.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct JobChange {
    pub step: Option<u64>,
    pub last_evaluation: Option<Evaluation>,
    pub best_success: Option<f64>,
    pub best_step: Option<u64>,
    /// The best checkpoint's re-test.
    pub best_tested: Option<Evaluation>,
}

/// Filters of [`Store::jobs`]; empty fields filter nothing.
#[derive(Debug, Clone, Default)]
pub struct JobFilter {
    pub states: Vec<JobState>,
    pub algorithm: Option<String>,
    pub dataset_id: Option<i64>,
    pub limit: u32,
}

/// The columns of a [`JobRow`], from `jobs j`; the job's dataset ids as a JSON array.
fn job_columns(d: Dialect) -> &'static str {
    match d {
        Dialect::Sqlite => concat!(
            "j.id, j.name, j.state, j.algorithm, j.env, j.seed, j.device, j.config, j.report_every, j.updates, j.step, j.attempts,
    j.cancel_requested, j.last_evaluation, j.best_success, j.best_step, j.best_tested, j.message, j.created_at, j.started_at, j.finished_at,
    (SELECT p.id FROM policies p WHERE p.job_id = j.id) AS policy_id,
    (SELECT COALESCE(MAX(e.seq), 0) FROM job_events e WHERE e.job_id = j.id) AS last_seq,",
            "
    (SELECT json_group_array(jd.dataset_id) FROM (SELECT dataset_id FROM job_datasets WHERE job_id = j.id ORDER BY position) jd) AS dataset_ids"
        ),
        Dialect::Postgres => concat!(
            "j.id, j.name, j.state, j.algorithm, j.env, j.seed, j.device, j.config, j.report_every, j.updates, j.step, j.attempts,
    j.cancel_requested, j.last_evaluation, j.best_success, j.best_step, j.best_tested, j.message, j.created_at, j.started_at, j.finished_at,
    (SELECT p.id FROM policies p WHERE p.job_id = j.id) AS policy_id,
    (SELECT COALESCE(MAX(e.seq), 0) FROM job_events e WHERE e.job_id = j.id) AS last_seq,",
            "
    (SELECT COALESCE(json_agg(jd.dataset_id ORDER BY jd.position), '[]'::json) FROM job_datasets jd WHERE jd.job_id = j.id) AS dataset_ids"
        ),
    }
}

/// Runs the UPDATE that applies a [`JobChange`] to job `$id` (unset fields keep their
/// values) on `$executor`.
macro_rules! apply_change {
    ($executor:expr, $id:expr, $change:expr) => {{
        let change: &JobChange = $change;
        sqlx::query(
            "UPDATE jobs SET step = COALESCE($1, step), last_evaluation = COALESCE($2, last_evaluation), best_success = COALESCE($3, best_success),
             best_step = COALESCE($4, best_step), best_tested = COALESCE($5, best_tested) WHERE id = $6",
        )
        .bind(change.step.map(|s| s as i64))
        .bind(change.last_evaluation.map(Json))
        .bind(change.best_success)
        .bind(change.best_step.map(|s| s as i64))
        .bind(change.best_tested.map(Json))
        .bind($id)
        .execute($executor)
        .await?;
    }};
}

/// Appends event `$body` of job `$job_id` inside transaction `$tx`; the stored [`EventRow`].
macro_rules! append {
    ($tx:expr, $job_id:expr, $body:expr) => {{
        let (job_id, body): (i64, &Event) = ($job_id, $body);
        let (seq, at): (i64, String) = sqlx::query_as("INSERT INTO job_events (job_id, seq, body) VALUES ($1, (SELECT COALESCE(MAX(seq), 0) + 1 FROM job_events WHERE job_id = $1), $2) RETURNING seq, at")
            .bind(job_id)
            .bind(Json(body))
            .fetch_one(&mut *$tx)
            .await?;
        EventRow { job_id, seq, at, body: body.clone() }
    }};
}

/// Inserts queued jobs `$jobs: &[NewJob]` inside transaction `$tx`, refusing more than
/// `$max_queued` waiting in all; their ids.
macro_rules! insert_jobs {
    ($tx:expr, $jobs:expr, $max_queued:expr) => {{
        let (jobs, max_queued): (&[$crate::store::NewJob], usize) = ($jobs, $max_queued);
        let queued: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM jobs WHERE state = 'queued'")
            .fetch_one(&mut *$tx)
            .await?;
        if queued as usize + jobs.len() > max_queued {
            return Err($crate::error::Error::ResourceExhausted(format!(
                "{queued} jobs queued; {} more would pass the limit of {max_queued}",
                jobs.len()
            )));
        }
        let mut ids = Vec::with_capacity(jobs.len());
        for job in jobs {
            let id: i64 = sqlx::query_scalar(
                "INSERT INTO jobs (name, state, algorithm, env, seed, device, config, report_every, updates) VALUES ($1, 'queued', $2, $3, $4, $5, $6, $7, $8) RETURNING id",
            )
            .bind(&job.name)
            .bind(&job.algorithm)
            .bind(&job.env)
            .bind(job.seed as i64)
            .bind(&job.device)
            .bind(sqlx::types::Json(&job.config))
            .bind(job.report_every as i64)
            .bind(job.updates as i64)
            .fetch_one(&mut *$tx)
            .await?;
            for (position, dataset) in job.dataset_ids.iter().enumerate() {
                sqlx::query("INSERT INTO job_datasets (job_id, position, dataset_id) VALUES ($1, $2, $3)")
                    .bind(id)
                    .bind(position as i64)
                    .bind(dataset)
                    .execute(&mut *$tx)
                    .await?;
            }
            ids.push(id);
        }
        ids
    }};
}
pub(super) use insert_jobs;

impl Store {
    /// Queues jobs in one transaction, refusing more than `max_queued` waiting in all.
    pub async fn insert_jobs(&self, jobs: &[NewJob], max_queued: usize) -> Result<Vec<i64>> {
        on_pool!(self, |p, d| {
            let mut tx = p.begin_with(d.begin_write()).await?;
            let ids = insert_jobs!(tx, jobs, max_queued);
            tx.commit().await?;
            Ok(ids)
        })
    }

    pub async fn job(&self, id: i64) -> Result<JobRow> {
        on_pool!(self, |p, d| {
            sqlx::query_as(sqlx::AssertSqlSafe(format!(
                "SELECT {} FROM jobs j WHERE j.id = $1",
                job_columns(d)
            )))
            .bind(id)
            .fetch_optional(p)
            .await?
            .ok_or_else(|| Error::NotFound(format!("job {id}")))
        })
    }

    /// Jobs matching `filter`, newest first.
    pub async fn jobs(&self, filter: &JobFilter) -> Result<Vec<JobRow>> {
        let states: Vec<&str> = filter.states.iter().map(|s| s.as_str()).collect();
        let states =
            if states.is_empty() { String::new() } else { format!(",{},", states.join(",")) };
        let limit = if filter.limit == 0 { 100 } else { i64::from(filter.limit) };
        on_pool!(self, |p, d| {
            Ok(sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "SELECT {} FROM jobs j WHERE ($1 = '' OR $1 LIKE '%,' || j.state || ',%') AND ($2 IS NULL OR j.algorithm = $2)
             AND ($3 IS NULL OR EXISTS (SELECT 1 FROM job_datasets d WHERE d.job_id = j.id AND d.dataset_id = $3)) ORDER BY j.id DESC LIMIT $4",
            job_columns(d)
        )))
        .bind(&states)
        .bind(&filter.algorithm)
        .bind(filter.dataset_id)
        .bind(limit)
        .fetch_all(p)
        .await?)
        })
    }

    /// Marks the oldest queued job running for server start `start_id` and returns it.
    pub async fn claim_next_job(&self, start_id: i64) -> Result<Option<JobRow>> {
        let id: Option<i64> = on_pool!(self, |p, d| {
            sqlx::query_scalar(sqlx::AssertSqlSafe(format!(
                "UPDATE jobs SET state = 'running', attempts = attempts + 1, start_id = $1, started_at = COALESCE(started_at, {})
                 WHERE id = (SELECT id FROM jobs WHERE state = 'queued' ORDER BY id LIMIT 1) RETURNING id",
                d.now()
            )))
            .bind(start_id)
            .fetch_optional(p)
            .await?
        });
        match id {
            Some(id) => Ok(Some(self.job(id).await?)),
            None => Ok(None),
        }
    }

    /// After a crash or restart: jobs left running go back to the queue (to resume from their
    /// saved run), or are cancelled where a cancel was asked, or fail where this was the
    /// `max_crashes`-th time the process died while they ran. Returns (id, new state) of
    /// each; the cancelled ones get the event `cancelled_body`, the failed ones
    /// `failed_body(message)`.
    pub async fn requeue_interrupted_jobs(
        &self,
        cancelled_body: &Event,
        max_crashes: u32,
        failed_body: impl Fn(&str) -> Event,
    ) -> Result<Vec<(i64, JobState)>> {
        on_pool!(self, |p, d| {
            let mut tx = p.begin_with(d.begin_write()).await?;
            let rows: Vec<(i64, JobState, i64)> = sqlx::query_as(sqlx::AssertSqlSafe(format!(
                "UPDATE jobs SET crashes = crashes + 1,
                 state = CASE WHEN cancel_requested THEN 'cancelled' WHEN crashes + 1 >= $1 THEN 'failed' ELSE 'queued' END,
                 finished_at = CASE WHEN cancel_requested OR crashes + 1 >= $1 THEN {} END
                 WHERE state = 'running' RETURNING id, state, crashes",
                d.now()
            )))
            .bind(i64::from(max_crashes))
            .fetch_all(&mut *tx)
            .await?;
            let mut out = Vec::new();
            for (id, state, crashes) in rows {
                match state {
                    JobState::Cancelled => drop(append!(tx, id, cancelled_body)),
                    JobState::Failed => {
                        let message = format!(
                            "failed: the server process died {crashes} times while this job ran (killed, out of memory, or a crash); it is not resumed again (--max-job-crashes {max_crashes})"
                        );
                        sqlx::query("UPDATE jobs SET message = $1 WHERE id = $2")
                            .bind(&message)
                            .bind(id)
                            .execute(&mut *tx)
                            .await?;
                        append!(tx, id, &failed_body(&message));
                    }
                    _ => {}
                }
                out.push((id, state));
            }
            tx.commit().await?;
            Ok(out)
        })
    }

    /// A running job goes back to the queue (the server is stopping; its run is saved).
    pub async fn requeue_job(&self, id: i64) -> Result<()> {
        on_pool!(self, |p, d| {
            sqlx::query("UPDATE jobs SET state = 'queued' WHERE id = $1 AND state = 'running'")
                .bind(id)
                .execute(p)
                .await?;
        });
        Ok(())
    }

    /// Applies `change` to job `id`'s row.
    pub async fn update_job(&self, id: i64, change: &JobChange) -> Result<()> {
        on_pool!(self, |p, d| apply_change!(p, id, change));
        Ok(())
    }

    /// Appends one event of job `id` and applies `change` to the row.
    pub async fn append_job_event(
        &self,
        id: i64,
        body: &Event,
        change: &JobChange,
    ) -> Result<EventRow> {
        on_pool!(self, |p, d| {
            let mut tx = p.begin_with(d.begin_write()).await?;
            let event = append!(tx, id, body);
            apply_change!(&mut *tx, id, change);
            tx.commit().await?;
            Ok(event)
        })
    }

    /// Ends job `id` in `state` with its final event, registering `policy` (if any) in the
    /// same transaction. Returns the policy's id and the stored event.
    pub async fn finish_job(
        &self,
        id: i64,
        state: JobState,
        message: &str,
        body: impl Fn(Option<i64>) -> Event,
        policy: Option<&super::NewPolicy>,
    ) -> Result<(Option<i64>, EventRow)> {
        on_pool!(self, |p, d| {
            let mut tx = p.begin_with(d.begin_write()).await?;
            let policy_id = match policy {
                Some(policy) => Some(super::policies::insert_policy!(tx, Some(id), policy)),
                None => None,
            };
            sqlx::query(sqlx::AssertSqlSafe(format!(
                "UPDATE jobs SET state = $1, message = $2, finished_at = {} WHERE id = $3",
                d.now()
            )))
            .bind(state)
            .bind(message)
            .bind(id)
            .execute(&mut *tx)
            .await?;
            let event = append!(tx, id, &body(policy_id));
            tx.commit().await?;
            Ok((policy_id, event))
        })
    }

    /// A cancel request: a queued job ends now (with `cancelled_body`, returned as stored); a
    /// running one is flagged for its next update. Finished jobs are FAILED_PRECONDITION.
    pub async fn request_cancel(
        &self,
        id: i64,
        cancelled_body: &Event,
    ) -> Result<(JobState, Option<EventRow>)> {
        on_pool!(self, |p, d| {
            let mut tx = p.begin_with(d.begin_write()).await?;
            // FOR UPDATE on PostgreSQL: the state read here is the one the update changes.
            let state: JobState = sqlx::query_scalar(match d {
                Dialect::Sqlite => "SELECT state FROM jobs WHERE id = $1",
                Dialect::Postgres => "SELECT state FROM jobs WHERE id = $1 FOR UPDATE",
            })
            .bind(id)
            .fetch_optional(&mut *tx)
            .await?
            .ok_or_else(|| Error::NotFound(format!("job {id}")))?;
            let mut cancelled = None;
            match state {
                JobState::Queued => {
                    sqlx::query(sqlx::AssertSqlSafe(format!(
                        "UPDATE jobs SET state = 'cancelled', cancel_requested = TRUE, finished_at = {} WHERE id = $1",
                        d.now()
                    )))
                    .bind(id)
                    .execute(&mut *tx)
                    .await?;
                    cancelled = Some(append!(tx, id, cancelled_body));
                }
                JobState::Running => {
                    sqlx::query("UPDATE jobs SET cancel_requested = TRUE WHERE id = $1")
                        .bind(id)
                        .execute(&mut *tx)
                        .await?;
                }
                finished => {
                    return Err(Error::FailedPrecondition(format!(
                        "job {id} has already {}",
                        match finished {
                            JobState::Succeeded => "succeeded",
                            JobState::Failed => "failed",
                            _ => "been cancelled",
                        }
                    )));
                }
            }
            tx.commit().await?;
            Ok((state, cancelled))
        })
    }

    /// Events of job `id` with seq > `after`, in order, at most `limit`.
    pub async fn job_events(&self, id: i64, after: i64, limit: u32) -> Result<Vec<EventRow>> {
        on_pool!(self, |p, d| {
            Ok(sqlx::query_as(
            "SELECT job_id, seq, at, body FROM job_events WHERE job_id = $1 AND seq > $2 ORDER BY seq LIMIT $3"
        )
        .bind(id)
        .bind(after)
        .bind(i64::from(limit))
        .fetch_all(p)
        .await?)
        })
    }
}
