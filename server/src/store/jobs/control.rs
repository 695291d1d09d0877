//! What callers ask of a job: cancel, hold and release.
use super::super::{Dialect, Store, on_pool};
use crate::error::{Error, Result};
use crate::jobs::{Event, JobState};
use sqlx::types::Json;

use super::*;

impl Store {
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
}
