//! Policies and their checkpoint folders (paths relative to the data folder, with the
//! sha256 of their files).
use sqlx::Row;

use super::Store;
use crate::error::{Error, Result};

/// One checkpoint folder of a policy.
#[derive(Debug, Clone, PartialEq)]
pub struct CheckpointRow {
    /// "best" or "last".
    pub kind: String,
    pub step: u64,
    pub success_rate: Option<f64>,
    /// Relative to the data folder.
    pub path: String,
    pub sha256: String,
    pub bytes: u64,
    /// The checkpoint's re-test on held-out episodes, when there was one.
    pub tested: Option<crate::learn::evaluate::Evaluation>,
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

#[derive(Debug, Clone, PartialEq)]
pub struct PolicyRow {
    pub id: i64,
    pub job_id: Option<i64>,
    pub name: String,
    pub algorithm: String,
    pub env: String,
    pub observation_size: usize,
    pub action_size: usize,
    pub created_at: String,
    pub checkpoints: Vec<CheckpointRow>,
    /// JSON of the training job's newest evaluation.
    pub last_evaluation: Option<String>,
}

pub(super) async fn insert(
    tx: &mut sqlx::Transaction<'static, sqlx::Sqlite>,
    job_id: Option<i64>,
    p: &NewPolicy,
) -> Result<i64> {
    let id: i64 = sqlx::query_scalar("INSERT INTO policies (job_id, name, algorithm, env, observation_size, action_size) VALUES (?, ?, ?, ?, ?, ?) RETURNING id")
        .bind(job_id)
        .bind(&p.name)
        .bind(&p.algorithm)
        .bind(&p.env)
        .bind(p.observation_size as i64)
        .bind(p.action_size as i64)
        .fetch_one(&mut **tx)
        .await?;
    for c in &p.checkpoints {
        let tested = c.tested.map(|e| serde_json::to_string(&e).expect("evaluations serialise"));
        sqlx::query("INSERT INTO checkpoints (policy_id, kind, step, success_rate, path, sha256, bytes, tested) VALUES (?, ?, ?, ?, ?, ?, ?, ?)")
            .bind(id)
            .bind(&c.kind)
            .bind(c.step as i64)
            .bind(c.success_rate)
            .bind(&c.path)
            .bind(&c.sha256)
            .bind(c.bytes as i64)
            .bind(tested)
            .execute(&mut **tx)
            .await?;
    }
    Ok(id)
}

impl Store {
    /// Registers a policy made outside a job.
    pub async fn insert_policy(&self, p: &NewPolicy) -> Result<i64> {
        let mut tx = self.pool.begin_with("BEGIN IMMEDIATE").await?;
        let id = insert(&mut tx, None, p).await?;
        tx.commit().await?;
        Ok(id)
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
        let rows = sqlx::query(
            "SELECT p.id, p.job_id, p.name, p.algorithm, p.env, p.observation_size, p.action_size, p.created_at, j.last_evaluation FROM policies p
             LEFT JOIN jobs j ON j.id = p.job_id WHERE (?1 IS NULL OR p.job_id = ?1) AND (?2 IS NULL OR p.env = ?2) AND (?3 IS NULL OR p.id = ?3) ORDER BY p.id",
        )
        .bind(job)
        .bind(env)
        .bind(id)
        .fetch_all(&self.pool)
        .await?;
        let mut out = Vec::with_capacity(rows.len());
        for row in rows {
            let id: i64 = row.get(0);
            let checkpoints = sqlx::query("SELECT kind, step, success_rate, path, sha256, bytes, tested FROM checkpoints WHERE policy_id = ? ORDER BY kind")
                .bind(id)
                .fetch_all(&self.pool)
                .await?
                .into_iter()
                .map(|c| CheckpointRow {
                    kind: c.get(0),
                    step: c.get::<i64, _>(1) as u64,
                    success_rate: c.get(2),
                    path: c.get(3),
                    sha256: c.get(4),
                    bytes: c.get::<i64, _>(5) as u64,
                    tested: c.get::<Option<String>, _>(6).and_then(|j| serde_json::from_str(&j).ok()),
                })
                .collect();
            out.push(PolicyRow {
                id,
                job_id: row.get(1),
                name: row.get(2),
                algorithm: row.get(3),
                env: row.get(4),
                observation_size: row.get::<i64, _>(5) as usize,
                action_size: row.get::<i64, _>(6) as usize,
                created_at: row.get(7),
                checkpoints,
                last_evaluation: row.get(8),
            });
        }
        Ok(out)
    }
}
