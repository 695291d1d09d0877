//! The queue and its leases: claiming a job, renewing and taking back leases, a job's
//! events and changes under its lease, and its end.
use super::super::{Dialect, Store, on_pool};
use crate::error::{Error, Result};
use crate::jobs::{Event, JobState};
use sqlx::types::Json;

use super::*;

impl Store {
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
        policy: Option<&super::super::NewPolicy>,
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
                Some(policy) => Some(super::super::policies::insert_policy!(tx, Some(id), policy)),
                None => None,
            };
            let event = append!(tx, d, id, &body(policy_id));
            tx.commit().await?;
            Ok((policy_id, event))
        })
    }
}
