-- As migrations/sqlite/0009_job_rate.sql: a running job's mean rate over its attempt so far.
ALTER TABLE jobs ADD COLUMN updates_per_sec DOUBLE PRECISION;
