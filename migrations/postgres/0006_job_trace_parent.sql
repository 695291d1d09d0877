-- As migrations/sqlite/0012_job_trace_parent.sql: the creating call's traceparent.
ALTER TABLE jobs ADD COLUMN trace_parent TEXT;
