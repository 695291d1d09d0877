-- One row per `ciqld serve` start: which build opened this database and when. Later tables
-- (jobs resumed after a restart) refer to the start that ran them.
CREATE TABLE server_starts (
    id          INTEGER PRIMARY KEY,
    started_at  TEXT    NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    version     TEXT    NOT NULL,
    pid         INTEGER NOT NULL
);
