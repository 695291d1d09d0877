//! Training jobs, their datasets and their events. An event is appended with the job's
//! progress in one statement group, so the row and the stream never disagree.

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
    /// The `traceparent` of the call that created it (traces on).
    pub trace_parent: Option<String>,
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
            trace_parent: None,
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
    /// The creating call's `traceparent` (traces on).
    pub trace_parent: Option<String>,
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
pub(super) fn job_columns(d: Dialect) -> &'static str {
    match d {
        Dialect::Sqlite => concat!(
            "j.id, j.name, j.state, j.algorithm, j.env, j.seed, j.device, j.config, j.report_every, j.updates, j.step, j.attempts,
    j.cancel_requested, j.held, j.last_evaluation, j.best_success, j.best_step, j.best_tested, j.message, j.created_at, j.started_at, j.finished_at, j.worker, j.updates_per_sec, j.stopped_early_at, j.trace_parent,
    (SELECT p.id FROM policies p WHERE p.job_id = j.id) AS policy_id,
    (SELECT COALESCE(MAX(e.seq), 0) FROM job_events e WHERE e.job_id = j.id) AS last_seq,",
            "
    (SELECT json_group_array(jd.dataset_id) FROM (SELECT dataset_id FROM job_datasets WHERE job_id = j.id ORDER BY position) jd) AS dataset_ids"
        ),
        Dialect::Postgres => concat!(
            "j.id, j.name, j.state, j.algorithm, j.env, j.seed, j.device, j.config, j.report_every, j.updates, j.step, j.attempts,
    j.cancel_requested, j.held, j.last_evaluation, j.best_success, j.best_step, j.best_tested, j.message, j.created_at, j.started_at, j.finished_at, j.worker, j.updates_per_sec, j.stopped_early_at, j.trace_parent,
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
                "INSERT INTO jobs (name, state, algorithm, env, seed, device, config, report_every, updates, trace_parent) VALUES ($1, 'queued', $2, $3, $4, $5, $6, $7, $8, $9) RETURNING id",
            )
            .bind(&job.name)
            .bind(&job.algorithm)
            .bind(&job.env)
            .bind(job.seed as i64)
            .bind(&job.device)
            .bind(sqlx::types::Json(&job.config))
            .bind(job.report_every as i64)
            .bind(job.updates as i64)
            .bind(&job.trace_parent)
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

mod control;
mod notify;
mod queue;

pub use notify::{Notice, Notifications};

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

    /// How many jobs are in each (state, held) pair, for the metrics.
    pub async fn job_counts(&self) -> Result<Vec<(String, bool, i64)>> {
        on_pool!(self, |p, d| {
            Ok(sqlx::query_as(
                "SELECT state, held, COUNT(*) FROM jobs GROUP BY state, held ORDER BY state, held",
            )
            .fetch_all(p)
            .await?)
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
