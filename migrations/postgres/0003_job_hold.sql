-- As migrations/sqlite/0008_job_hold.sql: a job on hold waits in the queue until released.
ALTER TABLE jobs ADD COLUMN held BOOLEAN NOT NULL DEFAULT FALSE;
