//! Policies and their checkpoint folders (paths relative to the data folder, with the
//! sha256 of their files).

use super::{Store, on_pool};
use crate::error::{Error, Result};
use crate::learn::evaluate::Evaluation;

/// One checkpoint folder of a policy.
#[derive(Debug, Clone, PartialEq, sqlx::FromRow)]
pub struct CheckpointRow {
    /// "best" or "last".
    pub kind: String,
    #[sqlx(try_from = "i64")]
    pub step: u64,
    pub success_rate: Option<f64>,
    /// Relative to the data folder.
    pub path: String,
    pub sha256: String,
    #[sqlx(try_from = "i64")]
    pub bytes: u64,
    /// The checkpoint's re-test on held-out episodes, when there was one.
    #[sqlx(json(nullable))]
    pub tested: Option<Evaluation>,
}

/// A policy to register.
#[derive(Debug, Clone, PartialEq)]
pub struct NewPolicy {
    pub name: String,
    pub algorithm: String,
    pub env: String,
    pub observation_size: usize,
    pub action_size: usize,
    pub checkpoints: Vec<CheckpointRow>,
}

#[derive(Debug, Clone, PartialEq, sqlx::FromRow)]
pub struct PolicyRow {
    pub id: i64,
    pub job_id: Option<i64>,
    pub name: String,
    pub algorithm: String,
    pub env: String,
    #[sqlx(try_from = "i64")]
    pub observation_size: usize,
    #[sqlx(try_from = "i64")]
    pub action_size: usize,
    pub created_at: String,
    /// Read by a second query.
    #[sqlx(skip)]
    pub checkpoints: Vec<CheckpointRow>,
    /// The training job's newest evaluation.
    #[sqlx(json(nullable))]
    pub last_evaluation: Option<Evaluation>,
}

/// Registers policy `$policy: &NewPolicy` of job `$job_id` and its checkpoints inside
/// transaction `$tx`; its id.
macro_rules! insert_policy {
    ($tx:expr, $job_id:expr, $policy:expr) => {{
        let (job_id, p): (Option<i64>, &$crate::store::NewPolicy) = ($job_id, $policy);
        let id: i64 = sqlx::query_scalar("INSERT INTO policies (job_id, name, algorithm, env, observation_size, action_size) VALUES ($1, $2, $3, $4, $5, $6) RETURNING id")
            .bind(job_id)
            .bind(&p.name)
            .bind(&p.algorithm)
            .bind(&p.env)
            .bind(p.observation_size as i64)
            .bind(p.action_size as i64)
            .fetch_one(&mut *$tx)
            .await?;
        for c in &p.checkpoints {
            sqlx::query("INSERT INTO checkpoints (policy_id, kind, step, success_rate, path, sha256, bytes, tested) VALUES ($1, $2, $3, $4, $5, $6, $7, $8)")
                .bind(id)
                .bind(&c.kind)
                .bind(c.step as i64)
                .bind(c.success_rate)
                .bind(&c.path)
                .bind(&c.sha256)
                .bind(c.bytes as i64)
                .bind(c.tested.map(sqlx::types::Json))
                .execute(&mut *$tx)
                .await?;
        }
        id
    }};
}
pub(super) use insert_policy;

impl Store {
    /// Registers a policy made outside a job.
    pub async fn insert_policy(&self, p: &NewPolicy) -> Result<i64> {
        on_pool!(self, |pool, d| {
            let mut tx = pool.begin_with(d.begin_write()).await?;
            let id = insert_policy!(tx, None, p);
            tx.commit().await?;
            Ok(id)
        })
    }

    pub async fn policy(&self, id: i64) -> Result<PolicyRow> {
        self.policies(None, None, Some(id))
            .await?
            .pop()
            .ok_or_else(|| Error::NotFound(format!("policy {id}")))
    }

    /// Policies (of job `job`, of env `env`, or just `id`), oldest first.
    pub async fn policies(
        &self,
        job: Option<i64>,
        env: Option<&str>,
        id: Option<i64>,
    ) -> Result<Vec<PolicyRow>> {
        on_pool!(self, |pool, d| {
            let mut policies: Vec<PolicyRow> = sqlx::query_as(
                "SELECT p.id, p.job_id, p.name, p.algorithm, p.env, p.observation_size, p.action_size, p.created_at, j.last_evaluation FROM policies p
                 LEFT JOIN jobs j ON j.id = p.job_id WHERE ($1 IS NULL OR p.job_id = $1) AND ($2 IS NULL OR p.env = $2) AND ($3 IS NULL OR p.id = $3) ORDER BY p.id",
            )
            .bind(job)
            .bind(env)
            .bind(id)
            .fetch_all(pool)
            .await?;
            for p in &mut policies {
                p.checkpoints = sqlx::query_as("SELECT kind, step, success_rate, path, sha256, bytes, tested FROM checkpoints WHERE policy_id = $1 ORDER BY kind")
                    .bind(p.id)
                    .fetch_all(pool)
                    .await?;
            }
            Ok(policies)
        })
    }
}
