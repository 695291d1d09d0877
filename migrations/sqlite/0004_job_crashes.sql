-- How many times a job was running when its server process died (crash, OOM kill, SIGKILL).
-- A clean stop (SIGTERM, SIGINT) saves the run and does not count. At --max-job-crashes the
-- job fails instead of resuming again, so one job cannot crash the server at every start.
ALTER TABLE jobs ADD COLUMN crashes INTEGER NOT NULL DEFAULT 0;
