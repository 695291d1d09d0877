//! The store: ciqld's SQLite database in the data folder, through sqlx. All SQL lives in this
//! module; the schema is the numbered migrations in `migrations/` (never edited once landed),
//! applied when the store opens. Nothing here knows about gRPC or tensors.
use std::path::Path;
use std::str::FromStr;
use std::time::Duration;

use anyhow::Context as _;
use sqlx::SqlitePool;
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};

use crate::error::{Error, Result};

pub mod codec;
pub mod datasets;
pub mod jobs;
pub mod lock;
pub mod policies;
pub mod sweeps;

pub use datasets::{DatasetInfo, Format, NewDataset};
pub use jobs::{EventRow, JobChange, JobFilter, JobRow, NewJob};
pub use policies::{CheckpointRow, NewPolicy, PolicyRow};
pub use sweeps::{SweepCell, SweepRow};

/// Stores an enum as its name in a TEXT column: `$name(value)` gives the name, `$parse(&str)`
/// the value (None for a name this build does not know, a decode error naming the column's
/// value rather than a panic).
macro_rules! text_column {
    ($t:ty, $name:path, $parse:path) => {
        impl sqlx::Type<sqlx::Sqlite> for $t {
            fn type_info() -> sqlx::sqlite::SqliteTypeInfo {
                <&str as sqlx::Type<sqlx::Sqlite>>::type_info()
            }
            fn compatible(ty: &sqlx::sqlite::SqliteTypeInfo) -> bool {
                <&str as sqlx::Type<sqlx::Sqlite>>::compatible(ty)
            }
        }
        impl<'r> sqlx::Decode<'r, sqlx::Sqlite> for $t {
            fn decode(
                value: sqlx::sqlite::SqliteValueRef<'r>,
            ) -> std::result::Result<Self, sqlx::error::BoxDynError> {
                let s = <&str as sqlx::Decode<sqlx::Sqlite>>::decode(value)?;
                $parse(s).ok_or_else(|| {
                    format!("stored {} {s:?} is not one this build knows", stringify!($t)).into()
                })
            }
        }
        impl sqlx::Encode<'_, sqlx::Sqlite> for $t {
            fn encode_by_ref(
                &self,
                args: &mut sqlx::sqlite::SqliteArgumentsBuffer,
            ) -> std::result::Result<sqlx::encode::IsNull, sqlx::error::BoxDynError> {
                <&str as sqlx::Encode<sqlx::Sqlite>>::encode($name(*self), args)
            }
        }
    };
}
text_column!(crate::jobs::JobState, crate::jobs::JobState::as_str, crate::jobs::JobState::parse);
text_column!(datasets::Format, datasets::Format::as_str, datasets::Format::parse);

/// File name of the database inside the data folder.
pub const DATABASE_FILE: &str = "ciql.db";

/// The migrations compiled into the binary, so a deployed ciqld needs no migrations folder.
static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("../migrations");

impl From<sqlx::Error> for Error {
    fn from(e: sqlx::Error) -> Self {
        // SQLite's primary result codes (the low byte of an extended code).
        const SQLITE_READONLY: i64 = 8;
        const SQLITE_IOERR: i64 = 10;
        const SQLITE_FULL: i64 = 13;
        let storage = match &e {
            sqlx::Error::Database(db) => {
                match db.code().and_then(|c| c.parse::<i64>().ok()).map(|c| c & 0xff) {
                    Some(SQLITE_FULL) => Some(crate::error::Storage::Full),
                    Some(SQLITE_READONLY) => Some(crate::error::Storage::ReadOnly),
                    Some(SQLITE_IOERR) => crate::error::Storage::of_message(db.message()),
                    _ => None,
                }
            }
            sqlx::Error::Io(io) => crate::error::Storage::of_io(io),
            _ => None,
        };
        match storage {
            Some(s) => {
                tracing::warn!(error = %e, "the database refused a write");
                Self::Storage(s)
            }
            None => Self::Internal(anyhow::Error::new(e).context("database")),
        }
    }
}

/// A handle to the database; cheap to clone (a connection pool).
#[derive(Debug, Clone)]
pub struct Store {
    pool: SqlitePool,
}

impl Store {
    /// Opens `data_dir/ciql.db`, creating the folder and the database when missing, and
    /// applies every pending migration.
    pub async fn open(data_dir: &Path) -> Result<Self> {
        std::fs::create_dir_all(data_dir)
            .with_context(|| format!("creating data folder {}", data_dir.display()))?;
        let path = data_dir.join(DATABASE_FILE);
        let options = SqliteConnectOptions::from_str("sqlite:")
            .map_err(Error::from)?
            .filename(&path)
            .create_if_missing(true)
            // WAL: readers never block the writer, and a killed process leaves the database
            // intact (the log is replayed on the next open).
            .journal_mode(SqliteJournalMode::Wal)
            // FULL: a committed upload survives power loss too, not just a process crash.
            .synchronous(SqliteSynchronous::Full)
            .foreign_keys(true)
            .busy_timeout(Duration::from_secs(5));
        let pool = SqlitePoolOptions::new()
            .max_connections(4)
            .connect_with(options)
            .await
            .with_context(|| format!("opening {}", path.display()))?;
        MIGRATOR
            .run(&pool)
            .await
            .map_err(|e| anyhow::Error::new(e).context("applying migrations"))?;
        let store = Self { pool };
        store.reclaim_free_pages().await?;
        Ok(store)
    }

    /// Rewrites the file when more than a quarter of it is free pages (as after a migration
    /// that rewrote a table, such as 0006, or after deleting large datasets), so the disk
    /// space comes back; SQLite otherwise keeps free pages for reuse and never shrinks.
    async fn reclaim_free_pages(&self) -> Result<()> {
        let (free, total): (i64, i64) =
            sqlx::query_as("SELECT (SELECT freelist_count FROM pragma_freelist_count), (SELECT page_count FROM pragma_page_count)")
                .fetch_one(&self.pool)
                .await?;
        if total > 0 && free * 4 > total {
            tracing::info!(
                free_pages = free,
                pages = total,
                "reclaiming the database's free pages (VACUUM)"
            );
            sqlx::query("VACUUM").execute(&self.pool).await?;
        }
        Ok(())
    }

    /// Records one server start and returns its id.
    pub async fn record_start(&self, version: &str, pid: u32) -> Result<i64> {
        let id = sqlx::query_scalar(
            "INSERT INTO server_starts (version, pid) VALUES (?, ?) RETURNING id",
        )
        .bind(version)
        .bind(i64::from(pid))
        .fetch_one(&self.pool)
        .await?;
        Ok(id)
    }

    /// The version of the newest migration applied, 0 for an empty database.
    pub async fn schema_version(&self) -> Result<i64> {
        let version: Option<i64> =
            sqlx::query_scalar("SELECT MAX(version) FROM _sqlx_migrations WHERE success")
                .fetch_one(&self.pool)
                .await?;
        Ok(version.unwrap_or(0))
    }

    /// The journal mode SQLite reports for this database (`wal` once opened by [`Store::open`]).
    pub async fn journal_mode(&self) -> Result<String> {
        Ok(sqlx::query_scalar("PRAGMA journal_mode").fetch_one(&self.pool).await?)
    }

    /// Waits for open connections to finish and closes them, checkpointing the WAL.
    pub async fn close(&self) {
        self.pool.close().await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A migration that has landed is never edited again (a database that applied it would
    /// refuse to open: sqlx compares the checksums): a change is a new migration. Each landed
    /// migration's checksum (SHA-384 of its SQL), first 24 hex digits, pinned here.
    #[test]
    fn landed_migrations_keep_their_checksums() {
        let pinned = [
            (1, "da224cd2e2a62466edfc3848"),
            (2, "7abecd6642fd28298743005d"),
            (3, "b6564945e33831ff2d743716"),
            (4, "fb9ecebf1b099803e7829661"),
            (5, "2016c3a27544437e0cf4a6be"),
            (6, "44112017031da16b6d886ecf"),
        ];
        let compiled: Vec<(i64, String)> =
            MIGRATOR.iter().map(|m| (m.version, hex::encode(&m.checksum[..12]))).collect();
        for (version, checksum) in pinned {
            let found = compiled.iter().find(|(v, _)| *v == version).map(|(_, c)| c.as_str());
            assert_eq!(
                found,
                Some(checksum),
                "migration {version:04} changed after it landed: add a new migration instead"
            );
        }
        assert_eq!(
            compiled.len(),
            pinned.len(),
            "a new migration: pin its checksum here once it lands"
        );
    }

    #[tokio::test]
    async fn open_creates_a_wal_database_with_every_migration() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(&dir.path().join("nested")).await.unwrap();
        assert_eq!(store.journal_mode().await.unwrap(), "wal");
        let newest = MIGRATOR.iter().map(|m| m.version).max().unwrap();
        assert_eq!(store.schema_version().await.unwrap(), newest);
        assert!(dir.path().join("nested").join(DATABASE_FILE).exists());
    }

    #[tokio::test]
    async fn reopening_keeps_rows_and_applies_nothing_twice() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).await.unwrap();
        let first = store.record_start("test", 1).await.unwrap();
        store.close().await;
        let store = Store::open(dir.path()).await.unwrap();
        let second = store.record_start("test", 2).await.unwrap();
        assert_eq!(second, first + 1);
    }

    /// 0006 moves stored trajectories from states + next_states to T + 1 observations: a
    /// database written by the schema before it reads back the same numbers, a trajectory
    /// whose next states do not follow its states included.
    #[tokio::test]
    async fn migration_0006_keeps_every_stored_number() {
        use crate::store::codec::f64s_to_blob;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(DATABASE_FILE);
        let options = SqliteConnectOptions::from_str("sqlite:")
            .unwrap()
            .filename(&path)
            .create_if_missing(true)
            .foreign_keys(true);
        let pool = SqlitePoolOptions::new().connect_with(options).await.unwrap();
        MIGRATOR.run_to(5, &pool).await.unwrap();
        let (n, t) = (3usize, 4usize);
        let obs: Vec<f64> = (0..(t + 1) * n).map(|i| (i as f64 - 6.0) * 0.5).collect();
        let follows = (obs[..t * n].to_vec(), obs[n..].to_vec());
        let mut jumps = follows.clone();
        jumps.1[0] = 99.0;
        sqlx::query("INSERT INTO datasets (id, name, env, format, content_sha256, observation_size, action_size) VALUES (1, 'd', 'iiwa-lift-v1', 'hdf5', 'c', 3, 7)")
            .execute(&pool)
            .await
            .unwrap();
        for (id, (states, next)) in [(1i64, &follows), (2, &jumps)] {
            sqlx::query("INSERT INTO trajectories (id, sha256, length, observation_size, action_size, states, next_states, actions, rewards, labels) VALUES (?, ?, 4, 3, 7, ?, ?, ?, ?, ?)")
                .bind(id)
                .bind(format!("sha{id}"))
                .bind(f64s_to_blob(states))
                .bind(f64s_to_blob(next))
                .bind(f64s_to_blob(&vec![0.25; t * 7]))
                .bind(f64s_to_blob(&[0.1, 0.2, 0.3, 0.4]))
                .bind(vec![1u8, 0, 1, 1])
                .execute(&pool)
                .await
                .unwrap();
            sqlx::query("INSERT INTO dataset_trajectories (dataset_id, position, trajectory_id, name) VALUES (1, ?, ?, ?)")
                .bind(id - 1)
                .bind(id)
                .bind(format!("demo_{id}"))
                .execute(&pool)
                .await
                .unwrap();
        }
        pool.close().await;

        let store = Store::open(dir.path()).await.unwrap();
        let demos = store.dataset_demos(1).await.unwrap();
        for (d, (states, next)) in demos.iter().zip([&follows, &jumps]) {
            assert_eq!((d.states(), d.next_states()), (&states[..], &next[..]), "{}", d.name);
            assert_eq!(d.actions(), vec![[0.25; 7]; t]);
            assert_eq!(d.rewards, vec![0.1, 0.2, 0.3, 0.4]);
            assert_eq!(d.labels, Some(vec![true, false, true, true]));
        }
        let kept: Vec<Option<i64>> =
            sqlx::query_scalar("SELECT length(next_observations) FROM trajectories ORDER BY id")
                .fetch_all(&store.pool)
                .await
                .unwrap();
        assert_eq!(
            kept,
            vec![None, Some((t * n * 8) as i64)],
            "only the jumping one keeps its next states"
        );
    }
}
