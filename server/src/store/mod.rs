//! The store: ciqld's database through sqlx, SQLite by default (`DATA_DIR/ciql.db`) or
//! PostgreSQL (`--database postgres://...`), the same tables with the same meaning on both.
//! All SQL lives in this module, written once where the two agree (numbered `$N`
//! parameters, which SQLite reads too) and per [`Dialect`] where they do not. The schema is
//! the numbered migrations in `migrations/sqlite/` and `migrations/postgres/` (never edited
//! once landed), applied when the store opens. Nothing here knows about gRPC or tensors.
use std::path::Path;
use std::str::FromStr;
use std::time::Duration;

use anyhow::Context as _;
use sqlx::SqlitePool;
use sqlx::postgres::{PgConnectOptions, PgPool, PgPoolOptions};
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};

use crate::error::{Error, Result};

pub mod codec;
pub mod datasets;
pub mod jobs;
pub mod lock;
pub mod policies;
pub mod sweeps;

#[cfg(test)]
mod both;

pub use datasets::{DatasetInfo, Format, NewDataset};
pub use jobs::{EventRow, Interrupted, JobChange, JobFilter, JobRow, Lease, NewJob, Renewed};
pub use policies::{CheckpointRow, NewPolicy, PolicyRow};
pub use sweeps::{SweepCell, SweepRow};

/// Runs `$body` with `$p` bound to the store's pool, whichever database it is, and `$d` to
/// its [`Dialect`]: the body is compiled once per database, so a query written once runs on
/// both.
macro_rules! on_pool {
    ($store:expr, |$p:ident, $d:ident| $body:expr) => {
        match &$store.pool {
            $crate::store::Pool::Sqlite($p) => {
                #[allow(unused_variables)]
                let $d = $crate::store::Dialect::Sqlite;
                $body
            }
            $crate::store::Pool::Postgres($p) => {
                #[allow(unused_variables)]
                let $d = $crate::store::Dialect::Postgres;
                $body
            }
        }
    };
}
pub(crate) use on_pool;

/// Stores an enum as its name in a TEXT column: `$name(value)` gives the name, `$parse(&str)`
/// the value (None for a name this build does not know, a decode error naming the column's
/// value rather than a panic).
macro_rules! text_column {
    ($t:ty, $name:path, $parse:path) => {
        impl<DB: sqlx::Database> sqlx::Type<DB> for $t
        where
            for<'a> &'a str: sqlx::Type<DB>,
        {
            fn type_info() -> DB::TypeInfo {
                <&str as sqlx::Type<DB>>::type_info()
            }
            fn compatible(ty: &DB::TypeInfo) -> bool {
                <&str as sqlx::Type<DB>>::compatible(ty)
            }
        }
        impl<'r, DB: sqlx::Database> sqlx::Decode<'r, DB> for $t
        where
            &'r str: sqlx::Decode<'r, DB>,
        {
            fn decode(
                value: <DB as sqlx::Database>::ValueRef<'r>,
            ) -> std::result::Result<Self, sqlx::error::BoxDynError> {
                let s = <&str as sqlx::Decode<DB>>::decode(value)?;
                $parse(s).ok_or_else(|| {
                    format!("stored {} {s:?} is not one this build knows", stringify!($t)).into()
                })
            }
        }
        impl<'q, DB: sqlx::Database> sqlx::Encode<'q, DB> for $t
        where
            &'q str: sqlx::Encode<'q, DB>,
        {
            fn encode_by_ref(
                &self,
                args: &mut <DB as sqlx::Database>::ArgumentBuffer,
            ) -> std::result::Result<sqlx::encode::IsNull, sqlx::error::BoxDynError> {
                <&str as sqlx::Encode<DB>>::encode($name(*self), args)
            }
        }
    };
}
text_column!(crate::jobs::JobState, crate::jobs::JobState::as_str, crate::jobs::JobState::parse);
text_column!(datasets::Format, datasets::Format::as_str, datasets::Format::parse);

/// A newtype `$name($inner)` over a BIGINT column, decoded as `$inner` (`i64` or
/// `Option<i64>`), for fields read through `#[sqlx(try_from = "...")]`.
macro_rules! bigint_column {
    ($(#[$doc:meta])* $name:ident($inner:ty)) => {
        $(#[$doc])*
        pub(crate) struct $name($inner);

        impl<DB: sqlx::Database> sqlx::Type<DB> for $name
        where
            i64: sqlx::Type<DB>,
        {
            fn type_info() -> DB::TypeInfo {
                <i64 as sqlx::Type<DB>>::type_info()
            }
            fn compatible(ty: &DB::TypeInfo) -> bool {
                <i64 as sqlx::Type<DB>>::compatible(ty)
            }
        }

        impl<'r, DB: sqlx::Database> sqlx::Decode<'r, DB> for $name
        where
            $inner: sqlx::Decode<'r, DB>,
        {
            fn decode(
                value: <DB as sqlx::Database>::ValueRef<'r>,
            ) -> std::result::Result<Self, sqlx::error::BoxDynError> {
                Ok(Self(<$inner as sqlx::Decode<DB>>::decode(value)?))
            }
        }
    };
}

bigint_column!(
    /// A nullable BIGINT read as `Option<u64>` (PostgreSQL has no unsigned integers; the
    /// store writes counts as i64): a field `#[sqlx(try_from = "NullableBigint")]`.
    NullableBigint(Option<i64>)
);

impl TryFrom<NullableBigint> for Option<u64> {
    type Error = std::num::TryFromIntError;
    fn try_from(v: NullableBigint) -> std::result::Result<Self, Self::Error> {
        v.0.map(u64::try_from).transpose()
    }
}

bigint_column!(
    /// An unsigned 64-bit number stored in a signed column by its bits (`v as i64`): read
    /// back `as u64`, so that a seed stored before requests were bounded to 2^63 - 1 (it was
    /// written wrapped negative) reads back exactly as it was sent instead of failing every
    /// listing. A field `#[sqlx(try_from = "Bits64")]`.
    Bits64(i64)
);

impl From<Bits64> for u64 {
    fn from(v: Bits64) -> Self {
        v.0 as u64
    }
}

/// File name of the database inside the data folder.
pub const DATABASE_FILE: &str = "ciql.db";

/// The migrations compiled into the binary, so a deployed ciqld needs no migrations folder.
static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("../migrations/sqlite");
static PG_MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("../migrations/postgres");

impl From<sqlx::Error> for Error {
    fn from(e: sqlx::Error) -> Self {
        // SQLite's primary result codes (the low byte of an extended code).
        const SQLITE_READONLY: i64 = 8;
        const SQLITE_IOERR: i64 = 10;
        const SQLITE_FULL: i64 = 13;
        let storage = match &e {
            sqlx::Error::Database(db)
                if db.try_downcast_ref::<sqlx::postgres::PgDatabaseError>().is_some() =>
            {
                // PostgreSQL's SQLSTATE: 53100 disk_full, 25006 read_only_sql_transaction.
                match db.code().as_deref() {
                    Some("53100") => Some(crate::error::Storage::Full),
                    Some("25006") => Some(crate::error::Storage::ReadOnly),
                    _ => None,
                }
            }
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

/// Where the store's database lives: `sqlite://PATH` (the embedded default,
/// `DATA_DIR/ciql.db`) or `postgres://USER@HOST:PORT/NAME` (a server every ciqld process of
/// a cluster reaches).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Database {
    Sqlite(std::path::PathBuf),
    Postgres(String),
}

impl Database {
    /// `--database`'s value: a `sqlite://` path (absolute as `sqlite:///abs/path`, or
    /// relative) or a `postgres://` / `postgresql://` URL.
    pub fn parse(url: &str) -> std::result::Result<Self, String> {
        if let Some(path) = url.strip_prefix("sqlite://") {
            let path = path.split('?').next().unwrap_or_default();
            if path.is_empty() {
                return Err(format!("{url:?} names no file (sqlite://PATH)"));
            }
            Ok(Self::Sqlite(path.into()))
        } else if url.starts_with("postgres://") || url.starts_with("postgresql://") {
            PgConnectOptions::from_str(url).map_err(|e| format!("{}: {e}", redacted(url)))?;
            Ok(Self::Postgres(url.to_owned()))
        } else {
            Err(format!(
                "{:?} is neither sqlite://PATH nor postgres://USER@HOST/NAME",
                redacted(url)
            ))
        }
    }

    /// The default: `DATA_DIR/ciql.db`.
    pub fn in_folder(data_dir: &Path) -> Self {
        Self::Sqlite(data_dir.join(DATABASE_FILE))
    }

    /// For logs and messages: the URL without its password.
    pub fn describe(&self) -> String {
        match self {
            Self::Sqlite(path) => format!("sqlite://{}", path.display()),
            Self::Postgres(url) => redacted(url),
        }
    }
}

/// A URL with any password replaced by `***`.
fn redacted(url: &str) -> String {
    match (url.find("://"), url.rfind('@')) {
        (Some(scheme), Some(at)) if at > scheme => {
            let userinfo = &url[scheme + 3..at];
            match userinfo.split_once(':') {
                Some((user, _)) => format!("{}{user}:***{}", &url[..scheme + 3], &url[at..]),
                None => url.to_owned(),
            }
        }
        _ => url.to_owned(),
    }
}

/// The database a [`Store`] talks to.
#[derive(Debug, Clone)]
pub(crate) enum Pool {
    Sqlite(SqlitePool),
    Postgres(PgPool),
}

/// What the SQL of the two databases does not share.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dialect {
    Sqlite,
    Postgres,
}

impl Dialect {
    /// Opens a transaction that writes. SQLite takes the write lock at BEGIN IMMEDIATE, so
    /// two writers never deadlock upgrading read locks; PostgreSQL locks rows as it goes.
    pub(crate) fn begin_write(self) -> &'static str {
        match self {
            Self::Sqlite => "BEGIN IMMEDIATE",
            Self::Postgres => "BEGIN",
        }
    }

    /// The UTC time `param` (a float of seconds, e.g. `$3`) from now, as [`Dialect::now`].
    pub(crate) fn seconds_from_now(self, param: &str) -> String {
        match self {
            Self::Sqlite => {
                format!("strftime('%Y-%m-%dT%H:%M:%fZ', 'now', '+' || {param} || ' seconds')")
            }
            Self::Postgres => format!(
                "to_char((now() + make_interval(secs => {param})) AT TIME ZONE 'UTC', 'YYYY-MM-DD\"T\"HH24:MI:SS.MS\"Z\"')"
            ),
        }
    }

    /// The current UTC time as the text the schema stores (`2026-12-17T13:34:44.869Z`).
    pub(crate) fn now(self) -> &'static str {
        match self {
            Self::Sqlite => "strftime('%Y-%m-%dT%H:%M:%fZ', 'now')",
            Self::Postgres => {
                "to_char(now() AT TIME ZONE 'UTC', 'YYYY-MM-DD\"T\"HH24:MI:SS.MS\"Z\"')"
            }
        }
    }
}

/// A handle to the database; cheap to clone (a connection pool).
#[derive(Debug, Clone)]
pub struct Store {
    pool: Pool,
}

/// The connection pool's state: connections open, of them idle, and the pool's limit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PoolStats {
    pub open: u32,
    pub idle: u32,
    pub max: u32,
}

impl Store {
    /// The pool's connections now.
    pub fn pool_stats(&self) -> PoolStats {
        on_pool!(self, |p, d| PoolStats {
            open: p.size(),
            idle: p.num_idle() as u32,
            max: p.options().get_max_connections(),
        })
    }

    /// Opens `data_dir/ciql.db`, creating the folder and the database when missing, and
    /// applies every pending migration.
    pub async fn open(data_dir: &Path) -> Result<Self> {
        std::fs::create_dir_all(data_dir)
            .with_context(|| format!("creating data folder {}", data_dir.display()))?;
        Self::connect(&Database::in_folder(data_dir)).await
    }

    /// Opens `database` (a SQLite file is created when missing; a PostgreSQL database must
    /// exist) and applies every pending migration.
    pub async fn connect(database: &Database) -> Result<Self> {
        let store = match database {
            Database::Sqlite(path) => Self { pool: Pool::Sqlite(open_sqlite(path).await?) },
            Database::Postgres(url) => {
                let options = PgConnectOptions::from_str(url).map_err(Error::from)?;
                let pool = PgPoolOptions::new()
                    .max_connections(8)
                    .acquire_timeout(Duration::from_secs(10))
                    .connect_with(options)
                    .await
                    .with_context(|| format!("connecting to {}", redacted(url)))?;
                PG_MIGRATOR
                    .run(&pool)
                    .await
                    .map_err(|e| anyhow::Error::new(e).context("applying migrations"))?;
                Self { pool: Pool::Postgres(pool) }
            }
        };
        if let Pool::Sqlite(pool) = &store.pool {
            reclaim_free_pages(pool).await?;
        }
        Ok(store)
    }

    /// Which database this is: `sqlite` or `postgres`.
    pub fn kind(&self) -> &'static str {
        match self.pool {
            Pool::Sqlite(_) => "sqlite",
            Pool::Postgres(_) => "postgres",
        }
    }

    /// Records one server start and returns its id.
    pub async fn record_start(&self, version: &str, pid: u32) -> Result<i64> {
        on_pool!(self, |p, d| Ok(sqlx::query_scalar(
            "INSERT INTO server_starts (version, pid) VALUES ($1, $2) RETURNING id",
        )
        .bind(version)
        .bind(i64::from(pid))
        .fetch_one(p)
        .await?))
    }

    /// The version of the newest migration applied, 0 for an empty database.
    pub async fn schema_version(&self) -> Result<i64> {
        let version: Option<i64> = on_pool!(self, |p, d| {
            sqlx::query_scalar("SELECT MAX(version) FROM _sqlx_migrations WHERE success")
                .fetch_one(p)
                .await?
        });
        Ok(version.unwrap_or(0))
    }

    /// The journal mode SQLite reports for this database (`wal` once opened by
    /// [`Store::open`]); PostgreSQL has none (`postgres`).
    pub async fn journal_mode(&self) -> Result<String> {
        match &self.pool {
            Pool::Sqlite(p) => Ok(sqlx::query_scalar("PRAGMA journal_mode").fetch_one(p).await?),
            Pool::Postgres(_) => Ok("postgres".into()),
        }
    }

    /// Waits for open connections to finish and closes them, checkpointing SQLite's WAL.
    pub async fn close(&self) {
        on_pool!(self, |p, d| p.close().await)
    }
}

async fn open_sqlite(path: &Path) -> Result<SqlitePool> {
    let options = SqliteConnectOptions::from_str("sqlite:")
        .map_err(Error::from)?
        .filename(path)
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
    MIGRATOR.run(&pool).await.map_err(|e| anyhow::Error::new(e).context("applying migrations"))?;
    Ok(pool)
}

/// Rewrites a SQLite file when more than a quarter of it is free pages (as after a migration
/// that rewrote a table, such as 0006, or after deleting large datasets), so the disk space
/// comes back; SQLite otherwise keeps free pages for reuse and never shrinks.
async fn reclaim_free_pages(pool: &SqlitePool) -> Result<()> {
    let (free, total): (i64, i64) =
        sqlx::query_as("SELECT (SELECT freelist_count FROM pragma_freelist_count), (SELECT page_count FROM pragma_page_count)")
            .fetch_one(pool)
            .await?;
    if total > 0 && free * 4 > total {
        tracing::info!(
            free_pages = free,
            pages = total,
            "reclaiming the database's free pages (VACUUM)"
        );
        sqlx::query("VACUUM").execute(pool).await?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A migration that has landed is never edited again (a database that applied it would
    /// refuse to open: sqlx compares the checksums): a change is a new migration. Each landed
    /// migration's checksum (SHA-384 of its SQL), first 24 hex digits, pinned here.
    #[test]
    fn landed_migrations_keep_their_checksums() {
        let sqlite = [
            (1, "da224cd2e2a62466edfc3848"),
            (2, "7abecd6642fd28298743005d"),
            (3, "b6564945e33831ff2d743716"),
            (4, "fb9ecebf1b099803e7829661"),
            (5, "2016c3a27544437e0cf4a6be"),
            (6, "44112017031da16b6d886ecf"),
            (7, "036e25d22b450c30916d75d8"),
            (8, "c39acdd15bea379a2a070b9c"),
            (9, "8345b3f96f8ffa32e77889bb"),
            (10, "c52eaebd0d6aa6a1c2f3b522"),
            (11, "d6fc50558f32ebc41d208077"),
            (12, "177c36b5fa5565c5bcada213"),
        ];
        let postgres = [
            (1, "1952dfa39e1e546c6377dfd0"),
            (2, "7c3c8c95fff7297d32b9bd92"),
            (3, "be076a2289be6b27d48e6037"),
            (4, "fb4b44d10a937b7b32190efd"),
            (5, "3ec62b7940ff2f78e27ede41"),
            (6, "c3c5bb4da85bed42fb6d636e"),
        ];
        for (migrator, pinned, folder) in
            [(&MIGRATOR, &sqlite[..], "sqlite"), (&PG_MIGRATOR, &postgres[..], "postgres")]
        {
            let compiled: Vec<(i64, String)> =
                migrator.iter().map(|m| (m.version, hex::encode(&m.checksum[..12]))).collect();
            for &(version, checksum) in pinned {
                let found = compiled.iter().find(|(v, _)| *v == version).map(|(_, c)| c.as_str());
                assert_eq!(
                    found,
                    Some(checksum),
                    "migrations/{folder}/{version:04} changed after it landed: add a new migration instead"
                );
            }
            assert_eq!(
                compiled.len(),
                pinned.len(),
                "a new migration in migrations/{folder}: pin its checksum here once it lands"
            );
        }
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

    /// A database in `dir` migrated only to `version`, as an older ciqld left it.
    async fn at_schema(dir: &Path, version: i64) -> SqlitePool {
        let options = SqliteConnectOptions::from_str("sqlite:")
            .unwrap()
            .filename(dir.join(DATABASE_FILE))
            .create_if_missing(true)
            .foreign_keys(true);
        let pool = SqlitePoolOptions::new().connect_with(options).await.unwrap();
        MIGRATOR.run_to(version, &pool).await.unwrap();
        pool
    }

    async fn exec(pool: &SqlitePool, sql: &'static str) {
        sqlx::query(sql).execute(pool).await.unwrap();
    }

    /// 0011 rebuilds datasets and confidence runs with AUTOINCREMENT on a folder written by
    /// the schema before it: every row and reference kept, deletes still cascade, and no id
    /// is given twice, neither one deleted before the upgrade (named by a job) nor after.
    #[tokio::test]
    async fn migration_0011_keeps_rows_and_never_gives_an_id_twice() {
        let dir = tempfile::tempdir().unwrap();
        let pool = at_schema(dir.path(), 10).await;
        for id in 1..=3 {
            sqlx::query("INSERT INTO datasets (id, name, env, format, content_sha256, observation_size, action_size) VALUES (?, ?, 'iiwa-lift-v1', 'hdf5', ?, 50, 7)")
                .bind(id)
                .bind(format!("d{id}"))
                .bind(format!("c{id}"))
                .execute(&pool)
                .await
                .unwrap();
            sqlx::query(
                "INSERT INTO confidence_runs (dataset_id, params, summary) VALUES (?, '{}', '{}')",
            )
            .bind(id)
            .execute(&pool)
            .await
            .unwrap();
        }
        exec(&pool, "INSERT INTO trajectories (id, sha256, length, observation_size, action_size, actions, observations) VALUES (1, 't', 1, 50, 7, x'00', x'00')").await;
        exec(&pool, "INSERT INTO dataset_trajectories (dataset_id, position, trajectory_id, name) VALUES (1, 0, 1, 'demo_1'), (2, 0, 1, 'demo_1')").await;
        // A finished job trained on dataset 5, deleted before the upgrade (as were 4 and 5).
        exec(&pool, "INSERT INTO jobs (id, name, state, algorithm, env, seed, device, config, report_every, updates) VALUES (1, 'j', 'succeeded', 'ciql-a', 'iiwa-lift-v1', 0, 'cpu', '{}', 100, 10)").await;
        exec(&pool, "INSERT INTO job_datasets (job_id, position, dataset_id) VALUES (1, 0, 5)")
            .await;
        exec(&pool, "DELETE FROM datasets WHERE id = 3").await;
        pool.close().await;

        let store = Store::open(dir.path()).await.unwrap();
        let Pool::Sqlite(pool) = &store.pool else { panic!("sqlite") };
        let count = |sql: &'static str| async move {
            sqlx::query_scalar::<_, i64>(sql).fetch_one(pool).await.unwrap()
        };
        assert_eq!(count("SELECT COUNT(*) FROM datasets").await, 2);
        assert_eq!(count("SELECT COUNT(*) FROM confidence_runs").await, 2);
        assert_eq!(count("SELECT COUNT(*) FROM dataset_trajectories").await, 2);
        let fk: Vec<(String,)> = sqlx::query_as("SELECT \"table\" FROM pragma_foreign_key_check")
            .fetch_all(pool)
            .await
            .unwrap();
        assert!(fk.is_empty(), "{fk:?}");
        let on: i64 = count("PRAGMA foreign_keys").await;
        assert_eq!(on, 1, "foreign keys are on again after the rebuild");
        let insert = || async {
            sqlx::query_scalar::<_, i64>("INSERT INTO datasets (name, env, format, content_sha256, observation_size, action_size) VALUES (hex(randomblob(8)), 'iiwa-lift-v1', 'hdf5', hex(randomblob(8)), 50, 7) RETURNING id")
                .fetch_one(pool)
                .await
                .unwrap()
        };
        let next = insert().await;
        assert_eq!(next, 6, "after the largest id a job names (5), not the largest stored (2)");
        sqlx::query("DELETE FROM datasets WHERE id = ?").bind(next).execute(pool).await.unwrap();
        assert_eq!(insert().await, 7, "a deleted id is never given again");
        // Deletes still cascade to the rebuilt tables' children.
        sqlx::query("DELETE FROM datasets WHERE id = 1").execute(pool).await.unwrap();
        assert_eq!(count("SELECT COUNT(*) FROM dataset_trajectories").await, 1);
        assert_eq!(count("SELECT COUNT(*) FROM confidence_runs").await, 1);
        store.close().await;
    }

    /// 0006 moves stored trajectories from states + next_states to T + 1 observations: a
    /// database written by the schema before it reads back the same numbers, a trajectory
    /// whose next states do not follow its states included.
    #[tokio::test]
    async fn migration_0006_keeps_every_stored_number() {
        use crate::store::codec::f64s_to_blob;
        let dir = tempfile::tempdir().unwrap();
        let pool = at_schema(dir.path(), 5).await;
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
                .fetch_all(match &store.pool {
                    Pool::Sqlite(p) => p,
                    Pool::Postgres(_) => unreachable!(),
                })
                .await
                .unwrap();
        assert_eq!(
            kept,
            vec![None, Some((t * n * 8) as i64)],
            "only the jumping one keeps its next states"
        );
    }
}
