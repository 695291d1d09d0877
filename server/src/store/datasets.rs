//! Datasets and their trajectories. A trajectory row is stored once by content and shared
//! by every dataset that lists it; a dataset is its ordered membership.
use serde::{Deserialize, Serialize};
use sqlx::types::Json;

use super::codec;
use super::{Store, on_pool};
use crate::demos::Trajectory;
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

    /// The format named `s` (as [`Self::as_str`] writes it).
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "hdf5" => Some(Self::Hdf5),
            "trajectories" => Some(Self::Trajectories),
            "combination" => Some(Self::Combination),
            "generated" => Some(Self::Generated),
            _ => None,
        }
    }
}

/// A stored dataset, without its arrays.
#[derive(Debug, Clone, PartialEq, sqlx::FromRow)]
pub struct DatasetInfo {
    pub id: i64,
    pub name: String,
    pub env: String,
    pub format: Format,
    pub description: String,
    pub content_sha256: String,
    #[sqlx(try_from = "i64")]
    pub observation_size: usize,
    #[sqlx(try_from = "i64")]
    pub action_size: usize,
    #[sqlx(json)]
    pub source: serde_json::Value,
    pub created_at: String,
    /// Length of each trajectory, in order (from its members).
    #[sqlx(skip)]
    pub lengths: Vec<usize>,
    /// Whether every trajectory carries labels.
    #[sqlx(skip)]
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
    pub demos: Vec<Trajectory>,
}

const INFO_COLUMNS: &str = "id, name, env, format, description, content_sha256, observation_size, action_size, source, created_at";

/// Inside transaction `$tx`: returns (from the enclosing function) the stored dataset of
/// content `$content` with `true` where there is one, or ALREADY_EXISTS where name `$name`
/// is taken by other content; goes on where neither.
macro_rules! stored_or_free {
    ($store:expr, $tx:ident, $content:expr, $name:expr) => {{
        let (content, name): (&str, &str) = ($content, $name);
        if let Some(id) =
            sqlx::query_scalar::<_, i64>("SELECT id FROM datasets WHERE content_sha256 = $1")
                .bind(content)
                .fetch_optional(&mut *$tx)
                .await?
        {
            drop($tx);
            return Ok(($store.dataset(id).await?, true));
        }
        if let Some(id) = sqlx::query_scalar::<_, i64>("SELECT id FROM datasets WHERE name = $1")
            .bind(name)
            .fetch_optional(&mut *$tx)
            .await?
        {
            return Err(Error::AlreadyExists(format!(
                "dataset name {} (dataset {id}, other content)",
                crate::error::quote(name)
            )));
        }
    }};
}

impl Store {
    /// Stores `new` in one transaction, or answers the dataset that already holds the same
    /// content (`true`). A name taken by other content is ALREADY_EXISTS.
    pub async fn insert_dataset(&self, new: NewDataset) -> Result<(DatasetInfo, bool)> {
        on_pool!(self, |p, d| {
            // Hashes first, blobs one trajectory at a time below: holding every trajectory's
            // blobs beside the parsed arrays would double what a large upload costs.
            let shas: Vec<String> =
                new.demos.iter().map(|d| Ok(codec::encode(d)?.sha256)).collect::<Result<_>>()?;
            let content = codec::content_sha256(&new.env, &shas);
            let mut tx = p.begin_with(d.begin_write()).await?;
            stored_or_free!(self, tx, &content, &new.name);
            let id: i64 = sqlx::query_scalar(
            "INSERT INTO datasets (name, env, format, description, content_sha256, observation_size, action_size, source) VALUES ($1, $2, $3, $4, $5, $6, $7, $8) RETURNING id",
        )
        .bind(&new.name)
        .bind(&new.env)
        .bind(new.format)
        .bind(&new.description)
        .bind(&content)
        .bind(new.observation_size as i64)
        .bind(new.action_size as i64)
        .bind(Json(&new.source))
        .fetch_one(&mut *tx)
        .await?;
            for (position, demo) in new.demos.iter().enumerate() {
                let e = codec::encode(demo)?;
                sqlx::query(
                "INSERT INTO trajectories (sha256, length, observation_size, action_size, observations, actions, rewards, labels)
                 VALUES ($1, $2, $3, $4, $5, $6, $7, $8) ON CONFLICT (sha256) DO NOTHING",
            )
            .bind(&e.sha256)
            .bind(demo.len() as i64)
            .bind(demo.state_dim() as i64)
            .bind(new.action_size as i64)
            .bind(&e.observations)
            .bind(&e.actions)
            .bind(&e.rewards)
            .bind(&e.labels)
            .execute(&mut *tx)
            .await?;
                sqlx::query("INSERT INTO dataset_trajectories (dataset_id, position, trajectory_id, name) SELECT $1, $2, id, $3 FROM trajectories WHERE sha256 = $4")
                .bind(id)
                .bind(position as i64)
                .bind(&demo.name)
                .bind(&e.sha256)
                .execute(&mut *tx)
                .await?;
            }
            tx.commit().await?;
            Ok((self.dataset(id).await?, false))
        })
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
        on_pool!(self, |p, d| {
            let mut tx = p.begin_with(d.begin_write()).await?;
            let mut members: Vec<(i64, String, String)> = Vec::new();
            let (mut obs, mut act) = (0i64, 0i64);
            for (dataset, positions) in picks {
                let rows: Vec<(i64, String, String, i64, i64)> = sqlx::query_as(
                "SELECT dt.trajectory_id, dt.name, t.sha256, t.observation_size, t.action_size FROM dataset_trajectories dt
                 JOIN trajectories t ON t.id = dt.trajectory_id WHERE dt.dataset_id = $1 ORDER BY dt.position",
            )
            .bind(dataset)
            .fetch_all(&mut *tx)
            .await?;
                for &p in positions {
                    let row = rows.get(p).ok_or_else(|| {
                        Error::FailedPrecondition(format!(
                            "dataset {dataset} has no trajectory {p}"
                        ))
                    })?;
                    let (trajectory, member_name, sha, o, a) = row.clone();
                    (obs, act) = (o, a);
                    members.push((trajectory, member_name, sha));
                }
            }
            let shas: Vec<String> = members.iter().map(|m| m.2.clone()).collect();
            let content = codec::content_sha256(env, &shas);
            stored_or_free!(self, tx, &content, name);
            let parts: Vec<serde_json::Value> = picks
                .iter()
                .map(|(d, p)| serde_json::json!({ "dataset_id": d, "trajectories": p.len() }))
                .collect();
            let id: i64 = sqlx::query_scalar(
            "INSERT INTO datasets (name, env, format, description, content_sha256, observation_size, action_size, source) VALUES ($1, $2, 'combination', $3, $4, $5, $6, $7) RETURNING id",
        )
        .bind(name)
        .bind(env)
        .bind(description)
        .bind(&content)
        .bind(obs)
        .bind(act)
        .bind(Json(serde_json::json!({ "parts": parts })))
        .fetch_one(&mut *tx)
        .await?;
            for (position, (trajectory, member_name, _)) in members.iter().enumerate() {
                sqlx::query("INSERT INTO dataset_trajectories (dataset_id, position, trajectory_id, name) VALUES ($1, $2, $3, $4)")
                .bind(id)
                .bind(position as i64)
                .bind(trajectory)
                .bind(member_name)
                .execute(&mut *tx)
                .await?;
            }
            tx.commit().await?;
            Ok((self.dataset(id).await?, false))
        })
    }

    /// Dataset `id` without its arrays.
    pub async fn dataset(&self, id: i64) -> Result<DatasetInfo> {
        on_pool!(self, |p, d| {
            let info: DatasetInfo = sqlx::query_as(sqlx::AssertSqlSafe(format!(
                "SELECT {INFO_COLUMNS} FROM datasets WHERE id = $1"
            )))
            .bind(id)
            .fetch_optional(p)
            .await?
            .ok_or_else(|| Error::NotFound(format!("dataset {id}")))?;
            let members: Vec<Member> = sqlx::query_as(sqlx::AssertSqlSafe(format!(
                "{MEMBERS} WHERE dt.dataset_id = $1 ORDER BY dt.position"
            )))
            .bind(id)
            .fetch_all(p)
            .await?;
            Ok(with_members(info, &members))
        })
    }

    pub async fn dataset_by_name(&self, name: &str) -> Result<DatasetInfo> {
        on_pool!(self, |p, d| {
            let id: i64 = sqlx::query_scalar("SELECT id FROM datasets WHERE name = $1")
                .bind(name)
                .fetch_optional(p)
                .await?
                .ok_or_else(|| Error::NotFound(format!("dataset {}", crate::error::quote(name))))?;
            self.dataset(id).await
        })
    }

    /// Every dataset (of `env`, when given), oldest first.
    pub async fn datasets(&self, env: Option<&str>) -> Result<Vec<DatasetInfo>> {
        on_pool!(self, |p, d| {
            let infos: Vec<DatasetInfo> = sqlx::query_as(sqlx::AssertSqlSafe(format!(
                "SELECT {INFO_COLUMNS} FROM datasets WHERE ($1 IS NULL OR env = $1) ORDER BY id"
            )))
            .bind(env)
            .fetch_all(p)
            .await?;
            // Every listed dataset's members in one query, not one query per dataset.
            let mut members: std::collections::HashMap<i64, Vec<Member>> =
                std::collections::HashMap::new();
            let all: Vec<Member> = sqlx::query_as(sqlx::AssertSqlSafe(format!("{MEMBERS} WHERE dt.dataset_id IN (SELECT id FROM datasets WHERE ($1 IS NULL OR env = $1)) ORDER BY dt.dataset_id, dt.position")))
            .bind(env)
            .fetch_all(p)
            .await?;
            for m in all {
                members.entry(m.dataset_id).or_default().push(m);
            }
            Ok(infos
                .into_iter()
                .map(|info| {
                    let of = members.remove(&info.id).unwrap_or_default();
                    with_members(info, &of)
                })
                .collect())
        })
    }

    /// The trajectories of dataset `id`, in order.
    pub async fn dataset_demos(&self, id: i64) -> Result<Vec<Trajectory>> {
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
    ) -> Result<Vec<Trajectory>> {
        on_pool!(self, |p, d| {
            let rows: Vec<StoredTrajectory> = sqlx::query_as(
            "SELECT dt.name, t.length, t.observation_size, t.action_size, t.observations, t.next_observations, t.actions, t.rewards, t.labels
             FROM dataset_trajectories dt JOIN trajectories t ON t.id = dt.trajectory_id WHERE dt.dataset_id = $1 ORDER BY dt.position LIMIT $2 OFFSET $3",
        )
        .bind(id)
        .bind(i64::try_from(limit).unwrap_or(i64::MAX))
        .bind(i64::try_from(first).unwrap_or(i64::MAX))
        .fetch_all(p)
        .await?;
            rows.into_iter().map(StoredTrajectory::into_demo).collect()
        })
    }

    /// Deletes dataset `id` and the trajectories no other dataset lists; refused while a
    /// queued or running job trains on it. Returns the trajectories removed.
    pub async fn delete_dataset(&self, id: i64) -> Result<u32> {
        on_pool!(self, |p, d| {
            let mut tx = p.begin_with(d.begin_write()).await?;
            sqlx::query_scalar::<_, i64>("SELECT id FROM datasets WHERE id = $1")
                .bind(id)
                .fetch_optional(&mut *tx)
                .await?
                .ok_or_else(|| Error::NotFound(format!("dataset {id}")))?;
            let active: Option<i64> = sqlx::query_scalar("SELECT j.id FROM job_datasets jd JOIN jobs j ON j.id = jd.job_id WHERE jd.dataset_id = $1 AND j.state IN ('queued', 'running') LIMIT 1")
            .bind(id)
            .fetch_optional(&mut *tx)
            .await?;
            if let Some(job) = active {
                return Err(Error::FailedPrecondition(format!(
                    "dataset {id} is used by job {job}, which has not finished (cancel it first)"
                )));
            }
            sqlx::query("DELETE FROM datasets WHERE id = $1").bind(id).execute(&mut *tx).await?;
            let removed = sqlx::query("DELETE FROM trajectories WHERE NOT EXISTS (SELECT 1 FROM dataset_trajectories dt WHERE dt.trajectory_id = trajectories.id)")
            .execute(&mut *tx)
            .await?
            .rows_affected();
            tx.commit().await?;
            Ok(removed as u32)
        })
    }

    /// Records a confidence run and returns its id.
    pub async fn insert_confidence_run(
        &self,
        dataset_id: i64,
        params: &serde_json::Value,
        summary: &serde_json::Value,
    ) -> Result<i64> {
        on_pool!(self, |p, d| {
            Ok(sqlx::query_scalar("INSERT INTO confidence_runs (dataset_id, params, summary) VALUES ($1, $2, $3) RETURNING id")
            .bind(dataset_id)
            .bind(params.to_string())
            .bind(summary.to_string())
            .fetch_one(p)
            .await?)
        })
    }
}

/// A trajectory row as [`Store::dataset_demos_page`] selects it.
#[derive(sqlx::FromRow)]
struct StoredTrajectory {
    name: String,
    #[sqlx(try_from = "i64")]
    length: usize,
    #[sqlx(try_from = "i64")]
    observation_size: usize,
    #[sqlx(try_from = "i64")]
    action_size: usize,
    observations: Vec<u8>,
    next_observations: Option<Vec<u8>>,
    actions: Vec<u8>,
    rewards: Option<Vec<u8>>,
    labels: Option<Vec<u8>>,
}

impl StoredTrajectory {
    fn into_demo(self) -> Result<Trajectory> {
        if self.action_size != crate::sim::ACTION_SIZE {
            return Err(Error::Internal(anyhow::anyhow!(
                "stored actions of {} numbers",
                self.action_size
            )));
        }
        let actions: Vec<_> = codec::blob_to_f64s(&self.actions, "actions")?
            .chunks_exact(crate::sim::ACTION_SIZE)
            .map(|c| std::array::from_fn(|i| c[i]))
            .collect();
        if actions.len() != self.length {
            return Err(Error::Internal(anyhow::anyhow!(
                "{}: {} stored actions, {} recorded",
                self.name,
                actions.len(),
                self.length
            )));
        }
        let observations = codec::blob_to_f64s(&self.observations, "observations")?;
        let mut d = Trajectory::new(self.name, observations, self.observation_size, actions)
            .map_err(|e| Error::Internal(anyhow::anyhow!("a stored trajectory: {e}")))?;
        if let Some(next) = &self.next_observations {
            d = d.with_stored_next_states(codec::blob_to_f64s(next, "next_observations")?)?;
        }
        let rewards = self.rewards.map(|r| codec::blob_to_f64s(&r, "rewards")).transpose()?;
        let labels = self.labels.map(|l| l.into_iter().map(|b| b != 0).collect());
        Ok(d.with_rewards(rewards.unwrap_or_default()).with_labels(labels))
    }
}

/// A dataset member's length and whether it carries labels, as [`MEMBERS`] selects them.
#[derive(sqlx::FromRow)]
struct Member {
    dataset_id: i64,
    #[sqlx(try_from = "i64")]
    length: usize,
    labelled: bool,
}

/// The members of datasets, with the dataset id, to be filtered and ordered by the caller.
const MEMBERS: &str = "SELECT dt.dataset_id, t.length, t.labels IS NOT NULL AS labelled FROM dataset_trajectories dt JOIN trajectories t ON t.id = dt.trajectory_id";

/// The dataset with its members' lengths and labels.
fn with_members(info: DatasetInfo, members: &[Member]) -> DatasetInfo {
    DatasetInfo {
        lengths: members.iter().map(|m| m.length).collect(),
        labelled: !members.is_empty() && members.iter().all(|m| m.labelled),
        ..info
    }
}
