-- As migrations/sqlite/0007_job_leases.sql: the worker holding a job and until when.
ALTER TABLE jobs ADD COLUMN worker TEXT;
ALTER TABLE jobs ADD COLUMN lease_expires_at TEXT;
CREATE INDEX jobs_by_worker ON jobs (worker) WHERE state = 'running';
