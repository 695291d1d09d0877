-- Jobs run by workers that may be other processes on other machines: the worker that holds
-- the job (its --name) and until when its lease runs (UTC text, as every time here). A worker
-- renews its leases every few seconds; a lease past its time is a worker that died, and any
-- worker may take the job over (resuming from its last saved run).
ALTER TABLE jobs ADD COLUMN worker TEXT;
ALTER TABLE jobs ADD COLUMN lease_expires_at TEXT;
CREATE INDEX jobs_by_worker ON jobs (worker) WHERE state = 'running';
