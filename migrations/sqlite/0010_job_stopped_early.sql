-- The last update of a job whose updates stopped before its budget (the `patience`
-- setting: that many updates without a better screening); NULL for every other job.
-- Kept across claims: a job resumed into its re-test has still stopped early.
ALTER TABLE jobs ADD COLUMN stopped_early_at INTEGER;
