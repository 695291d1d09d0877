//! Training jobs, their datasets and their events. An event is appended with the job's
//! progress in one statement group, so the row and the stream never disagree.
use serde::{Deserialize, Serialize};
use sqlx::Row;

use super::Store;
use crate::error::{Error, Result};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum JobState {
    Queued,
    Running,
    Succeeded,
    Failed,
    Cancelled,
}

impl JobState {
    pub const ALL: [Self; 5] =
        [Self::Queued, Self::Running, Self::Succeeded, Self::Failed, Self::Cancelled];

    pub fn as_str(self) -> &'static str {
        match self {
            Self::Queued => "queued",
            Self::Running => "running",
            Self::Succeeded => "succeeded",
            Self::Failed => "failed",
            Self::Cancelled => "cancelled",
        }
    }

    pub fn is_finished(self) -> bool {
        matches!(self, Self::Succeeded | Self::Failed | Self::Cancelled)
    }

    fn parse(s: &str) -> Result<Self> {
        Self::ALL
            .into_iter()
            .find(|v| v.as_str() == s)
            .ok_or_else(|| Error::Internal(anyhow::anyhow!("stored job state {s:?}")))
    }
}

/// A stored job.
#[derive(Debug, Clone, PartialEq)]
pub struct JobRow {
    pub id: i64,
    pub name: String,
    pub state: JobState,
    pub algorithm: String,
    pub env: String,
    pub seed: u64,
    pub device: String,
    /// JSON of the learner's TrainConfig.
    pub config: String,
    pub report_every: u64,
    pub updates: u64,
    pub step: u64,
    pub attempts: u32,
    pub cancel_requested: bool,
    /// JSON of the newest evaluation.
    pub last_evaluation: Option<String>,
    pub best_success: Option<f64>,
    /// The update of the checkpoint served as `best`, and JSON of its re-test.
    pub best_step: Option<u64>,
    pub best_tested: Option<String>,
    pub message: String,
    pub created_at: String,
    pub started_at: Option<String>,
    pub finished_at: Option<String>,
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
    pub config: String,
    pub report_every: u64,
    pub updates: u64,
    pub dataset_ids: Vec<i64>,
}

/// One stored event.
#[derive(Debug, Clone, PartialEq)]
pub struct EventRow {
    pub job_id: i64,
    pub seq: i64,
    pub at: String,
    /// JSON of the event.
    pub body: String,
}

/// What an event changes on the job row besides appending it.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct JobChange {
    pub step: Option<u64>,
    pub last_evaluation: Option<String>,
    pub best_success: Option<f64>,
    pub best_step: Option<u64>,
    /// JSON of the best checkpoint's re-test.
    pub best_tested: Option<String>,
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
    (SELECT group_concat(jd.dataset_id) FROM (SELECT dataset_id FROM job_datasets WHERE job_id = j.id ORDER BY position) jd) AS dataset_ids";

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
    .bind(&change.last_evaluation)
    .bind(change.best_success)
    .bind(change.best_step.map(|s| s as i64))
    .bind(&change.best_tested)
    .bind(id)
}

async fn append(tx: &mut Tx, job_id: i64, body: &str) -> Result<EventRow> {
    let row = sqlx::query("INSERT INTO job_events (job_id, seq, body) VALUES (?1, (SELECT COALESCE(MAX(seq), 0) + 1 FROM job_events WHERE job_id = ?1), ?2) RETURNING seq, at")
        .bind(job_id)
        .bind(body)
        .fetch_one(&mut **tx)
        .await?;
    Ok(EventRow { job_id, seq: row.get(0), at: row.get(1), body: body.to_owned() })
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
        .bind(&job.config)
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
        let row = sqlx::query(sqlx::AssertSqlSafe(format!(
            "SELECT {JOB_COLUMNS} FROM jobs j WHERE j.id = ?"
        )))
        .bind(id)
        .fetch_optional(&self.pool)
        .await?
        .ok_or_else(|| Error::NotFound(format!("job {id}")))?;
        job_row(&row)
    }

    /// Jobs matching `filter`, newest first.
    pub async fn jobs(&self, filter: &JobFilter) -> Result<Vec<JobRow>> {
        let states: Vec<&str> = filter.states.iter().map(|s| s.as_str()).collect();
        let rows = sqlx::query(sqlx::AssertSqlSafe(format!(
            "SELECT {JOB_COLUMNS} FROM jobs j WHERE (?1 = '' OR instr(?1, ',' || j.state || ',') > 0) AND (?2 IS NULL OR j.algorithm = ?2)
             AND (?3 IS NULL OR EXISTS (SELECT 1 FROM job_datasets d WHERE d.job_id = j.id AND d.dataset_id = ?3)) ORDER BY j.id DESC LIMIT ?4"
        )))
        .bind(if states.is_empty() { String::new() } else { format!(",{},", states.join(",")) })
        .bind(&filter.algorithm)
        .bind(filter.dataset_id)
        .bind(if filter.limit == 0 { 100 } else { i64::from(filter.limit) })
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(job_row).collect()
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
        cancelled_body: &str,
        max_crashes: u32,
        failed_body: impl Fn(&str) -> String,
    ) -> Result<Vec<(i64, JobState)>> {
        let mut tx = self.pool.begin_with("BEGIN IMMEDIATE").await?;
        let rows = sqlx::query(
            "UPDATE jobs SET crashes = crashes + 1,
             state = CASE WHEN cancel_requested THEN 'cancelled' WHEN crashes + 1 >= ?1 THEN 'failed' ELSE 'queued' END,
             finished_at = CASE WHEN cancel_requested OR crashes + 1 >= ?1 THEN strftime('%Y-%m-%dT%H:%M:%fZ', 'now') END
             WHERE state = 'running' RETURNING id, state, crashes",
        )
        .bind(i64::from(max_crashes))
        .fetch_all(&mut *tx)
        .await?;
        let mut out = Vec::new();
        for row in rows {
            let (id, state, crashes): (i64, JobState, i64) =
                (row.get(0), JobState::parse(row.get(1))?, row.get(2));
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
        body: &str,
        change: &JobChange,
    ) -> Result<EventRow> {
        let mut tx = self.pool.begin_with("BEGIN IMMEDIATE").await?;
        let event = append(&mut tx, id, body).await?;
        change_query(id, change).execute(&mut *tx).await?;
        tx.commit().await?;
        Ok(event)
    }

    /// Ends job `id` in `state` with its final event, registering `policy` (if any) in the
    /// same transaction. Returns the policy's id.
    pub async fn finish_job(
        &self,
        id: i64,
        state: JobState,
        message: &str,
        body: impl Fn(Option<i64>) -> String,
        policy: Option<&super::NewPolicy>,
    ) -> Result<Option<i64>> {
        let mut tx = self.pool.begin_with("BEGIN IMMEDIATE").await?;
        let policy_id = match policy {
            Some(p) => Some(super::policies::insert(&mut tx, Some(id), p).await?),
            None => None,
        };
        sqlx::query("UPDATE jobs SET state = ?, message = ?, finished_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now') WHERE id = ?")
            .bind(state.as_str())
            .bind(message)
            .bind(id)
            .execute(&mut *tx)
            .await?;
        append(&mut tx, id, &body(policy_id)).await?;
        tx.commit().await?;
        Ok(policy_id)
    }

    /// A cancel request: a queued job ends now (with `cancelled_body`); a running one is
    /// flagged for its next update. Finished jobs are FAILED_PRECONDITION.
    pub async fn request_cancel(&self, id: i64, cancelled_body: &str) -> Result<JobState> {
        let mut tx = self.pool.begin_with("BEGIN IMMEDIATE").await?;
        let state: String = sqlx::query_scalar("SELECT state FROM jobs WHERE id = ?")
            .bind(id)
            .fetch_optional(&mut *tx)
            .await?
            .ok_or_else(|| Error::NotFound(format!("job {id}")))?;
        let state = JobState::parse(&state)?;
        match state {
            JobState::Queued => {
                sqlx::query("UPDATE jobs SET state = 'cancelled', cancel_requested = 1, finished_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now') WHERE id = ?").bind(id).execute(&mut *tx).await?;
                append(&mut tx, id, cancelled_body).await?;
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
        Ok(state)
    }

    /// Events of job `id` with seq > `after`, in order, at most `limit`.
    pub async fn job_events(&self, id: i64, after: i64, limit: u32) -> Result<Vec<EventRow>> {
        let rows = sqlx::query("SELECT seq, at, body FROM job_events WHERE job_id = ? AND seq > ? ORDER BY seq LIMIT ?")
            .bind(id)
            .bind(after)
            .bind(i64::from(limit))
            .fetch_all(&self.pool)
            .await?;
        Ok(rows
            .into_iter()
            .map(|r| EventRow { job_id: id, seq: r.get(0), at: r.get(1), body: r.get(2) })
            .collect())
    }
}

fn job_row(row: &sqlx::sqlite::SqliteRow) -> Result<JobRow> {
    let datasets: Option<String> = row.get("dataset_ids");
    Ok(JobRow {
        id: row.get("id"),
        name: row.get("name"),
        state: JobState::parse(row.get("state"))?,
        algorithm: row.get("algorithm"),
        env: row.get("env"),
        seed: row.get::<i64, _>("seed") as u64,
        device: row.get("device"),
        config: row.get("config"),
        report_every: row.get::<i64, _>("report_every") as u64,
        updates: row.get::<i64, _>("updates") as u64,
        step: row.get::<i64, _>("step") as u64,
        attempts: row.get::<i64, _>("attempts") as u32,
        cancel_requested: row.get("cancel_requested"),
        last_evaluation: row.get("last_evaluation"),
        best_success: row.get("best_success"),
        best_step: row.get::<Option<i64>, _>("best_step").map(|s| s as u64),
        best_tested: row.get("best_tested"),
        message: row.get("message"),
        created_at: row.get("created_at"),
        started_at: row.get("started_at"),
        finished_at: row.get("finished_at"),
        dataset_ids: datasets
            .unwrap_or_default()
            .split(',')
            .filter_map(|s| s.parse().ok())
            .collect(),
        policy_id: row.get("policy_id"),
        last_seq: row.get("last_seq"),
    })
}
