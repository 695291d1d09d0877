-- Datasets, their trajectories, confidence runs, training jobs and their events, policies
-- and their checkpoint files. Times are RFC 3339 UTC text.

-- One row per distinct trajectory (by content), shared by every dataset holding it. Arrays
-- are little-endian float64, row-major: states and next_states T x observation_size,
-- actions T x action_size, rewards T (or NULL); labels T bytes of 0/1 (or NULL).
CREATE TABLE trajectories (
    id               INTEGER PRIMARY KEY,
    sha256           TEXT    NOT NULL UNIQUE,
    length           INTEGER NOT NULL CHECK (length > 0),
    observation_size INTEGER NOT NULL,
    action_size      INTEGER NOT NULL,
    states           BLOB    NOT NULL,
    next_states      BLOB    NOT NULL,
    actions          BLOB    NOT NULL,
    rewards          BLOB,
    labels           BLOB
);

CREATE TABLE datasets (
    id               INTEGER PRIMARY KEY,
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

CREATE TABLE dataset_trajectories (
    dataset_id    INTEGER NOT NULL REFERENCES datasets (id) ON DELETE CASCADE,
    position      INTEGER NOT NULL,
    trajectory_id INTEGER NOT NULL REFERENCES trajectories (id),
    -- The trajectory's name in this dataset (e.g. demo_7).
    name          TEXT    NOT NULL,
    PRIMARY KEY (dataset_id, position)
) WITHOUT ROWID;
CREATE INDEX dataset_trajectories_by_trajectory ON dataset_trajectories (trajectory_id);

CREATE TABLE confidence_runs (
    id         INTEGER PRIMARY KEY,
    dataset_id INTEGER NOT NULL REFERENCES datasets (id) ON DELETE CASCADE,
    params     TEXT    NOT NULL,
    summary    TEXT    NOT NULL,
    created_at TEXT    NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
);

CREATE TABLE jobs (
    id               INTEGER PRIMARY KEY,
    name             TEXT    NOT NULL,
    state            TEXT    NOT NULL CHECK (state IN ('queued', 'running', 'succeeded', 'failed', 'cancelled')),
    algorithm        TEXT    NOT NULL,
    env              TEXT    NOT NULL,
    seed             INTEGER NOT NULL,
    device           TEXT    NOT NULL,
    -- JSON of the learner's TrainConfig.
    config           TEXT    NOT NULL,
    report_every     INTEGER NOT NULL,
    updates          INTEGER NOT NULL,
    step             INTEGER NOT NULL DEFAULT 0,
    attempts         INTEGER NOT NULL DEFAULT 0,
    cancel_requested INTEGER NOT NULL DEFAULT 0,
    -- JSON of the newest evaluation, and the best grasp success so far.
    last_evaluation  TEXT,
    best_success     REAL,
    message          TEXT    NOT NULL DEFAULT '',
    -- The server start that last ran it.
    start_id         INTEGER REFERENCES server_starts (id),
    created_at       TEXT    NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    started_at       TEXT,
    finished_at      TEXT
);
CREATE INDEX jobs_by_state ON jobs (state, id);

-- The datasets a job trains on, in order. No foreign key: a finished job keeps the ids of
-- datasets deleted since; deleting one used by a queued or running job is refused.
CREATE TABLE job_datasets (
    job_id     INTEGER NOT NULL REFERENCES jobs (id) ON DELETE CASCADE,
    position   INTEGER NOT NULL,
    dataset_id INTEGER NOT NULL,
    PRIMARY KEY (job_id, position)
) WITHOUT ROWID;
CREATE INDEX job_datasets_by_dataset ON job_datasets (dataset_id);

-- Every event a job emitted, numbered 1, 2, ... per job; body is JSON of the event.
CREATE TABLE job_events (
    job_id INTEGER NOT NULL REFERENCES jobs (id) ON DELETE CASCADE,
    seq    INTEGER NOT NULL,
    at     TEXT    NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    body   TEXT    NOT NULL,
    PRIMARY KEY (job_id, seq)
) WITHOUT ROWID;

CREATE TABLE policies (
    id               INTEGER PRIMARY KEY,
    -- NULL for a policy made outside a job (the serving benchmark's).
    job_id           INTEGER UNIQUE REFERENCES jobs (id),
    name             TEXT    NOT NULL,
    algorithm        TEXT    NOT NULL,
    env              TEXT    NOT NULL,
    observation_size INTEGER NOT NULL,
    action_size      INTEGER NOT NULL,
    created_at       TEXT    NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
);

-- Checkpoint folders under the data folder, with the sha256 of their files.
CREATE TABLE checkpoints (
    policy_id    INTEGER NOT NULL REFERENCES policies (id) ON DELETE CASCADE,
    kind         TEXT    NOT NULL CHECK (kind IN ('best', 'last')),
    step         INTEGER NOT NULL,
    success_rate REAL,
    path         TEXT    NOT NULL,
    sha256       TEXT    NOT NULL,
    bytes        INTEGER NOT NULL,
    PRIMARY KEY (policy_id, kind)
) WITHOUT ROWID;
