-- no-transaction
-- Ids are never given twice. SQLite gives a table without AUTOINCREMENT the largest id + 1,
-- so deleting the newest dataset handed its id to the next upload, and finished jobs'
-- dataset_ids then named other data. The tables whose rows are deleted (datasets, and the
-- confidence runs that go with them) are rebuilt with AUTOINCREMENT, the documented way:
-- foreign keys off (outside a transaction, where the pragma takes effect), the rebuild in one
-- transaction, the references checked, foreign keys on again. The ids a job or a sweep names
-- count as given, so that an id deleted before this migration is not given again either.
-- Run again after a crash between its commit and sqlx's record of it, it rebuilds the same.
PRAGMA foreign_keys = OFF;
BEGIN IMMEDIATE;

CREATE TABLE datasets_rebuilt (
    id               INTEGER PRIMARY KEY AUTOINCREMENT,
    name             TEXT    NOT NULL UNIQUE,
    env              TEXT    NOT NULL,
    format           TEXT    NOT NULL CHECK (format IN ('hdf5', 'trajectories', 'combination', 'generated')),
    description      TEXT    NOT NULL DEFAULT '',
    -- sha256 of the env and the trajectories' sha256 in order: the same content is stored once.
    content_sha256   TEXT    NOT NULL UNIQUE,
    observation_size INTEGER NOT NULL,
    action_size      INTEGER NOT NULL,
    -- JSON: the file's env_args for uploads, the parts of a combination.
    source           TEXT    NOT NULL DEFAULT '{}',
    created_at       TEXT    NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
);
INSERT INTO datasets_rebuilt (id, name, env, format, description, content_sha256, observation_size, action_size, source, created_at)
    SELECT id, name, env, format, description, content_sha256, observation_size, action_size, source, created_at FROM datasets;
DROP TABLE datasets;
ALTER TABLE datasets_rebuilt RENAME TO datasets;

CREATE TABLE confidence_runs_rebuilt (
    id         INTEGER PRIMARY KEY AUTOINCREMENT,
    dataset_id INTEGER NOT NULL REFERENCES datasets (id) ON DELETE CASCADE,
    params     TEXT    NOT NULL,
    summary    TEXT    NOT NULL,
    created_at TEXT    NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
);
INSERT INTO confidence_runs_rebuilt (id, dataset_id, params, summary, created_at)
    SELECT id, dataset_id, params, summary, created_at FROM confidence_runs;
DROP TABLE confidence_runs;
ALTER TABLE confidence_runs_rebuilt RENAME TO confidence_runs;

-- The high-water mark of dataset ids: the largest stored or named by a job or a sweep.
INSERT INTO sqlite_sequence (name, seq) SELECT 'datasets', 0
    WHERE NOT EXISTS (SELECT 1 FROM sqlite_sequence WHERE name = 'datasets');
UPDATE sqlite_sequence SET seq = MAX(
    seq,
    (SELECT COALESCE(MAX(id), 0) FROM datasets),
    (SELECT COALESCE(MAX(dataset_id), 0) FROM job_datasets),
    (SELECT COALESCE(MAX(dataset_id), 0) FROM sweep_jobs)
) WHERE name = 'datasets';

COMMIT;
PRAGMA foreign_keys = ON;
