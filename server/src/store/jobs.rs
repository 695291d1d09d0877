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
    #[sqlx(try_from = "crate::store::Bits64")]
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
    /// On hold: queued, no worker claims it; running, it stops at its next update.
    pub held: bool,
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
    /// The worker running the job, or that ran it last.
    pub worker: Option<String>,
    /// A running job's mean rate over its attempt so far, as of its newest progress event
    /// (none before the attempt's first).
    pub updates_per_sec: Option<f64>,
    /// The last update where the updates stopped before the budget (`patience`).
    #[sqlx(try_from = "super::NullableBigint")]
    pub stopped_early_at: Option<u64>,
}

impl JobRow {
    /// The update the job's training ends at: its budget, or where it stopped early.
    pub fn last_update(&self) -> u64 {
        self.stopped_early_at.unwrap_or(self.updates)
    }
}

#[cfg(test)]
impl JobRow {
    /// A succeeded job of `algorithm`'s default settings at `seed`, 50 000 updates on dataset
    /// 1, for tests that need a row (change what they look at with `..`).
    pub fn sample(id: i64, algorithm: crate::learn::objectives::Algorithm, seed: u64) -> JobRow {
        let mut config = TrainConfig::preset("", algorithm).expect("the default preset");
        config.seed = seed;
        JobRow {
            id,
            name: format!("job {id}"),
            state: JobState::Succeeded,
            algorithm: algorithm.name().to_owned(),
            env: String::new(),
            seed,
            device: "cpu".into(),
            config,
            report_every: 100,
            updates: 50_000,
            step: 50_000,
            attempts: 1,
            cancel_requested: false,
            held: false,
            last_evaluation: None,
            best_success: None,
            best_step: None,
            best_tested: None,
            message: String::new(),
            created_at: String::new(),
            started_at: None,
            finished_at: None,
            dataset_ids: vec![1],
            policy_id: None,
            last_seq: 0,
            worker: None,
            updates_per_sec: None,
            stopped_early_at: None,
        }
    }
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
    /// Decoded leniently: a stored body this build cannot read (a number it cannot take,
    /// a kind from a newer build) is [`Event::Unreadable`], so that one bad event never
    /// fails a Watch or a listing of the job.
    #[sqlx(try_from = "sqlx::types::Json<serde_json::Value>")]
    pub body: Event,
}

impl From<sqlx::types::Json<serde_json::Value>> for Event {
    fn from(body: sqlx::types::Json<serde_json::Value>) -> Self {
        Event::from_value(body.0)
    }
}

/// PostgreSQL's channel of stored job events (payload `JOB:SEQ`).
pub const EVENTS_CHANNEL: &str = "ciql_job_events";
/// PostgreSQL's channel that jobs were queued (new, or back in the queue).
pub const QUEUED_CHANNEL: &str = "ciql_jobs_queued";

/// A worker's claim on a job: its name and the claim's attempt number (each claim
/// counts one more). Every write about a running job carries it; after another claim took
/// the job over, the write changes nothing and answers [`Error::LeaseLost`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Lease {
    pub job_id: i64,
    pub worker: String,
    pub attempt: u32,
}

impl Lease {
    pub fn of(job: &JobRow, worker: &str) -> Lease {
        Lease { job_id: job.id, worker: worker.to_owned(), attempt: job.attempts }
    }
}

/// A running job whose lease [`Store::renew_leases`] extended, with what callers asked of it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, sqlx::FromRow)]
pub struct Renewed {
    pub id: i64,
    pub cancel_requested: bool,
    pub held: bool,
}

/// Which running jobs [`Store::requeue_interrupted_jobs`] takes back.
#[derive(Debug, Clone, Copy)]
pub enum Interrupted<'a> {
    /// Every running job: the one process on a SQLite file starts (its folder lock proves
    /// no other process runs them).
    All,
    /// The jobs a worker of this name ran: it died and started again.
    OfWorker(&'a str),
    /// Jobs whose lease ran out: their worker died or lost the database.
    Expired,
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
    /// The attempt's mean rate so far (a progress event's).
    pub updates_per_sec: Option<f64>,
    /// The updates stopped early at this one (patience).
    pub stopped_early_at: Option<u64>,
}

/// Filters of [`Store::jobs`]; empty fields filter nothing.
#[derive(Debug, Clone, Default)]
pub struct JobFilter {
    pub states: Vec<JobState>,
    pub algorithm: Option<String>,
    pub dataset_id: Option<i64>,
    pub limit: u32,
}

/// How a finished job ended, after "has already".
fn finished_verb(state: JobState) -> &'static str {
    match state {
        JobState::Succeeded => "succeeded",
        JobState::Failed => "failed",
        _ => "been cancelled",
    }
}

/// The columns of a [`JobRow`], from `jobs j`; the job's dataset ids as a JSON array.
fn job_columns(d: Dialect) -> &'static str {
    match d {
        Dialect::Sqlite => concat!(
            "j.id, j.name, j.state, j.algorithm, j.env, j.seed, j.device, j.config, j.report_every, j.updates, j.step, j.attempts,
    j.cancel_requested, j.held, j.last_evaluation, j.best_success, j.best_step, j.best_tested, j.message, j.created_at, j.started_at, j.finished_at, j.worker, j.updates_per_sec, j.stopped_early_at,
    (SELECT p.id FROM policies p WHERE p.job_id = j.id) AS policy_id,
    (SELECT COALESCE(MAX(e.seq), 0) FROM job_events e WHERE e.job_id = j.id) AS last_seq,",
            "
    (SELECT json_group_array(jd.dataset_id) FROM (SELECT dataset_id FROM job_datasets WHERE job_id = j.id ORDER BY position) jd) AS dataset_ids"
        ),
        Dialect::Postgres => concat!(
            "j.id, j.name, j.state, j.algorithm, j.env, j.seed, j.device, j.config, j.report_every, j.updates, j.step, j.attempts,
    j.cancel_requested, j.held, j.last_evaluation, j.best_success, j.best_step, j.best_tested, j.message, j.created_at, j.started_at, j.finished_at, j.worker, j.updates_per_sec, j.stopped_early_at,
    (SELECT p.id FROM policies p WHERE p.job_id = j.id) AS policy_id,
    (SELECT COALESCE(MAX(e.seq), 0) FROM job_events e WHERE e.job_id = j.id) AS last_seq,",
            "
    (SELECT COALESCE(json_agg(jd.dataset_id ORDER BY jd.position), '[]'::json) FROM job_datasets jd WHERE jd.job_id = j.id) AS dataset_ids"
        ),
    }
}

/// Runs, inside transaction `$tx`, the UPDATE that applies a [`JobChange`] (unset fields keep
/// their values) to the job `$lease` holds, and refuses with [`Error::LeaseLost`] (the
/// transaction rolled back) unless the lease still holds it: one statement is both the
/// write and the fence. On PostgreSQL the row stays locked until the transaction ends, so
/// no takeover slips between it and the writes after it.
macro_rules! apply_change {
    ($tx:expr, $lease:expr, $change:expr) => {{
        let (lease, change): (&Lease, &JobChange) = ($lease, $change);
        let held = sqlx::query(
            "UPDATE jobs SET step = COALESCE($1, step), last_evaluation = COALESCE($2, last_evaluation), best_success = COALESCE($3, best_success),
             best_step = COALESCE($4, best_step), best_tested = COALESCE($5, best_tested), updates_per_sec = COALESCE($6, updates_per_sec),
             stopped_early_at = COALESCE($7, stopped_early_at)
             WHERE id = $8 AND state = 'running' AND worker = $9 AND attempts = $10",
        )
        .bind(change.step.map(|s| s as i64))
        .bind(change.last_evaluation.map(Json))
        .bind(change.best_success)
        .bind(change.best_step.map(|s| s as i64))
        .bind(change.best_tested.map(Json))
        .bind(change.updates_per_sec)
        .bind(change.stopped_early_at.map(|s| s as i64))
        .bind(lease.job_id)
        .bind(&lease.worker)
        .bind(i64::from(lease.attempt))
        .execute(&mut *$tx)
        .await?
        .rows_affected();
        if held != 1 {
            return Err(Error::LeaseLost(lease.job_id));
        }
    }};
}

/// Appends event `$body` of job `$job_id` inside transaction `$tx`; the stored [`EventRow`].
/// On PostgreSQL the same transaction notifies `ciql_job_events` with `JOB:SEQ`, so every
/// process serving Watch learns of it when it commits, whichever process wrote it.
macro_rules! append {
    ($tx:expr, $d:expr, $job_id:expr, $body:expr) => {{
        let (job_id, body): (i64, &Event) = ($job_id, $body);
        let (seq, at): (i64, String) = sqlx::query_as("INSERT INTO job_events (job_id, seq, body) VALUES ($1, (SELECT COALESCE(MAX(seq), 0) + 1 FROM job_events WHERE job_id = $1), $2) RETURNING seq, at")
            .bind(job_id)
            .bind(Json(body))
            .fetch_one(&mut *$tx)
            .await?;
        if $d == Dialect::Postgres {
            sqlx::query("SELECT pg_notify($1, $2)")
                .bind(EVENTS_CHANNEL)
                .bind(format!("{job_id}:{seq}"))
                .execute(&mut *$tx)
                .await?;
        }
        EventRow { job_id, seq, at, body: body.clone() }
    }};
}

/// Inserts queued jobs `$jobs: &[NewJob]` inside transaction `$tx`, refusing more than
/// `$max_queued` waiting in all; their ids.
macro_rules! insert_jobs {
    ($tx:expr, $d:expr, $jobs:expr, $max_queued:expr) => {{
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
        if $d == $crate::store::Dialect::Postgres {
            // Idle workers claim at once instead of at their next look at the queue.
            sqlx::query("SELECT pg_notify($1, '')").bind($crate::store::jobs::QUEUED_CHANNEL).execute(&mut *$tx).await?;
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
            let ids = insert_jobs!(tx, d, jobs, max_queued);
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

    /// Marks the oldest queued job not on hold running for server start `start_id`, claimed
    /// by `worker` for `lease_s` seconds (until [`Store::renew_leases`] extends it), and
    /// returns it. On
    /// PostgreSQL the row is picked `FOR UPDATE SKIP LOCKED`: workers claiming at once take
    /// different jobs and never wait on each other.
    pub async fn claim_next_job(
        &self,
        start_id: i64,
        worker: &str,
        lease_s: f64,
    ) -> Result<Option<JobRow>> {
        let id: Option<i64> = on_pool!(self, |p, d| {
            sqlx::query_scalar(sqlx::AssertSqlSafe(format!(
                "UPDATE jobs SET state = 'running', attempts = attempts + 1, start_id = $1, worker = $2, lease_expires_at = {}, updates_per_sec = NULL,
                 started_at = COALESCE(started_at, {})
                 WHERE id = (SELECT id FROM jobs WHERE state = 'queued' AND NOT held ORDER BY id LIMIT 1{}) RETURNING id",
                d.seconds_from_now("$3"),
                d.now(),
                match d {
                    Dialect::Sqlite => "",
                    Dialect::Postgres => " FOR UPDATE SKIP LOCKED",
                }
            )))
            .bind(start_id)
            .bind(worker)
            .bind(lease_s)
            .fetch_optional(p)
            .await?
        });
        match id {
            Some(id) => Ok(Some(self.job(id).await?)),
            None => Ok(None),
        }
    }

    /// Extends by `lease_s` seconds the lease of every job `worker` runs; returns those
    /// jobs with their cancel and hold flags. A job the worker thinks it runs and that is not
    /// among them was taken over (its lease had run out): the worker stops it without writing.
    pub async fn renew_leases(&self, worker: &str, lease_s: f64) -> Result<Vec<Renewed>> {
        on_pool!(self, |p, d| {
            Ok(sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "UPDATE jobs SET lease_expires_at = {} WHERE state = 'running' AND worker = $1 RETURNING id, cancel_requested, held",
            d.seconds_from_now("$2")
        )))
        .bind(worker)
        .bind(lease_s)
        .fetch_all(p)
        .await?)
        })
    }

    /// Running jobs no process runs any more (`which`) go back to the queue (to resume from
    /// their saved run), or are cancelled where a cancel was asked, or fail where this was
    /// the `max_crashes`-th time their process died while they ran. Returns (id, new state)
    /// of each; the cancelled ones get the event `cancelled_body`, the failed ones
    /// `failed_body(message)`.
    pub async fn requeue_interrupted_jobs(
        &self,
        which: Interrupted<'_>,
        cancelled_body: &Event,
        max_crashes: u32,
        failed_body: impl Fn(&str) -> Event,
    ) -> Result<Vec<(i64, JobState)>> {
        let (kind, worker) = match which {
            Interrupted::All => ("all", ""),
            Interrupted::OfWorker(name) => ("worker", name),
            Interrupted::Expired => ("expired", ""),
        };
        on_pool!(self, |p, d| {
            let mut tx = p.begin_with(d.begin_write()).await?;
            let rows: Vec<(i64, JobState, i64)> = sqlx::query_as(sqlx::AssertSqlSafe(format!(
                "UPDATE jobs SET crashes = crashes + 1, lease_expires_at = NULL,
                 state = CASE WHEN cancel_requested THEN 'cancelled' WHEN crashes + 1 >= $1 THEN 'failed' ELSE 'queued' END,
                 finished_at = CASE WHEN cancel_requested OR crashes + 1 >= $1 THEN {now} END,
                 held = held AND NOT cancel_requested AND crashes + 1 < $1
                 WHERE state = 'running' AND ($2 = 'all' OR ($2 = 'worker' AND worker = $3) OR ($2 = 'expired' AND lease_expires_at < {now}))
                 RETURNING id, state, crashes",
                now = d.now()
            )))
            .bind(i64::from(max_crashes))
            .bind(kind)
            .bind(worker)
            .fetch_all(&mut *tx)
            .await?;
            // RETURNING's order is the database's; events go out in job order on both.
            let mut rows = rows;
            rows.sort_by_key(|(id, _, _)| *id);
            let mut out = Vec::new();
            for (id, state, crashes) in rows {
                match state {
                    JobState::Cancelled => drop(append!(tx, d, id, cancelled_body)),
                    JobState::Failed => {
                        let message = format!(
                            "failed: the process running it died {crashes} times while it ran (killed, out of memory, a crash or a lost machine); it is not resumed again (--max-job-crashes {max_crashes})"
                        );
                        sqlx::query("UPDATE jobs SET message = $1 WHERE id = $2")
                            .bind(&message)
                            .bind(id)
                            .execute(&mut *tx)
                            .await?;
                        append!(tx, d, id, &failed_body(&message));
                    }
                    _ => {}
                }
                out.push((id, state));
            }
            if d == Dialect::Postgres && out.iter().any(|(_, state)| *state == JobState::Queued) {
                sqlx::query("SELECT pg_notify($1, '')")
                    .bind(QUEUED_CHANNEL)
                    .execute(&mut *tx)
                    .await?;
            }
            tx.commit().await?;
            Ok(out)
        })
    }

    /// A running job goes back to the queue (its worker is stopping, or it was put on hold;
    /// its run is saved), on hold if it still is, with `event` (the hold's) appended in the
    /// same transaction; where the hold was released while the worker was stopping for it,
    /// [`Event::Released`] follows it, so the history ends as the row does: queued, not held.
    /// The stored events, in order; none, and nothing changed, where the lease was lost.
    pub async fn requeue_job(&self, lease: &Lease, event: Option<&Event>) -> Result<Vec<EventRow>> {
        on_pool!(self, |p, d| {
            let mut tx = p.begin_with(d.begin_write()).await?;
            let held: Option<bool> = sqlx::query_scalar(
                "UPDATE jobs SET state = 'queued', lease_expires_at = NULL WHERE id = $1 AND state = 'running' AND worker = $2 AND attempts = $3 RETURNING held",
            )
            .bind(lease.job_id)
            .bind(&lease.worker)
            .bind(i64::from(lease.attempt))
            .fetch_optional(&mut *tx)
            .await?;
            let Some(held) = held else {
                return Ok(Vec::new());
            };
            let mut stored = Vec::new();
            if let Some(body) = event {
                stored.push(append!(tx, d, lease.job_id, body));
                if !held {
                    stored.push(append!(tx, d, lease.job_id, &Event::Released));
                }
            }
            if d == Dialect::Postgres {
                sqlx::query("SELECT pg_notify($1, '')")
                    .bind(QUEUED_CHANNEL)
                    .execute(&mut *tx)
                    .await?;
            }
            tx.commit().await?;
            Ok(stored)
        })
    }

    /// Applies `change` to the row of the job `lease` holds.
    pub async fn update_job(&self, lease: &Lease, change: &JobChange) -> Result<()> {
        on_pool!(self, |p, d| {
            let mut tx = p.begin_with(d.begin_write()).await?;
            apply_change!(tx, lease, change);
            tx.commit().await?;
        });
        Ok(())
    }

    /// Appends one event of the job `lease` holds and applies `change` to its row.
    pub async fn append_job_event(
        &self,
        lease: &Lease,
        body: &Event,
        change: &JobChange,
    ) -> Result<EventRow> {
        on_pool!(self, |p, d| {
            let mut tx = p.begin_with(d.begin_write()).await?;
            apply_change!(tx, lease, change);
            let event = append!(tx, d, lease.job_id, body);
            tx.commit().await?;
            Ok(event)
        })
    }

    /// Ends the job `lease` holds in `state` with its final event, registering `policy` (if
    /// any) in the same transaction. Returns the policy's id and the stored event.
    pub async fn finish_job(
        &self,
        lease: &Lease,
        state: JobState,
        message: &str,
        body: impl Fn(Option<i64>) -> Event,
        policy: Option<&super::NewPolicy>,
    ) -> Result<(Option<i64>, EventRow)> {
        let id = lease.job_id;
        on_pool!(self, |p, d| {
            let mut tx = p.begin_with(d.begin_write()).await?;
            // The end is fenced as every other write (and on PostgreSQL locks the row first).
            let held = sqlx::query(sqlx::AssertSqlSafe(format!(
                "UPDATE jobs SET state = $1, message = $2, finished_at = {}, lease_expires_at = NULL, held = FALSE
                 WHERE id = $3 AND state = 'running' AND worker = $4 AND attempts = $5",
                d.now()
            )))
            .bind(state)
            .bind(message)
            .bind(id)
            .bind(&lease.worker)
            .bind(i64::from(lease.attempt))
            .execute(&mut *tx)
            .await?
            .rows_affected();
            if held != 1 {
                return Err(Error::LeaseLost(id));
            }
            let policy_id = match policy {
                Some(policy) => Some(super::policies::insert_policy!(tx, Some(id), policy)),
                None => None,
            };
            let event = append!(tx, d, id, &body(policy_id));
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
                        "UPDATE jobs SET state = 'cancelled', cancel_requested = TRUE, held = FALSE, finished_at = {} WHERE id = $1",
                        d.now()
                    )))
                    .bind(id)
                    .execute(&mut *tx)
                    .await?;
                    cancelled = Some(append!(tx, d, id, cancelled_body));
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
                        finished_verb(finished)
                    )));
                }
            }
            tx.commit().await?;
            Ok((state, cancelled))
        })
    }

    /// A hold request: a queued job goes on hold now (with the event [`Event::Held`] at its
    /// step, returned as stored); a running one is flagged, to stop at its next update. A held
    /// job stays as it is; a finished one, or one being cancelled, is FAILED_PRECONDITION.
    pub async fn request_hold(&self, id: i64) -> Result<(JobState, Option<EventRow>)> {
        on_pool!(self, |p, d| {
            let mut tx = p.begin_with(d.begin_write()).await?;
            let (state, held, cancel, step): (JobState, bool, bool, i64) = sqlx::query_as(match d {
                Dialect::Sqlite => {
                    "SELECT state, held, cancel_requested, step FROM jobs WHERE id = $1"
                }
                Dialect::Postgres => {
                    "SELECT state, held, cancel_requested, step FROM jobs WHERE id = $1 FOR UPDATE"
                }
            })
            .bind(id)
            .fetch_optional(&mut *tx)
            .await?
            .ok_or_else(|| Error::NotFound(format!("job {id}")))?;
            if state.is_finished() {
                return Err(Error::FailedPrecondition(format!(
                    "job {id} has already {}; only a queued or running job can be held",
                    finished_verb(state)
                )));
            }
            if cancel {
                return Err(Error::FailedPrecondition(format!(
                    "job {id} is being cancelled; it cannot be held"
                )));
            }
            let mut stored = None;
            if !held {
                sqlx::query("UPDATE jobs SET held = TRUE WHERE id = $1")
                    .bind(id)
                    .execute(&mut *tx)
                    .await?;
                if state == JobState::Queued {
                    stored = Some(append!(tx, d, id, &Event::Held { step: step as u64 }));
                }
            }
            tx.commit().await?;
            Ok((state, stored))
        })
    }

    /// Releases held job `id` (with the event [`Event::Released`], returned as stored) where
    /// it waits in the queue: a worker claims it as any queued job. A running job whose worker
    /// had not yet stopped for the hold runs on (nothing stored; one already stopping goes back
    /// to the queue not held: see [`Store::requeue_job`]). A job not on hold is
    /// FAILED_PRECONDITION.
    pub async fn release_job(&self, id: i64) -> Result<(JobState, Option<EventRow>)> {
        on_pool!(self, |p, d| {
            let mut tx = p.begin_with(d.begin_write()).await?;
            let (state, held): (JobState, bool) = sqlx::query_as(match d {
                Dialect::Sqlite => "SELECT state, held FROM jobs WHERE id = $1",
                Dialect::Postgres => "SELECT state, held FROM jobs WHERE id = $1 FOR UPDATE",
            })
            .bind(id)
            .fetch_optional(&mut *tx)
            .await?
            .ok_or_else(|| Error::NotFound(format!("job {id}")))?;
            if !held {
                return Err(Error::FailedPrecondition(format!(
                    "job {id} is not on hold ({})",
                    state.as_str()
                )));
            }
            sqlx::query("UPDATE jobs SET held = FALSE WHERE id = $1")
                .bind(id)
                .execute(&mut *tx)
                .await?;
            let mut stored = None;
            if state == JobState::Queued {
                stored = Some(append!(tx, d, id, &Event::Released));
                if d == Dialect::Postgres {
                    sqlx::query("SELECT pg_notify($1, '')")
                        .bind(QUEUED_CHANNEL)
                        .execute(&mut *tx)
                        .await?;
                }
            }
            tx.commit().await?;
            Ok((state, stored))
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

/// What other processes on a shared PostgreSQL database tell this one, as their
/// transactions commit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Notice {
    /// Job `.0` stored its event `.1`.
    Event(i64, i64),
    /// Jobs were queued.
    Queued,
    /// The connection was lost: notices sent meanwhile are gone (catch up from the store).
    Lost,
}

/// The `ciql_job_events` and `ciql_jobs_queued` notifications.
pub struct Notifications {
    listener: sqlx::postgres::PgListener,
}

impl std::fmt::Debug for Notifications {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Notifications").finish_non_exhaustive()
    }
}

impl Notifications {
    /// The next notice (after [`Notice::Lost`], the next call reconnects).
    pub async fn next(&mut self) -> Result<Notice> {
        loop {
            let Some(n) = self.listener.try_recv().await? else { return Ok(Notice::Lost) };
            if n.channel() == QUEUED_CHANNEL {
                return Ok(Notice::Queued);
            }
            let parsed = n
                .payload()
                .split_once(':')
                .and_then(|(job, seq)| Some((job.parse::<i64>().ok()?, seq.parse::<i64>().ok()?)));
            match parsed {
                Some((job, seq)) => return Ok(Notice::Event(job, seq)),
                None => tracing::warn!(
                    payload = n.payload(),
                    "a job event notification that is not JOB:SEQ"
                ),
            }
        }
    }
}

impl Store {
    /// On PostgreSQL, a listener for what every process stores (events, queued jobs); on
    /// SQLite none (one process writes the file and knows what it wrote).
    pub async fn notifications(&self) -> Result<Option<Notifications>> {
        match &self.pool {
            super::Pool::Sqlite(_) => Ok(None),
            super::Pool::Postgres(p) => {
                let mut listener = sqlx::postgres::PgListener::connect_with(p).await?;
                listener.listen_all([EVENTS_CHANNEL, QUEUED_CHANNEL]).await?;
                Ok(Some(Notifications { listener }))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::Pool;

    /// A stored event this build cannot read (a NaN written as null, a kind from a newer
    /// build) comes back as `Unreadable` with the reason; the events around it as they are.
    #[tokio::test]
    async fn an_unreadable_stored_event_is_reported_and_the_rest_read_back() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).await.unwrap();
        let Pool::Sqlite(pool) = &store.pool else { panic!("sqlite") };
        sqlx::query("INSERT INTO jobs (id, name, state, algorithm, env, seed, device, config, report_every, updates) VALUES (1, 'j', 'running', 'ciql-a', 'iiwa-lift-v1', 0, 'cpu', '{}', 100, 10)")
            .execute(pool)
            .await
            .unwrap();
        let progress = r#"{"type":"progress","step":1,"updates":10,"losses":{"critic_loss":null,"expert_term":0,"value_term":0,"chi2_term":0,"noise_term":0,"actor_loss":0,"alpha_ent":0},"updates_per_sec":1,"eta_s":1}"#;
        for (seq, body) in [
            (1, r#"{"type":"released"}"#),
            (2, progress),
            (3, r#"{"type":"from_a_newer_build"}"#),
            (4, r#"{"type":"released"}"#),
        ] {
            sqlx::query("INSERT INTO job_events (job_id, seq, body) VALUES (1, ?, ?)")
                .bind(seq)
                .bind(body)
                .execute(pool)
                .await
                .unwrap();
        }
        let events = store.job_events(1, 0, 10).await.unwrap();
        let bodies: Vec<&Event> = events.iter().map(|e| &e.body).collect();
        assert_eq!(bodies.len(), 4);
        assert_eq!(bodies[0], &Event::Released);
        assert!(
            matches!(bodies[1], Event::Unreadable { reason } if reason.contains("critic_loss") || reason.contains("null")),
            "{:?}",
            bodies[1]
        );
        assert!(matches!(bodies[2], Event::Unreadable { .. }), "{:?}", bodies[2]);
        assert_eq!(bodies[3], &Event::Released);
        store.close().await;
    }

    /// A seed stored wrapped negative (before seeds were bounded to 2^63 - 1) reads back as
    /// the number that was sent, and the job lists with the others.
    #[tokio::test]
    async fn a_seed_stored_wrapped_negative_reads_back_as_sent() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).await.unwrap();
        let Pool::Sqlite(pool) = &store.pool else { panic!("sqlite") };
        let config = serde_json::to_string(
            &JobRow::sample(1, crate::learn::objectives::Algorithm::CiqlA, u64::MAX).config,
        )
        .unwrap();
        sqlx::query("INSERT INTO jobs (id, name, state, algorithm, env, seed, device, config, report_every, updates) VALUES (1, 'j', 'queued', 'ciql-a', 'iiwa-lift-v1', ?, 'cpu', ?, 100, 10)")
            .bind(u64::MAX as i64)
            .bind(config)
            .execute(pool)
            .await
            .unwrap();
        assert_eq!(store.job(1).await.unwrap().seed, u64::MAX);
        assert_eq!(store.jobs(&JobFilter::default()).await.unwrap().len(), 1);
        store.close().await;
    }
}
