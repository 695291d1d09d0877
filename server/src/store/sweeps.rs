//! Sweeps: a grid of ordinary jobs made by one request, and where each job sits in it.
use sqlx::types::Json;

use super::jobs::{JobRow, insert_jobs};
use super::{NewJob, Store, on_pool};
use crate::error::{Error, Result};

/// Where a job sits in its sweep's grid.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepCell {
    pub algorithm: String,
    pub dataset_id: i64,
    pub theta_n_deg: f64,
    pub seed: u64,
}

#[derive(Debug, Clone, PartialEq)]
pub struct SweepRow {
    pub id: i64,
    pub name: String,
    /// The request's axes and shared settings.
    pub spec: serde_json::Value,
    pub created_at: String,
    pub jobs: Vec<(SweepCell, JobRow)>,
}

/// A sweep's name, spec and creation time, as stored.
type SweepHead = (String, Json<serde_json::Value>, String);
/// A sweep job's row: job id, algorithm, dataset id, theta_n, seed.
type StoredCell = (i64, String, i64, f64, i64);

impl Store {
    /// The sweep and all its jobs, queued in one transaction.
    pub async fn insert_sweep(
        &self,
        name: &str,
        spec: &serde_json::Value,
        jobs: &[(SweepCell, NewJob)],
        max_queued: usize,
    ) -> Result<i64> {
        let new: Vec<NewJob> = jobs.iter().map(|(_, j)| j.clone()).collect();
        on_pool!(self, |p, d| {
            let mut tx = p.begin_with(d.begin_write()).await?;
            let id: i64 =
                sqlx::query_scalar("INSERT INTO sweeps (name, spec) VALUES ($1, $2) RETURNING id")
                    .bind(name)
                    .bind(Json(spec))
                    .fetch_one(&mut *tx)
                    .await?;
            let ids = insert_jobs!(tx, d, &new, max_queued);
            for ((cell, _), job) in jobs.iter().zip(ids) {
                sqlx::query("INSERT INTO sweep_jobs (sweep_id, job_id, algorithm, dataset_id, theta_n_deg, seed) VALUES ($1, $2, $3, $4, $5, $6)")
                    .bind(id)
                    .bind(job)
                    .bind(&cell.algorithm)
                    .bind(cell.dataset_id)
                    .bind(cell.theta_n_deg)
                    .bind(cell.seed as i64)
                    .execute(&mut *tx)
                    .await?;
            }
            tx.commit().await?;
            Ok(id)
        })
    }

    pub async fn sweep(&self, id: i64) -> Result<SweepRow> {
        // Three queries whatever the sweep's size (not one per job: a list of sweeps of a
        // thousand jobs would be a thousand round trips).
        let ((name, Json(spec), created_at), cells, rows): (
            SweepHead,
            Vec<StoredCell>,
            Vec<JobRow>,
        ) = on_pool!(self, |p, d| {
            let head = sqlx::query_as("SELECT name, spec, created_at FROM sweeps WHERE id = $1")
                .bind(id)
                .fetch_optional(p)
                .await?
                .ok_or_else(|| Error::NotFound(format!("sweep {id}")))?;
            let cells = sqlx::query_as(
                "SELECT job_id, algorithm, dataset_id, theta_n_deg, seed FROM sweep_jobs WHERE sweep_id = $1 ORDER BY job_id",
            )
            .bind(id)
            .fetch_all(p)
            .await?;
            let rows = sqlx::query_as(sqlx::AssertSqlSafe(format!(
                    "SELECT {} FROM jobs j WHERE j.id IN (SELECT job_id FROM sweep_jobs WHERE sweep_id = $1) ORDER BY j.id",
                    super::jobs::job_columns(d)
                )))
                .bind(id)
                .fetch_all(p)
                .await?;
            (head, cells, rows)
        });
        let mut rows: std::collections::HashMap<i64, JobRow> =
            rows.into_iter().map(|r| (r.id, r)).collect();
        let mut jobs = Vec::with_capacity(cells.len());
        for (job, algorithm, dataset_id, theta_n_deg, seed) in cells {
            let row = rows.remove(&job).ok_or_else(|| Error::NotFound(format!("job {job}")))?;
            jobs.push((SweepCell { algorithm, dataset_id, theta_n_deg, seed: seed as u64 }, row));
        }
        Ok(SweepRow { id, name, spec, created_at, jobs })
    }

    /// Every sweep, newest first.
    pub async fn sweeps(&self) -> Result<Vec<SweepRow>> {
        let ids: Vec<i64> = on_pool!(self, |p, d| {
            sqlx::query_scalar("SELECT id FROM sweeps ORDER BY id DESC").fetch_all(p).await?
        });
        let mut out = Vec::with_capacity(ids.len());
        for id in ids {
            out.push(self.sweep(id).await?);
        }
        Ok(out)
    }
}
