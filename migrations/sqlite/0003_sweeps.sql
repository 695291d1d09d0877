-- Sweeps: a grid of training jobs (algorithms x datasets x noise angles x seeds) made by one
-- request. The jobs are ordinary jobs; sweep_jobs records where each sits in the grid.
CREATE TABLE sweeps (
    id         INTEGER PRIMARY KEY,
    name       TEXT    NOT NULL,
    -- JSON of the request's axes and shared settings.
    spec       TEXT    NOT NULL,
    created_at TEXT    NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
);

CREATE TABLE sweep_jobs (
    sweep_id    INTEGER NOT NULL REFERENCES sweeps (id) ON DELETE CASCADE,
    job_id      INTEGER NOT NULL UNIQUE REFERENCES jobs (id),
    algorithm   TEXT    NOT NULL,
    dataset_id  INTEGER NOT NULL,
    theta_n_deg REAL    NOT NULL,
    seed        INTEGER NOT NULL,
    PRIMARY KEY (sweep_id, job_id)
) WITHOUT ROWID;
