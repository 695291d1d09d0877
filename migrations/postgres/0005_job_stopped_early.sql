-- As migrations/sqlite/0010_job_stopped_early.sql: where a job's updates stopped early.
ALTER TABLE jobs ADD COLUMN stopped_early_at BIGINT;
