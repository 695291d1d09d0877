//! Training jobs, their datasets and their events. An event is appended with the job's
//! progress in one statement group, so the row and the stream never disagree.
use sqlx::types::Json;

use super::Store;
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
    pub seed: u64,
    pub device: String,
    #[sqlx(json)]
    pub config: TrainConfig,
    pub report_every: u64,
    pub updates: u64,
    pub step: u64,
    pub attempts: u32,
    pub cancel_requested: bool,
    /// The newest evaluation.
    #[sqlx(json(nullable))]
    pub last_evaluation: Option<Evaluation>,
    pub best_success: Option<f64>,
    /// The update of the checkpoint served as `best`, and its re-test.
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

const JOB_COLUMNS: &str = "j.id, j.name, j.state, j.algorithm, j.env, j.seed, j.device, j.config, j.report_every, j.updates, j.step, j.attempts,
    j.cancel_requested, j.last_evaluation, j.best_success, j.best_step, j.best_tested, j.message, j.created_at, j.started_at, j.finished_at,
    (SELECT p.id FROM policies p WHERE p.job_id = j.id) AS policy_id,
    (SELECT COALESCE(MAX(e.seq), 0) FROM job_events e WHERE e.job_id = j.id) AS last_seq,
    (SELECT json_group_array(jd.dataset_id) FROM (SELECT dataset_id FROM job_datasets WHERE job_id = j.id ORDER BY position) jd) AS dataset_ids";

pub(super) type Tx = sqlx::Transaction<'static, sqlx::Sqlite>;

/// The UPDATE that applies `change` to job `id` (unset fields keep their values).
fn change_query(
    id: i64,
    change: &JobChange,
) -> sqlx::query::Query<'_, sqlx::Sqlite, sqlx::sqlite::SqliteArguments> {
    sqlx::query(
        "UPDATE jobs SET step = COALESCE(?, step), last_evaluation = COALESCE(?, last_evaluation), best_success = COALESCE(?, best_success),
         best_step = COALESCE(?, best_step), best_tested = COALESCE(?, best_tested) WHERE id = ?",
    )
    .bind(change.step.map(|s| s as i64))
    .bind(change.last_evaluation.map(Json))
    .bind(change.best_success)
    .bind(change.best_step.map(|s| s as i64))
    .bind(change.best_tested.map(Json))
    .bind(id)
}

async fn append(tx: &mut Tx, job_id: i64, body: &Event) -> Result<EventRow> {
    let (seq, at): (i64, String) = sqlx::query_as("INSERT INTO job_events (job_id, seq, body) VALUES (?1, (SELECT COALESCE(MAX(seq), 0) + 1 FROM job_events WHERE job_id = ?1), ?2) RETURNING seq, at")
        .bind(job_id)
        .bind(Json(body))
        .fetch_one(&mut **tx)
        .await?;
    Ok(EventRow { job_id, seq, at, body: body.clone() })
}

/// Inserts queued jobs inside `tx`.
pub(super) async fn insert_jobs(
    tx: &mut Tx,
    jobs: &[NewJob],
    max_queued: usize,
) -> Result<Vec<i64>> {
    let queued: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM jobs WHERE state = 'queued'")
        .fetch_one(&mut **tx)
        .await?;
    if queued as usize + jobs.len() > max_queued {
        return Err(Error::ResourceExhausted(format!(
            "{queued} jobs queued; {} more would pass the limit of {max_queued}",
            jobs.len()
        )));
    }
    let mut ids = Vec::with_capacity(jobs.len());
    for job in jobs {
        let id: i64 = sqlx::query_scalar(
            "INSERT INTO jobs (name, state, algorithm, env, seed, device, config, report_every, updates) VALUES (?, 'queued', ?, ?, ?, ?, ?, ?, ?) RETURNING id",
        )
        .bind(&job.name)
        .bind(&job.algorithm)
        .bind(&job.env)
        .bind(job.seed as i64)
        .bind(&job.device)
        .bind(Json(&job.config))
        .bind(job.report_every as i64)
        .bind(job.updates as i64)
        .fetch_one(&mut **tx)
        .await?;
        for (position, dataset) in job.dataset_ids.iter().enumerate() {
            sqlx::query("INSERT INTO job_datasets (job_id, position, dataset_id) VALUES (?, ?, ?)")
                .bind(id)
                .bind(position as i64)
                .bind(dataset)
                .execute(&mut **tx)
                .await?;
        }
        ids.push(id);
    }
    Ok(ids)
}

impl Store {
    /// Queues jobs in one transaction, refusing more than `max_queued` waiting in all.
    pub async fn insert_jobs(&self, jobs: &[NewJob], max_queued: usize) -> Result<Vec<i64>> {
        let mut tx = self.pool.begin_with("BEGIN IMMEDIATE").await?;
        let ids = insert_jobs(&mut tx, jobs, max_queued).await?;
        tx.commit().await?;
        Ok(ids)
    }

    pub async fn job(&self, id: i64) -> Result<JobRow> {
        sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "SELECT {JOB_COLUMNS} FROM jobs j WHERE j.id = ?"
        )))
        .bind(id)
        .fetch_optional(&self.pool)
        .await?
        .ok_or_else(|| Error::NotFound(format!("job {id}")))
    }

    /// Jobs matching `filter`, newest first.
    pub async fn jobs(&self, filter: &JobFilter) -> Result<Vec<JobRow>> {
        let states: Vec<&str> = filter.states.iter().map(|s| s.as_str()).collect();
        Ok(sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "SELECT {JOB_COLUMNS} FROM jobs j WHERE (?1 = '' OR instr(?1, ',' || j.state || ',') > 0) AND (?2 IS NULL OR j.algorithm = ?2)
             AND (?3 IS NULL OR EXISTS (SELECT 1 FROM job_datasets d WHERE d.job_id = j.id AND d.dataset_id = ?3)) ORDER BY j.id DESC LIMIT ?4"
        )))
        .bind(if states.is_empty() { String::new() } else { format!(",{},", states.join(",")) })
        .bind(&filter.algorithm)
        .bind(filter.dataset_id)
        .bind(if filter.limit == 0 { 100 } else { i64::from(filter.limit) })
        .fetch_all(&self.pool)
        .await?)
    }

    /// Marks the oldest queued job running for server start `start_id` and returns it.
    pub async fn claim_next_job(&self, start_id: i64) -> Result<Option<JobRow>> {
        let id: Option<i64> = sqlx::query_scalar(
            "UPDATE jobs SET state = 'running', attempts = attempts + 1, start_id = ?, started_at = COALESCE(started_at, strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
             WHERE id = (SELECT id FROM jobs WHERE state = 'queued' ORDER BY id LIMIT 1) RETURNING id",
        )
        .bind(start_id)
        .fetch_optional(&self.pool)
        .await?;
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
        let mut tx = self.pool.begin_with("BEGIN IMMEDIATE").await?;
        let rows: Vec<(i64, JobState, i64)> = sqlx::query_as(
            "UPDATE jobs SET crashes = crashes + 1,
             state = CASE WHEN cancel_requested THEN 'cancelled' WHEN crashes + 1 >= ?1 THEN 'failed' ELSE 'queued' END,
             finished_at = CASE WHEN cancel_requested OR crashes + 1 >= ?1 THEN strftime('%Y-%m-%dT%H:%M:%fZ', 'now') END
             WHERE state = 'running' RETURNING id, state, crashes",
        )
        .bind(i64::from(max_crashes))
        .fetch_all(&mut *tx)
        .await?;
        let mut out = Vec::new();
        for (id, state, crashes) in rows {
            match state {
                JobState::Cancelled => drop(append(&mut tx, id, cancelled_body).await?),
                JobState::Failed => {
                    let message = format!(
                        "failed: the server process died {crashes} times while this job ran (killed, out of memory, or a crash); it is not resumed again (--max-job-crashes {max_crashes})"
                    );
                    sqlx::query("UPDATE jobs SET message = ? WHERE id = ?")
                        .bind(&message)
                        .bind(id)
                        .execute(&mut *tx)
                        .await?;
                    append(&mut tx, id, &failed_body(&message)).await?;
                }
                _ => {}
            }
            out.push((id, state));
        }
        tx.commit().await?;
        Ok(out)
    }

    /// A running job goes back to the queue (the server is stopping; its run is saved).
    pub async fn requeue_job(&self, id: i64) -> Result<()> {
        sqlx::query("UPDATE jobs SET state = 'queued' WHERE id = ? AND state = 'running'")
            .bind(id)
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    /// Applies `change` to job `id`'s row.
    pub async fn update_job(&self, id: i64, change: &JobChange) -> Result<()> {
        change_query(id, change).execute(&self.pool).await?;
        Ok(())
    }

    /// Appends one event of job `id` and applies `change` to the row.
    pub async fn append_job_event(
        &self,
        id: i64,
        body: &Event,
        change: &JobChange,
    ) -> Result<EventRow> {
        let mut tx = self.pool.begin_with("BEGIN IMMEDIATE").await?;
        let event = append(&mut tx, id, body).await?;
        change_query(id, change).execute(&mut *tx).await?;
        tx.commit().await?;
        Ok(event)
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
        let mut tx = self.pool.begin_with("BEGIN IMMEDIATE").await?;
        let policy_id = match policy {
            Some(p) => Some(super::policies::insert(&mut tx, Some(id), p).await?),
            None => None,
        };
        sqlx::query("UPDATE jobs SET state = ?, message = ?, finished_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now') WHERE id = ?")
            .bind(state)
            .bind(message)
            .bind(id)
            .execute(&mut *tx)
            .await?;
        let event = append(&mut tx, id, &body(policy_id)).await?;
        tx.commit().await?;
        Ok((policy_id, event))
    }

    /// A cancel request: a queued job ends now (with `cancelled_body`, returned as stored); a
    /// running one is flagged for its next update. Finished jobs are FAILED_PRECONDITION.
    pub async fn request_cancel(
        &self,
        id: i64,
        cancelled_body: &Event,
    ) -> Result<(JobState, Option<EventRow>)> {
        let mut tx = self.pool.begin_with("BEGIN IMMEDIATE").await?;
        let state: JobState = sqlx::query_scalar("SELECT state FROM jobs WHERE id = ?")
            .bind(id)
            .fetch_optional(&mut *tx)
            .await?
            .ok_or_else(|| Error::NotFound(format!("job {id}")))?;
        let mut cancelled = None;
        match state {
            JobState::Queued => {
                sqlx::query("UPDATE jobs SET state = 'cancelled', cancel_requested = 1, finished_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now') WHERE id = ?").bind(id).execute(&mut *tx).await?;
                cancelled = Some(append(&mut tx, id, cancelled_body).await?);
            }
            JobState::Running => {
                sqlx::query("UPDATE jobs SET cancel_requested = 1 WHERE id = ?")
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
    }

    /// Events of job `id` with seq > `after`, in order, at most `limit`.
    pub async fn job_events(&self, id: i64, after: i64, limit: u32) -> Result<Vec<EventRow>> {
        Ok(sqlx::query_as("SELECT job_id, seq, at, body FROM job_events WHERE job_id = ? AND seq > ? ORDER BY seq LIMIT ?")
            .bind(id)
            .bind(after)
            .bind(i64::from(limit))
            .fetch_all(&self.pool)
            .await?)
    }
}
