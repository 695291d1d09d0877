//! Datasets and their trajectories. A trajectory row is stored once by content and shared
//! by every dataset that lists it; a dataset is its ordered membership.
use serde::{Deserialize, Serialize};
use sqlx::Row;

use super::Store;
use super::codec;
use crate::demos::robosuite_hdf5::RecordedDemo;
use crate::error::{Error, Result};

/// How a dataset came to be.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Format {
    Hdf5,
    Trajectories,
    Combination,
    Generated,
}

impl Format {
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Hdf5 => "hdf5",
            Self::Trajectories => "trajectories",
            Self::Combination => "combination",
            Self::Generated => "generated",
        }
    }

    fn parse(s: &str) -> Result<Self> {
        match s {
            "hdf5" => Ok(Self::Hdf5),
            "trajectories" => Ok(Self::Trajectories),
            "combination" => Ok(Self::Combination),
            "generated" => Ok(Self::Generated),
            other => Err(Error::Internal(anyhow::anyhow!("stored dataset format {other:?}"))),
        }
    }
}

/// A stored dataset, without its arrays.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetInfo {
    pub id: i64,
    pub name: String,
    pub env: String,
    pub format: Format,
    pub description: String,
    pub content_sha256: String,
    pub observation_size: usize,
    pub action_size: usize,
    pub source: serde_json::Value,
    pub created_at: String,
    /// Length of each trajectory, in order.
    pub lengths: Vec<usize>,
    /// Whether every trajectory carries labels.
    pub labelled: bool,
}

impl DatasetInfo {
    /// For combinations: (dataset id, trajectories taken) per part.
    pub fn parts(&self) -> Vec<(i64, u32)> {
        self.source["parts"]
            .as_array()
            .map(|parts| {
                parts
                    .iter()
                    .filter_map(|p| {
                        Some((p["dataset_id"].as_i64()?, p["trajectories"].as_u64()? as u32))
                    })
                    .collect()
            })
            .unwrap_or_default()
    }
}

/// A dataset to store.
pub struct NewDataset {
    pub name: String,
    pub env: String,
    pub format: Format,
    pub description: String,
    pub source: serde_json::Value,
    pub observation_size: usize,
    pub action_size: usize,
    pub demos: Vec<RecordedDemo>,
}

const INFO_COLUMNS: &str = "id, name, env, format, description, content_sha256, observation_size, action_size, source, created_at";

impl Store {
    /// Stores `new` in one transaction, or answers the dataset that already holds the same
    /// content (`true`). A name taken by other content is ALREADY_EXISTS.
    pub async fn insert_dataset(&self, new: NewDataset) -> Result<(DatasetInfo, bool)> {
        // Hashes first, blobs one trajectory at a time below: holding every trajectory's
        // blobs beside the parsed arrays would double what a large upload costs.
        let shas: Vec<String> = new.demos.iter().map(|d| codec::encode(d).sha256).collect();
        let content = codec::content_sha256(&new.env, &shas);
        let mut tx = self.pool.begin_with("BEGIN IMMEDIATE").await?;
        if let Some(id) =
            sqlx::query_scalar::<_, i64>("SELECT id FROM datasets WHERE content_sha256 = ?")
                .bind(&content)
                .fetch_optional(&mut *tx)
                .await?
        {
            drop(tx);
            return Ok((self.dataset(id).await?, true));
        }
        let taken: Option<i64> = sqlx::query_scalar("SELECT id FROM datasets WHERE name = ?")
            .bind(&new.name)
            .fetch_optional(&mut *tx)
            .await?;
        if let Some(id) = taken {
            return Err(Error::AlreadyExists(format!(
                "dataset name {:?} (dataset {id}, other content)",
                new.name
            )));
        }
        let id: i64 = sqlx::query_scalar(
            "INSERT INTO datasets (name, env, format, description, content_sha256, observation_size, action_size, source) VALUES (?, ?, ?, ?, ?, ?, ?, ?) RETURNING id",
        )
        .bind(&new.name)
        .bind(&new.env)
        .bind(new.format.as_str())
        .bind(&new.description)
        .bind(&content)
        .bind(new.observation_size as i64)
        .bind(new.action_size as i64)
        .bind(new.source.to_string())
        .fetch_one(&mut *tx)
        .await?;
        for (position, demo) in new.demos.iter().enumerate() {
            let e = codec::encode(demo);
            sqlx::query(
                "INSERT INTO trajectories (sha256, length, observation_size, action_size, states, next_states, actions, rewards, labels)
                 VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?) ON CONFLICT (sha256) DO NOTHING",
            )
            .bind(&e.sha256)
            .bind(demo.len() as i64)
            .bind(demo.state_dim as i64)
            .bind(new.action_size as i64)
            .bind(&e.states)
            .bind(&e.next_states)
            .bind(&e.actions)
            .bind(&e.rewards)
            .bind(&e.labels)
            .execute(&mut *tx)
            .await?;
            sqlx::query("INSERT INTO dataset_trajectories (dataset_id, position, trajectory_id, name) SELECT ?, ?, id, ? FROM trajectories WHERE sha256 = ?")
                .bind(id)
                .bind(position as i64)
                .bind(&demo.name)
                .bind(&e.sha256)
                .execute(&mut *tx)
                .await?;
        }
        tx.commit().await?;
        Ok((self.dataset(id).await?, false))
    }

    /// A combination: `picks` are (dataset id, positions) in order; the new dataset lists
    /// those trajectories (shared, not copied).
    pub async fn insert_combination(
        &self,
        name: &str,
        env: &str,
        description: &str,
        picks: &[(i64, Vec<usize>)],
    ) -> Result<(DatasetInfo, bool)> {
        let mut tx = self.pool.begin_with("BEGIN IMMEDIATE").await?;
        let mut members: Vec<(i64, String, String)> = Vec::new();
        let (mut obs, mut act) = (0i64, 0i64);
        for (dataset, positions) in picks {
            let rows = sqlx::query(
                "SELECT dt.position, dt.trajectory_id, dt.name, t.sha256, t.observation_size, t.action_size FROM dataset_trajectories dt
                 JOIN trajectories t ON t.id = dt.trajectory_id WHERE dt.dataset_id = ? ORDER BY dt.position",
            )
            .bind(dataset)
            .fetch_all(&mut *tx)
            .await?;
            for &p in positions {
                let row = rows.get(p).ok_or_else(|| {
                    Error::FailedPrecondition(format!("dataset {dataset} has no trajectory {p}"))
                })?;
                obs = row.get(4);
                act = row.get(5);
                members.push((row.get(1), row.get(2), row.get(3)));
            }
        }
        let shas: Vec<String> = members.iter().map(|m| m.2.clone()).collect();
        let content = codec::content_sha256(env, &shas);
        if let Some(id) =
            sqlx::query_scalar::<_, i64>("SELECT id FROM datasets WHERE content_sha256 = ?")
                .bind(&content)
                .fetch_optional(&mut *tx)
                .await?
        {
            drop(tx);
            return Ok((self.dataset(id).await?, true));
        }
        if let Some(id) = sqlx::query_scalar::<_, i64>("SELECT id FROM datasets WHERE name = ?")
            .bind(name)
            .fetch_optional(&mut *tx)
            .await?
        {
            return Err(Error::AlreadyExists(format!(
                "dataset name {name:?} (dataset {id}, other content)"
            )));
        }
        let parts: Vec<serde_json::Value> = picks
            .iter()
            .map(|(d, p)| serde_json::json!({ "dataset_id": d, "trajectories": p.len() }))
            .collect();
        let id: i64 = sqlx::query_scalar(
            "INSERT INTO datasets (name, env, format, description, content_sha256, observation_size, action_size, source) VALUES (?, ?, 'combination', ?, ?, ?, ?, ?) RETURNING id",
        )
        .bind(name)
        .bind(env)
        .bind(description)
        .bind(&content)
        .bind(obs)
        .bind(act)
        .bind(serde_json::json!({ "parts": parts }).to_string())
        .fetch_one(&mut *tx)
        .await?;
        for (position, (trajectory, member_name, _)) in members.iter().enumerate() {
            sqlx::query("INSERT INTO dataset_trajectories (dataset_id, position, trajectory_id, name) VALUES (?, ?, ?, ?)")
                .bind(id)
                .bind(position as i64)
                .bind(trajectory)
                .bind(member_name)
                .execute(&mut *tx)
                .await?;
        }
        tx.commit().await?;
        Ok((self.dataset(id).await?, false))
    }

    /// Dataset `id` without its arrays.
    pub async fn dataset(&self, id: i64) -> Result<DatasetInfo> {
        let row = sqlx::query(sqlx::AssertSqlSafe(format!(
            "SELECT {INFO_COLUMNS} FROM datasets WHERE id = ?"
        )))
        .bind(id)
        .fetch_optional(&self.pool)
        .await?
        .ok_or_else(|| Error::NotFound(format!("dataset {id}")))?;
        self.info(row).await
    }

    pub async fn dataset_by_name(&self, name: &str) -> Result<DatasetInfo> {
        let id: i64 = sqlx::query_scalar("SELECT id FROM datasets WHERE name = ?")
            .bind(name)
            .fetch_optional(&self.pool)
            .await?
            .ok_or_else(|| Error::NotFound(format!("dataset {name:?}")))?;
        self.dataset(id).await
    }

    /// Every dataset (of `env`, when given), oldest first.
    pub async fn datasets(&self, env: Option<&str>) -> Result<Vec<DatasetInfo>> {
        let rows = sqlx::query(sqlx::AssertSqlSafe(format!(
            "SELECT {INFO_COLUMNS} FROM datasets WHERE (?1 IS NULL OR env = ?1) ORDER BY id"
        )))
        .bind(env)
        .fetch_all(&self.pool)
        .await?;
        // Every listed dataset's members in one query, not one query per dataset.
        let mut members: std::collections::HashMap<i64, Vec<Member>> =
            std::collections::HashMap::new();
        let all = sqlx::query(sqlx::AssertSqlSafe(format!("{MEMBERS} WHERE dt.dataset_id IN (SELECT id FROM datasets WHERE (?1 IS NULL OR env = ?1)) ORDER BY dt.dataset_id, dt.position")))
            .bind(env)
            .fetch_all(&self.pool)
            .await?;
        for m in &all {
            members.entry(m.get("dataset_id")).or_default().push(Member::of(m));
        }
        rows.into_iter()
            .map(|row| {
                let id: i64 = row.get("id");
                info(row, members.remove(&id).unwrap_or_default())
            })
            .collect()
    }

    /// Dataset `id`'s row as [`DatasetInfo`].
    async fn info(&self, row: sqlx::sqlite::SqliteRow) -> Result<DatasetInfo> {
        let members = sqlx::query(sqlx::AssertSqlSafe(format!(
            "{MEMBERS} WHERE dt.dataset_id = ? ORDER BY dt.position"
        )))
        .bind(row.get::<i64, _>("id"))
        .fetch_all(&self.pool)
        .await?;
        info(row, members.iter().map(Member::of).collect())
    }

    /// The trajectories of dataset `id`, in order.
    pub async fn dataset_demos(&self, id: i64) -> Result<Vec<RecordedDemo>> {
        self.dataset(id).await?;
        self.dataset_demos_page(id, 0, i64::MAX as usize).await
    }

    /// At most `limit` trajectories of dataset `id` from position `first` on, in order: for
    /// reading a large dataset a page at a time. Past the end: none.
    pub async fn dataset_demos_page(
        &self,
        id: i64,
        first: usize,
        limit: usize,
    ) -> Result<Vec<RecordedDemo>> {
        let rows = sqlx::query(
            "SELECT dt.name, t.observation_size, t.action_size, t.states, t.next_states, t.actions, t.rewards, t.labels FROM dataset_trajectories dt
             JOIN trajectories t ON t.id = dt.trajectory_id WHERE dt.dataset_id = ? ORDER BY dt.position LIMIT ? OFFSET ?",
        )
        .bind(id)
        .bind(i64::try_from(limit).unwrap_or(i64::MAX))
        .bind(i64::try_from(first).unwrap_or(i64::MAX))
        .fetch_all(&self.pool)
        .await?;
        rows.into_iter()
            .map(|row| {
                let action_size = row.get::<i64, _>(2) as usize;
                if action_size != 7 {
                    return Err(Error::Internal(anyhow::anyhow!(
                        "stored actions of {action_size} numbers"
                    )));
                }
                let actions = codec::blob_to_f64s(row.get(5), "actions")?;
                let rewards: Option<Vec<u8>> = row.get(6);
                let labels: Option<Vec<u8>> = row.get(7);
                Ok(RecordedDemo {
                    name: row.get(0),
                    state_dim: row.get::<i64, _>(1) as usize,
                    states: codec::blob_to_f64s(row.get(3), "states")?,
                    next_states: codec::blob_to_f64s(row.get(4), "next_states")?,
                    actions: actions
                        .chunks_exact(7)
                        .map(|c| std::array::from_fn(|i| c[i]))
                        .collect(),
                    rewards: rewards
                        .map(|r| codec::blob_to_f64s(&r, "rewards"))
                        .transpose()?
                        .unwrap_or_default(),
                    model_file: None,
                    labels: labels.map(|l| l.into_iter().map(|b| b != 0).collect()),
                })
            })
            .collect()
    }

    /// Deletes dataset `id` and the trajectories no other dataset lists; refused while a
    /// queued or running job trains on it. Returns the trajectories removed.
    pub async fn delete_dataset(&self, id: i64) -> Result<u32> {
        let mut tx = self.pool.begin_with("BEGIN IMMEDIATE").await?;
        sqlx::query_scalar::<_, i64>("SELECT id FROM datasets WHERE id = ?")
            .bind(id)
            .fetch_optional(&mut *tx)
            .await?
            .ok_or_else(|| Error::NotFound(format!("dataset {id}")))?;
        let active: Option<i64> = sqlx::query_scalar("SELECT j.id FROM job_datasets jd JOIN jobs j ON j.id = jd.job_id WHERE jd.dataset_id = ? AND j.state IN ('queued', 'running') LIMIT 1")
            .bind(id)
            .fetch_optional(&mut *tx)
            .await?;
        if let Some(job) = active {
            return Err(Error::FailedPrecondition(format!(
                "dataset {id} is used by job {job}, which has not finished (cancel it first)"
            )));
        }
        sqlx::query("DELETE FROM datasets WHERE id = ?").bind(id).execute(&mut *tx).await?;
        let removed = sqlx::query("DELETE FROM trajectories WHERE NOT EXISTS (SELECT 1 FROM dataset_trajectories dt WHERE dt.trajectory_id = trajectories.id)")
            .execute(&mut *tx)
            .await?
            .rows_affected();
        tx.commit().await?;
        Ok(removed as u32)
    }

    /// Records a confidence run and returns its id.
    pub async fn insert_confidence_run(
        &self,
        dataset_id: i64,
        params: &serde_json::Value,
        summary: &serde_json::Value,
    ) -> Result<i64> {
        Ok(sqlx::query_scalar("INSERT INTO confidence_runs (dataset_id, params, summary) VALUES (?, ?, ?) RETURNING id")
            .bind(dataset_id)
            .bind(params.to_string())
            .bind(summary.to_string())
            .fetch_one(&self.pool)
            .await?)
    }
}

/// A dataset member's length and whether it carries labels, as [`MEMBERS`] selects them.
struct Member {
    length: usize,
    labelled: bool,
}

impl Member {
    fn of(row: &sqlx::sqlite::SqliteRow) -> Self {
        Self { length: row.get::<i64, _>("length") as usize, labelled: row.get("labelled") }
    }
}

/// The members of datasets, with the dataset id, to be filtered and ordered by the caller.
const MEMBERS: &str = "SELECT dt.dataset_id, t.length, t.labels IS NOT NULL AS labelled FROM dataset_trajectories dt JOIN trajectories t ON t.id = dt.trajectory_id";

fn info(row: sqlx::sqlite::SqliteRow, members: Vec<Member>) -> Result<DatasetInfo> {
    let id: i64 = row.get("id");
    let lengths: Vec<usize> = members.iter().map(|m| m.length).collect();
    let labelled = !members.is_empty() && members.iter().all(|m| m.labelled);
    let source: String = row.get("source");
    Ok(DatasetInfo {
        id,
        name: row.get("name"),
        env: row.get("env"),
        format: Format::parse(row.get("format"))?,
        description: row.get("description"),
        content_sha256: row.get("content_sha256"),
        observation_size: row.get::<i64, _>("observation_size") as usize,
        action_size: row.get::<i64, _>("action_size") as usize,
        source: serde_json::from_str(&source).unwrap_or(serde_json::Value::Null),
        created_at: row.get("created_at"),
        lengths,
        labelled,
    })
}
